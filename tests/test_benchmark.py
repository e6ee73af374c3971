"""experiments/bench/harness.py: every results row has its compile column."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "bench"))
import harness as benchmark  # noqa: E402


def test_result_rows_carry_compile_seconds():
    r = benchmark.result("numpy", 4, 10.0, steps=3)
    assert r["compile_s"] is None and r["steps"] == 3 and set(r) >= {"impl", "n", "per_s", "peak_rss_mb"}
    assert benchmark.result("jax", 4, 10.0, compile_s=1.234)["compile_s"] == 1.23


def test_time_and_compile_separates_the_first_call():
    f = jax.jit(lambda x: jnp.sum(jnp.sin(x) ** 2))
    best, comp = benchmark.time_and_compile(f, jnp.arange(1000.0), repeats=2)
    assert best > 0 and comp is not None and comp > best  # tracing + XLA compile dwarf one small call
    assert benchmark.time_and_compile(f, jnp.arange(1000.0), repeats=1, warmup=0)[1] is None
