"""`jaxdrive demo`: the README's main job. Runs every registered demo step (jaxdrive.workflows.demo: the paper
experiments of jaxdrive.paper, the Monte Carlo safety evaluation, ...) on embedded defaults and writes
out/REPORT.md with the figures, GIFs and numbers. Each step writes its outputs atomically, so an interrupted
demo keeps every completed step; `--resume` skips steps whose result.json holds a result and re-runs a step
whose result.json is empty or corrupt."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from jaxdrive import files
from jaxdrive.errors import UsageError
from jaxdrive.workflows import demo


def add_arguments(p):
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--quick", action="store_true", help="small sizes everywhere (smoke run, ~1-2 min)")
    p.add_argument("--only", nargs="+", choices=demo.names(), help="run only these steps")
    p.add_argument("--resume", action="store_true",
                   help="skip steps whose result.json exists (an empty or corrupt one is run again)")
    p.add_argument("--json", action="store_true", help="print the collected results as JSON on stdout")


def run(args) -> int:
    files.check_output_path("--out", args.out, "dir")
    steps = demo.select(args.only)
    if args.resume:
        for s in steps:  # a result.json that is a folder (or unreadable) cannot be replaced: refuse now
            p = Path(args.out) / s.name / "result.json"
            if p.exists() and not p.is_file():
                raise UsageError(f"--resume: {str(p)!r} is not a regular file")
    res = demo.run(args.out, quick=args.quick, only=args.only, resume=args.resume)
    print(f"report: {res['report']}  ({res['seconds']:.1f} s)", file=sys.stderr)
    if args.json:
        print(json.dumps(res))
    return 0
