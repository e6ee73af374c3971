"""Closed-loop tracking (jaxdrive/tracking.py, kernels/control.py rollout): accuracy, breakdown, gradients,
validation, CLI."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import control
from jaxdrive.kernels import vehicle as veh

from jaxdrive import tracking
from jaxdrive.errors import ParameterError
from jaxdrive.paper.tracking import BREAKDOWN_ERROR as BREAKDOWN
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

VP, TP, CP = VehicleParams(), TyreParams(), ControllerParams()
# the full-level runs at 10 and 7 m/s for the breakdown bisection and the one-compile check: one program
SPEEDS = np.array([10.0, 7.0])


@functools.cache
def duration():  # computed when first needed, not at collection (a path design)
    return max(float(tracking.lane_change_path(4.0, 0.01).s_end) / v for v in SPEEDS) + tracking.SETTLE_TIME


def test_fig13_breakdown_located_by_bisection_at_10_and_7_ms():
    """Fig. 13 (docs/model.md §7): tracking breaks down (max |e_cg| > 0.25 m) at kappa_max = 0.065 m^-1 at
    10 m/s and 0.119 m^-1 at 7 m/s, +- 0.001 (docs/performance.md), i.e. 0.85-1.0 x the friction limit mu g / V^2,
    located here by bisection at both speeds (one compiled program: same duration for every call)."""
    speeds = SPEEDS
    limit = np.array([tracking.kappa_limit(v) for v in speeds])
    np.testing.assert_allclose(limit, 0.7 * 9.81 / speeds**2, rtol=1e-12)
    lo, hi = np.array([0.03, 0.05]), np.array([0.12, 0.2])

    def run(kappas):
        res = tracking.track_batch(speeds, kappas, mode="full", record=False, duration=duration())
        assert res["config"].dt <= 1e-3
        return res["metrics"]

    small = run(np.array([0.01, 0.01]))
    assert np.all(small.completed) and np.all(small.max_lateral_error < 0.03) and np.all(small.rms_lateral_error < 0.02)
    np.testing.assert_allclose(small.final_speed, speeds, atol=0.05)
    assert np.all(run(lo).max_lateral_error <= BREAKDOWN) and np.all(run(hi).max_lateral_error > BREAKDOWN)
    while np.max(hi - lo) > 1e-4:
        mid = 0.5 * (lo + hi)
        broken = ~(run(mid).max_lateral_error <= BREAKDOWN)
        lo, hi = np.where(broken, lo, mid), np.where(broken, mid, hi)
    np.testing.assert_allclose(hi, [0.065, 0.119], atol=1e-3)
    assert np.all((hi / limit >= 0.845) & (hi / limit <= 1.0)), hi / limit
    far = run(2.2 * limit)  # a reference needing V^2 kappa beyond mu g: the car never exceeds ~mu g
    assert np.all(far.max_lateral_error > 0.5) and np.all(far.rms_lateral_error > 0.2)
    assert np.all(far.max_lateral_accel < 1.05 * 0.7 * 9.81)


def test_hurwitz_over_cli_speed_range():
    for v in np.linspace(*tracking.SPEED_RANGE, 25):
        G = tracking.ort_feedback_gain(v)
        A, B, _, _ = tracking.lateral_matrices(v)
        assert np.max(np.linalg.eigvals(A + np.outer(B, G)).real) < 0


def test_validation_errors():
    with pytest.raises(ParameterError, match="speed"):
        tracking.ort_feedback_gain(0.0)
    with pytest.raises(ParameterError, match="speed"):
        tracking.track_batch([-3.0], [0.02])
    with pytest.raises(ParameterError, match="Hurwitz"):
        tracking.check_gain([0.0, 0.0, 0.0, 0.0], 10.0)  # open loop: dy integrates
    with pytest.raises(ParameterError, match="Hurwitz"):
        tracking.design_gains([10.0], G=[0.0, 0.0, -1.0, -2.0])
    with pytest.raises(ParameterError, match="preview"):
        VehicleParams(preview=-0.5)
    with pytest.raises(ParameterError, match="kappa_max"):
        tracking.track_batch([10.0], [0.0])
    with pytest.raises(ParameterError, match="lqr_r"):
        ControllerParams(lqr_r=0.0)


def _grad_setup():
    tab = tracking.lane_change_path(4.0, 0.05, n=401)
    tab = control.PathTable(*(jnp.asarray(np.asarray(getattr(tab, f)), jnp.float64) for f in control.PathTable._fields))
    G0 = tracking.ort_feedback_gain(10.0)
    H0 = tracking.feedforward(G0, 10.0)[0]
    x0 = veh.initial_state(10.0, vehicle=VP)

    def rms(G, H):
        gains = control.Gains(jnp.array([10.0]), G[None], jnp.reshape(H, (1,)))
        m, _ = control.lane_change_closed_loop(x0, tab, gains, 10.0, VP, TP, CP, dt=1e-2, n_records=100,
                                               record_every=1, sub_steps=1, mode="rolling", record=False)
        return m.rms_lateral_error

    return rms, jnp.asarray(G0), jnp.asarray(H0)


@pytest.mark.slow  # make test-all
def test_grad_of_rms_error_matches_finite_differences():
    with jax.enable_x64(True):
        rms, G0, H0 = _grad_setup()
        f = jax.jit(rms)
        gG, gH = jax.jit(jax.grad(rms, argnums=(0, 1)))(G0, H0)
        assert np.all(np.isfinite(gG)) and np.isfinite(gH)
        h = 1e-5
        fdH = (f(G0, H0 + h) - f(G0, H0 - h)) / (2 * h)
        np.testing.assert_allclose(gH, fdH, rtol=1e-4, atol=1e-9)
        for i in range(4):
            e = jnp.zeros(4).at[i].set(h)
            fd = (f(G0 + e, H0) - f(G0 - e, H0)) / (2 * h)
            np.testing.assert_allclose(gG[i], fd, rtol=1e-4, atol=1e-9)
        assert abs(float(gH)) > 1e-6  # the gradient is not trivially zero


def test_one_compiled_function_serves_batches_of_speeds_kappas_gains():
    """track_batch's runner (the Fig. 13 bisection's: full level, 10 and 7 m/s, the same duration) holds one
    executable for every batch of speeds, curvatures and gains, the bisection's calls included."""
    cfg = tracking.make_config(duration(), float(SPEEDS.min()), "full", record=False)
    fn = tracking.compiled_runner(cfg, VP, TP, CP)
    for scale, kappas in ((1.0, (0.02, 0.04)), (1.3, (0.06, 0.03))):
        tab = jax.tree.map(lambda *a: jnp.stack(a), *[tracking.lane_change_path(4.0, k) for k in kappas])
        sp = SPEEDS * scale
        gl = [tracking.design_gains([v]) for v in sp]
        gl = [control.Gains(g.v, g.G * scale, g.H) for g in gl]
        m, _ = fn(tracking.initial_states(sp, VP), tab, tracking.stack_gains(gl), jnp.asarray(sp, jnp.float32),
                  VP, TP, CP)
        assert np.all(np.isfinite(np.asarray(m.rms_lateral_error)))
    assert fn.cache_size() == 1


def test_gain_schedule_interpolates_linearly():
    g = control.Gains(jnp.array([5.0, 15.0]), jnp.array([[0.0, 1, 2, 3], [10.0, 11, 12, 13]]), jnp.array([1.0, 3.0]))
    G, H = control.gains_at(g, 7.5)
    np.testing.assert_allclose(G, [2.5, 3.5, 4.5, 5.5], rtol=1e-6)
    np.testing.assert_allclose(H, 1.5, rtol=1e-6)
    G, H = control.gains_at(g, 30.0)  # clamped
    np.testing.assert_allclose(G, [10, 11, 12, 13])


def test_cli_track_json(capsys):
    from jaxdrive.cli import main

    rc = main(["track", "--speed", "10", "--kappa-max", "0.02", "--mode", "rolling", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("max_lateral_error", "rms_lateral_error", "max_steer", "completed", "G", "H"):
        assert k in out
    assert out["completed"] is True and out["max_lateral_error"] < 0.05 and len(out["G"]) == 4
    assert main(["track", "--speed", "0", "--kappa-max", "0.02"]) == 2
    assert main(["track", "--speed", "10", "--kappa-max", "0.02", "--preview", "-1"]) == 2
    assert "must be" in capsys.readouterr().err


@pytest.mark.parametrize("extra, name", [
    (["--preview", "1e30"], "--preview"), (["--preview=-1e-30"], "--preview"),
    (["--width", "1e30"], "--width"), (["--width", "1e-30"], "--width"),
    (["--kappa-max", "1e30"], "--kappa-max"), (["--kappa-max", "1e-30"], "--kappa-max"),
    (["--mode", "full", "--dt", "0.01"], "--dt"), (["--dt", "1e-30"], "--dt"), (["--dt", "nan"], "--dt"),
    (["--plot", ""], "--plot"), (["--plot", "/"], "--plot"), (["--plot", "out.txt"], "--plot"),
    (["--controller", ""], "--controller"), (["--controller", "/no/such/file.json"], "--controller"),
])
def test_cli_track_refuses_bad_values_before_any_work(extra, name, capsys, tmp_path, monkeypatch):
    from jaxdrive.cli import main

    monkeypatch.chdir(tmp_path)
    argv = ["track", "--speed", "10", "--kappa-max", "0.03", "--mode", "rolling"]
    if "--kappa-max" in extra:
        argv = ["track", "--speed", "10", "--mode", "rolling"]
    monkeypatch.setattr(tracking, "track_batch", lambda *a, **k: pytest.fail("ran before validating"))
    assert main(argv + extra) == 2
    err = capsys.readouterr().err
    assert name in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_plot_to_unwritable_place_is_refused(tmp_path):
    from jaxdrive.errors import UsageError
    from jaxdrive.files import check_output_path

    f = tmp_path / "file.png"
    f.write_text("x")
    with pytest.raises(UsageError, match="--plot"):
        check_output_path("--plot", f / "sub.png", kind="file", suffixes=(".png",))  # parent is a file


def test_make_config_refuses_steps_the_mode_cannot_integrate():
    cap = tracking.max_stable_dt(10.0, mode="full")
    assert 1e-3 < cap < 1.2e-3  # |lambda| = R_w^2 B C D f_z / (I_w V) ~ 1.24e3 1/s at 10 m/s, |lambda dt| <= 1.4
    with pytest.raises(ParameterError, match="dt"):
        tracking.make_config(5.0, 10.0, "full", dt=0.01)
    assert tracking.make_config(5.0, 10.0, "full", dt=1e-3).dt == pytest.approx(1e-3)
    with pytest.raises(ParameterError, match="duration"):
        tracking.make_config(1e9, 10.0, "rolling")
    with pytest.raises(ParameterError, match="kappa_max"):  # a 10 km-radius lane change at 1 m/s: > 600 s
        tracking.track_batch([1.0], [1e-4], width=10.0, mode="rolling")
