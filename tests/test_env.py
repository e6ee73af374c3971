"""The gymnax-style contract: GridEnv against a hand-written reference of the MDP's observation and Table III
rewards, termination vs truncation, auto-reset, jit / jit(vmap), no retrace when only values change; SimEnv
executing (and rewarding) the executed action."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive.env import GridEnv, SimEnv
from jaxdrive.errors import ParameterError

W1 = dict(accelerate=0.075, brake=-0.625, maintain=0.0, left=-0.05, right=-0.05, accident=-0.15)


def ref_obs(occ, lane, t, phase, n_lanes, period=5):
    """Observation by hand: neighbour cells of the 5 × n window bitmask, lane / (n-1), curvature one-hot."""
    occ, lane = int(occ), int(lane)
    bits = []
    for dr in (-1, 0, 1):
        for dl in (-1, 0, 1):
            if dr == dl == 0:
                continue
            r, c = 2 + dr, lane + dl
            bits.append(float(0 <= c < n_lanes and (occ >> (r * n_lanes + c)) & 1))
    kappa = ((int(t) + int(phase)) // period) % 3
    return np.array(bits + [lane / (n_lanes - 1)] + [float(k == kappa) for k in range(3)], np.float32)


# The grid tests share one environment, one batch of 64 keys and four compiled functions (params are traced).
ENV5 = GridEnv(5)
KEYS = jax.random.split(jax.random.PRNGKey(0), 64)
_vreset = jax.jit(jax.vmap(ENV5.reset, in_axes=(0, None)))
_vstep_env = jax.jit(jax.vmap(ENV5.step_env, in_axes=(0, 0, None, None)))  # one action for every row
_vstep = jax.jit(jax.vmap(chex.assert_max_traces(ENV5.step, n=1), in_axes=(0, 0, 0, None)))  # one per row
_step_env_one = jax.jit(ENV5.step_env)


def _row(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def test_grid_reset_step_match_reference_and_table3():
    env, keys = ENV5, KEYS
    p = env.default_params
    obs, st = _vreset(keys, p)
    assert obs.shape == (64, 12) and obs.dtype == jnp.float32
    for i in (0, 5, 63):
        np.testing.assert_array_equal(np.asarray(obs[i]), ref_obs(st.occ[i], st.lane[i], st.t[i], st.phase[i], 5))
    obs2, st2, r, term, info = _vstep_env(keys, st, jnp.int32(1), p)  # accelerate
    fc = np.asarray(obs[:, 1]) == 1
    # accelerate: w_accelerate, plus the accident weight when FC is occupied (Table III, docs/model.md §1)
    np.testing.assert_allclose(np.asarray(r), np.where(fc, W1["accelerate"] + W1["accident"], W1["accelerate"]),
                               atol=1e-7)
    assert np.array_equal(np.asarray(term), fc) and not np.any(np.asarray(info["truncated"]))
    assert np.all(np.asarray(st2.t) == 1)
    for i in (0, 5, 63):  # the step's observation is the next state's, also when the episode ended
        np.testing.assert_array_equal(np.asarray(obs2[i]),
                                      ref_obs(st2.occ[i], st2.lane[i], st2.t[i], st2.phase[i], 5))
    # batched rows equal single-environment steps (bitwise)
    for i in (0, 17):
        o1, _, r1, d1, _ = _step_env_one(keys[i], _row(st, i), jnp.int32(1), p)
        assert np.array_equal(np.asarray(o1), np.asarray(obs2[i])) and float(r1) == float(r[i])
    # brake: w_brake (+ accident when BC occupied)
    _, _, rb, tb, _ = _vstep_env(keys, st, jnp.int32(2), p)
    bc = np.asarray(obs[:, 6]) == 1
    np.testing.assert_allclose(np.asarray(rb), np.where(bc, W1["brake"] + W1["accident"], W1["brake"]), atol=1e-7)
    assert np.array_equal(np.asarray(tb), bc)


def test_grid_time_limit_truncates_and_step_auto_resets():
    env = ENV5
    p = env.make_params(max_steps=3)
    obs, st = _vreset(jax.random.split(jax.random.PRNGKey(2), 64), p)
    for k in range(3):  # maintain is always safe: the episode ends by the time limit only
        obs, st, r, term, info = _vstep_env(jax.random.split(jax.random.PRNGKey(10 + k), 64), st, jnp.int32(0), p)
        assert not np.any(np.asarray(term)) and np.all(np.asarray(info["truncated"]) == (k == 2))
    assert np.all(np.asarray(st.t) == 3)
    for i in range(64):
        np.testing.assert_array_equal(np.asarray(obs[i]), ref_obs(st.occ[i], st.lane[i], st.t[i], st.phase[i], 5))
    # the auto-resetting step: done = terminated | truncated, the new episode's state, discount 1 (not terminal)
    _, st0 = _vreset(jax.random.split(jax.random.PRNGKey(3), 64), p)
    st0 = st0._replace(t=jnp.full_like(st0.t, 2))
    obs_n, st_n, _, done, info = _vstep(jax.random.split(jax.random.PRNGKey(4), 64), st0, jnp.zeros(64, jnp.int32), p)
    assert np.all(np.asarray(done)) and np.all(np.asarray(info["truncated"]))
    assert np.all(np.asarray(info["discount"]) == 1.0) and np.all(np.asarray(st_n.t) == 0)
    for i in range(64):
        np.testing.assert_array_equal(np.asarray(obs_n[i]),
                                      ref_obs(st_n.occ[i], st_n.lane[i], st_n.t[i], st_n.phase[i], 5))
    # another lane count: the observation layout by hand (bit r * n_lanes + c, lane / (n - 1))
    env4 = GridEnv(4)
    obs4, st4 = jax.jit(jax.vmap(env4.reset, in_axes=(0, None)))(KEYS, env4.make_params(max_steps=3))
    for i in range(64):
        np.testing.assert_array_equal(np.asarray(obs4[i]), ref_obs(st4.occ[i], st4.lane[i], st4.t[i], st4.phase[i], 4))


def test_grid_accident_terminates_with_discount_zero():
    env = ENV5
    p = env.default_params
    keys = jax.random.split(jax.random.PRNGKey(7), 64)
    obs, st = _vreset(keys, p)
    left_edge = np.asarray(st.lane) == 0
    assert left_edge.any()
    _, st2, r, done, info = _vstep(keys, st, jnp.full(64, 3, jnp.int32), p)
    # a left turn from lane 0 leaves the road: accident, terminated (discount 0), reset state
    assert np.all(np.asarray(done)[left_edge]) and np.all(np.asarray(info["discount"])[left_edge] == 0.0)
    np.testing.assert_allclose(np.asarray(r)[left_edge], W1["left"] + W1["accident"], atol=1e-7)
    assert np.all(np.asarray(st2.t)[left_edge] == 0) and not np.any(np.asarray(info["truncated"]))


def test_grid_no_retrace_and_spaces():
    env = ENV5
    obs, st = _vreset(jax.random.split(jax.random.PRNGKey(1), 64), env.default_params)
    space = env.observation_space(env.default_params)
    for p in (env.default_params, env.make_params("tailgating", max_steps=7, init_density=0.5)):
        for k in range(3):
            a = jax.vmap(env.action_space(p).sample)(jax.random.split(jax.random.PRNGKey(k), 64))
            obs, st, r, done, info = _vstep(jax.random.split(jax.random.PRNGKey(k + 5), 64), st, a, p)
            assert all(space.contains(o) for o in np.asarray(obs))
    assert env.action_space(None).n == 5 and space.shape == (12,) and (space.low, space.high) == (0.0, 1.0)


@pytest.mark.parametrize("bad", [float("nan"), 9, 1, 2.5, "5", True])
def test_grid_bad_n_lanes(bad):
    with pytest.raises(ParameterError, match="n_lanes"):
        GridEnv(bad)


@pytest.mark.parametrize("kw,name", [({"max_steps": 0}, "max_steps"), ({"max_steps": float("nan")}, "max_steps"),
                                     ({"max_steps": 2.5}, "max_steps"), ({"style": "fast"}, "style"),
                                     ({"init_density": 1.5}, "init_density"), ({"kappa_period": 0}, "kappa_period")])
def test_grid_bad_params(kw, name):
    with pytest.raises(ParameterError, match=name):
        GridEnv(5).make_params(**kw)


def test_sim_env_bad_input():
    with pytest.raises(ParameterError, match="scenario"):
        SimEnv("nowhere")
    with pytest.raises(ParameterError, match="n_vehicles"):
        SimEnv("sparse", n_vehicles=float("nan"))
    with pytest.raises(ParameterError, match="n_lanes"):
        SimEnv("sparse", n_vehicles=4, n_lanes=7)


@pytest.mark.slow
def test_sim_env_bad_params():
    env = SimEnv("sparse", n_vehicles=4)
    for kw, name in (({"max_steps": 0}, "max_steps"), ({"collision_penalty": float("nan")}, "collision_penalty"),
                     ({"style": ""}, "style")):
        with pytest.raises(ParameterError, match=name):
            env.make_params(**kw)


@pytest.mark.slow
def test_sim_env_reset():
    env = SimEnv("sparse", n_vehicles=4)
    p = env.default_params
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(1), p)
    assert obs.shape == (13,) and env.observation_space(p).contains(np.asarray(obs))
    assert bool(st.sim.valid[0]) and int(st.step) == 0
    np.testing.assert_allclose(float(obs[12]), float(st.sim.x[0, 0]) / float(p.sim.hv_v_max), rtol=1e-6)
    lane = int(st.sim.lane[0])
    assert float(obs[8]) == lane / 4


@pytest.mark.slow
def test_sim_env_rewards_executed_action_and_time_limit():
    env = SimEnv("fig14-brake", n_vehicles=6)
    p = env.make_params(max_steps=2)
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(1), p)
    step_env = jax.jit(chex.assert_max_traces(env.step_env, n=1))
    # HV in lane 1 with a truck beside it on the right: a right turn is vetoed, maintain is executed
    assert float(obs[4]) == 1.0  # R occupied
    obs, st, r, term, info = step_env(jax.random.PRNGKey(0), st, jnp.int32(4), p)
    assert int(info["executed_action"]) == 0
    # reward of maintain (w = 0, tailgate weight 0 in w1), not of the requested right turn (-0.05 - 0.15)
    assert float(r) == 0.0 and not bool(info["accident"])
    assert not bool(term) and not bool(info["truncated"])
    obs, st, r, term, info = step_env(jax.random.PRNGKey(1), st, jnp.int32(0), p)
    assert bool(info["truncated"]) and not bool(term) and int(st.step) == 2
    assert env.observation_space(p).contains(np.asarray(obs))
