"""Policy sweeps: many Q-learners trained in one compiled, vmapped call per chunk and each certified
(docs/model.md §1).

Python API::

    from jaxdrive.workflows import sweep
    spec = sweep.load_spec({"style": "overtaking", "steps": 1500, "envs": 1024,
                            "axes": {"alpha": [0.5, 0.75], "seed": [0, 1]}})
    summary = sweep.run(spec, "out/sweep")          # results.parquet/.csv, curves.*, policies.npy
    sweep.sweep_figures("out/sweep")                # figures/*.png

Modules: ``spec`` validates a spec (JSON/TOML/dict) before any work and enumerates its learners (the
Cartesian product of the axes, last axis fastest; ``groups`` of equal static choices, one compile each);
``run`` holds the pure per-chunk step ``run_chunk`` and the loop ``run``; ``store`` owns every file
(``SweepWriter``: atomic chunk checkpoints, tables, policies), so a multi-process run needs only one writer;
``closed_loop`` is the optional simulator column; ``report`` draws the figures and holds the demo step.
"""

from jaxdrive.workflows.sweep.report import demo_step, sweep_figures
from jaxdrive.workflows.sweep.run import TRACES, chunk_size, local_mesh, run, run_chunk
from jaxdrive.workflows.sweep.spec import (
    ACTIONS,
    AXIS_NAMES,
    PREDICATES,
    Axis,
    Spec,
    eval_steps,
    groups,
    learner_configs,
    load_spec,
)
from jaxdrive.workflows.sweep.store import RESULT_KEYS, SweepWriter, axis_column, load_results

__all__ = ["ACTIONS", "AXIS_NAMES", "PREDICATES", "RESULT_KEYS", "TRACES", "Axis", "Spec", "SweepWriter",
           "axis_column", "chunk_size", "demo_step", "eval_steps", "groups", "learner_configs", "load_results",
           "load_spec", "local_mesh", "run", "run_chunk", "sweep_figures"]
