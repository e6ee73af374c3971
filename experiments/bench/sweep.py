"""Learners trained and certified per second: `jaxdrive sweep` (per chunk one vmapped training call, then its
evaluation beside the next chunk's training) vs a Python loop over `mdp.train` on the same configurations, in
the same run.

* ``jax`` n = 256: 256 learners (8 style mixes × 8 α × 4 seeds) × 1500 steps × 1024 rollouts
  (3.9·10^8 transitions), wall time including compile, batched value iteration, certification, learning curves
  and the output tables: ``wall_seconds``. Its aggregate transitions/s is compared with one large learner
  (N = 16384 rollouts on one device, compile excluded, timed right before and right after the sweep: their
  mean, ``single_learner_before_after`` both): ``rate_vs_one_learner`` (the sweep's transitions over
  its whole wall time, compile included), ``rate_vs_one_learner_excluding_compile`` and
  ``rate_vs_one_learner_per_cpu_second`` (transitions per process CPU second, less sensitive to a shared CPU).
  ``time_split``: shares of the sweep's wall time spent compiling (the training program; the evaluation
  program compiles beside it and beside the first chunk's training, waiting for it is booked as compile), in
  the training programs ("learning"), waiting for the exact solves, the evaluations (learning-curve points,
  agreement, predicates) and the closed loop ("certification"; all overlap training except the first solve
  and the last evaluation), writing (chunk checkpoints overlapped, then policies and tables) and the rest
  ("other").
* ``jax`` n = 64 and ``train-loop`` n = 64: the same 64 configurations (8 mixes × 8 α, 1500 × 1024 each), the
  loop calling ``mdp.train`` (training + exact solve + evaluation) once per configuration. Both compile-free
  (the sweep reuses the n = 256 run's compiled chunk, the loop is warmed by one untimed call); the compile
  times are reported separately (``compile_seconds``).
* ``cpu_seconds``: process CPU time of each timed part (wall time is inflated when the CPU is shared).

    python experiments/bench/sweep.py [--quick] [--json] [--host-devices K]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np
from harness import emit, result, time_call
from jaxdrive.kernels import qlearning as QL

from jaxdrive import mdp
from jaxdrive.workflows import sweep

CHUNK = {False: 64, True: 8}  # learners per compiled call in both sweeps (one compile), by --quick


def _cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def bench_spec(n_mix, n_alpha, n_seed, steps, envs, chunk):
    axes = {"mix": {"styles": ["overtaking", "tailgating"], "grid": [0, 1], "num": n_mix},
            "alpha": {"grid": [0.3, 0.9], "num": n_alpha}}
    if n_seed > 1:
        axes["seed"] = {"range": [0, n_seed]}
    return {"style": "overtaking", "steps": steps, "envs": envs, "chunk": chunk, "axes": axes}


def _single_learner(quick):
    """A timer of one large learner (compiled here): each call returns its (wall, CPU) transitions/s, best of 2."""
    n_env, k = (4096, 20) if quick else (16384, 100)
    params = mdp.make_params(np.asarray(mdp.STYLES["overtaking"]))
    st = QL.init_learner(jax.random.key(0), n_env, params, 5)
    f = jax.jit(lambda s, p: QL.train_steps(s, p, k, 5)).lower(st, params).compile()

    def rates():
        wall = time_call(f, st, params, repeats=2)
        cpu = min(_timed(lambda: jax.block_until_ready(f(st, params)))[1] for _ in range(2))
        return n_env * k / wall, n_env * k / cpu

    return rates


def _timed(fn):
    t0, c0 = time.perf_counter(), _cpu()
    out = fn()
    return time.perf_counter() - t0, _cpu() - c0, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--host-devices", type=int, default=1,
                    help="split the host into K XLA devices (default 1, as `jaxdrive sweep`: one device whose "
                         "chunks split over host threads; K > 1 shards each chunk over K host devices; "
                         "re-runs itself with XLA_FLAGS set)")
    args = ap.parse_args(argv)
    if not 1 <= args.host_devices <= 1024:
        ap.error(f"--host-devices: must be an integer in [1, 1024], got {args.host_devices}")
    if args.host_devices > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
               + f" --xla_force_host_platform_device_count={args.host_devices}"}
        return subprocess.run([sys.executable, os.path.abspath(__file__), *(argv or sys.argv[1:])], env=env).returncode
    say = sys.stderr if args.json else sys.stdout
    steps, envs = (300, 256) if args.quick else (1500, 1024)
    n_big = (4, 4, 2) if args.quick else (8, 8, 4)  # mix × alpha × seeds = 32 / 256 learners
    n_cmp = (2, 4) if args.quick else (8, 8)  # 8 / 64 configurations
    out = []
    # the reference learner timed right before and right after the sweep: the ratio uses their mean, so a drift
    # of the shared CPU's speed during the run moves numerator and denominator alike
    single_rates = _single_learner(args.quick)
    before = single_rates()
    with tempfile.TemporaryDirectory() as tmp:
        # the 256-learner run first and cold: its wall time includes every compile
        big = bench_spec(*n_big, steps, envs, CHUNK[args.quick])
        wall, cpu, s = _timed(lambda: sweep.run(big, os.path.join(tmp, "big"), progress=False))
        after = single_rates()
        n = s["n_learners"]
        agg = s["transitions"] / wall
        compile_sweep = s["time_seconds"]["compile"]
        out.append(result("jax", n, n / wall, compile_s=compile_sweep, wall_seconds=round(wall, 2),
                          cpu_seconds=round(cpu, 2), transitions=s["transitions"], transitions_per_s=agg,
                          devices=s["devices"],
                          chunks=s["chunks"], includes_compile=True, time_split=s["time_split"]))
        print(f"sweep of {n} learners: {wall:.1f} s incl. compile ({cpu:.1f} CPU s), {agg:.3g} transitions/s",
              file=say)
        spec = sweep.load_spec(bench_spec(*n_cmp, 1, steps, envs, CHUNK[args.quick]))
        wall_j, cpu_j, s2 = _timed(lambda: sweep.run(spec, os.path.join(tmp, "cmp"), progress=False))
        m = s2["n_learners"]
        out.append(result("jax", m, m / wall_j, compile_s=compile_sweep, wall_seconds=round(wall_j, 2),
                          cpu_seconds=round(cpu_j, 2), devices=s2["devices"], includes_compile=False))
    cfg = sweep.learner_configs(spec, np.arange(m))

    def one(i):
        return mdp.train("overtaking", steps=steps, envs=envs, seed=int(cfg["seed"][i]),
                         weights=cfg["weights"][i].tolist(), alpha=float(cfg["alpha"][i]), progress=False)

    cold, _, _ = _timed(lambda: one(0))
    warm1, _, _ = _timed(lambda: one(0))
    wall_l, cpu_l, _ = _timed(lambda: [one(i) for i in range(m)])
    out.append(result("train-loop", m, m / wall_l, compile_s=max(cold - warm1, 0.0), wall_seconds=round(wall_l, 2),
                      cpu_seconds=round(cpu_l, 2), includes_compile=False))
    single, single_cpu = (0.5 * (b + a) for b, a in zip(before, after))
    ratio = wall_l / wall_j
    rate_excl = s["transitions"] / max(wall - compile_sweep, 1e-9)
    print(f"{m} configurations (compile-free): sweep {wall_j:.1f} s vs loop over mdp.train {wall_l:.1f} s = "
          f"{ratio:.1f}× (CPU {cpu_l / max(cpu_j, 1e-9):.1f}×); aggregate {agg:.3g} vs single large learner "
          f"{single:.3g} transitions/s ({agg / single:.2f})", file=say)
    print(f"time split of the {n}-learner sweep: " + ", ".join(f"{k} {v:.1%}" for k, v in s["time_split"].items()),
          file=say)
    return emit("learners", out, args.json, issue=28, bench="sweep", wall_seconds=out[0]["wall_seconds"],
                time_split=s["time_split"], time_seconds=s["time_seconds"], rate_vs_one_learner=agg / single,
                rate_vs_one_learner_excluding_compile=rate_excl / single,
                rate_vs_one_learner_per_cpu_second=(s["transitions"] / cpu) / single_cpu,
                n_learners=n, speedup_vs_train_loop=ratio, speedup_cpu=cpu_l / max(cpu_j, 1e-9),
                aggregate_transitions_per_s=agg, single_learner_transitions_per_s=single,
                aggregate_over_single=agg / single,
                single_learner_before_after={"transitions_per_s": [before[0], after[0]],
                                             "transitions_per_cpu_s": [before[1], after[1]]},
                compile_seconds={"sweep_chunk": compile_sweep, "train_loop_first_call": round(cold - warm1, 2)},
                devices=len(jax.devices()), load_average=os.getloadavg()[0])


if __name__ == "__main__":
    main()
