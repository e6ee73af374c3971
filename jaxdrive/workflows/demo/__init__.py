"""`jaxdrive demo` as a library: the step registry (steps), the runner ``run(out_dir, quick, only, resume)``
(run) and out/REPORT.md (report)."""

from jaxdrive.workflows.demo.report import write_report
from jaxdrive.workflows.demo.run import read_result, run
from jaxdrive.workflows.demo.steps import STEPS, Step, names, register, resolve, select

__all__ = ["STEPS", "Step", "names", "read_result", "register", "resolve", "run", "select", "write_report"]
