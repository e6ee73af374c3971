"""The sweep spec: its axes, validation before any work (``load_spec``), and the learners it enumerates.

A spec sets base values of one learner (style, weights, tv_probs, the hyper-parameters of ``mdp.HYPER_RANGES``,
seed, n_lanes, envs, bootstrap; docs/model.md §1) and ``axes`` {name: values}; its learners are the Cartesian
product of the axes in the order given, last axis fastest. Every value is checked with the validation of
`jaxdrive train` (``mdp.check_*``) when the spec is loaded, so a bad spec fails before anything is trained.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np

from jaxdrive import files, mdp
from jaxdrive.errors import ParameterError, UsageError, check_int, check_keys, check_range
from jaxdrive.kernels import traffic as T

HYPER = tuple(mdp.HYPER_RANGES)  # epsilon, alpha, gamma, episode_len, init_density, kappa_period
INT_AXES = ("episode_len", "kappa_period", "seed", "n_lanes", "envs")
STATIC_AXES = ("n_lanes", "envs", "bootstrap")  # shapes / code paths: one compile per combination
ACTIONS = T.ACTION_NAMES
PREDICATES = T.PREDICATES  # the 14 behaviour predicates of Section VI-C (O1..O7, T1..T7)
AXIS_NAMES = ("weights", "mix", "tv_probs", *HYPER, "bootstrap", "seed", "n_lanes", "envs",
              *(f"weights.{f}" for f in mdp.FEATURES), *(f"tv_probs.{a}" for a in ACTIONS))
TOP_KEYS = {"style", "steps", "envs", "n_lanes", "bootstrap", "weights", "tv_probs", "seed", "chunk",
            "curve_every", "eval_episodes", "eval_seed", "max_learners", "closed_loop", "axes", *HYPER}
CLOSED_LOOP_KEYS = {"scenes", "duration", "seed"}
NUMERIC_FORMS = ("grid", "log_grid", "uniform", "log_uniform", "range")
MAX_LEARNERS = 1_000_000  # hard cap (a stated maximum of the spec may be lower)
MAX_AXIS_VALUES = 100_000


@dataclasses.dataclass
class Axis:
    name: str
    values: list  # resolved values (numbers, strings, 9-/5-vectors or mix coefficient lists)
    styles: tuple = ()  # for "mix": the named styles mixed


@dataclasses.dataclass
class Spec:
    base: dict  # resolved base learner config (weights, tv_probs, hyper, seed, n_lanes, envs, bootstrap)
    style: str
    steps: int
    axes: list  # [Axis]
    chunk: int | None
    curve_every: int
    eval_episodes: int
    eval_seed: int
    max_learners: int
    closed_loop: dict | None
    raw: dict  # the spec as given (JSON-able), stored in DIR/spec.json

    @property
    def sizes(self) -> tuple:
        return tuple(len(a.values) for a in self.axes)

    @property
    def n_learners(self) -> int:
        return math.prod(self.sizes)

    @property
    def segments(self) -> tuple:
        """(curve_every, full segments, remaining steps): training runs in these segments, one learning-curve
        point after each."""
        return (self.curve_every, self.steps // self.curve_every, self.steps % self.curve_every)

    @property
    def curve_steps(self) -> np.ndarray:
        """Training steps done at each learning-curve point (the last one is ``steps``)."""
        k, n_full, rem = self.segments
        return np.asarray([k * (i + 1) for i in range(n_full)] + ([self.steps] if rem else []), np.int64)


# ------------------------------------------------------------------------------------------ axis values

def _axis_numbers(name, form) -> list:
    """Expand a numeric axis form: list | {grid|log_grid|uniform|log_uniform: [lo, hi], num, seed} | {range}."""
    if isinstance(form, list):
        vals = form
    elif isinstance(form, dict):
        check_keys(f"axes.{name}", form, {*NUMERIC_FORMS, "num", "seed"})
        kinds = [k for k in NUMERIC_FORMS if k in form]
        if len(kinds) != 1:
            raise UsageError(f"axes.{name}: give a list or one of grid/log_grid/uniform/log_uniform (with num) "
                             f"or range [start, stop) (got keys {sorted(form)})")
        kind = kinds[0]
        bounds = form[kind]
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(mdp.is_number(b) for b in bounds)):
            raise ParameterError(f"axes.{name}.{kind}", "two numbers [lo, hi]", bounds)
        lo, hi = (check_range(f"axes.{name}.{kind}", b) for b in bounds)
        if kind == "range":
            lo, hi = check_int(f"axes.{name}.range", lo, 0, 2**31), check_int(f"axes.{name}.range", hi, 0, 2**31)
            if hi - lo > MAX_AXIS_VALUES:
                raise ParameterError(f"axes.{name}.range", f"at most {MAX_AXIS_VALUES} values", bounds)
            vals = list(range(lo, hi))
        else:
            num = check_int(f"axes.{name}.num", form.get("num"), 1, MAX_AXIS_VALUES)
            if lo > hi:
                raise ParameterError(f"axes.{name}.{kind}", "lo ≤ hi", bounds)
            if kind.startswith("log") and lo <= 0:
                raise ParameterError(f"axes.{name}.{kind}", "positive bounds (log scale)", bounds)
            if kind == "grid":
                vals = np.linspace(lo, hi, num).tolist()
            elif kind == "log_grid":
                vals = np.geomspace(lo, hi, num).tolist()
            else:
                rng = np.random.default_rng(check_int(f"axes.{name}.seed", form.get("seed", 0), 0, 2**63 - 1))
                u = rng.random(num)
                vals = (lo + (hi - lo) * u if kind == "uniform" else np.exp(np.log(lo) + np.log(hi / lo) * u)).tolist()
            if name in INT_AXES:
                vals = sorted(set(int(round(v)) for v in vals)) if kind.endswith("grid") else \
                    [int(round(v)) for v in vals]
    else:
        raise UsageError(f"axes.{name}: give a list of values or an object such as {{\"grid\": [lo, hi], \"num\": n}}")
    if not vals:
        raise ParameterError(f"axes.{name}", "a non-empty list of values", vals)
    if len(vals) > MAX_AXIS_VALUES:
        raise ParameterError(f"axes.{name}", f"at most {MAX_AXIS_VALUES} values", len(vals))
    return vals


def _mix_axis(form) -> Axis:
    """{"styles": [a, b, ...], "values": [λ | [c_a, c_b, ...], ...]} or {"styles": [a, b], "grid": [0, 1], "num": n}."""
    if not isinstance(form, dict) or "styles" not in form:
        raise UsageError('axes.mix: give {"styles": ["overtaking", "tailgating"], "values": [0, 0.5, 1]} '
                         '(λ = share of the second style) or coefficient lists, or grid/num instead of values')
    styles = form["styles"]
    if not (isinstance(styles, list) and len(styles) >= 2 and all(s in mdp.STYLES for s in styles)):
        raise ParameterError("axes.mix.styles", f"a list of at least two of {sorted(mdp.STYLES)}", styles)
    rest = {k: v for k, v in form.items() if k != "styles"}
    raw = rest.get("values") if "values" in rest else _axis_numbers("mix", rest)
    if not isinstance(raw, list) or not raw:
        raise ParameterError("axes.mix.values", "a non-empty list", raw)
    out = []
    for v in raw:
        if mdp.is_number(v) and len(styles) == 2:
            c = [1.0 - float(v), float(v)]
        elif isinstance(v, list) and len(v) == len(styles) and all(mdp.is_number(x) for x in v):
            c = [float(x) for x in v]
        else:
            raise ParameterError("axes.mix.values", f"numbers λ in [0, 1] (two styles) or lists of {len(styles)} "
                                 "coefficients", v)
        if any(not math.isfinite(x) or x < 0 for x in c) or abs(sum(c) - 1.0) > 1e-9:
            raise ParameterError("axes.mix.values", "convex coefficients (≥ 0, summing to 1)", v)
        out.append(c)
    return Axis("mix", out, tuple(styles))


def _weights_list(style, v, name):
    """A weight vector of the spec: 9 numbers, or {feature: value} overriding the style's Table III weights."""
    if isinstance(v, dict):
        return mdp.override_weights(style, v, name)
    if not isinstance(v, list):
        raise ParameterError(name, f"{len(mdp.FEATURES)} numbers in order {list(mdp.FEATURES)}", v)
    return list(v)


def apply_axis(cfg: dict, name: str, v, styles) -> dict:
    """Learner config ``cfg`` with axis ``name`` set to ``v`` (``styles``: the styles of a mix axis)."""
    if name == "weights":
        cfg["weights"] = list(v)
    elif name == "mix":
        w = sum(c * np.asarray(mdp.STYLES[s], np.float64) for c, s in zip(v, styles))
        cfg["weights"] = w.tolist()
    elif name.startswith("weights."):
        w = list(cfg["weights"])
        w[mdp.FEATURES.index(name.split(".", 1)[1])] = v
        cfg["weights"] = w
    elif name.startswith("tv_probs."):
        p = list(cfg["tv_probs"])
        p[ACTIONS.index(name.split(".", 1)[1])] = v
        cfg["tv_probs"] = p
    else:
        cfg[name] = list(v) if name == "tv_probs" else v
    return cfg


def _check_config(cfg: dict, prefix: str) -> dict:
    """The validation of `jaxdrive train` (mdp.check_*) on one learner config; parameter names get ``prefix``."""
    try:
        cfg["weights"] = mdp.check_weights(cfg["weights"]).tolist()
        h = mdp.check_hyper(**{k: cfg[k] for k in HYPER}, tv_probs=cfg["tv_probs"])
        cfg.update(h)
        cfg["tv_probs"] = list(h["tv_probs"])
        cfg["seed"] = check_int("seed", cfg["seed"], 0, mdp.MAX_SEED)
        cfg["n_lanes"] = mdp.check_n_lanes(cfg["n_lanes"])
        cfg["envs"] = check_int("envs", cfg["envs"], 1, mdp.MAX_ENVS)
        mdp.check_bootstrap(cfg["bootstrap"])
    except ParameterError as e:
        raise ParameterError(f"{prefix}: {e.name}" if prefix else e.name, e.requirement, e.value) from None
    return cfg


def _check_value(name, v, base):
    """Validate one axis value by applying it to the base config (raises naming axes.<name>)."""
    _check_config(apply_axis(dict(base), name, v, ()), prefix=f"axes.{name}")
    return v


def _axis(name, form, style, base) -> Axis:
    """One validated axis of the spec."""
    if name not in AXIS_NAMES:
        raise UsageError(f"sweep spec: unknown axis {name!r}; valid axes: {', '.join(AXIS_NAMES)}")
    if name == "mix":
        ax = _mix_axis(form)
        for v in ax.values:
            _check_config(apply_axis(dict(base), "mix", v, ax.styles), prefix="axes.mix")
        return ax
    if name in ("weights", "tv_probs", "bootstrap"):
        if not isinstance(form, list) or not form:
            raise ParameterError(f"axes.{name}", "a non-empty list of values", form)
        if name == "weights":  # {feature: value} entries override the style's weights
            form = [_weights_list(style, v, f"axes.weights[{i}]") for i, v in enumerate(form)]
        return Axis(name, [_check_value(name, v, base) for v in form])
    return Axis(name, [_check_value(name, v, base) for v in _axis_numbers(name, form)])


def _closed_loop(cl) -> dict | None:
    if cl is None:
        return None
    if not isinstance(cl, dict):
        raise UsageError('sweep spec: closed_loop must be {"scenes": M, "duration": seconds, "seed": s}')
    check_keys("sweep spec: closed_loop", cl, CLOSED_LOOP_KEYS)
    return {"scenes": check_int("closed_loop.scenes", cl.get("scenes", 8), 1, 4096),
            "duration": check_range("closed_loop.duration", cl.get("duration", 20.0), 1.0, 600.0),
            "seed": check_int("closed_loop.seed", cl.get("seed", 0), 0, mdp.MAX_SEED)}


# ------------------------------------------------------------------------------------------------ spec

def load_spec(path) -> Spec:
    """Parse and validate a sweep spec (path to .json/.toml, or the spec as a dict) before any work starts."""
    raw = files.read_spec_object(path, "SPEC", "sweep spec") if isinstance(path, str | Path) else path
    check_keys("sweep spec", raw, TOP_KEYS)
    style = raw.get("style", "overtaking")
    if style not in mdp.STYLES:
        raise ParameterError("style", f"one of {sorted(mdp.STYLES)}", style)
    base = {"weights": _weights_list(style, raw.get("weights", list(mdp.STYLES[style])), "weights"),
            "tv_probs": raw.get("tv_probs", list(mdp.TV_PROBS)),
            "seed": raw.get("seed", 0), "n_lanes": raw.get("n_lanes", 5), "envs": raw.get("envs", 1024),
            "bootstrap": raw.get("bootstrap", "expected"), **{k: raw.get(k, mdp.DEFAULT_HYPER[k]) for k in HYPER}}
    base = _check_config(base, prefix="")
    steps = check_int("steps", raw.get("steps", 1500), 1, mdp.MAX_STEPS)
    axes_raw = raw.get("axes", {})
    if not isinstance(axes_raw, dict):
        raise UsageError("sweep spec: 'axes' must be an object {axis name: values}")
    axes = [_axis(name, form, style, base) for name, form in axes_raw.items()]
    if len({a.name for a in axes} & {"weights", "mix"}) > 1:
        raise UsageError("sweep spec: axes 'weights' and 'mix' both set the whole weight vector; give one")
    max_learners = check_int("max_learners", raw.get("max_learners", 100_000), 1, MAX_LEARNERS)
    n = math.prod(len(a.values) for a in axes)
    if n > max_learners:
        raise ParameterError("axes", f"at most max_learners = {max_learners} learners (the product of the axis "
                             "sizes)", n)
    envs_all = [base["envs"]] + [v for a in axes if a.name == "envs" for v in a.values]
    for e in envs_all:
        mdp.check_run_size(steps, e)
    chunk = raw.get("chunk")
    chunk = None if chunk is None else check_int("chunk", chunk, 1, 4096)
    curve_every = check_int("curve_every", raw.get("curve_every", max(1, steps // 10)), 1, steps)
    return Spec(base=base, style=style, steps=steps, axes=axes, chunk=chunk, curve_every=curve_every,
                eval_episodes=check_int("eval_episodes", raw.get("eval_episodes", 32), 1, 4096),
                eval_seed=check_int("eval_seed", raw.get("eval_seed", 12345), 0, mdp.MAX_SEED),
                max_learners=max_learners, closed_loop=_closed_loop(raw.get("closed_loop")), raw=raw)


# -------------------------------------------------------------------------------------------- learners

def learner_configs(spec: Spec, index) -> dict:
    """Configs of learners ``index`` (rows of the product table) as arrays: weights (L, 9), tv_probs (L, 5) …"""
    index = np.asarray(index, np.int64)
    sizes = spec.sizes
    digits = np.unravel_index(index, sizes) if sizes else ()
    cols = {k: [] for k in ("weights", "tv_probs", *HYPER, "seed", "n_lanes", "envs", "bootstrap")}
    for j in range(len(index)):
        cfg = dict(spec.base)
        for ax, d in zip(spec.axes, digits):
            cfg = apply_axis(cfg, ax.name, ax.values[int(d[j])], ax.styles)
        for k in cols:
            cols[k].append(cfg[k])
    out = {k: np.asarray(v) for k, v in cols.items()}
    out["weights"] = out["weights"].astype(np.float64)
    out["tv_probs"] = out["tv_probs"].astype(np.float64)
    return out


def groups(spec: Spec) -> list:
    """[(static key (n_lanes, envs, bootstrap), learner indices)] in first-appearance order (one compile each)."""
    sizes = spec.sizes
    static = [i for i, a in enumerate(spec.axes) if a.name in STATIC_AXES]
    if not static:
        b = spec.base
        return [((b["n_lanes"], b["envs"], b["bootstrap"]), np.arange(spec.n_learners))]
    digits = np.stack(np.unravel_index(np.arange(spec.n_learners), sizes), 1)[:, static]
    out = []
    for combo in itertools.product(*(range(sizes[i]) for i in static)):
        idx = np.flatnonzero(np.all(digits == np.asarray(combo), axis=1))
        cfg = dict(spec.base)
        for i, d in zip(static, combo):
            cfg = apply_axis(cfg, spec.axes[i].name, spec.axes[i].values[d], ())
        out.append(((cfg["n_lanes"], cfg["envs"], cfg["bootstrap"]), idx))
    return out


def eval_steps(spec: Spec) -> int:
    """Static length of the evaluation episodes: the longest episode_len in the sweep."""
    lens = [spec.base["episode_len"]] + [v for a in spec.axes if a.name == "episode_len" for v in a.values]
    return int(max(lens))
