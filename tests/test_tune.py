"""Gain tuning (jaxdrive.workflows.tune, `jaxdrive tune`): Riccati vs SciPy, gradients vs central differences in
float64, refusal of destabilising starts, exact resume, no retracing, controller files, spec validation."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from jaxdrive.kernels import riccati
from jaxdrive.kernels import vehicle as veh
from kill_helpers import cli_env, kill_when, run_cli

from jaxdrive import tracking
from jaxdrive.cli import main
from jaxdrive.controller import load_controller
from jaxdrive.errors import ParameterError, UsageError
from jaxdrive.params import TyreParams, VehicleParams
from jaxdrive.workflows import tune

# held-out speeds = training speeds: the held-out-equals-training test shares the compiled graph (problem.graph_key)
TINY = {"train": {"n": 2}, "heldout": {"n": 2, "speed": [8.0, 14.0]}, "duration": 1.0, "segment": 10,
        "table_points": 201, "cma": False, "steps": 3, "checkpoint_every": 1, "eval_every": 2, "parametrisation": "lqr"}


def test_care_gain_matches_scipy():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        gain = jax.jit(riccati.lqr_gain_jnp)
        for v in (3.0, 10.0, 22.0, 38.0):
            A, B, _, _ = tracking.lateral_matrices(v)
            for _ in range(3):
                q = rng.uniform(0.0, 5.0, 4)
                q[2] += 0.1
                r = float(rng.uniform(0.05, 5.0))
                G = np.asarray(gain(jnp.asarray(A), jnp.asarray(B), jnp.diag(jnp.asarray(q)), r))
                np.testing.assert_allclose(G, tracking.lqr_gain(A, B, np.diag(q), r), rtol=1e-7, atol=1e-9)


def test_riccati_gradient_matches_central_differences_of_scipy():
    A, B, _, _ = tracking.lateral_matrices(12.0)
    q0, r0, w = np.array([0.3, 0.2, 1.0, 1.5]), 0.7, np.array([0.3, -1.0, 2.0, 0.5])
    with jax.enable_x64(True):
        f = lambda q, r: jnp.dot(jnp.asarray(w), riccati.lqr_gain_jnp(jnp.asarray(A), jnp.asarray(B), jnp.diag(q), r))
        gq, gr = jax.jit(jax.grad(f, argnums=(0, 1)))(jnp.asarray(q0), jnp.asarray(r0))
    fs = lambda q, r: float(w @ tracking.lqr_gain(A, B, np.diag(q), r))  # SciPy, independent of the JAX solve
    h = 1e-6
    fd_q = [(fs(q0 + h * e, r0) - fs(q0 - h * e, r0)) / (2 * h) for e in np.eye(4)]
    np.testing.assert_allclose(gq, fd_q, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(gr, (fs(q0, r0 + h) - fs(q0, r0 - h)) / (2 * h), rtol=1e-5)
    assert np.max(np.abs(fd_q)) > 1e-3


def test_rk4_scan_is_rk4_soa_steps():
    vehicle, tyre = VehicleParams(), TyreParams()
    s = veh.split_state(jnp.array([12.0, 0.3, 0.2, 12.0 / vehicle.wheel_radius, 1.0, -2.0, 0.4]))
    ui = veh.input_terms(jnp.array([0.05, 150.0]), vehicle)
    for mode in ("rolling", "full"):
        mc = veh.model_constants(vehicle, tyre, mode=mode)
        ref = s
        for _ in range(3):
            ref = veh.rk4_soa(ref, ui, mc, 2e-3, vehicle, tyre, mode=mode)
        got = veh.rk4_scan(s, ui, mc, 2e-3, 3, vehicle, tyre, mode=mode)
        np.testing.assert_allclose(np.array(got), np.array(ref), rtol=1e-6, atol=1e-6)


# make test-all: the workflow runs below compile programs of their own (~50 CPU-s); make test keeps the
# central-difference gradient check, the Riccati and CARE references and the spec checks
WORKFLOW = pytest.mark.slow


def _fd_check(parametrisation, devices=1, **cfg_kw):
    spec = tune.spec_from_dict({**TINY, "parametrisation": parametrisation, "tune_speed_gain": True})
    batch, _ = tune.make_batch(spec.train, spec)
    with jax.enable_x64(True):
        b64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a, batch)
        th = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tune.initial_theta(spec))
        cfg = tune.loop_config(spec, **cfg_kw)  # default: checkpoints per controller step and RK4 stage
        # one compile serves the gradient and the values of the differences
        vg = jax.jit(jax.value_and_grad(lambda t: tune.batch_cost(t, b64, tune.nominal_params(), spec, cfg,
                                                                  devices=devices)[0]))
        f = lambda t: vg(t)[0]
        g = vg(th)[1]
        rng = np.random.default_rng(1)
        d = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), th)
        h = 1e-6
        shift = lambda s: jax.tree.map(lambda a, b: a + s * b, th, d)
        fd = (float(f(shift(h))) - float(f(shift(-h)))) / (2 * h)
        ad = sum(float(jnp.sum(a * b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(d)))
        assert float(f(th)) > 0 and abs(ad) > 1e-8
        np.testing.assert_allclose(ad, fd, rtol=1e-5)
        assert float(jnp.abs(g["k2"])) > 0  # the speed gain is tuned jointly


def test_gradient_matches_central_differences_lqr():
    _fd_check("lqr")


@pytest.mark.slow
@pytest.mark.parametrize("parametrisation", ["gain", "schedule"])
def test_gradient_matches_central_differences(parametrisation):
    _fd_check(parametrisation)


@pytest.mark.slow
@pytest.mark.parametrize("cfg_kw", [dict(remat=True, step_remat=False, stage_remat=False),
                                    dict(remat=False, step_remat=False, stage_remat=False)])
def test_gradient_matches_central_differences_other_checkpointing(cfg_kw):
    _fd_check("lqr", **cfg_kw)


@pytest.mark.slow
def test_gradient_split_over_two_host_devices_matches_central_differences():
    """The batch sharded over 2 host devices (theta replicated, cotangents summed): same check in a child process
    started with 2 XLA host devices."""
    code = ("import jax, test_tune; assert len(jax.local_devices()) == 2; test_tune._fd_check('lqr', devices=2); "
            "print('ok')")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent),
                                                                                  os.environ.get("PYTHONPATH", "")]),
           "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0 and p.stdout.strip().endswith("ok"), p.stderr[-3000:]


@pytest.mark.slow
def test_float32_gradient_agrees_with_float64():
    spec = tune.spec_from_dict({**TINY, "parametrisation": "lqr", "tune_speed_gain": True})
    batch, _ = tune.make_batch(spec.train, spec)
    th = tune.initial_theta(spec)
    cfg = tune.loop_config(spec)
    grad = lambda b, t: jax.grad(lambda t: tune.batch_cost(t, b, tune.nominal_params(), spec, cfg)[0])(t)
    g32 = ravel_pytree(jax.jit(grad)(batch, th))[0]
    with jax.enable_x64(True):
        to64 = lambda a: jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a
        g64 = np.asarray(ravel_pytree(jax.jit(grad)(jax.tree.map(to64, batch), jax.tree.map(to64, th)))[0])
    g32 = np.asarray(g32, float)
    assert np.linalg.norm(g32 - g64) <= 1e-3 * np.linalg.norm(g64)


def test_barrier_is_infinite_past_the_margin_and_zero_far_from_it():
    a = jnp.array([-5.0, -0.6])
    assert float(tune.barrier(a, 0.5, 1.0)) == pytest.approx(np.log(0.1) ** 2)  # only -0.6 is within d0 = 1
    assert float(tune.barrier(jnp.array([-3.0]), 0.5, 1.0)) == 0.0
    assert not np.isfinite(float(tune.barrier(jnp.array([-0.4]), 0.5, 1.0)))


def test_destabilising_start_is_refused(tmp_path, capsys):
    spec = tune.spec_from_dict({**TINY, "parametrisation": "gain", "init_G": [0.0, 0.0, 0.0, 0.0]})
    with pytest.raises(ParameterError, match="destabilising start"):
        tune.run(spec, tmp_path / "a", progress=False)
    # Hurwitz but inside the margin: -sigma = -3 is more than the default LQR gives at 6 m/s
    spec = tune.spec_from_dict({**TINY, "parametrisation": "schedule", "sigma": 5.0})
    with pytest.raises(ParameterError, match="spectral abscissa"):
        tune.run(spec, tmp_path / "b", progress=False)
    p = tmp_path / "s.json"
    p.write_text(json.dumps({**TINY, "parametrisation": "gain", "init_G": [0, 0, -1, -2]}))  # the first graph
    assert main(["tune", str(p), "--out", str(tmp_path / "c")]) == 2
    assert "destabilising" in capsys.readouterr().err


@WORKFLOW
def test_tune_resume_exact_no_retrace_and_controller_file(tmp_path, capsys):
    spec = tune.spec_from_dict(TINY)
    r_full = tune.run(spec, tmp_path / "full", progress=False, figures=False)
    tune.run(spec, tmp_path / "part", steps=2, progress=False, figures=False)
    with pytest.raises(UsageError, match="--resume"):
        tune.run(spec, tmp_path / "part", progress=False, figures=False)
    r_res = tune.run(spec, tmp_path / "part", resume=True, progress=False, figures=False)
    a = json.loads((tmp_path / "full" / "controller.json").read_text())
    b = json.loads((tmp_path / "part" / "controller.json").read_text())
    assert a["G"] == b["G"] and a["speed_gain"] == b["speed_gain"]  # bit-exact resume
    assert r_full["train_cost_after"] == r_res["train_cost_after"]
    assert r_full["grad_traces"] == 1 and tune.compiled(spec).traces["grad"] == 1  # no retrace across runs/steps
    assert r_full["train_cost_after"] < r_full["train_cost_before"]
    assert r_full["min_stability_margin"] > 0
    # the G written equals SciPy's LQR for the tuned weights at each grid speed
    for v, G in zip(a["speeds"], a["G"]):
        A, B, _, _ = tracking.lateral_matrices(v)
        np.testing.assert_allclose(G, tracking.lqr_gain(A, B, np.diag(a["lqr_q"]), a["lqr_r"]), rtol=2e-3,
                                   atol=2e-4)
    # a damaged checkpoint is a clear error naming the file
    (tmp_path / "part" / "checkpoint.npz").write_bytes(b"garbage")
    with pytest.raises(UsageError, match="checkpoint.npz"):
        tune.run(spec, tmp_path / "part", resume=True, progress=False, figures=False)
    # CLI: same graph (only the budget differs), JSON keys, and `track --controller` accepts the file
    sp = tmp_path / "spec.json"
    sp.write_text(json.dumps(TINY))
    capsys.readouterr()
    assert main(["tune", str(sp), "--out", str(tmp_path / "cli"), "--steps", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("train_cost_before", "train_cost_after", "heldout_cost_before", "heldout_cost_after",
              "min_stability_margin", "controller_file"):
        assert k in out
    cf = load_controller(out["controller_file"])
    assert cf.G.shape == (6, 4) and cf.speed_gain > 0
    assert main(["track", "--speed", "10", "--kappa-max", "0.03", "--mode", "rolling", "--json", "--controller",
                 out["controller_file"]]) == 0
    tr = json.loads(capsys.readouterr().out)
    assert tr["completed"] and tr["max_lateral_error"] < 0.05


@WORKFLOW
def test_resume_refuses_a_changed_spec_and_starts_afresh_where_nothing_was_written(tmp_path, capsys):
    spec = tune.spec_from_dict(TINY)
    r_full = tune.run(spec, tmp_path / "full", progress=False, figures=False)
    r_fresh = tune.run(spec, tmp_path / "fresh", resume=True, progress=False, figures=False)  # nothing to resume
    a = json.loads((tmp_path / "full" / "controller.json").read_text())
    b = json.loads((tmp_path / "fresh" / "controller.json").read_text())
    assert a["G"] == b["G"] and r_full["train_cost_after"] == r_fresh["train_cost_after"]
    f = tmp_path / "s.json"
    f.write_text(json.dumps({**TINY, "train": {"n": 3}, "sigma": 0.25}))  # same path, new content
    assert main(["tune", str(f), "--out", str(tmp_path / "full"), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "train.n: stored 2, given 3" in err and "sigma: stored 0.5, given 0.25" in err
    assert "Traceback" not in err


def test_resume_reads_a_key_the_stored_spec_lacks_as_its_default():
    # a run stored before TuneSpec had beyond_peak (and a distribution field) resumes under the defaults; a
    # value other than the default is named with both values; a key this version does not know is refused
    spec = tune.spec_from_dict({"parametrisation": "lqr"})
    stored = json.loads(json.dumps(tune.spec_json(spec)))
    assert tune.resume_changes(stored, spec) == []
    del stored["beyond_peak"], stored["heldout"]["mu"]
    assert tune.resume_changes({**stored, "steps": 7}, spec) == []
    other = dataclasses.replace(spec, beyond_peak="saturate",
                                heldout=dataclasses.replace(spec.heldout, mu=(0.5, 0.9)))
    assert tune.resume_changes(stored, other) == ['beyond_peak: stored "literal", given "saturate"',
                                                  "heldout.mu: stored [0.55, 0.85], given [0.5, 0.9]"]
    assert tune.resume_changes({**stored, "future_key": 1}, spec) == ["future_key: stored 1, given (absent)"]


@WORKFLOW
def test_heldout_numbers_by_value_and_cma_es_baseline(tmp_path):
    """Held-out distribution = training distribution: every held-out number equals its training twin; the CMA-ES
    baseline's best parameters, evaluated again on the (identical) held-out batch, give its recorded best."""
    pytest.importorskip("evosax")
    d = tune.TuneSpec().train
    same = {"n": 2, "seed": d.seed, **{k: list(getattr(d, k)) for k in ("speed", "kappa_frac", "lateral_error",
                                                                      "heading_error", "mu")}}
    spec = tune.spec_from_dict({**TINY, "heldout": same, "cma": True, "baseline_seconds": 0.5})
    r = tune.run(spec, tmp_path / "o", progress=False, figures=False)
    assert r["heldout_cost_before"] == r["train_cost_before"] and r["heldout_cost_after"] == r["train_cost_after"]
    assert r["heldout_completed_after"] == r["train_completed_after"]
    assert r["train_cost_after"] < r["train_cost_before"]
    cma = json.loads((tmp_path / "o" / "cma.json").read_text())
    assert cma["generations"] >= 1 and cma["lane_changes"] == cma["generations"] * spec.cma_popsize * 2
    assert all(b <= a for a, b in zip(cma["best"], cma["best"][1:]))  # best so far never rises
    assert cma["best"][0] == pytest.approx(r["train_cost_before"], rel=1e-6)  # generation 0 is the start
    assert r["cma_final_cost"] == cma["best"][-1] <= cma["best"][0]
    assert r["cma_heldout_cost"] == pytest.approx(r["cma_final_cost"], rel=1e-6)


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_equals_an_uninterrupted_run(tmp_path):
    """SIGKILL `jaxdrive tune` before anything is written, after a checkpoint, and at a random moment, resuming each
    time; the controller file, the costs and the loss history equal an uninterrupted run's bit for bit."""
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({**TINY, "steps": 8}))
    env = cli_env(tmp_path / "xla")
    run_cli(["tune", str(spec), "--out", str(tmp_path / "ref")], env)
    out = tmp_path / "k"
    argv = ["tune", str(spec), "--out", str(out), "--resume"]
    ck = out / "checkpoint.npz"
    step = lambda: int(np.load(ck)["step"]) if ck.exists() else 0
    rng = np.random.default_rng(0)
    killed = [kill_when(argv, env, lambda: True, delay=float(rng.uniform(0.0, 0.5))),  # while importing
              kill_when(argv, env, lambda: step() >= 2),
              kill_when(argv, env, lambda: step() >= 4, delay=float(rng.uniform(0.0, 1.0)))]
    assert killed[0]
    run_cli(argv, env)
    ref, got = (json.loads((d / "controller.json").read_text()) for d in (tmp_path / "ref", out))
    assert {k: v for k, v in ref.items() if k != "stability_margin"} == \
        {k: v for k, v in got.items() if k != "stability_margin"}
    ref, got = (json.loads((d / "result.json").read_text()) for d in (tmp_path / "ref", out))
    for k in ("train_cost_before", "train_cost_after", "heldout_cost_before", "heldout_cost_after",
              "min_stability_margin", "heldout_max_lateral_error_after"):
        assert ref[k] == got[k], k
    ref, got = (json.loads((d / "history.json").read_text()) for d in (tmp_path / "ref", out))
    for k in ("step", "loss", "heldout_step", "heldout", "backtracks"):
        assert ref[k] == got[k], k


def test_load_controller_errors(tmp_path):
    good = {"format": "jaxdrive-controller", "version": 1, "speeds": [8.0, 12.0], "G": [[-1, 0, 1, 2]] * 2,
            "H": [0.1, 0.2], "speed_gain": 1.0}
    p = tmp_path / "c.json"
    p.write_text(json.dumps(good))
    cf = load_controller(p)
    G, H = cf.schedule([6.0, 10.0, 14.0])
    np.testing.assert_allclose(G[1], [-1, 0, 1, 2])
    assert np.all(np.isfinite(H)) and H.shape == (3,)
    for bad in ({**good, "format": "x"}, {**good, "G": [[1, 2, 3]] * 2}, {**good, "speeds": [12.0, 8.0]},
                {**good, "H": ["a", 1]}, {**good, "speed_gain": -1.0}, [1, 2]):
        p.write_text(json.dumps(bad))
        with pytest.raises((UsageError, ParameterError)):
            load_controller(p)
    p.write_text("{not json")
    with pytest.raises(UsageError, match="c.json"):
        load_controller(p)
    with pytest.raises(UsageError):
        load_controller("")


def test_spec_validation_and_toml(tmp_path):
    for bad, err in (({"nope": 1}, UsageError), ({"train": {"speed": [14, 8]}}, ParameterError),
                     ({"train": {"n": 10**30}}, ParameterError), ({"optimiser": [{"name": "no_such_opt"}]}, UsageError),
                     ({"optimiser": [{"name": "adam"}]}, UsageError), ({"dt": 0.02}, ParameterError),
                     ({"mode": "full", "dt": 5e-3}, ParameterError), ({"parametrisation": "pid"}, ParameterError),
                     ({"objective": {"lateral": float("nan")}}, ParameterError), ({"steps": -1}, ParameterError),
                     ({"train": {"mu": [0.0, 0.5]}}, ParameterError), ({"grid": [10, 8]}, ParameterError),
                     ({"beyond_peak": "clamp"}, ParameterError)):
        with pytest.raises(err):
            tune.spec_from_dict(bad)
    p = tmp_path / "s.toml"
    p.write_text('parametrisation = "schedule"\nsteps = 7\n[train]\nspeed = [9, 12]\n'
                 '[[optimiser]]\nname = "sgd"\nlearning_rate = 0.01\n')
    s = tune.load_spec(p)
    assert s.parametrisation == "schedule" and s.steps == 7 and s.train.speed == (9.0, 12.0)
    assert s.optimiser == (("sgd", (("learning_rate", 0.01),)),)
    (tmp_path / "bad.toml").write_text("steps = [")
    with pytest.raises(UsageError, match="bad.toml"):
        tune.load_spec(tmp_path / "bad.toml")


@pytest.mark.slow  # make test-all: two more closed-loop programs
def test_beyond_peak_saturate_changes_only_runs_past_the_tyre_peak():
    """docs/model.md §3 / §12: "saturate" holds mu at its peak past the peak slip, so a lane change well inside
    the friction limit costs the same bits with either tyre, and one at 1.5x the friction limit does not."""
    def costs(beyond, kappa_frac):
        spec = tune.spec_from_dict({**TINY, "beyond_peak": beyond, "train": {"n": 2, "kappa_frac": kappa_frac,
                                                                             "mu": 0.4}})
        batch, _ = tune.make_batch(spec.train, spec)
        return np.asarray(tune.compiled(spec).value(tune.initial_theta(spec), batch)[1]["costs"])

    np.testing.assert_array_equal(costs("literal", 0.1), costs("saturate", 0.1))
    lit, sat = costs("literal", 1.5), costs("saturate", 1.5)
    assert np.all(np.isfinite(lit)) and np.all(np.isfinite(sat)) and np.all(lit != sat)


def test_cases_do_not_depend_on_batch_size():
    d = tune.TuneSpec().train
    a = tune.sample_cases(dataclasses.replace(d, n=3))
    b = tune.sample_cases(dataclasses.replace(d, n=9))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k][:3])
    assert np.all((b["speed"] >= 8) & (b["speed"] <= 14))
    np.testing.assert_allclose(b["kappa"], b["kappa_frac"] * b["mu"] * 9.81 / b["speed"] ** 2)
