"""Optional closed-loop column of a sweep: each learned greedy policy drives the HV of the continuous simulator
(jaxdrive.sim, docs/model.md §8) in the same M random dense scenes on a straight highway, batched over policies.

Columns: cl_collisions (HV collisions over the M scenes), cl_unsafe_vetoed (HV actions the cells marked unsafe
and replaced by maintain), cl_mean_speed (m/s), cl_lane_changes (HV lane changes started).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import road as rd
from jaxdrive import sim, xla_options

N_VEHICLES = 16  # HV + up to 15 TVs per scene
POLICY_BATCH = 16  # policies per compiled call (memory: POLICY_BATCH × scenes × vehicles)


def policy_q(policy):
    """Q tables whose first argmax is ``policy`` (…, 3, 320) (−1 → all zero rows: maintain, as an unvisited
    learned row); the simulator decides by that argmax."""
    p = np.asarray(policy)
    q = (p[..., None] == np.arange(5)).astype(np.float32)
    return q


def _runner(n_lanes: int, cl: dict):
    """jit(vmap over Q tables) of the batched simulator on the sweep's fixed scenes for ``n_lanes`` lanes."""
    road = rd.highway(4000.0, pattern="straight", n_lanes=n_lanes)
    params = sim.make_params(road.lane_width)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(cl["scenes"]) + cl["seed"])
    scenes = jax.jit(jax.vmap(lambda k: sim.random_scene(k, N_VEHICLES, params, road)))(keys)
    f = sim.simulate_batch(sim.SimConfig(n_vehicles=N_VEHICLES), int(round(cl["duration"])))
    return jax.jit(jax.vmap(lambda q: f(keys, scenes, params, road, q)[0].metrics),
                   **xla_options.jit_kwargs(xla_options.SIMULATOR))


def closed_loop_columns(policy, cfg: dict, cl: dict) -> dict:
    """Per-learner closed-loop metrics (see module doc) for greedy policies (L, 3, 320) of learners ``cfg``."""
    n_lanes_all = np.asarray(cfg["n_lanes"])
    L = policy.shape[0]
    out = {k: np.zeros(L, np.int64) for k in ("cl_collisions", "cl_unsafe_vetoed", "cl_lane_changes")}
    out["cl_mean_speed"] = np.zeros(L)
    for n_lanes in np.unique(n_lanes_all):
        run = _runner(int(n_lanes), cl)
        rows = np.flatnonzero(n_lanes_all == n_lanes)
        for s in range(0, len(rows), POLICY_BATCH):
            idx = rows[s:s + POLICY_BATCH]
            pad = np.concatenate([idx, np.repeat(idx[-1:], POLICY_BATCH - len(idx))])
            m = jax.device_get(run(jnp.asarray(policy_q(policy[pad]))))
            k = len(idx)
            out["cl_collisions"][idx] = np.asarray(m.hv_collisions)[:k].sum(1)
            out["cl_unsafe_vetoed"][idx] = np.asarray(m.unsafe_actions)[:k].sum(1)
            out["cl_lane_changes"][idx] = np.asarray(m.lane_changes)[:k].sum(1)
            sp = np.asarray(m.speed_sum)[:k] / np.maximum(np.asarray(m.n_samples)[:k], 1)
            out["cl_mean_speed"][idx] = sp.mean(1)
    return out
