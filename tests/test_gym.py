"""gymnasium adapters: registered ids, check_env and the passive checker without warnings, terminated vs
truncated with the episode's own last observation, accepted action types, no recompilation for a second
instance, the vector env's NEXT_STEP autoreset against gymnasium's SyncVectorEnv, SB3's checker."""

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from test_env import ref_obs  # noqa: E402

import jaxdrive.gym as jg  # noqa: E402  (registers the ids)
from jaxdrive.errors import ParameterError  # noqa: E402


@pytest.fixture(autouse=True)
def warnings_are_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def test_check_env_and_passive_checker():
    from gymnasium.utils.env_checker import check_env

    # five lanes, as the other tests here: their compiled programs are reused
    env = gymnasium.make("jaxdrive/Grid-v0", render_mode="rgb_array", config={"n_lanes": 5})
    check_env(env.unwrapped)
    env = gymnasium.make("jaxdrive/Grid-v0", n_lanes=5)  # passive checker wraps it
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info == {}
    for _ in range(5):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and isinstance(r, float)
        if term or trunc:
            env.reset()
    img = gymnasium.make("jaxdrive/Grid-v0", render_mode="rgb_array", n_lanes=5)
    img.reset(seed=1)
    frame = img.render()
    assert frame.dtype == np.uint8 and frame.shape == (5 * 32, 5 * 32, 3)


def test_config_errors():
    with pytest.raises(ParameterError, match="config"):
        gymnasium.make("jaxdrive/Grid-v0", config={"lanes": 4})
    with pytest.raises(ParameterError, match="n_lanes"):
        gymnasium.make("jaxdrive/Grid-v0", n_lanes=float("nan"))
    with pytest.raises(ParameterError, match="max_steps"):
        gymnasium.make("jaxdrive/Grid-v0", max_steps=0)
    with pytest.raises(ParameterError, match="render_mode"):
        gymnasium.make("jaxdrive/Grid-v0", render_mode="ascii")


def test_time_limit_is_truncation_with_last_observation():
    env = gymnasium.make("jaxdrive/Grid-v0", max_steps=4)
    env.reset(seed=3)
    for k in range(4):
        obs, r, term, trunc, info = env.step(0)  # maintain: always safe
        assert term is False and trunc is (k == 3)
    st = env.unwrapped.state
    assert int(st.t) == 4  # the episode's last state, not a hidden reset
    np.testing.assert_array_equal(obs, ref_obs(st.occ, st.lane, st.t, st.phase, 5))


def test_unsafe_action_terminates_with_last_observation():
    env = gymnasium.make("jaxdrive/Grid-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(500):  # maintain until the HV is on the left edge or has a TV in FC
        if obs[8] == 0.0 or obs[1] == 1.0:
            break
        obs, _, term, trunc, _ = env.step(0)
        if term or trunc:
            obs, _ = env.reset()
    t0 = int(env.unwrapped.state.t)
    action, expect = (3, -0.05 - 0.15) if obs[8] == 0.0 else (1, 0.075 - 0.15)  # Table III w1 + accident
    obs, r, term, trunc, info = env.step(action)
    assert term is True and trunc is False and info["accident"] is True
    assert r == pytest.approx(expect, abs=1e-7)
    st = env.unwrapped.state
    assert int(st.t) == t0 + 1
    np.testing.assert_array_equal(obs, ref_obs(st.occ, st.lane, st.t, st.phase, 5))


@pytest.mark.parametrize("action", [1, np.int64(1), np.int32(1), np.array(1), np.array([1]), np.array([1], np.uint8)])
def test_action_types_accepted(action):
    a, b = gymnasium.make("jaxdrive/Grid-v0"), gymnasium.make("jaxdrive/Grid-v0")
    a.reset(seed=5)
    b.reset(seed=5)
    oa, ra, *_ = a.step(action)
    ob, rb, *_ = b.step(1)
    np.testing.assert_array_equal(oa, ob)
    assert ra == rb


@pytest.mark.parametrize("action", [5, -1, 1.0, np.array([1, 2]), np.array([[1]]), "1", True])
def test_bad_actions_refused(action):
    env = jg.make_grid()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_second_instance_does_not_compile_again():
    a = jg.make_grid()
    a.reset(seed=0)
    a.step(0)
    fns = jg.compiled(a.env)
    sizes = fns.reset._cache_size(), fns.step._cache_size()
    b = gymnasium.make("jaxdrive/Grid-v0", max_steps=17, style="tailgating")  # other values only
    b.reset(seed=1)
    b.step(np.array([2]))
    b.step(np.int64(4))
    assert jg.compiled(b.unwrapped.env) is fns
    assert (fns.reset._cache_size(), fns.step._cache_size()) == sizes


def test_vector_env_matches_sync_vector_env():
    n = 5
    vec = gymnasium.make_vec("jaxdrive/Grid-v0", num_envs=n, max_steps=6)
    assert isinstance(vec, jg.JaxdriveVectorEnv)
    assert vec.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    sync = gymnasium.make_vec("jaxdrive/Grid-v0", num_envs=n, vectorization_mode="sync", max_steps=6)
    assert sync.metadata["autoreset_mode"] == vec.metadata["autoreset_mode"]
    o1, _ = vec.reset(seed=11)
    o2, _ = sync.reset(seed=11)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    n_term = n_trunc = autoresets = 0
    prev_done = np.zeros(n, bool)
    for _ in range(40):
        a = rng.integers(0, 5, n)
        r1 = vec.step(a)
        r2 = sync.step(a)
        np.testing.assert_array_equal(r1[0], r2[0])
        for x, y in zip(r1[1:4], r2[1:4]):
            np.testing.assert_array_equal(x, y)
        assert r1[1].dtype == np.float64 and r1[2].dtype == np.bool_
        # NEXT_STEP: the step after an episode ended is a reset (reward 0, not done, action ignored)
        assert np.all(r1[1][prev_done] == 0.0) and not np.any((r1[2] | r1[3])[prev_done])
        np.testing.assert_array_equal(r1[4]["executed_action"][~prev_done], a[~prev_done])
        autoresets += prev_done.sum()
        prev_done = r1[2] | r1[3]
        n_term += r1[2].sum()
        n_trunc += r1[3].sum()
    assert n_term > 0 and n_trunc > 0 and autoresets >= n_term + n_trunc - n
    vec.close()
    sync.close()


def test_vector_env_reset_mask_and_bad_actions():
    vec = jg.make_grid_vec(num_envs=5)  # the batch size of the test above: its compiled programs
    o, _ = vec.reset(seed=0)
    o_b, _ = vec.reset(options={"reset_mask": np.array([False, True, False, False, False])})
    np.testing.assert_array_equal(o_b[[0, 2, 3, 4]], o[[0, 2, 3, 4]])
    with pytest.raises(ValueError, match="actions"):
        vec.step(np.zeros(4, int))
    with pytest.raises(ValueError, match="actions"):
        vec.step(np.full(5, 5))


def test_sb3_check_env():
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env

    check_env(gymnasium.make("jaxdrive/Grid-v0").unwrapped, warn=True)
    model = sb3.DQN("MlpPolicy", gymnasium.make("jaxdrive/Grid-v0", max_steps=20), learning_starts=50, seed=0)
    model.learn(200)  # SB3 drives the env through reset/step with its own action arrays
    a, _ = model.predict(np.zeros(12, np.float32), deterministic=True)
    assert 0 <= int(a) < 5


@pytest.mark.slow
def test_highway_env_check_env_and_time_limit():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("jaxdrive/Highway-v0", config={"scenario": "sparse", "n_vehicles": 4, "max_steps": 2},
                         render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    _, _, term, trunc, info = env.step(np.array([1]))
    assert (term, trunc) == (False, False) and info["executed_action"] in (0, 1)
    obs, _, term, trunc, _ = env.step(0)
    assert trunc is True and term is False and env.observation_space.contains(obs)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3


@pytest.mark.slow
def test_highway_vector_env_matches_sync():
    kw = dict(scenario="sparse", n_vehicles=4, max_steps=2)
    vec = gymnasium.make_vec("jaxdrive/Highway-v0", num_envs=2, **kw)
    sync = gymnasium.make_vec("jaxdrive/Highway-v0", num_envs=2, vectorization_mode="sync", **kw)
    np.testing.assert_array_equal(vec.reset(seed=4)[0], sync.reset(seed=4)[0])
    for a in ([1, 3], [0, 2], [4, 1]):  # the third step autoresets both copies (time limit 2)
        r1, r2 = vec.step(np.array(a)), sync.step(np.array(a))
        for x, y in zip(r1[:4], r2[:4]):  # same key => bit-identical, batched or not
            np.testing.assert_array_equal(x, y)
    assert not np.any(r1[3]) and np.all(r1[1] == 0.0)


@pytest.mark.slow
def test_highway_staged_step_matches_one_program():
    import jax

    from jaxdrive import xla_options

    env = gymnasium.make("jaxdrive/Highway-v0", scenario="sparse", n_vehicles=4).unwrapped
    fns = jg.compiled(env.env)
    assert isinstance(fns.step, jg.StagedStep)
    one = jax.jit(lambda k, st, a, p: env.env.step_env(k, st, a, p),  # decide, blocks, finish in one program
                  **xla_options.jit_kwargs(xla_options.SINGLE_ENV))
    env.reset(seed=2)
    k, st = jax.random.PRNGKey(5), env.state
    for a in (3, 1, 0, 4):
        _, sub = jax.random.split(k)
        ref = one(sub, st, np.int32(a), env.params)
        k, obs, st, r, term, trunc, info = fns.step(k, st, np.int32(a), env.params)
        for x, y in zip(jax.tree.leaves((obs, st, r, term, info)), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(x, y)
        assert trunc == info["truncated"]
    assert [f._cache_size() for f in fns.step.stages] == [1, 1, 1]  # the parallel compile was the calls' compile
