"""Differentiable tuning of the ORT lane-change controller (eqs. 22-33) with optax, plus baselines.

A spec (``TuneSpec``; JSON/TOML via ``load_spec``) names the training and held-out distributions of lane
changes, the objective weights, the parametrisation of the gains, the optimiser and the budget.
Parametrisations (default ``schedule``; all give a gain table ``kernels.control.Gains`` on ``spec.grid``,
interpolated in V_x by ``control.gains_at`` as in the rollout):

- ``lqr``: Q = diag(softplus(q)), R = softplus(r) -> G(V) = -R^-1 B' P by a differentiable Riccati solve
  (``care``); stabilising by construction.
- ``gain``: one G for every speed, a log barrier keeping the spectral abscissa of A + B G (32) below -sigma.
- ``schedule``: G(V) on the grid, the same barrier at every speed of a fine check grid.

H(V) of the regulator equations (33) is recomputed from G inside the differentiated function (nominal
vehicle), so the controller does not know the sampled mass, friction or tyre stiffness of each run.
The closed loop (``rollout_cost``) is checkpointed per segment of controller steps (jax.checkpoint).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxdrive.controller import CONTROLLER_FORMAT, ControllerFile, load_controller  # noqa: F401  (re-exported)
from jaxdrive.errors import ParameterError, UsageError, check_int, check_range

PARAMETRISATIONS = ("lqr", "gain", "schedule")
SPEED_SCALE_RANGE = (0.5, 2.0)  # mass / tyre-stiffness multipliers the spec accepts
MU_RANGE = (0.1, 1.2)  # friction coefficients (tyre peak factor D) the spec accepts


# ------------------------------------------------------------------------------------------------- spec


@dataclasses.dataclass(frozen=True)
class Distribution:
    """Uniform ranges [lo, hi] of one distribution of lane changes (sample i from fold_in(key(seed), i))."""

    speed: tuple = (8.0, 14.0)  # held speed V [m/s]
    kappa_frac: tuple = (0.2, 0.8)  # path curvature bound as a fraction of mu g / V^2 (mu of the run)
    width: tuple = (3.5, 4.0)  # lane width W [m]
    lateral_error: tuple = (-0.05, 0.05)  # initial lateral offset from the path [m]
    heading_error: tuple = (-0.01, 0.01)  # initial heading error [rad]
    mu: tuple = (0.6, 0.8)  # friction coefficient (tyre peak factor D)
    mass_scale: tuple = (0.9, 1.1)  # mass and yaw inertia multiplier
    stiffness_scale: tuple = (0.9, 1.1)  # tyre stiffness factor B multiplier
    side: tuple = (1.0, 1.0)  # +1 left change; (-1, 1) draws both sides
    n: int = 64
    seed: int = 0


HELDOUT_DEFAULT = Distribution(speed=(7.0, 15.0), kappa_frac=(0.3, 0.85), lateral_error=(-0.08, 0.08),
                               heading_error=(-0.015, 0.015), mu=(0.55, 0.85), n=64, seed=1)
_RANGES = {"speed": (1.0, 40.0), "kappa_frac": (0.0, 1.5), "width": (1.0, 10.0), "lateral_error": (-1.0, 1.0),
           "heading_error": (-0.3, 0.3), "mu": MU_RANGE, "mass_scale": SPEED_SCALE_RANGE,
           "stiffness_scale": SPEED_SCALE_RANGE, "side": (-1.0, 1.0)}


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights of the per-run cost: time averages over the run plus the completion penalty.

    J = mean_t[w_lat e^2 + w_head dpsi^2 + w_steer delta^2 + w_rate (d delta/dt)^2 + w_jerk (d a_y/dt)^2]
        + w_completion (offset_end^2 + heading_end^2)   (e [m], dpsi [rad], delta [rad], a_y [m/s^2])
    """

    lateral: float = 10.0
    heading: float = 1.0
    steer: float = 0.1
    steer_rate: float = 0.01
    jerk: float = 1e-4
    completion: float = 10.0


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    train: Distribution = Distribution()
    heldout: Distribution = HELDOUT_DEFAULT
    objective: Objective = Objective()
    parametrisation: str = "schedule"
    grid: tuple = (6.0, 8.0, 10.0, 12.0, 14.0, 16.0)  # gain-schedule speeds [m/s]
    sigma: float = 0.5  # required stability margin: spectral abscissa of A + B G below -sigma [1/s]
    barrier_weight: float = 1e-3
    tune_speed_gain: bool = False  # tune k2 of eq. (22) jointly
    init_G: tuple | None = None  # starting G for "gain"/"schedule" ([4] or [K, 4]); default: the LQR design
    optimiser: tuple = (("clip_by_global_norm", (("max_norm", 1.0),)), ("adam", (("learning_rate", (
        "schedule", "cosine_decay_schedule", (("alpha", 0.05), ("decay_steps", 40), ("init_value", 0.1)))),)))
    steps: int = 40
    checkpoint_every: int = 10
    eval_every: int = 5
    duration: float = 8.5  # simulated time per lane change [s]
    dt: float = 5e-3  # RK4 step [s]
    mode: str = "rolling"
    segment: int = 50  # controller steps per checkpointed segment (jax.checkpoint)
    table_points: int = 1001
    cma: bool = True  # run the CMA-ES baseline (evosax) on the same objective and wall-clock budget
    cma_popsize: int = 8
    cma_std: float = 0.3
    baseline_seconds: float | None = None  # CMA-ES wall budget (default: the gradient run's wall time)

    def to_dict(self):
        d = dataclasses.asdict(self)
        d["optimiser"] = [{"name": n, **{k: _arg_dict(a) for k, a in kw}} for n, kw in self.optimiser]
        return d


def _arg_dict(v):
    if isinstance(v, tuple) and len(v) == 3 and v[0] == "schedule":
        return {"schedule": v[1], **{a: _arg_dict(b) for a, b in v[2]}}
    return v


def _pair(name, v, lo, hi):
    if isinstance(v, int | float) and not isinstance(v, bool):
        v = (v, v)
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ParameterError(name, f"a number or a [lo, hi] pair in [{lo:g}, {hi:g}]", v)
    a, b = (check_range(name, x, lo, hi) for x in v)
    if a > b:
        raise ParameterError(name, "a [lo, hi] pair with lo <= hi", list(v))
    return (a, b)


def _keys(name, d, allowed):
    if not isinstance(d, dict):
        raise UsageError(f"spec: '{name}' must be a table/object, got {type(d).__name__}")
    bad = sorted(set(d) - set(allowed))
    if bad:
        raise UsageError(f"spec: unknown key(s) {bad} in '{name}' (allowed: {sorted(allowed)})")


def _distribution(name, d, base):
    d = d or {}
    _keys(name, d, [f.name for f in dataclasses.fields(Distribution)])
    kw = {}
    for k, v in d.items():
        if k == "n":
            kw[k] = check_int(f"{name}.n", v, 1, 4096)
        elif k == "seed":
            kw[k] = check_int(f"{name}.seed", v, 0, 2**31 - 1)
        else:
            kw[k] = _pair(f"{name}.{k}", v, *_RANGES[k])
    out = dataclasses.replace(base, **kw)
    if out.kappa_frac[0] <= 0:
        raise ParameterError(f"{name}.kappa_frac", "> 0 (a lane change needs curvature)", list(out.kappa_frac))
    if out.side[0] not in (-1.0, 1.0) or out.side[1] not in (-1.0, 1.0):
        raise ParameterError(f"{name}.side", "+1, -1 or [-1, 1]", list(out.side))
    return out


def _optimiser_arg(i, k, val):
    """A setting of an optax function: a number, bool, string, or {"schedule": <optax schedule>, ...settings}."""
    import optax

    if isinstance(val, dict):
        name = val.get("schedule")
        fn = getattr(optax, name, None) if isinstance(name, str) and not name.startswith("_") else None
        if not callable(fn):
            raise UsageError(f"spec: optimiser[{i}].{k}.schedule must name an optax schedule (got {name!r})")
        kw = tuple(sorted((a, _optimiser_arg(i, f"{k}.{a}", b)) for a, b in val.items() if a != "schedule"))
        try:
            fn(**dict(kw))(0)
        except (TypeError, ValueError) as e:
            raise UsageError(f"spec: optimiser[{i}].{k} ({name}): {e}") from None
        return ("schedule", name, kw)
    if isinstance(val, float | int) and not isinstance(val, bool):
        return check_range(f"optimiser[{i}].{k}", val, -1e6, 1e6) if isinstance(val, float) else \
            check_int(f"optimiser[{i}].{k}", val, -10**6, 10**6)
    if isinstance(val, bool | str) or val is None:
        return val
    raise UsageError(f"spec: optimiser[{i}].{k} must be a number, string, bool or a schedule object")


def _build_arg(v):
    import optax

    if isinstance(v, tuple) and len(v) == 3 and v[0] == "schedule":
        return getattr(optax, v[1])(**{a: _build_arg(b) for a, b in v[2]})
    return v


def _optimiser_spec(v):
    import optax

    if not isinstance(v, list) or not v:
        raise UsageError("spec: 'optimiser' must be a non-empty list of {name: <optax function>, ...settings}")
    out = []
    for i, item in enumerate(v):
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise UsageError(f"spec: optimiser[{i}] must be an object with a 'name' (an optax function)")
        name = item["name"]
        fn = getattr(optax, name, None)
        if not callable(fn) or name.startswith("_"):
            raise UsageError(f"spec: optimiser[{i}].name {name!r} is not an optax function")
        kw = tuple(sorted((k, _optimiser_arg(i, k, val)) for k, val in item.items() if k != "name"))
        try:
            t = fn(**{k: _build_arg(a) for k, a in kw})
        except (TypeError, ValueError) as e:
            raise UsageError(f"spec: optimiser[{i}] ({name}): {e}") from None
        if not isinstance(t, optax.GradientTransformation):
            raise UsageError(f"spec: optimiser[{i}].name {name!r} does not build an optax GradientTransformation")
        out.append((name, kw))
    return tuple(out)


def spec_from_dict(d: dict) -> TuneSpec:
    """Validated TuneSpec from a plain dict (unknown keys and out-of-range values are errors)."""
    base = TuneSpec()
    _keys("spec", d, [f.name for f in dataclasses.fields(TuneSpec)])
    kw = {}
    for k, v in d.items():
        if k in ("train", "heldout"):
            kw[k] = _distribution(k, v, getattr(base, k))
        elif k == "objective":
            _keys(k, v, [f.name for f in dataclasses.fields(Objective)])
            kw[k] = Objective(**{n: check_range(f"objective.{n}", x, 0.0, 1e6) for n, x in v.items()})
        elif k == "parametrisation":
            if v not in PARAMETRISATIONS:
                raise ParameterError("parametrisation", f"one of {PARAMETRISATIONS}", v)
            kw[k] = v
        elif k == "mode":
            if v not in ("rolling", "full"):
                raise ParameterError("mode", "'rolling' or 'full'", v)
            kw[k] = v
        elif k == "grid":
            if not isinstance(v, list) or not v:
                raise ParameterError("grid", "a non-empty increasing list of speeds in [1, 40] m/s", v)
            g = tuple(check_range("grid", x, 1.0, 40.0) for x in v)
            if any(b <= a for a, b in zip(g, g[1:])):
                raise ParameterError("grid", "strictly increasing speeds", list(g))
            kw[k] = g
        elif k == "sigma":
            kw[k] = check_range("sigma", v, 0.0, 20.0)
        elif k == "barrier_weight":
            kw[k] = check_range("barrier_weight", v, 0.0, 1e3)
        elif k in ("tune_speed_gain", "cma"):
            if not isinstance(v, bool):
                raise ParameterError(k, "true or false", v)
            kw[k] = v
        elif k == "init_G":
            a = np.asarray(v, dtype=object)
            try:
                a = np.asarray(v, float)
            except (TypeError, ValueError):
                raise ParameterError("init_G", "4 numbers or a [K, 4] table", v) from None
            if a.shape[-1:] != (4,) or a.ndim > 2 or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1e3):
                raise ParameterError("init_G", "4 finite numbers (|G| <= 1e3) or a [K, 4] table", v)
            kw[k] = tuple(map(tuple, a)) if a.ndim == 2 else tuple(a)
        elif k == "optimiser":
            kw[k] = _optimiser_spec(v)
        elif k == "steps":
            kw[k] = check_int("steps", v, 0, 100_000)
        elif k in ("checkpoint_every", "eval_every"):
            kw[k] = check_int(k, v, 1, 100_000)
        elif k == "duration":
            kw[k] = check_range("duration", v, 1.0, 60.0)
        elif k == "dt":
            kw[k] = check_range("dt", v, 1e-4, 0.01)
        elif k == "segment":
            kw[k] = check_int("segment", v, 1, 10_000)
        elif k == "table_points":
            kw[k] = check_int("table_points", v, 101, 20_001)
        elif k == "cma_popsize":
            kw[k] = check_int("cma_popsize", v, 4, 256)
        elif k == "cma_std":
            kw[k] = check_range("cma_std", v, 0.0, 10.0, lo_open=True)
        elif k == "baseline_seconds":
            kw[k] = None if v is None else check_range("baseline_seconds", v, 0.0, 86400.0)
    spec = dataclasses.replace(base, **kw)
    if spec.init_G is not None:
        a = np.asarray(spec.init_G)
        if spec.parametrisation == "lqr":
            raise UsageError("spec: init_G is for the 'gain' and 'schedule' parametrisations (lqr starts from Q, R)")
        if spec.parametrisation == "schedule" and a.ndim == 2 and a.shape[0] != len(spec.grid):
            raise ParameterError("init_G", f"a [{len(spec.grid)}, 4] table (one row per grid speed)", a.tolist())
        if spec.parametrisation == "gain" and a.ndim != 1:
            raise ParameterError("init_G", "4 numbers for the 'gain' parametrisation", a.tolist())
    from jaxdrive import tracking

    cap = tracking.max_stable_dt(min(spec.train.speed[0], spec.heldout.speed[0]), mode=spec.mode)
    if spec.dt > cap:
        raise ParameterError("dt", f"<= {cap:.3g} s for mode {spec.mode!r} (RK4 stability)", spec.dt)
    return spec


def load_spec(path) -> TuneSpec:
    """TuneSpec from a .json or .toml file (clear UsageError for a missing or malformed file)."""
    from jaxdrive.files import read_spec_object

    return spec_from_dict(read_spec_object(path, "SPEC", "spec file"))


def spec_dict_roundtrip(spec: TuneSpec) -> dict:
    from jaxdrive.files import to_jsonable

    return to_jsonable(spec.to_dict())


def make_optimiser(spec: TuneSpec):
    import optax

    return optax.chain(*(getattr(optax, n)(**{k: _build_arg(a) for k, a in kw}) for n, kw in spec.optimiser))


# ------------------------------------------------------------------------------------------ the batch


class Batch(NamedTuple):
    """One distribution's lane changes as arrays (leading axis = run)."""

    x0: object  # [N, 7] initial states
    packed: object  # [N, n, 5] control.pack_table of each path
    end: object  # [N, 3] last path point (x, y, heading): the target-lane line
    v_ref: object  # [N] held speeds
    mass_scale: object  # [N] mass and yaw-inertia multiplier of the plant
    mu: object  # [N] friction coefficient (tyre peak factor D) of the plant
    stiffness_scale: object  # [N] tyre stiffness-factor (B) multiplier of the plant


def sample_cases(dist: Distribution) -> dict:
    """Per-run parameters drawn uniformly; run i uses fold_in(PRNGKey(seed), i), so any n gives the same runs."""
    import jax

    names = ("speed", "kappa_frac", "width", "lateral_error", "heading_error", "mu", "mass_scale",
             "stiffness_scale", "side")
    key = jax.random.PRNGKey(dist.seed)
    u = np.asarray(jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (len(names),)))(
        np.arange(dist.n)), float)
    out = {}
    for j, nm in enumerate(names):
        lo, hi = getattr(dist, nm)
        out[nm] = lo + (hi - lo) * u[:, j]
    out["side"] = np.where(out["side"] < 0, -1.0, 1.0) if dist.side != (1.0, 1.0) else np.ones(dist.n)
    g = 9.81
    out["kappa"] = out["kappa_frac"] * out["mu"] * g / out["speed"] ** 2
    return out


def make_batch(dist: Distribution, spec: TuneSpec, vehicle=None, tyre=None) -> tuple[Batch, dict]:
    """Batch of closed-loop runs for a distribution (path tables from Algorithm 2, perturbed plants)."""
    import jax
    import jax.numpy as jnp

    from jaxdrive import tracking
    from jaxdrive.kernels import control
    from jaxdrive.kernels import vehicle as veh
    from jaxdrive.params import TyreParams, VehicleParams

    vehicle, tyre = vehicle or VehicleParams(), tyre or TyreParams()
    c = sample_cases(dist)
    tabs = [tracking.lane_change_path(w, k, side=s, n=spec.table_points)
            for w, k, s in zip(c["width"], c["kappa"], c["side"])]
    packed = jnp.stack([control.pack_table(t) for t in tabs]).astype(jnp.float32)
    end = jnp.asarray(np.array([[float(t.x[-1]), float(t.y[-1]), float(t.heading[-1])] for t in tabs]), jnp.float32)
    n = dist.n
    bc = lambda a: jnp.broadcast_to(jnp.asarray(a, jnp.float32), (n,))
    x0 = jax.vmap(lambda v, y, p: veh.initial_state(v, 0.0, y, p, wheel_radius=vehicle.wheel_radius))(
        bc(c["speed"]), bc(c["lateral_error"]), bc(c["heading_error"]))
    return Batch(x0, packed, end, bc(c["speed"]), bc(c["mass_scale"]), bc(c["mu"]), bc(c["stiffness_scale"])), c


def plant(vehicle, tyre, mass_scale, mu, stiffness_scale):
    """The perturbed (vehicle, tyre) of one run; other fields stay compile-time constants (XLA folds E = 0)."""
    return (_tree_set(vehicle, mass=vehicle.mass * mass_scale, yaw_inertia=vehicle.yaw_inertia * mass_scale),
            _tree_set(tyre, D=mu, B=tyre.B * stiffness_scale))


def _tree_set(obj, **kw):
    """Copy of a params pytree with some leaves replaced (no re-validation: values are derived from valid ones)."""
    import jax

    leaves, tdef = jax.tree.flatten(obj)
    d = dict(zip(type(obj)._data_fields, leaves))
    d.update(kw)
    return jax.tree.unflatten(tdef, [d[n] for n in type(obj)._data_fields])


# -------------------------------------------------------------------------------------- Riccati / gains


def care(A, B, Q, R, iters=40, newton=2):
    """Stabilising solution P of the CARE A'P + PA - P B R^-1 B' P + Q = 0 (single input), differentiable.

    Forward: matrix-sign iteration on the Hamiltonian (determinant scaling), under stop_gradient; then
    ``newton`` Kleinman steps (a Lyapunov solve each). Newton's map has zero derivative in P at the
    solution, so the gradient of the last step is the exact derivative of P (implicit function theorem).
    """
    import jax
    import jax.numpy as jnp

    n = A.shape[0]
    In = jnp.eye(n, dtype=A.dtype)
    Hm = jnp.block([[A, -jnp.outer(B, B) / R], [-Q, -A.T]])

    def sign_step(_, Z):
        c = jnp.abs(jnp.linalg.det(Z)) ** (-1.0 / (2 * n))
        return 0.5 * (c * Z + jnp.linalg.inv(Z) / c)

    W = jax.lax.stop_gradient(jax.lax.fori_loop(0, iters, sign_step, jax.lax.stop_gradient(Hm)))
    M = jnp.concatenate([W[:n, n:], W[n:, n:] + In])
    N = -jnp.concatenate([W[:n, :n] + In, W[n:, :n]])
    P = jnp.linalg.solve(M.T @ M, M.T @ N)
    P = jax.lax.stop_gradient(0.5 * (P + P.T))
    for _ in range(newton):  # Kleinman: (A - B K)' X + X (A - B K) = -(Q + K' R K), K = R^-1 B' P
        K = B @ P / R
        Acl = A - jnp.outer(B, K)
        L = jnp.kron(In, Acl.T) + jnp.kron(Acl.T, In)
        rhs = -(Q + R * jnp.outer(K, K))
        P = jnp.linalg.solve(L, rhs.reshape(-1)).reshape(n, n)
        P = 0.5 * (P + P.T)
    return P


def lqr_gain_jnp(A, B, Q, R):
    """LQR feedback in the paper's sign, delta = G x with G = -R^-1 B' P (jnp; same as tracking.lqr_gain)."""
    return -(B @ care(A, B, Q, R)) / R


def _softplus_inv(y):
    y = np.maximum(np.asarray(y, float), 1e-4)
    return y + np.log(-np.expm1(-y))


def initial_theta(spec: TuneSpec, ctrl=None):
    """Starting parameters: the default LQR design (ControllerParams weights) in each parametrisation."""
    import jax.numpy as jnp

    from jaxdrive import tracking
    from jaxdrive.params import ControllerParams

    ctrl = ctrl or ControllerParams()
    if spec.parametrisation == "lqr":
        q = [ctrl.lqr_q_beta, ctrl.lqr_q_r, ctrl.lqr_q_dy, ctrl.lqr_q_dpsi]
        th = {"q": jnp.asarray(_softplus_inv(q), jnp.float32), "r": jnp.asarray(_softplus_inv(ctrl.lqr_r), jnp.float32)}
    else:
        if spec.init_G is not None:
            G = np.asarray(spec.init_G, float)
            if spec.parametrisation == "schedule" and G.ndim == 1:
                G = np.tile(G, (len(spec.grid), 1))
        elif spec.parametrisation == "gain":
            G = tracking.ort_feedback_gain(float(np.median(spec.grid)), ctrl=ctrl)
        else:
            G = np.stack([tracking.ort_feedback_gain(v, ctrl=ctrl) for v in spec.grid])
        th = {"G": jnp.asarray(G, jnp.float32)}
    if spec.tune_speed_gain:
        th["k2"] = jnp.asarray(_softplus_inv(ctrl.speed_gain), jnp.float32)
    return th


def gain_table(theta, spec: TuneSpec, vehicle, tyre):
    """kernels.control.Gains on spec.grid from the parameters (jnp; H from eq. 33 at each grid speed)."""
    import jax
    import jax.numpy as jnp

    from jaxdrive.kernels import control

    grid = jnp.asarray(spec.grid, jnp.result_type(float))
    mats = jax.vmap(lambda v: control.lateral_model(v, vehicle, tyre))(grid)
    A, B, E, C = mats
    if spec.parametrisation == "lqr":
        Q = jnp.diag(jax.nn.softplus(theta["q"]))
        R = jax.nn.softplus(theta["r"])
        G = jax.vmap(lambda a, b: lqr_gain_jnp(a, b, Q, R))(A, B)
    elif spec.parametrisation == "gain":
        G = jnp.broadcast_to(theta["G"], (grid.shape[0], 4))
    else:
        G = theta["G"]
    H = jax.vmap(lambda a, b, e, c, g: control.ort_feedforward(a, b, e, c, g)[0])(A, B, E, C, G)
    return control.Gains(grid, G, H)


def check_speeds(spec: TuneSpec, n_sub=4):
    """Speeds where the stability margin is checked: the grid and n_sub - 1 points inside each interval,
    spanning the training and held-out speed ranges."""
    lo = min(spec.grid[0], spec.train.speed[0], spec.heldout.speed[0])
    hi = max(spec.grid[-1], spec.train.speed[1], spec.heldout.speed[1])
    pts = [lo, hi, *spec.grid]
    for a, b in zip(spec.grid, spec.grid[1:]):
        pts += list(np.linspace(a, b, n_sub + 1)[1:-1])
    return tuple(sorted(set(round(float(p), 6) for p in pts)))


def abscissae(gains, speeds, vehicle, tyre):
    """Spectral abscissa max Re eig(A + B G(V)) of (32) at each speed, G(V) as the rollout interpolates it."""
    import jax
    import jax.numpy as jnp

    from jaxdrive.kernels import control

    def one(v):
        A, B, _, _ = control.lateral_model(v, vehicle, tyre)
        G, _ = control.gains_at(gains, v)
        return jnp.max(jnp.linalg.eigvals(control.closed_loop_matrix(A, B, G)).real)

    return jax.vmap(one)(jnp.asarray(speeds, jnp.result_type(float)))


def barrier(alpha, sigma, weight, d0=1.0):
    """Log barrier on the margin d = -sigma - alpha: weight * sum (log(d / d0))^2 for d < d0, inf for d <= 0."""
    import jax.numpy as jnp

    d = -sigma - alpha
    ok = d > 0
    ds = jnp.where(ok, d, 1.0)
    b = jnp.where(ds < d0, jnp.log(ds / d0) ** 2, 0.0)
    return weight * jnp.sum(jnp.where(ok, b, jnp.inf))


# ------------------------------------------------------------------------------------------ closed loop


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of the differentiable closed loop."""

    dt: float
    sub_steps: int
    n_seg: int
    seg_len: int
    mode: str = "rolling"
    window: int = 16
    remat: bool = True
    record: bool = False

    @property
    def period(self):
        return self.dt * self.sub_steps

    @property
    def n_ctrl(self):
        return self.n_seg * self.seg_len


def loop_config(spec: TuneSpec, ctrl=None, remat=True, record=False) -> LoopConfig:
    from jaxdrive.params import ControllerParams

    period = float((ctrl or ControllerParams()).control_period)
    sub = max(1, int(math.ceil(period / spec.dt - 1e-9)))
    n_ctrl = max(1, int(math.ceil(spec.duration / period - 1e-9)))
    seg = min(spec.segment, n_ctrl)
    return LoopConfig(period / sub, sub, int(math.ceil(n_ctrl / seg)), seg, spec.mode, remat=remat, record=record)


def rk4_steps(s, ui, mc, dt, n, vehicle, tyre, mode):
    """n classical RK4 steps of the single-track model (5a)-(5c) at a held input, all 4 n stages in one lax.scan:
    one copy of the model in the compiled graph (its gradient compiles several times faster than inlined stages)."""
    import jax
    import jax.numpy as jnp

    from jaxdrive.kernels import vehicle as veh

    dtype = s[0].dtype
    hs = jnp.tile(jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype) * dt, n)
    ws = jnp.tile(jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype) * (dt / 6.0), n)
    last = jnp.tile(jnp.asarray([False, False, False, True]), n)

    def stage(c, hwl):
        base, kp, acc = c
        h, w, end = hwl
        k = veh.derivatives(tuple(a + h * b for a, b in zip(base, kp)), ui, mc, vehicle, tyre, mode=mode,
                            beyond_peak="literal")
        acc = tuple(a + w * b for a, b in zip(acc, k))
        base = tuple(jnp.where(end, a + b, a) for a, b in zip(base, acc))
        acc = tuple(jnp.where(end, 0.0, a) for a in acc)
        return (base, k, acc), None

    z = tuple(jnp.zeros_like(a) for a in s)
    return jax.lax.scan(stage, (s, z, z), (hs, ws, last))[0][0]


def rollout_cost(x0, packed, end, v_ref, gains, vehicle, tyre, ctrl, w: Objective, cfg: LoopConfig):
    """One closed-loop lane change (ORT steering (32) + speed hold (22)-(26), RK4) and its cost terms.

    Returns (cost, info): info holds the final offset/heading error, completion flag, max |e| and, with
    cfg.record, the lateral error at every controller instant.
    """
    import jax
    import jax.numpy as jnp

    from jaxdrive.kernels import control, tire
    from jaxdrive.kernels import vehicle as veh

    kw = dict(mode=cfg.mode, beyond_peak="literal")
    mc = veh.model_constants(vehicle, tyre, **kw)
    s_star = mc.s_star if mc.s_star is not None else tire.peak_slip(tyre)
    torque_gain = vehicle.wheel_radius * vehicle.mass + vehicle.wheel_inertia / vehicle.wheel_radius  # (26)
    ls = vehicle.preview
    rate = 1.0 / cfg.period

    def ctrl_step(carry, _):
        st, idx, d_prev, ay_prev, acc = carry
        s, e, h_t, rho, j = control.project_packed(packed, (st[veh.X], st[veh.Y]), idx, cfg.window)
        dpsi = control.wrap_pi(h_t - st[veh.PSI])
        dy = -(e - ls * jnp.sin(dpsi))  # (31)
        tan_beta = st[veh.VY] / jnp.maximum(st[veh.VX], tire.SPEED_EPS)
        G, H = control.gains_at(gains, st[veh.VX])
        xe = jnp.stack([tire.atan(tan_beta), st[veh.R], dy, dpsi])
        delta = jnp.clip(control.ort_steer(xe, rho, G, H), -ctrl.steer_max, ctrl.steer_max)  # (32)
        f_up, f_lo = tire.rear_force_bounds_tan(tan_beta, vehicle, tyre, s_star)  # (30)
        lo = jnp.maximum(f_lo / vehicle.mass, ctrl.accel_min)
        hi = jnp.minimum(f_up / vehicle.mass, ctrl.accel_max)
        a = jnp.clip(control.speed_accel(st[veh.VX], v_ref, ctrl), lo, hi)  # (22), (24)
        ui = veh.input_terms(jnp.stack([delta, a * torque_gain]), vehicle)
        st1 = rk4_steps(st, ui, mc, cfg.dt, cfg.sub_steps, vehicle, tyre, cfg.mode)
        a_y = (st1[veh.VY] - st[veh.VY]) * rate + st[veh.VX] * st[veh.R]  # mean dV_y/dt over the period + V r
        terms = jnp.stack([e * e, dpsi * dpsi, delta * delta, ((delta - d_prev) * rate) ** 2,
                           ((a_y - ay_prev) * rate) ** 2])
        acc = (acc[0] + terms, jnp.maximum(acc[1], jnp.abs(e)))
        return (st1, j.astype(idx.dtype), delta, a_y, acc), (e if cfg.record else None)

    def segment(carry, _):
        return jax.lax.scan(ctrl_step, carry, None, length=cfg.seg_len)

    seg_fn = jax.checkpoint(segment) if cfg.remat else segment
    z = jnp.zeros((), x0.dtype)
    tab_xy = packed[:, :2]
    idx0 = jnp.argmin(jnp.sum((tab_xy - x0[jnp.array([veh.X, veh.Y])]) ** 2, axis=-1)).astype(jnp.int32)
    carry0 = (veh.split_state(x0), idx0, z, z, (jnp.zeros(5, x0.dtype), z))
    (sT, _, _, _, (sums, max_e)), rec = jax.lax.scan(seg_fn, carry0, None, length=cfg.n_seg)
    px, py = sT[veh.X] - end[0], sT[veh.Y] - end[1]
    off = jnp.cos(end[2]) * py - jnp.sin(end[2]) * px
    herr = control.wrap_pi(sT[veh.PSI] - end[2])
    mean = sums / cfg.n_ctrl
    wv = jnp.asarray([w.lateral, w.heading, w.steer, w.steer_rate, w.jerk], x0.dtype)
    cost = jnp.sum(wv * mean) + w.completion * (off * off + herr * herr)
    cost = jnp.where(jnp.isfinite(cost), cost, 1e6)  # a diverged run costs a large finite number
    done = (jnp.abs(off) < 0.1) & (jnp.abs(herr) < jnp.deg2rad(3.0))
    info = {"final_offset": off, "final_heading_error": herr, "completed": done, "max_lateral_error": max_e,
            "terms": mean}
    if cfg.record:
        info["lateral_error"] = rec.reshape(-1)
    return cost, info


def _ctrl_of(theta, ctrl):
    import jax

    if "k2" in theta:
        return ctrl.replace(speed_gain=jax.nn.softplus(theta["k2"]))
    return ctrl


def batch_cost(theta, batch: Batch, nominal, spec: TuneSpec, cfg: LoopConfig, with_barrier=True):
    """Mean cost over a batch (+ the stability barrier for 'gain'/'schedule'); returns (cost, info)."""
    import jax
    import jax.numpy as jnp

    vehicle, tyre, ctrl = nominal
    gains = gain_table(theta, spec, vehicle, tyre)
    ctrl = _ctrl_of(theta, ctrl)

    def f(x0, pk, en, v, ms, mu, ss):
        vb, tb = plant(vehicle, tyre, ms, mu, ss)
        return rollout_cost(x0, pk, en, v, gains, vb, tb, ctrl, spec.objective, cfg)

    costs, info = jax.vmap(f)(batch.x0, batch.packed, batch.end, batch.v_ref, batch.mass_scale, batch.mu,
                              batch.stiffness_scale)
    total = jnp.mean(costs)
    alpha = abscissae(gains, check_speeds(spec), vehicle, tyre)
    if with_barrier and spec.parametrisation != "lqr":
        total = total + barrier(alpha, spec.sigma, spec.barrier_weight)
    info = {**info, "costs": costs, "alpha": alpha}
    return total, info


class Compiled(NamedTuple):
    value_and_grad: object
    value: object
    alpha: object
    traces: dict


def nominal_params():
    from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

    return VehicleParams(), TyreParams(), ControllerParams()


def graph_key(spec: TuneSpec) -> TuneSpec:
    """The spec with the fields that do not change the compiled graph reset (budget, optimiser, data, baseline)."""
    base = TuneSpec()
    return dataclasses.replace(spec, train=Distribution(speed=spec.train.speed),  # speeds set the check grid
                               heldout=Distribution(speed=spec.heldout.speed), **{f: getattr(base, f) for f in (
                                   "init_G", "optimiser", "steps", "checkpoint_every", "eval_every", "cma",
                                   "cma_popsize", "cma_std", "baseline_seconds", "table_points")})


def compiled(spec: TuneSpec, remat: bool = True, nominal=None):
    """Cached ``_compiled`` for the spec's graph (specs differing only in budget or data share it)."""
    return _compiled(graph_key(spec), remat, nominal)


@functools.lru_cache(maxsize=8)
def _compiled(spec: TuneSpec, remat: bool = True, nominal=None):
    """Jitted (value_and_grad, value, abscissae) of the batch cost over (theta, batch); the nominal params are
    compile-time constants (hashable); ``value`` also records the lateral error at every controller instant.
    traces["grad"] / traces["value"] count (re)traces."""
    import jax

    nominal = nominal or nominal_params()
    cfg = loop_config(spec, nominal[2], remat=remat)
    cfg_rec = dataclasses.replace(cfg, record=True, remat=False)
    traces = {"grad": 0, "value": 0}

    def loss(theta, batch):
        traces["grad"] += 1
        return batch_cost(theta, batch, nominal, spec, cfg)[0]

    def value(theta, batch):
        traces["value"] += 1
        return batch_cost(theta, batch, nominal, spec, cfg_rec)

    def alpha(theta):
        vehicle, tyre, _ = nominal
        return abscissae(gain_table(theta, spec, vehicle, tyre), check_speeds(spec), vehicle, tyre)

    return Compiled(jax.jit(jax.value_and_grad(loss)), jax.jit(value), jax.jit(alpha), traces)


# ---------------------------------------------------------------------------------------- host helpers


def stability_margins(theta, spec: TuneSpec, fn):
    """(speeds, margin = -max Re eig(A + B G(V))) on the check grid (nominal vehicle)."""
    return np.asarray(check_speeds(spec)), -np.asarray(fn.alpha(theta), float)


def check_start(theta, spec: TuneSpec, fn):
    """Refuse a start that is not stable with the required margin (clear message naming the speed)."""
    speeds, margin = stability_margins(theta, spec, fn)
    need = spec.sigma if spec.parametrisation != "lqr" else 0.0
    i = int(np.argmin(margin))
    if not margin[i] > need:
        what = "init_G" if spec.init_G is not None else "the default LQR start"
        raise ParameterError(what, f"a start whose closed loop A + B G (eq. 32) has spectral abscissa < "
                             f"-sigma = {-need:g} 1/s at every speed; at V = {speeds[i]:g} m/s it is "
                             f"{-margin[i]:.4g} (refused: a destabilising start)", None)
    return margin


def gains_to_json(theta, spec: TuneSpec, nominal=None):
    """The params file contents for tuned parameters (G, H on the grid + speed gain + provenance)."""
    import jax

    vehicle, tyre, ctrl = nominal or nominal_params()
    with jax.enable_x64(False):
        g = gain_table(theta, spec, vehicle, tyre)
    out = {"format": CONTROLLER_FORMAT, "version": 1, "parametrisation": spec.parametrisation,
           "speeds": [float(v) for v in np.asarray(g.v)], "G": np.asarray(g.G, float).tolist(),
           "H": np.asarray(g.H, float).tolist(),
           "speed_gain": float(np.asarray(_ctrl_of(theta, ctrl).speed_gain)),
           "note": "ORT feedback G(V) of eq. (32) on a speed grid (linear interpolation, clamped); H(V) of eq. (33) "
                   "for the nominal vehicle (users recompute H for their vehicle)"}
    if spec.parametrisation == "lqr":
        out["lqr_q"] = np.asarray(jax.nn.softplus(theta["q"]), float).tolist()
        out["lqr_r"] = float(jax.nn.softplus(theta["r"]))
    return out


def _save_checkpoint(path, step, theta, opt_state, history, wall):
    import jax

    from jaxdrive.files import write_npz

    th = {f"theta_{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(theta))}
    op = {f"opt_{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(opt_state))}
    write_npz(path, step=np.int64(step), wall=np.float64(wall), history=np.asarray(json.dumps(history)), **th, **op)


def _load_checkpoint(path, theta0, opt0):
    import jax
    import jax.numpy as jnp

    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        tl, td = jax.tree.flatten(theta0)
        ol, od = jax.tree.flatten(opt0)
        theta = jax.tree.unflatten(td, [jnp.asarray(d[f"theta_{i}"], a.dtype).reshape(np.shape(a))
                                        for i, a in enumerate(tl)])
        opt = jax.tree.unflatten(od, [jnp.asarray(d[f"opt_{i}"], jnp.asarray(a).dtype).reshape(np.shape(a))
                                      for i, a in enumerate(ol)])
        hist = json.loads(str(d["history"]))
        return int(d["step"]), theta, opt, hist, float(d["wall"])
    except Exception as e:  # damaged file: name it
        raise UsageError(f"--resume: checkpoint {str(path)!r} is damaged or from another spec ({type(e).__name__}: "
                         f"{e})") from None


def _finite_tree(t):
    import jax

    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree.leaves(t))


def _progress(total, initial, enabled):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, file=sys.stderr, desc="tune", unit="step")


@functools.lru_cache(maxsize=8)
def _step_fns(key: TuneSpec, optimiser):
    """Jitted (optimiser step + margins of the candidate, scaled step) shared by runs of the same graph/optimiser."""
    import jax
    import optax

    fn = compiled(key)
    opt = make_optimiser(dataclasses.replace(key, optimiser=optimiser))

    @jax.jit
    def update(theta, opt_state, g):
        updates, new_opt = opt.update(g, opt_state, theta)
        cand = optax.apply_updates(theta, updates)
        return updates, new_opt, cand, fn.alpha(cand)

    scaled = jax.jit(lambda th, u, c: optax.apply_updates(th, jax.tree.map(lambda a: a * c, u)))
    return update, scaled


def run_cma(spec: TuneSpec, fn, batch, theta0, seconds, key=0, log=None):
    """CMA-ES (evosax) on the same cost and batch for ``seconds`` of wall time (compile excluded);
    returns {"wall": [...], "best": [...], "theta": best parameters, "generations": n}."""
    import jax
    import jax.numpy as jnp
    from evosax.algorithms import CMA_ES
    from jax.flatten_util import ravel_pytree

    flat0, unravel = ravel_pytree(theta0)
    es = CMA_ES(population_size=spec.cma_popsize, solution=flat0)
    params = es.default_params.replace(std_init=spec.cma_std)
    k = jax.random.PRNGKey(key)
    state = es.init(jax.random.fold_in(k, 0), flat0, params)
    fitness = lambda x: float(np.nan_to_num(np.asarray(fn.value(unravel(x), batch)[0]), nan=1e6, posinf=1e6))
    ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    warm = state  # compile ask/tell (they retrace once after the first tell) outside the budget
    for _ in range(2):
        pop, warm = ask(jax.random.fold_in(k, 1), warm, params)
        warm, _ = tell(jax.random.fold_in(k, 1), pop, jnp.zeros(pop.shape[0]), warm, params)
    jax.block_until_ready(warm)
    best, best_x, walls, bests = fitness(flat0), flat0, [0.0], []
    bests.append(best)
    t0, gen = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        gen += 1
        pop, state = ask(jax.random.fold_in(k, 2 * gen), state, params)
        f = jnp.asarray([fitness(x) for x in pop])
        state, _ = tell(jax.random.fold_in(k, 2 * gen + 1), pop, f, state, params)
        i = int(jnp.argmin(f))
        if float(f[i]) < best:
            best, best_x = float(f[i]), pop[i]
        walls.append(time.perf_counter() - t0)
        bests.append(best)
        if log:
            log(f"cma-es generation {gen}: best {best:.6g}")
    return {"wall": walls, "best": bests, "theta": unravel(best_x), "generations": gen}


def tune(spec: TuneSpec | None = None, out=None, *, resume=False, steps=None, progress=True, figures=True,
         log=None) -> dict:
    """Tune the controller gains by gradient descent (optax) on spec.train; evaluate on spec.heldout.

    Writes into ``out``: config.json, checkpoint.npz (every spec.checkpoint_every steps), controller.json
    (the params file for ``--controller``), result.json, history.json and the figures. Returns result.json's
    dict (train/held-out costs before and after, stability margins, CMA-ES baseline, timings).
    """
    import jax

    from jaxdrive import files

    spec = spec or TuneSpec()
    if steps is not None:
        spec = dataclasses.replace(spec, steps=check_int("steps", steps, 0, 100_000))
    out = files.check_output_path("--out", out, kind="dir")
    say = log or (lambda m: print(m, file=sys.stderr))
    cfg_path, ck_path = out / "config.json", out / "checkpoint.npz"
    spec_d = spec_dict_roundtrip(spec)
    if resume:
        if not cfg_path.is_file():
            raise UsageError(f"--resume: {str(cfg_path)!r} not found (nothing to resume)")
        old = files.read_json_object(cfg_path, "--resume")
        if {k: v for k, v in old.items() if k != "steps"} != \
                {k: v for k, v in spec_d.items() if k != "steps"}:
            raise UsageError(f"--resume: {str(cfg_path)!r} holds a different spec than the one given")
    elif ck_path.exists():
        raise UsageError(f"--out: {str(out)!r} already holds a tuning run; pass --resume to continue it")

    fn = compiled(spec)
    theta0 = initial_theta(spec)
    check_start(theta0, spec, fn)
    train, _ = make_batch(spec.train, spec)
    held, held_cases = make_batch(spec.heldout, spec)
    opt = make_optimiser(spec)
    opt_state = opt.init(theta0)
    theta, start, history, wall = theta0, 0, {"step": [], "train": [], "loss": [], "wall": [], "heldout_step": [],
                                              "heldout": [], "backtracks": []}, 0.0
    if resume and ck_path.exists():
        start, theta, opt_state, history, wall = _load_checkpoint(ck_path, theta0, opt_state)
        say(f"resuming at step {start} from {ck_path}")
    files.write_json(cfg_path, spec_d)

    def evaluate(th, b):
        c, info = fn.value(th, b)
        return float(np.mean(np.asarray(info["costs"]))), info

    need = spec.sigma if spec.parametrisation != "lqr" else 0.0
    update, scaled = _step_fns(graph_key(spec), spec.optimiser)
    t_first = None
    bar = _progress(spec.steps, start, progress)
    for step in range(start, spec.steps):
        if step % spec.eval_every == 0:  # held-out cost at theta_k (not timed)
            history["heldout_step"].append(step)
            history["heldout"].append(evaluate(theta, held)[0])
        t0 = time.perf_counter()
        loss, g = fn.value_and_grad(theta, train)
        loss = float(loss)
        if not (math.isfinite(loss) and _finite_tree(g)):
            raise UsageError(f"tune: non-finite loss or gradient at step {step} (loss {loss}); lower the learning "
                             "rate or the barrier weight")
        updates, new_opt, cand, alpha = update(theta, opt_state, g)
        backtracks = 0
        while not (np.all(-np.asarray(alpha) > need) and _finite_tree(cand)):  # keep the margin: halve the step
            backtracks += 1
            if backtracks > 10:
                cand = theta
                say(f"step {step}: update rejected (it would put the spectral abscissa above -sigma)")
                break
            cand = scaled(theta, updates, 0.5**backtracks)
            alpha = fn.alpha(cand)
        jax.block_until_ready(cand)
        dt_step = time.perf_counter() - t0
        if t_first is None:
            t_first = dt_step
        else:
            wall += dt_step
        history["step"].append(step)
        history["loss"].append(loss)
        history["wall"].append(wall)
        history["backtracks"].append(backtracks)
        theta, opt_state = cand, new_opt
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4g}")
        if (step + 1) % spec.checkpoint_every == 0 or step + 1 == spec.steps:
            _save_checkpoint(ck_path, step + 1, theta, opt_state, history, wall)
    bar.close()
    if fn.traces["grad"] > 1:
        raise RuntimeError(f"value_and_grad was traced {fn.traces['grad']} times: recompilation between steps")
    return _finish(spec, out, fn, theta0, theta, train, held, held_cases, history, wall, t_first, figures, say)


def _eig_table(theta, spec, speeds, nominal=None):
    """Closed-loop eigenvalues [n, 4] of A + B G(V) (32) on the host (float64), G interpolated as in the rollout."""
    from jaxdrive import tracking

    vehicle, tyre, _ = nominal or nominal_params()
    g = gain_table(theta, spec, vehicle, tyre)
    sp, G = np.asarray(g.v, float), np.asarray(g.G, float)
    out = []
    for v in speeds:
        A, B, _, _ = tracking.lateral_matrices(v, vehicle, tyre)
        Gv = np.array([np.interp(v, sp, G[:, i]) for i in range(4)]) if sp.size > 1 else G[0]
        out.append(np.linalg.eigvals(A + np.outer(B, Gv)))
    return np.array(out)


def _finish(spec, out, fn, theta0, theta, train, held, held_cases, history, wall, t_first, figures, say):
    from jaxdrive import files

    res_before_tr = fn.value(theta0, train)[1]
    res_after_tr = fn.value(theta, train)[1]
    res_before_ho = fn.value(theta0, held)[1]
    res_after_ho = fn.value(theta, held)[1]
    mean = lambda info: float(np.mean(np.asarray(info["costs"])))
    speeds, margin = stability_margins(theta, spec, fn)
    _, margin0 = stability_margins(theta0, spec, fn)
    ctrl_path = out / "controller.json"
    ctrl_doc = gains_to_json(theta, spec)
    ctrl_doc["stability_margin"] = {"speeds": speeds.tolist(), "margin": margin.tolist()}
    files.write_json(ctrl_path, ctrl_doc)
    cma = None
    if spec.cma and spec.steps > 0:
        cma_path = out / "cma.json"
        if cma_path.is_file():
            try:
                cma = json.loads(cma_path.read_text())
            except (ValueError, UnicodeDecodeError):
                cma = None
        if cma is None:
            budget = spec.baseline_seconds if spec.baseline_seconds is not None else max(wall, 1.0)
            say(f"CMA-ES baseline for {budget:.1f} s")
            r = run_cma(spec, fn, train, theta0, budget, key=spec.train.seed)
            cma = {"wall": r["wall"], "best": r["best"], "generations": r["generations"], "budget_s": budget,
                   "lane_changes": r["generations"] * spec.cma_popsize * spec.train.n,
                   "popsize": spec.cma_popsize, "heldout_cost": mean(fn.value(r["theta"], held)[1])}
            files.write_json(cma_path, cma)
    # gradient wall time to reach the CMA-ES final cost (None: never within the run)
    t_reach = None
    if cma is not None:
        for w, lval in zip(history["wall"], history["loss"]):
            if lval <= cma["best"][-1]:
                t_reach = w
                break
    result = {
        "train_cost_before": mean(res_before_tr), "train_cost_after": mean(res_after_tr),
        "heldout_cost_before": mean(res_before_ho), "heldout_cost_after": mean(res_after_ho),
        "min_stability_margin": float(np.min(margin)), "min_stability_margin_before": float(np.min(margin0)),
        "stability_margin": {"speeds": speeds.tolist(), "margin": margin.tolist()},
        "controller_file": str(ctrl_path), "parametrisation": spec.parametrisation, "steps": spec.steps,
        "train_completed_after": float(np.mean(np.asarray(res_after_tr["completed"]))),
        "heldout_completed_before": float(np.mean(np.asarray(res_before_ho["completed"]))),
        "heldout_completed_after": float(np.mean(np.asarray(res_after_ho["completed"]))),
        "heldout_max_lateral_error_before": float(np.max(np.asarray(res_before_ho["max_lateral_error"]))),
        "heldout_max_lateral_error_after": float(np.max(np.asarray(res_after_ho["max_lateral_error"]))),
        "baseline_default_lqr_train_cost": mean(res_before_tr) if spec.init_G is None and
        spec.parametrisation != "gain" else None,
        "gradient_wall_s": wall, "first_step_s": t_first,
        "cma_final_cost": None if cma is None else cma["best"][-1],
        "cma_wall_s": None if cma is None else cma["wall"][-1],
        "cma_heldout_cost": None if cma is None else cma["heldout_cost"],
        "gradient_time_to_cma_final_s": t_reach,
        "gradient_time_fraction_of_cma": None if (t_reach is None or not cma or not cma["wall"][-1]) else
        t_reach / cma["wall"][-1],
        "grad_traces": fn.traces["grad"],
    }
    files.write_json(out / "history.json", history)
    if figures:
        result["figures"] = make_figures(out, spec, theta0, theta, history, cma, res_before_ho, res_after_ho,
                                         held_cases)
    files.write_json(out / "result.json", result)
    return result


def make_figures(out, spec, theta0, theta, history, cma, before_ho, after_ho, held_cases, n_traces=4):
    """Cost vs step, held-out lateral-error traces, gain schedule, eigenvalues vs speed, cost vs wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxdrive.files import save_figure

    vehicle, tyre, _ = nominal_params()
    files = {}
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(history["step"], history["loss"], label="train (objective + barrier)")
    ax.semilogy(history["heldout_step"], history["heldout"], "o-", label="held-out")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("cost")
    ax.legend()
    files["cost_vs_step"] = str(save_figure(fig, out / "cost_vs_step.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    cfg = loop_config(spec)
    t = np.arange(cfg.n_ctrl) * cfg.period
    e0, e1 = np.asarray(before_ho["lateral_error"]), np.asarray(after_ho["lateral_error"])
    worst = np.argsort(-np.max(np.abs(e0), axis=1))[:n_traces]
    for c, i in enumerate(worst):
        lab = (f"V={held_cases['speed'][i]:.1f}, k={held_cases['kappa_frac'][i]:.2f} mu g/V^2, "
               f"mu={held_cases['mu'][i]:.2f}")
        ax.plot(t, e0[i], f"C{c}--", lw=1)
        ax.plot(t, e1[i], f"C{c}-", lw=1.5, label=lab)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("lateral error e_cg [m]")
    ax.set_title("held-out lane changes: before (dashed) / after tuning")
    ax.legend(fontsize=7)
    files["heldout_traces"] = str(save_figure(fig, out / "heldout_traces.png"))
    plt.close(fig)

    fine = np.linspace(min(check_speeds(spec)), max(check_speeds(spec)), 41)
    g0, g1 = gain_table(theta0, spec, vehicle, tyre), gain_table(theta, spec, vehicle, tyre)
    fig, axs = plt.subplots(1, 5, figsize=(15, 3))
    names = ["G_beta", "G_r", "G_dy", "G_dpsi", "H"]
    for k, ax in enumerate(axs):
        for g, color, ls, lab in ((g0, "k", "--", "start"), (g1, "C0", "-", "tuned")):
            col = np.asarray(g.H if k == 4 else g.G[:, k], float)
            v = np.asarray(g.v, float)
            ax.plot(fine, np.interp(fine, v, col), color=color, ls=ls, label=lab)
            ax.plot(v, col, "o", color=color, ms=3)
        ax.set_title(names[k])
        ax.set_xlabel("V [m/s]")
    axs[0].legend()
    fig.tight_layout()
    files["gain_schedule"] = str(save_figure(fig, out / "gain_schedule.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for th, sty, lab in ((theta0, "k.", "start"), (theta, "C0.", "tuned")):
        ev = _eig_table(th, spec, fine)
        for j in range(ev.shape[1]):
            ax.plot(fine, ev[:, j].real, sty, ms=3, label=lab if j == 0 else None)
    ax.axhline(-spec.sigma, color="C3", lw=1, label=f"-sigma = {-spec.sigma:g}")
    ax.set_xlabel("V [m/s]")
    ax.set_ylabel("Re eig(A + B G(V))  [1/s]")
    ax.legend()
    files["eigenvalues"] = str(save_figure(fig, out / "eigenvalues.png"))
    plt.close(fig)

    if cma is not None:
        fig, ax = plt.subplots(figsize=(6, 4))
        best = np.minimum.accumulate(np.asarray(history["loss"]))
        ax.semilogy(history["wall"], best, label="gradient (optax)")
        ax.semilogy(cma["wall"], cma["best"], label=f"CMA-ES (evosax, pop {cma['popsize']})")
        ax.set_xlabel("wall time [s] (compile excluded)")
        ax.set_ylabel("best train cost")
        ax.legend()
        files["cost_vs_wall"] = str(save_figure(fig, out / "cost_vs_wall.png"))
        plt.close(fig)
    return files


def demo(out_dir: Path, quick: bool) -> dict:
    """A short tune with figures for ``jaxdrive demo`` (quick: 8 runs x 4 s, 6 steps, 5 s of CMA-ES)."""
    d = {"steps": 6, "checkpoint_every": 3, "eval_every": 2, "duration": 4.0, "train": {"n": 8},
         "heldout": {"n": 8}, "baseline_seconds": 5.0} if quick else {"steps": 40}
    return tune(spec_from_dict(d), out_dir, progress=False)
