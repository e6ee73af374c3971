"""Shared benchmark harness for experiments/bench: compile excluded, block_until_ready, one JSON line."""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time

import numpy as np


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


def block(x):
    import jax

    return jax.block_until_ready(x)


def time_call(fn, *args, repeats=3, min_time=0.0, warmup=1):
    """Best wall time of ``fn(*args)`` over repeats, after ``warmup`` untimed calls (compile excluded)."""
    return time_and_compile(fn, *args, repeats=repeats, min_time=min_time, warmup=warmup)[0]


def time_and_compile(fn, *args, repeats=3, min_time=0.0, warmup=1):
    """(best wall time, compile seconds) of ``fn(*args)``: compile = first call minus the best call (>= 0).

    ``warmup`` untimed calls come first; the first of them carries the trace + compile (compile None when
    ``warmup`` is 0: an AOT-compiled ``fn`` whose compile the caller timed)."""
    first = None
    for _ in range(warmup):
        t0 = time.perf_counter()
        block(fn(*args))
        first = time.perf_counter() - t0 if first is None else first
    best = float("inf")
    total = 0.0
    n = 0
    while n < repeats or total < min_time:
        t0 = time.perf_counter()
        block(fn(*args))
        dt = time.perf_counter() - t0
        best = min(best, dt)
        total += dt
        n += 1
    return best, (None if first is None else max(first - best, 0.0))


def result(impl: str, n: int, per_s: float, compile_s=None, **extra) -> dict:
    """One results row; ``compile_s`` (trace + XLA compile, user time) is its own column, None where nothing
    compiles (NumPy / Python baselines, peers)."""
    c = None if compile_s is None else round(float(compile_s), 2)
    return {"impl": impl, "n": int(n), "per_s": float(per_s), "peak_rss_mb": round(peak_rss_mb(), 1),
            "compile_s": c, **extra}


def device_info() -> dict:
    import jax

    return {
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu": platform.processor() or platform.machine(),
        "numpy": np.__version__,
    }


def quick_json_args(doc: str, argv=None) -> argparse.Namespace:
    """The ``--quick`` / ``--json`` command line of a benchmark whose docstring's first line describes it."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    return ap.parse_args(argv)


def emit(metric: str, results: list[dict], as_json: bool, **keys):
    """Print a human table, then (with --json) one JSON line: issue keys + metric + results."""
    for r in results:
        extra = {k: v for k, v in r.items() if k not in ("impl", "n", "per_s", "peak_rss_mb", "compile_s")}
        tail = " ".join(f"{k}={v}" for k, v in extra.items())
        comp = "-" if r.get("compile_s") is None else f"{r['compile_s']:.2f}s"
        print(f"{r['impl']:>12}  n={r['n']:<8d} {r['per_s']:14.4g} {metric}/s  compile={comp:>7} "
              f"rss={r['peak_rss_mb']}MB {tail}",
              file=sys.stderr if as_json else sys.stdout)
    line = {**keys, "metric": metric, "results": results, "device": device_info()}
    if as_json:
        print(json.dumps(line, default=float))
    return line
