"""Shared benchmark harness for experiments/bench: compile excluded, block_until_ready, one JSON line."""

from __future__ import annotations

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
    for _ in range(warmup):
        block(fn(*args))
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
    return best


def result(impl: str, n: int, per_s: float, **extra) -> dict:
    return {"impl": impl, "n": int(n), "per_s": float(per_s), "peak_rss_mb": round(peak_rss_mb(), 1), **extra}


def device_info() -> dict:
    import jax

    return {
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu": platform.processor() or platform.machine(),
        "numpy": np.__version__,
    }


def emit(metric: str, results: list[dict], as_json: bool, **keys):
    """Print a human table, then (with --json) one JSON line: issue keys + metric + results."""
    for r in results:
        extra = {k: v for k, v in r.items() if k not in ("impl", "n", "per_s", "peak_rss_mb")}
        tail = " ".join(f"{k}={v}" for k, v in extra.items())
        print(f"{r['impl']:>12}  n={r['n']:<8d} {r['per_s']:14.4g} {metric}/s  rss={r['peak_rss_mb']}MB {tail}",
              file=sys.stderr if as_json else sys.stdout)
    line = {**keys, "metric": metric, "results": results, "device": device_info()}
    if as_json:
        print(json.dumps(line, default=float))
    return line
