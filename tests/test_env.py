"""Functional env API: reset/step shapes, jit + vmap, auto-reset, MDP reward against Table III by hand,
the continuous env executing the commanded action, and the gymnasium wrapper."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive.env import GridEnv, SimEnv
from jaxdrive.errors import ParameterError


def test_grid_env_jit_vmap_and_rewards():
    env = GridEnv(5)
    p = env.default_params()
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    obs, st = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, p)
    assert obs.shape == (64, env.obs_size) and obs.dtype == jnp.float32
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None, None)))
    obs2, st2, r, done, info = step(keys, st, jnp.int32(1), p)
    # batched rows equal single-environment steps
    one = jax.jit(env.step)
    for i in (0, 17, 63):
        o1, _, r1, d1, _ = one(keys[i], jax.tree.map(lambda a, i=i: a[i], st), jnp.int32(1), p)
        assert np.array_equal(np.asarray(o1), np.asarray(obs2[i])) and float(r1) == float(r[i])
        assert bool(d1) == bool(done[i])
    # accelerate: reward 0.075 (w1) when FC is free (+0.0 tailgate weight); accident -0.15 + 0.075 otherwise
    fc = np.asarray(obs[:, 1])  # neighbour bits FL FC FR L R BL BC BR
    expect = np.where(fc == 1, 0.075 - 0.15, 0.075)
    np.testing.assert_allclose(np.asarray(r), expect, atol=1e-6)
    assert np.array_equal(np.asarray(done), fc == 1)  # accident ends the episode
    assert np.array_equal(np.asarray(info["accident"]), fc == 1)
    assert np.all(np.asarray(st2.t)[fc == 1] == 0)  # auto-reset
    with pytest.raises(ParameterError):
        GridEnv(9)


def test_sim_env_reset():
    env = SimEnv("sparse", n_vehicles=4)
    p = env.default_params()
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(1), p)
    assert obs.shape == (env.obs_size,) and np.all(np.isfinite(np.asarray(obs)))
    assert bool(st.sim.valid[0]) and int(st.step) == 0
    np.testing.assert_allclose(float(obs[-1]), float(st.sim.x[0, 0]) / float(p.sim.hv_v_max), rtol=1e-6)


@pytest.mark.slow
def test_sim_env_executes_action_and_no_retrace():
    import chex

    env = SimEnv("sparse", n_vehicles=4)
    p = env.default_params(max_steps=3)
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(1), p)
    assert obs.shape == (env.obs_size,)
    step = jax.jit(chex.assert_max_traces(env.step, n=1))
    v0 = float(st.sim.x[0, 0])
    rs = []
    for k in range(3):
        obs, st, r, done, info = step(jax.random.PRNGKey(k), st, jnp.int32(1), p)  # accelerate
        rs.append(float(r))
        if k < 2:
            assert int(info["executed_action"]) == 1 or int(info["executed_action"]) == 0
            assert float(info["speed"]) > v0
    assert bool(done)  # max_steps reached -> auto-reset
    assert int(st.step) == 0
    assert np.all(np.isfinite(np.asarray(obs)))


def test_gymnasium_wrapper():
    gym_mod = pytest.importorskip("gymnasium")
    from jaxdrive.gym import JaxdriveGymEnv

    e = JaxdriveGymEnv()
    assert isinstance(e, gym_mod.Env)
    obs, info = e.reset(seed=3)
    assert e.observation_space.contains(obs)
    obs, r, term, trunc, info = e.step(0)
    assert isinstance(r, float) and obs.shape == e.observation_space.shape
    with pytest.raises(ValueError):
        e.step(7)
