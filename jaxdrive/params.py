"""Frozen pytree parameter dataclasses (Table II defaults), validated at construction, outside jit.

Every numeric field is a traced pytree leaf, so one compiled kernel serves a whole sweep
(``vmap`` over a batched params object) and gradients flow to any field. Fields marked
``static`` are compile-time configuration. JAX rebuilds these objects without calling
``__init__`` (no validation of tracers or of ``in_axes`` placeholders); a user building one
with concrete numbers always gets validated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field

import jax
import numpy as np

from jaxdrive.errors import ParameterError

GRAVITY = 9.81


def static(default, **kw):
    return field(default=default, metadata={"static": True}, **kw)


def _is_concrete(v):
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


class _Validated:
    def __post_init__(self):
        vals = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.metadata.get("static") or not _is_concrete(v):
                continue
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)):
                raise ParameterError(f"{type(self).__name__}.{f.name}", "finite", v)
            vals[f.name] = a
        self._validate(vals)

    def _validate(self, v):  # pragma: no cover - overridden
        pass

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)

    def _need(self, v, name, cond, requirement):
        if name in v and not np.all(cond(v[name])):
            raise ParameterError(f"{type(self).__name__}.{name}", requirement, _show(v[name]))


def _show(a):
    a = np.asarray(a)
    return a.item() if a.ndim == 0 else a.tolist()


@pytree_dataclass
class VehicleParams(_Validated):
    """Single-track vehicle, Table II."""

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

    def _validate(self, v):
        self._need(v, "mass", lambda x: x > 0, "> 0 kg")
        self._need(v, "yaw_inertia", lambda x: x > 0, "> 0 kg m^2")
        self._need(v, "wheel_inertia", lambda x: x > 0, "> 0 kg m^2")
        self._need(v, "lf", lambda x: x > 0, "> 0 m")
        self._need(v, "lr", lambda x: x > 0, "> 0 m")
        self._need(v, "cg_height", lambda x: x >= 0, ">= 0 m")
        self._need(v, "preview", lambda x: x >= 0, ">= 0 m")
        self._need(v, "wheel_radius", lambda x: x > 0, "> 0 m")
        self._need(v, "gravity", lambda x: x > 0, "> 0 m/s^2")
        if {"lf", "lr", "wheelbase"} <= v.keys():
            if not np.allclose(v["lf"] + v["lr"], v["wheelbase"], rtol=0, atol=1e-6):
                raise ParameterError(
                    "VehicleParams.wheelbase",
                    f"equal to lf + lr = {_show(v['lf'] + v['lr'])} m",
                    _show(v["wheelbase"]),
                )
            self._need(v, "cg_height", lambda h: h < v["wheelbase"], "< wheelbase (eq. 28 needs L > h mu)")

    @property
    def fz_front(self):
        """Static front axle load m g l_r / L [N]."""
        return self.mass * self.gravity * self.lr / self.wheelbase

    @property
    def fz_rear(self):
        """Static rear axle load m g l_f / L [N]."""
        return self.mass * self.gravity * self.lf / self.wheelbase


@pytree_dataclass
class TyreParams(_Validated):
    """Pacejka magic formula eq. (7), Table II."""

    B: float = 3.9  # stiffness factor
    C: float = 5.4  # shape factor
    D: float = 0.7  # peak factor = mu_max
    E: float = 0.0  # curvature factor
    Sh: float = 0.0  # horizontal shift
    Sv: float = 0.0  # vertical shift

    def _validate(self, v):
        self._need(v, "B", lambda x: x > 0, "> 0")
        self._need(v, "C", lambda x: x > 1, "> 1 (C <= 1 has no finite peak slip tan(pi/2C)/B)")
        self._need(v, "D", lambda x: (x > 0) & (x <= 2), "in (0, 2]")
        self._need(v, "E", lambda x: x <= 1, "<= 1")


# ORT gains of the authors' code for C_f = 42000, C_r = 81000, V_x = 15 m/s (SPEC.md §6).
AUTHORS_G = (-3.46476, -0.742157, 1.13262, 4.63213)


@pytree_dataclass
class ControllerParams(_Validated):
    """Speed control eqs. (22)-(26) and ORT lane-switching control eqs. (31)-(33)."""

    gap_gain: float = 0.5  # k1 = -lambda1 of eq. (22) [1/s^2]
    speed_gain: float = 1.2  # k2 = -lambda2 of eq. (22) [1/s]
    accel_max: float = 5.0  # [m/s^2], SPEC.md §8
    accel_min: float = -12.0  # [m/s^2]
    control_period: float = 0.01  # controller zero-order hold [s]
    accel_increment: float = 2.0  # "accelerate" raises the target speed by this much [m/s]
    brake_factor: float = 0.8  # "brake" lowers the target speed to this fraction, SPEC.md §8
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
        self._need(v, "accel_max", lambda x: x > 0, "> 0 m/s^2")
        self._need(v, "accel_min", lambda x: x < 0, "< 0 m/s^2")
        self._need(v, "control_period", lambda x: x > 0, "> 0 s")
        self._need(v, "accel_increment", lambda x: x >= 0, ">= 0 m/s")
        self._need(v, "brake_factor", lambda x: (x > 0) & (x <= 1), "in (0, 1]")
        for name in ("lqr_q_beta", "lqr_q_r", "lqr_q_dy", "lqr_q_dpsi"):
            self._need(v, name, lambda x: x >= 0, ">= 0 (LQR state weight)")
        self._need(v, "lqr_q_dy", lambda x: x > 0, "> 0 (dy must be weighted for the LQR to regulate it)")
        self._need(v, "lqr_r", lambda x: x > 0, "> 0 (LQR input weight)")
        self._need(v, "steer_max", lambda x: (x > 0) & (x < 1.5), "in (0, 1.5) rad")
