"""Scenario distributions (docs/model.md §10): per-scene traffic parameters sampled from a small spec (JSON or TOML).

A spec names each scenario parameter (see ``SCHEMA``: units, valid range) as fixed, uniform, log-uniform,
categorical or beta (on the parameter's [low, high], optionally in log space)::

    {"name": "cut-in", "road": "dense",
     "parameters": {"n_tvs": {"dist": "uniform", "low": 4, "high": 15},
                    "event": {"dist": "categorical", "values": ["none", "cut_in"], "probs": [0.5, 0.5]},
                    "cutin_gap": {"dist": "loguniform", "low": 3, "high": 40}, "mu": "wet"}}

Sampling is counter-based: scene i's parameters are a pure function of (seed, stream, i), so chunking,
resume and the number of processes never change them. ``log_prob`` gives the log-density used by
importance weights. ``SIM_SUPPORT`` is the table of what the simulator honours today; ``check_supported``
refuses anything else with an error naming the parameter (flip an entry when the simulator gains it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxdrive.errors import ParameterError, UsageError
from jaxdrive.files import read_spec_object
from jaxdrive.params import ROAD_FRICTION, ROAD_MU_RANGE
from jaxdrive.sim.events import EVENTS

MU_PRESETS = ROAD_FRICTION  # one table of road-friction presets (jaxdrive.params)
ROADS = ("dense", "sparse", "dense-curvy")  # jaxdrive.scenarios with random traffic
N_LANES = 5  # every road in ROADS
SPAN_KM = 0.28  # length of the random_scene placement window (sim.random_scene span = (-120, 160) m)


@dataclass(frozen=True)
class Param:
    name: str
    kind: str  # "real" | "int" | "category"
    unit: str
    lo: float | None = None
    hi: float | None = None
    values: tuple = ()  # categories
    description: str = ""


# The scenario parameters (order fixes each parameter's counter stream: append new ones at the end).
SCHEMA: dict[str, Param] = {p.name: p for p in (
    Param("density", "real", "veh/km/lane", 1.0, 150.0, description="initial traffic density"),
    Param("n_tvs", "int", "vehicles", 0, 63, description="number of target vehicles in the scene"),
    Param("mu", "real", "-", *ROAD_MU_RANGE,
          description="road friction coefficient (presets dry 0.9, wet 0.6, snow 0.2, ice 0.1)"),
    Param("curvature", "real", "1/m", -0.01, 0.01, description="road curvature (+ left)"),
    Param("tv_frac_idm", "real", "-", 0.0, 1.0, description="fraction of TVs driven by IDM/MOBIL"),
    Param("tv_frac_aggressive", "real", "-", 0.0, 1.0, description="fraction of aggressive TVs (short headway, "
          "low politeness); the rest use the paper's cell policy"),
    Param("idm_v0", "real", "m/s", 5.0, 45.0, description="IDM desired speed"),
    Param("idm_T", "real", "s", 0.2, 3.0, description="IDM time headway"),
    Param("idm_s0", "real", "m", 0.5, 10.0, description="IDM minimum gap"),
    Param("idm_a", "real", "m/s^2", 0.3, 4.0, description="IDM maximum acceleration"),
    Param("idm_b", "real", "m/s^2", 0.5, 6.0, description="IDM comfortable deceleration"),
    Param("mobil_politeness", "real", "-", 0.0, 1.0, description="MOBIL politeness factor"),
    Param("mobil_b_safe", "real", "m/s^2", 1.0, 9.0, description="MOBIL safe deceleration bound"),
    Param("mobil_threshold", "real", "m/s^2", 0.0, 2.0, description="MOBIL lane-change threshold"),
    Param("event", "category", "-", values=EVENTS, description="adversarial event of the scene"),
    Param("cutin_gap", "real", "m", 1.0, 80.0, description="cut-in: gap ahead of the HV bumper"),
    Param("cutin_rel_speed", "real", "m/s", -20.0, 10.0, description="cut-in: TV speed minus HV speed"),
    Param("brake_decel", "real", "mu*g", 0.05, 1.0, description="hard brake: leader deceleration as a fraction "
          "of mu*g (so never above the friction limit)"),
    Param("jam_speed", "real", "m/s", 0.0, 25.0, description="jam tail: speed of the slow/stopped vehicles"),
    Param("jam_distance", "real", "m", 20.0, 500.0, description="jam tail: distance ahead of the HV"),
    Param("event_time", "real", "s", 0.0, 3600.0, description="time of the event after the start"),
)}

# What the simulator honours per scene today: True, or the single value it implements (a parameter fixed
# at that value is accepted, anything else refused). Flip entries as the simulator gains them.
SIM_SUPPORT: dict[str, object] = {k: True for k in SCHEMA}  # jaxdrive.sim.events
SIM_SUPPORT["curvature"] = False  # the road's curvature profile is fixed per run (jaxdrive.scenarios)

DISTS = ("fixed", "uniform", "loguniform", "categorical", "beta")
_TOP_KEYS = {"name", "description", "road", "n_vehicles", "parameters"}


# ------------------------------------------------------------------------------------ counter-based uniforms

_M1, _M2, _GOLD = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15)


def _mix(x):
    """splitmix64 finaliser (uint64 arrays, wrapping arithmetic)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def uniforms(seed: int, stream: int, index, column: int) -> np.ndarray:
    """U(0,1) (open) as a pure function of (seed, stream, scene index, column), vectorised over index."""
    idx = np.asarray(index, np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        h = _mix(np.full(idx.shape, np.uint64(seed) * _GOLD + np.uint64(stream + 1) * _M2, np.uint64))
        h = _mix(h ^ (idx * _GOLD + np.uint64(column + 1)))
        h = _mix(h + np.uint64(column + 1) * _M1)
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53


def scene_seed(seed: int, stream: int, index) -> np.ndarray:
    """The listed, unique id of scene ``index`` of a campaign stream: seed * 2^32 + stream * 2^28 + index."""
    return np.int64(seed) * (1 << 32) + np.int64(stream) * (1 << 28) + np.asarray(index, np.int64)


def split_scene_seed(s: int) -> tuple[int, int, int]:
    """Inverse of scene_seed: (seed, stream, index)."""
    s = int(s)
    return s >> 32, (s >> 28) & 0xF, s & ((1 << 28) - 1)


# ------------------------------------------------------------------------------------------- marginals

@dataclass(frozen=True)
class Marginal:
    """One parameter's distribution. Continuous: uniform/loguniform/beta on [low, high] (beta: z = (x - low) /
    (high - low), or in log space with log=True); categorical: values with probs; fixed: value."""

    dist: str
    value: object = None
    low: float = 0.0
    high: float = 1.0
    values: tuple = ()
    probs: tuple = ()
    a: float = 1.0
    b: float = 1.0
    log: bool = False

    @property
    def sampled(self) -> bool:
        return self.dist != "fixed" and not (self.dist == "categorical" and len(self.values) == 1)

    def to_json(self) -> dict:
        if self.dist == "fixed":
            return {"dist": "fixed", "value": self.value}
        if self.dist == "categorical":
            return {"dist": "categorical", "values": list(self.values), "probs": list(self.probs)}
        d = {"dist": self.dist, "low": self.low, "high": self.high}
        if self.dist == "beta":
            d.update(a=self.a, b=self.b, log=self.log)
        return d

    def unit(self, x):
        x = np.asarray(x, np.float64)
        if self.log or self.dist == "loguniform":
            return (np.log(x) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        return (x - self.low) / (self.high - self.low)

    def from_unit(self, z):
        if self.log or self.dist == "loguniform":
            return np.exp(math.log(self.low) + z * (math.log(self.high) - math.log(self.low)))
        return self.low + z * (self.high - self.low)

    def _dzdx_log(self, x):
        """log |dz/dx| (Jacobian of the unit map)."""
        x = np.asarray(x, np.float64)
        if self.log or self.dist == "loguniform":
            return -np.log(x) - math.log(math.log(self.high) - math.log(self.low))
        return np.full(x.shape, -math.log(self.high - self.low))

    def ppf(self, u):
        """Inverse CDF at u in (0, 1): values (categoricals: the category values)."""
        if self.dist == "fixed":
            return np.full(np.shape(u), self.value, dtype=object if isinstance(self.value, str) else np.float64)
        if self.dist == "categorical":
            return np.asarray(self.values, dtype=object)[self.code_ppf(u)]
        if self.dist != "beta":
            return self.from_unit(np.clip(u, 0.0, 1.0))
        from scipy import stats  # slow to import (~2 s): only when a Beta marginal is sampled

        z = stats.beta.ppf(u, self.a, self.b)
        return self.from_unit(np.clip(z, 0.0, 1.0))

    def code_ppf(self, u):
        c = np.cumsum(self.probs)
        return np.minimum(np.searchsorted(c / c[-1], u, side="right"), len(self.values) - 1)

    def codes(self, x) -> np.ndarray:
        """Category index of each value (-1 if not a category)."""
        out = np.full(np.shape(x), -1, np.int64)
        xa = np.asarray(x, dtype=object)
        for k, v in enumerate(self.values):
            out[xa == v] = k
        return out

    def log_prob(self, x) -> np.ndarray:
        """Log-density (continuous, per unit of the parameter) or log-probability (categorical)."""
        from scipy import stats  # slow to import: only for densities

        if self.dist == "fixed":
            return np.zeros(np.shape(x))
        if self.dist == "categorical":
            c = self.codes(x)
            p = np.asarray(self.probs, np.float64) / np.sum(self.probs)
            with np.errstate(divide="ignore"):
                return np.where(c >= 0, np.log(p[np.maximum(c, 0)]), -np.inf)
        x = np.asarray(x, np.float64)
        z = self.unit(x)
        inside = (z >= 0) & (z <= 1)
        zc = np.clip(z, 1e-300, 1 - 1e-16)
        lz = np.zeros(z.shape) if self.dist != "beta" else stats.beta.logpdf(zc, self.a, self.b)
        return np.where(inside, lz + self._dzdx_log(np.where(inside, x, self.low if self.low > 0 else 1.0)), -np.inf)

    def strata(self, x, bins: int = 4):
        """(stratum index, labels, nominal probabilities): categories, or equal-probability bins of this marginal."""
        if self.dist == "categorical":
            p = np.asarray(self.probs, float)
            return self.codes(x), [str(v) for v in self.values], p / p.sum()
        from scipy import stats  # slow to import: only for strata

        z = self.unit(x)
        cdf = z if self.dist != "beta" else stats.beta.cdf(z, self.a, self.b)
        h = np.clip((np.asarray(cdf) * bins).astype(np.int64), 0, bins - 1)
        edges = self.ppf(np.linspace(0, 1, bins + 1).clip(1e-12, 1 - 1e-12))
        labels = [f"[{edges[k]:.4g}, {edges[k + 1]:.4g})" for k in range(bins)]
        return h, labels, np.full(bins, 1.0 / bins)


def _num(key, v, p: Param):
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ParameterError(key, f"a number in [{p.lo:g}, {p.hi:g}] {p.unit}", v)
    if p.kind == "int" and float(v) != int(v):
        raise ParameterError(key, f"an integer in [{p.lo:g}, {p.hi:g}]", v)
    if not (math.isfinite(v) and p.lo <= v <= p.hi):
        raise ParameterError(key, f"in [{p.lo:g}, {p.hi:g}] {p.unit}", v)
    return int(v) if p.kind == "int" else float(v)


def _value(key, v, p: Param):
    """One fixed/categorical value of parameter p, validated (mu accepts the dry/wet/snow presets)."""
    if p.kind == "category":
        if v not in p.values:
            raise ParameterError(key, f"one of {', '.join(p.values)}", v)
        return v
    if p.name == "mu" and isinstance(v, str):
        if v not in MU_PRESETS:
            raise ParameterError(key, f"a number in [{p.lo:g}, {p.hi:g}] or one of {', '.join(MU_PRESETS)}", v)
        return MU_PRESETS[v]
    return _num(key, v, p)


def parse_marginal(name: str, spec) -> Marginal:
    """Validate one parameter entry of a spec (bare value = fixed)."""
    if name not in SCHEMA:
        raise ParameterError(name, f"a known scenario parameter ({', '.join(SCHEMA)})", "unknown")
    p = SCHEMA[name]
    if not isinstance(spec, dict):
        return Marginal("fixed", value=_value(name, spec, p))
    dist = spec.get("dist")
    if dist not in DISTS:
        raise ParameterError(f"{name}.dist", f"one of {', '.join(DISTS)}", dist)
    allowed = {"fixed": {"value"}, "uniform": {"low", "high"}, "loguniform": {"low", "high"},
               "categorical": {"values", "probs"}, "beta": {"low", "high", "a", "b", "log"}}[dist] | {"dist"}
    extra = sorted(set(spec) - allowed)
    if extra:
        raise ParameterError(f"{name}.{extra[0]}", f"one of the {dist} fields ({', '.join(sorted(allowed))})",
                             "unknown field")
    if dist == "fixed":
        if "value" not in spec:
            raise ParameterError(f"{name}.value", "given for a fixed parameter", None)
        return Marginal("fixed", value=_value(f"{name}.value", spec["value"], p))
    if dist == "categorical":
        vals = spec.get("values")
        if not isinstance(vals, list) or not vals:
            raise ParameterError(f"{name}.values", "a non-empty list", vals)
        vals = tuple(_value(f"{name}.values", v, p) for v in vals)
        if len(set(vals)) != len(vals):
            raise ParameterError(f"{name}.values", "distinct values", list(vals))
        probs = spec.get("probs", [1.0] * len(vals))
        if not isinstance(probs, list) or len(probs) != len(vals):
            raise ParameterError(f"{name}.probs", f"a list of {len(vals)} probabilities", probs)
        for q in probs:
            if isinstance(q, bool) or not isinstance(q, int | float) or not math.isfinite(q) or q < 0:
                raise ParameterError(f"{name}.probs", "non-negative numbers", probs)
        if sum(probs) <= 0:
            raise ParameterError(f"{name}.probs", "not all zero", probs)
        s = float(sum(probs))
        return Marginal("categorical", values=vals, probs=tuple(float(q) / s for q in probs))
    if p.kind == "category":
        raise ParameterError(f"{name}.dist", "fixed or categorical (a categorical parameter)", dist)
    for k in ("low", "high"):
        if k not in spec:
            raise ParameterError(f"{name}.{k}", "given", None)
    lo, hi = _num(f"{name}.low", spec["low"], p), _num(f"{name}.high", spec["high"], p)
    if not lo < hi:
        raise ParameterError(f"{name}.high", f"> low = {lo:g} (a non-empty range)", hi)
    if p.kind == "int":
        if dist != "uniform":
            raise ParameterError(f"{name}.dist", "fixed, uniform or categorical (an integer parameter)", dist)
        vals = tuple(range(int(lo), int(hi) + 1))
        return Marginal("categorical", values=vals, probs=tuple([1.0 / len(vals)] * len(vals)))
    log = bool(spec.get("log", False)) or dist == "loguniform"
    if log and lo <= 0:
        raise ParameterError(f"{name}.low", "> 0 for a log-scale distribution", lo)
    if dist == "beta":
        a, b = spec.get("a", 1.0), spec.get("b", 1.0)
        for k, v in (("a", a), ("b", b)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise ParameterError(f"{name}.{k}", "a finite number > 0", v)
        return Marginal("beta", low=lo, high=hi, a=float(a), b=float(b), log=log)
    return Marginal(dist, low=lo, high=hi, log=dist == "loguniform")


# ----------------------------------------------------------------------------------------- distribution

@dataclass(frozen=True)
class ScenarioDist:
    """A product distribution over scenario parameters plus the campaign's road and vehicle slots."""

    marginals: dict = field(default_factory=dict)
    name: str = "custom"
    description: str = ""
    road: str = "dense"
    n_vehicles: int = 16

    @property
    def names(self) -> list[str]:
        return [k for k in SCHEMA if k in self.marginals]

    @property
    def sampled(self) -> list[str]:
        return [k for k in self.names if self.marginals[k].sampled]

    def to_json(self) -> dict:
        d = {"name": self.name, "description": self.description, "road": self.road, "n_vehicles": self.n_vehicles,
             "parameters": {k: self.marginals[k].to_json() for k in self.names}}
        if not self.description:  # a spec without one: from_dict refuses an empty string
            del d["description"]
        return d

    def sample(self, seed: int, stream: int, index) -> dict:
        """Parameters of the scenes ``index`` (pure in (seed, stream, index)); numeric arrays are float64
        (int64 for integer parameters), categories object arrays of names."""
        index = np.asarray(index, np.int64)
        col = list(SCHEMA)
        out = {}
        for k in self.names:
            x = self.marginals[k].ppf(uniforms(seed, stream, index, col.index(k)))
            out[k] = _typed(k, x)
        return out

    def log_prob(self, batch: dict) -> np.ndarray:
        """Sum of the marginal log-densities of a batch (-inf outside the support)."""
        n = len(next(iter(batch.values()))) if batch else 0
        lp = np.zeros(n)
        for k in self.sampled:
            lp = lp + self.marginals[k].log_prob(batch[k])
        return lp

    def replace(self, **marginals) -> ScenarioDist:
        """The distribution with the named parameters' marginals replaced."""
        m = dict(self.marginals)
        m.update(marginals)
        return ScenarioDist(m, self.name, self.description, self.road, self.n_vehicles)

    def with_vehicles(self, n_vehicles: int) -> ScenarioDist:
        """The same distribution on ``n_vehicles`` slots per scene (HV + TVs)."""
        return dataclasses.replace(self, n_vehicles=int(n_vehicles))


def _typed(name, x):
    p = SCHEMA[name]
    if p.kind == "category":
        return np.asarray(x, dtype=object)
    if p.kind == "int":
        return np.asarray(x, np.float64).round().astype(np.int64)
    return np.asarray(x, np.float64)


def from_dict(d, source: str = "scenario distribution") -> ScenarioDist:
    """Validate a parsed spec (see the module docstring); every error names the offending key."""
    if not isinstance(d, dict):
        raise UsageError(f"{source}: a scenario distribution must be a mapping with a 'parameters' table")
    extra = sorted(set(d) - _TOP_KEYS)
    if extra:
        raise ParameterError(extra[0], f"a known top-level key ({', '.join(sorted(_TOP_KEYS))})", "unknown")
    params = d.get("parameters")
    if not isinstance(params, dict) or not params:
        raise ParameterError("parameters", "a non-empty table of scenario parameters", params)
    road = d.get("road", "dense")
    if road not in ROADS:
        raise ParameterError("road", f"one of {', '.join(ROADS)}", road)
    nv = d.get("n_vehicles", 16)
    if isinstance(nv, bool) or not isinstance(nv, int) or not 2 <= nv <= 64:
        raise ParameterError("n_vehicles", "an integer in [2, 64]", nv)
    for k in ("name", "description"):
        if k in d and (not isinstance(d[k], str) or not d[k].strip()):
            raise ParameterError(k, "a non-empty string", d[k])
    marg = {k: parse_marginal(k, v) for k, v in params.items()}
    if "density" in marg and "n_tvs" in marg:
        raise ParameterError("density", "not given together with n_tvs (density sets the number of TVs)", "both")
    fr = [_upper(marg[k]) for k in ("tv_frac_idm", "tv_frac_aggressive") if k in marg]
    if sum(fr) > 1 + 1e-12:
        raise ParameterError("tv_frac_aggressive", "such that tv_frac_idm + tv_frac_aggressive <= 1 for every scene",
                             sum(fr))
    if "density" in marg and density_to_n_tvs(_upper(marg["density"]), N_LANES, 10**6) > nv - 1:
        cap = nv / (SPAN_KM * N_LANES)
        raise ParameterError("density", f"<= {cap:.1f} veh/km/lane with n_vehicles = {nv} (raise n_vehicles)",
                             _upper(marg["density"]))
    if "n_tvs" in marg and _upper(marg["n_tvs"]) > nv - 1:
        raise ParameterError("n_tvs", f"<= n_vehicles - 1 = {nv - 1}", _upper(marg["n_tvs"]))
    return ScenarioDist(marg, d.get("name", Path(source).stem), d.get("description", ""), road, nv)


def _upper(m: Marginal) -> float:
    if m.dist == "fixed":
        return float(m.value)
    if m.dist == "categorical":
        return float(max(m.values))
    return m.high


def load_spec(path) -> ScenarioDist:
    """Read a .json or .toml scenario distribution."""
    d = read_spec_object(path, "--scenario-dist", "scenario distribution")
    try:
        return from_dict(d, str(path))
    except ParameterError as e:  # name the file as well as the key
        raise ParameterError(e.name, f"{e.requirement} (in --scenario-dist {path})", e.value) from None


PRESET_DIR = Path(__file__).resolve().parent / "presets"


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def preset(name: str) -> ScenarioDist:
    """A named preset (highway-idm, cut-in, hard-brake, wet, jam, ...), packaged under presets/."""
    names = preset_names()
    if name not in names:
        raise ParameterError("scenario", f"one of {', '.join(names)}", name)
    return load_spec(PRESET_DIR / f"{name}.json")


def check_supported(dist: ScenarioDist, support: dict | None = None) -> None:
    """Refuse (before any scene runs) a parameter the simulator does not honour yet (table SIM_SUPPORT)."""
    support = SIM_SUPPORT if support is None else support
    for k in dist.names:
        s = support.get(k, False)
        if s is True:
            continue
        m = dist.marginals[k]
        if s is not False and m.dist == "fixed" and m.value == s:
            continue
        if s is not False and m.dist == "categorical" and tuple(m.values) == (s,):
            continue
        need = f"fixed at {s!r}" if s is not False else "left out"
        raise ParameterError(k, f"{need}: the simulator does not support per-scene '{k}' yet", m.to_json())


def density_to_n_tvs(density, n_lanes: int, n_vehicles: int) -> np.ndarray:
    """TVs placed for an initial density [veh/km/lane] over the placement window (HV counted), clipped to the slots."""
    n = np.rint(np.asarray(density, np.float64) * SPAN_KM * n_lanes).astype(np.int64) - 1
    return np.clip(n, 0, n_vehicles - 1)


def schema_table() -> str:
    """Markdown table of the scenario parameters (units, valid ranges, today's simulator support)."""
    rows = ["| parameter | unit | valid range | simulator today | meaning |", "|---|---|---|---|---|"]
    for p in SCHEMA.values():
        rng = ", ".join(p.values) if p.kind == "category" else f"[{p.lo:g}, {p.hi:g}]"
        s = SIM_SUPPORT.get(p.name, False)
        sup = "yes" if s is True else ("no" if s is False else f"only {s!r}")
        rows.append(f"| {p.name} | {p.unit} | {rng} | {sup} | {p.description} |")
    return "\n".join(rows)
