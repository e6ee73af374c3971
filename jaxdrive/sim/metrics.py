"""Per-block measurements (collisions with attribution, HV gap and time-to-collision, hard braking, lane
departure, off-road) accumulated into Metrics, and summarize() for JSON. Per-quantity measurements return
(value, valid) pairs in the style of waymax metrics; Metrics stores the running aggregate (onset counts,
minima with inf = never measured)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import road as rd
from jaxdrive.kernels import geometry
from jaxdrive.kernels import vehicle as veh
from jaxdrive.sim.config import HV, SimParams
from jaxdrive.sim.state import Metrics, SimState

CLOSING_EPS = 1e-3  # closing speeds below this count as not closing in (no TTC) [m/s]


def leader_gap(s, length, leader, i=HV):
    """(gap, valid): bumper-to-bumper gap of vehicle i to its leader [m]; valid = it has one."""
    li = leader[i]
    lj = jnp.maximum(li, 0)
    return s[lj] - s[i] - 0.5 * (length[i] + length[lj]), li >= 0


def time_to_collision(gap, gap_valid, v, leader, i=HV):
    """(ttc, valid): bumper gap / closing speed of vehicle i to its leader, 0 once the gap is closed (contact or
    overlap: never negative); valid = a leader and closing in (undefined otherwise)."""
    closing = v[i] - v[jnp.maximum(leader[i], 0)]
    valid = gap_valid & (closing > CLOSING_EPS)
    return jnp.maximum(gap, 0.0) / jnp.maximum(closing, CLOSING_EPS), valid


def collisions(x, length, width, valid, s, changing, overlap_prev):
    """Collision onsets of one block: (overlap (N, N), new pairs i<j (N, N), responsible slot (N, N)).

    Responsible: the vehicle changing lane if exactly one of the pair does, else the follower (smaller s)."""
    N = x.shape[0]
    ov = geometry.sat_overlap(x[:, veh.X], x[:, veh.Y], x[:, veh.PSI], length, width)
    ov = ov & valid[:, None] & valid[None, :]
    onset_u = ov & ~overlap_prev & jnp.triu(jnp.ones((N, N), bool), 1)
    behind_i = s[:, None] < s[None, :]  # i is the follower of pair (i, j)
    ch = changing
    resp_i = jnp.where(ch[None, :] & ~ch[:, None], False, jnp.where(ch[:, None] & ~ch[None, :], True, behind_i))
    responsible = jnp.where(resp_i, jnp.arange(N)[:, None], jnp.arange(N)[None, :])
    return ov, onset_u, responsible


def measure(state: SimState, params: SimParams, road: rd.Road, s, d, length, width, changing, lane, target,
            timeouts, block_period):
    """Metrics and onset state after one block (state.x, state.t already advanced; lane/target closed)."""
    x, valid = state.x, state.valid
    N = x.shape[0]
    ov, onset_u, responsible = collisions(x, length, width, valid, s, changing, state.overlap)
    n_on = jnp.sum(onset_u)
    hv_inv = onset_u & ((jnp.arange(N)[:, None] == HV) | (jnp.arange(N)[None, :] == HV))
    m = state.metrics
    v0 = x[HV, veh.VX]
    gap, gap_ok = leader_gap(s, length, state.leader)
    ttc, ttc_ok = time_to_collision(gap, gap_ok, x[:, veh.VX], state.leader)
    gap = jnp.where(gap_ok, gap, jnp.inf)
    ttc = jnp.where(ttc_ok, ttc, jnp.inf)
    a_meas = (v0 - state.v_prev) / block_period
    hb = a_meas < params.hard_brake
    dep = (lane[HV] == target[HV]) & (jnp.abs(d[HV] - rd.lane_center(road, lane[HV])) > 0.5 * road.lane_width)
    off = ~rd.on_road(road, d[HV], 0.5 * width[HV])
    flags = jnp.stack([hb, dep, off])
    onsets = flags & ~state.flags
    first_t = jnp.where(jnp.isinf(m.first_collision_t) & (n_on > 0), state.t, m.first_collision_t)
    m = m._replace(
        collisions=m.collisions + n_on,
        hv_collisions=m.hv_collisions + jnp.sum(hv_inv),
        tv_caused=m.tv_caused + jnp.sum(onset_u & (responsible != HV)),
        hv_caused=m.hv_caused + jnp.sum(onset_u & (responsible == HV)),
        first_collision_t=first_t,
        lc_timeouts=m.lc_timeouts + jnp.sum(timeouts & valid),
        hard_brakes=m.hard_brakes + onsets[0],
        lane_departures=m.lane_departures + onsets[1],
        off_road=m.off_road + onsets[2],
        min_gap=jnp.minimum(m.min_gap, gap),
        min_ttc=jnp.minimum(m.min_ttc, ttc),
        speed_sum=m.speed_sum + v0,
        n_samples=m.n_samples + 1,
        distance=s[HV] - state.s_start,
    )
    return state._replace(overlap=ov, flags=flags, v_prev=v0, metrics=m)


def summarize(metrics: Metrics, seeds=None) -> dict:
    """Per-scene lists and aggregates of (batched) Metrics, JSON-ready (None = never measured)."""
    m = jax.tree.map(lambda a: np.atleast_1d(np.asarray(a)), metrics)
    n = m.collisions.shape[0]
    fin = lambda a: [None if not np.isfinite(x) else float(x) for x in a]
    mean_speed = m.speed_sum / np.maximum(m.n_samples, 1)
    per = {
        "collisions": m.collisions.tolist(), "hv_collisions": m.hv_collisions.tolist(),
        "tv_caused_collisions": m.tv_caused.tolist(), "hv_caused_collisions": m.hv_caused.tolist(),
        "first_collision_t": fin(m.first_collision_t), "lane_changes": m.lane_changes.tolist(),
        "tv_lane_changes": m.tv_lane_changes.tolist(), "unsafe_actions": m.unsafe_actions.tolist(),
        "lc_timeouts": m.lc_timeouts.tolist(), "hard_brakes": m.hard_brakes.tolist(),
        "lane_departures": m.lane_departures.tolist(), "off_road": m.off_road.tolist(),
        "mean_speed": [float(x) for x in mean_speed], "min_gap": fin(m.min_gap), "min_ttc": fin(m.min_ttc),
        "distance": [float(x) for x in m.distance],
    }
    if seeds is not None:
        per["seed"] = [int(s) for s in np.atleast_1d(seeds)]
    gaps = m.min_gap[np.isfinite(m.min_gap)]
    ttcs = m.min_ttc[np.isfinite(m.min_ttc)]
    agg = {
        "scenes": n, "collisions": int(m.collisions.sum()), "hv_collisions": int(m.hv_collisions.sum()),
        "tv_caused_collisions": int(m.tv_caused.sum()), "hv_caused_collisions": int(m.hv_caused.sum()),
        "lane_changes": int(m.lane_changes.sum()), "unsafe_actions": int(m.unsafe_actions.sum()),
        "hard_brakes": int(m.hard_brakes.sum()), "lane_departures": int(m.lane_departures.sum()),
        "off_road": int(m.off_road.sum()), "lc_timeouts": int(m.lc_timeouts.sum()),
        "mean_speed": float(mean_speed.mean()),
        "min_gap": float(gaps.min()) if gaps.size else None, "min_ttc": float(ttcs.min()) if ttcs.size else None,
    }
    if seeds is not None:
        agg["collision_seeds"] = [int(s) for s, c in zip(np.atleast_1d(seeds), m.collisions) if c > 0]
    return {"aggregate": agg, "per_scene": per}
