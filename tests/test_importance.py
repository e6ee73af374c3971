"""Importance sampling that cannot fool its user: weight diagnostics against SciPy, the defensive mixture, a
two-mode failure region a single-mode cross-entropy proposal misses, reliability verdicts and resume."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy import integrate, stats
from test_safety import ROOT, _Boom, synthetic_dist

from jaxdrive.errors import UsageError
from jaxdrive.scenarios import dist as sd
from jaxdrive.workflows import safety
from jaxdrive.workflows.safety import proposal as prop
from jaxdrive.workflows.safety import weights
from jaxdrive.workflows.safety.store import Store


@pytest.mark.parametrize("k", [0.2, 0.5, 0.9])
def test_gpd_fit_agrees_with_scipy_maximum_likelihood(k):
    x = stats.genpareto.rvs(k, scale=2.0, size=4000, random_state=np.random.default_rng(int(k * 10)))
    k_hat, sigma = weights.gpd_fit(x)
    k_mle, _, s_mle = stats.genpareto.fit(x, floc=0)
    assert abs(k_hat - k_mle) < 0.03, (k_hat, k_mle)
    assert abs(sigma / s_mle - 1) < 0.05
    assert abs(k_hat - k) < 4 * (1 + k) / np.sqrt(len(x))  # asymptotic sd of the MLE: (1 + k) / sqrt(n)


@pytest.mark.parametrize("index,want", [(1.25, 0.8), (4.0, 0.25)])
def test_pareto_khat_of_pareto_weights(index, want):
    """Weights with a Pareto tail P(w > t) ~ t^-index have k = 1 / index; only the kept largest are needed."""
    n = 100_000
    w = stats.pareto.rvs(index, size=n, random_state=np.random.default_rng(3))
    keep = weights.Largest()
    for part in np.array_split(w, 7):
        keep.add(part)
    assert len(keep.v) == weights.TOP and np.array_equal(keep.v, np.sort(w)[-weights.TOP:])
    kh = weights.pareto_khat(keep.v, n)
    assert abs(kh - want) < 0.1, kh
    assert weights.pareto_khat(np.random.default_rng(4).uniform(size=n), n) < 0  # bounded: negative shape
    assert weights.pareto_khat(w[:20], 20) is None  # a tail of 4 weights: no fit


def test_largest_is_ascending_below_its_size():
    """Fewer values than it keeps: all of them, ascending, so [-1] is the largest whatever the arrival order."""
    keep = weights.Largest(size=10)
    keep.add([3.0, 9.0])
    keep.add([1.0, 5.0])
    assert keep.v.tolist() == [1.0, 3.0, 5.0, 9.0]


def test_bernstein_interval_covers_bounded_means():
    """Distribution-free: at least 95% coverage for a rare, bounded variable where the normal interval fails."""
    rng = np.random.default_rng(5)
    b, p, n, R = 5.0, 0.004, 400, 4000
    x = b * (rng.uniform(size=(R, n)) < p)
    m, v = x.mean(1), x.var(1, ddof=1)
    cover = np.mean([lo <= b * p <= hi for lo, hi in (weights.bernstein_interval(a, s, n, b) for a, s in zip(m, v))])
    normal = np.mean(np.abs(m - b * p) <= 1.96 * np.sqrt(v / n))
    assert cover >= 0.95 and normal < 0.9, (cover, normal)


def test_defensive_mixture_sampling_and_weights():
    d = synthetic_dist(0.3)
    q = d.replace(cutin_gap=sd.Marginal("beta", low=1.0, high=80.0, a=1.0, b=30.0),
                  event=sd.Marginal("categorical", values=("none", "cut_in"), probs=(0.02, 0.98)))
    mix = prop.Mixture(d, q, 0.2)
    beta = prop.SPREAD_SHARE * 0.8  # q_S's share: SPREAD_SHARE of the non-nominal scenes
    idx = np.arange(40_000)
    x = mix.sample(7, 0, idx)
    m, s = mix.nominal_mask(7, 0, idx), mix.spread_mask(7, 0, idx)
    assert not np.any(m & s)
    for share, mask in ((0.2, m), (beta, s)):
        assert abs(mask.mean() - share) < 4 * np.sqrt(share * (1 - share) / len(idx))
    # q_S: q's categorical marginals, the nominal's continuous ones
    q_s = d.replace(event=q.marginals["event"])
    for k in d.names:  # each scene is its component's own draw
        np.testing.assert_array_equal(x[k][m], d.sample(7, 0, idx)[k][m])
        np.testing.assert_array_equal(x[k][s], q_s.sample(7, 0, idx)[k][s])
        np.testing.assert_array_equal(x[k][~m & ~s], q.sample(7, 0, idx)[k][~m & ~s])
    # the density in closed form: alpha p + beta q_S + (1 - alpha - beta) q
    dens = 0.2 * np.exp(d.log_prob(x)) + beta * np.exp(q_s.log_prob(x)) + (0.8 - beta) * np.exp(q.log_prob(x))
    np.testing.assert_allclose(mix.log_prob(x), np.log(dens), rtol=1e-12, atol=1e-12)
    log_w = d.log_prob(x) - mix.log_prob(x)
    assert log_w.max() <= np.log(5) + 1e-12
    # the gap's marginal is the mixture of the three marginals (KS against the closed-form CDF)
    cdf = lambda g: (0.2 + beta) * (g - 1) / 79 + (0.8 - beta) * stats.beta.cdf((g - 1) / 79, 1.0, 30.0)
    assert stats.kstest(x["cutin_gap"], cdf).pvalue > 1e-3
    # the event: nominal share 0.3 (synthetic_dist) in the nominal scenes, q's 0.98 in the others
    cut = np.mean(x["event"][~m] == "cut_in")
    assert abs(cut - 0.98) < 4 * np.sqrt(0.98 * 0.02 / np.sum(~m))
    assert prop.mixture(d, q, 0.0) is q
    assert prop.Mixture(d, q, 0.2, spread=0.0).beta == 0.0


def test_cross_entropy_proposal_keeps_its_spread():
    d = synthetic_dist(0.3)
    z = np.full(400, 1e-4)  # every elite at the same corner
    params = {"cutin_gap": d.marginals["cutin_gap"].from_unit(z), "cutin_rel_speed": np.full(400, -20.0),
              "event": np.full(400, "cut_in", object)}
    q = prop.proposal_as_nominal(d)
    for _ in range(20):
        q = prop.fit_proposal(d, q, params, np.ones(400))
    for k in ("cutin_gap", "cutin_rel_speed"):
        m = q.marginals[k]
        assert m.a >= 1 and m.b >= 1
        assert np.sqrt(m.a * m.b / ((m.a + m.b) ** 2 * (m.a + m.b + 1))) > 0.045


class TwoCorners:
    """Two separate dangerous corners: A, gap < tau * closing speed (small gap, fast closing), with a graded
    criticality score; B, gap > 80 - 79 beta and relative speed > 10 - 30 beta (a box of nominal probability
    beta^2, score flat outside it), which a single-mode cross-entropy proposal drawn to A misses."""

    def __init__(self, tau=0.3, beta=0.08):
        self.tau, self.beta = tau, beta

    def describe(self):
        return {"runner": "two-corners", "tau": self.tau, "beta": self.beta}

    def truth(self):
        a = integrate.quad(lambda c: np.clip((self.tau * c - 1) / 79, 0, 1), 1 / self.tau, 20)[0] / 30
        return a, self.beta**2

    def __call__(self, p, seeds):
        g, rel = np.asarray(p["cutin_gap"], float), np.asarray(p["cutin_rel_speed"], float)
        c = -rel
        coll = (g < self.tau * c) | ((g > 80 - 79 * self.beta) & (rel > 10 - 30 * self.beta))
        n = len(g)
        return {"collision": coll, "n_collisions": coll.astype(np.int64), "cause": np.where(coll, 2, 0).astype(np.int8),
                "min_ttc": np.where(c > 0, g / np.maximum(c, 1e-9), np.inf),
                "min_gap": np.maximum(g - self.tau * np.maximum(c, 0), 0.0), "distance": np.full(n, 1500.0),
                "duration": np.full(n, 60.0), "vetoes": np.zeros(n, np.int64),
                "score": np.where(coll, 0.0, np.minimum((self.tau * c - g) / 10.0, -1e-9))}


TWO = sd.from_dict({"name": "two-corners", "parameters": {"cutin_gap": {"dist": "uniform", "low": 1, "high": 80},
                                                          "cutin_rel_speed": {"dist": "uniform", "low": -20,
                                                                              "high": 10}}})


def test_two_corner_failure_region_collapse_is_flagged_and_the_mixture_covers(tmp_path):
    run = TwoCorners()
    pa, pb = run.truth()
    truth = pa + pb
    store = Store(tmp_path, TWO, run, 0, 1000, False)
    q, log, _, (nom_params, nom_out) = prop.cross_entropy(TWO, store, {"rounds": 6, "scenes": 1000, "rho": 0.1,
                                                                         "smoothing": 0.7})
    # single mode: the fitted proposal puts almost no mass on corner B
    gq, rq = q.marginals["cutin_gap"], q.marginals["cutin_rel_speed"]
    q_b = stats.beta.sf(1 - run.beta, gq.a, gq.b) * stats.beta.sf(1 - run.beta, rq.a, rq.b)
    assert q_b < 1e-3 * pb, q_b
    hit = np.asarray(nom_out["collision"], bool)
    ph = {k: v[hit] for k, v in nom_params.items()}
    R, n = 50, 8000
    cover, flagged, low_mean = {}, {}, 0
    for alpha in (0.0, 0.2):
        mix = prop.mixture(TWO, q, alpha)
        x = mix.sample(5, 0, np.arange(R * n))
        out = run(x, None)
        log_w = TWO.log_prob(x) - mix.log_prob(x)
        cover[alpha] = flagged[alpha] = 0
        for r in range(R):
            sl = slice(r * n, (r + 1) * n)
            acc = safety.Accumulator(TWO, defensive=alpha)
            acc.set_nominal_collisions(TWO.log_prob(ph) - mix.log_prob(ph), len(hit))
            acc.update({k: v[sl] for k, v in x.items()}, {k: v[sl] for k, v in out.items()}, log_w[sl], np.arange(n))
            p = acc.probability("importance")
            cover[alpha] += p["low"] is not None and p["low"] <= truth <= p["high"]
            flagged[alpha] += not p["reliable"]
            if alpha == 0:  # the collapsed proposal: its normal interval would miss corner B's share
                d = p["diagnostics"]
                low_mean += not d["mean_weight_covers_1"] and bool(d["warnings"])
                assert any("missed failure mode" in w for w in d["unreliable_reasons"])
                assert p["low"] is None and "UNRELIABLE" in p["method"]
    print(f"two corners p = {pa:.3g} + {pb:.3g}: coverage {cover}, flagged unreliable {flagged} of {R}, "
          f"mean weight below 1 in {low_mean}")
    assert flagged[0.0] == R and cover[0.0] == 0 and low_mean >= R // 2
    assert cover[0.2] >= 0.9 * R


def test_rel_halfwidth_never_stops_on_an_unreliable_estimate(tmp_path):
    kw = dict(runner=TwoCorners(), rel_halfwidth=0.3, max_scenes=2000, chunk=500, method="importance",
              ce_scenes=1000, progress=False)
    res = safety.run(TWO, tmp_path / "u", defensive=0.0, **kw)
    p = res["collision_probability"]
    assert res["scenes"] == 2000 and res["collisions"] >= 10 and not p["reliable"]
    assert p["warning"].startswith("unreliable") and p["low"] is None and p["high"] is None
    assert res["importance"]["variance_reduction_vs_naive"] is None
    assert "UNRELIABLE" in (tmp_path / "u" / "REPORT.md").read_text()
    # the same campaign with the default defensive mixture: a conservative interval that covers the truth
    res = safety.run(TWO, tmp_path / "d", report=False, **kw)
    p = res["collision_probability"]
    assert p["low"] <= sum(TwoCorners().truth()) <= p["high"]


def test_importance_secondary_rates_come_from_nominal_scenes(tmp_path):
    d = synthetic_dist(0.3)
    res = safety.run(d, tmp_path / "r", runner=safety.SyntheticRunner(0.5), scenes=3000, chunk=1000,
                     method="importance", ce_scenes=1000, ce_rounds=3, defensive=0.2, progress=False, report=False)
    mask = prop.Mixture(d, d, 0.2).nominal_mask(0, 0, np.arange(3000))
    assert res["importance"]["nominal_scenes"] == 1000 + mask.sum()
    nm = res["rates"]["near_misses_per_km"]
    assert nm["nominal_scenes"] == 1000 + mask.sum() and "nominal" in nm["method"]
    # independent count: near misses among the first CE round (stream 1, nominal) and the defensive share
    run = safety.SyntheticRunner(0.5)
    x1, x0 = d.sample(0, 1, np.arange(1000)), d.sample(0, 0, np.arange(3000))
    near = lambda o: int(np.sum(((o["min_ttc"] < 1.5) | (o["min_gap"] < 2.0)) & ~o["collision"]))
    o0 = run(x0, None)
    want = near(run(x1, None)) + near({k: v[mask] for k, v in o0.items()})
    assert nm["nominal_count"] == want
    assert nm["estimate"] == pytest.approx(want / (1.5 * (1000 + mask.sum())))
    none = res["rates"]["by_event"]["none"]["per_1e6_km"]  # never a collision: 0 with an upper bound, not [0, 0]
    assert none["estimate"] == 0 and none["high"] > 0


_KILL_CHILD = """
import sys, time
from jaxdrive.workflows import safety
sys.path.insert(0, {tests!r})
from test_safety import synthetic_dist
class Slow(safety.SyntheticRunner):
    calls = 0
    def __call__(self, p, s):  # one call per chunk, its part written before the next call
        Slow.calls += 1
        if Slow.calls > 1:  # the first CE part written: wait here for the parent's SIGKILL
            time.sleep(3600)
        return super().__call__(p, s)
safety.run(synthetic_dist(0.3), {out!r}, runner=Slow(0.5), scenes=3000, chunk=300, method="importance",
           ce_scenes=600, ce_rounds=4, progress=False, report=False, resume=True, defensive=0.15)
"""


def test_resume_after_sigkill_in_the_cross_entropy_rounds(tmp_path):
    out = tmp_path / "killed"
    code = _KILL_CHILD.format(tests=str(ROOT / "tests"), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(ROOT)})
    t0 = time.monotonic()  # a generous bound against a hang (a loaded machine starts the child slowly)
    while time.monotonic() - t0 < 1800 and not list((out / "parts").glob("ce*/*.parquet")):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list((out / "parts").glob("ce*/*.parquet")) and not (out / "parts" / "main").exists()
    kw = dict(runner=safety.SyntheticRunner(0.5), scenes=3000, chunk=300, method="importance", ce_scenes=600,
              ce_rounds=4, progress=False, report=False, defensive=0.15)
    resumed = safety.run(synthetic_dist(0.3), out, resume=True, **kw)
    fresh = safety.run(synthetic_dist(0.3), tmp_path / "fresh", **kw)
    for r in (resumed, fresh):
        for k in ("wall_seconds", "scene_seconds_per_wall_second"):
            r.pop(k)
    assert resumed == fresh and "diagnostics" in resumed["collision_probability"]
    assert resumed["importance"]["defensive"] == 0.15


def test_resume_refuses_changed_arguments_and_policy_content(tmp_path):
    d = synthetic_dist(0.3)
    pol = tmp_path / "q.npy"
    np.save(pol, np.zeros((3, 320, 5)))
    out = tmp_path / "c"
    kw = dict(runner=_Boom(), scenes=10, policy=pol, progress=False, report=False)
    with pytest.raises(AssertionError, match="a scene ran"):  # the manifest is written, then the first scene
        safety.run(d, out, **kw)
    with pytest.raises(UsageError, match="min_collisions: stored 10, given 12"):
        safety.run(d, out, resume=True, min_collisions=12, **kw)
    moved = tmp_path / "moved.npy"
    moved.write_bytes(pol.read_bytes())
    with pytest.raises(AssertionError, match="a scene ran"):  # same content elsewhere: accepted
        safety.run(d, out, resume=True, **{**kw, "policy": moved})
    np.save(pol, np.ones((3, 320, 5)))
    with pytest.raises(UsageError, match=r'policy_sha256: stored "[0-9a-f]{64}", given "[0-9a-f]{64}"'):
        safety.run(d, out, resume=True, **kw)
    with pytest.raises(UsageError, match='method: stored "naive", given "importance"'):
        safety.run(d, out, resume=True, **{**kw, "method": "importance"})


def test_cli_refuses_bad_defensive_and_min_collisions(tmp_path, capsys):
    from jaxdrive import cli

    for flag, bad, want in (("--defensive", "1.5", "[0, 1)"), ("--defensive", "-0.1", "[0, 1)"),
                            ("--min-collisions", "0", "[1, 1000000]")):
        argv = ["safety", "--scenario", "cut-in", "--out", str(tmp_path / "o"), "--method", "importance", flag, bad]
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert flag in err and want in err, err
    assert not (tmp_path / "o").exists()
