"""Named traffic scenarios for the continuous simulator: the two rows of Figure 14 and random dense traffic.

A scenario is a host-side recipe: road, SimParams overrides and a function key -> Scene (jittable), so a
batch of scenes is ``jax.vmap(scene_fn)(keys)``. Fig. 14 scenes are closed (no spawning) with TVs that only
maintain, so the paper's story is reproducible; "dense" and "sparse" use random TVs entering and leaving.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from jaxdrive import road as rd
from jaxdrive import sim
from jaxdrive.errors import ParameterError, check_int, check_range
from jaxdrive.scenarios.batch import default_n_tvs

NAMES = ("fig14-overtake", "fig14-brake", "dense", "sparse", "dense-curvy")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    road: rd.Road
    params: sim.SimParams
    make_scene: Callable  # key -> Scene (jittable)
    seconds: float
    n_vehicles: int
    notes: dict = field(default_factory=dict)
    make_scenes: Callable | None = None  # host: keys -> the batch jax.vmap(make_scene)(keys) (random traffic)


def _fixed(n, entries):
    """key -> Scene from [(s, lane, v, type)] (HV first), padded to n slots."""
    if len(entries) > n:
        raise ParameterError("n_vehicles", f">= {len(entries)} for this scenario", n)
    scene = sim.fixed_scene(n, entries)
    return lambda key: scene


def get(name: str, n_vehicles: int = 16, seconds: float | None = None) -> Scenario:
    """Scenario by name (see NAMES); clear error for unknown names."""
    if name not in NAMES:
        raise ParameterError("scenario", f"one of {', '.join(NAMES)}", name)
    n = check_int("n_vehicles", n_vehicles, 2, 4096)
    if seconds is not None:
        check_range("seconds", seconds, 1.0, 3600.0)
    T, S = sim.TRUCK, sim.SEDAN
    if name == "fig14-overtake":
        road = rd.make_road(((2500.0, 0.0),), n_lanes=3, lane_width=4.0)
        params = sim.make_params(road.lane_width, spawn=0.0, tv_random=0.0, hv_v_max=30.0)
        scene = _fixed(n, [(50.0, 1, 20.0, S), (85.0, 0, 17.0, T), (100.0, 2, 17.0, T)])
        return Scenario(name, "Fig. 14 row 1: no TV ahead; the HV overtakes the two trucks in the neighbouring "
                        "lanes, then holds its high speed", road, params, scene, seconds or 20.0, n,
                        {"trucks": [1, 2], "v_high": 30.0})
    if name == "fig14-brake":
        road = rd.make_road(((2500.0, 0.0),), n_lanes=3, lane_width=4.0)
        params = sim.make_params(road.lane_width, spawn=0.0, tv_random=0.0, hv_v_max=30.0)
        # HV behind a slow yellow TV; right lane blocked by a truck beside it, so only the left lane is free;
        # far ahead in the left lane a slower dark-blue TV, detected once the HV is in that lane.
        scene = _fixed(n, [(50.0, 1, 20.0, S), (85.0, 1, 16.0, S), (40.0, 2, 19.0, T), (190.0, 0, 21.0, S),
                           (130.0, 1, 21.0, S)])
        return Scenario(name, "Fig. 14 row 2: the HV behind a TV changes left, accelerates and brakes to keep "
                        "its gap behind a newly detected TV", road, params, scene, seconds or 20.0, n,
                        {"front_tv": 1, "new_front_tv": 3})
    curvy = name == "dense-curvy"
    road = rd.highway(4000.0, pattern="mixed" if curvy else "straight", n_lanes=5)
    params = sim.make_params(road.lane_width)
    n_tvs = default_n_tvs(name, n)
    scene = lambda key: sim.random_scene(key, n, params, road, n_tvs=n_tvs)
    desc = {"dense": "random dense traffic on a straight 5-lane highway, TVs enter and leave",
            "sparse": "random sparse traffic on a straight 5-lane highway",
            "dense-curvy": "random dense traffic on a 5-lane highway of straights and left/right arcs"}[name]
    scenes = lambda keys: sim.random_scenes(keys, n, params, road, n_tvs)
    return Scenario(name, desc, road, params, scene, seconds or 60.0, n, make_scenes=scenes)
