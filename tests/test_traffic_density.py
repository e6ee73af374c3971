"""Respawning that keeps a scene's TV count (SimParams.keep_tvs) and the one type-capped desired speed of IDM
TVs (sim.events.with_type_speeds), docs/model.md §9; counts and minima checked by hand."""

import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import idm

from jaxdrive import road as rd
from jaxdrive import sim
from jaxdrive.sim import events

N = 12


@functools.lru_cache(maxsize=1)
def _setup():
    road = rd.make_road(((4000.0, 0.0),), n_lanes=5)
    q, cfg = sim.overtaking_q(road.n_lanes), sim.SimConfig(n_vehicles=N, mode="kinematic")
    return road, jax.jit(lambda st, key, params: sim.decide(st, key, params, road, q, cfg))  # one compile


def _tvs_after_decisions(keep, n_decisions=4):
    """Valid TVs after each of n_decisions decision instants: HV at s = 1000 m, 3 TVs around it, 4 far ones (they
    leave at the first decision), 4 free slots; every free slot may respawn (spawn_prob 1)."""
    road, decide = _setup()
    params = sim.make_params(road.lane_width, spawn_prob=1.0).replace(keep_tvs=float(keep))
    entries = [(1000.0, 2, 25.0, 0), (1040.0, 1, 25.0, 0), (960.0, 3, 25.0, 0), (1070.0, 4, 25.0, 0),
               (1500.0, 0, 25.0, 0), (1600.0, 1, 25.0, 0), (400.0, 2, 25.0, 0), (300.0, 3, 25.0, 0)]
    st = sim.init_state(sim.fixed_scene(N, entries), params, road)
    counts = []
    for k in range(n_decisions):
        st = decide(st, jax.random.PRNGKey(k), params)
        counts.append(int(np.asarray(st.valid)[1:].sum()))
    return counts


@pytest.mark.slow  # make test-all: its own compiled program
def test_respawn_keeps_the_scene_tv_count():
    held = _tvs_after_decisions(7)
    assert max(held) <= 7 and held[-1] == 7  # the 4 far TVs leave, 4 respawn: back to the scene's 7
    capped = _tvs_after_decisions(4)
    assert max(capped) <= 4 and capped[-1] == 4
    free = _tvs_after_decisions(-1)  # no cap: the free slots fill too
    assert free[-1] > 7


def test_type_speeds_cap_the_desired_speed():
    params = sim.make_params(4.0)
    n = 3
    drv = idm.driver_params("normal", n=n)._replace(v0=jnp.asarray([40.0, 20.0, 33.0]))
    scn = events.ScenarioParams(values=None, model=jnp.full(n, events.IDM, jnp.int32), driver=drv)
    vtype = jnp.asarray([0, 1, 2], jnp.int32)
    got = np.asarray(events.with_type_speeds(params.replace(scenario=scn), vtype).scenario.driver.v0)
    v_max = np.asarray(params.types.v_max)
    np.testing.assert_allclose(got, [min(40.0, v_max[0]), min(20.0, v_max[1]), min(33.0, v_max[2])])
    assert np.any(got < np.asarray(drv.v0))  # the cap binds for at least one type


def test_lane_change_breakdown_counts_by_hand():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import validate_sumo  # noqa: PLC0415

    # one scene, HV + 2 TVs, 300 blocks of 0.1 s at 20 m/s: TV 1 signals right at block 120 and left at 170
    # (a reversal 5 s later), TV 2 left at block 250 (age 25 s): 3 starts in 2 TVs x 20 s x 20 m/s (ages 10-30 s)
    T = 300
    v = np.full((1, T, 3), 20.0)
    valid = np.ones((1, T, 3), bool)
    sig = np.zeros((1, T, 3), np.int32)
    sig[0, 120:150, 1], sig[0, 170:200, 1], sig[0, 250:280, 2] = -1, 1, 1
    out = validate_sumo.lane_change_breakdown(v, valid, sig)
    assert out["per_km_age_10_30s"] == pytest.approx(3 / 0.8, rel=1e-2)  # +-1 block at the age bounds
    assert out["per_km_age_0_10s"] == 0.0
    assert out["repeat_median_s"] == pytest.approx(5.0)
    assert out["reversal_within_10s_share"] == 1.0
