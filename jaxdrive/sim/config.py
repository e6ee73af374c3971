"""Static SimConfig (shapes, step counts, flags: changing one recompiles) and traced SimParams (every
physical constant, rate, threshold and design table: one compiled function serves any values).

SimParams can be batched per scene: stack instances along a leading axis (``stack_params``) and run them
with ``rollout.compiled(..., batched_params=True)``, e.g. one traffic density, friction or TV-model mix
per scene of a sweep.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive.errors import ParameterError, check_finite, check_int, check_range
from jaxdrive.kernels import vehicle as veh
from jaxdrive.params import Validated, as_real, is_concrete, pytree_dataclass

HV = 0  # slot of the host vehicle
INTEGRATORS = ("rk4", "heun")
BEYOND_PEAK = ("literal", "saturate")
# Physics step per vehicle mode [s]: the default and the RK4 stability bound (rolling rear wheel is stable
# at 5-10 ms; the wheel-speed state of eq. (25) is stiff).
# Kinematic bicycle: no tyre slip state, any dt the zero-order hold allows (block_period at most).
DT_DEFAULT = {"rolling": 0.01, "full": 0.001, "kinematic": 0.05}
DT_MAX = {"rolling": 0.02, "full": 0.002, "kinematic": 0.1}
DT_MIN = 1e-5  # below it a run's step count overflows the integer step counters long before it is useful [s]
PERIOD_MAX = {"decision_period": 60.0, "block_period": 1.0}  # upper bounds of SimConfig's periods [s]
MOBIL_PERIOD = 0.2  # longest default IDM / MOBIL decision period [s] (SUMO decides every step) [choice]


def default_dt(mode: str) -> float:
    """The physics step used for a vehicle mode when none is given (the one rule of CLI, sim and env)."""
    if mode not in DT_DEFAULT:
        raise ParameterError("mode", f"one of {veh.MODES}", mode)
    return DT_DEFAULT[mode]


def check_dt(dt, mode: str) -> float:
    """Validated physics step for ``mode``: in [DT_MIN, DT_MAX[mode]]."""
    hi = DT_MAX[mode] if mode in DT_MAX else default_dt(mode)
    v = check_finite("dt", dt) if not isinstance(dt, str) else None
    if v is None or not DT_MIN <= v <= hi:
        raise ParameterError("dt", f"in [{DT_MIN:g}, {hi:g}] s for mode {mode!r} (RK4 stability)", dt)
    return v


def _is_multiple(a, b):
    r = a / b
    return abs(r - round(r)) < 1e-6 and round(r) >= 1


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static configuration. ``dt=None`` takes ``default_dt(mode)``."""

    n_vehicles: int = 16  # HV + max TVs
    dt: float | None = None  # physics step [s]
    decision_period: float = 1.0  # [s]
    block_period: float = 0.1  # leader / collision / metric period [s]
    # IDM / MOBIL lane-change decision period [s], a whole multiple of block_period dividing decision_period;
    # None: the longest such period up to MOBIL_PERIOD
    mobil_period: float | None = None
    mode: str = "rolling"  # vehicle model (fidelity), "kinematic" | "rolling" | "full"
    brakes: str = "rear"  # "rear" (the paper's rear-wheel-only braking) | "both" (both axles, up to mu g)
    # magic formula beyond the peak slip (kernels.tire): "saturate", since eq. (7)'s "literal" force with C = 5.4
    # falls to zero at tan(alpha) = 0.1686 and 0.6, where a steered front tyre can hold a car straight off its
    # lane centre (docs/model.md §3)
    beyond_peak: str = "saturate"
    record: bool = False  # keep per-block snapshots for rendering
    integrator: str = "rk4"  # "rk4" (kernels.vehicle.rk4_soa) | "heun" (2-stage, half the cost)
    # False: no TV follows the MDP's cells (every TV IDM / MOBIL, sim.scenario), so at a decision only the HV
    # reads its dynamic cells; the same results, the TVs' unused occupancy skipped (sim.scenario sets it)
    cell_tvs: bool = True

    def __post_init__(self):
        object.__setattr__(self, "n_vehicles", check_int("n_vehicles", self.n_vehicles, 2, 4096))
        if self.mode not in veh.MODES:
            raise ParameterError("mode", f"one of {veh.MODES}", self.mode)
        if self.brakes not in veh.BRAKES:
            raise ParameterError("brakes", f"one of {veh.BRAKES}", self.brakes)
        if self.integrator not in INTEGRATORS:
            raise ParameterError("integrator", "'rk4' or 'heun'", self.integrator)
        if self.beyond_peak not in BEYOND_PEAK:
            raise ParameterError("beyond_peak", "'literal' or 'saturate'", self.beyond_peak)
        if not isinstance(self.cell_tvs, bool):
            raise ParameterError("cell_tvs", "True or False", self.cell_tvs)
        object.__setattr__(self, "dt", default_dt(self.mode) if self.dt is None else check_dt(self.dt, self.mode))
        for name, hi in PERIOD_MAX.items():
            object.__setattr__(self, name, check_range(name, getattr(self, name), 0.0, hi, lo_open=True))
        if not _is_multiple(self.block_period, self.dt):
            raise ParameterError("block_period", f"a whole multiple of dt = {self.dt:g} s", self.block_period)
        if not _is_multiple(self.decision_period, self.block_period):
            raise ParameterError("decision_period", f"a whole multiple of block_period = {self.block_period:g} s",
                                 self.decision_period)
        object.__setattr__(self, "mobil_period", self._mobil_period())

    def _mobil_period(self) -> float:
        bpd = self.blocks_per_decision
        if self.mobil_period is None:
            k = max([k for k in range(1, bpd + 1) if bpd % k == 0 and k * self.block_period <= MOBIL_PERIOD + 1e-9],
                    default=1)
            return k * self.block_period
        v = check_range("mobil_period", self.mobil_period, 0.0, self.decision_period, lo_open=True)
        k = v / self.block_period
        if not (_is_multiple(v, self.block_period) and bpd % round(k) == 0):
            raise ParameterError("mobil_period", f"a whole multiple of block_period = {self.block_period:g} s that "
                                 f"divides decision_period = {self.decision_period:g} s", self.mobil_period)
        return v

    @property
    def steps_per_block(self) -> int:
        return int(round(self.block_period / self.dt))

    @property
    def blocks_per_decision(self) -> int:
        return int(round(self.decision_period / self.block_period))

    @property
    def blocks_per_mobil(self) -> int:
        return int(round(self.mobil_period / self.block_period))


_NESTED = ("ctrl", "tyre", "types", "scenario")  # validated by their own classes
_TABLES = ("gains_G", "gains_H", "lc_table", "lc_len", "lc_kappa", "type_probs", "tv_probs",
           "hv_input")  # None until designed (hv_input: None unless set)
# Documented physical range of each scalar SimParams field: name -> (lo, hi, unit, lo open) [choice: wide bounds
# around the defaults, tight only where the design tables end (hv_v_max <= 40 m/s: GAIN_SPEEDS)]
SIM_RANGES = {
    "lane_width": (0.0, 10.0, "m", True),
    "hv_headway": (0.0, 10.0, "s", True),
    "tv_headway": (0.0, 10.0, "s", True),
    "cell_dt": (0.0, 10.0, "s", True),
    "tv_cell_dt": (0.0, 30.0, "s", True),
    "standstill_gap": (0.0, 50.0, "m", False),
    "hv_v_max": (0.0, 40.0, "m/s (gain schedule range)", True),
    "kappa_design": (0.0, 1.0, "1/m", True),
    "kappa_margin": (0.0, 1.0, "(kappa_bar within mu g / V^2)", True),
    "lookahead": (0.0, 1000.0, "m", False),
    "kappa_threshold": (0.0, 1.0, "1/m", False),
    "spawn": (0.0, 1.0, "", False),
    "tv_random": (0.0, 1.0, "", False),
    "spawn_prob": (0.0, 1.0, "", False),
    "spawn_min": (0.0, 2000.0, "m", True),
    "spawn_max": (0.0, 2000.0, "m", True),
    "spawn_margin": (0.0, 100.0, "m", False),
    "spawn_decel": (0.0, 30.0, "m/s^2", True),
    "despawn": (0.0, 5000.0, "m", True),
    "keep_tvs": (-1.0, 4096.0, "(-1: fill every free slot)", False),
    "hv_hold": (0.0, 60.0, "s", True),
    "tv_maintain_hold": (0.0, 60.0, "s", True),
    "brake_hold": (0.0, 60.0, "s", True),
    "brake_light": (-30.0, 0.0, "m/s^2", False),
    "hard_brake": (-30.0, 0.0, "m/s^2", False),
    "lc_done_dist": (0.0, 10.0, "m", True),
    "lc_done_angle": (0.0, 1.5, "rad", True),
    "lc_timeout": (0.0, 1000.0, "m", True),
}


@pytree_dataclass
class SimParams(Validated):
    """Traced simulator parameters. Scalars may be arrays with a leading scene axis (see module doc)."""

    ctrl: Any = None  # params.ControllerParams
    tyre: Any = None  # params.TyreParams
    types: Any = None  # design.VehicleTypes: sedan, truck, motorcycle along a leading axis
    gains_G: Any = None  # (3, n_v, 4) ORT feedback over design.GAIN_SPEEDS per type
    gains_H: Any = None  # (3, n_v) ORT feedforward
    lc_table: Any = None  # (n_k, M, 3) Algorithm-2 lateral offset / heading / curvature on a uniform grid
    lc_len: Any = None  # (n_k,) longitudinal length of each path [m]
    lc_kappa: Any = None  # (n_k,) kappa_bar of each path
    type_probs: Any = None  # (3,) spawn type probabilities
    tv_probs: Any = None  # (5,) MDP TV action probabilities
    lane_width: float = 4.0  # the lane width the paths were planned for [m]
    hv_headway: float = 1.2  # Delta T of eq. (3) [s]
    tv_headway: float = 0.7  # Delta T of eq. (4) [s]
    cell_dt: float = 1.0  # Delta t of eq. (4) (HV's view) [s]
    tv_cell_dt: float = 3.0  # Delta t of the TVs' own (safety-filter) cells and of lane-change checks [s]
    standstill_gap: float = 2.0  # gap at standstill of eq. (22) [m]
    hv_v_max: float = 30.0  # HV's top set-point [m/s]
    kappa_design: float = 0.1  # design kappa_bar of a lane change [1/m]
    kappa_margin: float = 0.8  # kappa_bar <= margin mu g / V^2
    lookahead: float = 30.0  # curvature-mode look-ahead [m]
    kappa_threshold: float = 1e-3  # |kappa| below = straight [1/m]
    spawn: float = 1.0  # 1 = TVs enter and leave around the HV, 0 = closed scene
    tv_random: float = 1.0  # 1 = TVs draw random actions, 0 = TVs only maintain
    spawn_prob: float = 0.5  # per free slot and decision
    spawn_min: float = 90.0  # spawn distance range from the HV (ahead or behind) [m]
    spawn_max: float = 170.0
    spawn_margin: float = 5.0  # extra clearance of a new vehicle beyond its safe following distance [m]
    spawn_decel: float = 2.5  # deceleration assumed to close a speed difference at spawn [m/s^2]
    despawn: float = 200.0  # TVs further than this from the HV leave [m]
    keep_tvs: float = -1.0  # respawn only while fewer TVs than this are in the scene (its density); -1: no cap
    hv_hold: float = 1.0  # HV maneuver duration (= decision period) [s]
    tv_maintain_hold: float = 3.0  # [s]
    brake_hold: float = 1.0  # [s]
    brake_light: float = -0.5  # brake light on below this commanded acceleration [m/s^2]
    hard_brake: float = -4.0  # hard braking threshold [m/s^2]
    lc_done_dist: float = 0.1  # lane change ends within this lateral error [m]
    lc_done_angle: float = 0.0524  # ... and heading error [rad] (3 deg)
    lc_timeout: float = 80.0  # a lane change not done this far past its path's end is force-closed [m]
    scenario: Any = None  # scenario.ScenarioParams of the scene (TV models, drivers, event, mu); None = paper
    hv_input: Any = None  # (2,) HV acceleration [m/s^2] and steer [rad] instead of its controllers; None = controllers

    def __post_init__(self):
        # type and finiteness of every concrete field, float or array (tracers skip: params.as_real / is_concrete)
        vals = {}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if f.name in _NESTED or not is_concrete(val) or (val is None and f.name in _TABLES):
                continue
            vals[f.name] = as_real("SimParams", f.name, val)
        self._validate(vals)

    def _validate(self, v):
        for name, (lo, hi, unit, lo_open) in SIM_RANGES.items():
            left = "(" if lo_open else "["
            self._need(v, name, lambda x, lo=lo, hi=hi, o=lo_open: ((x > lo) if o else (x >= lo)) & (x <= hi),
                       f"in {left}{lo:g}, {hi:g}] {unit}".rstrip())
        self._need(v, "spawn", lambda x: (x == 0) | (x == 1), "0 or 1")
        self._need(v, "tv_random", lambda x: (x == 0) | (x == 1), "0 or 1")
        for name in ("type_probs", "tv_probs"):
            self._need(v, name, lambda x: np.all(x >= 0) & np.all(np.abs(np.sum(x, -1) - 1) < 1e-5),
                       "non-negative weights summing to 1 (make_params normalises)")
        if "spawn_min" in v and "spawn_max" in v and not np.all(
                (0 < v["spawn_min"]) & (v["spawn_min"] < v["spawn_max"])):
            raise ParameterError("SimParams.spawn_min", "in (0, spawn_max)", v["spawn_min"].tolist())
        if "despawn" in v and "spawn_max" in v and not np.all(v["despawn"] > v["spawn_max"]):
            raise ParameterError("SimParams.despawn", "> spawn_max", v["despawn"].tolist())


def stack_params(params_list) -> SimParams:
    """Per-scene SimParams stacked along a leading axis (all built with the same table sizes)."""
    if not params_list:
        raise ParameterError("params_list", "a non-empty list of SimParams", params_list)
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *params_list)
