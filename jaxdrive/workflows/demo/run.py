"""The demo runner: the selected registry steps (jaxdrive.workflows.demo.steps) run in order into
out/<name>/, then out/REPORT.md (jaxdrive.workflows.demo.report).

Each step's result is written atomically to out/<name>/result.json, so an interrupted demo keeps every
completed step; ``resume=True`` skips steps whose result.json holds a JSON object and re-runs a step whose
result.json is empty, ``{}`` or corrupt (saying so on stderr, naming the file).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from jaxdrive import files
from jaxdrive.workflows.demo.report import write_report
from jaxdrive.workflows.demo.steps import resolve, select


def read_result(path: Path):
    """A completed step's result (dict), or None when the file is empty, not JSON or not an object."""
    try:
        res = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return res if isinstance(res, dict) and res else None  # an empty {} is not a finished step


def run(out_dir, quick=False, only=None, resume=False, log=None) -> dict:
    """Run the selected steps into out_dir and write REPORT.md. Returns {report, seconds, timings, results}."""
    log = log or sys.stderr
    out = Path(out_dir)
    steps = select(only)
    out.mkdir(parents=True, exist_ok=True)
    results, timings = {}, {}
    t_all = time.perf_counter()
    for i, step in enumerate(steps, 1):
        tag = f"[{i}/{len(steps)}] {step.title}"
        done = out / step.name / "result.json"
        if resume and done.exists():
            res = read_result(done)
            if res is not None:
                print(f"{tag}: already done, skipped", file=log)
                results[step.name] = res
                continue
            print(f"{tag}: {done} is empty or not a JSON object: running the step again", file=log)
        print(f"{tag} ...", file=log, flush=True)
        t0 = time.perf_counter()
        res = files.to_jsonable(resolve(step.run)(out / step.name, quick))
        timings[step.name] = time.perf_counter() - t0
        files.write_json(done, res)
        results[step.name] = res
        print(f"{tag}: done in {timings[step.name]:.1f} s", file=log, flush=True)
    total = time.perf_counter() - t_all
    report = write_report(out, results, timings, total, quick=quick, steps=steps)
    return {"report": str(report), "seconds": total, "timings": timings, "results": results}
