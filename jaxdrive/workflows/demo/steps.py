"""The demo's step registry: each step is a name, a title, an importable function
``demo_step(out_dir: Path, quick: bool) -> dict`` and a report-section renderer ``render(result) -> list[str]``
(markdown lines). jaxdrive.workflows.demo.run runs them in order into out/<name>/ and
jaxdrive.workflows.demo.report collects them into out/REPORT.md.

Append a step with ``register(Step(...))``; functions are given as ``"module:attribute"`` strings (imported
only when the step runs or renders, so listing the steps stays cheap) or as callables.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable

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
    names_now = names()
    if after is not None and after not in names_now:
        raise ParameterError("after", f"one of {', '.join(names_now)}", after)
    STEPS.insert(len(STEPS) if after is None else names_now.index(after) + 1, step)
    return step


def names() -> list[str]:
    """The registered step names, in order."""
    return [s.name for s in STEPS]


def select(only=None) -> list[Step]:
    """The registered steps, in order, restricted to the names in ``only`` (validated)."""
    if only:
        bad = [n for n in only if n not in names()]
        if bad:
            raise ParameterError("only", f"names among {', '.join(names())}", bad)
    return [s for s in STEPS if not only or s.name in only]
