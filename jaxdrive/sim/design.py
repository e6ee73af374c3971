"""Host-side design of the simulator's traced tables and make_params: vehicle types (one VehicleParams
batched along a leading type axis), ORT gain schedules per type (jaxdrive.tracking.design_gains: LQR,
Hurwitz check, feed-forward of eq. (33)) and the Algorithm-2 lane-change path family (kernels.bezier)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import cache, tracking
from jaxdrive.controller import ControllerFile, load_controller
from jaxdrive.errors import ParameterError, check_range
from jaxdrive.kernels import bezier, traffic
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams, pytree_dataclass
from jaxdrive.sim.config import SIM_RANGES, SimParams

SEDAN, TRUCK, MOTORCYCLE = range(3)
TYPE_NAMES = ("sedan", "truck", "motorcycle")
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
BODY_FIELDS = ("length", "width", "v_max", "v_min")  # the type table's fields that are not VehicleParams
TYPE_PROBS = (0.7, 0.2, 0.1)  # default spawn mix of sedan, truck, motorcycle [choice]
GAIN_SPEEDS = np.arange(2.0, 40.01, 2.0)  # ORT gain schedule grid [m/s]
LC_KAPPAS = np.geomspace(0.002, 0.3, 40)  # lane-change path table grid of kappa_bar [1/m]
LC_SAMPLES = 48  # samples per path (uniform in the longitudinal coordinate)
LC_DESIGN_SAMPLES = 401  # dense samples of each planned path before resampling


@pytree_dataclass
class VehicleTypes:
    """Vehicle types along a leading axis (sedan, truck, motorcycle): dynamics, body size, speed range."""

    vehicle: Any  # VehicleParams, every field of shape (3,)
    length: Any  # (3,) [m]
    width: Any  # (3,) [m]
    v_max: Any  # (3,) top speed of a TV of this type [m/s]
    v_min: Any  # (3,) lowest speed a TV brakes to [m/s]

    def of(self, vtype) -> VehicleTypes:
        """The types of slots ``vtype`` (any int array shape): every leaf indexed by it (traced)."""
        return jax.tree.map(lambda a: jnp.asarray(a)[vtype], self)


def vehicle_types(table=None) -> VehicleTypes:
    """Validated float32 VehicleTypes from a TYPE_TABLE-like dict (3 values per key)."""
    table = {k: tuple(float(x) for x in v) for k, v in (table or TYPE_TABLE).items()}
    if set(table) != set(TYPE_TABLE):
        raise ParameterError("types", f"the keys {sorted(TYPE_TABLE)}", sorted(table))
    for k, v in table.items():
        if len(v) != 3 or not all(np.isfinite(v)) or not all(x > 0 for x in v):
            raise ParameterError(f"types.{k}", "3 positive finite numbers (sedan, truck, motorcycle)", v)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    base = VehicleParams()
    fields = {f.name: f32(np.full(3, getattr(base, f.name))) for f in dataclasses.fields(VehicleParams)}
    fields.update({k: f32(table[k]) for k in ("mass", "yaw_inertia", "wheel_inertia", "lf", "lr", "cg_height")})
    fields["wheelbase"] = fields["lf"] + fields["lr"]  # float32 sum (as the traced code computes it)
    VehicleParams(**{k: np.asarray(v, np.float64) for k, v in fields.items()})  # validation only
    paths, treedef = jax.tree_util.tree_flatten_with_path(base)
    vp = jax.tree.unflatten(treedef, [fields[path[0].name] for path, _ in paths])
    return VehicleTypes(vp, *(f32(table[k]) for k in BODY_FIELDS))


def _type_vehicle(table, k) -> VehicleParams:
    """Float64 VehicleParams of type k for the host-side design (validated)."""
    g = {n: table[n][k] for n in ("mass", "yaw_inertia", "wheel_inertia", "lf", "lr", "cg_height")}
    return VehicleParams(**g, wheelbase=g["lf"] + g["lr"])


@functools.lru_cache(maxsize=8)
def _gain_tables(type_key, ctrl_key, cf_key=None):
    """ORT gain schedules (G, H) per type over GAIN_SPEEDS (cached in the process and on disk, cache.cached_arrays):
    tracking.design_gains, or with ``cf_key`` a tuned controller file's G(V) (interpolated, clamped) with H of
    eq. (33) per type, each G checked Hurwitz."""
    inputs = (type_key, ctrl_key, cf_key, repr(TyreParams()), tuple(GAIN_SPEEDS.tolist()))
    out = cache.cached_arrays("gains", inputs, lambda: dict(zip("GH", _design_gain_tables(type_key, ctrl_key,
                                                                                             cf_key))))
    return out["G"], out["H"]


def _design_gain_tables(type_key, ctrl_key, cf_key):
    table = dict(type_key)
    ctrl = ControllerParams(**dict(ctrl_key))
    Gs, Hs = [], []
    if cf_key is not None:
        path, speeds, G = cf_key
        cf = ControllerFile(np.asarray(speeds), np.asarray(G), np.zeros(len(speeds)), None, path)
        for k in range(len(TYPE_NAMES)):
            Gk, Hk = cf.stable_schedule(GAIN_SPEEDS, _type_vehicle(table, k), TyreParams(), who=TYPE_NAMES[k])
            Gs.append(np.asarray(Gk))
            Hs.append(np.asarray(Hk))
        return np.stack(Gs), np.stack(Hs)
    for k in range(len(TYPE_NAMES)):
        try:
            g = tracking.design_gains(GAIN_SPEEDS, _type_vehicle(table, k), TyreParams(), ctrl)
        except ParameterError as e:
            raise ParameterError("ControllerParams.lqr_*", f"weights giving a Hurwitz A + B G ({e})",
                                 ctrl_key) from None
        Gs.append(np.asarray(g.G))
        Hs.append(np.asarray(g.H))
    return np.stack(Gs), np.stack(Hs)


@functools.lru_cache(maxsize=8)
def _path_tables(lane_width):
    """Algorithm-2 lane changes for every LC_KAPPAS, resampled uniformly in the longitudinal coordinate:
    (n_k, LC_SAMPLES, 3) lateral offset / heading / curvature and (n_k,) lengths (cached as _gain_tables)."""
    inputs = (float(lane_width), tuple(LC_KAPPAS.tolist()), LC_SAMPLES, LC_DESIGN_SAMPLES)
    out = cache.cached_arrays("paths", inputs, lambda: dict(zip(("tab", "lens"), _design_path_tables(lane_width))))
    return out["tab"], out["lens"]


def _design_path_tables(lane_width):
    kb = jnp.asarray(LC_KAPPAS, jnp.float32)
    plan = lambda k: bezier.lane_change_table(float(lane_width), k, side=1.0, n=LC_DESIGN_SAMPLES, n_lead=1)
    tab = jax.jit(jax.vmap(plan))(kb)
    i0, i1 = int(tab.i_begin[0]), int(tab.i_end[0])
    uu = np.linspace(0.0, 1.0, LC_SAMPLES)
    tabs, lens = [], []
    for j in range(len(LC_KAPPAS)):
        x, y, h, kap = (np.asarray(a[j])[i0:i1 + 1] for a in (tab.x, tab.y, tab.heading, tab.curvature))
        L = x[-1] - x[0]
        u = x[0] + uu * L
        tabs.append(np.stack([np.interp(u, x, y), np.interp(u, x, h - h[0]), np.interp(u, x, kap)], -1))
        lens.append(L)
    return np.stack(tabs), np.asarray(lens)


PROB_WEIGHT_MAX = 1e6  # upper bound of one spawn / TV-action weight (weights are normalised)


def _probs(name, p, n):
    req = f"{n} non-negative weights in [0, {PROB_WEIGHT_MAX:g}] with a positive sum"
    try:
        a = np.asarray(p)
    except (TypeError, ValueError):
        raise ParameterError(name, req, p) from None
    elems = p if isinstance(p, list | tuple) else ()
    if isinstance(p, str | bytes | bool) or a.dtype.kind not in "iuf" or any(isinstance(x, bool) for x in elems):
        raise ParameterError(name, req, p)
    a = a.astype(float)
    if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(a < 0) or np.any(a > PROB_WEIGHT_MAX) \
            or not a.sum() > 0:
        raise ParameterError(name, req, np.ravel(a).tolist())
    return jnp.asarray(a / a.sum(), jnp.float32)


def _controller_key(controller):
    """Hashable cache key (path, speeds, G) of a tuned controller (a controller.ControllerFile or a file path)."""
    if controller is None:
        return None, None
    cf = controller if isinstance(controller, ControllerFile) else load_controller(controller)
    return cf, (cf.path, tuple(float(v) for v in cf.speeds), tuple(tuple(float(x) for x in g) for g in cf.G))


def make_params(lane_width=4.0, ctrl=None, tyre=None, types=None, type_probs=TYPE_PROBS,
                tv_probs=traffic.TV_PROBS, controller=None, **kw) -> SimParams:
    """Validated SimParams with gain schedules and lane-change paths designed for ``lane_width`` (host).

    ``types``: a TYPE_TABLE-like dict; ``type_probs`` / ``tv_probs``: weights (normalised here); ``controller``:
    a tuned controller (jaxdrive.controller.load_controller result or its file path) whose G(V) replaces the LQR
    design in the gain tables (H by eq. (33) per type) and whose speed gain replaces ctrl's; any other
    SimParams field by keyword."""
    lo, hi, unit, _ = SIM_RANGES["lane_width"]
    lane_width = check_range("lane_width", lane_width, lo, hi, lo_open=True)
    cf, cf_key = _controller_key(controller)
    ctrl = ctrl or ControllerParams()
    if cf is not None:
        ctrl = cf.controller_params(ctrl)
    tyre = tyre or TyreParams()
    vt = vehicle_types(types)
    names = {f.name for f in dataclasses.fields(SimParams)}
    for k in kw:
        if k not in names:
            raise ParameterError(k, "a SimParams field", kw[k])
    type_key = tuple(sorted((k, tuple(float(x) for x in v)) for k, v in (types or TYPE_TABLE).items()))
    ctrl_key = tuple((f.name, float(getattr(ctrl, f.name))) for f in dataclasses.fields(ControllerParams))
    G, H = _gain_tables(type_key, ctrl_key, cf_key)
    tab, lens = _path_tables(float(lane_width))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return SimParams(ctrl=ctrl, tyre=tyre, types=vt, gains_G=f32(G), gains_H=f32(H), lc_table=f32(tab),
                     lc_len=f32(lens), lc_kappa=f32(LC_KAPPAS), lane_width=float(lane_width),
                     type_probs=_probs("type_probs", type_probs, 3), tv_probs=_probs("tv_probs", tv_probs, 5), **kw)
