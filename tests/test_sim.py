"""Continuous simulator: Fig. 14 stories, dense-traffic safety, jit/vmap bit parity, determinism, no re-tracing,
explicit HV actions and the safety veto, per-scene params, dynamic cells by hand, and clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sim_runs import SECS, B, N, paper, paper_fixed

from jaxdrive import road as rd
from jaxdrive import scenarios, sim
from jaxdrive.errors import ParameterError
from jaxdrive.sim.events import lane_neighbours
from jaxdrive.sim.metrics import time_to_collision
from jaxdrive.sim.physics import physics


@pytest.fixture(scope="module")
def setup():
    # Fig. 14's straight 3-lane road: one static road and one compiled batch for every test here, shared with
    # test_forensics (sim_runs)
    p = paper()
    road = p["road"]
    dense_params = sim.make_params(road.lane_width)  # spawning, random TVs
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(B))
    dense = jax.jit(jax.vmap(lambda k: sim.random_scene(k, N, dense_params, road)))(keys)
    return dict(fig_a=p["fig_a"], fig_b=p["fig_b"], road=road, q=p["q"], cfg=p["cfg"], f=p["f"],
                dense_params=dense_params, keys=keys, dense=dense)


def _tile(scene, n):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), scene)


@pytest.fixture(scope="module")
def fig_runs():
    # both Fig. 14 scenes (key 0) in one batch with test_forensics' scenes (sim_runs.paper_fixed)
    runs = paper_fixed()
    out = {}
    for name, scenario in (("fig_a", "fig14-overtake"), ("fig_b", "fig14-brake")):
        out[name], out[name + "_rec"] = runs[scenario]
    return out


@pytest.fixture(scope="module")
def dense_run(setup):
    st, _ = setup["f"](setup["keys"], setup["dense"], setup["dense_params"], setup["road"], setup["q"])
    return st


def _frenet(road, st):
    s, d, _ = rd.global_to_frenet(road, jnp.asarray(st.x[:, 4]), jnp.asarray(st.x[:, 5]))
    return np.asarray(s), np.asarray(d)


def test_fig14_overtake_passes_both_trucks(setup, fig_runs):
    st = fig_runs["fig_a"]
    m = st.metrics
    assert int(m.collisions) == 0 and int(m.lane_changes) == 0
    s, d = _frenet(setup["road"], st)
    assert s[0] > s[1] + 50 and s[0] > s[2] + 50  # both trucks (slots 1, 2) well behind
    assert abs(st.x[0, 0] - float(setup["fig_a"].params.hv_v_max)) < 0.3  # settled at its high speed
    assert abs(d[0]) < 0.05  # kept its lane


def test_fig14_brake_left_accelerate_keep_gap(setup, fig_runs):
    st = fig_runs["fig_b"]
    m = st.metrics
    road = setup["road"]
    s, d = _frenet(road, st)
    assert int(m.collisions) == 0
    assert int(m.lane_changes) == 1 and int(st.lane[0]) == 0  # one change, to the left lane
    assert s[0] > s[1] + 20  # passed the yellow TV (slot 1)
    assert int(st.leader[0]) == 3  # now following the newly detected TV (slot 3)
    gap = s[3] - s[0] - 4.5
    v_hv, v_lead = st.x[0, 0], st.x[3, 0]
    assert float(m.min_gap) >= float(setup["fig_b"].params.standstill_gap)
    assert v_hv < 26.0 and abs(v_hv - v_lead) < 3.5  # braked down from ~30 m/s to the leader's speed
    assert gap > 0.6 * (2.0 + 1.2 * v_hv)  # near the desired gap of eq. (22), not tailgating
    # docs/performance.md: "keeps >= 24 m gap behind the new front TV" (sedans, bumper gap s3 - s0 - 4.5),
    # read from the 0.1-s records while both are in the left lane; min_gap (any front vehicle) is >= 24 m too
    rec = fig_runs["fig_b_rec"]
    lanes = np.asarray(rd.lane_of(road, jnp.asarray(rec.d)))
    behind = (lanes[:, 0] == 0) & (lanes[:, 3] == 0)
    assert behind.sum() > 100  # most of the run
    assert np.min(rec.s[behind, 3] - rec.s[behind, 0] - 4.5) >= 24.0
    assert float(m.min_gap) >= 24.0
    assert float(m.distance) > 20.0 * SECS  # it accelerated (started at 20 m/s)


def test_dense_traffic_no_tv_caused_collisions(setup, dense_run):
    m = jax.tree.map(np.asarray, dense_run.metrics)
    seeds = np.arange(B)
    bad_tv = seeds[m.tv_caused > 0].tolist()
    bad_hv = seeds[m.hv_caused > 0].tolist()
    assert bad_tv == [], f"TV-caused collisions in scenes {bad_tv}"
    assert bad_hv == [], f"HV-caused collisions in scenes {bad_hv}"  # the cells + gap control guarantee 0
    assert int(m.collisions.sum()) == 0
    assert int(m.off_road.sum()) == 0 and int(m.lane_departures.sum()) == 0
    assert int(m.tv_lane_changes.sum()) > 0  # the traffic was actually moving around
    assert np.all(np.isfinite(np.asarray(dense_run.x)))


@pytest.mark.slow  # make test-all: its own compiled program; batch-position independence stays below
def test_jit_and_jit_vmap_agree_and_no_retrace(setup, dense_run):
    g = sim.compiled(setup["cfg"], SECS, False)
    i = 3
    scene = jax.tree.map(lambda a: a[i], setup["dense"])
    st1, _ = g(setup["keys"][i], scene, setup["dense_params"], setup["road"], setup["q"])
    # same key => the same bits whatever the batch size (the README's determinism claim)
    for a, b in zip(jax.tree.leaves(st1), jax.tree.leaves(jax.tree.map(lambda a: a[i], dense_run))):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # the batched function served fig14 and dense params (value-only changes) with one trace
    assert setup["f"].cache_size() == 1


def test_scene_result_independent_of_its_batch_position_and_key_dependent(setup, dense_run):
    # the same (key, scene) pairs in reversed batch order give each scene the same bits; another key differs
    rev = lambda t: jax.tree.map(lambda a: a[::-1], t)
    st, _ = setup["f"](setup["keys"][::-1], rev(setup["dense"]), setup["dense_params"], setup["road"], setup["q"])
    for a, b in zip(jax.tree.leaves(rev(st)), jax.tree.leaves(dense_run)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    keys2 = jax.vmap(jax.random.PRNGKey)(jnp.arange(B) + 1000)
    st2, _ = setup["f"](keys2, setup["dense"], setup["dense_params"], setup["road"], setup["q"])
    assert not np.array_equal(np.asarray(st2.x), np.asarray(dense_run.x))


def test_occupancy_by_hand():
    # ego lane 1 at s=0, v=20, headway 1.2, length 4.5 -> L = 28.5; rows: front (14.25, 42.75), middle, back
    s = jnp.asarray([0.0, 30.0, 2.0, -30.0, 100.0])
    v = jnp.asarray([20.0, 20.0, 20.0, 20.0, 20.0])
    length = jnp.full(5, 4.5)
    headway = jnp.asarray([1.2, 0.7, 0.7, 0.7, 0.7])
    lanes = jnp.asarray([[1, 1, 1], [1, 1, 1], [0, 0, 0], [2, 2, 2], [0, 0, 0]])
    valid = jnp.ones(5, bool)
    b = int(sim.occupancy(0, s, v, length, headway, lanes, jnp.zeros(5), valid, 3, 1, 1.0))
    names = [n for k, n in enumerate(("FL", "FC", "FR", "L", "R", "BL", "BC", "BR")) if (b >> (7 - k)) & 1]
    assert names == ["FC", "L", "BR"]  # slot 4 (100 m ahead) is outside the 3x3 block
    # a faster TV far behind in lane 2 reaches into BR / R through |dV| dt (eq. 4)
    v2 = v.at[3].set(40.0)
    b2 = int(sim.occupancy(0, s, v2, length, headway, lanes, jnp.zeros(5), valid, 3, 1, 1.0))
    assert (b2 >> 3) & 1 == 1  # R


@pytest.mark.slow  # make test-all: its own compiled program; the envs' tests step through it
def test_step_with_action_executes_or_vetoes(setup):
    # Fig. 14 row 2: slow TV ahead in lane 1, a truck beside in lane 2 (right blocked), left lane free
    sc = setup["fig_b"]
    st0 = sim.init_state(sc.make_scene(None), sc.params, setup["road"])
    q0 = jnp.zeros((3, 320, 5))
    step = jax.jit(lambda st, a: sim.step_with_action(st, jax.random.PRNGKey(0), sc.params, setup["road"], q0,
                                                      setup["cfg"], a)[:2])
    st_r, ex_r = step(st0, sim.RIGHT)
    assert int(ex_r) == sim.MAINTAIN and int(st_r.metrics.unsafe_actions) == 1 and int(st_r.target[0]) == 1
    st_l, ex_l = step(st0, sim.LEFT)
    assert int(ex_l) == sim.LEFT and int(st_l.metrics.unsafe_actions) == 0 and int(st_l.target[0]) == 0
    assert int(st_l.metrics.lane_changes) == 1
    st_b, ex_b = step(st0, sim.BRAKE)
    assert int(ex_b) == sim.BRAKE and float(st_b.x[0, 0]) < float(st0.x[0, 0]) - 1.0
    _, ex_bad = step(st0, 7)  # outside 0..4: vetoed like an unsafe action
    assert int(ex_bad) == sim.MAINTAIN
    assert step._cache_size() == 1  # the action is traced: one compile for every action


@pytest.mark.slow  # make test-all: its own compiled program
def test_per_scene_params_match_separate_runs(setup, fig_runs):
    sc = setup["fig_a"]
    p_lo = sc.params.replace(hv_v_max=24.0)
    scene = _tile(sc.make_scene(None), 2)
    f = sim.compiled(setup["cfg"], SECS, True, batched_params=True)
    st, _ = f(setup["keys"][:2], scene, sim.stack_params([sc.params, p_lo]), setup["road"], setup["q"])
    # scene 0 ran with the shared params in fig_runs (batch of B): the same bits
    assert np.array_equal(np.asarray(st.x[0]), fig_runs["fig_a"].x)
    assert abs(float(st.x[1, 0, 0]) - 24.0) < 0.3  # scene 1 followed its own set-point cap


def test_errors():
    for bad in (lambda: sim.make_params(4.0).replace(hv_headway="abc"),
                lambda: sim.make_params(4.0).replace(no_such_field=1.0),
                lambda: sim.make_params(tv_probs=(np.inf, 1, 1, 1, 1)),
                lambda: sim.make_params(bogus=1.0)):
        with pytest.raises(ParameterError) as e:
            bad()
        assert any(k in str(e.value) for k in ("hv_headway", "no_such_field", "tv_probs", "bogus"))
    with pytest.raises(ParameterError, match="n_vehicles"):
        sim.SimConfig(n_vehicles=float("nan"))
    with pytest.raises(ParameterError, match="dt"):
        sim.SimConfig(dt=float("nan"))
    assert sim.SimConfig(mode="full").dt == sim.default_dt("full") == 0.001
    with pytest.raises(ParameterError):
        sim.SimConfig(dt=0.05)
    with pytest.raises(ParameterError):
        sim.SimConfig(mode="full", dt=0.01)
    with pytest.raises(ParameterError):
        sim.SimConfig(mode="bogus")
    with pytest.raises(ParameterError):
        sim.SimConfig(block_period=0.015)
    # IDM / MOBIL decisions: by default the longest whole number of blocks up to 0.2 s dividing the decision period
    assert (sim.SimConfig().mobil_period, sim.SimConfig().blocks_per_mobil) == (0.2, 2)
    assert sim.SimConfig(block_period=0.05).blocks_per_mobil == 4
    assert sim.SimConfig(block_period=0.25).mobil_period == 0.25  # no multiple of 0.25 s is <= 0.2 s
    assert sim.SimConfig(block_period=0.1, decision_period=0.5).mobil_period == 0.1  # 2 blocks do not divide 5
    assert sim.SimConfig(mobil_period=0.5).blocks_per_mobil == 5
    for bad in (0.0, -0.1, 0.15, 0.3, 2.0, float("nan"), "0.2"):
        with pytest.raises(ParameterError, match="mobil_period"):
            sim.SimConfig(mobil_period=bad)
    with pytest.raises(ParameterError):
        sim.make_params(kappa_margin=1.5)
    with pytest.raises(ParameterError):
        sim.make_params(spawn_min=300.0)
    with pytest.raises(ParameterError):
        scenarios.get("no-such-scenario")
    with pytest.raises(ParameterError):
        sim.check_q(np.zeros((3, 320, 4)))
    with pytest.raises(ParameterError):
        sim.check_q(np.full((3, 320, 5), np.nan))


def test_cli_errors(tmp_path, capsys):
    from jaxdrive.cli import main

    assert main(["simulate", "--scenario", "nope"]) == 2
    assert "scenario" in capsys.readouterr().err
    assert main(["simulate", "--policy", str(tmp_path / "missing")]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"not a numpy file")
    assert main(["simulate", "--policy", str(bad)]) == 2
    assert "cannot read policy" in capsys.readouterr().err
    wrong = tmp_path / "wrong.npy"
    np.save(wrong, np.zeros((3, 10, 5)))
    assert main(["simulate", "--policy", str(wrong)]) == 2
    assert main(["simulate", "--scenes", "0"]) == 2
    assert main(["simulate", "--seconds", "-3"]) == 2
    for flags, word in ((["--gif", ""], "--gif"), (["--gif", str(tmp_path)], "directory"),
                        (["--gif", str(tmp_path / "a.png")], ".gif"), (["--png", str(tmp_path / "a.gif")], ".png"),
                        (["--png", "/proc/x.png"], "--png"), (["--seed", str(10**30)], "seed"),
                        (["--scenes", str(10**30)], "scenes"), (["--dt", "nan"], "dt"),
                        (["--mode", "full", "--dt", "0.005"], "dt"), (["--vehicles", "1"], "vehicles")):
        assert main(["simulate", *flags]) == 2, flags
        assert word in capsys.readouterr().err, flags


@pytest.mark.slow
def test_dense_traffic_1000_scenes_60s():
    sc = scenarios.get("dense", n_vehicles=16)
    q = sim.overtaking_q(sc.road.n_lanes)
    f = sim.compiled(sim.SimConfig(n_vehicles=16), 60, True)
    seeds = np.arange(1000)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    scenes = jax.jit(jax.vmap(sc.make_scene))(keys)
    tot = None
    for lo in range(0, 1000, 250):
        st, _ = f(keys[lo:lo + 250], jax.tree.map(lambda a, lo=lo: a[lo:lo + 250], scenes), sc.params, sc.road, q)
        m = jax.tree.map(np.asarray, st.metrics)
        tot = m if tot is None else jax.tree.map(lambda a, b: np.concatenate([a, b]), tot, m)
    assert seeds[tot.tv_caused > 0].tolist() == []
    assert seeds[tot.hv_caused > 0].tolist() == [], "HV-caused collisions"


def test_time_to_collision_by_hand():
    """TTC = bumper gap / closing speed (HV, slot 0, behind its leader slot 1); 0 once the boxes touch or
    overlap (never negative); undefined (invalid) when not closing in or without a leader."""
    v = jnp.array([25.0, 20.0])
    leader = jnp.array([1, -1])
    for gap, want in ((10.0, 2.0), (0.0, 0.0), (-1.5, 0.0)):
        ttc, ok = time_to_collision(jnp.float32(gap), jnp.bool_(True), v, leader)
        assert bool(ok) and float(ttc) == pytest.approx(want, abs=1e-6), gap
    _, ok = time_to_collision(jnp.float32(10.0), jnp.bool_(True), jnp.array([20.0, 25.0]), leader)
    assert not bool(ok)  # opening: no TTC


def test_lane_neighbours_match_brute_force():
    """events.lane_neighbours (gather-free) against a Python scan of every slot: nearest ahead / behind per lane,
    ties to the lower slot, slot 0 read when a side is empty; under vmap over the ego slot."""
    rng = np.random.default_rng(7)
    n, n_lanes = 12, 3
    neighbours = jax.jit(jax.vmap(lane_neighbours, in_axes=(0,) + (None,) * 6))
    for trial in range(10):
        s = np.round(rng.uniform(0, 60, n) / 5) * 5  # coarse positions: exact ties
        s = s.astype(np.float32)
        v = rng.uniform(5, 30, n).astype(np.float32)
        length = rng.choice([4.5, 12.0], n).astype(np.float32)
        lanes = rng.integers(0, n_lanes, (n, 3)).astype(np.int32)
        valid = rng.uniform(size=n) < 0.8
        lane = trial % n_lanes
        got = neighbours(jnp.arange(n), s, v, length, lanes, valid, lane)
        (ga, va), (gb, vb), jb = jax.tree.map(np.asarray, got)
        for i in range(n):
            occ = [j for j in range(n) if j != i and valid[j] and lane in lanes[j]]
            ahead = [j for j in occ if s[j] - s[i] > 0]
            behind = [j for j in occ if s[j] - s[i] <= 0]
            ja = min(ahead, key=lambda j: (s[j] - s[i], j)) if ahead else 0
            jbb = min(behind, key=lambda j: (-(s[j] - s[i]), j)) if behind else 0
            exp_ga = np.float32(s[ja] - s[i]) - np.float32(0.5) * (length[i] + length[ja]) if ahead else np.inf
            exp_gb = -np.float32(s[jbb] - s[i]) - np.float32(0.5) * (length[i] + length[jbb]) if behind else np.inf
            assert jb[i] == jbb and va[i] == v[ja] and vb[i] == v[jbb]
            np.testing.assert_allclose([ga[i], gb[i]], [exp_ga, exp_gb], rtol=1e-6)


def test_init_state_starts_every_scene_without_lane_change_wish(setup):
    # the lane-change wish (sim.lanechange hysteresis) exists outside scenario scenes too: zero per slot
    sc = setup["fig_b"]
    st0 = sim.init_state(sc.make_scene(None), sc.params, setup["road"])
    n = st0.x.shape[0]
    assert st0.lc_wish is not None and st0.lc_wish.shape == (n,) and st0.lc_wish.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(st0.lc_wish), np.zeros(n, np.float32))


@pytest.mark.parametrize("beyond_peak", ["saturate", pytest.param("literal", marks=pytest.mark.slow)])
def test_lane_keeping_off_centre_converges_past_the_front_tyre_zero_force(beyond_peak):
    # ORT's dy gain is 1, so 0.538 m off the lane centre at 22 m/s commands |delta| = 0.538 rad: front slip
    # tan(0.538) = 0.597, eq. (7)'s second zero (C atan(B s) = 2 pi, B = 3.9, C = 5.4). The literal formula has
    # no force there and the car drives straight off centre; the simulator's default ("saturate") steers back.
    sc = scenarios.get("fig14-overtake", n_vehicles=3)
    scene = sc.make_scene(None)._replace(valid=jnp.array([True, False, False]), v=jnp.full(3, 22.0))
    cfg = sim.SimConfig(n_vehicles=3, mode="rolling", dt=sim.DT_MAX["rolling"], beyond_peak=beyond_peak)
    st = sim.init_state(scene, sc.params, sc.road)
    s0, d0, _ = rd.global_to_frenet(sc.road, st.x[0, 4], st.x[0, 5])
    X, Y, _ = rd.frenet_to_global(sc.road, s0, d0 + 0.538)
    st = st._replace(x=st.x.at[0, 4].set(X).at[0, 5].set(Y))
    run = jax.jit(lambda st: physics(st, sc.params, sc.road, cfg, jnp.full(3, -1), 250))  # 5 s
    x, _ = run(st)
    s, d, th = rd.global_to_frenet(sc.road, x[0, 4], x[0, 5])
    err, psi = abs(float(d - d0)), abs(float(x[0, 6] - th))
    if beyond_peak == "saturate":
        assert err < sc.params.lc_done_dist and psi < sc.params.lc_done_angle, (err, psi)
    else:
        assert err > 0.5, err  # still held off centre by the zero of eq. (7)
