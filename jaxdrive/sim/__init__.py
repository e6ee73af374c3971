"""Continuous highway traffic simulator of Section VI (docs/model.md §8): policy -> dynamic cells -> maneuver ->
Algorithm-2 path -> speed / ORT control -> nonlinear single-track dynamics, for the HV and every TV.

A package of small modules, each composing the kernels:

- ``config``: static SimConfig (shapes, dt per vehicle mode, flags) and traced SimParams (batchable per scene)
- ``design``: vehicle types (one VehicleParams batched along a type axis), gain schedules
  (tracking.design_gains) and lane-change path tables; ``make_params``
- ``state``: Scene, SimState, Metrics, Record, ``init_state``
- ``scenes``: the safe-spawn rule, ``random_scene`` (``random_scenes``: a batch on the host), ``fixed_scene``
- ``decide``: the decision instant (kernels.cells occupancy, the MDP's safety veto, maneuvers)
- ``physics``: one block of control + vehicle steps (kernels.control, kernels.vehicle)
- ``metrics``: collisions (kernels.geometry SAT), gaps, TTC, onsets; ``summarize``
- ``rollout``: lax.scan over blocks and decisions, ``step_with_action``, batching, chunking, sharding
- ``events``: the traced per-scene scenario hooks (friction, IDM + MOBIL TVs, adversarial events, EventLog)
- ``lanechange``: the IDM TVs' keep-right MOBIL lane changes every mobil_period (safe over the manoeuvre, abort)
- ``scenario``: scenes run under their scenario values (``compiled_scenarios``), ``summarize_events``
- ``policy``: the exact overtaking Q (``overtaking_q``) and Q-table checks (``check_q``, ``load_q``)

Time structure: a *decision* every ``decision_period`` (1 s), then *blocks* of ``block_period`` (0.1 s:
leaders, collisions and metrics) of *physics steps* of ``dt``. Vehicle model ``mode="rolling"`` (default,
dt 10 ms) or ``"full"`` (wheel-speed state of eq. 25, dt 1 ms): ``config.default_dt``.

Determinism: same key => bit-identical results whatever the batch size or chunking (the transcendental
functions on the simulation path are lane-independent: kernels.tire.atan, control.wrap_pi, road's atan2).
"""

from __future__ import annotations

from jaxdrive.kernels.geometry import box_corners, leaders, sat_overlap  # noqa: F401
from jaxdrive.kernels.traffic import ACCELERATE, BRAKE, LEFT, MAINTAIN, RIGHT  # noqa: F401
from jaxdrive.sim.config import DT_DEFAULT, DT_MAX, HV, SimConfig, SimParams, check_dt, default_dt, stack_params  # noqa: F401
from jaxdrive.sim.decide import decide, hv_view, occupancy, safe_actions  # noqa: F401
from jaxdrive.sim.design import (  # noqa: F401
    GAIN_SPEEDS,
    LC_KAPPAS,
    MOTORCYCLE,
    SEDAN,
    TRUCK,
    TYPE_NAMES,
    TYPE_PROBS,
    TYPE_TABLE,
    VehicleTypes,
    make_params,
    vehicle_types,
)
from jaxdrive.sim.events import EVENTS, EventLog, ScenarioParams, ScenarioValues  # noqa: F401
from jaxdrive.sim.metrics import summarize  # noqa: F401
from jaxdrive.sim.policy import check_q, load_q, overtaking_q  # noqa: F401
from jaxdrive.sim.rollout import (  # noqa: F401
    CHUNK,
    block,
    blocks,
    compiled,
    compiled_sharded,
    period,
    rollout,
    simulate,
    simulate_batch,
    step_with_action,
)
from jaxdrive.sim.scenario import compiled_scenarios, simulate_scenario, summarize_events  # noqa: F401
from jaxdrive.sim.scenes import fixed_scene, random_scene, random_scenes, spawn_clear  # noqa: F401
from jaxdrive.sim.state import Metrics, Record, Scene, SimState, init_state  # noqa: F401
