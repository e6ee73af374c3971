"""IDM / MOBIL traffic: keep-right MOBIL decisions of sim.lanechange against a NumPy re-derivation of Kesting,
Treiber & Helbing (2007, European rules) written from positions, the Krauss safe speed against its stopping-
distance definition, and whole-simulator runs of IDM / aggressive traffic without TV-TV collisions, off-road
TVs or lane-change timeouts (docs/model.md §9)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import idm
from jaxdrive.kernels.traffic import LEFT, MAINTAIN, RIGHT

from jaxdrive import road as rd
from jaxdrive import scenarios, sim
from jaxdrive.scenarios import runs
from jaxdrive.sim import events, lanechange, scenario

N_LANES = 3
FIELDS = ("v0", "T", "s0", "a", "b", "delta")


def np_idm(v, v_lead, gap, d):
    """IDM written out (Treiber et al. 2000): a (1 - (v/v0)^delta - (s*/s)^2), s* = s0 + max(0, vT + v dv /
    (2 sqrt(ab))); no leader: free road; the kernel's documented conventions: gap floored at 0.01 m, output
    floored at -30 m/s^2."""
    free = 1.0 - (v / d["v0"]) ** d["delta"]
    if not np.isfinite(gap):
        return d["a"] * free
    s_star = d["s0"] + max(0.0, v * d["T"] + v * (v - v_lead) / (2.0 * np.sqrt(d["a"] * d["b"])))
    return max(d["a"] * (free - (s_star / max(gap, 0.01)) ** 2), -30.0)


@functools.lru_cache(maxsize=1)
def _params():
    return sim.make_params(4.0)


def _scene_params(drivers):
    n = len(drivers)
    drv = idm.DriverParams(**{f: jnp.asarray([d[f] for d in drivers], jnp.float32) for f in idm.DriverParams._fields})
    scn = events.ScenarioParams(values=None, model=jnp.full(n, events.IDM, jnp.int32), driver=drv)
    return _params().replace(scenario=scn)


def hand_mobil(i, s, lane, v, length, drivers, horizon):
    """Keep-right MOBIL of vehicle i from positions (brute force over the vehicles), (action, margin):
    right: a~_c - a_c + p (a~_n - a_n) > a_th - bias; left: a~_c - a_c + p (a~_o - a_o) > a_th + bias, with every
    own acceleration in a lane limited by the slower leaders of the lanes to its left while v > v_crit; safe
    when the new follower and the vehicle itself (behind its new leader) keep IDM acceleration >= -b_safe and a
    positive gap at the start and the end of the manoeuvre at constant speeds."""
    n = len(s)
    d = drivers[i]

    def nearest(ln, x, ahead, skip=()):
        cand = [j for j in range(n) if j != i and j not in skip and lane[j] == ln
                and ((s[j] > x) if ahead else (s[j] <= x))]
        return min(cand, key=lambda j: abs(s[j] - x), default=None)

    gap = lambda back, front: s[front] - s[back] - 0.5 * (length[back] + length[front])

    def behind(back, front):  # IDM of `back` behind `front` (None: free road)
        return np_idm(v[back], 0.0 if front is None else v[front], np.inf if front is None else gap(back, front),
                      drivers[back])

    def own(ln):  # own acceleration in lane ln, no overtaking on the right
        a = behind(i, nearest(ln, s[i], True))
        for lft in range(ln):
            j = nearest(lft, s[i], True)
            if j is not None and v[j] < v[i] and v[i] > idm.V_CRIT:
                a = min(a, behind(i, j))
        return a

    def safe(back, front):
        if back is None or front is None:
            return True
        g0 = gap(back, front)
        g1 = g0 + (v[front] - v[back]) * horizon
        fb = drivers[back]
        ok = lambda g: np_idm(v[back], v[front], max(g, 0.0), fb) >= -d["b_safe"]
        return g0 > 0 and g1 > 0 and ok(g0) and ok(g1)

    out = {}
    for dl in (-1, 1):
        tgt = lane[i] + dl
        if not 0 <= tgt < N_LANES:
            continue
        new_lead, new_fol = nearest(tgt, s[i], True), nearest(tgt, s[i], False)
        gain = own(tgt) - own(lane[i])
        if dl > 0:  # the new follower: behind its own leader now (none but i's new leader), behind i after
            other = 0.0 if new_fol is None else behind(new_fol, i) - behind(new_fol, nearest(tgt, s[new_fol], True,
                                                                                              skip=(i,)))
            margin = gain + d["politeness"] * other - (d["a_thr"] - idm.KEEP_RIGHT_BIAS)
        else:  # the old follower: behind i now, behind i's leader after
            old_fol = nearest(lane[i], s[i], False)
            other = 0.0 if old_fol is None else behind(old_fol, nearest(lane[i], s[i], True)) - behind(old_fol, i)
            margin = gain + d["politeness"] * other - (d["a_thr"] + idm.KEEP_RIGHT_BIAS)
        if margin > 0 and safe(new_fol, i) and safe(i, new_lead):
            out[dl] = margin
    if 1 in out and out[1] >= out.get(-1, -np.inf):
        return RIGHT, out[1]
    if -1 in out:
        return LEFT, out[-1]
    return MAINTAIN, None


PAD = 7  # every kernel call on 7 slots (the empty ones invalid): one compiled program for every test here


@jax.jit
def _choices(s, v, length, lane, valid, params):
    n = s.shape[0]
    lanes = jnp.repeat(lane[:, None], 3, 1)
    act, margin = jax.vmap(lambda i: lanechange.mobil_choice(i, s, v, length, lanes, valid, lane[i], N_LANES,
                                                             params))(jnp.arange(n))
    horizon = jax.vmap(lambda i, vi: lanechange.manoeuvre_time(i, vi, params))(jnp.arange(n), v)
    return act, margin, horizon


def _kernel_choice(s, lane, v, length, drivers):
    """The kernel's (action, margin, manoeuvre time) of each vehicle; the scene padded with invalid slots to PAD."""
    n = len(s)
    pad = lambda a, fill: np.concatenate([np.asarray(a, float), np.full(PAD - n, fill)])
    f = lambda a, fill: jnp.asarray(pad(a, fill), jnp.float32)
    drivers = list(drivers) + [dict(idm.PRESETS["normal"])] * (PAD - n)
    out = _choices(f(s, 1e4), f(v, 20.0), f(length, 4.5), jnp.asarray(pad(lane, 0), jnp.int32),
                   jnp.arange(PAD) < n, _scene_params(drivers))
    return tuple(np.asarray(a)[:n] for a in out)


def test_keep_right_on_a_free_road_and_not_past_a_follower():
    # alone in the middle lane: symmetric MOBIL sees no gain (0 < a_th), keep-right moves it right (bias > a_th)
    normal = dict(idm.PRESETS["normal"])
    act, _, _ = _kernel_choice([0.0, 500.0], [1, 2], [25.0, 25.0], [5.0, 5.0], [normal, normal])
    assert act[0] == RIGHT
    assert not bool(idm.mobil(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, idm.driver_params("normal")).change)
    # the rightmost lane stays; a close fast follower in the right lane (polite driver) keeps it in the middle
    polite = dict(normal, politeness=1.0)
    s, lane, v, L = [0.0, -30.0], [1, 2], [25.0, 32.0], [5.0, 5.0]
    act, _, hz = _kernel_choice(s, lane, v, L, [polite, normal])
    assert act[0] == hand_mobil(0, s, lane, v, L, [polite, normal], hz[0])[0] == MAINTAIN
    assert act[1] == hand_mobil(1, s, lane, v, L, [polite, normal], hz[1])[0]


def test_no_overtaking_on_the_right():
    # fast car in the middle lane, a slower car ahead in the left lane: its own lane is free, but above v_crit its
    # acceleration there (and in the right lane) is held to the one behind the slower left-lane car
    normal = dict(idm.PRESETS["normal"])
    s, lane, v, L = [0.0, 40.0], [1, 0], [30.0, 22.0], [5.0, 5.0]
    p = _scene_params([normal, normal])
    lanes = jnp.asarray([[1, 1, 1], [0, 0, 0]], jnp.int32)
    leaders = jax.jit(lanechange.lane_leaders, static_argnums=6)  # one compile, not one per operation
    accels = jax.jit(lanechange.keep_right_accels, static_argnums=3)
    ahead, _, _ = leaders(0, jnp.asarray(s), jnp.asarray(v), jnp.asarray(L), lanes, jnp.ones(2, bool), N_LANES)
    eur = np.asarray(accels(jnp.float32(30.0), ahead, jax.tree.map(lambda a: a[0], p.scenario.driver), N_LANES))
    behind_slow = np_idm(30.0, 22.0, 35.0, normal)
    free = np_idm(30.0, 0.0, np.inf, normal)
    assert behind_slow < free - 1.0
    np.testing.assert_allclose(eur, [behind_slow] * 3, rtol=1e-5, atol=1e-5)
    # below v_crit (congested) overtaking on the right is allowed again
    eur_slow = np.asarray(accels(jnp.float32(15.0), (ahead[0], ahead[1] * 0.0 + 10.0),
                                 jax.tree.map(lambda a: a[0], p.scenario.driver), N_LANES))
    assert eur_slow[1] == pytest.approx(np_idm(15.0, 0.0, np.inf, normal), rel=1e-5)
    act, _, hz = _kernel_choice(s, lane, v, L, [normal, normal])
    assert act[0] == hand_mobil(0, s, lane, v, L, [normal, normal], hz[0])[0]


def test_mobil_choice_matches_hand_evaluation_on_random_scenes():
    rng = np.random.default_rng(3)
    checked = changes = 0
    for _ in range(60):
        n = 7
        lane = rng.integers(0, N_LANES, n)
        length = rng.choice([4.5, 12.0], n)
        s = np.sort(rng.uniform(-90.0, 90.0, n))
        v = rng.uniform(12.0, 33.0, n)
        drivers = [dict(idm.PRESETS["normal"], v0=float(rng.uniform(24, 34)), T=float(rng.uniform(1.0, 2.0)),
                        politeness=float(rng.uniform(0, 1)), b_safe=float(rng.uniform(2, 5))) for _ in range(n)]
        ok = all(abs(s[j] - s[k]) > 0.5 * (length[j] + length[k]) + 1.0 for j in range(n) for k in range(j)
                 if lane[j] == lane[k])
        if not ok:
            continue
        act, _, hz = _kernel_choice(s, lane, v, length, drivers)
        for i in range(n):
            want, margin = hand_mobil(i, s, lane, v, length, drivers, float(hz[i]))
            if margin is not None and margin < 1e-3:
                continue  # float32 rounding at the threshold
            assert act[i] == want, (i, s, lane, v, length)
            checked += 1
            changes += want != MAINTAIN
    assert checked > 100 and changes > 20


def test_krauss_safe_speed_is_the_stopping_distance_bound():
    with jax.enable_x64(True):
        v_l, gap, b, tau = np.meshgrid([0.0, 10.0, 30.0], [0.0, 5.0, 60.0], [3.0, 8.0], [0.05, 1.0], indexing="ij")
        vs = np.asarray(idm.safe_speed(jnp.asarray(v_l), jnp.asarray(gap), jnp.asarray(b), jnp.asarray(tau)))
        # follower reacting after tau then braking at b stops exactly where a leader braking at b from v_l stops
        np.testing.assert_allclose(vs * tau + vs ** 2 / (2 * b), gap + v_l ** 2 / (2 * b), rtol=1e-12, atol=1e-12)
        assert np.all(vs >= 0)


def test_gap_safe_holds_over_the_manoeuvre():
    p = idm.driver_params("normal")
    # 80 m gap, follower 5 m/s faster: safe now, no longer 6 s later (gap 50 m); still safe over 1 s (75 m)
    d = idm.PRESETS["normal"]
    assert np_idm(30.0, 25.0, 80.0, d) >= -4.0 > np_idm(30.0, 25.0, 50.0, d)
    assert np_idm(30.0, 25.0, 75.0, d) >= -4.0
    assert bool(idm.gap_safe(30.0, 25.0, 80.0, p, 0.0, 4.0))
    assert bool(idm.gap_safe(30.0, 25.0, 80.0, p, 1.0, 4.0))
    assert not bool(idm.gap_safe(30.0, 25.0, 80.0, p, 6.0, 4.0))
    assert bool(idm.gap_safe(30.0, 25.0, jnp.inf, p, 6.0, 4.0))
    assert not bool(idm.gap_safe(30.0, 25.0, -1.0, p, 0.0, 4.0))  # overlapping: never safe


@jax.jit
def _mobil_step(state, params, road):
    return lanechange.mobil_step(state, params, road)


def test_abort_returns_on_a_fresh_path_from_where_it_is():
    # slot 1 is 1.2 m into a right change (lane 1 -> 2) at 20 m/s with a car closing at 32 m/s 10.5 m behind it in
    # lane 2: the new follower would brake far beyond 1.5 b_safe, so it aborts. The return starts where it is
    # (lc_s0 = s, lc_d0 = d: no step in the reference offset) on the path table scaled to the 1.2 m left
    # (lc_scale 0.3), so it starts at heading 0 and ends on the origin lane centre; it is not aborted again.
    road = rd.make_road(((2000.0, 0.0),), n_lanes=N_LANES)  # straight along X: d = Y, lane 1 at d = 0, lane 2 at -4
    normal = dict(idm.PRESETS["normal"])
    params = _scene_params([normal] * 3)
    scene = sim.fixed_scene(3, [(1500.0, 0, 20.0, 0), (100.0, 1, 20.0, 0), (85.5, 2, 32.0, 0)])
    st = sim.init_state(scene, params, road)
    st = st._replace(event=events.event_log0(), lc_wish=jnp.zeros(3), lc_scale=jnp.ones(3), x=st.x.at[1, 5].set(-1.2),
                     target=st.target.at[1].set(2), maneuver=st.maneuver.at[1].set(RIGHT),
                     lc_s0=st.lc_s0.at[1].set(80.0), timer=st.timer.at[1].set(3.0))
    out = _mobil_step(st, params, road)
    assert (int(out.lane[1]), int(out.target[1]), int(out.maneuver[1])) == (2, 1, LEFT)
    assert float(out.lc_s0[1]) == 100.0 and float(out.lc_d0[1]) == pytest.approx(-1.2, abs=1e-6)
    assert float(out.lc_scale[1]) == pytest.approx(1.2 / 4.0, rel=1e-6)
    tab = np.asarray(params.lc_table)[int(out.lc_k[1])]  # (M, 3): offset 0 -> W, heading and curvature 0 at the ends
    side = 1.0  # towards lane 1 (left: d grows)
    ref = side * float(out.lc_scale[1]) * tab  # the physics step's reference rows (sim.physics): d - lc_d0, heading
    assert abs(ref[0, 0]) < 1e-6 and abs(ref[0, 1]) < 1e-6  # from here at heading 0 (mirrored: heading +theta)
    assert float(out.lc_d0[1]) + ref[-1, 0] == pytest.approx(0.0, abs=1e-5)  # ends on lane 1's centre
    again = _mobil_step(out, params, road)  # the follower still closes: the return goes on
    assert (int(again.lane[1]), int(again.target[1]), float(again.lc_s0[1])) == (2, 1, 100.0)
    assert float(again.lc_scale[1]) == float(out.lc_scale[1])


def test_tv_lane_changes_start_and_abort_only_at_the_mobil_period():
    # SimConfig.mobil_period (0.2 s at blocks of 0.1 s): a TV's lane change starts (signal 0 -> +-1) or aborts
    # (signal flips) only in the first block of a period, block k of the run (from 0) with k even; 10 s of
    # sim.blocks (the decision instants left out: no spawns, the HV keeps its lane) on 32 highway-idm scenes
    n, nv = 32, 8
    dist = scenarios.preset("highway-idm").with_vehicles(nv)
    sc = scenarios.get(dist.road, n_vehicles=nv)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n))
    scenes, vals = scenarios.dist_batch(dist, keys, np.arange(n), 0, sc)
    cfg = sim.SimConfig(n_vehicles=nv, mode="kinematic", dt=0.1, brakes="both", record=True)
    assert cfg.blocks_per_mobil == 2

    def one(key, scene, v):
        p = events.with_scenario(sc.params, events.scenario_params(key, v, nv))
        st = scenario.scene_state(scene, p, sc.road)
        return jax.lax.scan(lambda st, _: sim.blocks(st, p, sc.road, cfg), st, None, length=10)[1]

    rec = jax.jit(jax.vmap(one))(keys, scenes, vals)
    sig, valid = (np.asarray(a).reshape(n, -1, nv)[:, :, 1:] for a in (rec.signal, rec.valid))  # the TVs
    onset = valid[:, 1:] & valid[:, :-1] & (sig[:, 1:] != sig[:, :-1]) & (sig[:, 1:] != 0)
    k = np.nonzero(onset)[1] + 1
    assert k.size >= 10, k.size  # TVs do change lanes (with decisions every block: 60 of 66 at odd blocks)
    assert np.all(k % 2 == 0), np.unique(k % 2, return_counts=True)


def _traffic(preset, mode, dt, scenes, seconds=60):
    """(aggregate, TV-TV collisions, TV samples with the body beyond the road edge) of a run with records."""
    spec = runs.run_spec(scenario=preset, scenes=scenes, seconds=seconds, mode=mode, dt=dt)
    summ, rec, sc = runs.simulate(spec, record=True)
    a = summ["aggregate"]
    d, valid, vt = np.asarray(rec.d), np.asarray(rec.valid), np.asarray(rec.vtype)
    width = np.asarray(sc.params.types.width)[vt]
    centres = np.asarray([float(rd.lane_center(sc.road, ln)) for ln in range(sc.road.n_lanes)])
    half = 0.5 * sc.road.n_lanes * float(sc.road.lane_width)
    off = valid & (np.abs(d - centres.mean()) + 0.5 * width > half)
    return a, a["collisions"] - a["hv_collisions"], int(off[:, :, 1:].sum())


def _check(a, tv_tv, off):
    assert tv_tv == 0, a["collision_seeds"]
    assert off == 0 and a["off_road"] == 0 and a["lc_timeouts"] == 0 and a["lane_departures"] == 0, a


@pytest.mark.slow  # make test-all: a 32-slot program of its own (~35 CPU-s); make test keeps the MOBIL, Krauss and
# gap-safety kernels above and test_sim's dense traffic without TV-caused collisions
def test_kinematic_idm_and_aggressive_traffic_never_collides():
    # the largest kinematic dt, 32 scenes x 30 s (1000 scenes x 60 s at every fidelity and dt: the slow test below)
    _check(*_traffic("highway-mixed", "kinematic", sim.DT_MAX["kinematic"], 32, seconds=30))


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["highway-idm", "highway-mixed"])
@pytest.mark.parametrize("mode", ["kinematic", "rolling", "full"])
@pytest.mark.parametrize("which", ["default", "max"])
def test_idm_traffic_never_collides_1000_scenes(preset, mode, which):
    dt = (sim.DT_DEFAULT if which == "default" else sim.DT_MAX)[mode]
    _check(*_traffic(preset, mode, dt, 1000))
