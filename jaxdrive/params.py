"""Frozen pytree parameter dataclasses (Table II defaults), validated at construction, outside jit.

Every numeric field is a traced pytree leaf, so one compiled kernel serves a whole sweep
(``vmap`` over a batched params object) and gradients flow to any field. Fields marked
``static`` are compile-time configuration. JAX rebuilds these objects without calling
``__init__`` (no validation of tracers or of ``in_axes`` placeholders); a user building one
with concrete numbers (float, int or a concrete array, elementwise) always gets validated:
type (a real number, not a string/bool/None), finiteness, the field's physical range and the
consistency of fields that pass one by one but not together (ParameterError names the field).
"""

from __future__ import annotations

import dataclasses
from dataclasses import field

import jax
import numpy as np

from jaxdrive.errors import ParameterError
from jaxdrive.kernels.tire import GRAVITY  # noqa: F401  (params.GRAVITY: the vehicles' default g)


def static(default, **kw):
    return field(default=default, metadata={"static": True}, **kw)


def is_concrete(v):
    """False for a JAX tracer (inside jit/vmap/grad: validation is skipped), True for a concrete value."""
    return not isinstance(v, jax.core.Tracer)


def pytree_dataclass(cls):
    """frozen dataclass + pytree whose unflatten bypasses ``__init__`` (so no re-validation)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static"))
    meta = tuple(f.name for f in fields if f.metadata.get("static"))

    def flatten_with_keys(x):
        children = tuple((jax.tree_util.GetAttrKey(n), getattr(x, n)) for n in data)
        return children, tuple(getattr(x, n) for n in meta)

    def flatten(x):
        return tuple(getattr(x, n) for n in data), tuple(getattr(x, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for n, v in zip(meta, aux):
            object.__setattr__(obj, n, v)
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    cls._data_fields = data
    cls._meta_fields = meta
    return cls


def as_real(owner, name, v):
    """v as a float ndarray, or ParameterError naming ``owner.name``: strings, bools, None, complex and object
    arrays are refused, and so are NaN and +-inf (the type and finiteness check of every params class)."""
    a = np.asarray(v)
    if isinstance(v, str | bytes | bool | np.bool_) or a.dtype.kind not in "iuf":
        raise ParameterError(f"{owner}.{name}", "a real number or numeric array", _show_any(v))
    a = a.astype(float)
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{owner}.{name}", "finite", _show_any(v))
    return a


def _show_any(v):
    try:
        return _show(v)
    except (TypeError, ValueError):
        return repr(v)


class Validated:
    """Base of the params dataclasses: concrete fields validated on construction and on ``replace``."""

    def __post_init__(self):
        vals = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.metadata.get("static") or not is_concrete(v):
                continue
            vals[f.name] = as_real(type(self).__name__, f.name, v)
        self._validate(vals)

    def _validate(self, v):  # pragma: no cover - overridden
        pass

    def replace(self, **kw):
        """Copy with fields replaced (validated again); unknown fields and string values are refused."""
        names = {f.name: f for f in dataclasses.fields(self)}
        for k, v in kw.items():
            if k not in names:
                raise ParameterError(f"{type(self).__name__}.{k}", f"one of the fields {sorted(names)}", k)
            if not names[k].metadata.get("static") and isinstance(v, str | bytes):
                raise ParameterError(f"{type(self).__name__}.{k}", "a number or array, not a string", v)
        return dataclasses.replace(self, **kw)

    def _range(self, v, name, lo, hi, unit="", lo_open=False, hi_open=False):
        """Require lo <(=) v[name] <(=) hi (elementwise), message '[lo, hi] unit'."""
        if name not in v:
            return
        x = v[name]
        ok = (x > lo if lo_open else x >= lo) & (x < hi if hi_open else x <= hi)
        req = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}" + (f" {unit}" if unit else "")
        if not np.all(ok):
            raise ParameterError(f"{type(self).__name__}.{name}", req, _show(x))

    def _need(self, v, name, cond, requirement):
        if name in v and not np.all(cond(v[name])):
            raise ParameterError(f"{type(self).__name__}.{name}", requirement, _show(v[name]))


def _show(a):
    a = np.asarray(a)
    return a.item() if a.ndim == 0 else a.tolist()


# h <= 0.4 L: L - h mu* >= 0.2 L for mu* <= 2, so eq. (30) bounds stay <= 5 mu* m g l_f / L < 10 m g
CG_HEIGHT_MAX_RATIO = 0.4
AXLE_SHARE_RANGE = (0.1, 0.9)  # l_f / L, l_r / L: an axle with < 10 % of the load makes eq. (30) ~ 0


@pytree_dataclass
class VehicleParams(Validated):
    """Single-track vehicle, Table II, and the brake-force distribution (not in the paper).

    Ranges (validated): mass (0, 1e5] kg, yaw_inertia (0, 1e7] kg m^2, wheel_inertia (0, 100] kg m^2,
    lf, lr (0, 20] m with lf + lr = wheelbase and each in [0.1, 0.9] wheelbase, cg_height [0, 0.4 wheelbase],
    preview [0, 50] m, wheel_radius (0, 2] m, gravity (0, 30] m/s^2, brake_front [0, 1].
    """

    mass: float = 850.0  # m [kg]
    yaw_inertia: float = 1401.0  # I_z [kg m^2]
    wheel_inertia: float = 0.6  # I_w [kg m^2]
    lf: float = 1.5  # CG to front axle [m]
    lr: float = 0.9  # CG to rear axle [m]
    wheelbase: float = 2.4  # lf + lr [m]
    cg_height: float = 0.5  # h [m]
    preview: float = 1.0  # l_s, preview distance of eq. (31) [m]
    wheel_radius: float = 0.311  # R_w [m]
    gravity: float = GRAVITY
    # front share of the brake force with brakes="both" (kernels/vehicle.py); road cars ~0.6-0.7 [choice]
    brake_front: float = 0.65

    def _validate(self, v):
        self._range(v, "mass", 0.0, 1e5, "kg", lo_open=True)
        self._range(v, "yaw_inertia", 0.0, 1e7, "kg m^2", lo_open=True)
        self._range(v, "wheel_inertia", 0.0, 100.0, "kg m^2", lo_open=True)
        self._range(v, "lf", 0.0, 20.0, "m", lo_open=True)
        self._range(v, "lr", 0.0, 20.0, "m", lo_open=True)
        self._range(v, "wheelbase", 0.0, 40.0, "m", lo_open=True)
        self._range(v, "cg_height", 0.0, 10.0, "m")
        self._range(v, "preview", 0.0, 50.0, "m")
        self._range(v, "wheel_radius", 0.0, 2.0, "m", lo_open=True)
        self._range(v, "gravity", 0.0, 30.0, "m/s^2", lo_open=True)
        self._range(v, "brake_front", 0.0, 1.0)
        if {"lf", "lr", "wheelbase"} <= v.keys():
            if not np.allclose(v["lf"] + v["lr"], v["wheelbase"], rtol=0, atol=1e-6):
                raise ParameterError(
                    "VehicleParams.wheelbase",
                    f"equal to lf + lr = {_show(v['lf'] + v['lr'])} m",
                    _show(v["wheelbase"]),
                )
            lo, hi = AXLE_SHARE_RANGE
            for name in ("lf", "lr"):
                self._need(v, name, lambda x: (x >= lo * v["wheelbase"]) & (x <= hi * v["wheelbase"]),
                           f"in [{lo:g}, {hi:g}] x wheelbase (an axle carrying under {lo:.0%} of the load makes "
                           "the eq. (30) force bounds ~ 0)")
            self._need(v, "cg_height", lambda h: h <= CG_HEIGHT_MAX_RATIO * v["wheelbase"],
                       f"<= {CG_HEIGHT_MAX_RATIO:g} x wheelbase = {_show(CG_HEIGHT_MAX_RATIO * v['wheelbase'])} m "
                       "(higher, L - h mu* of eqs. (28)/(30) nears 0 and the force bounds blow up)")

    @property
    def fz_front(self):
        """Static front axle load m g l_r / L [N]."""
        return self.mass * self.gravity * self.lr / self.wheelbase

    @property
    def fz_rear(self):
        """Static rear axle load m g l_f / L [N]."""
        return self.mass * self.gravity * self.lf / self.wheelbase


# Road peak friction coefficients mu* [-], Wong, Theory of Ground Vehicles (4th ed., Table 1.3, peak values):
# asphalt/concrete dry 0.8-0.9, asphalt wet 0.5-0.7, snow hard-packed 0.2, ice 0.1.
ROAD_FRICTION = {"dry": 0.9, "wet": 0.6, "snow": 0.2, "ice": 0.1}
ROAD_MU_RANGE = (0.05, 1.2)  # valid road mu* everywhere (road_tyre, scenario distributions, tune specs)


@pytree_dataclass
class TyreParams(Validated):
    """Pacejka magic formula eq. (7), Table II, and the road friction scaling mu_scale (Pacejka's lambda_mu):
    peak friction mu* = D mu_scale (kernels.tire.peak_mu). Build a road with road_tyre(mu) or a preset name.

    Ranges (validated): B (0, 100], C (1, 10], D (0, 2], E [-10, 1], Sh, Sv [-0.5, 0.5], mu_scale (0, 5] with
    D mu_scale in (0, 2].
    """

    B: float = 3.9  # stiffness factor
    C: float = 5.4  # shape factor
    D: float = 0.7  # peak factor = mu_max
    E: float = 0.0  # curvature factor
    Sh: float = 0.0  # horizontal shift
    Sv: float = 0.0  # vertical shift
    mu_scale: float = 1.0  # road friction scaling of D (1 = the paper's tyre)

    def _validate(self, v):
        self._range(v, "B", 0.0, 100.0, lo_open=True)
        self._need(v, "C", lambda x: x > 1, "> 1 (C <= 1 has no finite peak slip tan(pi/2C)/B)")
        self._range(v, "C", 1.0, 10.0, lo_open=True)
        self._range(v, "D", 0.0, 2.0, lo_open=True)
        self._need(v, "E", lambda x: x <= 1, "<= 1")
        self._range(v, "E", -10.0, 1.0)
        self._range(v, "Sh", -0.5, 0.5)
        self._range(v, "Sv", -0.5, 0.5)
        self._range(v, "mu_scale", 0.0, 5.0, lo_open=True)
        if {"D", "mu_scale"} <= v.keys():
            self._need(v, "mu_scale", lambda x: (x * v["D"] > 0) & (x * v["D"] <= 2.0),
                       "with D x mu_scale (the peak friction mu*) in (0, 2]")


def road_tyre(mu, tyre: TyreParams | None = None) -> TyreParams:
    """tyre (default: Table II) on a road of peak friction mu* = mu: mu_scale = mu / D. mu is a number or
    concrete array in ROAD_MU_RANGE, or a preset name of ROAD_FRICTION ("dry", "wet", "snow", "ice"). A traced mu
    (per scene inside jit, validated on the host before) is scaled without checks."""
    tyre = TyreParams() if tyre is None else tyre
    if not isinstance(mu, str) and not is_concrete(mu):
        return tyre.replace(mu_scale=mu / tyre.D)
    if isinstance(mu, str):
        if mu not in ROAD_FRICTION:
            raise ParameterError("road.mu", f"one of {sorted(ROAD_FRICTION)} or a number in "
                                 f"[{ROAD_MU_RANGE[0]:g}, {ROAD_MU_RANGE[1]:g}] (peak road friction)", mu)
        mu = ROAD_FRICTION[mu]
    a = as_real("road", "mu", mu)
    lo, hi = ROAD_MU_RANGE
    if not np.all((a >= lo) & (a <= hi)):
        raise ParameterError("road.mu", f"in [{lo:g}, {hi:g}] (peak road friction)", _show(a))
    return tyre.replace(mu_scale=np.asarray(mu, float) / np.asarray(tyre.D, float) if a.ndim else
                        float(a) / float(tyre.D))


# ORT gains of the authors' code for C_f = 42000, C_r = 81000, V_x = 15 m/s (docs/model.md §6).
AUTHORS_G = (-3.46476, -0.742157, 1.13262, 4.63213)


@pytree_dataclass
class ControllerParams(Validated):
    """Speed control eqs. (22)-(26) and ORT lane-switching control eqs. (31)-(33)."""

    gap_gain: float = 0.5  # k1 = -lambda1 of eq. (22) [1/s^2]
    speed_gain: float = 1.2  # k2 = -lambda2 of eq. (22) [1/s]
    accel_max: float = 5.0  # [m/s^2], docs/model.md §8
    accel_min: float = -12.0  # [m/s^2]
    control_period: float = 0.01  # controller zero-order hold [s]
    accel_increment: float = 2.0  # "accelerate" raises the target speed by this much [m/s]
    brake_factor: float = 0.8  # "brake" lowers the target speed to this fraction, docs/model.md §8
    # LQR weights of the ORT feedback G (32): J = int x'Qx + r delta^2, x = [beta, r, dy, dpsi]
    lqr_q_beta: float = 0.0
    lqr_q_r: float = 0.0
    lqr_q_dy: float = 1.0
    lqr_q_dpsi: float = 1.0
    lqr_r: float = 1.0
    steer_max: float = 0.6  # steering saturation |delta| <= steer_max [rad] (not in the paper) [choice]

    def _validate(self, v):
        self._need(v, "gap_gain", lambda x: x > 0, "> 0 (eq. 22 error dynamics stable)")
        self._need(v, "speed_gain", lambda x: x > 0, "> 0 (eq. 22 error dynamics stable)")
        self._range(v, "gap_gain", 0.0, 100.0, "1/s^2", lo_open=True)
        self._range(v, "speed_gain", 0.0, 100.0, "1/s", lo_open=True)
        self._need(v, "accel_max", lambda x: x > 0, "> 0 m/s^2")
        self._range(v, "accel_max", 0.0, 30.0, "m/s^2", lo_open=True)
        self._need(v, "accel_min", lambda x: x < 0, "< 0 m/s^2")
        self._range(v, "accel_min", -30.0, 0.0, "m/s^2", hi_open=True)
        self._need(v, "control_period", lambda x: x > 0, "> 0 s")
        self._range(v, "control_period", 0.0, 1.0, "s", lo_open=True)
        self._range(v, "accel_increment", 0.0, 20.0, "m/s")
        self._need(v, "brake_factor", lambda x: (x > 0) & (x <= 1), "in (0, 1]")
        for name in ("lqr_q_beta", "lqr_q_r", "lqr_q_dy", "lqr_q_dpsi"):
            self._need(v, name, lambda x: x >= 0, ">= 0 (LQR state weight)")
            self._range(v, name, 0.0, 1e6, "(LQR state weight)")
        self._need(v, "lqr_q_dy", lambda x: x > 0, "> 0 (dy must be weighted for the LQR to regulate it)")
        self._need(v, "lqr_r", lambda x: x > 0, "> 0 (LQR input weight)")
        self._range(v, "lqr_r", 1e-6, 1e6, "(LQR input weight)")
        self._need(v, "steer_max", lambda x: (x > 0) & (x < 1.5), "in (0, 1.5) rad")
