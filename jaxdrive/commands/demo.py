"""`jaxdrive demo`: the README's main job. Runs every paper experiment on embedded defaults and writes
out/REPORT.md with the figures, GIFs and numbers. Each step writes its outputs atomically, so an
interrupted demo keeps every completed step; `--resume` skips steps whose result JSON already exists."""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

HELP = "run every paper experiment (Figs 10-14, Table III) on embedded defaults and write out/REPORT.md"

# (key, script under experiments/, title)
STEPS = [
    ("paths", "fig10_12_paths.py", "Lane-change paths, Figures 10-12 (Section IV)"),
    ("policies", "table3_policies.py", "Driving styles, Table III and the 14 behaviours (Section II, VI-C)"),
    ("tracking", "fig13_tracking.py", "Closed-loop tracking, Figure 13 (Section V)"),
    ("scenarios", "fig14_scenarios.py", "Traffic scenarios, Figure 14 (Section VI)"),
    ("safety", "monte_carlo.py", "Monte Carlo safety evaluation of the learned policy in dense traffic"),
]


def add_arguments(p):
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--quick", action="store_true", help="small sizes everywhere (smoke run, ~1-2 min)")
    p.add_argument("--only", nargs="+", choices=[s[0] for s in STEPS], help="run only these steps")
    p.add_argument("--resume", action="store_true", help="skip steps whose result.json already exists")
    p.add_argument("--json", action="store_true", help="print the collected results as JSON on stdout")


def experiments_dir() -> Path:
    import jaxdrive

    here = Path(jaxdrive.__file__).resolve().parents[1] / "experiments"
    if here.is_dir():
        return here
    cwd = Path.cwd() / "experiments"
    if cwd.is_dir():
        return cwd
    from jaxdrive.errors import UsageError

    raise UsageError("experiments/ not found: run the demo from a jaxdrive checkout (make demo)")


def load_experiment(script: str):
    path = experiments_dir() / script
    spec = importlib.util.spec_from_file_location(f"jaxdrive_experiment_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run(args) -> int:
    from jaxdrive import io
    from jaxdrive.report import write_report

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    steps = [s for s in STEPS if not args.only or s[0] in args.only]
    results, timings = {}, {}
    t_all = time.perf_counter()
    for i, (key, script, title) in enumerate(steps, 1):
        step_dir = out / key
        done = step_dir / "result.json"
        if args.resume and done.exists():
            print(f"[{i}/{len(steps)}] {title}: already done, skipped", file=sys.stderr)
            results[key] = json.loads(done.read_text())
            continue
        print(f"[{i}/{len(steps)}] {title} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        res = load_experiment(script).main(step_dir, quick=args.quick)
        timings[key] = time.perf_counter() - t0
        res = io.to_jsonable(res)
        io.write_json(done, res)
        results[key] = res
        print(f"[{i}/{len(steps)}] {title}: done in {timings[key]:.1f} s", file=sys.stderr, flush=True)
    total = time.perf_counter() - t_all
    report = write_report(out, results, timings, total, quick=args.quick)
    print(f"report: {report}  ({total:.1f} s)", file=sys.stderr)
    if args.json:
        print(json.dumps({"report": str(report), "seconds": total, "timings": timings, "results": results}))
    return 0
