"""`jaxdrive demo` as a library: a registry of steps, each a name, a title, an importable package function
``run(out_dir: Path, quick: bool) -> dict`` and a report-section renderer ``render(result) -> list[str]``
(markdown lines), run in order into out/<name>/ and collected into out/REPORT.md (jaxdrive.workflows.demo.report).

Append a step with ``register(Step(...))``; functions are given as ``"module:attribute"`` strings (imported
only when the step runs or renders) or as callables. Each step's result is written atomically to
out/<name>/result.json; ``resume=True`` skips steps whose result.json holds a JSON object and re-runs a step
whose result.json is empty, ``{}`` or corrupt (saying so on stderr, naming the file).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

from jaxdrive.errors import ParameterError


@dataclasses.dataclass(frozen=True)
class Step:
    name: str  # key: output folder out/<name>/ and --only name
    title: str  # shown on stderr and as the report section title
    run: str | Callable  # (out_dir: Path, quick: bool) -> dict
    render: str | Callable | None = None  # (result: dict) -> list of markdown lines; None: figures only


def resolve(ref):
    """A callable from a "module:attribute" string (or the callable itself)."""
    if callable(ref) or ref is None:
        return ref
    mod, _, attr = ref.partition(":")
    return getattr(importlib.import_module(mod), attr)


STEPS: list[Step] = [
    Step("paths", "Lane-change paths (Section IV, Figures 10-12)", "jaxdrive.paper.paths:demo_step",
         "jaxdrive.workflows.demo.report:paths_section"),
    Step("policies", "Driving styles by Q-learning (Section II, Table III, VI-C)", "jaxdrive.paper.policies:demo_step",
         "jaxdrive.workflows.demo.report:policies_section"),
    Step("tracking", "Closed-loop path tracking (Section V, Figure 13)", "jaxdrive.paper.tracking:demo_step",
         "jaxdrive.workflows.demo.report:tracking_section"),
    Step("scenarios", "Traffic scenarios (Section VI, Figure 14)", "jaxdrive.paper.scenarios:demo_step",
         "jaxdrive.workflows.demo.report:scenarios_section"),
    Step("traffic", "Dangerous traffic: IDM/MOBIL, cut-in, hard brake, wet road, jam tail",
         "jaxdrive.scenarios.runs:demo_step", "jaxdrive.workflows.demo.report:traffic_section"),
    Step("safety", "Monte Carlo safety evaluation (jaxdrive safety, random traffic, trained pi*_1)",
         "jaxdrive.workflows.safety.report:demo_step", "jaxdrive.workflows.demo.report:safety_section"),
    Step("sweep", "Policy sweep (jaxdrive sweep): style mix x alpha x seeds, certified",
         "jaxdrive.workflows.sweep.report:demo_step", "jaxdrive.workflows.demo.report:sweep_section"),
    Step("ppo", "RL on the gymnax contract: PPO on GridEnv vs the exact policy",
         "jaxdrive.rl.example:demo_step", "jaxdrive.workflows.demo.report:ppo_section"),
    Step("tune", "Differentiable tuning of the ORT gains (jaxdrive tune) vs CMA-ES",
         "jaxdrive.workflows.tune.report:demo_step", "jaxdrive.workflows.demo.report:tune_section"),
]


def register(step: Step, after: str | None = None) -> Step:
    """Add a step at the end (or right after the step named ``after``); names are unique."""
    if not isinstance(step, Step) or not step.name or "/" in step.name:
        raise ParameterError("step", "a Step with a non-empty name without '/'", step)
    if any(s.name == step.name for s in STEPS):
        raise ParameterError("step.name", "a name not already registered", step.name)
    names = [s.name for s in STEPS]
    if after is not None and after not in names:
        raise ParameterError("after", f"one of {', '.join(names)}", after)
    STEPS.insert(len(STEPS) if after is None else names.index(after) + 1, step)
    return step


def names() -> list[str]:
    return [s.name for s in STEPS]


def select(only=None) -> list[Step]:
    """The registered steps, in order, restricted to the names in ``only`` (validated)."""
    if only:
        bad = [n for n in only if n not in names()]
        if bad:
            raise ParameterError("only", f"names among {', '.join(names())}", bad)
    return [s for s in STEPS if not only or s.name in only]


def read_result(path: Path):
    """A completed step's result (dict), or None when the file is empty, not JSON or not an object."""
    try:
        res = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return res if isinstance(res, dict) and res else None  # an empty {} is not a finished step


def run_demo(out_dir, quick=False, only=None, resume=False, log=None) -> dict:
    """Run the selected steps into out_dir and write REPORT.md. Returns {report, seconds, timings, results}."""
    from jaxdrive import files
    from jaxdrive.workflows.demo.report import write_report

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
