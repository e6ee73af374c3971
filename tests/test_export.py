"""Scenario export: OpenSCENARIO (.xosc + .xodr, scenariogeneration) and CommonRoad XML (commonroad-io) parsed back
with the same library; every vehicle's recorded trajectory round-trips (skips cleanly without the libraries)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive import cli, sim
from jaxdrive import road as rd
from jaxdrive.scenarios import export

T = 12


def _record():
    """3 vehicles on a 3-lane road with a left arc: HV, a TV changing lanes, a TV present only from block 4 on."""
    road = rd.make_road(((150.0, 0.0), (200.0, 0.004)), n_lanes=3, lane_width=4.0)
    params = sim.make_params(4.0)
    t = np.arange(T) * 0.1
    s = np.stack([50.0 + 25.0 * t, 60.0 + 20.0 * t, 90.0 + 15.0 * t], -1)
    d = np.stack([np.zeros(T), 4.0 - 4.0 * np.clip(t / 1.0, 0, 1), np.full(T, -4.0)], -1)
    X, Y, th = (np.asarray(a) for a in rd.frenet_to_global(road, jnp.asarray(s), jnp.asarray(d)))
    valid = np.ones((T, 3), bool)
    valid[:4, 2] = False
    rec = sim.Record(pose=np.stack([X, Y, th], -1), s=s, d=d, v=np.tile([25.0, 20.0, 15.0], (T, 1)), valid=valid,
                     vtype=np.tile([0, 0, 1], (T, 1)), signal=np.zeros((T, 3), int), brake=np.zeros((T, 3), bool),
                     hv_bits=np.zeros(T, int), hv_action=np.zeros(T, int), t=t + 0.1, wreck=np.zeros((T, 3), bool))
    return rec, road, params


def test_openscenario_round_trip(tmp_path):
    pytest.importorskip("scenariogeneration")
    rec, road, params = _record()
    res = export.write_openscenario(tmp_path / "s.xosc", rec, road, params,
                                    event={"name": "cut_in", "t": float(rec.t[4]), "slot": 2})
    assert res["vehicles"] == 3 and (tmp_path / "s.xodr").is_file()
    back = export.read_openscenario(tmp_path / "s.xosc")
    assert set(back) == {"hv", "tv1_0", "tv2_0"}
    for name, j, k0 in (("hv", 0, 0), ("tv1_0", 1, 0), ("tv2_0", 2, 4)):
        t, x, y, h = back[name]
        np.testing.assert_allclose(t, rec.t[k0:] - rec.t[0], atol=1e-6)  # scenario time starts at 0
        np.testing.assert_allclose(x, rec.pose[k0:, j, 0], atol=1e-4)
        np.testing.assert_allclose(y, rec.pose[k0:, j, 1], atol=1e-4)
        np.testing.assert_allclose(h, rec.pose[k0:, j, 2], atol=1e-5)
    text = (tmp_path / "s.xosc").read_text()
    assert 'name="cut_in"' in text and "s.xodr" in text  # the event as a storyboard event, the road file
    odr = (tmp_path / "s.xodr").read_text()
    assert odr.count('type="driving"') >= 3 and "<arc" in odr and "<line" in odr


def test_commonroad_round_trip(tmp_path):
    pytest.importorskip("commonroad")
    if not export.commonroad_available():  # installed, but its protobuf modules cannot load in this process
        pytest.skip("commonroad-io does not load beside this protobuf runtime")
    rec, road, params = _record()
    res = export.write_commonroad(tmp_path / "s.xml", rec, road, params)
    assert res["vehicles"] == 3
    back = export.read_commonroad(tmp_path / "s.xml")
    assert sorted(back) == [1, 2, 3]
    for oid, j, k0 in ((1, 0, 0), (2, 1, 0), (3, 2, 4)):
        steps, x, y, h, v = back[oid]
        np.testing.assert_array_equal(steps, np.arange(k0, T))
        np.testing.assert_allclose(x, rec.pose[k0:, j, 0], atol=1e-3)  # 4 decimals in the file
        np.testing.assert_allclose(y, rec.pose[k0:, j, 1], atol=1e-3)
        np.testing.assert_allclose(h, rec.pose[k0:, j, 2], atol=1e-3)
        np.testing.assert_allclose(v, rec.v[k0:, j], atol=1e-3)


def test_tracks_split_a_reused_slot():
    rec, _, params = _record()
    valid = rec.valid.copy()
    valid[6, 1] = False  # slot 1 empty for one block: two vehicles
    tr = export.tracks(rec._replace(valid=valid), params)
    assert [(t["slot"], len(t["t"])) for t in tr] == [(0, T), (1, 6), (1, T - 7), (2, T - 4)]
    assert tr[3]["length"] == float(params.types.length[1])


@pytest.mark.parametrize("argv, needle", [
    (["--scene", "1", "--format", "sumo", "--out", "{tmp}/a.xosc"], "--format"),
    (["--scene", "-1", "--format", "openscenario", "--out", "{tmp}/a.xosc"], "--scene"),
    (["--scene", "1", "--format", "openscenario", "--out", "{tmp}/a.xml"], "--out"),
    (["--scene", "1", "--format", "commonroad", "--out", "{tmp}/a.xml"], "manifest.json"),
])
def test_export_cli_errors_exit_2(tmp_path, capsys, argv, needle):
    rc = cli.main(["export", str(tmp_path), *[a.replace("{tmp}", str(tmp_path)) for a in argv]])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err


@pytest.mark.slow
def test_campaign_scene_export_and_replay(tmp_path, capsys):
    pytest.importorskip("scenariogeneration")
    from jaxdrive.scenarios import dist as sd
    from jaxdrive.workflows import safety

    d = sd.from_dict({"name": "cut-in-early", "description": "an early close cut-in", "road": "dense",
                      "parameters": {"n_tvs": 4, "mu": "dry", "event": "cut_in", "cutin_gap": 3.0,
                                     "cutin_rel_speed": -6.0, "event_time": 1.0}})
    safety.run(d, tmp_path / "c", scenes=2, seconds=4, chunk=2, progress=False, gifs=0)
    seed = int(sd.scene_seed(0, 0, np.arange(2))[0])
    assert cli.main(["export", str(tmp_path / "c"), "--scene", str(seed), "--format", "openscenario", "--out",
                     str(tmp_path / "e.xosc"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    back = export.read_openscenario(tmp_path / "e.xosc")
    assert out["vehicles"] == len(back) and "hv" in back and out["event"]["name"] == "cut_in"
    assert np.isclose(back["hv"][0][-1], 4.0 - 0.1, atol=1e-6)  # 40 blocks, 0.1 s apart
    gif = tmp_path / "r.gif"
    assert cli.main(["simulate", "--replay", str(tmp_path / "c"), "--scene", str(seed), "--gif", str(gif),
                     "--window", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["bit_identical"] is True and res["frame_dt"] == pytest.approx(0.1)
    assert res["frames"] >= 15  # within 1 s of the contact or the cut-in's start, every block


def test_criticality_agrees_with_commonroad_crime(tmp_path):
    """jaxdrive's TTC, bumper gap, time headway, DRAC and required deceleration against commonroad-crime's TTC, HW,
    THW and ALongReq on the exported CommonRoad trajectories of an HV closing in on a slower leader (30 vs 20 m/s,
    40 m apart)."""
    pytest.importorskip("commonroad_crime")
    if not export.commonroad_available():
        pytest.skip("commonroad-io does not load beside this protobuf runtime")
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
        from commonroad_crime.data_structure.configuration import CriMeConfiguration
        from commonroad_crime.measure import HW, THW, TTC
    except (ImportError, TypeError) as e:  # installed, but not loadable beside this protobuf runtime
        pytest.skip(str(e))
    from jaxdrive.sim import metrics as sm

    n = 60
    # bent by -1e-6 1/m: CriMe's ALongReq reads a lanelet orientation of exactly 0 as missing (and returns 0)
    road = rd.make_road(((600.0, -1e-6),), n_lanes=3, lane_width=4.0)
    params = sim.make_params(4.0)
    t = np.arange(n) * 0.1
    s = np.stack([50.0 + 30.0 * t, 94.5 + 20.0 * t], -1)
    d = np.zeros((n, 2))
    X, Y, th = (np.asarray(a) for a in rd.frenet_to_global(road, jnp.asarray(s), jnp.asarray(d)))
    rec = sim.Record(pose=np.stack([X, Y, th], -1), s=s, d=d, v=np.tile([30.0, 20.0], (n, 1)),
                     valid=np.ones((n, 2), bool), vtype=np.zeros((n, 2), int), signal=np.zeros((n, 2), int),
                     brake=np.zeros((n, 2), bool), hv_bits=np.zeros(n, int), hv_action=np.zeros(n, int), t=t,
                     wreck=np.zeros((n, 2), bool))
    export.write_commonroad(tmp_path / "s.xml", rec, road, params)
    scn, _ = CommonRoadFileReader(str(tmp_path / "s.xml")).open(lanelet_assignment=True)
    cfg = CriMeConfiguration()
    cfg.update(ego_id=1, sce=scn)
    length = jnp.full(2, float(params.types.length[0]))
    leader = jnp.asarray([1, -1])
    for k in (0, 5, 10, 20):
        sk, vk = jnp.asarray(s[k]), jnp.asarray(rec.v[k])
        gap, _ = sm.leader_gap(sk, length, leader)
        ttc, ok = sm.time_to_collision(gap, True, vk, leader)
        _, _, hw = sm.criticality(sk, vk, length, leader, jnp.zeros(2), jnp.bool_(True))
        assert bool(ok) and float(ttc) == pytest.approx(TTC(cfg).compute(2, k, verbose=False), abs=0.01)
        assert float(gap) == pytest.approx(HW(cfg).compute(2, k, verbose=False), abs=0.01)
        # CriMe's THW is the first recorded step at which the HV has reached the point: within one step (0.1 s)
        assert 0.0 <= THW(cfg).compute(2, k, verbose=False) - float(hw) <= 0.1 + 1e-6
    # DRAC and the required deceleration against CriMe's ALongReq (Jansson 2005, its mode 1: min(a_lead - v_rel^2 /
    # (2 HW), 0)), with a leader at constant speed and one accelerating at 1 m/s^2 (CriMe takes the accelerations
    # from the trajectory and uses their magnitude, so a braking leader is not comparable)
    from commonroad_crime.measure import ALongReq

    for a_lead in (0.0, 1.0):
        s2 = np.stack([s[:, 0], 94.5 + 20.0 * t + 0.5 * a_lead * t * t], -1)
        v2 = np.stack([np.full(n, 30.0), 20.0 + a_lead * t], -1)
        X, Y, th = (np.asarray(a) for a in rd.frenet_to_global(road, jnp.asarray(s2), jnp.asarray(d)))
        export.write_commonroad(tmp_path / "a.xml", rec._replace(pose=np.stack([X, Y, th], -1), s=s2, v=v2), road,
                                params)
        scn, _ = CommonRoadFileReader(str(tmp_path / "a.xml")).open(lanelet_assignment=True)
        for ob in scn.dynamic_obstacles:  # the export carries no accelerations or lateral speeds
            for x in [ob.initial_state, *ob.prediction.trajectory.state_list]:
                x.acceleration, x.acceleration_y, x.velocity_y = (a_lead if ob.obstacle_id == 2 else 0.0), 0.0, 0.0
        cfg = CriMeConfiguration()
        cfg.update(ego_id=1, sce=scn)
        for k in (5, 10, 20):
            drac, req, _ = sm.criticality(jnp.asarray(s2[k]), jnp.asarray(v2[k]), length, leader,
                                          jnp.asarray([0.0, a_lead]), jnp.bool_(True))
            assert float(req) == pytest.approx(max(float(drac) - a_lead, 0.0), abs=1e-5) and float(req) > 0
            assert float(req) == pytest.approx(-ALongReq(cfg).compute(2, k, verbose=False), abs=0.011)
