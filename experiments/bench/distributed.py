"""Weak scaling of `jaxdrive sweep` under jax.distributed: 1 vs 2 processes on 127.0.0.1, same work
per process (2 chunks of 2 learners each; the first chunk includes the compile, the second is timed) and, by
default, the same cores per process: process i is pinned to core i (``--cores-per-process 1``), as on hosts
of their own; ``--cores-per-process 0`` leaves every process on all cores (they then share them).
``--plot F.png`` draws the measured rates against ideal scaling and the wall-time model of docs/scaling.md
for a sweep of 64 chunks on N processes.

    python experiments/bench/distributed.py --json [--quick] [--cores-per-process K] [--plot F.png]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxdrive import files

ROOT = Path(__file__).resolve().parents[2]


def _pin(cores):
    return None if cores is None else (lambda: os.sched_setaffinity(0, cores))


def run(n: int, steps: int, envs: int, tmp: Path, cores_per_process: int = 1) -> dict:
    spec = tmp / f"spec{n}.json"
    spec.write_text(json.dumps({"style": "overtaking", "steps": steps, "envs": envs, "chunk": 2, "eval_episodes": 4,
                                "axes": {"seed": {"range": [0, 4 * n]}}}))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    flags = lambda i: [] if n == 1 else ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                                         "--process-id", str(i)]
    k = cores_per_process
    cores = [None if k == 0 else set(range(i * k, (i + 1) * k)) for i in range(n)]
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "jaxdrive.cli", "sweep", str(spec), "--out", str(tmp / f"o{n}"),
                               "--no-figures", "--json", *flags(i)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=_pin(cores[i]))
             for i in range(n)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    wall = time.perf_counter() - t0
    summ = json.loads(outs[0].strip().splitlines()[-1])
    steady = summ["chunk_seconds"][-1]  # process 0's second chunk (compiled)
    first = summ["chunk_seconds"][0]  # its first chunk: compile + one chunk
    transitions = 2 * steps * envs * n  # one chunk of 2 learners on each of the n processes, concurrently
    return {"impl": f"{n}-process", "n": n, "per_s": transitions / steady,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            "compile_s": round(max(first - steady, 0.0), 2), "steady_chunk_s": steady, "wall_s": wall,
            "cores_per_process": k or os.cpu_count()}


def plot(res, path):
    """Measured aggregate rate vs processes (ideal: linear from 1), and the wall-time model of a 64-chunk sweep:
    T(N) = T_start+compile + ceil(64 / N) t_chunk, from the 1-process run's first and steady chunk."""
    import matplotlib  # slow to import: only when --plot asks for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    ns = np.arange(1, 17)
    r1 = res[0]["per_s"]
    a.plot(ns, r1 * ns, "k--", lw=1, label="ideal (linear from 1 process)")
    a.plot([r["n"] for r in res], [r["per_s"] for r in res], "o-", color="C0", label="measured (this machine)")
    a.set(xlabel="processes (one core each)", ylabel="transitions/s, all processes", xscale="log", yscale="log",
          title="weak scaling of a sweep")
    a.legend(fontsize=8)
    t_fixed = res[0]["wall_s"] - 2 * res[0]["steady_chunk_s"]  # start-up + compile + tables, per process
    t_chunk = res[0]["steady_chunk_s"]
    b.plot(ns, t_fixed + np.ceil(64 / ns) * t_chunk, "o-", ms=3, color="C1", label="model: 64 chunks")
    b.axhline(t_fixed, color="k", lw=1, ls=":", label="start-up + compile (does not shrink)")
    b.set(xlabel="processes N", ylabel="wall s", xscale="log", title="T(N) = T0 + ceil(K/N) t_chunk")
    b.legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cores-per-process", type=int, default=1, choices=range(0, 65), metavar="K",
                    help="pin process i to cores i*K..(i+1)*K-1 (default 1; 0: no pinning)")
    ap.add_argument("--plot", default=None, help="write the weak-scaling figure to this PNG")
    a = ap.parse_args()
    if a.cores_per_process * 2 > (os.cpu_count() or 1):
        ap.error(f"--cores-per-process {a.cores_per_process}: 2 processes need {2 * a.cores_per_process} cores, "
                 f"this machine has {os.cpu_count()}")
    steps, envs = (100, 128) if a.quick else (2000, 2048)
    with tempfile.TemporaryDirectory() as d:
        res = [run(n, steps, envs, Path(d), a.cores_per_process) for n in (1, 2)]
    if a.plot:
        plot(res, a.plot)
    eff = res[1]["per_s"] / (2 * res[0]["per_s"])
    doc = {"metric": "sweep transitions/s (all processes, compiled chunk)", "steps": steps, "envs": envs,
           "weak_scaling_efficiency": eff, "cpu_count": os.cpu_count(), "results": res}
    print(json.dumps(doc) if a.json else doc)


if __name__ == "__main__":
    main()
