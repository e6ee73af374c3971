"""Collision records (configuration, fault, impact speeds), wrecks leaving traffic and the HV criticality
metrics (DRAC, required deceleration, headway, PET) against by-hand scenes and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sim_runs

from jaxdrive import road as rd
from jaxdrive import scenarios, sim
from jaxdrive.sim import metrics as sm
from jaxdrive.sim.events import path_index

N = 4
L, W = 4.5, 1.8  # sedan (sim.design.SEDAN)


def _x(rows):
    """(n, 7) states from (X, Y, psi, vx) rows (vy = r = 0)."""
    return jnp.asarray([[v, 0.0, 0.0, 0.0, X, Y, psi] for X, Y, psi, v in rows], jnp.float32)


def _np_overlap(p, q):
    """Oriented boxes (X, Y, psi, length, width) overlap: separating-axis test written out in NumPy."""
    def corners(b):
        X, Y, psi, ln, wd = b
        c, s = np.cos(psi), np.sin(psi)
        loc = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [ln / 2, wd / 2]
        return np.stack([X + loc[:, 0] * c - loc[:, 1] * s, Y + loc[:, 0] * s + loc[:, 1] * c], -1)
    a, b = corners(p), corners(q)
    for psi in (p[2], q[2]):
        for ax in (np.array([np.cos(psi), np.sin(psi)]), np.array([-np.sin(psi), np.cos(psi)])):
            pa, pb = a @ ax, b @ ax
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def test_configuration_by_hand():
    length, width = jnp.full(2, L), jnp.full(2, W)
    # rear-end: 0.5 m longitudinal overlap closing at 8 m/s, full lateral overlap, no lateral motion
    x = _x([(0.0, 0.0, 0.0, 28.0), (L - 0.5, 0.0, 0.0, 20.0)])
    cfg, head = sm.contact_configuration(x, length, width, 0, 1)
    assert int(cfg) == sm.REAR_END and abs(float(head)) < 1e-6
    # side-swipe: side by side, 0.1 m lateral overlap closing at 1 m/s (heading 3 deg), long longitudinal overlap
    x = _x([(0.0, 0.0, 0.0, 25.0), (1.0, W - 0.1, -np.deg2rad(3.0), 25.0)])
    cfg, head = sm.contact_configuration(x, length, width, 0, 1)
    assert int(cfg) == sm.SIDE_SWIPE and np.isclose(float(head), -np.deg2rad(3.0), atol=1e-6)
    # angle: 30 deg relative heading
    x = _x([(0.0, 0.0, 0.0, 25.0), (3.0, 1.0, np.deg2rad(30.0), 20.0)])
    assert int(sm.contact_configuration(x, length, width, 0, 1)[0]) == sm.ANGLE


def test_fault_rule_by_hand():
    s = jnp.asarray([0.0, 4.0])
    hw = jnp.asarray([1.2, 0.7])
    no = jnp.zeros(2, bool)
    never = jnp.full(2, -jnp.inf)
    t = jnp.float32(10.0)
    same = (jnp.asarray([1, 1]), jnp.asarray([1, 1]))  # (lane, target): both in lane 1, no change under way

    def f(cfg, ch, end, lanes=same):
        return int(sm.at_fault(0, 1, cfg, s, ch, end, t, hw, *map(jnp.asarray, lanes)))

    both = jnp.asarray([True, True])
    assert f(sm.REAR_END, no, never) == 0  # plain rear-end: the follower
    assert f(sm.REAR_END, no, jnp.asarray([-jnp.inf, 9.5])) == 1  # leader cut in 0.5 s < 1.2 s before
    assert f(sm.REAR_END, no, jnp.asarray([-jnp.inf, 8.0])) == 0  # 2 s before: the follower's
    assert f(sm.REAR_END, jnp.asarray([False, True]), never, ([1, 0], [1, 1])) == 1  # leader still changing lane
    # both changing: the follower (lane 1) into the leader's lane 0 is its fault; swerving away to lane 2 is not
    assert f(sm.REAR_END, both, never, ([1, 0], [0, 1])) == 0
    assert f(sm.REAR_END, both, never, ([1, 0], [2, 1])) == 1
    assert f(sm.SIDE_SWIPE, jnp.asarray([False, True]), never) == 1  # the one changing lane
    assert f(sm.SIDE_SWIPE, jnp.asarray([True, False]), never) == 0
    # both changing: the leader (lane 0 -> 1) cuts into the follower's lane 1 while the follower swerves to lane
    # 2: the leader's; with the follower swerving back into lane 0 too (a swap), or both converging on lane 1
    # from lanes 0 and 2 (neither enters the other's lane): the follower's
    assert f(sm.SIDE_SWIPE, both, never, ([1, 0], [2, 1])) == 1
    assert f(sm.ANGLE, both, never, ([1, 0], [2, 1])) == 1
    assert f(sm.SIDE_SWIPE, both, never, ([1, 0], [0, 1])) == 0
    assert f(sm.SIDE_SWIPE, both, never, ([2, 0], [1, 1])) == 0
    # a cut-in into lane 1 that ended 0.5 s before counts as moving in: the leader's, the follower swerving away
    assert f(sm.SIDE_SWIPE, jnp.asarray([True, False]), jnp.asarray([-jnp.inf, 9.5]), ([1, 1], [2, 1])) == 1
    assert f(sm.ANGLE, no, never) == 0  # nobody moved in: the follower


def test_criticality_closed_form():
    # HV at 30 m/s, leader at 20 m/s braking at 2 m/s^2, bumper gap 20 m
    s = jnp.asarray([0.0, 20.0 + L])
    v = jnp.asarray([30.0, 20.0])
    length = jnp.full(2, L)
    leader = jnp.asarray([1, -1])
    acc = jnp.asarray([0.0, -2.0])
    drac, req, hw = sm.criticality(s, v, length, leader, acc, jnp.bool_(True))
    assert np.isclose(float(drac), 10.0**2 / (2 * 20.0)) and np.isclose(float(req), 2.5 + 2.0)
    assert np.isclose(float(hw), 20.0 / 30.0)
    # not closing: DRAC undefined (0), headway still defined
    drac, req, hw = sm.criticality(s, jnp.asarray([15.0, 20.0]), length, leader, acc, jnp.bool_(True))
    assert float(drac) == 0.0 and float(req) == 0.0 and np.isclose(float(hw), 20.0 / 15.0)
    # TTC: gap / closing, 0 at contact, never negative
    ttc, ok = sm.time_to_collision(jnp.float32(20.0), True, v, leader)
    assert bool(ok) and np.isclose(float(ttc), 2.0)
    ttc, ok = sm.time_to_collision(jnp.float32(-1.0), True, v, leader)
    assert bool(ok) and float(ttc) == 0.0


def test_pet_by_hand():
    # TV (slot 1) crosses into the HV's lane 12 m bumper gap ahead; HV (follower) at 24 m/s: PET = 0.5 s
    s = jnp.asarray([0.0, 12.0 + L, 200.0])
    v = jnp.asarray([24.0, 20.0, 20.0])
    length = jnp.full(3, L)
    valid = jnp.ones(3, bool)
    lane_now, lane_prev = jnp.asarray([1, 1, 1]), jnp.asarray([1, 0, 1])
    changing, target = jnp.asarray([False, True, False]), jnp.asarray([1, 1, 1])
    pet = sm.post_encroachment(s, v, length, valid, lane_now, lane_prev, changing, target, jnp.bool_(True))
    assert np.isclose(float(pet), 0.5)
    # same vehicles, nobody crossing this block: no PET sample
    pet = sm.post_encroachment(s, v, length, valid, lane_now, lane_now, changing, target, jnp.bool_(True))
    assert np.isinf(float(pet))
    # the HV crosses in behind slot 2 ... and ahead of slot 1 (slot 1 is now the follower at 20 m/s, 12 m back)
    s2 = jnp.asarray([12.0 + L, 0.0, 300.0])
    crossing = jnp.asarray([True, False, False])
    pet = sm.post_encroachment(s2, v, length, valid, lane_now, jnp.asarray([0, 1, 1]), crossing, target,
                               jnp.bool_(True))
    assert np.isclose(float(pet), 12.0 / 20.0)


@pytest.fixture(scope="module")
def world():
    # Fig. 14's road and params (no spawning, no random TV actions); the rear-end scenes run in test_sim's
    # compiled batch (sim_runs.paper_fixed: 20 s, 8 slots)
    p = sim_runs.paper()
    return p["road"], p["params"]


def _state(road, params, rows, lc=None):
    """init_state of [(s, lane, v)] sedans (HV first); ``lc`` = (slot, target lane): that vehicle starts an
    Algorithm-2 lane change (holding its speed, no decisions of its own)."""
    scene = sim.fixed_scene(N, [(s, ln, v, 0) for s, ln, v in rows])
    st = sim.init_state(scene, params, road)
    if lc is not None:
        i, tgt = lc
        at = lambda a, val: a.at[i].set(val)
        st = st._replace(target=at(st.target, tgt), maneuver=at(st.maneuver, sim.RIGHT), timer=at(st.timer, 1e6),
                         lc_k=at(st.lc_k, path_index(st.x[i, 0], params)), lc_s0=at(st.lc_s0, st.lc_s0[i]))
    return st


def _first_overlap(rec, params, a, b):
    """First block where slots a, b overlap (NumPy SAT on the recorded poses), or None."""
    length, width = np.asarray(params.types.length), np.asarray(params.types.width)
    for k in range(rec.t.shape[0]):
        if not (rec.valid[k, a] or rec.wreck[k, a]) or not (rec.valid[k, b] or rec.wreck[k, b]):
            continue
        pa = (*rec.pose[k, a], length[rec.vtype[k, a]], width[rec.vtype[k, a]])
        pb = (*rec.pose[k, b], length[rec.vtype[k, b]], width[rec.vtype[k, b]])
        if _np_overlap(pa, pb):
            return k
    return None


def _run(world, name):
    """(final state, records, params) of sim_runs.FIXED's scene ``name``."""
    st, rec = sim_runs.paper_fixed()[name]
    return st, rec, world[1]


def test_rear_end_scene(world):
    # HV at 30 m/s, 7.5 m behind a stopped car: cannot stop (12 m/s^2 at most), rear-ends it: HV at fault
    st, rec, params = _run(world, "rear-end")
    m = st.metrics
    k = _first_overlap(rec, params, 0, 1)
    assert k is not None and np.isclose(float(m.coll_t), rec.t[k])
    assert (int(m.coll_a), int(m.coll_b)) == (0, 1)
    assert sm.CONFIGURATIONS[int(m.coll_config)] == "rear-end" and int(m.coll_fault) == 0
    assert int(m.hv_caused) == 1 and int(m.tv_caused) == 0
    # impact speeds and delta-v from the recorded speeds at contact (lateral speeds are small on a straight road)
    assert np.isclose(float(m.coll_speed_a), rec.v[k, 0], rtol=2e-2)
    assert np.isclose(float(m.coll_speed_b), rec.v[k, 1], atol=1e-3)
    assert np.isclose(float(m.coll_dv), rec.v[k, 0] - rec.v[k, 1], rtol=2e-2)
    # both stop where they touched and leave traffic; HV metrics stop at the contact block
    assert rec.wreck[k:, :2].all() and not rec.valid[k:, :2].any()
    assert np.allclose(rec.pose[k:, :2], rec.pose[k, :2]) and np.all(rec.v[k + 1:, :2] == 0.0)
    assert int(m.n_samples) == k + 1 and float(m.min_ttc) == 0.0
    assert float(m.peak_decel) > 0.0 and float(m.drac_max) >= 30.0**2 / (2 * 7.5) - 1e-3
    # the third vehicle drives on, untouched (the record at 3 s)
    k3 = int(np.argmin(np.abs(rec.t - 3.0)))
    assert rec.valid[k3, 2] and rec.s[k3, 2] > 150.0 + 3 * 19.0


@pytest.mark.slow  # make test-all: its own compiled rollout; a lane-changing TV's fault stays in the default
# suite through test_side_swipe_scene (one block of sim.metrics.measure) and test_fault_rule_by_hand
def test_cut_in_scene_is_tv_fault(world):
    # a TV 10 m/s slower changes from lane 0 into the HV's lane 3 m ahead of its bumper (lane 2 is taken)
    road, params = world
    cfg = sim.SimConfig(n_vehicles=N, record=True)
    run = jax.jit(lambda st: sim.rollout(jax.random.PRNGKey(0), st, params, road, sim.overtaking_q(road.n_lanes),
                                         cfg, 3))
    st, rec = run(_state(road, params, [(50.0, 1, 26.0), (57.5, 0, 16.0), (50.0, 2, 26.0)], lc=(1, 1)))
    st, rec = jax.tree.map(np.asarray, st), jax.tree.map(np.asarray, rec)
    m = st.metrics
    k = _first_overlap(rec, params, 0, 1)
    assert k is not None and np.isclose(float(m.coll_t), rec.t[k])
    assert int(m.coll_fault) == 1 and int(m.tv_caused) == 1 and int(m.hv_caused) == 0
    assert np.isfinite(float(m.pet_min)) or sm.CONFIGURATIONS[int(m.coll_config)] == "side-swipe"


def test_side_swipe_scene(world):
    # a TV alongside the HV changing into its lane, 0.1 m of lateral overlap, drifting in at 1 m/s: one block
    road, params = world
    st = _state(road, params, [(50.0, 1, 22.0), (51.0, 0, 22.0), (200.0, 2, 20.0)], lc=(1, 1))
    psi = np.deg2rad(-2.6)
    x = st.x.at[1, 5].set(st.x[0, 5] + W - 0.1)
    x = x.at[1, 6].set(psi).at[1, 1].set(0.0).at[1, 0].set(22.0)
    st = st._replace(x=x, t=jnp.float32(2.0))
    s, d, _ = rd.global_to_frenet(road, x[:, 4], x[:, 5])
    length, width = jnp.full(N, L), jnp.full(N, W)
    changing = st.target != st.lane
    out = jax.jit(sm.measure, static_argnums=11)(st, params, road, s, d, length, width, changing, st.lane, st.target,
                                                 jnp.zeros(N, bool), 0.1)
    m = out.metrics
    assert _np_overlap((*np.asarray(x[0, 4:7]), L, W), (*np.asarray(x[1, 4:7]), L, W))
    assert float(m.coll_t) == 2.0 and (int(m.coll_a), int(m.coll_b)) == (0, 1)
    assert sm.CONFIGURATIONS[int(m.coll_config)] == "side-swipe" and int(m.coll_fault) == 1
    assert np.isclose(float(m.coll_dv), 22.0 * np.hypot(1 - np.cos(psi), np.sin(psi)), rtol=1e-4)
    assert int(m.tv_caused) == 1 and int(m.hv_caused) == 0
    assert np.asarray(out.wreck).tolist() == [True, True, False, False]
    assert np.asarray(out.valid).tolist() == [False, False, True, False]
    assert np.all(np.asarray(out.x[:2, :4]) == 0.0)  # stopped


def test_summarize_counts(world):
    st, _, _ = _run(world, "rear-end-2")
    summ = sim.summarize(jax.tree.map(lambda a: a[None], st.metrics))
    agg, per = summ["aggregate"], summ["per_scene"]
    assert agg["collisions_by_configuration"] == {"rear-end": 1, "side-swipe": 0, "angle": 0}
    assert agg["collisions_by_fault"] == {"HV": 1, "TV": 0}
    assert per["configuration"] == ["rear-end"] and per["fault"] == ["HV"] and per["min_ttc"][0] == 0.0


def test_crash_window_frames_and_gif(world, tmp_path):
    from PIL import Image

    from jaxdrive import render
    from jaxdrive.workflows.safety import crash_frames

    road, params = world
    st, rec, _ = _run(world, "rear-end")
    k = _first_overlap(rec, params, 0, 1)
    blocks, frame_dt, marks = crash_frames(rec, st.metrics, None, 0.5)
    assert blocks == [j for j in range(len(rec.t)) if abs(rec.t[j] - rec.t[k]) <= 0.5 + 1e-6]
    assert frame_dt == pytest.approx(0.1) and marks["slots"] == (0, 1)
    assert marks["contact_t"] == pytest.approx(rec.t[k])
    assert marks["delta_v"] == pytest.approx(float(st.metrics.coll_dv))
    n = render.save_gif(tmp_path / "c.gif", rec, road, params, blocks=blocks, cells=False, labels=True, marks=marks,
                        dpi=30)
    assert n == len(blocks) == Image.open(tmp_path / "c.gif").n_frames
    _check_crash_gif(tmp_path / "c.gif", rec, blocks, k, (0, 1))


CONTACT_RGB = np.array([0xE0, 0x00, 0x1B])  # render.CONTACT_COLOUR, written out


def _check_crash_gif(path, rec, blocks, k, slots):
    """A crash GIF of ``blocks`` with first contact at block k between ``slots``: 100 ms per frame for 0.1-s blocks,
    the contact colour (outline and title) on every frame from the contact on and on none before, and both
    vehicles standing still in the records from the contact on."""
    from PIL import Image

    t = np.asarray(rec.t)[blocks]
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-5)  # frame spacing = frame_dt = one block
    assert any(b >= k for b in blocks) and any(b < k for b in blocks)
    im = Image.open(path)
    for i, b in enumerate(blocks):
        im.seek(i)
        assert im.info["duration"] == 100
        rgb = np.asarray(im.convert("RGB"), int)
        red = int((np.abs(rgb - CONTACT_RGB).sum(-1) < 40).sum())
        assert (red > 20) == (b >= k), (b, k, red)
    for j in slots:
        assert rec.wreck[k:, j].all()
        np.testing.assert_array_equal(rec.pose[k:, j], np.broadcast_to(rec.pose[k, j], rec.pose[k:, j].shape))


def test_outcomes_parquet_names_and_tally(world):
    import io

    import pyarrow.parquet as pq

    from jaxdrive.workflows.safety import forensics, metrics_outcomes
    from jaxdrive.workflows.safety.store import table_bytes

    st, rec, _ = _run(world, "rear-end-2")
    m = jax.tree.map(lambda a: np.asarray(a)[None], st.metrics)
    out = metrics_outcomes(m, 3.0)
    assert out["configuration"].tolist() == ["rear-end"] and out["fault"].tolist() == ["HV"]
    assert out["collision_time"][0] == pytest.approx(float(st.metrics.coll_t)) and out["min_ttc"][0] == 0.0
    assert out["peak_decel"][0] > 0.0 and out["other_slot"][0] == 1
    cols = forensics.plain_columns(out)
    assert tuple(cols) == forensics.PARQUET_NAMES
    names = pq.read_table(io.BytesIO(table_bytes({**{f"o_{k}": v for k, v in out.items()}, **cols}))).column_names
    assert set(forensics.PARQUET_NAMES) <= set(names) and "o_configuration" in names
    tally = forensics.CollisionTally()
    tally.update(out)
    tally.update({**out, "collision": np.array([False])})  # a scene without an HV collision counts nothing
    assert tally.result() == {"collisions_by_configuration": {"rear-end": 1, "side-swipe": 0, "angle": 0},
                              "collisions_by_fault": {"HV": 1, "TV": 0}}


def test_failure_map_finds_the_failure_corner(tmp_path):
    from jaxdrive.workflows.safety import crash_report

    rng = np.random.default_rng(0)
    n = 6000
    p = {"a": rng.uniform(0, 1, n), "b": rng.uniform(0, 10, n), "c": rng.uniform(0, 1, n)}
    hit = ((p["a"] < 0.3) & (p["b"] > 7.0)).astype(float)  # collisions only in one corner; c is irrelevant
    w = np.ones(n)
    assert set(crash_report.important_pair(p, hit, w, ["c", "a", "b"])) == {"a", "b"}
    lines = crash_report.failure_map(tmp_path, p, hit, w, ("a", "b"), bins=5)
    prob, level = crash_report.fit_boundary(p["a"], p["b"], hit, w)
    assert level == 0.5 and prob(0.1, 9.0) > 0.5 > prob(0.9, 1.0) and prob(0.5, 9.0) < 0.5 < prob(0.15, 8.5)
    assert (tmp_path / "failure_map.png").is_file()
    rows = [ln for ln in lines if ln.startswith("| [")]
    assert len(rows) == 25
    ea, eb = np.quantile(p["a"], np.linspace(0, 1, 6)), np.quantile(p["b"], np.linspace(0, 1, 6))
    for r in rows:  # each cell's count and collisions against a brute-force count over the same quantile bins
        cells = [c.strip() for c in r.strip("|").split("|")]
        lo_a = float(cells[0][1:].split(",")[0])
        lo_b = float(cells[1][1:].split(",")[0])
        i = int(np.argmin(np.abs(ea[:-1] - lo_a)))
        j = int(np.argmin(np.abs(eb[:-1] - lo_b)))
        ina = (p["a"] >= ea[i]) & ((p["a"] < ea[i + 1]) | (i == 4))
        inb = (p["b"] >= eb[j]) & ((p["b"] < eb[j + 1]) | (j == 4))
        assert int(cells[2]) == int((ina & inb).sum()) and int(cells[3]) == int(hit[ina & inb].sum())


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--replay", "{tmp}/c", "--scene", "1", "--window", "0"], "--window"),
    (["simulate", "--window", "2"], "--window"),
    (["safety", "--scenario", "cut-in", "--out", "{tmp}/o", "--gifs", "-1"], "--gifs"),
    (["safety", "--scenario", "cut-in", "--out", "{tmp}/o", "--export", "101"], "--export"),
])
def test_forensic_flags_exit_2(tmp_path, capsys, argv, needle):
    from jaxdrive import cli

    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "manifest.json").write_text("{}")
    rc = cli.main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err


@pytest.mark.slow
def test_campaign_crash_gif_of_a_real_cut_in(tmp_path):
    """A one-scene real-simulator campaign whose close cut-in collides: its --gifs 1 crash GIF (one batched,
    recorded re-run) shows every block around the contact, marked, with the colliding vehicles stopped."""
    from jaxdrive.scenarios import dist as sd
    from jaxdrive.workflows import safety

    d = sd.from_dict({"name": "cut-in-close", "road": "dense",
                      "parameters": {"n_tvs": 2, "mu": "dry", "event": "cut_in", "tv_frac_idm": 1.0,
                                     "tv_frac_aggressive": 0.0, "cutin_gap": 3.0, "cutin_rel_speed": -9.0,
                                     "event_time": 1.0}})
    res = safety.run(d, tmp_path / "c", scenes=1, seconds=3, chunk=1, progress=False, gifs=1)
    assert res["collisions"] == 1
    seed = res["collision_seeds"][0]
    gif = tmp_path / "c" / f"crash_{seed}.gif"
    assert gif.is_file() and f"crash_{seed}.gif" in (tmp_path / "c" / "REPORT.md").read_text()
    st, rec, _ = safety.replay_records(tmp_path / "c", [seed])
    st, rec = (jax.tree.map(lambda a: a[0], x) for x in (st, rec))
    a, b = int(st.metrics.coll_a), int(st.metrics.coll_b)
    sc = scenarios.get("dense", n_vehicles=d.n_vehicles)
    k = _first_overlap(rec, sc.params, a, b)  # the contact block from the recorded poses (NumPy SAT)
    assert a == 0 and k is not None and np.isclose(float(st.metrics.coll_t), rec.t[k])
    blocks, frame_dt, _ = safety.crash_frames(rec, st.metrics, st.event, safety.WINDOW)
    assert frame_dt == pytest.approx(0.1) and blocks == [j for j in range(len(rec.t))
                                                          if abs(rec.t[j] - rec.t[k]) <= safety.WINDOW + 1e-6]
    from PIL import Image

    assert Image.open(gif).n_frames == len(blocks)
    _check_crash_gif(gif, rec, blocks, k, (a, b))
