"""Gymnasium wrapper around the functional environments (optional dependency: ``pip install jaxdrive[gym]``).

``JaxdriveGymEnv(env)`` wraps a :class:`jaxdrive.env.GridEnv` or :class:`jaxdrive.env.SimEnv`: reset/step are
jitted once, the PRNG key is split per call from the seed given to ``reset``. Discrete(5) actions, Box obs.
"""

from __future__ import annotations

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover - exercised only without gymnasium
    raise ImportError("jaxdrive.gym needs gymnasium: pip install 'jaxdrive[gym]'") from e

import numpy as np


class JaxdriveGymEnv(gymnasium.Env):
    """gymnasium.Env over a functional jaxdrive env (single instance, no auto-reset: done ends the episode)."""

    metadata = {"render_modes": []}

    def __init__(self, env=None, params=None):
        import jax

        from jaxdrive.env import GridEnv

        self.env = env or GridEnv()
        self.params = params if params is not None else self.env.default_params()
        self.action_space = spaces.Discrete(self.env.num_actions)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(self.env.obs_size,), dtype=np.float32)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(self, *, seed=None, options=None):
        import jax

        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(int(seed))
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._reset(k, self.params)
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        import jax

        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(int(action)):
            raise ValueError(f"action must be in 0..{self.env.num_actions - 1}, got {action!r}")
        self._key, k = jax.random.split(self._key)
        obs, self._state, r, done, info = self._step(k, self._state, int(action), self.params)
        info = {k: np.asarray(v).item() for k, v in info.items()}
        return np.asarray(obs, np.float32), float(r), bool(done), False, info
