"""Benchmark: jaxdrive's highway-idm traffic (kinematic level) against SUMO (IDM + LC2013, libsumo, one process
per core) on the same work: vehicle-seconds per second of run time (``per_s``) and over the whole command,
compile and set-up included (``command_per_s``), at 1 / 64 / 1024 / 4096 scenes of jaxdrive against an equal
number of SUMO vehicles, dt 0.1 and 0.05 s. SUMO: one 5-lane ring per process carrying its share of the
vehicles jaxdrive's scenes hold at the start (``n``: the count running in SUMO's timed window) at the scenes'
initial density, every vehicle inserted at t = 0 (SUMO's insertion checks off, then ``--warmup`` seconds
untimed), with the IDM drivers of the batch's first scenes. Needs the optional extra ``peers`` for the SUMO
rows (skipped with a reason without it).

    python experiments/bench/sumo.py --json [--scenes 1,64] [--seconds 60] [--warmup 60]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import harness as benchmark
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import validate_sumo  # noqa: E402  (the ring, drivers and vehicle types of the validation)

from jaxdrive.errors import ParameterError, check_int, check_range, flag_float, flag_int  # noqa: E402
from jaxdrive.scenarios import dist as sd  # noqa: E402
from jaxdrive.scenarios import runs  # noqa: E402

PRESET = "highway-idm"
DRIVER_SETS = 8  # SUMO vehicle-type mixes: the IDM drivers of the batch's first scenes
MIN_RING = 20  # vehicles per SUMO process at least (a smaller batch runs on fewer processes)


def jax_row(scenes, seconds, dt):
    t0 = time.perf_counter()
    spec = runs.run_spec(scenario=PRESET, scenes=scenes, seconds=seconds, mode="kinematic", dt=dt)
    summ, _, sc = runs.simulate(spec)
    wall = time.perf_counter() - t0
    work = summ["vehicles"] * summ["seconds"]
    density = summ["vehicles"] / (scenes * sd.SPAN_KM * sc.road.n_lanes)  # initial, over the placement window
    return benchmark.result("jax", summ["vehicles"], summ["vehicle_seconds_per_s"], summ["compile_seconds"],
                            command_per_s=work / wall, scenes=scenes, dt=dt, wall_s=round(wall, 2),
                            setup_seconds=round(summ["setup_seconds"], 3), vehicle_slots=summ["vehicle_slots"],
                            density=round(density, 2), n_lanes=sc.road.n_lanes)


def drivers(scenes):
    """IDM parameter sets of the first scenes of the batch (the preset's sampled driver values)."""
    b = sd.preset(PRESET).sample(0, 0, np.arange(min(scenes, DRIVER_SETS)))
    keys = {"v0": "idm_v0", "T": "idm_T", "s0": "idm_s0", "a": "idm_a", "b": "idm_b"}
    return [{k: round(float(b[v][i]), 3) for k, v in keys.items()} for i in range(len(b["idm_v0"]))]


def _sumo_worker(args):
    n, density, n_lanes, seconds, warmup, dt, seed, drv = args
    circumference = n / (density * n_lanes) * 1000.0
    row = validate_sumo.sumo_row(density, seconds, warmup, dt, circumference=circumference, n_lanes=n_lanes,
                                 seed=seed, measure=False, drivers=drv, insert_all=True)  # warm-up untimed
    return row, benchmark.peak_rss_mb()


def sumo_rows(j, seconds, warmup, dt, procs, drv):
    """SUMO on ``procs`` rings (one libsumo process each) carrying jaxdrive row j's vehicles at its density."""
    n_total = j["n"]
    procs = max(1, min(procs, n_total // MIN_RING))
    per = [n_total // procs + (k < n_total % procs) for k in range(procs)]
    per = [p for p in per if p > 0]
    t0 = time.perf_counter()
    args = [(p, j["density"], j["n_lanes"], seconds, warmup, dt, k + 1, drv) for k, p in enumerate(per)]
    with mp.get_context("spawn").Pool(len(per)) as pool:
        out = pool.map(_sumo_worker, args)
    wall = time.perf_counter() - t0
    running = sum(min(o["vehicles"], o["vehicles_end"]) for o, _ in out)  # in the timed window, start and end
    run_s = max(o["run_s"] for o, _ in out)  # the processes run side by side: the slowest one ends the run
    # (peak_rss_mb: the SUMO processes' peaks summed)
    return benchmark.result("sumo", running, running * seconds / run_s, None,
                            command_per_s=running * seconds / wall, processes=len(per), dt=dt,
                            wall_s=round(wall, 2), peak_rss_mb=round(sum(o[1] for o in out), 1),
                            vehicles_requested=n_total, collisions=sum(o["collisions"] for o, _ in out),
                            density=j["density"], warmup_s=warmup)


def _list(ap, flag, text, kind, lo, hi):
    try:
        vals = [kind(x) for x in text.split(",")]
        for x in vals:
            check_range(flag, x, lo, hi) if kind is float else check_int(flag, x, lo, hi)
    except ValueError:
        ap.error(f"{flag} must be a comma list of numbers in [{lo:g}, {hi:g}], got {text!r}")
    except ParameterError as e:
        ap.error(str(e))
    return vals


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="1,64,1024,4096", help="jaxdrive batch sizes, comma list (1-4096 each)")
    ap.add_argument("--seconds", type=flag_int(10, 3600), default=60, help="simulated seconds (10-3600)")
    ap.add_argument("--warmup", type=flag_float(0, 600), default=60.0,
                    help="SUMO seconds simulated before the timed run (0-600)")
    ap.add_argument("--dts", default="0.1,0.05", help="steps [s], comma list of 0.05 / 0.1")
    ap.add_argument("--json", action="store_true", help="one JSON line on stdout")
    a = ap.parse_args(argv)
    scenes = _list(ap, "--scenes", a.scenes, int, 1, 4096)
    dts = _list(ap, "--dts", a.dts, float, 0.05, 0.1)
    if not all(d in (0.05, 0.1) for d in dts):
        ap.error(f"--dts must be 0.05 or 0.1, got {a.dts!r}")
    try:
        check_int("--seconds", a.seconds, 10, 3600), check_range("--warmup", a.warmup, 0.0, 600.0)
    except ParameterError as e:
        ap.error(str(e))
    have_sumo = validate_sumo.sumo_home() is not None
    procs = os.cpu_count() or 1
    rows = []
    for dt in dts:
        for b in scenes:
            print(f"jaxdrive {b} scene(s), dt {dt:g} s ...", file=sys.stderr)
            j = jax_row(b, a.seconds, dt)
            rows.append(j)
            if have_sumo:
                print(f"SUMO {j['n']} vehicles at {j['density']:g} veh/km/lane, dt {dt:g} s ...", file=sys.stderr)
                rows.append(sumo_rows(j, a.seconds, a.warmup, dt, procs, drivers(b)))
            else:
                rows.append({"impl": "sumo", "n": j["n"], "skipped": "eclipse-sumo not installed (.[peers])"})
    ratio = [j["per_s"] / s["per_s"] for j, s in zip(rows[::2], rows[1::2]) if "per_s" in s]
    out = {"metric": "vehicle-seconds per second (per_s: run time; command_per_s: whole command)",
           "preset": PRESET, "seconds": a.seconds, "results": rows, "jax_over_sumo": ratio,
           "setup_seconds": [r["setup_seconds"] for r in rows if r["impl"] == "jax"]}
    print(json.dumps(out) if a.json else out)


if __name__ == "__main__":
    main()
