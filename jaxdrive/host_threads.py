"""Concurrent executions of one compiled batch program on one CPU device, from host threads.

One XLA:CPU execution of a long ``lax.scan`` keeps the cores only partly busy: the loop body is a chain of
small kernels, each split over the intra-op threads and joined again, and the cores wait at every join.
Splitting the batch into k equal slices and executing the same compiled program on each slice from its
own host thread keeps them busy (the executions release the GIL). Every scene or lane change of a vmapped
batch is computed independently, so the slices give the same bits as one call.

Measured on the project's 2-core CPU (jax 0.10.2), one device, 4096 rows: closed-loop tracking 1.2-1.75x
(rolling) and 2.6-2.7x (full mode) one call's rate, the batched simulator 2.0-2.3x (benchmark runs and
alternating runs in one process). Not measured past 2 cores: the default is capped at MAX_THREADS.
Other backends run one call per device: ``threads`` resolves to 1 there. Inputs that are tracers (inside
jit, vmap or grad) go to the jitted function unchanged.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

MIN_SLICE = 64  # smallest slice worth a thread (smaller batches run as one call)
MAX_THREADS = 8  # default cap (each execution still uses XLA's intra-op threads)


def default_threads() -> int:
    """Host threads for one device's batch calls: the usable cores on the CPU backend (at most MAX_THREADS),
    else 1."""

    if jax.default_backend() != "cpu":
        return 1
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # no sched_getaffinity (macOS)
        n = os.cpu_count() or 1
    return max(1, min(n, MAX_THREADS))


def _signature(args):
    leaves, tree = jax.tree.flatten(args)
    return tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__)), bool(getattr(x, "weak_type", False)),
                        getattr(x, "sharding", None)) for x in leaves)


def _take(x, idx):
    """Rows idx of a batched leaf (host NumPy where possible: no device op to compile)."""

    if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return x[idx]
    return np.asarray(x)[idx]


class SplitBatch:
    """``jitted(*args)`` with the first ``n_batched`` arguments (pytrees) split along their leading axis
    into ``threads`` equal slices executed concurrently on one device; outputs (every leaf batched along
    axis 0, as vmap returns them) are joined in order. A batch that does not divide is padded with copies
    of its last row, which are dropped from the outputs. Compiled ahead of time once per argument signature
    (shapes, dtypes, weak types, shardings, tree), so the slices share one executable; ``cache_size()`` counts
    them. Split outputs are joined on the host, so a call holds one extra copy of its outputs there."""

    def __init__(self, jitted, n_batched: int, threads: int | None = None, min_slice: int = MIN_SLICE):
        self.jitted = jitted
        self.n_batched = int(n_batched)
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self.min_slice = max(1, int(min_slice))
        self._exe: dict = {}
        self._lock = threading.Lock()

    def _batch_size(self, args) -> int:
        return int(np.shape(jax.tree.leaves(args[0])[0])[0])

    def plan(self, n: int) -> tuple[int, int]:
        """(number of slices, rows per slice) for a batch of n."""
        k = max(1, min(self.threads, n // self.min_slice))
        return k, -(-n // k)

    def _executable(self, args):
        sig = _signature(args)
        with self._lock:
            exe = self._exe.get(sig)
            if exe is None:
                exe = self._exe[sig] = self.jitted.lower(*args).compile()
        return exe

    def _slices(self, args):
        n = self._batch_size(args)
        k, m = self.plan(n)
        if k == 1:
            return n, m, [args]
        out = []
        for i in range(k):
            idx = np.minimum(np.arange(i * m, (i + 1) * m), n - 1)  # the last slice repeats row n - 1
            part = tuple(jax.tree.map(lambda x, idx=idx: _take(x, idx), a) for a in args[:self.n_batched])
            out.append(part + tuple(args[self.n_batched:]))
        return n, m, out

    def precompile(self, *args):
        """Compile the executable these arguments' calls use (the benchmarks time it on its own); returns self."""
        self._executable(self._slices(args)[2][0])
        return self

    def cache_size(self) -> int:
        return len(self._exe)

    def __call__(self, *args):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
            return self.jitted(*args)  # under a transformation: no concrete rows to split
        n, m, parts = self._slices(args)
        exe = self._executable(parts[0])
        if len(parts) == 1:
            return exe(*parts[0])
        with ThreadPoolExecutor(max_workers=len(parts)) as pool:
            outs = list(pool.map(lambda p: jax.block_until_ready(exe(*p)), parts))
        return jax.tree.map(lambda *z: _join(z, n, m), *outs)


def _join(parts, n, m):
    """Slice outputs joined along axis 0 (each must have m rows: an unbatched output cannot be split)."""

    if any(np.ndim(x) == 0 or np.shape(x)[0] != m for x in parts):
        raise ValueError(f"SplitBatch: every output must be batched along axis 0 ({m} rows per slice), "
                         f"got shape {np.shape(parts[0])}")
    if jax.dtypes.issubdtype(parts[0].dtype, jax.dtypes.prng_key):
        return jnp.concatenate(parts)[:n]
    return jax.device_put(np.concatenate([np.asarray(x) for x in parts])[:n])
