"""Simulator runs shared by several test files: one compiled program per static configuration (SimConfig,
decisions) and batch shape, and one batched rollout whose scenes are the union of what the tests need, each test
reading its own scene. The compile is nearly all of such a test's time; conftest.py's persistent compilation
cache lets a second test process read a program the first one compiled (same configuration, same shapes)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import scenarios, sim
from jaxdrive.scenarios.batch import scenario_values
from jaxdrive.sim import scenario as scen

# ---- the paper's simulator (rear-wheel braking, sim.compiled) on Fig. 14's straight 3-lane road
N, SECS, B = 8, 20, 32
# (s, lane, v, type) scenes run beside Fig. 14's two (test_forensics): the HV at 30 m/s 7.5 m behind a stopped
# car, with and without a third car in lane 0
FIXED = {"rear-end": [(50.0, 1, 30.0, 0), (62.0, 1, 0.0, 0), (150.0, 0, 20.0, 0)],
         "rear-end-2": [(50.0, 1, 30.0, 0), (62.0, 1, 0.0, 0)]}


def stack(trees):
    return jax.tree.map(lambda *a: np.stack(a), *trees)  # on the host: no compile per leaf shape


def scene_of(tree, i):
    """Scene i of a batched output, as NumPy arrays."""
    return jax.tree.map(lambda a: np.asarray(a[i]), tree)


@functools.cache
def paper():
    """Fig. 14's scenarios (their params: no spawning, no random TV actions), road, Q, config, compiled batch."""
    fig_a = scenarios.get("fig14-overtake", n_vehicles=N)
    fig_b = scenarios.get("fig14-brake", n_vehicles=N)
    cfg = sim.SimConfig(n_vehicles=N, record=True)
    return dict(fig_a=fig_a, fig_b=fig_b, road=fig_a.road, params=fig_a.params, q=sim.overtaking_q(fig_a.road.n_lanes),
                cfg=cfg, f=sim.compiled(cfg, SECS, True))


@functools.cache
def paper_fixed():
    """One batch of B scenes, every one with key 0 and Fig. 14's params: fig14-overtake, fig14-brake, the FIXED
    scenes, then copies of the first. {name: (final state, records)} of scene each, as NumPy arrays."""
    p = paper()
    names = ["fig14-overtake", "fig14-brake", *FIXED]
    scenes = [p["fig_a"].make_scene(None), p["fig_b"].make_scene(None)]
    scenes += [sim.fixed_scene(N, FIXED[k]) for k in FIXED]
    scenes += [scenes[0]] * (B - len(scenes))
    keys = jnp.broadcast_to(jax.random.PRNGKey(0), (B, 2))
    st, rec = p["f"](keys, stack(scenes), p["params"], p["road"], p["q"])
    return {k: (scene_of(st, i), scene_of(rec, i)) for i, k in enumerate(names)}


# ---- the scenario simulator (both axles, sim.scenario: per-scene friction, TV models, events) on the dense
# 5-lane road: every scene's entries, scenario values (scenario_values' defaults for the rest) and key i
N_S, SECS_S = 4, 40
SCENARIO_SCENES = {
    # the HV in lane 2, its leader 60 m ahead braking at the friction limit at t = 1 s (test_sim_scenario)
    "hard-brake-0.9": ([(50.0, 2, 20.0, 0), (110.0, 2, 20.0, 0)],
                       {"mu": 0.9, "event": "hard_brake", "brake_decel": 1.0, "event_time": 1.0}),
    "hard-brake-0.4": ([(50.0, 2, 20.0, 0), (110.0, 2, 20.0, 0)],
                       {"mu": 0.4, "event": "hard_brake", "brake_decel": 1.0, "event_time": 1.0}),
    # a cut-in 12 m ahead, 3 m/s slower, beside an IDM TV alone in lane 4 (test_sim_scenario)
    "cut-in": ([(50.0, 2, 22.0, 0), (-400.0, 4, 18.0, 0)],
               {"event": "cut_in", "cutin_gap": 12.0, "cutin_rel_speed": -3.0, "event_time": 2.0,
                "tv_frac_idm": 1.0, "idm_v0": 25.0}),
    # the same 3 m ahead and 10 m/s slower: the HV brakes and swerves away, the TV side-swipes it (test_sim_scenario)
    "cut-in-close": ([(50.0, 2, 22.0, 0), (-400.0, 4, 18.0, 0)],
                     {"event": "cut_in", "cutin_gap": 3.0, "cutin_rel_speed": -10.0, "event_time": 2.0,
                      "tv_frac_idm": 1.0, "idm_v0": 25.0}),
}


@functools.cache
def scenario_setup():
    road = scenarios.get("dense", n_vehicles=N_S).road
    params = sim.make_params(spawn=0.0, tv_random=0.0, despawn=5000.0, spawn_max=200.0)
    cfg = sim.SimConfig(n_vehicles=N_S, brakes="both", record=True)
    return dict(road=road, params=params, q=sim.overtaking_q(road.n_lanes), cfg=cfg)


@functools.cache
def scenario_runs():
    """{name: (final state, records, ScenarioValues, key)} of each SCENARIO_SCENES scene (NumPy arrays), all
    from one batched call of compiled_scenarios."""
    p = scenario_setup()
    names = list(SCENARIO_SCENES)
    scenes = stack([sim.fixed_scene(N_S, SCENARIO_SCENES[k][0]) for k in names])
    vals = jax.tree.map(lambda *a: jnp.concatenate(a), *[scenario_values(SCENARIO_SCENES[k][1], 1, p["params"].tyre)
                                                          for k in names])
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(len(names)))
    st, rec = scen.compiled_scenarios(p["cfg"], SECS_S)(keys, scenes, vals, p["params"], p["road"], p["q"])
    return {k: (scene_of(st, i), scene_of(rec, i), jax.tree.map(lambda a, i=i: a[i:i + 1], vals), keys[i])
            for i, k in enumerate(names)}
