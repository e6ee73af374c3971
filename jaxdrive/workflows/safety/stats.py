"""Statistics of a safety campaign: exact binomial (Clopper-Pearson) and Poisson (Garwood) intervals, weighted
quantiles, and the constant-memory ``Accumulator`` of one campaign phase (scene weights w = nominal / proposal
density; 1 for naive sampling): collision probability, rates per 10^6 km / per hour by cause and event,
near misses, histograms, a hash-selected reservoir for quantiles with bootstrap intervals, and strata with a
post-stratified estimate."""

from __future__ import annotations

import math
import statistics

import numpy as np

from jaxdrive.scenarios import dist as sd

Z95 = statistics.NormalDist().inv_cdf(0.975)  # two-sided 95% normal quantile
NEAR_MISS_TTC, NEAR_MISS_GAP = 1.5, 2.0  # [s], [m]
RESERVOIR = 20000  # scenes kept (by a hash of the scene seed) for quantiles and bootstrap intervals
HIST = {"min_ttc": np.linspace(0.0, 30.0, 61), "min_gap": np.linspace(0.0, 100.0, 51),
        "peak_decel": np.linspace(0.0, 12.0, 49)}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion."""
    from scipy.stats import binomtest  # scipy: slow to import

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


def poisson_rate_ci(count: float, exposure: float, level: float = 0.95) -> tuple[float, float]:
    """Exact (Garwood) interval of a Poisson rate count/exposure."""
    from scipy.stats import chi2  # scipy: slow to import

    a = 1 - level
    lo = chi2.ppf(a / 2, 2 * count) / 2 if count > 0 else 0.0
    return float(lo / exposure), float(chi2.ppf(1 - a / 2, 2 * count + 2) / 2 / exposure)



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
        from scipy.stats import bootstrap  # scipy: slow to import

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
