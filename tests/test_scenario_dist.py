import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxdrive.errors import ParameterError, UsageError
from jaxdrive.scenarios import catalog
from jaxdrive.scenarios import dist as sd
from jaxdrive.sim import random_scene, random_scenes

SPEC = {"name": "t", "parameters": {
    "n_tvs": {"dist": "uniform", "low": 3, "high": 9},
    "mu": {"dist": "categorical", "values": ["dry", "wet", 0.3], "probs": [0.5, 0.3, 0.2]},
    "cutin_gap": {"dist": "loguniform", "low": 2, "high": 40},
    "cutin_rel_speed": {"dist": "uniform", "low": -10, "high": 2},
    "brake_decel": {"dist": "beta", "low": 0.2, "high": 1.0, "a": 2.0, "b": 5.0},
    "event": "cut_in"}}


def test_json_and_toml_give_the_same_distribution(tmp_path):
    (tmp_path / "d.json").write_text(json.dumps(SPEC))
    (tmp_path / "d.toml").write_text(
        'name = "t"\n[parameters]\nevent = "cut_in"\n'
        '[parameters.n_tvs]\ndist = "uniform"\nlow = 3\nhigh = 9\n'
        '[parameters.mu]\ndist = "categorical"\nvalues = ["dry", "wet", 0.3]\nprobs = [0.5, 0.3, 0.2]\n'
        '[parameters.cutin_gap]\ndist = "loguniform"\nlow = 2\nhigh = 40\n'
        '[parameters.cutin_rel_speed]\ndist = "uniform"\nlow = -10\nhigh = 2\n'
        '[parameters.brake_decel]\ndist = "beta"\nlow = 0.2\nhigh = 1.0\na = 2.0\nb = 5.0\n')
    a, b = sd.load_spec(tmp_path / "d.json"), sd.load_spec(tmp_path / "d.toml")
    assert a.to_json() == b.to_json()
    assert a.marginals["mu"].values == (0.9, 0.6, 0.3)  # presets resolved
    assert a.marginals["n_tvs"].values == tuple(range(3, 10))


@pytest.mark.parametrize("params,key", [
    ({"density_x": 3}, "density_x"),  # unknown parameter
    ({"mu": {"dist": "categorical", "values": ["dry", "wet"], "probs": [0.5, -0.1]}}, "mu.probs"),  # negative
    ({"cutin_gap": {"dist": "uniform", "low": 5, "high": 5}}, "cutin_gap.high"),  # empty range
    ({"cutin_gap": {"dist": "uniform", "low": "5", "high": 6}}, "cutin_gap.low"),  # wrong type
    ({"mu": "icy"}, "mu"),
    ({"mu": {"dist": "normal", "low": 0.1, "high": 0.5}}, "mu.dist"),
    ({"mu": {"dist": "uniform", "low": 0.1, "high": 0.5, "sigma": 1}}, "mu.sigma"),
    ({"event": "meteor"}, "event"),
    ({"event": {"dist": "uniform", "low": 0, "high": 1}}, "event.dist"),
    ({"n_tvs": 2.5}, "n_tvs"),
    ({"n_tvs": 40}, "n_tvs"),  # more TVs than vehicle slots - 1
    ({"density": 50.0}, "density"),  # more TVs than slots at 16 vehicles
    ({"tv_frac_idm": 0.7, "tv_frac_aggressive": {"dist": "uniform", "low": 0, "high": 0.5}}, "tv_frac_aggressive"),
    ({"idm_T": {"dist": "loguniform", "low": 0, "high": 2}}, "idm_T.low"),
    ({"brake_decel": {"dist": "beta", "low": 0.2, "high": 1.0, "a": -1}}, "brake_decel.a"),
    ({"mu": -0.3}, "mu"),
    ({"mu": True}, "mu"),
])
def test_bad_specs_name_the_key(params, key):
    with pytest.raises(ParameterError) as e:
        sd.from_dict({"parameters": params})
    assert e.value.name == key


def test_bad_top_level_and_files(tmp_path):
    with pytest.raises(ParameterError, match="'roads'"):
        sd.from_dict({"roads": "dense", "parameters": {"n_tvs": 3}})
    with pytest.raises(ParameterError, match="'parameters'"):
        sd.from_dict({"parameters": {}})
    with pytest.raises(ParameterError, match="'road'"):
        sd.from_dict({"road": "moon", "parameters": {"n_tvs": 3}})
    with pytest.raises(ParameterError, match="'name'"):
        sd.from_dict({"name": "", "parameters": {"n_tvs": 3}})
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(UsageError, match="not valid JSON"):
        sd.load_spec(tmp_path / "bad.json")
    (tmp_path / "d.yaml").write_text("a: 1")
    with pytest.raises(UsageError, match=".json or .toml"):
        sd.load_spec(tmp_path / "d.yaml")
    with pytest.raises(UsageError, match="no such file"):
        sd.load_spec(tmp_path / "missing.json")
    with pytest.raises(UsageError):
        sd.load_spec("")


def test_sampling_is_counter_based():
    d = sd.from_dict(SPEC)
    full = d.sample(7, 0, np.arange(1000))
    parts = [d.sample(7, 0, np.arange(a, b)) for a, b in ((0, 1), (1, 333), (333, 1000))]
    for k in full:
        np.testing.assert_array_equal(full[k], np.concatenate([p[k] for p in parts]))
    scattered = d.sample(7, 0, np.array([999, 5, 17]))
    for k in full:
        np.testing.assert_array_equal(scattered[k], full[k][[999, 5, 17]])
    other = d.sample(8, 0, np.arange(1000))
    assert not np.array_equal(other["cutin_gap"], full["cutin_gap"])
    assert not np.array_equal(d.sample(7, 1, np.arange(1000))["cutin_gap"], full["cutin_gap"])
    # adding a parameter to the spec does not change the others' draws
    d2 = sd.from_dict({"parameters": {**SPEC["parameters"], "idm_T": {"dist": "uniform", "low": 1, "high": 2}}})
    np.testing.assert_array_equal(d2.sample(7, 0, np.arange(1000))["cutin_gap"], full["cutin_gap"])


def test_marginals_follow_their_distributions():
    d = sd.from_dict(SPEC)
    n = 20000
    x = d.sample(3, 0, np.arange(n))
    lo, hi = 2.0, 40.0
    assert stats.kstest(x["cutin_gap"], stats.loguniform(lo, hi).cdf).pvalue > 1e-3
    assert stats.kstest(x["cutin_rel_speed"], stats.uniform(-10, 12).cdf).pvalue > 1e-3
    assert stats.kstest(x["brake_decel"], stats.beta(2, 5, loc=0.2, scale=0.8).cdf).pvalue > 1e-3
    counts = np.array([(x["mu"] == v).sum() for v in (0.9, 0.6, 0.3)])
    assert stats.chisquare(counts, n * np.array([0.5, 0.3, 0.2])).pvalue > 1e-3
    ints = np.bincount(x["n_tvs"] - 3, minlength=7)
    assert ints.sum() == n and stats.chisquare(ints).pvalue > 1e-3
    assert x["n_tvs"].dtype == np.int64 and set(x["event"]) == {"cut_in"}
    u = sd.uniforms(0, 0, np.arange(100000), 0)
    assert 0 < u.min() and u.max() < 1 and stats.kstest(u, "uniform").pvalue > 1e-3


def test_log_prob_matches_scipy():
    d = sd.from_dict(SPEC)
    x = d.sample(1, 0, np.arange(500))
    want = (stats.loguniform(2, 40).logpdf(x["cutin_gap"]) + stats.uniform(-10, 12).logpdf(x["cutin_rel_speed"])
            + stats.beta(2, 5, loc=0.2, scale=0.8).logpdf(x["brake_decel"])
            + np.log(np.select([x["mu"] == 0.9, x["mu"] == 0.6], [0.5, 0.3], 0.2)) + np.log(1 / 7))
    np.testing.assert_allclose(d.log_prob(x), want, rtol=1e-10)
    log_beta = sd.Marginal("beta", low=2.0, high=40.0, a=0.7, b=3.0, log=True)
    g = np.geomspace(2.01, 39.9, 50)
    # density of x when log(x) is a scaled Beta: Beta pdf(z) / (x log(hi/lo))
    z = np.log(g / 2) / np.log(20)
    np.testing.assert_allclose(log_beta.log_prob(g), stats.beta(0.7, 3).logpdf(z) - np.log(g * np.log(20)),
                               rtol=1e-10)
    assert np.isneginf(d.marginals["cutin_gap"].log_prob(np.array([1.0, 41.0]))).all()


def test_presets_load_and_the_support_table_is_honoured():
    names = sd.preset_names()
    for n in ("highway-idm", "cut-in", "hard-brake", "wet", "jam", "random-traffic"):
        assert n in names
        sd.preset(n)
    with pytest.raises(ParameterError, match="'scenario'"):
        sd.preset("nope")
    for n in ("random-traffic", "cut-in", "hard-brake", "wet", "jam", "highway-idm"):
        sd.check_supported(sd.preset(n))  # the simulator honours every preset
    with pytest.raises(ParameterError) as e:
        sd.check_supported(sd.from_dict({"parameters": {"n_tvs": 4, "curvature": 0.001}}))
    assert e.value.name == "curvature"
    sd.check_supported(sd.from_dict({"parameters": {"n_tvs": 4, "event": "cut_in", "mu": 0.5}}))
    # what is not honoured yet is refused by the table; flipping entries is all an integration has to do
    sd.check_supported(sd.from_dict({"parameters": {"curvature": 0.001}}), {k: True for k in sd.SCHEMA})
    assert set(sd.SIM_SUPPORT) == set(sd.SCHEMA)
    assert "| mu | - | [0.05, 1.2] | yes |" in sd.schema_table()
    assert "| curvature |" in sd.schema_table() and "| no |" in sd.schema_table()


def test_density_and_scene_seeds():
    # 10 veh/km/lane over the 0.28 km placement window on 5 lanes: 14 vehicles, 13 of them TVs
    np.testing.assert_array_equal(sd.density_to_n_tvs(np.array([10.0, 1.0, 100.0]), 5, 16), [13, 0, 15])
    s = sd.scene_seed(5, 3, np.array([0, 12345]))
    assert [sd.split_scene_seed(x) for x in s] == [(5, 3, 0), (5, 3, 12345)]
    assert len(set(sd.scene_seed(1, 0, np.arange(10)).tolist() + sd.scene_seed(0, 1, np.arange(10)).tolist())) == 20


def test_spec_without_description_round_trips():
    """A spec that gives no description is stored (manifest) and read back (replay) without a refusal."""
    d = sd.from_dict({"parameters": {"density": 10.0}}, "x.json")
    again = sd.from_dict(d.to_json(), "manifest")
    assert again.to_json() == d.to_json() and again.description == ""
    with pytest.raises(ParameterError, match="'description' must be a non-empty string"):
        sd.from_dict({"description": " ", "parameters": {"density": 10.0}}, "x.json")


def _host_vs_traced_scenes(road, n, batch, tries, seed):
    sc = catalog.get(road, n_vehicles=n)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(batch) + seed)
    m = np.random.default_rng(seed).integers(0, n, batch).astype(np.int32)
    old = jax.jit(jax.vmap(lambda k, t: random_scene(k, n, sc.params, sc.road, n_tvs=t, tries=tries)))(keys, m)
    new = random_scenes(keys, n, sc.params, sc.road, m, tries=tries)
    for a, b in zip(old, new):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    assert 0 < np.asarray(new.valid).sum() < batch * n  # some slots placed, some left empty (crowded or not asked)


def test_host_scene_batch_has_the_bits_of_the_traced_scene():
    # the host placement (sim.random_scenes) against jax.vmap of the traced one (sim.random_scene): same bits
    _host_vs_traced_scenes("dense", 12, 96, 2, 5)


@pytest.mark.slow
def test_host_scene_batch_has_the_bits_of_the_traced_scene_large():
    for road, n, batch, seed in (("dense", 32, 2048, 0), ("sparse", 16, 512, 9), ("dense", 64, 256, 3)):
        _host_vs_traced_scenes(road, n, batch, 8, seed)
