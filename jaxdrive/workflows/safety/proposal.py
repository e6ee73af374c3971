"""Cross-entropy importance sampling of a safety campaign (Rubinstein's multilevel method): scene criticality
scores, the weighted-MLE proposal update in the proposal families (Beta on each continuous parameter's unit
interval with floors on its shape and spread, categorical frequencies with a floor of the nominal), the CE
rounds that fit the proposal, and the defensive mixture the estimate samples from (docs/model.md §13)."""

from __future__ import annotations

import math

import numpy as np

from jaxdrive.scenarios.dist import Marginal, uniforms

SPREAD_FLOOR = 0.05  # least standard deviation of a Beta proposal on the unit interval (nominal uniform: 0.29)
SHAPE_FLOOR = 1.0  # least Beta a, b: the density stays finite at both ends (no collapse onto a boundary)
CATEGORY_FLOOR = 0.05  # share of a categorical proposal spread evenly over the categories (none is starved)
COMPONENT_COLUMN = 62  # counter column (scenarios.dist.uniforms) of a scene's mixture-component draw
SPREAD_SHARE = 0.1  # share of the non-nominal scenes drawn from q_S (Mixture), measured in docs/performance.md


def default_score(out: dict) -> np.ndarray:
    """Criticality for CE levels (>= 0 iff collision): -min_gap/10 (finite gaps), 0 on collision."""
    if "score" in out:
        return np.asarray(out["score"], np.float64)
    g = np.asarray(out["min_gap"], np.float64)
    s = -np.where(np.isfinite(g), g, 1e3) / 10.0
    return np.where(out["collision"], 0.0, np.minimum(s, -1e-9))



def fit_proposal(dist, current, params: dict, v: np.ndarray, smoothing: float = 0.7, floor: float = 0.02):
    """Weighted-MLE update of the product proposal (CE step): Beta (moments) on each continuous parameter's
    unit interval, its standard deviation at least SPREAD_FLOOR and a, b at least SHAPE_FLOOR; categorical
    frequencies (mixed with ``floor`` of the nominal and CATEGORY_FLOOR of the uniform, so no category is lost
    or starved of scenes); ``smoothing`` blends with the
    current proposal. ``v``: elite weights (nominal / current likelihood ratio)."""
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
            p = (1 - floor - CATEGORY_FLOOR) * p + floor * np.asarray(nom.probs) + CATEGORY_FLOOR / len(p)
            new[name] = Marginal("categorical", values=nom.values, probs=tuple(float(q) for q in p / p.sum()))
            continue
        z = np.clip(nom.unit(x), 1e-6, 1 - 1e-6)
        m = float((v * z).sum())
        m = min(max(m, 0.05), 0.95)  # with a, b >= 1 this keeps the spread >= about SPREAD_FLOOR
        s2 = max(float((v * (z - m) ** 2).sum()), SPREAD_FLOOR**2)
        common = max(m * (1 - m) / s2 - 1, 1e-3)
        a, b = m * common, (1 - m) * common
        if min(a, b) < SHAPE_FLOOR:  # keep the mean, raise the smaller shape to the floor
            a, b = (SHAPE_FLOOR, SHAPE_FLOOR * (1 - m) / m) if a < b else (SHAPE_FLOOR * m / (1 - m), SHAPE_FLOOR)
            a, b = max(a, SHAPE_FLOOR), max(b, SHAPE_FLOOR)
        a, b = min(a, 500.0), min(b, 500.0)
        a0, b0 = (cur.a, cur.b) if cur.dist == "beta" else (1.0, 1.0)
        a, b = smoothing * a + (1 - smoothing) * a0, smoothing * b + (1 - smoothing) * b0
        log = nom.log or nom.dist == "loguniform"
        new[name] = Marginal("beta", low=nom.low, high=nom.high, a=float(a), b=float(b), log=log)
    return current.replace(**new)


class Mixture:
    """Defensive mixture q = alpha p + beta q_S + (1 - alpha - beta) q_CE of the nominal p, the CE proposal
    q_CE (Hesterberg 1995) and q_S: q_CE's categorical marginals with the nominal's continuous ones, so that a
    continuous fit that vanishes where failures also occur (a Beta with a, b > 1 at the box's edge) is backed by
    the nominal spread at the CE proposal's boosted categories. beta = SPREAD_SHARE (1 - alpha). Scene i's
    component follows its counter uniform (column COMPONENT_COLUMN): below alpha the nominal, then beta q_S, so
    it is a pure function of (seed, stream, i); every weight p / q is at most 1 / alpha."""

    def __init__(self, nominal, ce, alpha: float, spread: float = None):
        self.nominal, self.ce, self.alpha = nominal, ce, float(alpha)
        self.beta = (SPREAD_SHARE if spread is None else float(spread)) * (1.0 - self.alpha)
        self.spread_dist = ce.replace(**{k: m for k, m in nominal.marginals.items()
                                         if m.sampled and m.dist != "categorical"})
        self.marginals, self.name = ce.marginals, ce.name  # the CE component's (figures)

    def _masks(self, seed: int, stream: int, index):
        """(from the nominal, from q_S) per scene, from one draw of the component uniform."""
        u = uniforms(seed, stream, index, COMPONENT_COLUMN)
        return u < self.alpha, (u >= self.alpha) & (u < self.alpha + self.beta)

    def nominal_mask(self, seed: int, stream: int, index) -> np.ndarray:
        return self._masks(seed, stream, index)[0]

    def spread_mask(self, seed: int, stream: int, index) -> np.ndarray:
        return self._masks(seed, stream, index)[1]

    def sample(self, seed: int, stream: int, index) -> dict:
        m, s = self._masks(seed, stream, index)
        a, b = self.nominal.sample(seed, stream, index), self.ce.sample(seed, stream, index)
        c = self.spread_dist.sample(seed, stream, index) if self.beta > 0 else b
        return {k: np.where(m, a[k], np.where(s, c[k], b[k])).astype(a[k].dtype) for k in a}

    def log_prob(self, batch: dict) -> np.ndarray:
        terms = [math.log(self.alpha) + self.nominal.log_prob(batch),
                 math.log1p(-self.alpha - self.beta) + self.ce.log_prob(batch)]
        if self.beta > 0:
            terms.append(math.log(self.beta) + self.spread_dist.log_prob(batch))
        return np.logaddexp.reduce(np.stack(terms), axis=0)

    def to_json(self) -> dict:
        return {**self.ce.to_json(), "defensive": self.alpha, "spread_share": self.beta}


def mixture(dist, ce, alpha: float, spread: float = None):
    """The estimate's proposal: the defensive mixture, or the CE proposal itself when alpha = 0."""
    return Mixture(dist, ce, alpha, spread) if alpha > 0 else ce


def proposal_as_nominal(dist):
    """The nominal distribution written in proposal families (uniform -> Beta(1, 1), log-uniform -> log Beta(1, 1))."""
    m = {k: (Marginal("beta", low=v.low, high=v.high, log=v.dist == "loguniform" or v.log, a=v.a, b=v.b)
             if v.dist in ("uniform", "loguniform") else v) for k, v in dist.marginals.items()}
    return dist.replace(**m)


def cross_entropy(dist, store, ce: dict):
    """Multilevel CE (Rubinstein): rounds of ce['scenes'] scenes (stream r, through ``store.get``); levels =
    (1 - rho) score quantiles capped at 0. Returns (proposal, round log, scenes used, the first round's outcomes:
    scenes of the nominal distribution, for the nominal exposure: (params, outcomes))."""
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
            nominal_out = (params, out)
        if gamma >= 0:
            break
    return proposal, log, used, nominal_out
