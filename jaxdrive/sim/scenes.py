"""Scenes: the safe-spawn rule shared by random scenes and respawning TVs, random dense scenes, fixed ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxdrive import road as rd
from jaxdrive.errors import check_int
from jaxdrive.sim.config import SimParams
from jaxdrive.sim.physics import headways
from jaxdrive.sim.state import Scene


def spawn_clear(s_new, v_new, lane_new, len_new, s, v, lanes, valid, length, params: SimParams):
    """True when no valid vehicle in lane_new is within a safe following distance of a new TV at s_new:
    standstill gap + headway x follower speed + speed difference closed at spawn_decel + spawn_margin."""
    headway = headways(params, s.shape[0])
    in_lane = jnp.any(lanes == lane_new, axis=-1) & valid
    ahead = s > s_new  # existing vehicle ahead of the newcomer
    gap = jnp.abs(s - s_new) - 0.5 * (length + len_new)
    v_f = jnp.where(ahead, v_new, v)
    v_l = jnp.where(ahead, v, v_new)
    hw = jnp.where(ahead, params.tv_headway, headway)
    need = (params.standstill_gap + hw * v_f + jnp.maximum(v_f - v_l, 0.0) ** 2 / (2.0 * params.spawn_decel)
            + params.spawn_margin)
    return ~jnp.any(in_lane & (gap < need))


def draw_type(u, type_probs):
    """Vehicle type index from a uniform draw u and the spawn mix."""
    return jnp.minimum(jnp.sum(u > jnp.cumsum(type_probs)), type_probs.shape[-1] - 1).astype(jnp.int32)


def draw_lane(u, n_lanes: int):
    return jnp.minimum((u * n_lanes).astype(jnp.int32), n_lanes - 1)


def random_scene(key, n_vehicles: int, params: SimParams, road: rd.Road, n_tvs=None, s_hv=50.0,
                 span=(-120.0, 160.0), hv_speed=(20.0, 26.0), tries: int = 8) -> Scene:
    """Random dense scene: HV in a random lane at s_hv, up to n_tvs TVs (int, or traced int32) placed one
    after the other in [s_hv + span[0], s_hv + span[1]], each at the first of ``tries`` draws that is
    spawn_clear (a slot whose draws all fail stays empty)."""
    N = check_int("n_vehicles", n_vehicles, 2, 4096)
    tries = check_int("tries", tries, 1, 64)
    if n_tvs is None:
        n_tvs = N - 1
    elif isinstance(n_tvs, int | float):  # may also be traced (one TV count per scene under vmap)
        n_tvs = check_int("n_tvs", n_tvs, 0, N - 1)
    n_lanes = road.n_lanes
    kh, kt = jax.random.split(key)
    u = jax.random.uniform(kh, (2,))
    hv_lane = draw_lane(u[0], n_lanes)
    v_hv = hv_speed[0] + u[1] * (hv_speed[1] - hv_speed[0])
    s0 = jnp.zeros(N).at[0].set(s_hv)
    lane0 = jnp.zeros(N, jnp.int32).at[0].set(hv_lane)
    v0 = jnp.zeros(N).at[0].set(v_hv)
    typ0 = jnp.zeros(N, jnp.int32)
    val0 = jnp.zeros(N, bool).at[0].set(True)
    types = params.types

    def body(c, i):
        s, lane, v, typ, val = c
        ks = jax.random.split(jax.random.fold_in(kt, i), tries)
        ok_any = jnp.zeros((), bool)
        pick = (s[0], lane[0], v[0], typ[0])
        for k in range(tries):
            uu = jax.random.uniform(ks[k], (4,))
            sn = s_hv + span[0] + uu[0] * (span[1] - span[0])
            ln = draw_lane(uu[1], n_lanes)
            tn = draw_type(uu[2], params.type_probs)
            vmin, vmax = types.v_min[tn], types.v_max[tn]
            vn = vmin + uu[3] * (vmax - vmin)
            lanes = jnp.stack([lane, lane, lane], -1)
            ok = spawn_clear(sn, vn, ln, types.length[tn], s, v, lanes, val, types.length[typ], params)
            take = ok & ~ok_any
            pick = tuple(jnp.where(take, a, b) for a, b in zip((sn, ln, vn, tn), pick))
            ok_any = ok_any | ok
        use = ok_any & (i <= n_tvs)
        s = s.at[i].set(jnp.where(use, pick[0], s[i]))
        lane = lane.at[i].set(jnp.where(use, pick[1], lane[i]))
        v = v.at[i].set(jnp.where(use, pick[2], v[i]))
        typ = typ.at[i].set(jnp.where(use, pick[3], typ[i]))
        val = val.at[i].set(use)
        return (s, lane, v, typ, val), None

    (s, lane, v, typ, val), _ = jax.lax.scan(body, (s0, lane0, v0, typ0, val0), jnp.arange(1, N))
    return Scene(s, lane, v, typ, val)


def fixed_scene(n_vehicles: int, entries) -> Scene:
    """Scene from [(s, lane, v, type)] (HV first), padded with invalid slots to n_vehicles."""
    k = len(entries)
    rows = list(entries) + [(0.0, 0, 0.0, 0)] * (n_vehicles - k)
    col = lambda j, dt: jnp.asarray([r[j] for r in rows], dt)
    return Scene(col(0, jnp.float32), col(1, jnp.int32), col(2, jnp.float32), col(3, jnp.int32),
                 jnp.arange(n_vehicles) < k)
