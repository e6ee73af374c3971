"""Environment steps/s of the gymnasium vector env (impl "jax": jaxdrive.gym.JaxdriveVectorEnv, N copies of
GridEnv in one vmapped jitted step) against gymnasium.vector.SyncVectorEnv of the same N single-instance
jaxdrive envs (impl "gymnasium-sync"), N = 8, 64, 1024, same run, random actions, autoreset (NEXT_STEP) on.

Also the per-step overhead of the single-instance wrapper (``single_step_overhead_ms``): wall time of
``JaxdriveEnv.step`` (action check, key split inside the jitted step, one device_get, Python conversions)
minus the bare jitted ``step_env`` call on the same state (blocked), median over many steps.
Compile time reported separately (``compile_seconds``: first reset + step of each impl).

    python experiments/bench/vector_env.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from jaxdrive.benchmark import emit, result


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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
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
        out.append(result("jax", n, rate))
        sync = gymnasium.vector.SyncVectorEnv([jg.make_grid for _ in range(n)])
        k = max(10, (400 if args.quick else 4000) // n)
        rate, c = steps_per_s(sync, n, k, rng)
        compile_s[f"gymnasium-sync_{n}"] = round(c, 3)
        out.append(result("gymnasium-sync", n, rate))
        print(f"N={n}: jax {out[-2]['per_s']:.4g} steps/s, gymnasium-sync {out[-1]['per_s']:.4g} steps/s "
              f"({out[-2]['per_s'] / out[-1]['per_s']:.1f}x)", file=say)
    wrap_ms, bare_ms = single_overhead_ms(300 if args.quick else 2000)
    print(f"single env step {wrap_ms:.3f} ms, bare jitted step_env {bare_ms:.3f} ms -> overhead "
          f"{wrap_ms - bare_ms:.3f} ms", file=say)
    ratios = {str(n): next(r["per_s"] for r in out if r["impl"] == "jax" and r["n"] == n)
              / next(r["per_s"] for r in out if r["impl"] == "gymnasium-sync" and r["n"] == n) for n in sizes}
    return emit("steps", out, args.json, issue=9, bench="vector_env", env="jaxdrive/Grid-v0",
                ratio_vs_sync=ratios, single_step_ms=wrap_ms, bare_step_ms=bare_ms,
                single_step_overhead_ms=wrap_ms - bare_ms, compile_seconds=compile_s)


if __name__ == "__main__":
    main()
