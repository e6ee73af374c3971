"""Per-jit XLA compiler options for jaxdrive's large programs (XLA:CPU only: other backends get none).

Measured on the project's 2-core CPU (jax 0.10.2), same-process or alternating A/B runs:
- SIMULATOR: LLVM -O2 instead of XLA:CPU's default -O3 for the batched simulator (4096 dense scenes): compile
  6.9-7.2 s -> 5.9-6.0 s, run time unchanged (LLVM's level never changes float semantics: same bits).
- SINGLE_ENV (every program of a single gymnasium env: reset, step or its stages): the classic loop emitters:
  Highway-v0's step compiles in 3.1 s instead of 4.9 s for a 7% slower step; batched programs keep the new
  emitters (40% faster there). With LLVM -O1 its three step programs (jaxdrive.gym.StagedStep) compile in
  3.09 s instead of 3.44 s (in turn, alternating runs), their run time unchanged.
"""

from __future__ import annotations

import functools

SIMULATOR = {"xla_backend_optimization_level": 2}
SINGLE_ENV = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1}


def jit_kwargs(options: dict) -> dict:
    """``jax.jit`` keyword arguments applying ``options`` on the CPU backend ({} elsewhere)."""
    import jax

    return {"compiler_options": dict(options)} if jax.default_backend() == "cpu" else {}


@functools.cache
def host_jit(fn, static_argnums=()):
    """One jit per kernel called eagerly from host code (gain design, certification, learner init): a single
    compiled call instead of one dispatch per operation, compiled once per argument type in a process."""
    import jax

    return jax.jit(fn, static_argnums=static_argnums)
