"""PPO (jaxdrive.rl.ppo, gymnax API only): a small run on GridEnv improves its return; evaluated against the
exact solution's policy (mdp.solve) on the same episodes (slow); the same algorithm runs on SimEnv (slow)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive.env import GridEnv
from jaxdrive.rl import example, ppo

SMALL = dict(lr=3e-3, num_envs=32, num_steps=32, total_timesteps=32 * 32 * 12, update_epochs=2,
             num_minibatches=2, hidden=32, anneal_lr=False)


@pytest.mark.slow  # make test-all: a PPO training run
def test_small_ppo_run_improves_return():
    env = GridEnv(5)
    p = env.default_params
    out = jax.jit(ppo.make_train(SMALL, env, p))(jax.random.PRNGKey(0))
    curve = np.asarray(out["metrics"]["episode_return"])
    assert curve.shape == (12,) and np.all(np.isfinite(curve))
    assert curve[-3:].mean() > curve[:3].mean() + 0.1


def test_make_train_refuses_unknown_keys():
    with pytest.raises(KeyError, match="learning_rate"):
        ppo.make_train({"learning_rate": 1e-3}, GridEnv(5), GridEnv(5).default_params)


@pytest.mark.slow
def test_evaluate_matches_a_python_loop():
    env = GridEnv(3)
    p = env.make_params(max_steps=6)
    act = lambda obs, st: jnp.where(obs[1] > 0, 0, 1)  # accelerate unless FC is occupied
    key = jax.random.PRNGKey(4)
    mean, rets = example.evaluate(env, p, act, key, 4, 6)
    reset, step = jax.jit(env.reset), jax.jit(lambda k, s, o: env.step_env(k, s, act(o, s), p))
    for i, k in enumerate(jax.random.split(key, 4)):
        k0, k1 = jax.random.split(k)
        obs, st = reset(k0, p)
        total = 0.0
        for kk in jax.random.split(k1, 6):
            obs, st, r, term, info = step(kk, st, obs)
            total += float(r)
            if bool(term) or bool(info["truncated"]):
                break
        assert rets[i] == pytest.approx(total, abs=1e-6)
    assert mean == pytest.approx(float(np.mean(rets)), abs=1e-6)


@pytest.mark.slow
def test_ppo_reaches_90_percent_of_exact_policy():
    res = example.train_grid(quick=True, n_eval=128)
    assert res["eval_return_exact"] > 1.0
    assert res["eval_return_ppo"] >= 0.9 * res["eval_return_exact"], res


@pytest.mark.slow
def test_ppo_runs_on_sim_env():
    res = example.train_sim()
    assert len(res["curve_return"]) == 4
