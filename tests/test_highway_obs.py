"""highway-env's observation types (jaxdrive.env.observe) on a constructed scene against by-hand computations
written from highway-env's definitions (KinematicObservation, OccupancyGridObservation, compute_ttc_grid):
highway-env's frame has x along the road and y = 4 m x lane index (to the right), headings clockwise."""

import functools
import math

import jax
import numpy as np
import pytest

from jaxdrive import road as rd
from jaxdrive import sim
from jaxdrive.env import hwconfig, observe

SEDAN_LEN = 4.5  # the sedan's length (sim.design.TYPE_TABLE)
W = 4.0
N_LANES = 3
# (s, lane, v): ego first; A is moved 1 m to the right of its lane centre and turned 0.1 rad to the right
ENTRIES = [(100.0, 0, 25.0), (120.0, 0, 20.0), (95.0, 1, 22.0), (60.0, 1, 30.0), (350.0, 0, 28.0),
           (123.0, 1, 24.0), (101.5, 0, 10.0)]
A, A_DY, A_H = 1, 1.0, 0.1


@functools.cache  # one scene (and one set of its set-up programs) for every test
def scene():
    road = rd.highway(2000.0, pattern="straight", n_lanes=N_LANES)
    params = sim.make_params(road.lane_width)
    st = sim.init_state(sim.fixed_scene(8, [(s, ln, v, sim.SEDAN) for s, ln, v in ENTRIES]), params, road)
    x = st.x.at[A, 5].add(-A_DY).at[A, 6].set(-A_H)  # Y is to the left, psi anticlockwise in jaxdrive
    st = st._replace(x=x)
    return st, road, params.types.length[st.vtype]


def by_hand_vehicles():
    """Each vehicle's highway-env quantities, from ENTRIES alone."""
    out = []
    for k, (s, lane, v) in enumerate(ENTRIES):
        dy, h = (A_DY, A_H) if k == A else (0.0, 0.0)
        out.append(dict(presence=1.0, x=s, y=W * lane + dy, vx=v * math.cos(h), vy=v * math.sin(h), heading=h,
                        cos_h=math.cos(h), sin_h=math.sin(h), long_off=s, lat_off=dy, ang_off=h, lane=lane, v=v))
    return out


def lmap(v, lo, hi):
    return -1 + (v - lo) * 2 / (hi - lo)


def kin_opts(**kw):
    return dict(dict(hwconfig.OBSERVATIONS["Kinematics"], features=tuple(hwconfig.OBSERVATIONS["Kinematics"][
        "features"])), **kw)


def by_hand_kinematics(features, count, absolute=False, see_behind=False, normalize=True):
    veh = by_hand_vehicles()
    ego = veh[0]
    near = [v for v in veh[1:] if math.hypot(v["x"] - ego["x"], v["y"] - ego["y"]) < 200
            and (see_behind or v["x"] - ego["x"] > -2 * SEDAN_LEN)]
    near = sorted(near, key=lambda v: abs(v["x"] - ego["x"]))[:count - 1]
    rows = [[ego[f] for f in features]]
    for v in near:
        rows.append([v[f] - ego[f] if f in ("x", "y", "vx", "vy") and not absolute else v[f] for f in features])
    rng = {"x": (-200, 200), "y": (-W * N_LANES, W * N_LANES), "vx": (-80, 80), "vy": (-80, 80)}
    if normalize:
        rows = [[min(1, max(-1, lmap(val, *rng[f]))) if f in rng else val for val, f in zip(r, features)]
                for r in rows]
    rows += [[0.0] * len(features)] * (count - len(rows))
    return np.array(rows)


@pytest.mark.parametrize("kw", [{}, {"see_behind": True}, {"absolute": True, "vehicles_count": 3},
                                {"normalize": False, "vehicles_count": 8,
                                 "features": tuple(hwconfig.KINEMATIC_FEATURES)}])
def test_kinematics_by_hand(kw):
    st, road, lengths = scene()
    o = kin_opts(**kw)
    obs = jax.jit(lambda st: observe.kinematics(st, road, lengths, o, jax.random.PRNGKey(0)))(st)
    ref = by_hand_kinematics(o["features"], o["vehicles_count"], o["absolute"], o["see_behind"], o["normalize"])
    assert obs.shape == (o["vehicles_count"], len(o["features"]))
    np.testing.assert_allclose(np.asarray(obs), ref, atol=2e-5)


def test_kinematics_shuffled_keeps_the_ego_row_and_the_rows():
    st, road, lengths = scene()
    o = kin_opts(order="shuffled", vehicles_count=6, see_behind=True)
    obs = np.asarray(jax.jit(lambda st: observe.kinematics(st, road, lengths, o, jax.random.PRNGKey(3)))(st))
    ref = by_hand_kinematics(o["features"], 7, see_behind=True)  # every vehicle within 200 m (slot order)
    np.testing.assert_allclose(obs[0], ref[0], atol=2e-5)
    rows = sorted(map(tuple, np.round(obs[1:], 4)))
    # highway-env's unsorted pick: the first 5 vehicles in slot order (A, B, C, E, F; D is out of range)
    veh = by_hand_vehicles()
    picked = [veh[k] for k in (1, 2, 3, 5, 6)]
    expect = sorted(tuple(np.round([1, lmap(v["x"] - 100, -200, 200), lmap(v["y"], -12, 12),
                                    lmap(v["vx"] - 25, -80, 80), lmap(v["vy"], -80, 80)], 4)) for v in picked)
    np.testing.assert_allclose(rows, expect, atol=2e-4)


def test_occupancy_grid_by_hand():
    st, road, lengths = scene()
    o = dict(hwconfig.OBSERVATIONS["OccupancyGrid"], features=("presence", "vx", "vy", "on_road"),
             grid_size=((-27.5, 27.5), (-27.5, 27.5)), grid_step=(5.0, 5.0))
    g = np.asarray(jax.jit(lambda st: observe.occupancy_grid(st, road, lengths, o))(st))
    assert g.shape == (4, 11, 11)
    ref = np.zeros((4, 11, 11))
    veh = by_hand_vehicles()
    ego = veh[0]
    for v in reversed(veh):  # highway-env writes the vehicles from the last: the first one in a cell stays
        i, j = math.floor((v["x"] - ego["x"] + 27.5) / 5), math.floor((v["y"] - ego["y"] + 27.5) / 5)
        if 0 <= i < 11 and 0 <= j < 11:
            ref[:3, i, j] = [1.0, (v["vx"] - ego["vx"]) / 80, (v["vy"] - ego["vy"]) / 80]
    for lane in range(N_LANES):  # lane centres within ±100 m: every column of the lane's row
        ref[3, :, math.floor((W * lane - ego["y"] + 27.5) / 5)] = 1.0
    assert ref[0].sum() == 4  # ego (with F in its cell), A, B, E
    np.testing.assert_allclose(g, ref, atol=2e-6)


def by_hand_ttc(horizon, pf, speeds, speed_index):
    veh = by_hand_vehicles()
    ego = veh[0]
    T = int(horizon * pf)
    grid = np.zeros((len(speeds), N_LANES, T))
    for h, ev in enumerate(speeds):
        for o in veh[1:]:
            if ev == o["v"]:
                continue
            for m, cost in ((0, 1), (-SEDAN_LEN, 0.5), (SEDAN_LEN, 0.5)):
                rel = ev - o["v"] * math.cos(o["heading"] - ego["heading"])
                rel = rel if abs(rel) > 1e-2 else (1e-2 if rel >= 0 else -1e-2)
                ttc = (o["x"] - ego["x"] + m) / rel
                if ttc < 0:
                    continue
                for t in (int(ttc * pf), math.ceil(ttc * pf)):
                    if 0 <= t < T:
                        grid[h, o["lane"], t] = max(grid[h, o["lane"], t], cost)
    out = np.ones((3, 3, T))
    for a, hh in enumerate(range(speed_index - 1, speed_index + 2)):
        for b, ln in enumerate(range(ego["lane"] - 1, ego["lane"] + 2)):
            if 0 <= ln < N_LANES:
                out[a, b] = grid[min(max(hh, 0), len(speeds) - 1), ln]
    return out


@pytest.mark.parametrize("speed_index,horizon,pf", [(1, 10, 1.0), (0, 5, 2.0)])
def test_time_to_collision_by_hand(speed_index, horizon, pf):
    st, road, lengths = scene()
    speeds = (20.0, 25.0, 30.0)
    g = np.asarray(jax.jit(lambda st: observe.time_to_collision(st, road, lengths, horizon, pf, speeds,
                                                                  speed_index))(st))
    ref = by_hand_ttc(horizon, pf, speeds, speed_index)
    assert g.shape == (3, 3, int(horizon * pf)) and ref[:, 0].min() == 1.0  # lane -1: beyond the road
    assert 0 < ref[:, 1:].sum()
    np.testing.assert_array_equal(g, ref)
