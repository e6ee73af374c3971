"""Monte Carlo safety evaluation: streaming campaigns over scenario distributions with honest statistics.

- ``run_campaign`` (``jaxdrive safety``): scenes sampled from a jaxdrive.scenarios.dist distribution, run in
  compiled chunks through a scene runner (``SimRunner`` on jaxdrive.sim, or any callable with the same
  contract, e.g. ``SyntheticRunner`` with a known answer), per-scene rows streamed to Parquet parts (temp +
  rename, resumable after kill -9), constant-memory estimates: collision probability per scene (exact
  Clopper-Pearson, or cross-entropy importance sampling with its interval, ESS and variance reduction),
  collisions per 10^6 km / per hour by cause and event type, near misses, vetoed actions, TTC / gap / peak
  deceleration quantiles with bootstrap intervals, strata and a post-stratified estimate; REPORT.md + figures.
- ``replay_scene`` / ``replay_gif``: re-run a listed scene bit for bit.
- ``safety_demo``: a short campaign for ``jaxdrive demo``.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

Z95 = statistics.NormalDist().inv_cdf(0.975)  # two-sided 95% normal quantile

# =========================================================================================== campaigns
#
# A campaign samples scenes from a scenario distribution (jaxdrive.scenarios.dist), runs them through a scene
# runner in fixed-size chunks and streams the per-scene outcomes to Parquet parts (one file per chunk,
# temp + rename) while accumulating constant-memory statistics. A runner is the boundary to the simulator:
#
#     runner(params_batch: dict[str, np.ndarray], scene_seeds: np.ndarray) -> dict[str, np.ndarray]
#
# returning per-scene arrays: collision (bool, HV involved), n_collisions, cause (0 none, 1 HV, 2 TV),
# min_ttc [s], min_gap [m], distance [m], duration [s], vetoes; optionally peak_decel [m/s^2] and score
# (criticality for the cross-entropy levels; >= 0 exactly when collision). Chunk c of stream s is a pure
# function of (seed, s, c) and the proposal, so chunks may be split over processes with one writer per file.

OUTCOMES = ("collision", "n_collisions", "cause", "min_ttc", "min_gap", "distance", "duration", "vetoes")
METHODS = ("naive", "importance")
EXACT_POLICY = "exact-overtaking"  # no --policy: the exact optimal Q of the overtaking weights (sim.overtaking_q)
NEAR_MISS_TTC, NEAR_MISS_GAP = 1.5, 2.0  # [s], [m]
RESERVOIR = 20000  # scenes kept (by a hash of the scene seed) for quantiles and bootstrap intervals
HIST = {"min_ttc": np.linspace(0.0, 30.0, 61), "min_gap": np.linspace(0.0, 100.0, 51),
        "peak_decel": np.linspace(0.0, 12.0, 49)}
_MANIFEST_KEYS = ("dist", "method", "seed", "chunk", "seconds", "scenes", "rel_halfwidth", "max_scenes", "ce",
                  "runner")


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion."""
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


def poisson_rate_ci(count: float, exposure: float, level: float = 0.95) -> tuple[float, float]:
    """Exact (Garwood) interval of a Poisson rate count/exposure."""
    from scipy.stats import chi2

    a = 1 - level
    lo = chi2.ppf(a / 2, 2 * count) / 2 if count > 0 else 0.0
    return float(lo / exposure), float(chi2.ppf(1 - a / 2, 2 * count + 2) / 2 / exposure)


def scene_keys(scene_seeds):
    """PRNG keys of scenes: fold_in(PRNGKey(campaign seed), low 32 bits of the scene seed)."""
    import jax
    import jax.numpy as jnp

    s = np.asarray(scene_seeds, np.int64)
    hi = (s >> 32).astype(np.uint32)
    lo = (s & 0xFFFFFFFF).astype(np.uint32)
    return jax.vmap(lambda h, l: jax.random.fold_in(jax.random.PRNGKey(h), l))(jnp.asarray(hi), jnp.asarray(lo))


class SimRunner:
    """The real scene runner on jaxdrive.sim's public API (one compile per chunk size; only values change)."""

    def __init__(self, policy, dist, seconds: int, chunk: int):
        import jax

        from jaxdrive import mdp, scenarios, sim
        from jaxdrive.scenarios import dist as sd

        sd.check_supported(dist)
        if policy is None or policy == EXACT_POLICY:
            self.q = sim.overtaking_q(5)
        else:
            self.q = sim.check_q(mdp.load_policy(policy) if isinstance(policy, str | Path) else policy)
        self.dist, self.seconds, self.chunk = dist, int(seconds), int(chunk)
        from jaxdrive.sim import scenario as scen

        self.sc = scenarios.get(dist.road, n_vehicles=dist.n_vehicles)
        # scenario parameters beyond the scene's TV count run on sim.scenario (both-axle braking, as the presets)
        self.scenario = bool(set(dist.names) - set(scen.IGNORED))
        self.cfg = sim.SimConfig(n_vehicles=dist.n_vehicles, record=False,
                                 brakes="both" if self.scenario else "rear")
        self.duration = self.seconds * self.cfg.decision_period
        n, p, road = dist.n_vehicles, self.sc.params, self.sc.road
        self._make = jax.jit(jax.vmap(lambda k, m: sim.random_scene(k, n, p, road, n_tvs=m)))
        self._default_tvs = n - 1 if dist.road.startswith("dense") else max(1, (n - 1) // 3)

    def describe(self) -> dict:
        return {"runner": "sim", "road": self.dist.road, "n_vehicles": self.dist.n_vehicles,
                "fidelity": self.cfg.mode, "integrator": self.cfg.integrator, "dt": self.cfg.dt,
                "brakes": self.cfg.brakes}

    def n_tvs(self, params_batch, n):
        from jaxdrive.scenarios import dist as sd

        if "n_tvs" in params_batch:
            return np.asarray(params_batch["n_tvs"], np.int64)
        if "density" in params_batch:
            return sd.density_to_n_tvs(params_batch["density"], self.sc.road.n_lanes, self.dist.n_vehicles)
        return np.full(n, self._default_tvs, np.int64)

    def scenes(self, params_batch, scene_seeds):
        import jax.numpy as jnp

        keys = scene_keys(scene_seeds)
        return keys, self._make(keys, jnp.asarray(self.n_tvs(params_batch, len(scene_seeds)), jnp.int32))

    def __call__(self, params_batch, scene_seeds) -> dict:
        import jax

        from jaxdrive import sim

        n = len(scene_seeds)
        pad = (-n) % self.chunk
        seeds = np.concatenate([scene_seeds, np.repeat(scene_seeds[-1:], pad)])
        pb = {k: np.concatenate([v, np.repeat(v[-1:], pad)]) for k, v in params_batch.items()}
        st, _ = self.simulate(pb, seeds, self.cfg, min(self.chunk, sim.CHUNK))
        m = jax.tree.map(lambda a: np.asarray(a)[:n], jax.block_until_ready(st).metrics)
        return metrics_outcomes(m, self.duration)

    def simulate(self, params_batch, scene_seeds, cfg, chunk):
        """(final states, records) of the scenes: sim.compiled, or sim.scenario.compiled_scenarios with the
        per-scene scenario parameters."""
        from jaxdrive import sim
        from jaxdrive.sim import scenario as scen

        keys, scene = self.scenes(params_batch, scene_seeds)
        if not self.scenario:
            return sim.compiled(cfg, self.seconds, True, chunk)(keys, scene, self.sc.params, self.sc.road, self.q)
        values = scen.scenario_values(params_batch, len(scene_seeds), self.sc.params.tyre)
        f = scen.compiled_scenarios(cfg, self.seconds, chunk)
        return f(keys, scene, values, self.sc.params, self.sc.road, self.q)


def metrics_outcomes(m, duration: float) -> dict:
    """Runner outcome arrays from (batched) sim.Metrics."""
    coll = m.hv_collisions > 0
    cause = np.where(~coll, 0, np.where(m.hv_caused > 0, 1, 2)).astype(np.int8)
    out = {"collision": coll, "n_collisions": m.hv_collisions.astype(np.int64), "cause": cause,
           "min_ttc": m.min_ttc.astype(np.float64), "min_gap": m.min_gap.astype(np.float64),
           "distance": m.distance.astype(np.float64), "duration": np.full(coll.shape, float(duration)),
           "vetoes": m.unsafe_actions.astype(np.int64), "hard_brakes": m.hard_brakes.astype(np.int64)}
    if hasattr(m, "peak_decel"):
        out["peak_decel"] = np.asarray(m.peak_decel, np.float64)
    return out


class SyntheticRunner:
    """A runner with a known answer for the statistical checks: a cut-in at gap g [m] closing at c = -rel_speed
    [m/s] collides iff c > 0 and g < tau * c (time-to-collision below the reaction time tau), and only when the
    scene's event is cut_in (always, when no event parameter is given). Distance = v * duration."""

    def __init__(self, tau: float = 0.5, duration: float = 60.0, speed: float = 25.0):
        self.tau, self.duration, self.speed = float(tau), float(duration), float(speed)

    def describe(self) -> dict:
        return {"runner": "synthetic", "tau": self.tau, "duration": self.duration, "speed": self.speed}

    def __call__(self, params_batch, scene_seeds) -> dict:
        g = np.asarray(params_batch["cutin_gap"], np.float64)
        c = -np.asarray(params_batch["cutin_rel_speed"], np.float64)
        on = (np.asarray(params_batch["event"], dtype=object) == "cut_in") if "event" in params_batch \
            else np.ones(g.shape, bool)
        ttc = np.where((c > 0) & on, g / np.maximum(c, 1e-9), np.inf)
        coll = ttc < self.tau
        n = g.shape[0]
        score = np.where(on, (self.tau * c - g) / 10.0, -10.0)  # >= 0 iff collision
        return {"collision": coll, "n_collisions": coll.astype(np.int64),
                "cause": np.where(coll, 2, 0).astype(np.int8), "min_ttc": ttc,
                "min_gap": np.where(on, np.maximum(g - self.tau * np.maximum(c, 0), 0.0), np.inf),
                "distance": np.full(n, self.speed * self.duration), "duration": np.full(n, self.duration),
                "vetoes": np.zeros(n, np.int64), "peak_decel": np.where(on, np.clip(c * c / (2 * g), 0, 12), 0.0),
                "score": score}


def default_score(out: dict) -> np.ndarray:
    """Criticality for CE levels (>= 0 iff collision): -min_gap/10 (finite gaps), 0 on collision."""
    if "score" in out:
        return np.asarray(out["score"], np.float64)
    g = np.asarray(out["min_gap"], np.float64)
    s = -np.where(np.isfinite(g), g, 1e3) / 10.0
    return np.where(out["collision"], 0.0, np.minimum(s, -1e-9))


# ----------------------------------------------------------------------------------- streaming statistics

def weighted_quantile(x, w, q, axis=-1):
    """Weighted inverted-CDF quantile along ``axis`` (x, w broadcast; vectorised for scipy.stats.bootstrap)."""
    x = np.asarray(x, float)
    w = np.moveaxis(np.broadcast_to(np.asarray(w, float), x.shape), axis, -1)
    x = np.moveaxis(x, axis, -1)
    o = np.argsort(x, axis=-1)
    xs, ws = np.take_along_axis(x, o, -1), np.take_along_axis(w, o, -1)
    cw = np.cumsum(ws, -1)
    j = np.argmax(cw >= q * cw[..., -1:] - 1e-12 * cw[..., -1:], axis=-1)
    return np.take_along_axis(xs, j[..., None], -1)[..., 0]


class Accumulator:
    """Constant-memory sums of one campaign phase (scene weights w = nominal / proposal density; 1 for naive)."""

    COUNTS = ("collisions", "hv_caused", "tv_caused", "near_misses", "vetoes")

    def __init__(self, dist, strata_bins: int = 4):
        self.dist = dist
        self.n = 0
        self.k = 0
        self.s = dict.fromkeys(("w", "w2", "wI", "w2I", "wkm", "wh"), 0.0)
        self.c = {f"{c}_{a}": 0.0 for c in self.COUNTS for a in ("w", "w2", "raw")}
        self.events = {}
        self.hist = {k: np.zeros(len(e) + 1) for k, e in HIST.items()}  # last bin: beyond / infinite
        self.res = {k: np.empty(0) for k in ("prio", "min_ttc", "min_gap", "peak_decel", "w")}
        self.strata = {}
        self.bins = strata_bins
        self.trace = []
        self.collision_seeds = []
        self.exposure = None  # IS: {"km": (mean, variance of the mean), "h": (...)} of nominal scenes

    def set_exposure(self, out: dict):
        """Nominal exposure per scene from scenes sampled from the nominal distribution (IS rates)."""
        n = len(out["distance"])
        km, h = np.asarray(out["distance"], float) / 1000.0, np.asarray(out["duration"], float) / 3600.0
        self.exposure = {"km": (float(km.mean()), float(km.var(ddof=1) / n) if n > 1 else 0.0),
                         "h": (float(h.mean()), float(h.var(ddof=1) / n) if n > 1 else 0.0)}

    def update(self, params, out, log_w, seeds):
        from jaxdrive.scenarios import dist as sd

        w = np.exp(np.asarray(log_w, np.float64))
        I = np.asarray(out["collision"], bool).astype(np.float64)
        km = np.asarray(out["distance"], np.float64) / 1000.0
        h = np.asarray(out["duration"], np.float64) / 3600.0
        self.n += len(w)
        self.k += int(I.sum())
        s = self.s
        s["w"] += float(w.sum())
        s["w2"] += float((w * w).sum())
        s["wI"] += float((w * I).sum())
        s["w2I"] += float((w * w * I).sum())
        s["wkm"] += float((w * km).sum())
        s["wh"] += float((w * h).sum())
        ttc = np.asarray(out["min_ttc"], np.float64)
        gap = np.asarray(out["min_gap"], np.float64)
        nc = np.asarray(out["n_collisions"], np.float64)
        cause = np.asarray(out["cause"])
        near = ((ttc < NEAR_MISS_TTC) | (gap < NEAR_MISS_GAP)) & (I == 0)
        counts = {"collisions": nc, "hv_caused": nc * (cause == 1), "tv_caused": nc * (cause == 2),
                  "near_misses": near.astype(float), "vetoes": np.asarray(out["vetoes"], np.float64)}
        for name, x in counts.items():
            self._count(name, x, w)
        ev = np.asarray(params["event"], dtype=object) if "event" in params else np.full(len(w), "none", object)
        for e in np.unique(ev):
            m = ev == e
            self._count(f"event:{e}", nc * m, w)
            self.events[str(e)] = True
        for k, edges in HIST.items():
            if k in out:
                x = np.asarray(out[k], np.float64)
                idx = np.where(np.isfinite(x), np.searchsorted(edges, x, side="right") - 1, len(edges) - 1)
                idx = np.clip(idx, 0, len(edges))
                idx = np.where(x >= edges[-1], len(edges), idx)
                self.hist[k] += np.bincount(idx, weights=w, minlength=len(edges) + 1)
        # reservoir: the RESERVOIR scenes of smallest hash priority (independent of chunking and resume)
        prio = sd.uniforms(0, 15, np.asarray(seeds, np.int64), 63)
        new = {"prio": prio, "min_ttc": ttc, "min_gap": gap, "w": w,
               "peak_decel": np.asarray(out.get("peak_decel", np.full(len(w), np.nan)), np.float64)}
        allr = {k: np.concatenate([self.res[k], new[k]]) for k in self.res}
        keep = np.argsort(allr["prio"], kind="stable")[:RESERVOIR]
        self.res = {k: v[keep] for k, v in allr.items()}
        for name in self.dist.sampled:
            codes, labels, probs = self.dist.marginals[name].strata(params[name], self.bins)
            st = self.strata.setdefault(name, {"labels": labels, "probs": probs,
                                               "sums": np.zeros((len(labels), 6))})
            for j in range(len(labels)):
                m = codes == j
                wm, Im = w[m], I[m]
                st["sums"][j] += [m.sum(), Im.sum(), wm.sum(), (wm * Im).sum(), (wm * wm * Im).sum(), (wm * wm).sum()]
        self.collision_seeds += [int(x) for x in np.asarray(seeds)[I > 0]]

    def _count(self, name, x, w):
        c = self.c
        for a, v in (("w", w * x), ("w2", w * w * x * x), ("raw", x)):
            c[f"{name}_{a}"] = c.get(f"{name}_{a}", 0.0) + float(v.sum())

    # ---------------------------------------------------------------------------------------- estimates
    def probability(self, method: str) -> dict:
        n, k, s = self.n, self.k, self.s
        if method == "naive":
            lo, hi = clopper_pearson(k, n)
            return {"estimate": k / n, "low": lo, "high": hi, "method": "naive Monte Carlo, exact Clopper-Pearson 95%"}
        p = s["wI"] / n
        var = max(s["w2I"] / n - p * p, 0.0) * n / max(n - 1, 1)  # per-scene variance of w * I
        se = math.sqrt(var / n)
        meth = "importance sampling (cross-entropy proposal), likelihood-ratio estimate, normal 95%"
        if k == 0:  # the normal interval degenerates to [0, 0]: no honest upper bound from these scenes
            return {"estimate": 0.0, "low": 0.0, "high": None, "per_scene_variance": 0.0,
                    "method": meth + "; no collision observed, so no upper bound"}
        return {"estimate": p, "low": max(0.0, p - Z95 * se), "high": p + Z95 * se, "method": meth,
                "per_scene_variance": var}

    def rel_halfwidth(self, method: str) -> float:
        p = self.probability(method)
        return (p["high"] - p["low"]) / 2 / p["estimate"] if p["estimate"] > 0 and p["high"] is not None else math.inf

    def rate(self, name: str, method: str, per: str) -> dict:
        """Events per 10^6 km (per='km') or per hour (per='h'): exact Poisson (naive) / likelihood ratio (IS)."""
        c = self.c
        scale = 1e6 if per == "km" else 1.0
        E = self.s["wkm" if per == "km" else "wh"]
        if method == "naive":
            lo, hi = poisson_rate_ci(c[f"{name}_raw"], E)
            return {"estimate": scale * c[f"{name}_raw"] / E, "low": scale * lo, "high": scale * hi,
                    "count": c[f"{name}_raw"], "method": "exact Poisson 95%"}
        # IS: unbiased mean events per scene over the mean nominal exposure per scene (from nominal scenes:
        # the first CE round), delta-method interval; a self-normalised ratio would be ruled by a few weights
        n = self.n
        m = c[f"{name}_w"] / n
        v_m = max(c[f"{name}_w2"] / n - m * m, 0.0) / max(n - 1, 1)
        e, v_e = self.exposure[per]
        r = m / e
        se = math.sqrt(v_m / e**2 + m * m * v_e / e**4)
        return {"estimate": scale * r, "low": scale * max(0.0, r - Z95 * se), "high": scale * (r + Z95 * se),
                "count": c[f"{name}_raw"],
                "method": "likelihood-ratio mean events per scene / nominal mean exposure, delta-method normal 95%"}

    def per_stratum(self, method: str) -> dict:
        out = {}
        for name, st in self.strata.items():
            rows, ok, est, var = [], True, 0.0, 0.0
            for j, lab in enumerate(st["labels"]):
                nh, kh, sw, swI, sw2I, sw2 = st["sums"][j]
                P = float(st["probs"][j])
                if nh == 0:
                    rows.append({"stratum": lab, "nominal_prob": P, "scenes": 0, "collisions": 0, "estimate": None,
                                 "low": None, "high": None})
                    ok = ok and P == 0
                    continue
                if method == "naive":
                    r = kh / nh
                    lo, hi = clopper_pearson(int(kh), int(nh))
                    v = r * (1 - r) / nh
                else:  # unbiased: (1/n) sum w I 1_h / P_h (P_h known under the nominal)
                    n = self.n
                    m = swI / n
                    v = max(sw2I / n - m * m, 0.0) / max(n - 1, 1) / (P * P) if P > 0 else 0.0
                    r = m / P if P > 0 else 0.0
                    lo, hi = max(0.0, r - Z95 * math.sqrt(v)), r + Z95 * math.sqrt(v)
                rows.append({"stratum": lab, "nominal_prob": P, "scenes": int(nh), "collisions": int(kh),
                             "estimate": r, "low": lo, "high": hi})
                est += P * r
                var += P * P * v
            ps = None
            if ok and var > 0:
                h = Z95 * math.sqrt(var)
                ps = {"estimate": est, "low": max(0.0, est - h), "high": est + h,
                      "method": "post-stratified (nominal stratum probabilities), normal 95%"}
            elif ok:  # no collision in any stratum: the normal interval degenerates; use the overall bound
                ps = {**self.probability(method), "estimate": est,
                      "method": "post-stratified; no collisions, so the overall interval"}
            out[name] = {"strata": rows, "post_stratified": ps}
        return out

    def distributions(self, seed: int, qs=(0.01, 0.05, 0.5), boot: int = 4000) -> dict:
        """Quantiles of min TTC / min gap / peak deceleration (weighted to the nominal) with percentile-bootstrap
        95% intervals (scipy.stats.bootstrap on the first ``boot`` reservoir scenes, a hash-random subset)."""
        from scipy.stats import bootstrap

        out = {}
        qs = np.asarray(qs)
        for k in ("min_ttc", "min_gap", "peak_decel"):
            x, w = self.res[k], self.res["w"]
            m = np.isfinite(x)
            if m.sum() < 2:
                out[k] = None
                continue
            x, w = x[m], w[m]
            est = np.array([weighted_quantile(x, w, q) for q in qs])
            xb, wb = x[:boot], w[:boot]
            if np.ptp(xb) > 0 and len(xb) > 2:
                stat = lambda i, axis=-1, xb=xb, wb=wb: np.stack(
                    [weighted_quantile(xb[i], wb[i], q, axis) for q in qs])
                ci = bootstrap((np.arange(len(xb)),), stat, n_resamples=499, method="percentile", vectorized=True,
                               batch=50, rng=np.random.default_rng(seed)).confidence_interval
                lo, hi = np.asarray(ci.low), np.asarray(ci.high)
            else:
                lo = hi = est
            out[k] = {"quantiles": {f"p{int(round(q * 100)):02d}": {"estimate": float(e), "low": float(a),
                                                                     "high": float(b)}
                                    for q, e, a, b in zip(qs, est, lo, hi)},
                      "sample": int(m.sum()), "finite_fraction": float(m.mean()),
                      "method": "weighted quantiles of a hash-selected reservoir, percentile bootstrap 95%"}
        return out


# -------------------------------------------------------------------------------------- cross-entropy

def fit_proposal(dist, current, params: dict, v: np.ndarray, smoothing: float = 0.7, floor: float = 0.02):
    """Weighted-MLE update of the product proposal (CE step): Beta (moments) on each continuous parameter's
    unit interval, categorical frequencies (mixed with ``floor`` of the nominal so no category is lost);
    ``smoothing`` blends with the current proposal. ``v``: elite weights (nominal / current likelihood ratio)."""
    from jaxdrive.scenarios.dist import Marginal

    v = np.asarray(v, np.float64)
    if not v.sum() > 0:
        return current
    v = v / v.sum()
    new = {}
    for name in dist.sampled:
        nom, cur = dist.marginals[name], current.marginals[name]
        x = params[name]
        if nom.dist == "categorical":
            codes = nom.codes(x)
            p = np.bincount(codes, weights=v, minlength=len(nom.values))
            p = smoothing * p + (1 - smoothing) * np.asarray(cur.probs)
            p = (1 - floor) * p + floor * np.asarray(nom.probs)
            new[name] = Marginal("categorical", values=nom.values, probs=tuple(float(q) for q in p / p.sum()))
            continue
        z = np.clip(nom.unit(x), 1e-6, 1 - 1e-6)
        m = float((v * z).sum())
        s2 = max(float((v * (z - m) ** 2).sum()), 1e-6)
        common = max(m * (1 - m) / s2 - 1, 1e-3)
        a, b = np.clip(m * common, 0.05, 500.0), np.clip((1 - m) * common, 0.05, 500.0)
        a0, b0 = (cur.a, cur.b) if cur.dist == "beta" else (1.0, 1.0)
        a, b = smoothing * a + (1 - smoothing) * a0, smoothing * b + (1 - smoothing) * b0
        log = nom.log or nom.dist == "loguniform"
        new[name] = Marginal("beta", low=nom.low, high=nom.high, a=float(a), b=float(b), log=log)
    return current.replace(**new)


def proposal_as_nominal(dist):
    """The nominal distribution written in proposal families (uniform -> Beta(1, 1), log-uniform -> log Beta(1, 1))."""
    from jaxdrive.scenarios.dist import Marginal

    m = {k: (Marginal("beta", low=v.low, high=v.high, log=v.dist == "loguniform" or v.log, a=v.a, b=v.b)
             if v.dist in ("uniform", "loguniform") else v) for k, v in dist.marginals.items()}
    return dist.replace(**m)


# ------------------------------------------------------------------------------------------- campaign

def _table_bytes(cols: dict) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrs = {}
    for k, v in cols.items():
        v = np.asarray(v)
        arrs[k] = pa.array([str(x) for x in v], pa.string()) if v.dtype == object else pa.array(v)
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(arrs), sink)
    return sink.getvalue().to_pybytes()


def _read_part(path, dist):
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    cols = {k: t.column(k).to_numpy(zero_copy_only=False) for k in t.column_names}
    params = {}
    for k in dist.names:
        x = cols[f"p_{k}"]
        params[k] = np.asarray(x, dtype=object) if x.dtype == object else x
    out = {k[2:]: cols[k] for k in cols if k.startswith("o_")}
    return params, out, cols["log_w"], cols["scene_seed"]


def run_chunk(dist, proposal, runner, seed: int, stream: int, start: int, size: int):
    """One chunk: scenes [start, start + size) of a stream, a pure function of its arguments."""
    from jaxdrive.scenarios import dist as sd

    idx = np.arange(start, start + size, dtype=np.int64)
    params = proposal.sample(seed, stream, idx)
    seeds = sd.scene_seed(seed, stream, idx)
    log_w = np.zeros(size) if proposal is dist else dist.log_prob(params) - proposal.log_prob(params)
    out = runner(params, seeds)
    out = {k: np.asarray(v) for k, v in out.items()}
    miss = [k for k in OUTCOMES if k not in out]
    if miss:
        from jaxdrive.errors import UsageError

        raise UsageError(f"scene runner returned no {', '.join(miss)}")
    return params, out, log_w, seeds


class _Store:
    """Chunk files parts/<phase>/chunk_NNNNNN.parquet: load when present (resume), else run and write atomically."""

    def __init__(self, out: Path, dist, runner, seed: int, chunk: int, resume: bool, bar=None):
        from jaxdrive import distributed

        self.out, self.dist, self.runner, self.seed, self.chunk, self.resume = out, dist, runner, seed, chunk, resume
        self.bar, self.sim_wall, self.sim_scenes, self.runs, self.first = bar, 0.0, 0, 0, None
        self.dist_mod, self.ready = distributed, set()

    def _path(self, phase: str, c: int) -> Path:
        return self.out / "parts" / phase / f"chunk_{c:06d}.parquet"

    def _prefetch(self, phase: str, stream: int, proposal, c: int, limit: int):
        """Multi-process: chunks c..c+N-1 of the phase (scenes < limit), chunk b by process b % N; barrier."""
        d = self.dist_mod
        n = d.process()[1]
        block = range(c, min(c + n, -(-limit // self.chunk)))
        for b in block:
            if d.mine(b) and not (self.resume and self._path(phase, b).exists()):
                self._run(phase, stream, proposal, b, min(self.chunk, limit - b * self.chunk))
        d.barrier(f"safety-{phase}-{c}")
        self.ready.update((phase, b) for b in block)

    def _run(self, phase: str, stream: int, proposal, c: int, size: int):
        from jaxdrive import files

        t0 = time.perf_counter()
        res = run_chunk(self.dist, proposal, self.runner, self.seed, stream, c * self.chunk, size)
        if self.runs or self.first is not None:  # the first chunk run includes the compile
            self.sim_wall += time.perf_counter() - t0
            self.sim_scenes += size
        else:
            self.first = (time.perf_counter() - t0, size)
        self.runs += 1
        params, out, log_w, seeds = res
        cols = {"scene_seed": seeds, "stream": np.full(size, stream), "index": seeds & ((1 << 28) - 1),
                "log_w": log_w, **{f"p_{k}": v for k, v in params.items()},
                **{f"o_{k}": v for k, v in out.items()}}
        files.write_bytes(self._path(phase, c), _table_bytes(cols))
        return res

    def throughput(self, seconds: int):
        """Scene-seconds per wall-second of the chunks run (the first excluded as compile, unless it is the only)."""
        wall, n = (self.sim_wall, self.sim_scenes) if self.sim_scenes else (self.first or (0.0, 0))
        return n * seconds / wall if wall > 0 else None

    def get(self, phase: str, stream: int, proposal, c: int, size: int, limit: int):
        """Chunk c of a phase (``limit`` = the phase's scene count, for the multi-process prefetch)."""
        path = self._path(phase, c)
        if self.dist_mod.process()[1] > 1:  # every process reads every chunk from the files
            if (phase, c) not in self.ready:
                self._prefetch(phase, stream, proposal, c, limit)
            res = _read_part(path, self.dist)
        elif self.resume and path.exists():
            res = _read_part(path, self.dist)
        else:
            res = self._run(phase, stream, proposal, c, size)
        if self.bar is not None and phase == "main":
            self.bar.update(size)
        return res


def _config(dist, method, seed, chunk, seconds, scenes, rel_halfwidth, max_scenes, ce, runner) -> dict:
    return {"dist": dist.to_json(), "method": method, "seed": seed, "chunk": chunk, "seconds": seconds,
            "scenes": scenes, "rel_halfwidth": rel_halfwidth, "max_scenes": max_scenes, "ce": ce,
            "runner": runner.describe() if hasattr(runner, "describe") else {"runner": type(runner).__name__}}


def run_campaign(dist, out_dir, runner=None, policy=None, scenes: int | None = None,
                 rel_halfwidth: float | None = None, seconds: int = 60, method: str = "naive", seed: int = 0,
                 resume: bool = False, chunk: int = 512, max_scenes: int = 10**7, ce_rounds: int = 6,
                 ce_scenes: int | None = None, ce_rho: float = 0.1, min_collisions: int = 10, progress: bool = True,
                 report: bool = True, gifs: int = 2) -> dict:
    """A safety campaign over scenario distribution ``dist``; see the section comment above.

    Exactly one of ``scenes`` (fixed size) or ``rel_halfwidth`` (stop once the collision-probability interval's
    half-width is at most that fraction of the estimate, with >= ``min_collisions`` collisions, or at
    ``max_scenes``). ``method="importance"`` first fits a proposal by ``ce_rounds`` cross-entropy rounds of
    ``ce_scenes`` scenes (streams 1..R; the estimate uses stream 0). Writes out_dir/manifest.json, parts/,
    result.json and (``report``) REPORT.md with figures; returns the result dict.
    """
    from tqdm import tqdm

    from jaxdrive import files
    from jaxdrive.errors import ParameterError, UsageError, check_int, check_range

    if method not in METHODS:
        raise ParameterError("method", f"one of {', '.join(METHODS)}", method)
    if (scenes is None) == (rel_halfwidth is None):
        raise UsageError("give exactly one of --scenes N or --rel-halfwidth r")
    seed = check_int("seed", seed, 0, 2**31 - 1)
    chunk = check_int("chunk", chunk, 1, 1 << 20)
    seconds = check_int("seconds", seconds, 1, 3600)
    max_scenes = check_int("max_scenes", max_scenes, 1, (1 << 28) - 1)
    if scenes is not None:
        scenes = check_int("scenes", scenes, 1, (1 << 28) - 1)
    else:
        rel_halfwidth = check_range("rel_halfwidth", rel_halfwidth, 0, 1, lo_open=True)
    ce_rounds = check_int("ce_rounds", ce_rounds, 1, 15)
    ce_scenes = check_int("ce_scenes", ce_scenes if ce_scenes is not None else max(chunk, 1000), 2, 1 << 24)
    ce_rho = check_range("ce_rho", ce_rho, 0, 0.5, lo_open=True)
    min_collisions = check_int("min_collisions", min_collisions, 1, 10**6)
    out = files.check_output_path("--out", out_dir, kind="dir")
    if method == "importance" and not dist.sampled:
        raise UsageError("--method importance needs at least one sampled (not fixed) scenario parameter")
    if runner is None:
        runner = SimRunner(policy, dist, seconds, chunk)
    ce = {"rounds": ce_rounds, "scenes": ce_scenes, "rho": ce_rho, "smoothing": 0.7} if method == "importance" \
        else None
    cfg = _config(dist, method, seed, chunk, seconds, scenes, rel_halfwidth, max_scenes, ce, runner)
    if isinstance(runner, SimRunner):
        cfg["policy"] = EXACT_POLICY if policy is None else str(Path(policy).resolve())
    man_path = out / "manifest.json"
    if man_path.exists():
        if not resume:
            raise UsageError(f"--out {out} already holds a campaign: pass --resume to continue it or a new --out")
        old = files.read_json_object(man_path, "--resume")
        diff = [k for k in (*_MANIFEST_KEYS, "policy")
                if files.to_jsonable(old.get(k)) != files.to_jsonable(cfg.get(k))]
        if diff:
            raise UsageError(f"--resume: {out} holds a different campaign (differs in {', '.join(diff)})")
    from jaxdrive import distributed

    distributed.barrier("safety-checked")  # every process checked --out before process 0 writes
    out.mkdir(parents=True, exist_ok=True)
    if distributed.is_writer():
        files.write_json(man_path, {**cfg, "version": 1, "status": "running"})
    t0 = time.perf_counter()
    total = (scenes if scenes is not None else None)
    bar = tqdm(total=total, unit="scene", desc=f"safety {dist.name}", disable=not progress, leave=False)
    store = _Store(out, dist, runner, seed, chunk, resume, bar)
    proposal, ce_log, ce_used = dist, [], 0
    acc = Accumulator(dist)
    if method == "importance":
        proposal, ce_log, ce_used, nominal_out = _cross_entropy(dist, store, ce)
        acc.set_exposure(nominal_out)
    c, listed = 0, []
    while True:
        done = c * chunk
        if scenes is not None and done >= scenes:
            break
        if scenes is None and (done >= max_scenes or (acc.k >= min_collisions
                                                        and acc.rel_halfwidth(method) <= rel_halfwidth)):
            break
        size = min(chunk, (scenes if scenes is not None else max_scenes) - done)
        params, o, log_w, seeds = store.get("main", 0, proposal, c, size,
                                            scenes if scenes is not None else max_scenes)
        acc.update(params, o, log_w, seeds)
        for j in np.flatnonzero(np.asarray(o["collision"], bool))[: max(0, 100 - len(listed))]:
            listed.append({"scene_seed": int(seeds[j]), "weight": float(np.exp(log_w[j])),
                           "cause": {1: "HV", 2: "TV"}.get(int(o["cause"][j]), "none"),
                           "params": {k: _scalar(v[j]) for k, v in params.items()}})
        p = acc.probability(method)
        acc.trace.append((acc.n, p["estimate"], p["low"], p["high"]))
        c += 1
    bar.close()
    res = _result(dist, acc, method, cfg, proposal, ce_log, ce_used, listed, store, time.perf_counter() - t0)
    res["processes"] = distributed.process()[1]
    if not distributed.is_writer():  # the same result on every process; process 0 writes it
        return res
    files.write_json(out / "result.json", res)
    files.write_json(man_path, {**cfg, "version": 1, "status": "done", "proposal": proposal.to_json(),
                             "ce_rounds": ce_log})
    if report:
        gifs = crash_gifs(out, gifs) if gifs and res["collisions"] and isinstance(runner, SimRunner) else []
        write_campaign_report(out, res, acc, dist, proposal, gifs)
    return res


def _cross_entropy(dist, store, ce):
    """Multilevel CE (Rubinstein): rounds of ce['scenes'] scenes; levels = (1 - rho) score quantiles capped at 0."""
    proposal = proposal_as_nominal(dist)
    log, used = [], 0
    n, chunk = ce["scenes"], store.chunk
    for r in range(1, ce["rounds"] + 1):
        parts = [store.get(f"ce{r}", r, proposal if r > 1 else dist, c, min(chunk, n - c * chunk), n)
                 for c in range(-(-n // chunk))]
        used += n
        params = {k: np.concatenate([p[0][k] for p in parts]) for k in dist.names}
        out = {k: np.concatenate([p[1][k] for p in parts]) for k in parts[0][1]}
        log_w = np.concatenate([p[2] for p in parts])
        score = default_score(out)
        top = np.argsort(-score, kind="stable")[: max(1, int(math.ceil(ce["rho"] * n)))]  # rank-based elites
        gamma = min(float(score[top[-1]]), 0.0)
        elite = np.zeros(n, bool)
        elite[top] = True
        elite |= score >= gamma if gamma >= 0 else False  # level reached: every failure is elite
        v = np.where(elite, np.exp(log_w), 0.0)
        proposal = fit_proposal(dist, proposal, params, v, ce["smoothing"])
        log.append({"round": r, "scenes": n, "level": gamma, "collisions": int(np.sum(out["collision"])),
                    "elite": int(elite.sum()), "proposal": proposal.to_json()["parameters"]})
        if r == 1:
            nominal_out = out
        if gamma >= 0:
            break
    return proposal, log, used, nominal_out


def _scalar(v):
    """A numpy scalar (or str) as a plain Python value."""
    return v.item() if hasattr(v, "item") else v


def _clean(x):
    """JSON-safe: non-finite floats -> None."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _result(dist, acc, method, cfg, proposal, ce_log, ce_used, listed, store, wall) -> dict:
    p = acc.probability(method)
    rates = {"collisions_per_1e6_km": acc.rate("collisions", method, "km"),
             "collisions_per_hour": acc.rate("collisions", method, "h"),
             "by_cause": {c: {"per_1e6_km": acc.rate(n, method, "km"), "per_hour": acc.rate(n, method, "h")}
                          for c, n in (("HV", "hv_caused"), ("TV", "tv_caused"))},
             "by_event": {e: {"per_1e6_km": acc.rate(f"event:{e}", method, "km"),
                              "per_hour": acc.rate(f"event:{e}", method, "h")} for e in sorted(acc.events)},
             "near_misses_per_km": {k: (v / 1e6 if k in ("estimate", "low", "high") else v)
                                    for k, v in acc.rate("near_misses", method, "km").items()},
             "vetoes_per_km": {k: (v / 1e6 if k in ("estimate", "low", "high") else v)
                               for k, v in acc.rate("vetoes", method, "km").items()}}
    res = {"scenario": dist.name, "method": method, "seed": cfg["seed"], "seconds": cfg["seconds"],
           "scenes": acc.n, "ce_scenes": ce_used, "total_scenes": acc.n + ce_used,
           "collisions": acc.k, "collision_seeds": acc.collision_seeds, "collision_probability": p,
           "rel_halfwidth": acc.rel_halfwidth(method), "stop_rule": {"rel_halfwidth": cfg["rel_halfwidth"],
                                                                   "scenes": cfg["scenes"]},
           "km_driven": acc.s["wkm"] if method == "naive" else None, "hours_driven": acc.s["wh"] if method == "naive"
           else None, "near_miss_definition": f"no collision and min TTC < {NEAR_MISS_TTC} s or min gap < "
           f"{NEAR_MISS_GAP} m", "unsafe_actions_vetoed": int(acc.c["vetoes_raw"]), "rates": rates,
           "distributions": acc.distributions(cfg["seed"]), "strata": acc.per_stratum(method),
           "collision_list": listed, "convergence": [list(t) for t in acc.trace],
           "histograms": {k: {"edges": HIST[k].tolist(), "weights": acc.hist[k].tolist()} for k in HIST
                          if acc.hist[k].sum() > 0},
           "wall_seconds": wall, "runner": cfg["runner"],
           "scene_seconds_per_wall_second": store.throughput(cfg["seconds"])}
    if method == "importance":
        s = acc.s
        var = p["per_scene_variance"]
        est = p["estimate"]
        r = 0.3
        naive_need = Z95**2 * (1 - est) / (est * r * r) if est > 0 else None
        is_need = Z95**2 * var / (est * est * r * r) if est > 0 else None
        res["importance"] = {
            "effective_sample_size": s["w"] ** 2 / s["w2"],
            "effective_sample_size_collisions": s["wI"] ** 2 / s["w2I"] if s["w2I"] > 0 else 0.0,
            "variance_reduction_vs_naive": est * (1 - est) / var if var > 0 else None,
            "naive_scenes_for_30pct": naive_need, "importance_scenes_for_30pct": is_need,
            "scenes_used": acc.n + ce_used,
            "speedup_vs_naive_at_30pct": naive_need / (is_need + ce_used) if naive_need else None,
            "proposal": proposal.to_json()["parameters"], "nominal": dist.to_json()["parameters"],
            "ce_rounds": ce_log}
    return _clean(res)


# --------------------------------------------------------------------------------------------- report

def _fmt(x, d=4):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{d}g}"
    return str(x)


def _ci(e):
    return "-" if e is None else f"{_fmt(e['estimate'])} [{_fmt(e['low'])}, {_fmt(e['high'])}]"


def write_campaign_report(out: Path, res: dict, acc: Accumulator, dist, proposal, gifs=()) -> Path:
    """REPORT.md with strata rates, TTC/gap histograms, CE proposal vs nominal and convergence figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxdrive import files

    figs = []
    # convergence
    tr = np.asarray([[np.nan if v is None else v for v in t] for t in res["convergence"]], float).reshape(-1, 4)
    if len(tr):
        fig, ax = plt.subplots(figsize=(6, 3.2))
        ax.fill_between(tr[:, 0], tr[:, 2], tr[:, 3], color="#4477aa", alpha=0.3, label="95% interval")
        ax.errorbar(tr[:, 0], tr[:, 1], yerr=[tr[:, 1] - tr[:, 2], tr[:, 3] - tr[:, 1]], color="#4477aa", marker="o",
                    ms=3, label="estimate (per chunk)")
        ax.set(xscale="log", xlabel="scenes", ylabel="collision probability per scene", title=res["method"])
        ax.legend(fontsize=8)
        files.save_figure(fig, out / "convergence.png")
        plt.close(fig)
        figs.append(("Convergence of the estimate", "convergence.png"))
    # histograms
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    for a, k, lab in ((ax[0], "min_ttc", "minimum TTC [s]"), (ax[1], "min_gap", "minimum gap [m]")):
        e, w = HIST[k], acc.hist[k]
        a.bar(e[:-1], w[:len(e) - 1], width=np.diff(e), align="edge", color="#ee6677")
        a.set(xlabel=f"{lab} (beyond the last edge / never: {_fmt(float(w[-2:].sum()))})", ylabel="weighted scenes")
    files.save_figure(fig, out / "distributions.png")
    plt.close(fig)
    figs.append(("Minimum TTC and gap (weighted to the nominal distribution)", "distributions.png"))
    # strata
    st = res["strata"]
    if st:
        fig, axs = plt.subplots(1, len(st), figsize=(4 * len(st), 3.2), squeeze=False)
        for a, (name, s) in zip(axs[0], st.items()):
            rows = [r for r in s["strata"] if r["estimate"] is not None]
            y = [r["estimate"] for r in rows]
            err = [[r["estimate"] - r["low"] for r in rows], [r["high"] - r["estimate"] for r in rows]]
            a.errorbar(range(len(rows)), y, yerr=err, fmt="o", color="#228833")
            a.set_xticks(range(len(rows)), [r["stratum"] for r in rows], rotation=30, fontsize=7)
            a.set(title=name, ylabel="collision probability")
        fig.tight_layout()
        files.save_figure(fig, out / "strata.png")
        plt.close(fig)
        figs.append(("Collision probability per stratum (95%)", "strata.png"))
    # proposal vs nominal
    if res["method"] == "importance" and dist.sampled:
        fig, axs = plt.subplots(1, len(dist.sampled), figsize=(4 * len(dist.sampled), 3), squeeze=False)
        for a, name in zip(axs[0], dist.sampled):
            nom, prop = dist.marginals[name], proposal.marginals[name]
            if nom.dist == "categorical":
                x = np.arange(len(nom.values))
                a.bar(x - 0.2, nom.probs, 0.4, label="nominal")
                a.bar(x + 0.2, prop.probs, 0.4, label="CE proposal")
                a.set_xticks(x, [str(v) for v in nom.values], fontsize=7)
            else:
                xs = nom.from_unit(np.linspace(1e-4, 1 - 1e-4, 400))
                a.plot(xs, np.exp(nom.log_prob(xs)), label="nominal")
                a.plot(xs, np.exp(prop.log_prob(xs)), label="CE proposal")
                a.set(ylabel="density", xscale="log" if nom.dist == "loguniform" else "linear")
            a.set(title=name)
            a.legend(fontsize=7)
        fig.tight_layout()
        files.save_figure(fig, out / "proposal.png")
        plt.close(fig)
        figs.append(("Cross-entropy proposal against the nominal distribution", "proposal.png"))
    p = res["collision_probability"]
    r = res["rates"]
    lines = [f"# Safety campaign: {res['scenario']}", "",
             f"{res['scenes']} scenes x {res['seconds']} s ({res['method']}, seed {res['seed']}"
             + (f", plus {res['ce_scenes']} cross-entropy scenes" if res["ce_scenes"] else "") + ").", "",
             "| quantity | estimate [95% interval] | method |", "|---|---|---|",
             f"| collision probability per scene | {_ci(p)} | {p['method']} |",
             f"| HV collisions per 10^6 km | {_ci(r['collisions_per_1e6_km'])} | "
             f"{r['collisions_per_1e6_km']['method']} |",
             f"| HV collisions per hour | {_ci(r['collisions_per_hour'])} | {r['collisions_per_hour']['method']} |"]
    for c, v in r["by_cause"].items():
        lines.append(f"| {c}-caused per 10^6 km | {_ci(v['per_1e6_km'])} | {v['per_1e6_km']['method']} |")
    for e, v in r["by_event"].items():
        lines.append(f"| event {e}: collisions per 10^6 km | {_ci(v['per_1e6_km'])} | {v['per_1e6_km']['method']} |")
    lines += [f"| near misses per km ({res['near_miss_definition']}) | {_ci(r['near_misses_per_km'])} | "
              f"{r['near_misses_per_km']['method']} |",
              f"| unsafe actions vetoed by the cells (total / per km) | {res['unsafe_actions_vetoed']} / "
              f"{_ci(r['vetoes_per_km'])} | {r['vetoes_per_km']['method']} |", ""]
    for k, d in res["distributions"].items():
        if d:
            q = d["quantiles"]
            lines.append(f"- {k}: p01 {_ci(q['p01'])}, p05 {_ci(q['p05'])}, median {_ci(q['p50'])} ({d['method']}, "
                         f"{d['sample']} scenes with a finite value)")
        else:
            lines.append(f"- {k}: not recorded / no finite values")
    if "importance" in res:
        im = res["importance"]
        lines += ["", f"Importance sampling: effective sample size {_fmt(im['effective_sample_size'])}, "
                  f"variance reduction vs naive {_fmt(im['variance_reduction_vs_naive'])}x; for a 30% relative "
                  f"half-width naive sampling needs {_fmt(im['naive_scenes_for_30pct'])} scenes, importance "
                  f"sampling {_fmt(im['importance_scenes_for_30pct'])} (+ {res['ce_scenes']} CE scenes): "
                  f"{_fmt(im['speedup_vs_naive_at_30pct'])}x fewer."]
    lines += ["", "## Strata", ""]
    for name, s in res["strata"].items():
        lines += [f"**{name}** (post-stratified overall: {_ci(s['post_stratified'])})", "",
                  "| stratum | nominal prob. | scenes | collisions | probability [95%] |", "|---|---|---|---|---|"]
        lines += [f"| {x['stratum']} | {_fmt(x['nominal_prob'])} | {x['scenes']} | {x['collisions']} | {_ci(x)} |"
                  if x["estimate"] is not None else f"| {x['stratum']} | {_fmt(x['nominal_prob'])} | 0 | 0 | - |"
                  for x in s["strata"]]
        lines.append("")
    lines += ["## Collisions (first 20; replay with `jaxdrive simulate --replay DIR --scene SEED`)", ""]
    lines += [f"- scene {c['scene_seed']}: {c['cause']}-caused, weight {_fmt(c['weight'])}, "
              + ", ".join(f"{k}={_fmt(v)}" for k, v in c["params"].items()) for c in res["collision_list"][:20]]
    lines.append("")
    for g in gifs:
        figs.append((f"Replay of scene {Path(g).stem.split('_')[-1]}", Path(g).name))
    for title, f in figs:
        lines += [f"### {title}", "", f"![{title}]({f})", ""]
    return files.write_text(out / "REPORT.md", "\n".join(lines))


# --------------------------------------------------------------------------------------------- replay

def _find_scene(out_dir, seed: int):
    from jaxdrive import files
    from jaxdrive.errors import UsageError
    from jaxdrive.scenarios import dist as sd

    out = Path(out_dir)
    man = out / "manifest.json"
    if not man.is_file():
        raise UsageError(f"--replay: {out} holds no safety campaign (no manifest.json)")
    m = files.read_json_object(man, "--replay")
    dist = sd.from_dict(m["dist"])
    _, stream, index = sd.split_scene_seed(seed)
    phase = "main" if stream == 0 else f"ce{stream}"
    part = out / "parts" / phase / f"chunk_{index // m['chunk']:06d}.parquet"
    if not part.is_file():
        raise UsageError(f"--scene: scene {seed} is not in {out} (no {part.relative_to(out)})")
    params, o, _, seeds = _read_part(part, dist)
    j = np.flatnonzero(seeds == seed)
    if not len(j):
        raise UsageError(f"--scene: scene {seed} is not in {out}")
    j = int(j[0])
    return m, dist, {k: v[j : j + 1] for k, v in params.items()}, {k: v[j] for k, v in o.items()}


def replay_scene(out_dir, seed: int, record: bool = True, check: bool = True):
    """Re-run one listed scene of a campaign exactly: (scene, params, record); params are the stored per-scene
    parameters plus 'stored_outcomes' and (``check``: re-run through the campaign's compiled chunk, the
    bit-identity check) 'replayed_outcomes'."""
    import dataclasses

    import jax

    from jaxdrive import sim
    from jaxdrive.errors import UsageError

    m, dist, params, stored = _find_scene(out_dir, int(seed))
    if m["runner"].get("runner") != "sim":
        raise UsageError("--replay: this campaign did not use the simulator runner (nothing to replay)")
    runner = SimRunner(m.get("policy"), dist, m["seconds"], m["chunk"])
    seeds = np.asarray([int(seed)], np.int64)
    replayed = {k: v[0] for k, v in runner(params, seeds).items()} if check else None  # the campaign's path
    one = jax.tree.map(lambda a: a[0], runner.scenes(params, seeds)[1])
    cfg = dataclasses.replace(runner.cfg, record=bool(record))
    _, rec = runner.simulate(params, seeds, cfg, sim.CHUNK)
    rec = jax.tree.map(lambda a: a[0], rec) if rec is not None else None
    out = {k: v[0] for k, v in params.items()}
    out.update(stored_outcomes=stored, replayed_outcomes=replayed)
    return one, out, rec


# ----------------------------------------------------------------------------------------------- demo

def safety_demo(out_dir: Path, quick: bool) -> dict:
    """The demo's short safety campaign: the trained pi*_1 (trained into out_dir/policy unless present) on the
    random-traffic preset, naive sampling with exact intervals; REPORT.md in out_dir/campaign. Returns the
    campaign result plus the summary keys the demo report tabulates and a one-line summary."""
    from jaxdrive import files, mdp
    from jaxdrive.scenarios import dist as sd

    out = files.check_output_path("out", out_dir, kind="dir")
    pol = out / "policy"
    if not (pol / "q.npz").exists():
        mdp.train("overtaking", out=pol, progress=True)
    scenes, seconds = (64, 20) if quick else (1024, 60)
    camp = out / "campaign"
    res = run_campaign(sd.preset("random-traffic"), camp, policy=pol, scenes=scenes, seconds=seconds,
                       chunk=64 if quick else 256, resume=(camp / "manifest.json").exists())
    p = res["collision_probability"]
    km = res["km_driven"]
    res.update({"scenes_with_collision": res["collisions"], "seconds_per_scene": seconds, "hv_km_driven": km,
                "collision_rate": p["estimate"], "collision_rate_ci95": [p["low"], p["high"]],
                "tv_caused_collisions": int(res["rates"]["by_cause"]["TV"]["per_1e6_km"]["count"]),
                "hv_caused_collisions": int(res["rates"]["by_cause"]["HV"]["per_1e6_km"]["count"]),
                "min_gap_p05": (res["distributions"]["min_gap"] or {}).get("quantiles", {}).get("p05", {})
                .get("estimate"),
                "min_ttc_p05": (res["distributions"]["min_ttc"] or {}).get("quantiles", {}).get("p05", {})
                .get("estimate"),
                "report": str(camp / "REPORT.md")})
    res["summary"] = (f"{res['scenes']} random-traffic scenes (4-15 TVs) x {seconds} s ({km:.0f} HV-km): "
                      f"{res['collisions']} with an HV collision, probability {p['estimate']:.3g} "
                      f"[{p['low']:.3g}, {p['high']:.3g}] (exact Clopper-Pearson 95%); "
                      f"{res['unsafe_actions_vetoed']} unsafe actions vetoed by the cells.")
    return res


def replay_gif(out_dir, seed: int, path, check: bool = True) -> dict:
    """Re-run listed scene ``seed`` of a campaign and write its animated GIF to ``path``; returns the stored
    parameters and outcomes and (``check``) whether the re-run reproduced them bit for bit."""
    from jaxdrive import files, render, scenarios

    path = files.check_output_path("--gif", path, kind="file", suffixes=(".gif",))
    _, params, rec = replay_scene(out_dir, int(seed), record=True, check=check)
    dist = _find_scene(out_dir, int(seed))[1]
    sc = scenarios.get(dist.road, n_vehicles=dist.n_vehicles)
    frames = render.save_gif(path, rec, sc.road, sc.params, every=5)
    stored, replayed = params.pop("stored_outcomes"), params.pop("replayed_outcomes")
    same = None if replayed is None else all(np.array_equal(stored[k], replayed[k]) for k in stored)
    return _clean({"scene_seed": int(seed), "gif": str(path), "frames": frames, "bit_identical": same,
                   "params": {k: _scalar(v) for k, v in params.items()},
                   "outcomes": {k: _scalar(v) for k, v in stored.items()}})


def crash_gifs(out_dir, n: int = 2, seeds=None) -> list[Path]:
    """Animated GIFs out_dir/crash_<seed>.gif of the first ``n`` listed collisions (simulator campaigns)."""
    out = Path(out_dir)
    res = json.loads((out / "result.json").read_text())
    return [Path(replay_gif(out, int(s), out / f"crash_{int(s)}.gif", check=False)["gif"])
            for s in (seeds if seeds is not None else res["collision_seeds"][:n])]
