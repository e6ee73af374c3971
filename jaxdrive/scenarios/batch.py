"""A scenario distribution's batch (``ScenarioDist.sample``: name -> (n,) arrays) as the simulator runs it:
random scenes with the batch's TV counts and one ``sim.events.ScenarioValues`` row per scene (docs/model.md
§9-§10).

The TV count of a scene is the batch's ``n_tvs``, else its ``density`` (dist.density_to_n_tvs), else the
road's default: dense roads fill every slot, others a third (``default_n_tvs``, also the catalog's rule).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxdrive.errors import ParameterError
from jaxdrive.kernels import idm, tire
from jaxdrive.params import TyreParams
from jaxdrive.scenarios import dist as sd
from jaxdrive.sim.events import EVENTS, ScenarioValues
from jaxdrive.sim.scenes import random_scenes

_NORMAL = idm.PRESETS["normal"]
# value of a scenario parameter a batch leaves out (mu None: the tyre's own peak friction)
DEFAULTS = dict(mu=None, tv_frac_idm=0.0, tv_frac_aggressive=0.0, idm_v0=_NORMAL["v0"], idm_T=_NORMAL["T"],
                idm_s0=_NORMAL["s0"], idm_a=_NORMAL["a"], idm_b=_NORMAL["b"],
                mobil_politeness=_NORMAL["politeness"], mobil_b_safe=_NORMAL["b_safe"],
                mobil_threshold=_NORMAL["a_thr"], event="none", event_time=0.0, cutin_gap=10.0,
                cutin_rel_speed=-5.0, brake_decel=0.8, jam_speed=0.0, jam_distance=150.0)
IGNORED = ("density", "n_tvs", "curvature")  # handled by the scene builder (n_tvs) or not per scene


def default_n_tvs(road_name: str, n_vehicles: int) -> int:
    """TVs of a random scene on a catalog road: dense roads fill every slot, others a third (at least one)."""
    return n_vehicles - 1 if road_name.startswith("dense") else max(1, (n_vehicles - 1) // 3)


def scene_tvs(batch: dict, n: int, road_name: str, n_lanes: int, n_vehicles: int) -> np.ndarray:
    """(n,) TV counts of a batch: n_tvs, else from density, else the road's default (default_n_tvs)."""
    if "n_tvs" in batch:
        return np.clip(np.asarray(batch["n_tvs"], np.int64), 0, n_vehicles - 1)
    if "density" in batch:
        return sd.density_to_n_tvs(batch["density"], n_lanes, n_vehicles)
    return np.full(n, default_n_tvs(road_name, n_vehicles), np.int64)


def scenario_values(batch: dict, n: int, tyre=None) -> ScenarioValues:
    """Host: ScenarioValues for n scenes from a batch (name -> (n,) arrays; categories as names) or scalars;
    missing names take DEFAULTS (mu: the tyre's peak friction). Values outside dist.SCHEMA's ranges are a
    ParameterError."""
    tyre = tyre or TyreParams()
    unknown = sorted(set(batch) - set(ScenarioValues._fields) - set(IGNORED))
    if unknown:
        raise ParameterError("scenario parameters", f"names of {list(ScenarioValues._fields)}", unknown)
    cols = {}
    for name in ScenarioValues._fields:
        v = batch.get(name, DEFAULTS[name])
        if name == "mu" and v is None:
            v = float(tire.peak_mu(tyre))
        if name == "event":
            a = np.broadcast_to(np.asarray(v, dtype=object), (n,))
            bad = [x for x in a if x not in EVENTS]
            if bad:
                raise ParameterError("event", f"one of {EVENTS}", bad[0])
            cols[name] = jnp.asarray([EVENTS.index(x) for x in a], jnp.int32)
            continue
        a = np.broadcast_to(np.asarray(v, np.float64), (n,))
        p = sd.SCHEMA[name]
        if not np.all(np.isfinite(a)) or np.any(a < p.lo) or np.any(a > p.hi):
            raise ParameterError(name, f"in [{p.lo:g}, {p.hi:g}] {p.unit}", a[~((a >= p.lo) & (a <= p.hi))][0])
        cols[name] = jnp.asarray(a, jnp.float32)
    if np.any(np.asarray(cols["tv_frac_idm"]) + np.asarray(cols["tv_frac_aggressive"]) > 1.0 + 1e-9):
        raise ParameterError("tv_frac_idm + tv_frac_aggressive", "<= 1", "a larger sum")
    return ScenarioValues(**cols)


def uses_scenario(dist) -> bool:
    """True when the distribution sets more than the scenes' TV counts, so its scenes run on sim.scenario."""
    return bool(set(dist.names) - set(IGNORED))


def scene_maker(sc, n_vehicles: int):
    """(keys, TV counts) -> random scenes of ``n_vehicles`` slots on catalog scenario ``sc`` (sim.random_scenes:
    the bits of jax.vmap(sim.random_scene), built on the host in one pass)."""
    return lambda keys, m: random_scenes(keys, n_vehicles, sc.params, sc.road, m)


def dist_batch(dist, keys, index, seed: int, sc, stream: int = 0):
    """Host: (scenes, ScenarioValues) of scenes ``index`` of a scenario distribution on catalog scenario ``sc``:
    parameters from dist.sample(seed, stream, index), random scenes from ``keys``."""
    index = np.asarray(index, np.int64)
    batch = dist.sample(seed, stream, index)
    n, N = len(index), int(dist.n_vehicles)
    tvs = scene_tvs(batch, n, dist.road, sc.road.n_lanes, N)
    scenes = scene_maker(sc, N)(keys, jnp.asarray(tvs, jnp.int32))
    return scenes, scenario_values(batch, n, sc.params.tyre)


def seed_batch(dist, keys, seeds, sc):
    """dist_batch of the scenes named by their seeds (simulate's seed + i, keys PRNGKey(seed)): a scene is its seed,
    parameters drawn at dist.sample(0, 0, seed), so one runs alone with the bits it has in any batch."""
    return dist_batch(dist, keys, seeds, 0, sc)
