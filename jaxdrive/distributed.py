"""Multi-process runs on JAX's runtime: flags, ``jax.distributed`` start-up, ``sync_processes``.

Work split used by ``jaxdrive sweep`` / ``safety``: process i of N computes the chunks c with c % N == i and
writes only their chunk files (atomic, one writer per file; a shared folder); after ``sync_processes`` every process
reads the chunk files, so the results are those of a single-process run bit for bit, and process 0 alone
writes the shared outputs. ``jax.distributed`` is started with the flags, or by JAX's own cluster detection
when the environment describes a cluster (SLURM, Open MPI, JAX_COORDINATOR_ADDRESS).
"""

from __future__ import annotations

import os
import re
import sys

import jax
from jax.experimental import multihost_utils

from jaxdrive.errors import ParameterError, UsageError, check_int

MAX_PROCESSES = 4096
_STATE = {"index": 0, "count": 1}


def add_arguments(p):
    g = p.add_argument_group("multi-process (jax.distributed)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordinator (jax.distributed.initialize coordinator_address)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help=f"process count, 1..{MAX_PROCESSES}")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's index, 0..N-1")


def check_args(args) -> dict | None:
    """Validate the three flags (all or none) before any work; the initialize() keywords, or None."""
    vals = (args.coordinator, args.num_processes, args.process_id)
    if all(v is None for v in vals):
        return None
    if any(v is None for v in vals):
        raise UsageError("give all three of --coordinator HOST:PORT, --num-processes N and --process-id I, or none")
    addr = args.coordinator
    m = re.fullmatch(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})", addr.strip()) if addr.strip() else None
    if m is None or not 1 <= int(m.group(2)) <= 65535:
        raise ParameterError("--coordinator", "HOST:PORT with a port in 1..65535", addr)
    n = check_int("--num-processes", args.num_processes, 1, MAX_PROCESSES)
    i = check_int("--process-id", args.process_id, 0, n - 1)
    return {"coordinator_address": addr.strip(), "num_processes": n, "process_id": i}


def cluster_in_environment() -> bool:
    """True when the environment describes a multi-process job that JAX's cluster detection reads."""
    env = os.environ
    slurm = all(k in env for k in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID",
                                   "SLURM_LOCALID"))
    if slurm and env["SLURM_NTASKS"].strip().isdigit() and int(env["SLURM_NTASKS"]) > 1:
        return True
    if "OMPI_MCA_orte_hnp_uri" in env and int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
        return True
    return bool(env.get("JAX_COORDINATOR_ADDRESS"))


def initialize(args) -> tuple[int, int]:
    """Start jax.distributed from the flags or the environment; (process_index, process_count)."""
    kw = check_args(args)
    if kw is None and not cluster_in_environment():
        _STATE.update(index=0, count=1)
        return 0, 1
    if kw is not None and kw["num_processes"] == 1:
        _STATE.update(index=0, count=1)
        return 0, 1

    _native_stdout_to_stderr()
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices' collectives (GPUs: NCCL)
    try:
        jax.distributed.initialize(**(kw or {}))
    except (RuntimeError, ValueError) as e:
        raise UsageError(f"jax.distributed.initialize failed: {e}") from None
    _STATE.update(index=jax.process_index(), count=jax.process_count())
    return _STATE["index"], _STATE["count"]


def _native_stdout_to_stderr():
    """Gloo's C++ status lines go to file descriptor 1: point it at stderr, keep Python's stdout on the real one
    (so ``--json`` stays the last line of stdout)."""

    try:
        sys.stdout.flush()
        real = os.dup(1)
        os.dup2(2, 1)
        sys.stdout = os.fdopen(real, "w", buffering=1, encoding=sys.stdout.encoding or "utf-8")
    except (OSError, AttributeError, ValueError):
        pass


def process() -> tuple[int, int]:
    """(process_index, process_count) as set by ``initialize`` (0, 1 when not distributed)."""
    return _STATE["index"], _STATE["count"]


def is_writer() -> bool:
    return _STATE["index"] == 0


def mine(c: int) -> bool:
    """Whether chunk ``c`` is this process's work (c % N == i)."""
    return c % _STATE["count"] == _STATE["index"]


def sync_processes(name: str):
    """Wait for every process (no-op in a single process)."""
    if _STATE["count"] > 1:
        multihost_utils.sync_global_devices(name)
