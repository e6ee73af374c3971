"""Closed-loop lane-change tracking (docs/model.md §5-§6): ORT gain design with validation, path tables,
one compiled batched runner and its metrics. Host layer over kernels/control.py.

Gains: G is designed by LQR (scipy Riccati solve, weights in ControllerParams) at each run's own speed
and H from the regulator equations (33); they stay fixed for the run (the speed controller holds V).
``design_gains(speeds)`` returns a gain-schedule table instead, which the rollout interpolates in V_x.
Integration: RK4 at a fixed step dt; the controller runs every ControllerParams.control_period
(rounded to a whole number of steps) with a zero-order hold.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P
from threadpoolctl import threadpool_limits

from jaxdrive import xla_options
from jaxdrive.errors import ParameterError, check_finite, check_int, check_range
from jaxdrive.host_threads import SplitBatch
from jaxdrive.kernels import bezier, control
from jaxdrive.kernels import vehicle as veh
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

SPEED_RANGE = (1.0, 40.0)  # speeds the CLI and the gain design accept [m/s]
WIDTH_RANGE = (1.0, 10.0)  # lane width W of the lane change [m]
KAPPA_RANGE = (1e-4, 1.0)  # path curvature bound kappa_max [1/m] (turn radius 1 m .. 10 km)
PREVIEW_RANGE = (0.0, 10.0)  # preview distance l_s of eq. (31) [m]
DT_MIN = 1e-4  # smallest RK4 step accepted [s]
MAX_DURATION = 600.0  # longest closed-loop run accepted [s]
# RunConfig sizes: (lo, hi); n_records up to MAX_DURATION at DT_MIN per record
RUN_SIZE_RANGES = {"sub_steps": (1, 100_000), "record_every": (1, 10_000_000), "n_records": (1, 10_000_000),
                   "window": (1, 4096), "chunk": (1, 1_000_000)}
MODES = ("full", "rolling")
VARIANTS = ("corrected", "paper")
BEYOND_PEAK = ("literal", "saturate")
LEAD_IN = 5.0  # straight before the manoeuvre [m]
LEAD_OUT = 30.0  # straight after it [m]
SETTLE_TIME = 3.0  # driving time after the manoeuvre's end [s]


def check_speed(v, name="speed"):
    return check_range(name, v, SPEED_RANGE[0], SPEED_RANGE[1])


def check_preview(v, name="preview"):
    return check_range(name, v, PREVIEW_RANGE[0], PREVIEW_RANGE[1])


def _defaults(vehicle, tyre, ctrl):
    return vehicle or VehicleParams(), tyre or TyreParams(), ctrl or ControllerParams()


def lateral_matrices(v, vehicle=None, tyre=None, cf=None, cr=None):
    """NumPy (A, B, E, C) of eq. (31) at speed v (float64)."""
    vehicle, tyre, _ = _defaults(vehicle, tyre, None)
    with jax.enable_x64(True):
        mats = xla_options.host_jit(control.lateral_model)(jnp.float64(v), vehicle, tyre, cf, cr)
        return tuple(np.asarray(m, dtype=float) for m in mats)


def lqr_gain(A, B, Q, R):
    """Continuous LQR feedback in the paper's sign: delta = G x with G = -R^-1 B' P (CARE)."""
    import scipy.linalg  # slow to import: only the gain design needs it

    B2 = np.asarray(B, float).reshape(-1, 1)
    try:
        P = scipy.linalg.solve_continuous_are(np.asarray(A, float), B2, np.asarray(Q, float), np.array([[float(R)]]))
    except (ValueError, np.linalg.LinAlgError) as e:
        raise ParameterError("lqr weights / vehicle", "a stabilisable, detectable LQR problem (eq. 32)",
                             str(e)) from None
    G = -(B2.T @ P).ravel() / float(R)
    if not np.all(np.isfinite(G)):
        raise ParameterError("lqr weights / vehicle", "a finite LQR gain (eq. 32)", G.tolist())
    return G


def check_gain(G, v, vehicle=None, tyre=None, cf=None, cr=None, margin=1e-6, mats=None):
    """Raise ParameterError unless A + B G of eq. (32) is Hurwitz at speed v; returns its spectral abscissa.
    ``mats``: lateral_matrices(v, ...) when the caller has them."""
    G = np.asarray(G, float).ravel()
    if G.shape != (4,) or not np.all(np.isfinite(G)):
        raise ParameterError("G", "4 finite numbers [beta, r, dy, dpsi]", G.tolist())
    A, B, _, _ = mats if mats is not None else lateral_matrices(v, vehicle, tyre, cf, cr)
    ab = float(np.max(np.linalg.eigvals(A + np.outer(B, G)).real))
    if not ab < -margin:
        raise ParameterError("G", f"such that A + B G is Hurwitz at V = {v:g} m/s (max Re eig = {ab:.4g})",
                             G.tolist())
    return ab


def feedforward(G, v, vehicle=None, tyre=None, cf=None, cr=None, mats=None):
    """H, Pi, Gamma of the regulator equations (33) at speed v (host, float64); ``mats`` as in check_gain."""
    A, B, E, C = mats if mats is not None else lateral_matrices(v, vehicle, tyre, cf, cr)
    with jax.enable_x64(True):
        ff = xla_options.host_jit(control.ort_feedforward)
        H, Pi, Gam = ff(*(jnp.asarray(m) for m in (A, B, E, C)), jnp.asarray(np.asarray(G, float)))
        return float(H), np.asarray(Pi), float(Gam)


def ort_feedback_gain(v, vehicle=None, tyre=None, ctrl=None, cf=None, cr=None, mats=None):
    """LQR feedback G (32) at speed v with the ControllerParams weights, validated Hurwitz; ``mats`` as in
    check_gain."""
    vehicle, tyre, ctrl = _defaults(vehicle, tyre, ctrl)
    v = check_speed(v)
    mats = mats if mats is not None else lateral_matrices(v, vehicle, tyre, cf, cr)
    Q = np.diag([ctrl.lqr_q_beta, ctrl.lqr_q_r, ctrl.lqr_q_dy, ctrl.lqr_q_dpsi]).astype(float)
    G = lqr_gain(mats[0], mats[1], Q, ctrl.lqr_r)
    check_gain(G, v, vehicle, tyre, cf, cr, mats=mats)
    return G


def design_gains(speeds, vehicle=None, tyre=None, ctrl=None, cf=None, cr=None, G=None):
    """Gain table (kernels.control.Gains) over a speed grid: LQR G(V) (or the given G), H(V) from (33)."""
    speeds = np.atleast_1d(np.asarray(speeds, float))
    if speeds.ndim != 1 or speeds.size == 0 or np.any(np.diff(speeds) <= 0):
        raise ParameterError("speeds", "a non-empty increasing grid", speeds.tolist())
    Gs, Hs = [], []
    with threadpool_limits(1, user_api="blas"):  # tiny LAPACK calls: one thread (same bits, no idle-thread cost)
        for v in speeds:
            mats = lateral_matrices(check_speed(v), vehicle, tyre, cf, cr)  # once per speed
            g = ort_feedback_gain(v, vehicle, tyre, ctrl, cf, cr, mats) if G is None else np.asarray(G, float).ravel()
            check_gain(g, v, vehicle, tyre, cf, cr, mats=mats)
            Gs.append(g)
            Hs.append(feedforward(g, v, vehicle, tyre, cf, cr, mats=mats)[0])
    return control.Gains(jnp.asarray(speeds, jnp.float32), jnp.asarray(np.array(Gs), jnp.float32),
                         jnp.asarray(np.array(Hs), jnp.float32))


def stack_gains(gains_list):
    """Batch of per-run Gains (same grid size) stacked along a leading axis for vmap."""
    return jax.tree.map(lambda *a: jnp.stack(a), *gains_list)


# ------------------------------------------------------------------------------------------------ paths


def check_path_args(width, kappa_max, variant="corrected"):
    """Lane width W in WIDTH_RANGE [m], curvature bound kappa_max in KAPPA_RANGE [1/m], a known variant."""
    check_range("width", width, *WIDTH_RANGE)
    check_range("kappa_max", kappa_max, *KAPPA_RANGE)
    if variant not in VARIANTS:
        raise ParameterError("variant", f"one of {VARIANTS}", variant)


def lane_change_path(width, kappa_max, variant="corrected", side=1.0, n=2001, lead_in=LEAD_IN, lead_out=LEAD_OUT):
    """Algorithm-2 path table from kernels.bezier (start (0,0,0): drive along +X, side=+1 changes left)."""
    check_path_args(width, kappa_max, variant)
    tab = _table_fn(variant, n)(float(width), float(kappa_max), float(side), float(lead_in), float(lead_out))
    if not all(np.all(np.isfinite(np.asarray(a))) for a in (tab.x, tab.y, tab.heading, tab.curvature)):
        raise ParameterError("width/kappa_max", f"a lane change Algorithm 2 can plan (W = {width:g} m, "
                             f"kappa_max = {kappa_max:g} 1/m gave a non-finite path)", (width, kappa_max))
    return tab


@functools.lru_cache(maxsize=16)
def _table_fn(variant, n):
    return jax.jit(lambda w, k, side, li, lo: bezier.lane_change_table(
        w, k, algorithm="quartic", variant=variant, side=side, start=(0.0, 0.0, 0.0), n=n, lead_in=li,
        lead_out=lo))


# ---------------------------------------------------------------------------------------------- runner


@dataclass(frozen=True)
class RunConfig:
    """Static settings of one compiled closed-loop run."""

    dt: float
    sub_steps: int
    record_every: int
    n_records: int
    mode: str = "full"
    beyond_peak: str = "literal"
    window: int = 16
    record: bool = True
    chunk: int = 4096  # lax.map over vmapped chunks of this size (bounds memory; 4096: 1.2x faster than 512 on CPU)

    def __post_init__(self):
        """Every field checked (ParameterError naming it): dt in [DT_MIN, 1] s, sizes in RUN_SIZE_RANGES."""
        object.__setattr__(self, "dt", check_range("dt", self.dt, DT_MIN, 1.0))
        for name, (lo, hi) in RUN_SIZE_RANGES.items():
            object.__setattr__(self, name, check_int(name, getattr(self, name), lo, hi))
        if self.mode not in MODES:
            raise ParameterError("mode", f"one of {MODES}", self.mode)
        if self.beyond_peak not in BEYOND_PEAK:
            raise ParameterError("beyond_peak", f"one of {BEYOND_PEAK}", self.beyond_peak)
        if not isinstance(self.record, bool | np.bool_):
            raise ParameterError("record", "True or False", self.record)
        object.__setattr__(self, "record", bool(self.record))

    @property
    def duration(self):
        return self.dt * self.sub_steps * self.record_every * self.n_records


def max_stable_dt(v, vehicle=None, tyre=None, mode="full"):
    """RK4 step bound: wheel mode |lambda| ~ R_w^2 B C D f_z / (I_w V) (docs/model.md §3), |lambda dt| <= 1.4."""
    if mode == "rolling":
        return 0.01
    vehicle, tyre, _ = _defaults(vehicle, tyre, None)
    lam = vehicle.wheel_radius**2 * tyre.B * tyre.C * tyre.D * float(vehicle.fz_rear) / (vehicle.wheel_inertia * v)
    return 1.4 / lam


def make_config(duration, v_min, mode="full", dt=None, ctrl=None, vehicle=None, tyre=None, record_every=1,
                beyond_peak="literal", record=True):
    """RunConfig: default dt = 1 ms (full) / 5 ms (rolling) capped by max_stable_dt(v_min); a given dt must lie in
    [DT_MIN, min(control period, max_stable_dt(v_min))] (refused, not silently inaccurate); period whole steps."""
    _, _, ctrl = _defaults(vehicle, tyre, ctrl)
    if mode not in MODES:
        raise ParameterError("mode", f"one of {MODES}", mode)
    if beyond_peak not in BEYOND_PEAK:
        raise ParameterError("beyond_peak", f"one of {BEYOND_PEAK}", beyond_peak)
    check_range("duration", duration, 0.0, MAX_DURATION, lo_open=True)
    period = float(ctrl.control_period)
    cap = max_stable_dt(v_min, vehicle, tyre, mode)
    if dt is None:
        dt = min(1e-3 if mode == "full" else 5e-3, cap)
    else:
        hi = min(period, cap)
        check_finite("dt", dt)
        if not DT_MIN <= dt <= hi:
            why = f"RK4 stability of mode {mode!r} at V = {v_min:g} m/s" if cap < period else "the control period"
            raise ParameterError("dt", f"in [{DT_MIN:g}, {hi:.3g}] s ({why})", dt)
    sub = max(1, int(math.ceil(period / dt - 1e-9)))
    dt = period / sub
    n_rec = max(1, int(math.ceil(duration / (period * record_every))))
    return RunConfig(dt, sub, record_every, n_rec, mode, beyond_peak, record=record)


def _batched(cfg: RunConfig, consts):
    def one(x0, table, gains, v_ref, vehicle, tyre, ctrl):
        return control.lane_change_closed_loop(
            x0, table, gains, v_ref, vehicle, tyre, ctrl, dt=cfg.dt, n_records=cfg.n_records,
            record_every=cfg.record_every, sub_steps=cfg.sub_steps, mode=cfg.mode, beyond_peak=cfg.beyond_peak,
            window=cfg.window, record=cfg.record)

    def batch(x0, table, gains, v_ref, vehicle, tyre, ctrl):
        if consts is not None:  # params baked in as compile-time constants (XLA folds E = S_h = S_v = 0 etc.)
            vehicle, tyre, ctrl = consts
        f = lambda a: one(*a, vehicle, tyre, ctrl)
        n = x0.shape[0]
        if n <= cfg.chunk:
            return jax.vmap(f)((x0, table, gains, v_ref))
        return jax.lax.map(f, (x0, table, gains, v_ref), batch_size=cfg.chunk)

    return batch


@functools.lru_cache(maxsize=32)
def _split_runner(cfg: RunConfig, consts, threads):
    return SplitBatch(jax.jit(_batched(cfg, consts)), n_batched=4, threads=threads)


@functools.lru_cache(maxsize=8)
def _sharded_runner(cfg: RunConfig, consts, n_devices):
    mesh = Mesh(np.asarray(jax.devices()[:n_devices]), ("batch",))
    b = P("batch")
    f = jax.shard_map(_batched(cfg, consts), mesh=mesh, in_specs=(b, b, b, b, P(), P(), P()), out_specs=b,
                      check_vma=False)
    return jax.jit(f)


def compiled_runner(cfg: RunConfig, vehicle=None, tyre=None, ctrl=None, devices=1, threads=None):
    """jit of the closed loop over a batch of (x0, table, gains, v_ref) (vmap in chunks of cfg.chunk).

    Called with the params objects, they are compile-time constants of the returned function (about 2x
    faster on CPU: the magic-formula E-term folds away); called without, params stay traced arguments.
    Either way the function takes (x0, table, gains, v_ref, vehicle, tyre, ctrl) and one compilation
    serves any batch of speeds, curvatures and gains. devices > 1: the batch is split over the first
    ``devices`` local devices with shard_map (host CPUs need ``XLA_FLAGS=--xla_force_host_platform_device_count``
    set before JAX starts); the batch must divide by it. devices = 1: a host_threads.SplitBatch, the batch
    split over ``threads`` concurrent calls on the one device (default: the usable cores on CPU, 1 elsewhere).
    """
    consts = None
    if vehicle is not None and tyre is not None and ctrl is not None:
        try:
            hash((vehicle, tyre, ctrl))
            consts = (vehicle, tyre, ctrl)
        except TypeError:
            consts = None
    if devices > 1:
        if len(jax.devices()) < devices:
            raise ParameterError("devices", f"<= the {len(jax.devices())} local device(s)", devices)
        return _sharded_runner(cfg, consts, int(devices))
    return _split_runner(cfg, consts, None if threads is None else int(threads))


def initial_states(speeds, vehicle):
    sp = jnp.asarray(np.asarray(speeds, np.float32))
    return jnp.moveaxis(veh.initial_state(sp, vehicle=vehicle), 0, -1)


def track_batch(speeds, kappas, *, width=4.0, variant="corrected", mode="full", beyond_peak="literal",
                dt=None, duration=None, vehicle=None, tyre=None, ctrl=None, gains=None, side=1.0, n=2001,
                record=True, record_every=1):
    """Closed-loop lane changes for paired (speed, kappa_max) lists; one compiled call for the batch.

    Returns dict with "metrics" (kernels.control.Metrics of numpy arrays), "trajectory" (or None),
    "gains" (per-run G, H numpy), "tables" (the path tables), "config" (RunConfig).
    """
    vehicle, tyre, ctrl = _defaults(vehicle, tyre, ctrl)
    speeds = np.atleast_1d(np.asarray(speeds, float))
    kappas = np.atleast_1d(np.asarray(kappas, float))
    if speeds.shape != kappas.shape:
        raise ParameterError("speeds", f"the same length as kappas ({kappas.size})", speeds.size)
    for v in speeds:
        check_speed(v)
    tables = [lane_change_path(width, k, variant, side, n) for k in kappas]
    if gains is None:
        gl = [design_gains([v], vehicle, tyre, ctrl) for v in speeds]
    elif isinstance(gains, list | tuple) and not hasattr(gains, "_fields"):  # a list of per-run Gains
        gl = list(gains)
    else:
        gl = [gains] * speeds.size
    if duration is None:
        duration = max(float(t.s_end) / v for t, v in zip(tables, speeds)) + SETTLE_TIME
        if duration > MAX_DURATION:
            raise ParameterError("kappa_max", f"a lane change drivable within {MAX_DURATION:g} s at the given speed "
                                 f"(this path needs {duration:.0f} s: raise kappa_max or the speed)", kappas.tolist())
    cfg = make_config(duration, float(speeds.min()), mode, dt, ctrl, vehicle, tyre, record_every, beyond_peak,
                      record)
    fn = compiled_runner(cfg, vehicle, tyre, ctrl)
    tab = jax.tree.map(lambda *a: jnp.stack(a), *tables)
    metrics, traj = fn(initial_states(speeds, vehicle), tab, stack_gains(gl), jnp.asarray(speeds, jnp.float32),
                       vehicle, tyre, ctrl)
    to_np = lambda t: None if t is None else type(t)(*(np.asarray(a) for a in t))
    return {"metrics": to_np(metrics), "trajectory": to_np(traj), "gains": gl, "tables": tables, "config": cfg}


def kappa_limit(v, tyre=None, vehicle=None):
    """Friction-limited path curvature kappa_max = mu_max g / V^2 (Section VI)."""
    tyre = tyre or TyreParams()
    g = (vehicle or VehicleParams()).gravity
    return float(tyre.D) * float(g) / float(v) ** 2


def summary(result, i=0):
    """JSON-ready dict of run i of a track_batch result."""
    m = result["metrics"]
    g = result["gains"][i]
    v_ref = float(np.asarray(result["gains"][i].v)[0])
    G = np.asarray(g.G)[0] if np.asarray(g.G).shape[0] == 1 else np.asarray(g.G)
    H = float(np.asarray(g.H)[0]) if np.asarray(g.H).shape[0] == 1 else np.asarray(g.H)
    cfg = result["config"]
    return {
        "max_lateral_error": float(m.max_lateral_error[i]),
        "rms_lateral_error": float(m.rms_lateral_error[i]),
        "max_preview_error": float(m.max_preview_error[i]),
        "max_steer": float(m.max_steer[i]),
        "max_steer_deg": float(np.degrees(m.max_steer[i])),
        "max_lateral_accel": float(m.max_lateral_accel[i]),
        "final_lane_offset": float(m.final_lane_offset[i]),
        "final_heading_error_deg": float(np.degrees(m.final_heading_error[i])),
        "final_speed": float(m.final_speed[i]),
        "completed": bool(m.completed[i]),
        "G": np.asarray(G).tolist(),
        "H": H if isinstance(H, float) else H.tolist(),
        "gain_speed": v_ref,
        "mode": cfg.mode,
        "dt": cfg.dt,
        "control_period": cfg.dt * cfg.sub_steps,
        "duration": cfg.duration,
    }
