"""The traffic MDP of Section II (docs/model.md §1) as a gymnax-style environment: one step = one MDP transition.

State and params are the MDP's own types (``kernels.qlearning.EnvState``, ``kernels.traffic.MDPParams``; the
episode length is ``MDPParams.episode_len``), the randomness is the MDP's counter-based ``rand_words`` keyed by
a 32-bit seed drawn from the step key, and the dynamics are ``kernels.traffic.env_step``.

Observation layout (shared with :class:`jaxdrive.env.SimEnv`, all entries in [0, 1], float32):
``[0:8]`` the HV's neighbour bits FL FC FR L R BL BC BR (off-road cells 0), ``[8]`` lane / (n_lanes - 1)
(0 = left edge), ``[9:12]`` curvature-mode one-hot (left curve, straight, right curve). SimEnv appends
``[12]`` speed / v_max.

Episode rules (shared with SimEnv): reward R = wᵀΦ(s, a, κ) of the executed action (Table III); an unsafe
action (accident feature, docs/model.md §1) **terminates** the episode, its reward included; after ``max_steps``
steps the episode is **truncated** (``info["truncated"]``). The observation returned by ``step_env`` is
always the next state's, also at the end of an episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import mdp
from jaxdrive.env.base import Box, Discrete, Environment
from jaxdrive.errors import ParameterError, check_int, check_range
from jaxdrive.kernels import traffic as T
from jaxdrive.kernels.qlearning import EnvState

OBS_SIZE = 12  # 8 neighbour bits, lane, 3 curvature modes
MAX_STEPS = 10**6


def observation(b, lane, kappa, n_lanes: int):
    """The shared observation head (8 bits, lane / (n-1), κ one-hot) → (12,) float32."""
    bits = ((jnp.asarray(b, jnp.int32) >> jnp.arange(7, -1, -1)) & 1).astype(jnp.float32)
    ln = jnp.asarray([k / max(n_lanes - 1, 1) for k in range(n_lanes)], jnp.float32)[lane][None]  # exact table
    return jnp.concatenate([bits, ln, jax.nn.one_hot(kappa, 3, dtype=jnp.float32)])


def key_seed(key):
    """One uint32 seed from a jax.random key (raw uint32[2] or typed)."""
    return jax.random.bits(key, (), jnp.uint32)


class GridEnv(Environment):
    """Traffic MDP (docs/model.md §1) on an HV-centred 5 × n_lanes window; ``n_lanes`` static in [2, 6]."""

    def __init__(self, n_lanes: int = 5):
        self.n_lanes = check_int("n_lanes", n_lanes, 2, 6)

    def static_key(self) -> tuple:
        return ("grid", self.n_lanes)

    @property
    def obs_size(self) -> int:
        return OBS_SIZE

    def make_params(self, style: str = "overtaking", max_steps: int = 200, init_density: float = 0.3,
                    kappa_period: int = 5, weights=None, tv_probs=T.TV_PROBS) -> T.MDPParams:
        """Validated MDPParams; ``max_steps`` is the episode length (``episode_len``)."""
        if not isinstance(style, str) or style not in mdp.STYLES:
            raise ParameterError("style", f"one of {sorted(mdp.STYLES)}", style)
        max_steps = check_int("max_steps", max_steps, 1, MAX_STEPS)
        kappa_period = check_int("kappa_period", kappa_period, 1, MAX_STEPS)
        check_range("init_density", init_density, 0, 1)
        w = mdp.style_weights(style, weights)
        return mdp.make_params(w, episode_len=max_steps, init_density=float(init_density),
                               kappa_period=kappa_period, tv_probs=tv_probs)

    @property
    def default_params(self) -> T.MDPParams:
        return self.make_params()

    def observation_space(self, params=None) -> Box:
        return Box(0.0, 1.0, (OBS_SIZE,), jnp.float32)

    def action_space(self, params=None) -> Discrete:
        return Discrete(T.N_ACTIONS)

    def get_obs(self, st: EnvState, params):
        b = T.neighbour_bits(st.occ, st.lane, self.n_lanes)
        return observation(b, st.lane, T.kappa_mode(st.t, st.phase, params.kappa_period), self.n_lanes)

    def reset_env(self, key, params):
        words = T.rand_words(key_seed(key), 0, T.n_words(self.n_lanes))
        occ, lane, phase = T.reset(words, params.init_density, self.n_lanes, params.kappa_period)
        st = EnvState(occ, lane, jnp.int32(0), phase)
        return self.get_obs(st, params), st

    def state_index(self, st: EnvState, params):
        """Full 960-state index κ·320 + s of the exact solution's tables."""
        kappa = T.kappa_mode(st.t, st.phase, params.kappa_period)
        return kappa * T.N_STATES + T.state_index(st.occ, st.lane, self.n_lanes)

    def step_env(self, key, st: EnvState, action, params):
        a = jnp.clip(jnp.asarray(action, jnp.int32).reshape(()), 0, T.N_ACTIONS - 1)
        words = T.rand_words(key_seed(key), st.t + 1, T.n_words(self.n_lanes))
        b = T.neighbour_bits(st.occ, st.lane, self.n_lanes)
        fam = T.family(st.lane, self.n_lanes)
        kappa = T.kappa_mode(st.t, st.phase, params.kappa_period)
        r, bad = T.reward_scalar(b, fam, a, kappa, st.lane, params.weights)
        occ2, lane2 = T.env_step(st.occ, st.lane, a, words, params.tv_probs, self.n_lanes)
        nxt = EnvState(occ2, lane2, st.t + 1, st.phase)
        truncated = ~bad & (nxt.t >= params.episode_len)
        info = {"truncated": truncated, "accident": bad, "executed_action": a,
                "state_index": kappa * T.N_STATES + T.encode(b, fam)}
        return self.get_obs(nxt, params), nxt, r.astype(jnp.float32), bad, info

    # ---------------------------------------------------------------------------------------- rendering

    def render_rgb(self, st: EnvState, params=None, cell_px: int = 32) -> np.ndarray:
        """(5·px, n·px, 3) uint8 top view of the window: grey road, blue TVs, green HV (row 0 in front)."""
        occ = int(np.asarray(st.occ))
        lane = int(np.asarray(st.lane))
        img = np.full((T.N_ROWS, self.n_lanes, 3), 90, np.uint8)
        for r in range(T.N_ROWS):
            for c in range(self.n_lanes):
                if (occ >> (r * self.n_lanes + c)) & 1:
                    img[r, c] = (59, 111, 214)
        img[T.HV_ROW, lane] = (34, 168, 69)
        img = np.repeat(np.repeat(img, cell_px, 0), cell_px, 1)
        img[::cell_px, :] = img[:, ::cell_px] = 200  # cell borders
        return img
