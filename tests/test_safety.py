import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from jaxdrive.errors import ParameterError, UsageError
from jaxdrive.scenarios import dist as sd
from jaxdrive.workflows import safety

ROOT = Path(__file__).resolve().parents[1]


def synthetic_dist(p_cut_in):
    return sd.from_dict({"name": "synthetic", "parameters": {
        "cutin_gap": {"dist": "uniform", "low": 1, "high": 80},
        "cutin_rel_speed": {"dist": "uniform", "low": -20, "high": 10},
        "event": {"dist": "categorical", "values": ["none", "cut_in"], "probs": [1 - p_cut_in, p_cut_in]}}})


def true_rate(tau, p_cut_in):
    """P(event = cut_in) * P(gap < tau * closing), gap ~ U(1, 80), closing = -rel ~ U(-10, 20): by quadrature."""
    inner = lambda c: np.clip((tau * c - 1) / 79, 0, 1)
    return p_cut_in * integrate.quad(inner, 1 / tau, 20, limit=200)[0] / 30


@pytest.mark.parametrize("k,n", [(0, 10), (0, 1024), (3, 1000), (50, 100), (1000, 1000), (7, 13)])
def test_clopper_pearson_is_the_beta_quantile_interval(k, n):
    lo, hi = safety.clopper_pearson(k, n)
    want_lo = 0.0 if k == 0 else stats.beta.ppf(0.025, k, n - k + 1)
    want_hi = 1.0 if k == n else stats.beta.ppf(0.975, k + 1, n - k)
    assert lo == pytest.approx(want_lo, abs=1e-9) and hi == pytest.approx(want_hi, abs=1e-9)


@pytest.mark.parametrize("k", [0, 1, 7, 250])
def test_poisson_rate_interval_inverts_the_poisson_cdf(k):
    lo, hi = safety.poisson_rate_ci(k, 10.0)
    up = optimize.brentq(lambda m: stats.poisson.cdf(k, m) - 0.025, 1e-9, 1e4)
    assert hi == pytest.approx(up / 10.0, rel=1e-7)
    if k:
        down = optimize.brentq(lambda m: stats.poisson.sf(k - 1, m) - 0.025, 1e-9, 1e4)
        assert lo == pytest.approx(down / 10.0, rel=1e-7)
    else:
        assert lo == 0.0


def test_weighted_quantile_matches_numpy():
    x = np.random.default_rng(0).normal(size=(3, 101))
    for q in (0.01, 0.3, 0.5, 0.99):
        want = np.quantile(x, q, axis=-1, method="inverted_cdf")
        np.testing.assert_array_equal(safety.weighted_quantile(x, 1.0, q), want)
    # integer weights = repeated samples
    v, w = np.array([3.0, 1.0, 2.0]), np.array([1, 5, 2])
    assert safety.weighted_quantile(v, w, 0.8) == np.quantile(np.repeat(v, w), 0.8, method="inverted_cdf")


def test_naive_campaign_against_the_closed_form(tmp_path):
    tau, pc = 0.5, 0.3
    truth = true_rate(tau, pc)
    res = safety.run(synthetic_dist(pc), tmp_path / "n", runner=safety.SyntheticRunner(tau), scenes=20000,
                              chunk=4000, progress=False, report=False)
    p = res["collision_probability"]
    assert p["method"].startswith("naive") and res["scenes"] == 20000
    assert (p["low"], p["high"]) == safety.clopper_pearson(res["collisions"], 20000)
    assert p["low"] <= truth <= p["high"]
    assert len(res["collision_seeds"]) == res["collisions"]
    # collisions per 10^6 km: exposure is 25 m/s * 60 s = 1.5 km per scene
    r = res["rates"]["collisions_per_1e6_km"]
    assert r["estimate"] == pytest.approx(res["collisions"] / (1.5 * 20000) * 1e6)
    assert res["rates"]["collisions_per_hour"]["estimate"] == pytest.approx(res["collisions"] / (20000 / 60))
    assert res["rates"]["by_cause"]["HV"]["per_1e6_km"]["count"] == 0
    assert res["rates"]["by_event"]["none"]["per_1e6_km"]["count"] == 0
    # strata: the cut-in stratum's rate is truth / P(cut_in); post-stratified interval covers the truth
    ev = res["strata"]["event"]
    cut = [s for s in ev["strata"] if s["stratum"] == "cut_in"][0]
    assert cut["low"] <= truth / pc <= cut["high"]
    ps = ev["post_stratified"]
    assert ps["low"] <= truth <= ps["high"]
    # min-TTC quantiles (cut-ins only have a finite TTC): closed-form check of the median's bootstrap interval
    q = res["distributions"]["min_ttc"]["quantiles"]["p50"]
    assert q["low"] <= q["estimate"] <= q["high"]
    x = safety.SyntheticRunner(tau)(synthetic_dist(pc).sample(0, 0, np.arange(20000)), np.arange(20000))["min_ttc"]
    assert q["estimate"] == pytest.approx(np.quantile(x[np.isfinite(x)], 0.5, method="inverted_cdf"))


# seeds 1 and 2 in make test-all: the same claim on other draws (seed 0 stays in the default suite)
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_importance_estimate_inside_the_naive_interval(tmp_path, seed):
    dist, runner = synthetic_dist(0.3), safety.SyntheticRunner(0.5)
    truth = true_rate(0.5, 0.3)  # ~1e-2
    naive = safety.run(dist, tmp_path / "n", runner=runner, scenes=20000, chunk=5000, seed=seed,
                                progress=False, report=False)["collision_probability"]
    imp = safety.run(dist, tmp_path / "i", runner=runner, scenes=2000, chunk=1000, seed=seed,
                              method="importance", ce_scenes=500, progress=False, report=False)
    e = imp["collision_probability"]["estimate"]
    assert naive["low"] <= e <= naive["high"]
    assert abs(e - truth) < 0.25 * truth
    assert imp["importance"]["variance_reduction_vs_naive"] > 2


def test_interval_coverage_simulation_study():
    """Coverage of the IS normal interval (fixed proposal) and of Clopper-Pearson at nominal 95%."""
    dist, tau = synthetic_dist(0.3), 0.5
    truth = true_rate(tau, 0.3)
    prop = dist.replace(
        cutin_gap=sd.Marginal("beta", low=1.0, high=80.0, a=1.0, b=6.0),
        cutin_rel_speed=sd.Marginal("beta", low=-20.0, high=10.0, a=1.0, b=2.0),
        event=sd.Marginal("categorical", values=("none", "cut_in"), probs=(0.4, 0.6)))
    R, n = 600, 300
    x = prop.sample(11, 0, np.arange(R * n))
    cover_is, cover_cp = 0, 0
    xn = dist.sample(12, 0, np.arange(R * 1000))
    hit_n = safety.SyntheticRunner(tau)(xn, None)["collision"].reshape(R, 1000)
    out = safety.SyntheticRunner(tau)(x, None)
    log_w = dist.log_prob(x) - prop.log_prob(x)
    reliable = 0
    for r in range(R):
        acc = safety.Accumulator(dist)
        sl = slice(r * n, (r + 1) * n)
        acc.update({k: v[sl] for k, v in x.items()}, {k: v[sl] for k, v in out.items()}, log_w[sl], np.arange(n))
        p = acc.probability("importance")
        cover_is += p["low"] is not None and p["low"] <= truth <= p["high"]  # no interval (unreliable): a miss
        reliable += p["reliable"]
        lo, hi = safety.clopper_pearson(int(hit_n[r].sum()), 1000)
        cover_cp += lo <= truth <= hi
    se = np.sqrt(0.95 * 0.05 / R)
    print(f"coverage over {R} replications: IS {cover_is / R:.3f} ({reliable} reliable), Clopper-Pearson "
          f"{cover_cp / R:.3f}")
    # the weights overall are heavy-tailed here (Beta(1, 6) against a uniform gap: k-hat near 1), the collisions'
    # weights are not: the verdict, decided on the integrand, keeps nearly every replication reliable
    assert reliable >= 0.95 * R, reliable
    assert abs(cover_is / R - 0.95) < 4 * se, cover_is / R
    assert cover_cp / R > 0.95 - 3 * se, cover_cp / R


def test_rare_event_importance_needs_100x_fewer_scenes(tmp_path):
    tau, pc = 0.09, 0.05
    truth = true_rate(tau, pc)
    assert truth <= 1e-4
    res = safety.run(synthetic_dist(pc), tmp_path / "r", runner=safety.SyntheticRunner(tau),
                              rel_halfwidth=0.3, method="importance", chunk=500, ce_scenes=500, progress=False)
    p = res["collision_probability"]
    assert res["rel_halfwidth"] <= 0.3
    assert abs(p["estimate"] - truth) < 0.5 * truth
    naive_needed = stats.norm.ppf(0.975) ** 2 * (1 - p["estimate"]) / (p["estimate"] * 0.3**2)
    factor = naive_needed / res["total_scenes"]
    print(f"rare event p={truth:.3g}: IS used {res['total_scenes']} scenes, naive needs {naive_needed:.0f}: "
          f"{factor:.0f}x")
    assert factor >= 100
    rate = res["rates"]["collisions_per_1e6_km"]  # exposure 1.5 km per scene
    assert rate["low"] <= truth / 1.5e-6 <= rate["high"]
    cut = [s for s in res["strata"]["event"]["strata"] if s["stratum"] == "cut_in"][0]
    assert cut["low"] <= truth / pc <= cut["high"]
    assert (tmp_path / "r" / "REPORT.md").is_file() and (tmp_path / "r" / "proposal.png").is_file()


class _Boom:
    def describe(self):
        return {"runner": "boom"}

    def __call__(self, *a):
        raise AssertionError("a scene ran")


def test_bad_input_fails_before_any_scene(tmp_path):
    d = synthetic_dist(0.3)
    run = lambda **kw: safety.run(d, kw.pop("out", tmp_path / "o"), runner=_Boom(), progress=False,
                                           **{"scenes": 10, **kw})
    with pytest.raises(ParameterError, match="'method'"):
        run(method="mcmc")
    with pytest.raises(UsageError, match="exactly one"):
        run(rel_halfwidth=0.3)
    with pytest.raises(ParameterError, match="'rel_halfwidth'"):
        run(scenes=None, rel_halfwidth=-0.1)
    with pytest.raises(ParameterError, match="'scenes'"):
        run(scenes=0)
    with pytest.raises(ParameterError, match="'seconds'"):
        run(seconds=0)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="--out"):
        run(out=tmp_path / "file")
    with pytest.raises(UsageError, match="sampled"):
        safety.run(sd.from_dict({"parameters": {"n_tvs": 3}}), tmp_path / "f", runner=_Boom(), scenes=5,
                            method="importance", progress=False)
    (tmp_path / "q.npy").parent.mkdir(exist_ok=True)
    np.save(tmp_path / "q.npy", np.zeros((3, 320, 4)))
    with pytest.raises(ParameterError, match="'q'"):
        safety.run(sd.preset("random-traffic"), tmp_path / "p", policy=tmp_path / "q.npy", scenes=5)
    with pytest.raises(ParameterError, match="'curvature'"):
        safety.run(sd.from_dict({"parameters": {"n_tvs": 3, "curvature": 0.001}}), tmp_path / "p", scenes=5)
    assert not (tmp_path / "o" / "parts").exists() and not (tmp_path / "p").exists()


def test_cli_errors_exit_2_naming_the_parameter(tmp_path, capsys):
    from jaxdrive import cli

    (tmp_path / "d.json").write_text(json.dumps({"parameters": {"n_tvs": 3, "frobnicate": 1}}))
    assert cli.main(["safety", "--scenario-dist", str(tmp_path / "d.json"), "--out", str(tmp_path / "o")]) == 2
    assert "frobnicate" in capsys.readouterr().err
    (tmp_path / "n.json").write_text(json.dumps({"parameters": {"mu": {"dist": "categorical", "values": ["dry"],
                                                                        "probs": [-1]}}}))
    assert cli.main(["safety", "--scenario-dist", str(tmp_path / "n.json"), "--out", str(tmp_path / "o")]) == 2
    assert "mu.probs" in capsys.readouterr().err
    (tmp_path / "c.json").write_text(json.dumps({"parameters": {"n_tvs": 3, "curvature": 0.001}}))
    assert cli.main(["safety", "--scenario-dist", str(tmp_path / "c.json"), "--out", str(tmp_path / "o")]) == 2
    assert "'curvature'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


_CHILD = """
import sys, time
from jaxdrive.workflows import safety
from jaxdrive.scenarios import dist as sd
sys.path.insert(0, {tests!r})
from test_safety import synthetic_dist
class Slow(safety.SyntheticRunner):
    calls = 0
    def __call__(self, p, s):  # one call per chunk, its part written before the next call
        Slow.calls += 1
        if Slow.calls > 10:  # 6 CE chunks and 4 main parts written: wait here for the parent's SIGKILL
            time.sleep(3600)
        return super().__call__(p, s)
safety.run(synthetic_dist(0.3), {out!r}, runner=Slow(0.5), scenes=6000, chunk=300, method="importance",
                    ce_scenes=600, ce_rounds=3, progress=False, report=False, resume=True)
"""


def test_resume_after_sigkill_gives_identical_results(tmp_path):
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD.format(tests=str(ROOT / "tests"), out=str(out))], env=env)
    main = out / "parts" / "main"
    t0 = time.monotonic()  # a generous bound against a hang (a loaded machine starts the child slowly)
    while time.monotonic() - t0 < 1800 and len(list(main.glob("*.parquet")) if main.exists() else []) < 4:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(main.glob("*.parquet")))
    assert 4 <= done < 20, done  # killed mid-campaign
    kw = dict(runner=safety.SyntheticRunner(0.5), scenes=6000, chunk=300, method="importance", ce_scenes=600,
              ce_rounds=3, progress=False, report=False)
    with pytest.raises(UsageError, match="--resume"):
        safety.run(synthetic_dist(0.3), out, **kw)
    resumed = safety.run(synthetic_dist(0.3), out, resume=True, **kw)
    fresh = safety.run(synthetic_dist(0.3), tmp_path / "fresh", **kw)
    for r in (resumed, fresh):
        for k in ("wall_seconds", "scene_seconds_per_wall_second"):
            r.pop(k)
    assert resumed == fresh
    assert resumed["scenes"] == 6000 and resumed["collisions"] > 0
    with pytest.raises(UsageError, match="different campaign"):
        safety.run(synthetic_dist(0.3), out, resume=True, **{**kw, "scenes": 9000})


@pytest.mark.slow
def test_streaming_memory_is_flat(tmp_path):
    """Peak RSS grows by far less than the per-scene data when scenes grow 20x (chunked, streaming sums)."""
    code = """
import resource, sys
from jaxdrive.workflows import safety
sys.path.insert(0, {tests!r})
from test_safety import synthetic_dist
safety.run(synthetic_dist(0.3), {out!r}, runner=safety.SyntheticRunner(0.5), scenes={n}, chunk=5000,
                    progress=False, report=False)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""
    rss = []
    for n in (5000, 100000):
        r = subprocess.run([sys.executable, "-c", code.format(tests=str(ROOT / "tests"), out=str(tmp_path / str(n)),
                                                                  n=n)],
                           capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=600)
        assert r.returncode == 0, r.stderr
        rss.append(int(r.stdout.split()[-1]) / 1024)
    assert rss[1] - rss[0] < 20, rss  # 95k more scenes x ~30 columns would be > 22 MB if held


@pytest.mark.slow
def test_real_simulator_runner_and_bit_identical_replay(tmp_path):
    import jax

    from jaxdrive import scenarios, sim

    d = sd.preset("random-traffic")
    res = safety.run(d, tmp_path / "c", scenes=8, seconds=3, chunk=8, progress=False)
    assert res["scenes"] == 8 and res["runner"]["runner"] == "sim"
    # independent path: the same scenes through sim directly
    x = d.sample(0, 0, np.arange(8))
    seeds = sd.scene_seed(0, 0, np.arange(8))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(np.arange(8, dtype=np.uint32))
    sc = scenarios.get("dense", n_vehicles=16)
    scenes = jax.vmap(lambda k, m: sim.random_scene(k, 16, sc.params, sc.road, n_tvs=m))(keys, x["n_tvs"])
    st, _ = sim.compiled(sim.SimConfig(n_vehicles=16), 3, True)(keys, scenes, sc.params, sc.road, sim.overtaking_q(5))
    agg = sim.summarize(st.metrics)["aggregate"]
    assert res["collisions"] == sum(1 for c in sim.summarize(st.metrics)["per_scene"]["hv_collisions"] if c > 0)
    assert res["unsafe_actions_vetoed"] == agg["unsafe_actions"]
    one, params, rec = safety.replay_scene(tmp_path / "c", int(seeds[3]))
    assert int(params["n_tvs"]) == int(x["n_tvs"][3])
    for k, v in params["stored_outcomes"].items():
        np.testing.assert_array_equal(v, params["replayed_outcomes"][k])
    assert rec.pose.shape[1] == 16
