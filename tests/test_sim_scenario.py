"""sim.events / sim.scenario: per-scene friction, IDM/MOBIL TVs and adversarial events in the continuous simulator,
checked against closed forms (stopping distance v^2 / (2 mu g), IDM free-road speed v0, the requested event
geometry) and by exhaustive counting (no collisions among IDM/MOBIL TVs)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sim_runs
from jaxdrive.kernels import vehicle as veh
from scipy.stats import binom

from jaxdrive import road as rd
from jaxdrive import scenarios, sim
from jaxdrive.errors import ParameterError
from jaxdrive.params import GRAVITY
from jaxdrive.scenarios import runs
from jaxdrive.scenarios.batch import scenario_values
from jaxdrive.sim import events
from jaxdrive.sim import metrics as sm
from jaxdrive.sim import scenario as scen
from jaxdrive.workflows.safety import preset_rates

# The hard-brake and cut-in scenes run in one batch of one compiled simulator (sim_runs.scenario_runs: one compile
# per (cfg, n_decisions, batch shape), and the compile is nearly all of their time).
N = sim_runs.N_S


@pytest.fixture(scope="module")
def setup():
    road = scenarios.get("dense", n_vehicles=N).road
    params = sim.make_params(spawn=0.0, tv_random=0.0, despawn=5000.0, spawn_max=200.0)
    return road, params, sim.overtaking_q(5)


def _run(setup, entries, batch, seconds, brakes="both", mode="rolling", n=None):
    road, params, q = setup
    n = n or len(next(iter(batch.values())))
    scene = sim.fixed_scene(N, entries)
    scenes = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), scene)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n))
    cfg = sim.SimConfig(n_vehicles=N, brakes=brakes, mode=mode, record=True)
    vals = scenario_values(batch, n, params.tyre)
    st, rec = scen.compiled_scenarios(cfg, seconds)(keys, scenes, vals, params, road, q)
    return st, jax.tree.map(np.asarray, rec)


def test_hard_brake_stopping_distance_per_scene_mu_no_reversing():
    # HV in lane 2, its leader 60 m ahead; the leader brakes at the friction limit at t = 1 s.
    # Two scenes, mu 0.9 and 0.4, of one batch (sim_runs.scenario_runs: one compile shared with the cut-in):
    # stopping distance within 0.01% of v^2 / (2 mu g) + reaction distance v t_r, t_r = 0 (the
    # command acts from the firing block on: both-axle ABS + EBD reaches mu g); it stays stopped (no reversing).
    v0 = 20.0
    runs = sim_runs.scenario_runs()
    for mu in (0.9, 0.4):
        st, rec, _, _ = runs[f"hard-brake-{mu}"]
        assert bool(st.event.fired) and int(st.event.slot) == 1
        t, s, v = rec.t, rec.s[:, 1], rec.v[:, 1]
        k0 = int(np.argmin(np.abs(t - float(st.event.t))))  # record at the firing time (block start)
        stop = int(np.argmax(v < 0.05))
        assert stop > k0
        dist = s[-1] - s[k0]
        t_react = 0.0
        expect = v0 * t_react + v0**2 / (2 * mu * GRAVITY)
        # docs/performance.md: "equal to v^2/(2 mu g) to 0.01%" (measured error 3e-6)
        assert abs(dist / expect - 1) < 1e-4, (mu, dist, expect)
        assert v.min() >= -1e-3 and np.all(np.diff(s[stop:]) > -1e-3)  # stopped, never backwards
        assert abs(float(st.event.decel) - mu * GRAVITY) < 1e-3
    m = runs["hard-brake-0.9"][0].metrics
    assert m.hv_collisions == 0  # dry: the HV (both axles) stops behind it
    assert m.hard_brakes >= 1  # ... braking harder than 4 m/s^2, beyond the rear-only bound of eq. (30)


@pytest.mark.slow  # make test-all
def test_rear_only_braking_cannot_brake_hard(setup):
    # the paper's rear-wheel braking: the event leader decelerates at most at eq. (30)'s bound (< mu g)
    entries = [(50.0, 2, 20.0, 0), (110.0, 2, 20.0, 0)]
    batch = {"mu": np.array([0.9]), "event": np.array(["hard_brake"], object), "brake_decel": np.array([1.0]),
             "event_time": np.array([1.0])}
    _, rec = _run(setup, entries, batch, 4, brakes="rear")
    a = np.diff(rec.v[0, :, 1]) / 0.1
    assert a.min() > -0.6 * 0.9 * GRAVITY


def test_cut_in_geometry_and_free_road_idm():
    # cut-in: the last slot appears next to the HV at the requested bumper gap and relative speed, then
    # ends in the HV's lane; an IDM TV alone on its lane reaches its desired speed v0 (closed form: the
    # free-road IDM fixed point).
    road = sim_runs.scenario_setup()["road"]
    st, rec, vals, key = sim_runs.scenario_runs()["cut-in"]
    gap, rel = 12.0, -3.0
    log = st.event
    assert log.fired and log.slot == N - 1
    k = int(np.argmin(np.abs(rec.t - log.t))) + 1  # the firing block's record (its end, 0.1 s later)
    s, v = rec.s[k], rec.v[k]
    half = 0.5 * (4.5 + 4.5)
    assert abs(s[N - 1] - s[0] - half - gap) < 0.5  # placed at the block start, recorded 0.1 s later
    assert abs(v[N - 1] - rec.v[k - 1, 0] - rel) < 0.3  # vs the HV's speed at firing (it brakes after)
    hv_lane = rd.lane_of(road, jnp.asarray(rec.d[k - 1, 0]))  # it cuts into the HV's lane of that moment
    assert abs(rec.d[-1, N - 1] - float(rd.lane_center(road, hv_lane))) < 0.3
    drv = events.scenario_params(key, vals, N).driver  # the scene's own draw of driver parameters
    v0 = float(np.asarray(drv.v0)[1])
    assert abs(rec.v[-1, 1] - v0) < 0.02 * v0, (rec.v[-1, 1], v0)


def test_close_cut_in_met_by_an_evasive_lane_change_is_the_tv_fault():
    # docs/model.md §14: the cut-in TV enters the HV's lane while the HV, braking, swerves away from it; both are
    # changing lane at the side-swipe, only the TV into the other's lane: the TV's fault
    st, rec, _, _ = sim_runs.scenario_runs()["cut-in-close"]
    m = st.metrics
    assert (int(m.coll_a), int(m.coll_b)) == (0, N - 1)
    k = int(np.argmin(np.abs(rec.t - float(m.coll_t))))
    assert rec.t[k] == pytest.approx(float(m.coll_t))
    assert rec.signal[k, 0] != 0 and rec.signal[k, N - 1] != 0  # both changing lane at contact
    assert sm.CONFIGURATIONS[int(m.coll_config)] == "side-swipe"
    assert int(m.coll_fault) == N - 1 and int(m.tv_caused) == 1 and int(m.hv_caused) == 0


def test_scenario_values_errors():
    with pytest.raises(ParameterError, match="mu"):
        scenario_values({"mu": 3.0}, 2)
    with pytest.raises(ParameterError, match="event"):
        scenario_values({"event": "meteor"}, 1)
    with pytest.raises(ParameterError, match="scenario parameters"):
        scenario_values({"nope": 1.0}, 1)
    with pytest.raises(ParameterError, match=r"'tv_frac_idm \+ tv_frac_aggressive' must be <= 1"):
        scenario_values({"tv_frac_idm": 0.8, "tv_frac_aggressive": 0.5}, 1)
    with pytest.raises(ParameterError, match="brakes"):
        sim.SimConfig(brakes="front")


@pytest.mark.slow
def test_idm_mobil_traffic_1000_scenes_60s_no_collisions():
    # IDM/MOBIL-only TVs (highway-idm preset, random drivers and densities): no collision between TVs
    st, _, _, _, _ = runs.preset_run("highway-idm", 1024, 60, seed=7, n_vehicles=16)
    m = jax.tree.map(np.asarray, st.metrics)
    assert int(np.sum(m.collisions - m.hv_collisions)) == 0


@pytest.mark.slow
@pytest.mark.parametrize(("preset", "rate"), [("cut-in", 16 / 384), ("jam", 1 / 384), ("hard-brake", 0.0096)])
def test_adversarial_preset_rates_within_the_binomial_interval_of_the_documented_rate(preset, rate):
    # docs/performance.md, 384 scenes x 45 s: cut-in 4.2% (16), jam 0.26% (1), hard-brake 0 (Clopper-Pearson
    # upper bound 0.96%, taken as its rate); the count must lie in the 99% binomial interval of that rate
    k = preset_rates(preset, 384, 45)["hv_collision_scenes"]
    lo, hi = binom.interval(0.99, 384, rate)
    assert lo <= k <= hi, (preset, k, lo, hi)


@pytest.mark.slow  # make test-all, beside test_traffic_safety's kinematic traffic run
def test_kinematic_fidelity_runs_and_keeps_lane():
    # kinematic bicycle level (dt 0.05 s): a straight drive stays on its lane centre at constant speed
    road = scenarios.get("dense", n_vehicles=N).road
    params = sim.make_params(spawn=0.0, tv_random=0.0, despawn=5000.0, spawn_max=200.0)
    cfg = sim.SimConfig(n_vehicles=N, mode="kinematic")
    assert cfg.dt == sim.default_dt("kinematic")
    scene = sim.fixed_scene(N, [(50.0, 2, 20.0, 0)])
    st, _ = sim.compiled(cfg, 5, False)(jax.random.PRNGKey(0), scene, params, road, jnp.zeros((3, 320, 5)))
    s, d, _ = rd.global_to_frenet(road, st.x[:, veh.X], st.x[:, veh.Y])
    assert abs(float(d[0]) - float(rd.lane_center(road, 2))) < 0.05
    assert abs(float(s[0]) - 50.0 - 5 * 20.0) < 1.0


def _mixed_batch(n_scenes=3, n_vehicles=8):
    dist = scenarios.preset("highway-mixed").with_vehicles(n_vehicles)
    sc = scenarios.get(dist.road, n_vehicles=n_vehicles)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n_scenes))
    scenes, vals = scenarios.dist_batch(dist, keys, np.arange(n_scenes), 0, sc)
    assert not scen.cell_tvs(vals)  # 0.7 IDM + 0.3 aggressive
    return sc, keys, scenes, vals


def test_decisions_without_cell_tvs_compute_only_the_hvs_cells_with_the_same_bits():
    # SimConfig.cell_tvs=False computes only the HV's dynamic cells at a decision instant (sim.decide): three
    # decision instants in a row give every state leaf bit for bit as the program that computes every TV's cells
    from jaxdrive.sim.decide import decide

    sc, keys, scenes, vals = _mixed_batch()
    q = sim.overtaking_q(sc.road.n_lanes)

    def run(cfg):
        def one(key, scene, v):
            p = events.with_scenario(sc.params, events.scenario_params(key, v, scene.s.shape[0]))
            st = scen.scene_state(scene, p, sc.road)
            return jax.lax.scan(lambda st, k: (decide(st, k, p, sc.road, q, cfg),) * 2, st,
                                jax.random.split(key, 3))[1]
        return jax.jit(jax.vmap(one))(keys, scenes, vals)

    cfg = sim.SimConfig(n_vehicles=8, mode="kinematic", dt=0.1, brakes="both")
    fast, full = run(dataclasses.replace(cfg, cell_tvs=False)), run(cfg)
    for a, b in zip(jax.tree.leaves(fast), jax.tree.leaves(full), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the decisions exercise what the skip touches: the HV's cells and choices, TVs' spawns
    assert np.asarray(fast.hv_bits).any() and np.asarray(fast.valid[:, -1]).sum() > 3
    # compiled_scenarios picks the skip for these scenes; asking for it with cell TVs is refused
    f = scen.compiled_scenarios(sim.SimConfig(n_vehicles=8, mode="kinematic", dt=0.1, brakes="both"), 8)
    assert f.program(vals).jitted is not f.program(vals, auto=False).jitted
    cells = vals._replace(tv_frac_idm=vals.tv_frac_idm.at[1].set(0.5))
    assert scen.cell_tvs(cells) and f.program(cells) is f.program(vals, auto=False)
    args = (sc.params, sc.road, q)
    with pytest.raises(ParameterError, match="cell_tvs"):
        scen.compiled_scenarios(dataclasses.replace(cfg, cell_tvs=False), 4)(keys, scenes, cells, *args)
    with pytest.raises(ParameterError, match="cell_tvs"):
        sim.SimConfig(cell_tvs=1)
    with pytest.raises(ParameterError, match="cell_tvs"):  # the paper's simulator has no scenario TV models
        sim.compiled(dataclasses.replace(cfg, cell_tvs=False), 1, False)(
            keys[0], jax.tree.map(lambda a: a[0], scenes), sc.params, sc.road, q)


@pytest.mark.slow  # the whole rollout (two compiles of the scenario simulator); the decisions alone run above
def test_idm_only_scenes_skip_the_tvs_cells_with_the_same_bits():
    # the whole rollout with SimConfig.cell_tvs=False (chosen by compiled_scenarios for these scenes): every result
    # equal, bit for bit, to the program that computes every TV's cells
    sc, keys, scenes, vals = _mixed_batch()
    cfg = sim.SimConfig(n_vehicles=8, mode="kinematic", dt=0.1, brakes="both", record=True)
    f = scen.compiled_scenarios(cfg, 8)
    args = (keys, scenes, vals, sc.params, sc.road, sim.overtaking_q(sc.road.n_lanes))
    fast, full = f(*args), f.program(vals, auto=False)(*args)
    for a, b in zip(jax.tree.leaves(fast), jax.tree.leaves(full), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    m, rec = fast[0].metrics, fast[1]
    # the runs exercise what the decisions touch: the HV's cells and choices, and the IDM TVs' lane changes
    assert np.asarray(rec.hv_bits).any() and int(np.asarray(m.tv_lane_changes).sum()) > 0
