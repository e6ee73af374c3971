"""Environment steps/s of the gymnasium vector env (impl "jax": jaxdrive.gym.JaxdriveVectorEnv, N copies of
GridEnv in one vmapped jitted step) against gymnasium.vector.SyncVectorEnv of the same N single-instance
jaxdrive envs (impl "gymnasium-sync"), N = 8, 64, 1024, same run, random actions, autoreset (NEXT_STEP) on.

Also the per-step overhead of the single-instance wrapper (``single_step_overhead_ms``): wall time of
``JaxdriveEnv.step`` (action check, key split inside the jitted step, one device_get, Python conversions)
minus the bare jitted ``step_env`` call on the same state (blocked), median over many steps.
Compile time reported separately (``compile_s`` per row and ``compile_seconds``: first reset + step of each impl),
and ``first_step_seconds``: gymnasium.make + reset + first step of Grid-v0 and Highway-v0 in a fresh process,
cold (empty compilation cache) and warm (the cache the cold run wrote; jaxdrive.cache).

    python experiments/bench/vector_env.py [--quick] [--json]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from harness import emit, quick_json_args, result


def steps_per_s(envs, n, n_steps, rng):
    t0 = time.perf_counter()
    envs.reset(seed=0)
    envs.step(rng.integers(0, 5, n))  # compile / warm-up
    compile_s = time.perf_counter() - t0
    acts = rng.integers(0, 5, (n_steps, n))
    t0 = time.perf_counter()
    for a in acts:
        envs.step(a)
    return n * n_steps / (time.perf_counter() - t0), compile_s


_FIRST = """
import json, time; t0 = time.perf_counter()
import gymnasium, jaxdrive.gym
env = gymnasium.make({env_id!r}); t1 = time.perf_counter()
env.reset(seed=0); t2 = time.perf_counter()
env.step(0); t3 = time.perf_counter()
print(json.dumps({{"make_s": t1 - t0, "reset_s": t2 - t1, "first_step_s": t3 - t2}}))
"""


def first_step_seconds(env_id):
    """{cold, warm}: make / reset / first-step seconds of ``env_id`` in fresh processes sharing a new cache."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "JAXDRIVE_COMPILATION_CACHE": cache}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        for run in ("cold", "warm"):
            p = subprocess.run([sys.executable, "-c", _FIRST.format(env_id=env_id)], env=env, capture_output=True,
                               text=True, check=True)
            out[run] = {k: round(v, 2) for k, v in json.loads(p.stdout.strip().splitlines()[-1]).items()}
    return out


def single_overhead_ms(n_steps):
    import jax

    import jaxdrive.gym as jg

    env = jg.make_grid()
    env.reset(seed=0)
    fns = jg.compiled(env.env)
    bare = jax.jit(env.env.step_env)
    key, st, p, a = jax.random.PRNGKey(0), env.state, env.params, np.int32(0)
    jax.block_until_ready(bare(key, st, a, p))
    env.step(0)
    t_wrap, t_bare = [], []
    for _ in range(n_steps):
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(0)
        t_wrap.append(time.perf_counter() - t0)
        if term or trunc:
            env.reset()
        t0 = time.perf_counter()
        jax.block_until_ready(bare(key, st, a, p))
        t_bare.append(time.perf_counter() - t0)
    del fns
    w, b = float(np.median(t_wrap)) * 1e3, float(np.median(t_bare)) * 1e3
    return w, b


def main(argv=None):
    args = quick_json_args(__doc__, argv)
    import gymnasium

    import jaxdrive.gym as jg

    say = sys.stderr if args.json else sys.stdout
    sizes = (8, 64) if args.quick else (8, 64, 1024)
    rng = np.random.default_rng(0)
    out, compile_s = [], {}
    for n in sizes:
        vec = jg.make_grid_vec(num_envs=n)
        rate, c = steps_per_s(vec, n, 50 if args.quick else 200, rng)
        compile_s[f"jax_{n}"] = round(c, 3)
        out.append(result("jax", n, rate, compile_s=c))
        sync = gymnasium.vector.SyncVectorEnv([jg.make_grid for _ in range(n)])
        k = max(10, (400 if args.quick else 4000) // n)
        rate, c = steps_per_s(sync, n, k, rng)
        compile_s[f"gymnasium-sync_{n}"] = round(c, 3)
        out.append(result("gymnasium-sync", n, rate, compile_s=c))
        print(f"N={n}: jax {out[-2]['per_s']:.4g} steps/s, gymnasium-sync {out[-1]['per_s']:.4g} steps/s "
              f"({out[-2]['per_s'] / out[-1]['per_s']:.1f}x)", file=say)
    wrap_ms, bare_ms = single_overhead_ms(300 if args.quick else 2000)
    print(f"single env step {wrap_ms:.3f} ms, bare jitted step_env {bare_ms:.3f} ms -> overhead "
          f"{wrap_ms - bare_ms:.3f} ms", file=say)
    first = {e: first_step_seconds(e) for e in ("jaxdrive/Grid-v0", "jaxdrive/Highway-v0")}
    for e, r in first.items():
        print(f"{e}: first step {r['cold']['first_step_s']:.2f} s cold, {r['warm']['first_step_s']:.2f} s with the "
              f"cache (make {r['cold']['make_s']:.2f} / {r['warm']['make_s']:.2f} s, reset "
              f"{r['cold']['reset_s']:.2f} / {r['warm']['reset_s']:.2f} s)", file=say)
    ratios = {str(n): next(r["per_s"] for r in out if r["impl"] == "jax" and r["n"] == n)
              / next(r["per_s"] for r in out if r["impl"] == "gymnasium-sync" and r["n"] == n) for n in sizes}
    return emit("steps", out, args.json, issue=9, bench="vector_env", env="jaxdrive/Grid-v0",
                ratio_vs_sync=ratios, single_step_ms=wrap_ms, bare_step_ms=bare_ms,
                single_step_overhead_ms=wrap_ms - bare_ms, compile_seconds=compile_s,
                first_step_seconds=first)


if __name__ == "__main__":
    main()
