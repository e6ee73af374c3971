"""`jaxdrive simulate --controller` (tuned gains into the simulator's tables) and `--replay DIR --scene SEED`
(re-run a safety campaign's scene), and the early checks of --policy / --replay / --scene."""

import json

import jax
import numpy as np
import pytest

from jaxdrive import cli, scenarios, sim, tracking
from jaxdrive.controller import CONTROLLER_FORMAT
from jaxdrive.errors import ParameterError
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams
from jaxdrive.sim import design


def _write_controller(path, G, H, speeds=design.GAIN_SPEEDS, speed_gain=None):
    d = {"format": CONTROLLER_FORMAT, "version": 1, "speeds": [float(v) for v in speeds],
         "G": np.asarray(G, float).tolist(), "H": np.asarray(H, float).tolist()}
    if speed_gain is not None:
        d["speed_gain"] = speed_gain
    path.write_text(json.dumps(d))
    return path


def _type_vehicle(k):
    t = design.TYPE_TABLE
    g = {n: t[n][k] for n in ("mass", "yaw_inertia", "wheel_inertia", "lf", "lr", "cg_height")}
    return VehicleParams(**g, wheelbase=g["lf"] + g["lr"])


def _heavy_q_gains():
    """A controller designed with a different LQR Q (dy weighted 50x) for the sedan: the 'tuned' file."""
    ctrl = ControllerParams(lqr_q_dy=50.0, lqr_q_dpsi=5.0)
    g = tracking.design_gains(design.GAIN_SPEEDS, _type_vehicle(0), TyreParams(), ctrl)
    return np.asarray(g.G, float), np.asarray(g.H, float)


def test_controller_file_replaces_the_gain_tables(tmp_path):
    G, H = _heavy_q_gains()
    f = _write_controller(tmp_path / "c.json", G, H, speed_gain=0.9)
    base = sim.make_params()
    p = sim.make_params(controller=str(f))
    assert p.gains_G.shape == base.gains_G.shape
    assert not np.allclose(p.gains_G, base.gains_G, atol=1e-3)  # the table changed
    for k in range(3):  # G from the file on the same grid, for every type; H of eq. (33) per type (SciPy solve)
        np.testing.assert_allclose(np.asarray(p.gains_G[k]), G, rtol=1e-6, atol=1e-6)
        veh = _type_vehicle(k)
        for j in (0, 7, len(design.GAIN_SPEEDS) - 1):
            Hk = tracking.feedforward(G[j], float(design.GAIN_SPEEDS[j]), veh, TyreParams())[0]
            np.testing.assert_allclose(float(p.gains_H[k, j]), Hk, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(p.gains_H[0]), H, rtol=1e-4, atol=1e-6)  # design_gains' own H (sedan)
    assert float(p.ctrl.speed_gain) == pytest.approx(0.9)


def test_controller_interpolates_a_coarser_grid(tmp_path):
    G, H = _heavy_q_gains()
    sp = design.GAIN_SPEEDS[::3]
    f = _write_controller(tmp_path / "c.json", G[::3], H[::3], speeds=sp)
    p = sim.make_params(controller=str(f))
    for i in range(4):  # numpy.interp, clamped at the ends
        np.testing.assert_allclose(np.asarray(p.gains_G[1, :, i]), np.interp(design.GAIN_SPEEDS, sp, G[::3, i]),
                                   rtol=1e-6, atol=1e-6)


def test_destabilising_controller_is_refused(tmp_path, capsys):
    G, H = _heavy_q_gains()
    f = _write_controller(tmp_path / "bad.json", -G, H)  # sign-flipped feedback: A + B G not Hurwitz
    A, B, _, _ = tracking.lateral_matrices(20.0, _type_vehicle(0), TyreParams())
    assert np.max(np.linalg.eigvals(A + np.outer(B, -G[9])).real) > 0  # independent check: really unstable
    with pytest.raises(ParameterError, match="controller"):
        sim.make_params(controller=str(f))
    assert cli.main(["simulate", "--controller", str(f), "--seconds", "1", "--json"]) == 2
    assert "controller" in capsys.readouterr().err


@pytest.mark.slow  # ~40 s: compiles the rolling simulator
def test_simulate_with_controller_runs(tmp_path, capsys):
    G, H = _heavy_q_gains()
    f = _write_controller(tmp_path / "c.json", G, H)
    assert cli.main(["simulate", "--controller", str(f), "--seconds", "2", "--vehicles", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["controller"] == str(f)
    assert all(np.isfinite(v) for v in out["aggregate"].values() if isinstance(v, float))
    # timing keys: 1 scene x 4 vehicle slots x 2 s; the run (wall - compile - set-up) gives the reported rate
    sc = scenarios.catalog.get("dense", n_vehicles=4)  # vehicles present: the traced scene's valid slots
    present = int(np.asarray(sim.random_scene(jax.random.PRNGKey(0), 4, sc.params, sc.road).valid).sum())
    assert out["vehicles"] == present and out["vehicle_slots"] == 4
    assert 0 < out["setup_seconds"] and 0 < out["compile_seconds"]
    run_s = out["vehicles"] * out["seconds"] / out["vehicle_seconds_per_s"]
    assert 0 < run_s <= out["wall_seconds"] - out["compile_seconds"] - out["setup_seconds"]


@pytest.mark.parametrize("argv,needle", [
    (["--replay", "{tmp}"], "--scene"),  # --replay requires --scene
    (["--scene", "3"], "--replay"),  # --scene alone
    (["--replay", "{tmp}/missing", "--scene", "1"], "not a folder"),
    (["--replay", "{tmp}/q", "--scene", "1"], "manifest.json"),  # a folder that is no campaign
    (["--replay", "{tmp}/c", "--scene", "-1"], "scene"),
    (["--replay", "{tmp}/c", "--scene", "1", "--gif", "{tmp}/x.png"], "--gif"),
    (["--replay", "{tmp}/c", "--scene", "1", "--gif", "{tmp}"], "--gif"),  # a folder
    (["--replay", "{tmp}/c", "--scene", "1"], "manifest.json"),  # a manifest without the campaign's keys
    (["--replay", "{tmp}/c", "--scene", "1", "--policy", "{tmp}/q.npy"], "--policy"),
    (["--replay", "", "--scene", "1"], "empty"),
    (["--policy", "{tmp}/missing.npz"], "missing.npz"),
    (["--policy", "{tmp}"], "policy"),
    (["--controller", "{tmp}/missing.json"], "missing.json"),
])
def test_flag_errors_exit_2_before_any_work(tmp_path, capsys, monkeypatch, argv, needle):
    (tmp_path / "c").mkdir()
    (tmp_path / "q").mkdir()
    (tmp_path / "c" / "manifest.json").write_text("{}")
    built = []
    monkeypatch.setattr(sim, "make_params", lambda *a, **k: built.append(1))  # no params built before the error
    rc = cli.main(["simulate", *[a.replace("{tmp}", str(tmp_path)) for a in argv]])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert needle in err and "Traceback" not in err
    assert not built


@pytest.mark.slow
def test_replay_reruns_a_campaign_scene_bit_identically(tmp_path, capsys):
    from jaxdrive.scenarios import dist as sd
    from jaxdrive.workflows import safety

    res = safety.run(sd.preset("random-traffic"), tmp_path / "c", scenes=4, seconds=3, chunk=4,
                              progress=False)
    assert res["scenes"] == 4
    seed = int(sd.scene_seed(0, 0, np.arange(4))[2])
    stored = pq_row(tmp_path / "c", seed)
    gif = tmp_path / "s.gif"
    assert cli.main(["simulate", "--replay", str(tmp_path / "c"), "--scene", str(seed), "--gif", str(gif),
                     "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["bit_identical"] is True and out["scene_seed"] == seed
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    for k, v in stored.items():  # the outcomes printed are the campaign's stored row
        if k in out["outcomes"] and isinstance(v, int | float):
            assert out["outcomes"][k] == pytest.approx(v)
    assert cli.main(["simulate", "--replay", str(tmp_path / "c"), "--scene", str(seed), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["bit_identical"] is True
    missing = int(sd.scene_seed(0, 0, np.arange(1000))[999])
    assert cli.main(["simulate", "--replay", str(tmp_path / "c"), "--scene", str(missing)]) == 2


def pq_row(out, seed):
    """The campaign's stored row of scene ``seed``, read with pyarrow (not through jaxdrive.workflows.safety)."""
    import glob

    import pyarrow.parquet as pq

    for f in sorted(glob.glob(str(out / "parts" / "main" / "*.parquet"))):
        t = pq.read_table(f).to_pylist()
        for row in t:
            if int(row.get("scene_seed", row.get("seed", -1))) == seed:
                return row
    raise AssertionError(f"scene {seed} not stored")
