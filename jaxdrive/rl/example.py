"""The RL example: PPO (jaxdrive.rl.ppo, gymnax API only) on GridEnv and SimEnv, and on GridEnv the
comparison with the exact solution's policy (mdp.solve, value iteration) on the same evaluation episodes.

Evaluation episodes: ``n_episodes`` keys from ``eval_seed``; each runs ``step_env`` (no auto-reset) for
the episode's ``max_steps`` steps, summing rewards until the first termination or truncation. Both policies
see the same keys, so the same initial states and, while their actions agree, the same traffic.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import files, mdp
from jaxdrive.env import GridEnv, SimEnv
from jaxdrive.rl import ppo

GRID_CONFIG = dict(lr=1e-3, num_envs=64, num_steps=128, total_timesteps=1_000_000, update_epochs=4,
                   num_minibatches=4, gamma=0.99, ent_coef=0.01, hidden=64)
QUICK_GRID_CONFIG = {**GRID_CONFIG, "total_timesteps": 600_000}
SIM_CONFIG = dict(lr=1e-3, num_envs=8, num_steps=16, total_timesteps=8 * 16 * 4, update_epochs=2,
                  num_minibatches=2, hidden=32)


def evaluate(env, params, act, key, n_episodes: int, n_steps: int):
    """Mean and per-episode undiscounted return of ``act(obs, state) -> action`` over fixed episode keys."""

    def episode(k):
        k0, k1 = jax.random.split(k)
        obs, st = env.reset(k0, params)

        def body(carry, kk):
            obs, st, ret, alive = carry
            obs2, st2, r, term, info = env.step_env(kk, st, act(obs, st), params)
            ret = ret + jnp.where(alive, r, 0.0)
            alive = alive & ~term & ~info["truncated"]
            return (obs2, st2, ret, alive), None

        (_, _, ret, _), _ = jax.lax.scan(body, (obs, st, jnp.float32(0.0), jnp.bool_(True)),
                                         jax.random.split(k1, n_steps))
        return ret

    rets = jax.jit(jax.vmap(episode))(jax.random.split(key, n_episodes))
    return float(jnp.mean(rets)), np.asarray(rets)


def exact_policy_act(env, params, style="overtaking"):
    """``act(obs, state)`` of the exact solution's greedy policy (mdp.solve) indexed by the full state."""
    pol = jnp.asarray(mdp.solve(style, n_lanes=env.n_lanes).policy.reshape(-1))
    return lambda obs, st: pol[env.state_index(st, params)]


def ppo_act(net_params):
    return lambda obs, st: ppo.greedy_action(net_params, obs.reshape(-1))


def train_grid(seed=0, quick=False, n_eval=256, config=None, style="overtaking", n_lanes=5):
    """PPO on GridEnv → dict with the learning curve and the PPO vs exact-policy evaluation returns."""
    env = GridEnv(n_lanes)
    params = env.make_params(style=style)
    cfg = config or (QUICK_GRID_CONFIG if quick else GRID_CONFIG)
    t0 = time.perf_counter()
    out = jax.block_until_ready(jax.jit(ppo.make_train(cfg, env, params))(jax.random.PRNGKey(seed)))
    wall = time.perf_counter() - t0
    k_eval = jax.random.PRNGKey(10_000 + seed)
    n_steps = int(params.episode_len)
    r_ppo, _ = evaluate(env, params, ppo_act(out["params"]), k_eval, n_eval, n_steps)
    r_exact, _ = evaluate(env, params, exact_policy_act(env, params, style), k_eval, n_eval, n_steps)
    r_random, _ = evaluate(env, params, lambda o, s: jnp.int32(0), k_eval, n_eval, n_steps)
    curve = np.asarray(out["metrics"]["episode_return"])
    steps_per_update = int(cfg["num_envs"]) * int(cfg["num_steps"])
    return {"env": "GridEnv", "style": style, "n_lanes": n_lanes, "config": cfg, "train_seconds": wall,
            "timesteps": steps_per_update * len(curve), "curve_timesteps": (np.arange(1, len(curve) + 1)
                                                                            * steps_per_update).tolist(),
            "curve_return": [None if not np.isfinite(x) else float(x) for x in curve],
            "eval_episodes": n_eval, "eval_return_ppo": r_ppo, "eval_return_exact": r_exact,
            "eval_return_maintain": r_random, "ratio_to_exact": r_ppo / r_exact if r_exact else float("nan"),
            "net_params": out["params"]}


def train_sim(seed=0, scenario="sparse", n_vehicles=4, config=None):
    """A short PPO run on SimEnv (the same algorithm, unchanged) → dict with its learning curve."""
    env = SimEnv(scenario, n_vehicles=n_vehicles)
    params = env.make_params(max_steps=8)
    cfg = config or SIM_CONFIG
    t0 = time.perf_counter()
    out = jax.block_until_ready(jax.jit(ppo.make_train(cfg, env, params))(jax.random.PRNGKey(seed)))
    curve = np.asarray(out["metrics"]["episode_return"])
    return {"env": "SimEnv", "scenario": scenario, "n_vehicles": n_vehicles, "config": cfg,
            "train_seconds": time.perf_counter() - t0,
            "curve_return": [None if not np.isfinite(x) else float(x) for x in curve]}


def demo_step(out_dir: Path, quick: bool) -> dict:
    """Demo step: PPO on GridEnv vs the exact policy → ``ppo_curve.png`` + ``ppo.json`` in ``out_dir``."""
    out_dir = files.check_output_path("out_dir", out_dir, kind="dir")
    res = train_grid(quick=quick)
    res.pop("net_params")
    import matplotlib  # slow to import: only for the figure

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    x = np.asarray(res["curve_timesteps"]) / 1e3
    y = np.asarray([np.nan if v is None else v for v in res["curve_return"]], float)
    ax.plot(x, y, label="PPO (mean return of training episodes)")
    ax.axhline(res["eval_return_exact"], color="k", ls="--", label=f"exact policy: {res['eval_return_exact']:.2f}")
    ax.axhline(0.9 * res["eval_return_exact"], color="grey", ls=":", label="90% of exact")
    ax.plot([x[-1]], [res["eval_return_ppo"]], "o", color="C3",
            label=f"PPO greedy (eval): {res['eval_return_ppo']:.2f}")
    ax.set_xlabel("environment steps [10³]")
    ax.set_ylabel("episode return")
    ax.set_title(f"PPO on GridEnv ({res['style']}, {res['n_lanes']} lanes, {res['eval_episodes']} eval episodes)")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    files.save_figure(fig, out_dir / "ppo_curve.png")
    plt.close(fig)
    files.write_json(out_dir / "ppo.json", files.to_jsonable(res))
    return {"figure": str(out_dir / "ppo_curve.png"), "json": str(out_dir / "ppo.json"),
            **{k: res[k] for k in ("eval_return_ppo", "eval_return_exact", "ratio_to_exact", "train_seconds",
                                   "timesteps")}}
