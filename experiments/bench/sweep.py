"""Learners trained and certified per second: `jaxdrive sweep` (one vmapped compiled call per chunk) vs a
Python loop over `mdp.train` on the same configurations, in the same run (issue 12).

* ``jax`` n = 256: 256 learners × 1500 steps × 1024 rollouts (3.9·10^8 transitions), wall time including
  compile, batched value iteration, certification, learning curves and the output tables (``wall_seconds``);
  its aggregate transitions/s is compared with one large learner (N = 16384 rollouts, compile excluded).
* ``jax`` n = 64 and ``train-loop`` n = 64: the same 64 configurations (8 style mixes × 8 α), each
  1500 × 1024, the loop calling ``mdp.train`` (training + exact solve + evaluation) once per configuration.

    python experiments/bench/sweep.py [--quick] [--json] [--host-devices K]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from jaxdrive.benchmark import emit, result, time_call


def _spec(n_mix, n_alpha, n_seed, steps, envs):
    axes = {"mix": {"styles": ["overtaking", "tailgating"], "grid": [0, 1], "num": n_mix},
            "alpha": {"grid": [0.3, 0.9], "num": n_alpha}}
    if n_seed > 1:
        axes["seed"] = {"range": [0, n_seed]}
    return {"style": "overtaking", "steps": steps, "envs": envs, "axes": axes}


def _single_learner_rate(quick):
    import jax
    from jaxdrive.kernels import qlearning as QL

    from jaxdrive import mdp

    n_env, k = (4096, 20) if quick else (16384, 100)
    params = mdp.make_params(np.asarray(mdp.STYLES["overtaking"]))
    st = QL.init_learner(jax.random.key(0), n_env, params, 5)
    f = jax.jit(lambda s, p: QL.train_steps(s, p, k, 5))
    return n_env * k / time_call(f, st, params, repeats=2)


def _run_sweep(spec, tmp, name):
    from jaxdrive import sweep

    t0 = time.perf_counter()
    s = sweep.run_sweep(spec, os.path.join(tmp, name), progress=False)
    return time.perf_counter() - t0, s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--host-devices", type=int, default=os.cpu_count() or 1,
                    help="split the host into K XLA devices as `jaxdrive sweep` does (default: one per core; "
                         "re-runs itself with XLA_FLAGS set)")
    args = ap.parse_args(argv)
    if args.host_devices > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
               + f" --xla_force_host_platform_device_count={args.host_devices}"}
        return subprocess.run([sys.executable, os.path.abspath(__file__), *(argv or sys.argv[1:])], env=env).returncode
    import jax

    from jaxdrive import mdp, sweep

    say = sys.stderr if args.json else sys.stdout
    steps, envs = (300, 256) if args.quick else (1500, 1024)
    n_big = (4, 4, 2) if args.quick else (8, 8, 4)  # mix × alpha × seeds = 32 / 256 learners
    n_cmp = (2, 4) if args.quick else (8, 8)  # 8 / 64 configurations
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        # the 256-learner run first, so that its compile is not warmed by the others
        wall, s = _run_sweep(_spec(*n_big, steps, envs), tmp, "big")
        n = s["n_learners"]
        agg = s["transitions"] / wall
        out.append(result("jax", n, n / wall, wall_seconds=round(wall, 2), transitions=s["transitions"],
                          transitions_per_s=agg, devices=s["devices"], chunks=s["chunks"]))
        print(f"sweep of {n} learners: {wall:.1f} s incl. compile, {agg:.3g} transitions/s aggregate", file=say)
        spec = sweep.load_spec(_spec(*n_cmp, 1, steps, envs))
        wall_j, s2 = _run_sweep(spec, tmp, "cmp")
        m = s2["n_learners"]
        out.append(result("jax", m, m / wall_j, wall_seconds=round(wall_j, 2), devices=s2["devices"]))
        cfg = sweep.learner_configs(spec, np.arange(m))
        t0 = time.perf_counter()
        for i in range(m):
            mdp.train("overtaking", steps=steps, envs=envs, seed=int(cfg["seed"][i]),
                      weights=cfg["weights"][i].tolist(), alpha=float(cfg["alpha"][i]), progress=False)
        wall_l = time.perf_counter() - t0
        out.append(result("train-loop", m, m / wall_l, wall_seconds=round(wall_l, 2)))
    single = _single_learner_rate(args.quick)
    ratio = wall_l / wall_j
    print(f"{m} configurations: sweep {wall_j:.1f} s vs loop over mdp.train {wall_l:.1f} s = {ratio:.1f}×; "
          f"aggregate {agg:.3g} vs single large learner {single:.3g} transitions/s ({agg / single:.2f})", file=say)
    return emit("learners", out, args.json, issue=12, bench="sweep", wall_seconds=out[0]["wall_seconds"],
                n_learners=n, speedup_vs_train_loop=ratio, aggregate_transitions_per_s=agg,
                single_learner_transitions_per_s=single, aggregate_over_single=agg / single,
                devices=len(jax.devices()))


if __name__ == "__main__":
    main()
