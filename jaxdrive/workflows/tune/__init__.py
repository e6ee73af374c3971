"""Differentiable tuning of the ORT lane-change gains (eqs. 22-33, docs/model.md §6) with optax, against a CMA-ES
baseline: ``run(spec, out)`` (``jaxdrive tune``), specs from ``load_spec`` / ``spec_from_dict``, and the pieces of
the differentiable problem (batches, parametrisations, barrier, closed-loop cost, compiled functions)."""

from .cma import run_cma
from .figures import eig_table, make_figures
from .problem import (
    Batch,
    Compiled,
    LoopConfig,
    abscissae,
    barrier,
    batch_cost,
    check_speeds,
    check_start,
    compiled,
    ctrl_of,
    gain_table,
    graph_key,
    initial_theta,
    loop_config,
    make_batch,
    nominal_params,
    plant,
    rollout_cost,
    sample_cases,
    stability_margins,
)
from .report import demo_step
from .run import run, write_tuned_controller
from .spec import (
    HELDOUT_DEFAULT,
    PARAMETRISATIONS,
    Distribution,
    Objective,
    TuneSpec,
    load_spec,
    make_optimiser,
    optimiser_spec,
    resume_changes,
    spec_from_dict,
    spec_json,
)

__all__ = ["HELDOUT_DEFAULT", "PARAMETRISATIONS", "Batch", "Compiled", "Distribution", "LoopConfig", "Objective",
           "TuneSpec", "abscissae", "barrier", "batch_cost", "check_speeds", "check_start", "compiled", "ctrl_of",
           "demo_step", "eig_table", "gain_table", "graph_key", "initial_theta", "load_spec", "loop_config",
           "make_batch", "make_figures", "make_optimiser", "nominal_params", "optimiser_spec", "plant",
           "resume_changes", "rollout_cost", "run", "run_cma", "sample_cases", "spec_from_dict", "spec_json",
           "stability_margins", "write_tuned_controller"]
