"""Continuous highway traffic simulator of Section VI (SPEC.md §8): policy -> dynamic cells -> maneuver ->
Algorithm-2 path -> speed / ORT control -> nonlinear single-track dynamics, for the HV and every TV.

Layout of one scene (fixed shapes, padded): N vehicles, slot 0 is the HV, slots 1..N-1 are TVs with a
validity mask. Each vehicle has a type (sedan, truck, motorcycle: length, width, mass, inertia, axle
distances) and signal lights (turn signal = sign of its pending lane change, brake light = commanded
deceleration below ``brake_light`` m/s^2).

Time structure (all lax.scan, no Python control flow on traced values):
- a *decision* every ``decision_period`` (1 s): a sequential scan over the vehicles (HV first) so that two
  vehicles never claim the same gap in the same instant. Far TVs are removed and free slots respawn ahead /
  behind the HV outside its view. The HV's dynamic cells (eqs. 3-4) give its 3x3 occupancy and MDP state
  index; the greedy action of Q (or a user policy) becomes a maneuver; an action the cells mark unsafe is
  replaced by maintain and counted. TVs draw actions with the MDP's probabilities restricted to the actions
  their own (stricter, horizon ``tv_cell_dt``) cells allow, so a TV never causes an accident.
- *blocks* of ``block_period`` (0.1 s): leaders are recomputed, collisions (oriented-box SAT), gaps, TTC,
  hard braking, lane departure and off-road are measured, lane changes are closed.
- *physics steps* of ``dt``: Frenet projection, ORT lateral control (eqs. 31-33) on the lane or the
  Algorithm-2 lane-change path (planned in (s, d), reference curvature kappa_road + kappa_path), speed /
  gap control (eqs. 22-26, saturation 24/30), RK4 on the single-track model (kernels.vehicle).

Vehicle model: ``mode="rolling"`` (rolling rear wheel, default, stable at 5-10 ms; default dt = 10 ms) or
``mode="full"`` (wheel-speed state of eq. 25; stiff, use dt <= 1 ms).

Maneuvers (SPEC.md §8): maintain holds the current speed for ``hv_hold`` (HV) / ``tv_maintain_hold`` (TV)
seconds; accelerate raises the set-point by ControllerParams.accel_increment up to the type's (HV's) max
speed; brake lowers it to brake_factor x speed for ``brake_hold``; every maneuver also keeps the gap of
eq. (22) (headway ``hv_headway`` / ``tv_headway`` + ``standstill_gap``) to its leader: the set-point never
overrides the gap. A lane change follows the Algorithm-2 path with kappa_bar = min(kappa_design,
kappa_margin mu g / V^2) (rounded down to a precomputed table of paths) and ends within 0.1 m / 3 deg of
the target lane centre after the path's end.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import road as rd
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import cells, tire, traffic
from jaxdrive.kernels import control as ctl
from jaxdrive.kernels import vehicle as veh
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams, _Validated, pytree_dataclass

MAINTAIN, ACCELERATE, BRAKE, LEFT, RIGHT = range(5)
SEDAN, TRUCK, MOTORCYCLE = range(3)
TYPE_NAMES = ("sedan", "truck", "motorcycle")
HV = 0
# Vehicle types [choice]: sedan = Table II; truck and motorcycle scaled (I_z ~ 1.22 m lf lr as Table II).
TYPE_TABLE = {
    "length": (4.5, 12.0, 2.2),
    "width": (1.8, 2.5, 0.8),
    "mass": (850.0, 8000.0, 250.0),
    "yaw_inertia": (1401.0, 85400.0, 150.0),
    "wheel_inertia": (0.6, 5.6, 0.18),
    "lf": (1.5, 3.5, 0.7),
    "lr": (0.9, 2.5, 0.7),
    "cg_height": (0.5, 1.2, 0.5),
    "v_max": (28.0, 24.0, 30.0),
    "v_min": (15.0, 14.0, 15.0),
}
GAIN_SPEEDS = np.arange(2.0, 40.01, 2.0)  # ORT gain schedule grid [m/s]
LC_KAPPAS = np.geomspace(0.002, 0.3, 40)  # lane-change path table grid of kappa_bar [1/m]
LC_SAMPLES = 48


# ------------------------------------------------------------------------------------------------ config

@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static configuration: shapes, steps and flags (changing any of these recompiles)."""

    n_vehicles: int = 16  # HV + max TVs
    dt: float = 0.01  # physics step [s]
    decision_period: float = 1.0  # [s]
    block_period: float = 0.1  # leader / collision / metric period [s]
    mode: str = "rolling"  # vehicle model, "rolling" | "full"
    beyond_peak: str = "literal"
    record: bool = False  # keep per-block snapshots for rendering
    integrator: str = "rk4"  # "rk4" (kernels.vehicle.rk4_step) | "heun" (2-stage, half the cost)
    policy: Any = None  # optional callable(key, q, kappa_mode, index, bits) -> action; default greedy Q

    def __post_init__(self):
        if int(self.n_vehicles) != self.n_vehicles or self.n_vehicles < 2:
            raise ParameterError("n_vehicles", "an integer >= 2 (HV + at least one TV slot)", self.n_vehicles)
        if self.mode not in veh.MODES:
            raise ParameterError("mode", f"one of {veh.MODES}", self.mode)
        if self.integrator not in ("rk4", "heun"):
            raise ParameterError("integrator", "'rk4' or 'heun'", self.integrator)
        if self.beyond_peak not in ("literal", "saturate"):
            raise ParameterError("beyond_peak", "'literal' or 'saturate'", self.beyond_peak)
        hi = 0.02 if self.mode == "rolling" else 0.002
        if not (0 < self.dt <= hi):
            raise ParameterError("dt", f"in (0, {hi:g}] s for mode {self.mode!r} (RK4 stability)", self.dt)
        for name in ("decision_period", "block_period"):
            if not getattr(self, name) > 0:
                raise ParameterError(name, "> 0 s", getattr(self, name))
        if not _is_multiple(self.block_period, self.dt):
            raise ParameterError("block_period", f"a whole multiple of dt = {self.dt:g} s", self.block_period)
        if not _is_multiple(self.decision_period, self.block_period):
            raise ParameterError("decision_period", f"a whole multiple of block_period = {self.block_period:g} s",
                                 self.decision_period)

    @property
    def steps_per_block(self) -> int:
        return int(round(self.block_period / self.dt))

    @property
    def blocks_per_decision(self) -> int:
        return int(round(self.decision_period / self.block_period))


def _is_multiple(a, b):
    r = a / b
    return abs(r - round(r)) < 1e-6 and round(r) >= 1


@pytree_dataclass
class SimParams(_Validated):
    """Traced simulator parameters (one compiled function serves any values; vmap for sweeps)."""

    ctrl: Any = None  # ControllerParams
    tyre: Any = None  # TyreParams
    types: Any = None  # dict of (3,) arrays, TYPE_TABLE keys
    gains_G: Any = None  # (3, n_v, 4) ORT feedback over GAIN_SPEEDS per type
    gains_H: Any = None  # (3, n_v) ORT feedforward
    lc_table: Any = None  # (n_k, M, 3) Algorithm-2 lateral offset / heading / curvature on a uniform grid
    lc_len: Any = None  # (n_k,) longitudinal length of each path [m]
    lc_kappa: Any = None  # (n_k,) kappa_bar of each path
    lane_width: float = 4.0  # the lane width the paths were planned for
    hv_headway: float = 1.2  # Delta T of eq. (3) [s]
    tv_headway: float = 0.7  # Delta T of eq. (4) [s]
    cell_dt: float = 1.0  # Delta t of eq. (4) (HV's view) [s]
    tv_cell_dt: float = 3.0  # Delta t of the TVs' own (safety-filter) cells and of lane-change checks [s]
    standstill_gap: float = 2.0  # [m]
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
    despawn: float = 200.0  # TVs further than this from the HV leave [m]
    type_probs: Any = None  # (3,) spawn type probabilities
    tv_probs: Any = None  # (5,) MDP TV action probabilities
    hv_hold: float = 1.0  # HV maneuver duration (= decision period) [s]
    tv_maintain_hold: float = 3.0  # [s]
    brake_hold: float = 1.0  # [s]
    brake_light: float = -0.5  # brake light on below this commanded acceleration [m/s^2]
    hard_brake: float = -4.0  # hard braking threshold [m/s^2]
    lc_done_dist: float = 0.1  # lane change ends within this lateral error [m]
    lc_done_angle: float = 0.0524  # ... and heading error [rad] (3 deg)

    def __post_init__(self):
        vals = {}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if isinstance(val, (int, float, np.floating, np.integer)) and not isinstance(val, bool):
                if not np.isfinite(val):
                    raise ParameterError(f"SimParams.{f.name}", "finite", val)
                vals[f.name] = np.asarray(val, float)
        self._validate(vals)

    def _validate(self, v):
        for name in ("hv_headway", "tv_headway", "cell_dt", "tv_cell_dt", "hv_v_max", "kappa_design",
                     "kappa_margin", "spawn_max", "despawn", "hv_hold", "tv_maintain_hold", "brake_hold",
                     "lane_width", "lc_done_dist", "lc_done_angle"):
            self._need(v, name, lambda x: x > 0, "> 0")
        self._need(v, "standstill_gap", lambda x: x >= 0, ">= 0 m")
        self._need(v, "hv_v_max", lambda x: x <= 40.0, "<= 40 m/s (gain schedule range)")
        self._need(v, "spawn_prob", lambda x: (x >= 0) & (x <= 1), "in [0, 1]")
        self._need(v, "spawn", lambda x: (x == 0) | (x == 1), "0 or 1")
        self._need(v, "tv_random", lambda x: (x == 0) | (x == 1), "0 or 1")
        self._need(v, "kappa_margin", lambda x: x <= 1, "<= 1 (kappa_bar within mu g / V^2)")
        if "spawn_min" in v and "spawn_max" in v and not np.all(
                (0 < v["spawn_min"]) & (v["spawn_min"] < v["spawn_max"])):
            raise ParameterError("SimParams.spawn_min", "in (0, spawn_max)", float(v["spawn_min"]))
        if "despawn" in v and "spawn_max" in v and not np.all(v["despawn"] > v["spawn_max"]):
            raise ParameterError("SimParams.despawn", "> spawn_max", float(v["despawn"]))


def vehicle_params(types, k) -> VehicleParams:
    """VehicleParams of type index k (any shape) from the type table (no validation: traced)."""
    g = lambda name: jnp.asarray(types[name])[k]
    vp = object.__new__(VehicleParams)
    base = VehicleParams()
    for f in dataclasses.fields(VehicleParams):
        object.__setattr__(vp, f.name, getattr(base, f.name) + 0.0 * g("mass"))
    for name in ("mass", "yaw_inertia", "wheel_inertia", "lf", "lr", "cg_height"):
        object.__setattr__(vp, name, g(name))
    object.__setattr__(vp, "wheelbase", g("lf") + g("lr"))
    return vp


_lat_models = jax.jit(jax.vmap(lambda v, vp, ty: ctl.lateral_model(v, vp, ty), in_axes=(0, None, None)))
_feedforwards = jax.jit(jax.vmap(lambda a, b, e, c, g: ctl.ort_feedforward(a, b, e, c, g)[0]))


@functools.lru_cache(maxsize=8)
def _design_tables(type_key, lane_width, ctrl_key):
    """Host-side (cached): ORT gain schedules per type (LQR + regulator eqs. 33) and the Algorithm-2 family."""
    from jaxdrive import tracking
    from jaxdrive.kernels import bezier

    types = dict(type_key)
    ctrl = ControllerParams(**dict(ctrl_key))
    Q = np.diag([ctrl.lqr_q_beta, ctrl.lqr_q_r, ctrl.lqr_q_dy, ctrl.lqr_q_dpsi]).astype(float)
    Gs, Hs = [], []
    with jax.enable_x64(True):
        speeds = jnp.asarray(GAIN_SPEEDS, jnp.float64)
        for k in range(len(TYPE_NAMES)):
            vp = VehicleParams(mass=types["mass"][k], yaw_inertia=types["yaw_inertia"][k],
                               wheel_inertia=types["wheel_inertia"][k], lf=types["lf"][k], lr=types["lr"][k],
                               wheelbase=types["lf"][k] + types["lr"][k], cg_height=types["cg_height"][k])
            A, B, E, C = _lat_models(speeds, vp, TyreParams())
            G = np.stack([tracking.lqr_gain(np.asarray(A[j]), np.asarray(B[j]), Q, ctrl.lqr_r)
                          for j in range(len(GAIN_SPEEDS))])
            for j in range(len(GAIN_SPEEDS)):
                if not np.max(np.linalg.eigvals(np.asarray(A[j]) + np.outer(np.asarray(B[j]), G[j])).real) < 0:
                    raise ParameterError("ControllerParams.lqr_*", "weights giving a Hurwitz A + B G", ctrl_key)
            H = _feedforwards(A, B, E, C, jnp.asarray(G))
            Gs.append(G)
            Hs.append(np.asarray(H))
    kb = jnp.asarray(LC_KAPPAS, jnp.float32)
    tab = jax.jit(jax.vmap(lambda k: bezier.lane_change_table(float(lane_width), k, side=1.0, n=401, n_lead=1)))(kb)
    i0, i1 = int(tab.i_begin[0]), int(tab.i_end[0])
    uu = np.linspace(0.0, 1.0, LC_SAMPLES)
    tabs, lens = [], []
    for j in range(len(LC_KAPPAS)):
        x, y, h, kap = (np.asarray(a[j])[i0:i1 + 1] for a in (tab.x, tab.y, tab.heading, tab.curvature))
        L = x[-1] - x[0]
        u = x[0] + uu * L
        tabs.append(np.stack([np.interp(u, x, y), np.interp(u, x, h - h[0]), np.interp(u, x, kap)], -1))
        lens.append(L)
    return np.stack(Gs), np.stack(Hs), np.stack(tabs), np.asarray(lens)


def make_params(lane_width=4.0, ctrl=None, tyre=None, types=None, **kw) -> SimParams:
    """Validated SimParams with gain schedules and lane-change paths designed for ``lane_width`` (host)."""
    ctrl = ctrl or ControllerParams()
    tyre = tyre or TyreParams()
    types = {k: tuple(float(x) for x in v) for k, v in (types or TYPE_TABLE).items()}
    for k, v in types.items():
        if len(v) != 3 or not all(np.isfinite(v)) or not all(x > 0 for x in v):
            raise ParameterError(f"types.{k}", "3 positive finite numbers (sedan, truck, motorcycle)", v)
    if not np.isfinite(lane_width) or lane_width <= 0:
        raise ParameterError("lane_width", "> 0 m", lane_width)
    ctrl_key = tuple((f.name, float(getattr(ctrl, f.name))) for f in dataclasses.fields(ControllerParams))
    G, H, tab, lens = _design_tables(tuple(sorted(types.items())), float(lane_width), ctrl_key)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    probs = kw.pop("type_probs", (0.7, 0.2, 0.1))
    tv_probs = kw.pop("tv_probs", traffic.TV_PROBS)
    for name, p, n in (("type_probs", probs, 3), ("tv_probs", tv_probs, 5)):
        p = np.asarray(p, float)
        if p.shape != (n,) or np.any(p < 0) or not p.sum() > 0:
            raise ParameterError(name, f"{n} non-negative weights with a positive sum", p.tolist())
    return SimParams(ctrl=ctrl, tyre=tyre, types={k: f32(v) for k, v in types.items()}, gains_G=f32(G),
                     gains_H=f32(H), lc_table=f32(tab), lc_len=f32(lens), lc_kappa=f32(LC_KAPPAS),
                     lane_width=float(lane_width), type_probs=f32(np.asarray(probs) / np.sum(probs)),
                     tv_probs=f32(np.asarray(tv_probs) / np.sum(tv_probs)), **kw)


# ------------------------------------------------------------------------------------------------ state

class Scene(NamedTuple):
    """Initial scene (N slots, slot 0 = HV): Frenet position, lane, speed, type, validity."""

    s: jax.Array
    lane: jax.Array
    v: jax.Array
    vtype: jax.Array
    valid: jax.Array


class Metrics(NamedTuple):
    """Per-scene safety / behaviour metrics (SPEC.md §8)."""

    collisions: jax.Array  # all colliding pairs (onsets)
    hv_collisions: jax.Array  # pairs involving the HV
    tv_caused: jax.Array  # collisions whose responsible vehicle is a TV
    hv_caused: jax.Array  # collisions whose responsible vehicle is the HV
    first_collision_t: jax.Array  # time of the first collision (inf if none)
    lane_changes: jax.Array  # HV lane changes started
    tv_lane_changes: jax.Array
    unsafe_actions: jax.Array  # HV actions the cells marked unsafe (replaced by maintain)
    lc_timeouts: jax.Array  # lane changes force-closed
    hard_brakes: jax.Array  # HV decelerations below hard_brake (onsets)
    lane_departures: jax.Array  # HV off its lane centre by > W/2 while not changing lane (onsets)
    off_road: jax.Array  # HV body beyond the road edge (onsets)
    min_gap: jax.Array  # HV bumper gap to its leader [m]
    min_ttc: jax.Array  # HV time-to-collision to its leader [s]
    speed_sum: jax.Array
    n_samples: jax.Array
    distance: jax.Array  # HV arc length travelled [m]


class SimState(NamedTuple):
    x: jax.Array  # (N, 7) vehicle states
    valid: jax.Array  # (N,) bool
    vtype: jax.Array  # (N,) int32
    lane: jax.Array  # (N,) current (origin) lane
    target: jax.Array  # (N,) target lane (= lane when not changing)
    maneuver: jax.Array  # (N,) current action 0..4
    timer: jax.Array  # (N,) remaining hold [s]
    v_set: jax.Array  # (N,) speed set-point [m/s]
    lc_k: jax.Array  # (N,) lane-change path index
    lc_s0: jax.Array  # (N,) path start s
    lc_d0: jax.Array  # (N,) path start d (origin lane centre)
    acc: jax.Array  # (N,) last commanded acceleration
    leader: jax.Array  # (N,) leader slot or -1
    overlap: jax.Array  # (N, N) bool, pairs overlapping at the last block
    flags: jax.Array  # (3,) HV onset flags: hard brake, lane departure, off-road
    v_prev: jax.Array  # HV speed at the previous block
    s_start: jax.Array  # HV s at reset
    t: jax.Array  # time [s]
    hv_bits: jax.Array  # HV neighbour bits at the last decision
    hv_index: jax.Array  # HV full state index (kappa*320 + s) at the last decision
    hv_action: jax.Array  # HV executed action at the last decision
    metrics: Metrics


class Record(NamedTuple):
    """Per-block snapshot (with SimConfig.record)."""

    pose: jax.Array  # (N, 3) X, Y, psi
    s: jax.Array  # (N,)
    d: jax.Array
    v: jax.Array
    valid: jax.Array
    vtype: jax.Array
    signal: jax.Array  # (N,) +1 left, -1 right, 0 off
    brake: jax.Array  # (N,) bool
    hv_bits: jax.Array
    hv_action: jax.Array
    t: jax.Array


def _metrics0():
    z = jnp.zeros((), jnp.int32)
    inf = jnp.asarray(jnp.inf, jnp.float32)
    zf = jnp.zeros((), jnp.float32)
    return Metrics(z, z, z, z, inf, z, z, z, z, z, z, z, inf, inf, zf, z, zf)


def _tv(p, vtype, name):
    return jnp.asarray(p.types[name])[vtype]


def init_state(scene: Scene, params: SimParams, road: rd.Road) -> SimState:
    """SimState from a Scene: vehicles on their lane centres, heading along the road, rolling wheels."""
    N = scene.s.shape[0]
    s = jnp.asarray(scene.s, jnp.float32)
    lane = jnp.asarray(scene.lane, jnp.int32)
    v = jnp.asarray(scene.v, jnp.float32)
    vtype = jnp.asarray(scene.vtype, jnp.int32)
    valid = jnp.asarray(scene.valid, bool)
    d = rd.lane_center(road, lane)
    X, Y, th = rd.frenet_to_global(road, s, d)
    rw = VehicleParams().wheel_radius
    z = jnp.zeros_like(v)
    x = jnp.stack([v, z, z, v / rw, X, Y, th], axis=-1)
    zi = jnp.zeros(N, jnp.int32)
    return SimState(x=x, valid=valid, vtype=vtype, lane=lane, target=lane, maneuver=zi, timer=z, v_set=v,
                    lc_k=zi, lc_s0=s, lc_d0=d, acc=z, leader=zi - 1, overlap=jnp.zeros((N, N), bool),
                    flags=jnp.zeros(3, bool), v_prev=v[0], s_start=s[0], t=jnp.zeros((), jnp.float32),
                    hv_bits=jnp.zeros((), jnp.int32), hv_index=jnp.zeros((), jnp.int32),
                    hv_action=jnp.zeros((), jnp.int32), metrics=_metrics0())


# ---------------------------------------------------------------------------------------------- geometry

def _lane_sets(lane, target, lane_d):
    return jnp.stack([lane, target, lane_d], axis=-1)  # (N, 3)


def _share_lane(la, lb):
    """la (..., 3), lb (..., 3) -> any common lane."""
    return jnp.any(la[..., :, None] == lb[..., None, :], axis=(-1, -2))


def _leaders(s, lanes, valid):
    """Nearest valid vehicle ahead sharing a lane (N,) (-1 none)."""
    N = s.shape[0]
    ahead = s[None, :] - s[:, None]  # (i, j): s_j - s_i
    same = _share_lane(lanes[:, None, :], lanes[None, :, :])
    ok = valid[None, :] & valid[:, None] & same & (ahead > 0) & ~jnp.eye(N, dtype=bool)
    dist = jnp.where(ok, ahead, jnp.inf)
    j = jnp.argmin(dist, axis=1)
    return jnp.where(jnp.isfinite(jnp.min(dist, axis=1)), j, -1).astype(jnp.int32)


def box_corners(X, Y, psi, length, width):
    """Corners (..., 4, 2) of oriented boxes centred at (X, Y)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    hl, hw = 0.5 * length, 0.5 * width
    lx = jnp.array([1.0, 1.0, -1.0, -1.0])
    ly = jnp.array([1.0, -1.0, -1.0, 1.0])
    dx = hl[..., None] * lx * c[..., None] - hw[..., None] * ly * s[..., None]
    dy = hl[..., None] * lx * s[..., None] + hw[..., None] * ly * c[..., None]
    return jnp.stack([X[..., None] + dx, Y[..., None] + dy], axis=-1)


def sat_overlap(X, Y, psi, length, width):
    """(N, N) bool: oriented boxes overlap, separating-axis test on the 4 box axes of each pair."""
    corners = box_corners(X, Y, psi, length, width)  # (N, 4, 2)
    axes = jnp.stack([jnp.stack([jnp.cos(psi), jnp.sin(psi)], -1), jnp.stack([-jnp.sin(psi), jnp.cos(psi)], -1)],
                     axis=1)  # (N, 2, 2)
    proj = jnp.einsum("jcx,iax->ijac", corners, axes)  # project corners of j on axes of i: (i, j, 2, 4)
    centre = jnp.einsum("ix,iax->ia", jnp.stack([X, Y], -1), axes)  # (i, 2)
    half = jnp.stack([0.5 * length, 0.5 * width], -1)  # (i, 2)
    lo = jnp.min(proj, -1)
    hi = jnp.max(proj, -1)
    sep_i = (lo > centre[:, None, :] + half[:, None, :]) | (hi < centre[:, None, :] - half[:, None, :])
    sep_i = jnp.any(sep_i, -1)  # separated along an axis of i
    sep = sep_i | sep_i.T
    return ~sep & ~jnp.eye(X.shape[0], dtype=bool)


def occupancy(i, s, v, length, headway, lanes, acc, valid, n_lanes, lane_i, cell_dt, brake_light=-0.5):
    """Dynamic-cell occupancy (eqs. 3-4) of vehicle i's 3x3 block -> 8 neighbour bits (FL..BR, off-road 0).

    Thin adapter over kernels.cells.occupancy (the one implementation): ego i is the "HV" of the grid (cell
    L = dT_i V_i + l_i, eq. 3); every other valid vehicle j is a "TV" with its own headway dT_j, lanes
    min..max of ``lanes[j]`` (own, target, measured), cell L_j = dT_j V_j + l_j + |dV| dt centred at
    s_j + dV dt / 2 (dV = V_j - V_i < 0 moves a slower vehicle's cell back, SPEC §2), extended backward by
    its braking distance (-a_j) dt^2 / 2 when its brake light is lit (a_j < brake_light). A vehicle in the
    ego's own lane in the middle row counts as front (ahead) or back (behind).
    """
    N = s.shape[0]
    W = 1.0  # lanes are passed as indices: ego "d" = lane centre in lane-width units
    brake = acc < brake_light
    tvs = cells.Vehicles(s=s, d=jnp.zeros_like(s), v=v, length=length, width=jnp.zeros_like(s),
                         signal=jnp.zeros_like(s), brake=brake.astype(s.dtype))
    ego = cells.Vehicles(s=s[i], d=lane_i + 0.5, v=v[i], length=length[i], width=0.0, signal=0.0, brake=0.0)
    cp = cells.CellParams(dT_hv=headway[i], dT_tv=headway, dt=cell_dt, a_brake=jnp.maximum(-acc, 0.0))
    others = valid & (jnp.arange(N) != i)
    occ, _ = cells.occupancy(ego, tvs, others, W, n_lanes, cp, lanes=(jnp.min(lanes, -1), jnp.max(lanes, -1)),
                             fold_own_lane=True)
    return cells.neighbour_bits(occ)


def _nb(b, name):
    return (b >> (7 - traffic.NEIGHBOUR_NAMES.index(name))) & 1


def safe_actions(b, lane, n_lanes):
    """(5,) bool: actions the 8 neighbour bits allow (MDP accident rule, SPEC.md §1)."""
    fam = traffic.family(lane, n_lanes)
    return ~jax.vmap(lambda a: traffic.unsafe(b, fam, a))(jnp.arange(5))


def greedy_q(key, q, kappa, index, bits):
    """Default HV policy: first argmax of Q[kappa, index]."""
    del key, bits
    return jnp.argmax(q[kappa, index]).astype(jnp.int32)


# ------------------------------------------------------------------------------------------- one block

def _frenet(state, road):
    s, d, th = rd.global_to_frenet(road, state.x[:, veh.X], state.x[:, veh.Y])
    return s, d, th


def _integrate(x, u, vp, tyre, cfg: SimConfig):
    """One step of the single-track model (5), (25): RK4 (kernel) or Heun's 2-stage method."""
    if cfg.integrator == "rk4":
        return veh.rk4_step(x, u, cfg.dt, vp, tyre, mode=cfg.mode, beyond_peak=cfg.beyond_peak)
    f = lambda x_: veh.single_track(x_, u, vp, tyre, mode=cfg.mode, beyond_peak=cfg.beyond_peak)
    k1 = f(x)
    k2 = f(x + cfg.dt * k1)
    return x + 0.5 * cfg.dt * (k1 + k2)


def _physics(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig, leader, n_steps):
    """n_steps physics steps with fixed maneuvers and leaders; returns (x, acc)."""
    vtype = state.vtype
    vp = vehicle_params(params.types, vtype)
    length = _tv(params, vtype, "length")
    is_hv = jnp.arange(state.x.shape[0]) == HV
    headway = jnp.where(is_hv, params.hv_headway, params.tv_headway)
    changing = state.target != state.lane
    side = jnp.sign(state.target - state.lane) * -1.0  # lane index grows to the right: left change = +1
    d_lane = rd.lane_center(road, state.lane)
    lc_tab = params.lc_table[state.lc_k]  # (N, M, 3)
    lc_len = params.lc_len[state.lc_k]
    M = params.lc_table.shape[1]
    gi = jnp.asarray(GAIN_SPEEDS, jnp.float32)
    G_tab = params.gains_G[vtype]  # (N, n_v, 4)
    H_tab = params.gains_H[vtype]
    has_leader = leader >= 0
    lj = jnp.maximum(leader, 0)
    len_pair = 0.5 * (length + length[lj])
    lead_1h = lj[:, None] == jnp.arange(state.x.shape[0])[None, :]
    pick = lambda a: jnp.sum(jnp.where(lead_1h, a[None, :], 0.0), -1)
    ctrl = params.ctrl
    lane_vp = vp
    rows = jnp.arange(state.x.shape[0])

    def step(carry, _):
        x, acc = carry
        s, d, th = rd.global_to_frenet(road, x[:, veh.X], x[:, veh.Y])
        vx = x[:, veh.VX]
        # lateral reference: lane centre or the lane-change path (in (s, d))
        u = jnp.clip((s - state.lc_s0) / lc_len, 0.0, 1.0) * (M - 1)
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, M - 2)
        w = (u - i0)[:, None]
        row = lc_tab[rows, i0] * (1.0 - w) + lc_tab[rows, i0 + 1] * w  # (N, 3)
        d_ref = jnp.where(changing, state.lc_d0 + side * row[:, 0], d_lane)
        th_p = jnp.where(changing, side * row[:, 1], 0.0)
        k_p = jnp.where(changing, side * row[:, 2], 0.0)
        rho = rd.curvature_at(road, s) + k_p
        psi_rel = ctl.wrap_angle(x[:, veh.PSI] - th)
        dpsi = th_p - psi_rel
        e = d - d_ref
        dy = -(e - vp.preview * jnp.sin(dpsi))
        beta = tire.atan(x[:, veh.VY] / jnp.maximum(vx, tire.SPEED_EPS))
        # gain schedule: uniform grid interpolation
        gv = jnp.clip((vx - gi[0]) / (gi[1] - gi[0]), 0.0, gi.shape[0] - 1.001)
        g0 = jnp.floor(gv).astype(jnp.int32)
        gw = gv - g0
        G = G_tab[rows, g0] * (1.0 - gw[:, None]) + G_tab[rows, g0 + 1] * gw[:, None]
        H = H_tab[rows, g0] * (1.0 - gw) + H_tab[rows, g0 + 1] * gw
        xe = jnp.stack([beta, x[:, veh.R], dy, dpsi], -1)
        delta = jnp.clip(jnp.sum(G * xe, -1) + H * rho, -ctrl.steer_max, ctrl.steer_max)
        # longitudinal: set-point and gap keeping (22), saturation (24)/(30), torque (26)
        a_spd = ctl.speed_accel(vx, state.v_set, ctrl)
        gap = pick(s) - s - len_pair
        gap_des = params.standstill_gap + headway * vx
        a_gap = ctl.gap_accel(0.0, vx, gap, pick(vx), pick(acc), gap_des, ctrl)
        a_cmd = jnp.where(has_leader, jnp.minimum(a_spd, a_gap), a_spd)
        a_sat = ctl.saturate_accel(a_cmd, beta, lane_vp, params.tyre, ctrl)
        torque = ctl.wheel_torque(a_sat, vp)
        u_in = jnp.stack([delta, torque], -1)
        xn = jax.vmap(lambda xi, ui, vpi: _integrate(xi, ui, vpi, params.tyre, cfg))(x, u_in, vp)
        xn = jnp.where(state.valid[:, None], xn, x)
        return (xn, a_sat), None

    (x, acc), _ = jax.lax.scan(step, (state.x, state.acc), None, length=n_steps)
    return x, acc


def _block(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig):
    """One block: leaders, physics, then lane-change closing, collisions and metrics."""
    s, d, th = _frenet(state, road)
    lanes = _lane_sets(state.lane, state.target, rd.lane_of(road, d))
    leader = _leaders(s, lanes, state.valid)
    state = state._replace(leader=leader)
    x, acc = _physics(state, params, road, cfg, leader, cfg.steps_per_block)
    state = state._replace(x=x, acc=acc)
    t = state.t + cfg.block_period
    s, d, th = _frenet(state, road)
    N = x.shape[0]
    vtype = state.vtype
    length = _tv(params, vtype, "length")
    width = _tv(params, vtype, "width")
    valid = state.valid
    # lane-change completion
    changing = state.target != state.lane
    lc_len = params.lc_len[state.lc_k]
    u = s - state.lc_s0
    d_tgt = rd.lane_center(road, state.target)
    psi_rel = ctl.wrap_angle(x[:, veh.PSI] - th)
    done = changing & (u >= lc_len) & (jnp.abs(d - d_tgt) < params.lc_done_dist) & (
        jnp.abs(psi_rel) < params.lc_done_angle)
    timeout = changing & (u > lc_len + 80.0)
    new_lane = jnp.where(timeout, rd.lane_of(road, d), state.target)
    close = done | timeout
    lane = jnp.where(close, new_lane, state.lane)
    target = jnp.where(close, new_lane, state.target)
    maneuver = jnp.where(close, MAINTAIN, state.maneuver)
    # collisions (onsets) and attribution
    ov = sat_overlap(x[:, veh.X], x[:, veh.Y], x[:, veh.PSI], length, width) & valid[:, None] & valid[None, :]
    onset = ov & ~state.overlap
    upper = jnp.triu(jnp.ones((N, N), bool), 1)
    onset_u = onset & upper
    behind_i = s[:, None] < s[None, :]  # i is the follower of pair (i, j)
    ch = changing
    resp_i = jnp.where(ch[None, :] & ~ch[:, None], False, jnp.where(ch[:, None] & ~ch[None, :], True, behind_i))
    responsible = jnp.where(resp_i, jnp.arange(N)[:, None], jnp.arange(N)[None, :])
    n_on = jnp.sum(onset_u)
    hv_inv = onset_u & ((jnp.arange(N)[:, None] == HV) | (jnp.arange(N)[None, :] == HV))
    m = state.metrics
    # HV measurements
    v0 = x[HV, veh.VX]
    li = state.leader[HV]
    lj = jnp.maximum(li, 0)
    gap = jnp.where(li >= 0, s[lj] - s[HV] - 0.5 * (length[HV] + length[lj]), jnp.inf)
    closing = v0 - x[lj, veh.VX]
    ttc = jnp.where((li >= 0) & (closing > 1e-3), gap / jnp.maximum(closing, 1e-3), jnp.inf)
    a_meas = (v0 - state.v_prev) / cfg.block_period
    hb = a_meas < params.hard_brake
    dep = (lane[HV] == target[HV]) & (jnp.abs(d[HV] - rd.lane_center(road, lane[HV])) > 0.5 * road.lane_width)
    off = ~rd.on_road(road, d[HV], 0.5 * width[HV])
    flags = jnp.stack([hb, dep, off])
    onsets = flags & ~state.flags
    first_t = jnp.where(jnp.isinf(m.first_collision_t) & (n_on > 0), t, m.first_collision_t)
    m = m._replace(
        collisions=m.collisions + n_on,
        hv_collisions=m.hv_collisions + jnp.sum(hv_inv),
        tv_caused=m.tv_caused + jnp.sum(onset_u & (responsible != HV)),
        hv_caused=m.hv_caused + jnp.sum(onset_u & (responsible == HV)),
        first_collision_t=first_t,
        lc_timeouts=m.lc_timeouts + jnp.sum(timeout & valid),
        hard_brakes=m.hard_brakes + onsets[0],
        lane_departures=m.lane_departures + onsets[1],
        off_road=m.off_road + onsets[2],
        min_gap=jnp.minimum(m.min_gap, gap),
        min_ttc=jnp.minimum(m.min_ttc, ttc),
        speed_sum=m.speed_sum + v0,
        n_samples=m.n_samples + 1,
        distance=s[HV] - state.s_start,
    )
    state = state._replace(lane=lane, target=target, maneuver=maneuver, overlap=ov, flags=flags, v_prev=v0,
                           t=t, timer=jnp.maximum(state.timer - cfg.block_period, 0.0), metrics=m)
    rec = None
    if cfg.record:
        signal = jnp.sign(state.lane - state.target).astype(jnp.int32)  # +1 = towards lane 0 = left
        rec = Record(pose=x[:, [veh.X, veh.Y, veh.PSI]], s=s, d=d, v=x[:, veh.VX], valid=valid, vtype=vtype,
                     signal=signal, brake=state.acc < params.brake_light, hv_bits=state.hv_bits,
                     hv_action=state.hv_action, t=t)
    return state, rec


# ------------------------------------------------------------------------------------------ decisions

def _spawn_clear(s_new, v_new, lane_new, s, v, lanes, valid, headway, length, len_new, hw_new, gap0):
    """No valid vehicle within a safe following distance of a new vehicle in lane_new."""
    in_lane = jnp.any(lanes == lane_new, axis=-1) & valid
    ahead = s > s_new  # existing vehicle ahead of the newcomer
    gap = jnp.abs(s - s_new) - 0.5 * (length + len_new)
    v_f = jnp.where(ahead, v_new, v)
    v_l = jnp.where(ahead, v, v_new)
    hw = jnp.where(ahead, hw_new, headway)
    need = gap0 + hw * v_f + jnp.maximum(v_f - v_l, 0.0) ** 2 / (2.0 * 2.5) + 5.0
    return ~jnp.any(in_lane & (gap < need))


def _decide(state: SimState, key, params: SimParams, road: rd.Road, q, cfg: SimConfig):
    """Decision instant: despawn/respawn TVs, then every vehicle (HV first) picks and starts a maneuver."""
    N = state.x.shape[0]
    n_lanes = road.n_lanes
    s, d, th = _frenet(state, road)
    v = state.x[:, veh.VX]
    is_hv = jnp.arange(N) == HV
    far = jnp.abs(s - s[HV]) > params.despawn
    valid = state.valid & ~(far & ~is_hv)
    lanes0 = _lane_sets(state.lane, state.target, rd.lane_of(road, d))
    kappa = rd.curvature_mode(road, s[HV], params.lookahead, params.kappa_threshold)
    keys = jax.random.split(key, N)
    length0 = _tv(params, state.vtype, "length")
    headway = jnp.where(is_hv, params.hv_headway, params.tv_headway)
    mu_g = params.tyre.D * VehicleParams().gravity

    carry0 = dict(x=state.x, s=s, v=v, valid=valid, vtype=state.vtype, length=length0, lanes=lanes0,
                  lane=state.lane, target=state.target, maneuver=state.maneuver, timer=state.timer,
                  v_set=state.v_set, lc_k=state.lc_k, lc_s0=state.lc_s0, lc_d0=state.lc_d0, acc=state.acc,
                  n_lc=jnp.zeros((), jnp.int32), n_tv_lc=jnp.zeros((), jnp.int32),
                  n_unsafe=jnp.zeros((), jnp.int32), hv_bits=state.hv_bits, hv_index=state.hv_index,
                  hv_action=state.hv_action)

    def body(c, i):
        k_spawn, k_pos, k_act, k_pol = jax.random.split(keys[i], 4)
        # ---- respawn slot i (TVs only)
        u = jax.random.uniform(k_spawn, (6,))
        ahead = u[0] < 0.5
        dist = params.spawn_min + u[1] * (params.spawn_max - params.spawn_min)
        s_new = c["s"][HV] + jnp.where(ahead, dist, -dist)
        lane_new = jnp.minimum((u[2] * n_lanes).astype(jnp.int32), n_lanes - 1)
        cp = jnp.cumsum(params.type_probs)
        t_new = jnp.minimum(jnp.sum(u[3] > cp), 2).astype(jnp.int32)
        vmin, vmax = _tv(params, t_new, "v_min"), _tv(params, t_new, "v_max")
        v_new = vmin + u[4] * (vmax - vmin)
        len_new = _tv(params, t_new, "length")
        clear = _spawn_clear(s_new, v_new, lane_new, c["s"], c["v"], c["lanes"], c["valid"], headway,
                             c["length"], len_new, params.tv_headway, params.standstill_gap)
        do_spawn = (i != HV) & ~c["valid"][i] & (params.spawn > 0.5) & (u[5] < params.spawn_prob) & clear
        d_new = rd.lane_center(road, lane_new)
        Xn, Yn, thn = rd.frenet_to_global(road, s_new, d_new)
        rw = VehicleParams().wheel_radius
        x_new = jnp.stack([v_new, 0.0, 0.0, v_new / rw, Xn, Yn, thn])
        sp = lambda name, val: c[name].at[i].set(jnp.where(do_spawn, val, c[name][i]))
        c = dict(c)
        c["x"] = c["x"].at[i].set(jnp.where(do_spawn, x_new, c["x"][i]))
        for name, val in (("s", s_new), ("v", v_new), ("valid", True), ("vtype", t_new), ("length", len_new),
                          ("lane", lane_new), ("target", lane_new), ("maneuver", MAINTAIN), ("timer", 0.0),
                          ("v_set", v_new), ("acc", 0.0)):
            c[name] = sp(name, val)
        c["lanes"] = c["lanes"].at[i].set(jnp.where(do_spawn, jnp.full(3, lane_new), c["lanes"][i]))
        # ---- decision of vehicle i
        lane_i = c["lane"][i]
        busy = (c["target"][i] != lane_i) | (c["timer"][i] > 0.0)
        decide = c["valid"][i] & ~busy
        cell_i = jnp.where(i == HV, params.cell_dt, params.tv_cell_dt)
        bits_view = occupancy(i, c["s"], c["v"], c["length"], headway, c["lanes"], c["acc"], c["valid"],
                              n_lanes, lane_i, cell_i, params.brake_light)
        bits_strict = occupancy(i, c["s"], c["v"], c["length"], headway, c["lanes"], c["acc"], c["valid"],
                                n_lanes, lane_i, params.tv_cell_dt, params.brake_light)
        safe = safe_actions(bits_view, lane_i, n_lanes) & safe_actions(bits_strict, lane_i, n_lanes)
        fam = traffic.family(lane_i, n_lanes)
        idx = traffic.encode(bits_view, fam)
        policy = cfg.policy or greedy_q
        a_hv = jnp.asarray(policy(k_pol, q, kappa, idx, bits_view), jnp.int32)
        w = params.tv_probs * safe
        w = jnp.where(params.tv_random > 0.5, w, jnp.eye(5)[MAINTAIN])
        a_tv = jax.random.categorical(k_act, jnp.log(jnp.maximum(w, 1e-30)))
        a_tv = jnp.where(safe[a_tv], a_tv, MAINTAIN)
        a_raw = jnp.where(i == HV, a_hv, a_tv)
        ok = safe[a_raw]
        a = jnp.where(ok, a_raw, MAINTAIN)
        # ---- start the maneuver
        vi = c["v"][i]
        vt = c["vtype"][i]
        v_top = jnp.where(i == HV, params.hv_v_max, _tv(params, vt, "v_max"))
        v_low = jnp.where(i == HV, 0.0, _tv(params, vt, "v_min"))
        v_set = jnp.where(a == ACCELERATE, jnp.minimum(jnp.maximum(c["v_set"][i], vi) + params.ctrl.accel_increment,
                                                        v_top),
                          jnp.where(a == BRAKE, jnp.maximum(params.ctrl.brake_factor * vi, v_low),
                                    jnp.where(a == MAINTAIN, jnp.minimum(vi, v_top), c["v_set"][i])))
        hold = jnp.where(i == HV, params.hv_hold,
                         jnp.where(a == MAINTAIN, params.tv_maintain_hold, params.hv_hold))
        hold = jnp.where(a == BRAKE, params.brake_hold, hold)
        lc = (a == LEFT) | (a == RIGHT)
        tgt = lane_i + jnp.where(a == LEFT, -1, jnp.where(a == RIGHT, 1, 0))
        kbar = jnp.minimum(params.kappa_design, params.kappa_margin * mu_g / jnp.maximum(vi, 1.0) ** 2)
        lc_k = jnp.clip(jnp.sum(params.lc_kappa <= kbar) - 1, 0, params.lc_kappa.shape[0] - 1).astype(jnp.int32)
        upd = lambda name, val: c[name].at[i].set(jnp.where(decide, val, c[name][i]))
        c["maneuver"] = upd("maneuver", a)
        c["v_set"] = upd("v_set", jnp.where(lc, jnp.minimum(vi, v_top), v_set))
        c["timer"] = upd("timer", jnp.where(lc, 0.0, hold))
        c["target"] = upd("target", tgt)
        c["lc_k"] = upd("lc_k", jnp.where(lc, lc_k, c["lc_k"][i]))
        c["lc_s0"] = upd("lc_s0", jnp.where(lc, c["s"][i], c["lc_s0"][i]))
        c["lc_d0"] = upd("lc_d0", jnp.where(lc, rd.lane_center(road, lane_i), c["lc_d0"][i]))
        c["lanes"] = c["lanes"].at[i, 1].set(jnp.where(decide, tgt, c["lanes"][i, 1]))
        is0 = decide & (i == HV)
        c["n_lc"] = c["n_lc"] + (is0 & lc)
        c["n_tv_lc"] = c["n_tv_lc"] + (decide & (i != HV) & lc)
        c["n_unsafe"] = c["n_unsafe"] + (is0 & ~ok)
        c["hv_bits"] = jnp.where(i == HV, bits_view, c["hv_bits"])
        c["hv_index"] = jnp.where(i == HV, kappa * traffic.N_STATES + idx, c["hv_index"])
        c["hv_action"] = jnp.where(is0, a, jnp.where(i == HV, jnp.where(busy, c["maneuver"][i], a),
                                                      c["hv_action"]))
        return c, None

    c, _ = jax.lax.scan(body, carry0, jnp.arange(N))
    m = state.metrics
    m = m._replace(lane_changes=m.lane_changes + c["n_lc"], tv_lane_changes=m.tv_lane_changes + c["n_tv_lc"],
                   unsafe_actions=m.unsafe_actions + c["n_unsafe"])
    # a vehicle that just left or (re)spawned cannot be in an old overlap
    fresh = c["valid"] != state.valid
    overlap = state.overlap & ~fresh[:, None] & ~fresh[None, :]
    return state._replace(x=c["x"], valid=c["valid"], vtype=c["vtype"], lane=c["lane"], target=c["target"],
                          maneuver=c["maneuver"], timer=c["timer"], v_set=c["v_set"], lc_k=c["lc_k"],
                          lc_s0=c["lc_s0"], lc_d0=c["lc_d0"], acc=c["acc"], overlap=overlap,
                          hv_bits=c["hv_bits"], hv_index=c["hv_index"], hv_action=c["hv_action"], metrics=m)


# --------------------------------------------------------------------------------------------- rollout

def period(state: SimState, key, params: SimParams, road: rd.Road, q, cfg: SimConfig):
    """One decision period: decision instant, then blocks_per_decision blocks (records stacked if any)."""
    state = _decide(state, key, params, road, q, cfg)

    def blk(st, _):
        return _block(st, params, road, cfg)

    return jax.lax.scan(blk, state, None, length=cfg.blocks_per_decision)


def rollout(key, state: SimState, params: SimParams, road: rd.Road, q, cfg: SimConfig, n_decisions: int):
    """lax.scan over n_decisions periods; decision k uses fold_in(key, k). Returns (state, records|None)."""

    def body(st, k):
        st, rec = period(st, jax.random.fold_in(key, k), params, road, q, cfg)
        return st, rec

    state, recs = jax.lax.scan(body, state, jnp.arange(n_decisions))
    if recs is not None:
        recs = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), recs)
    return state, recs


def simulate(key, scene: Scene, params: SimParams, road: rd.Road, q, cfg: SimConfig, n_decisions: int):
    """Single scene from its initial Scene: (final state, records). jit with static cfg/n_decisions; vmap."""
    return rollout(key, init_state(scene, params, road), params, road, q, cfg, n_decisions)


CHUNK = 512  # scenes per vmapped chunk in batched runs (cache-sized working set; ~10% faster at 4096 on CPU)


def _batched(cfg: SimConfig, n_decisions: int, chunk: int):
    """vmap(simulate) over (key, scene); batches larger than ``chunk`` run as lax.map over chunks of vmaps."""
    one = lambda key, scene, params, road, q: simulate(key, scene, params, road, q, cfg, n_decisions)
    vm = jax.vmap(one, in_axes=(0, 0, None, None, None))

    def f(keys, scenes, params, road, q):
        if chunk <= 0 or keys.shape[0] <= chunk:
            return vm(keys, scenes, params, road, q)
        return jax.lax.map(lambda a: one(a[0], a[1], params, road, q), (keys, scenes), batch_size=chunk)

    return f


@functools.lru_cache(maxsize=16)
def compiled(cfg: SimConfig, n_decisions: int, batched: bool, chunk: int = CHUNK):
    """jit(simulate) or jit(vmap(simulate)) over (key, scene) with shared params/road/q (chunked, see CHUNK)."""
    if not batched:
        return jax.jit(lambda key, scene, params, road, q: simulate(key, scene, params, road, q, cfg, n_decisions))
    return jax.jit(_batched(cfg, n_decisions, chunk))


@functools.lru_cache(maxsize=8)
def compiled_sharded(cfg: SimConfig, n_decisions: int, chunk: int = CHUNK):
    """jit(shard_map(batched simulate)): scenes split over all local devices (e.g. host CPUs exposed with
    ``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>``); the batch must divide by the device count."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.asarray(jax.devices()), ("scenes",))
    f = jax.shard_map(_batched(cfg, n_decisions, chunk), mesh=mesh, in_specs=(P("scenes"), P("scenes"), P(), P(), P()),
                      out_specs=P("scenes"), check_vma=False)
    return jax.jit(f)


# ---------------------------------------------------------------------------------------- random scenes

def random_scene(key, n_vehicles: int, params: SimParams, road: rd.Road, n_tvs=None, s_hv=50.0, span=(-120.0, 160.0),
                 hv_speed=(20.0, 26.0)) -> Scene:
    """Random dense scene: HV in a random lane at s_hv, up to n_tvs TVs placed sequentially with safe gaps."""
    N = n_vehicles
    n_tvs = N - 1 if n_tvs is None else n_tvs
    n_lanes = road.n_lanes
    kh, kt = jax.random.split(key)
    u = jax.random.uniform(kh, (2,))
    hv_lane = jnp.minimum((u[0] * n_lanes).astype(jnp.int32), n_lanes - 1)
    v_hv = hv_speed[0] + u[1] * (hv_speed[1] - hv_speed[0])
    s0 = jnp.zeros(N).at[0].set(s_hv)
    lane0 = jnp.zeros(N, jnp.int32).at[0].set(hv_lane)
    v0 = jnp.zeros(N).at[0].set(v_hv)
    typ0 = jnp.zeros(N, jnp.int32)
    val0 = jnp.zeros(N, bool).at[0].set(True)
    headway = jnp.where(jnp.arange(N) == 0, params.hv_headway, params.tv_headway)

    def body(c, i):
        s, lane, v, typ, val = c
        ks = jax.random.split(jax.random.fold_in(kt, i), 8)
        ok_any = jnp.zeros((), bool)
        pick = (s[0], lane[0], v[0], typ[0])
        for k in range(8):  # a few tries
            uu = jax.random.uniform(ks[k], (4,))
            sn = s_hv + span[0] + uu[0] * (span[1] - span[0])
            ln = jnp.minimum((uu[1] * n_lanes).astype(jnp.int32), n_lanes - 1)
            tn = jnp.minimum(jnp.sum(uu[2] > jnp.cumsum(params.type_probs)), 2).astype(jnp.int32)
            vmin, vmax = _tv(params, tn, "v_min"), _tv(params, tn, "v_max")
            vn = vmin + uu[3] * (vmax - vmin)
            lanes = jnp.stack([lane, lane, lane], -1)
            length = _tv(params, typ, "length")
            ok = _spawn_clear(sn, vn, ln, s, v, lanes, val, headway, length, _tv(params, tn, "length"),
                              params.tv_headway, params.standstill_gap)
            take = ok & ~ok_any
            pick = tuple(jnp.where(take, a, b) for a, b in zip((sn, ln, vn, tn), pick))
            ok_any = ok_any | ok
        use = ok_any & (i <= n_tvs)
        s = s.at[i].set(jnp.where(use, pick[0], s[i]))
        lane = lane.at[i].set(jnp.where(use, pick[1], lane[i]))
        v = v.at[i].set(jnp.where(use, pick[2], v[i]))
        typ = typ.at[i].set(jnp.where(use, pick[3], typ[i]))
        val = val.at[i].set(use)
        return (s, lane, v, typ, val), None

    (s, lane, v, typ, val), _ = jax.lax.scan(body, (s0, lane0, v0, typ0, val0), jnp.arange(1, N))
    return Scene(s, lane, v, typ, val)


# ------------------------------------------------------------------------------------------- policies

@functools.lru_cache(maxsize=4)
def _overtaking_q_np(n_lanes: int):
    from jaxdrive.kernels import qlearning

    # gamma = 0.5: 60 sweeps converge to float32 precision
    vi = jax.jit(lambda w: qlearning.project_exact(qlearning.value_iteration(w, 0.5, n_lanes, iters=60), n_lanes)[0])
    return np.asarray(vi(jnp.asarray(traffic.W_OVERTAKING, jnp.float32)), np.float32)


def overtaking_q(n_lanes: int = 5):
    """Exact optimal Q (3, 320, 5) of the overtaking weights w1 (value iteration on the expected model)."""
    if not 2 <= int(n_lanes) <= 6:
        raise ParameterError("n_lanes", "in [2, 6] (MDP window)", n_lanes)
    return jnp.asarray(_overtaking_q_np(int(n_lanes)))


def check_q(q):
    """Validate a Q table: shape (3, 320, 5), finite."""
    a = np.asarray(q)
    if a.shape != (3, traffic.N_STATES, traffic.N_ACTIONS):
        raise ParameterError("policy Q", f"an array of shape (3, {traffic.N_STATES}, 5)", a.shape)
    if not np.all(np.isfinite(a)):
        raise ParameterError("policy Q", "finite", "non-finite entries")
    return jnp.asarray(a, jnp.float32)


# --------------------------------------------------------------------------------------------- summary

def summarize(metrics: Metrics, seeds=None) -> dict:
    """Per-scene lists and aggregates of (batched) Metrics, JSON-ready."""
    m = jax.tree.map(lambda a: np.atleast_1d(np.asarray(a)), metrics)
    n = m.collisions.shape[0]
    fin = lambda a: [None if not np.isfinite(x) else float(x) for x in a]
    mean_speed = m.speed_sum / np.maximum(m.n_samples, 1)
    per = {
        "collisions": m.collisions.tolist(), "hv_collisions": m.hv_collisions.tolist(),
        "tv_caused_collisions": m.tv_caused.tolist(), "hv_caused_collisions": m.hv_caused.tolist(),
        "first_collision_t": fin(m.first_collision_t), "lane_changes": m.lane_changes.tolist(),
        "tv_lane_changes": m.tv_lane_changes.tolist(), "unsafe_actions": m.unsafe_actions.tolist(),
        "lc_timeouts": m.lc_timeouts.tolist(), "hard_brakes": m.hard_brakes.tolist(),
        "lane_departures": m.lane_departures.tolist(), "off_road": m.off_road.tolist(),
        "mean_speed": [float(x) for x in mean_speed], "min_gap": fin(m.min_gap), "min_ttc": fin(m.min_ttc),
        "distance": [float(x) for x in m.distance],
    }
    if seeds is not None:
        per["seed"] = [int(s) for s in np.atleast_1d(seeds)]
    gaps = m.min_gap[np.isfinite(m.min_gap)]
    ttcs = m.min_ttc[np.isfinite(m.min_ttc)]
    agg = {
        "scenes": n, "collisions": int(m.collisions.sum()), "hv_collisions": int(m.hv_collisions.sum()),
        "tv_caused_collisions": int(m.tv_caused.sum()), "hv_caused_collisions": int(m.hv_caused.sum()),
        "lane_changes": int(m.lane_changes.sum()), "unsafe_actions": int(m.unsafe_actions.sum()),
        "hard_brakes": int(m.hard_brakes.sum()), "lane_departures": int(m.lane_departures.sum()),
        "off_road": int(m.off_road.sum()), "lc_timeouts": int(m.lc_timeouts.sum()),
        "mean_speed": float(mean_speed.mean()),
        "min_gap": float(gaps.min()) if gaps.size else None, "min_ttc": float(ttcs.min()) if ttcs.size else None,
    }
    if seeds is not None:
        agg["collision_seeds"] = [int(s) for s, c in zip(np.atleast_1d(seeds), m.collisions) if c > 0]
    return {"aggregate": agg, "per_scene": per}
