"""Scenes: the safe-spawn rule shared by random scenes and respawning TVs, random dense scenes (one traced, or a
batch built on the host in one pass: ``random_scenes``), fixed ones."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import road as rd
from jaxdrive import xla_options
from jaxdrive.errors import check_int
from jaxdrive.kernels import batching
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

    (s, lane, v, typ, val), _ = jax.lax.scan(body, batching.like((s0, lane0, v0, typ0, val0), kt), jnp.arange(1, N))
    return Scene(s, lane, v, typ, val)


# The draws' jit: threefry under XLA:CPU's fusion emitters and LLVM -O3 compiles in ~14 s (4096 scenes x 32 slots,
# load 13), with the classic emitters and -O1 in ~1.5 s and runs about as fast (integer hashing: the same bits).
DRAW_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1}


@functools.lru_cache(maxsize=16)
def _scene_draws(n_vehicles: int, tries: int):
    """jit(vmap): keys -> random_scene's uniforms: (2,) for the HV, (n_vehicles - 1, tries, 4) for the TV slots."""
    def one(key):
        kh, kt = jax.random.split(key)
        slot = lambda i: jax.vmap(lambda k: jax.random.uniform(k, (4,)))(jax.random.split(jax.random.fold_in(kt, i),
                                                                                              tries))
        return jax.random.uniform(kh, (2,)), jax.vmap(slot)(jnp.arange(1, n_vehicles))

    return jax.jit(jax.vmap(one), **xla_options.jit_kwargs(DRAW_OPTIONS))


def random_scenes(keys, n_vehicles: int, params: SimParams, road: rd.Road, n_tvs, s_hv=50.0,
                  span=(-120.0, 160.0), hv_speed=(20.0, 26.0), tries: int = 8) -> Scene:
    """Host: ``jax.vmap(random_scene)`` over (keys, n_tvs) with the same bits, built in one pass: the draws in one
    small jit, the sequential placement (each slot against the slots placed before it, all scenes at once, a
    further try only for the scenes whose earlier tries failed) in NumPy float32 with spawn_clear's arithmetic.
    ``n_tvs``: an int or one count per key."""
    N = check_int("n_vehicles", n_vehicles, 2, 4096)
    tries = check_int("tries", tries, 1, 64)
    keys = jnp.asarray(keys)
    B = keys.shape[0]
    n_tvs = np.broadcast_to(np.asarray(n_tvs, np.int64), (B,))
    types = params.types
    u, uu = (np.asarray(x) for x in _scene_draws(N, tries)(keys))
    f32 = np.float32
    n_lanes = road.n_lanes
    lanes_of = lambda x: np.minimum((x * f32(n_lanes)).astype(np.int32), np.int32(n_lanes - 1))  # draw_lane
    cum = np.asarray(jnp.cumsum(params.type_probs), np.float32)  # draw_type's bounds
    v_min, v_max = np.asarray(types.v_min, np.float32), np.asarray(types.v_max, np.float32)
    length = np.asarray(types.length, np.float32)
    fma = lambda a, b, c: (np.float64(a) * b + c).astype(np.float32)  # XLA:CPU's fused a * b + c (one rounding)
    sn = fma(f32(span[1] - span[0]), uu[..., 0], f32(s_hv + span[0]))
    ln = lanes_of(uu[..., 1])
    tn = np.minimum((uu[..., 2, None] > cum).sum(-1), len(cum) - 1).astype(np.int32)
    vn = fma(uu[..., 3], v_max[tn] - v_min[tn], v_min[tn])
    hw_hv, hw_tv = f32(params.hv_headway), f32(params.tv_headway)
    g0, margin = f32(params.standstill_gap), f32(params.spawn_margin)
    two_decel = f32(2.0 * params.spawn_decel)
    s = np.zeros((B, N), f32)
    lane = np.zeros((B, N), np.int32)
    v = np.zeros((B, N), f32)
    typ = np.zeros((B, N), np.int32)
    val = np.zeros((B, N), bool)
    s[:, 0], lane[:, 0], v[:, 0], val[:, 0] = f32(s_hv), lanes_of(u[:, 0]), fma(
        f32(hv_speed[1] - hv_speed[0]), u[:, 1], f32(hv_speed[0])), True
    hw_prev = np.where(np.arange(N) == 0, hw_hv, hw_tv)  # headway of a placed vehicle following the new one
    for i in range(1, N):
        c_s, c_l, c_v, c_t = sn[:, i - 1], ln[:, i - 1], vn[:, i - 1], tn[:, i - 1]
        todo = np.flatnonzero(i <= n_tvs)  # scenes still placing; each takes its first clear try
        for k in range(tries):
            if todo.size == 0:
                break
            ns, nl, nv, nt = c_s[todo, k, None], c_l[todo, k, None], c_v[todo, k, None], c_t[todo, k]
            ps, pv = s[todo, :i], v[todo, :i]
            in_lane = (lane[todo, :i] == nl) & val[todo, :i]
            ahead = ps > ns
            gap = np.abs(ps - ns) - f32(0.5) * (length[typ[todo, :i]] + length[nt][:, None])
            v_f = np.where(ahead, nv, pv)
            v_l = np.where(ahead, pv, nv)
            hw = np.where(ahead, hw_tv, hw_prev[:i])
            need = g0 + hw * v_f + np.maximum(v_f - v_l, f32(0.0)) ** 2 / two_decel + margin
            ok = ~np.any(in_lane & (gap < need), axis=-1)
            put = todo[ok]
            s[put, i], lane[put, i], v[put, i], typ[put, i], val[put, i] = ns[ok, 0], nl[ok, 0], nv[ok, 0], nt[ok], True
            todo = todo[~ok]
    return Scene(jnp.asarray(s), jnp.asarray(lane), jnp.asarray(v), jnp.asarray(typ), jnp.asarray(val))


def fixed_scene(n_vehicles: int, entries) -> Scene:
    """Scene from [(s, lane, v, type)] (HV first), padded with invalid slots to n_vehicles."""
    k = len(entries)
    rows = list(entries) + [(0.0, 0, 0.0, 0)] * (n_vehicles - k)
    col = lambda j, dt: jnp.asarray([r[j] for r in rows], dt)
    return Scene(col(0, jnp.float32), col(1, jnp.int32), col(2, jnp.float32), col(3, jnp.int32),
                 jnp.arange(n_vehicles) < k)
