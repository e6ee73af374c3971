"""Weak scaling of `jaxdrive sweep` under jax.distributed (issue 15): 1 vs 2 processes on 127.0.0.1, same work
per process (2 chunks of 2 learners each; the first chunk includes the compile, the second is timed).

    python experiments/bench/distributed.py --json [--quick]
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

ROOT = Path(__file__).resolve().parents[2]


def run(n: int, steps: int, envs: int, tmp: Path) -> dict:
    spec = tmp / f"spec{n}.json"
    spec.write_text(json.dumps({"style": "overtaking", "steps": steps, "envs": envs, "chunk": 2, "eval_episodes": 4,
                                "axes": {"seed": {"range": [0, 4 * n]}}}))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    flags = lambda i: [] if n == 1 else ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                                         "--process-id", str(i)]
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "jaxdrive.cli", "sweep", str(spec), "--out", str(tmp / f"o{n}"),
                               "--no-figures", "--json", *flags(i)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}) for i in range(n)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    wall = time.perf_counter() - t0
    summ = json.loads(outs[0].strip().splitlines()[-1])
    steady = summ["chunk_seconds"][-1]  # process 0's second chunk (compiled)
    first = summ["chunk_seconds"][0]  # its first chunk: compile + one chunk
    transitions = 2 * steps * envs * n  # one chunk of 2 learners on each of the n processes, concurrently
    return {"impl": f"{n}-process", "n": n, "per_s": transitions / steady,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            "compile_s": round(max(first - steady, 0.0), 2), "steady_chunk_s": steady, "wall_s": wall}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    steps, envs = (100, 128) if a.quick else (2000, 2048)
    with tempfile.TemporaryDirectory() as d:
        res = [run(n, steps, envs, Path(d)) for n in (1, 2)]
    eff = res[1]["per_s"] / (2 * res[0]["per_s"])
    doc = {"metric": "sweep transitions/s (all processes, compiled chunk)", "steps": steps, "envs": envs,
           "weak_scaling_efficiency": eff, "cpu_count": os.cpu_count(), "results": res}
    print(json.dumps(doc) if a.json else doc)


if __name__ == "__main__":
    main()
