"""The tuning spec (``TuneSpec``; JSON/TOML via ``load_spec``): the training and held-out distributions of lane
changes, the objective weights, the parametrisation of the ORT gains (32), the optimiser (an optax chain by name)
and the budget. Every value is validated here, before anything is traced."""

from __future__ import annotations

import dataclasses

import numpy as np
import optax

from jaxdrive import files, tracking
from jaxdrive.errors import ParameterError, UsageError, check_int, check_keys, check_range
from jaxdrive.params import ROAD_MU_RANGE

PARAMETRISATIONS = ("lqr", "gain", "schedule")
SCALE_RANGE = (0.5, 2.0)  # mass / tyre-stiffness multipliers the spec accepts


@dataclasses.dataclass(frozen=True)
class Distribution:
    """Uniform ranges [lo, hi] of one distribution of lane changes (sample i from fold_in(key(seed), i))."""

    speed: tuple = (8.0, 14.0)  # held speed V [m/s]
    kappa_frac: tuple = (0.2, 0.8)  # path curvature bound as a fraction of mu g / V^2 (mu of the run)
    width: tuple = (3.5, 4.0)  # lane width W [m]
    lateral_error: tuple = (-0.05, 0.05)  # initial lateral offset from the path [m]
    heading_error: tuple = (-0.01, 0.01)  # initial heading error [rad]
    mu: tuple = (0.6, 0.8)  # peak road friction mu* (params.road_tyre), docs/model.md §3
    mass_scale: tuple = (0.9, 1.1)  # mass and yaw inertia multiplier
    stiffness_scale: tuple = (0.9, 1.1)  # tyre stiffness factor B multiplier
    side: tuple = (1.0, 1.0)  # +1 left change; (-1, 1) draws both sides
    n: int = 64
    seed: int = 0


HELDOUT_DEFAULT = Distribution(speed=(7.0, 15.0), kappa_frac=(0.3, 0.85), lateral_error=(-0.08, 0.08),
                               heading_error=(-0.015, 0.015), mu=(0.55, 0.85), n=64, seed=1)
RANGES = {"speed": tracking.SPEED_RANGE, "kappa_frac": (0.0, 1.5), "width": tracking.WIDTH_RANGE,
          "lateral_error": (-1.0, 1.0), "heading_error": (-0.3, 0.3), "mu": ROAD_MU_RANGE, "mass_scale": SCALE_RANGE,
          "stiffness_scale": SCALE_RANGE, "side": (-1.0, 1.0)}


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


# the default of the "lqr" parametrisation: larger first steps and less momentum than the gain-table default
# (5 weights, G invariant to scaling Q and R together); chosen by measurement against CMA-ES (docs/performance.md)
LQR_OPTIMISER = (("clip_by_global_norm", (("max_norm", 1.0),)), ("adam", (("b1", 0.5), ("learning_rate", (
    "schedule", "cosine_decay_schedule", (("alpha", 0.05), ("decay_steps", 40), ("init_value", 0.7)))),)))


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A tuning run: distributions, objective, parametrisation of G(V) (32), optimiser and budget (hashable:
    specs that differ only in budget or data share one compiled graph, problem.graph_key)."""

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
    # spec_from_dict gives "lqr" LQR_OPTIMISER when the spec names no optimiser
    steps: int = 40
    checkpoint_every: int = 10
    eval_every: int = 5
    duration: float = 8.5  # simulated time per lane change [s]
    dt: float = 5e-3  # RK4 step [s]
    mode: str = "rolling"
    beyond_peak: str = "literal"  # the tyre past its peak slip (docs/model.md §3); the simulator uses "saturate"
    segment: int = 50  # controller steps per segment (jax.checkpoint with problem.loop_config(remat=True))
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


def _distribution(name, d, base):
    d = d or {}
    check_keys(f"spec.{name}", d, [f.name for f in dataclasses.fields(Distribution)])
    kw = {}
    for k, v in d.items():
        if k == "n":
            kw[k] = check_int(f"{name}.n", v, 1, 4096)
        elif k == "seed":
            kw[k] = check_int(f"{name}.seed", v, 0, 2**31 - 1)
        else:
            kw[k] = _pair(f"{name}.{k}", v, *RANGES[k])
    out = dataclasses.replace(base, **kw)
    if out.kappa_frac[0] <= 0:
        raise ParameterError(f"{name}.kappa_frac", "> 0 (a lane change needs curvature)", list(out.kappa_frac))
    if out.side[0] not in (-1.0, 1.0) or out.side[1] not in (-1.0, 1.0):
        raise ParameterError(f"{name}.side", "+1, -1 or [-1, 1]", list(out.side))
    return out


# --------------------------------------------------------------------------------------------- optimiser


def _optimiser_arg(i, k, val):
    """A setting of an optax function: a number, bool, string, or {"schedule": <optax schedule>, ...settings}."""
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
    if isinstance(v, tuple) and len(v) == 3 and v[0] == "schedule":
        return getattr(optax, v[1])(**{a: _build_arg(b) for a, b in v[2]})
    return v


def optimiser_spec(v) -> tuple:
    """The spec's ``optimiser`` list ([{name: <optax function>, ...settings}]) as a hashable tuple, each
    entry checked to build an optax GradientTransformation."""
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


def make_optimiser(spec: TuneSpec):
    """The optax chain of spec.optimiser."""
    return optax.chain(*(getattr(optax, n)(**{k: _build_arg(a) for k, a in kw}) for n, kw in spec.optimiser))


# ------------------------------------------------------------------------------------------------- parsing


def _init_G(v):
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise ParameterError("init_G", "4 numbers or a [K, 4] table", v) from None
    if a.shape[-1:] != (4,) or a.ndim > 2 or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1e3):
        raise ParameterError("init_G", "4 finite numbers (|G| <= 1e3) or a [K, 4] table", v)
    return tuple(map(tuple, a)) if a.ndim == 2 else tuple(a)


def _grid(v):
    if not isinstance(v, list) or not v:
        raise ParameterError("grid", "a non-empty increasing list of speeds in [1, 40] m/s", v)
    g = tuple(check_range("grid", x, *tracking.SPEED_RANGE) for x in v)
    if any(b <= a for a, b in zip(g, g[1:])):
        raise ParameterError("grid", "strictly increasing speeds", list(g))
    return g


def _choice(k, v, allowed, requirement):
    if v not in allowed:
        raise ParameterError(k, requirement, v)
    return v


def _flag(k, v):
    if not isinstance(v, bool):
        raise ParameterError(k, "true or false", v)
    return v


# top-level scalar settings: key -> validator of the value
_SCALARS = {
    "parametrisation": lambda k, v: _choice(k, v, PARAMETRISATIONS, f"one of {PARAMETRISATIONS}"),
    "mode": lambda k, v: _choice(k, v, ("rolling", "full"), "'rolling' or 'full'"),
    "beyond_peak": lambda k, v: _choice(k, v, ("literal", "saturate"), "'literal' or 'saturate'"),
    "grid": lambda k, v: _grid(v),
    "sigma": lambda k, v: check_range(k, v, 0.0, 20.0),
    "barrier_weight": lambda k, v: check_range(k, v, 0.0, 1e3),
    "tune_speed_gain": _flag,
    "cma": _flag,
    "init_G": lambda k, v: _init_G(v),
    "optimiser": lambda k, v: optimiser_spec(v),
    "steps": lambda k, v: check_int(k, v, 0, 100_000),
    "checkpoint_every": lambda k, v: check_int(k, v, 1, 100_000),
    "eval_every": lambda k, v: check_int(k, v, 1, 100_000),
    "duration": lambda k, v: check_range(k, v, 1.0, 60.0),
    "dt": lambda k, v: check_range(k, v, 1e-4, 0.01),
    "segment": lambda k, v: check_int(k, v, 1, 10_000),
    "table_points": lambda k, v: check_int(k, v, 101, 20_001),
    "cma_popsize": lambda k, v: check_int(k, v, 4, 256),
    "cma_std": lambda k, v: check_range(k, v, 0.0, 10.0, lo_open=True),
    "baseline_seconds": lambda k, v: None if v is None else check_range(k, v, 0.0, 86400.0),
}


def spec_from_dict(d: dict) -> TuneSpec:
    """Validated TuneSpec from a plain dict (unknown keys and out-of-range values are errors)."""
    base = TuneSpec()
    check_keys("spec", d, [f.name for f in dataclasses.fields(TuneSpec)])
    kw = {}
    for k, v in d.items():
        if k in ("train", "heldout"):
            kw[k] = _distribution(k, v, getattr(base, k))
        elif k == "objective":
            check_keys("spec.objective", v, [f.name for f in dataclasses.fields(Objective)])
            kw[k] = Objective(**{n: check_range(f"objective.{n}", x, 0.0, 1e6) for n, x in v.items()})
        else:
            kw[k] = _SCALARS[k](k, v)
    if kw.get("parametrisation") == "lqr" and "optimiser" not in kw:
        kw["optimiser"] = LQR_OPTIMISER
    spec = dataclasses.replace(base, **kw)
    if spec.init_G is not None:
        a = np.asarray(spec.init_G)
        if spec.parametrisation == "lqr":
            raise UsageError("spec: init_G is for the 'gain' and 'schedule' parametrisations (lqr starts from Q, R)")
        if spec.parametrisation == "schedule" and a.ndim == 2 and a.shape[0] != len(spec.grid):
            raise ParameterError("init_G", f"a [{len(spec.grid)}, 4] table (one row per grid speed)", a.tolist())
        if spec.parametrisation == "gain" and a.ndim != 1:
            raise ParameterError("init_G", "4 numbers for the 'gain' parametrisation", a.tolist())
    cap = tracking.max_stable_dt(min(spec.train.speed[0], spec.heldout.speed[0]), mode=spec.mode)
    if spec.dt > cap:
        raise ParameterError("dt", f"<= {cap:.3g} s for mode {spec.mode!r} (RK4 stability)", spec.dt)
    return spec


def load_spec(path) -> TuneSpec:
    """TuneSpec from a .json or .toml file (clear UsageError for a missing or malformed file)."""
    return spec_from_dict(files.read_spec_object(path, "SPEC", "spec file"))


def spec_json(spec: TuneSpec) -> dict:
    """The spec as plain JSON values (config.json of a run; what --resume compares)."""
    return files.to_jsonable(spec.to_dict())


def resume_changes(stored: dict, spec: TuneSpec) -> list[str]:
    """"name: stored X, given Y" for each field (steps aside) where a run's stored config.json differs from
    ``spec``. A key the stored spec lacks (one TuneSpec gained later) reads as its default value."""
    def fill(a, default):
        if isinstance(a, dict) and isinstance(default, dict):
            return {**default, **{k: fill(v, default.get(k)) for k, v in a.items()}}
        return a

    old = fill(stored, spec_json(TuneSpec()))
    new = spec_json(spec)
    return files.changed_fields({k: v for k, v in old.items() if k != "steps"},
                                {k: v for k, v in new.items() if k != "steps"})
