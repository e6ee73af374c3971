"""Benchmark: the host set-up of ``jaxdrive simulate`` (``setup_seconds``: params and gain / path design, policy,
keys, scene placement; jaxdrive.scenarios.runs.prepare) in a fresh process per row, cold (the compilation and
design caches off) and warm (a cache folder filled by one untimed process first), at each batch size. ``per_s``:
scenes set up per second; ``setup_cpu_seconds``: the set-up's CPU seconds (time.process_time, all threads);
``setup_split``: wall seconds by stage; ``import_seconds``: the child's imports (not part of the set-up);
``peak_rss_mb``: the child's.

    python experiments/bench/setup.py --json [--scenes 1,64,1024,4096] [--preset highway-idm] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import harness as benchmark

from jaxdrive.errors import ParameterError
from jaxdrive.scenarios import runs

CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
from jaxdrive import cache
cache.enable_compilation_cache()
import jax
from jaxdrive.scenarios import runs
t1 = time.perf_counter()
spec = runs.run_spec(scenario=sys.argv[1], scenes=int(sys.argv[2]), seconds=1, mode=sys.argv[3])
p = runs.prepare(spec)
print(json.dumps({"setup_seconds": p.wall_seconds, "setup_cpu_seconds": p.cpu_seconds, "setup_split": p.split,
                  "import_seconds": t1 - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def child(preset, scenes, mode, cache_dir):
    env = {**os.environ, "JAXDRIVE_COMPILATION_CACHE": cache_dir}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", CHILD, preset, str(scenes), mode], env=env, capture_output=True,
                         text=True, timeout=1800)
    if out.returncode != 0:
        raise SystemExit(f"set-up child failed ({preset}, {scenes} scenes):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="1,64,1024,4096", help="batch sizes, comma list (1-100000 each)")
    ap.add_argument("--preset", default="highway-idm", help="catalog scenario or distribution preset")
    ap.add_argument("--fidelity", default="kinematic", choices=("kinematic", "rolling", "full"),
                    help="vehicle model of the run")
    ap.add_argument("--repeats", type=int, default=1, help="fresh processes per row (1-20; rows report each)")
    ap.add_argument("--json", action="store_true", help="one JSON line on stdout")
    a = ap.parse_args(argv)
    try:
        scenes = [int(x) for x in a.scenes.split(",")]
    except ValueError:
        ap.error(f"--scenes must be a comma list of integers in [1, 100000], got {a.scenes!r}")
    if not all(1 <= b <= 100000 for b in scenes):
        ap.error(f"--scenes must be a comma list of integers in [1, 100000], got {a.scenes!r}")
    if not 1 <= a.repeats <= 20:
        ap.error(f"--repeats must be in [1, 20], got {a.repeats}")
    try:  # the preset's name, before any child process starts
        runs.run_spec(scenario=a.preset, scenes=1, seconds=1, mode=a.fidelity)
    except ParameterError as e:
        ap.error(f"--preset: {e}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="jaxdrive-setup-bench-") as tmp:
        warm = os.path.join(tmp, "cache")
        for b in scenes:
            print(f"set-up of {b} scene(s): cold, then warm ...", file=sys.stderr)
            child(a.preset, b, a.fidelity, warm)  # fills the warm folder (untimed)
            for _ in range(a.repeats):
                for impl, folder in (("cold", "off"), ("warm", warm)):
                    r = child(a.preset, b, a.fidelity, folder)
                    rows.append(benchmark.result(impl, b, b / r["setup_seconds"], None, scenes=b,
                                                 **{k: (round(v, 3) if isinstance(v, float) else
                                                        {s: round(t, 3) for s, t in v.items()})
                                                    for k, v in r.items()}))
    out = {"metric": "scenes set up per second (per_s); setup_seconds: simulate's host set-up, fresh process",
           "preset": a.preset, "fidelity": a.fidelity, "load": os.getloadavg(), "results": rows,
           "setup_seconds": {i: [r["setup_seconds"] for r in rows if r["impl"] == i] for i in ("cold", "warm")}}
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
