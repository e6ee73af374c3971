"""Decision instant (every SimConfig.decision_period): far TVs leave and free slots respawn (while fewer than
SimParams.keep_tvs TVs are in the scene when it is set, so the scene keeps its density), then every
vehicle (HV first, a sequential scan so two vehicles never claim the same gap in the same instant) reads its
dynamic cells (kernels.cells, eqs. 3-4), picks an MDP action (HV: greedy Q or an explicit action; TVs: the
MDP's TV probabilities restricted to what their stricter cells allow), the cells' safety veto replaces an
unsafe action by maintain, and the action starts a maneuver (docs/model.md §8):

- maintain holds the current speed for ``hv_hold`` (HV) / ``tv_maintain_hold`` (TV) seconds; accelerate
  raises the set-point by ControllerParams.accel_increment up to the type's (HV: ``hv_v_max``) top speed;
  brake lowers it to brake_factor x speed (not below the type's v_min) for ``brake_hold``. Every maneuver
  also keeps the gap of eq. (22) to its leader (physics): the set-point never overrides the gap.
- a lane change follows the Algorithm-2 path with kappa_bar = min(kappa_design, kappa_margin mu g / V^2),
  rounded down to the precomputed path table, and ends within lc_done_dist / lc_done_angle of the target
  lane centre after the path's end (close_lane_changes).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxdrive import road as rd
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import batching, cells, traffic
from jaxdrive.kernels import control as ctl
from jaxdrive.kernels import vehicle as veh
from jaxdrive.kernels.traffic import ACCELERATE, BRAKE, LEFT, MAINTAIN, RIGHT
from jaxdrive.sim import events
from jaxdrive.sim.config import HV, SimConfig, SimParams
from jaxdrive.sim.physics import headways
from jaxdrive.sim.scenes import draw_lane, draw_type, spawn_clear
from jaxdrive.sim.state import SimState, lane_sets, vehicle_state


@functools.partial(jax.jit, static_argnames="n_lanes")  # traced once, not per view (decide takes two a vehicle)
def occupancy(i, s, v, length, headway, lanes, acc, valid, n_lanes, lane_i, cell_dt, brake_light=-0.5):
    """Dynamic-cell occupancy (eqs. 3-4) of vehicle i's 3x3 block -> 8 neighbour bits (FL..BR, off-road 0).

    Adapter over kernels.cells.occupancy: ego i is the "HV" of the grid (cell L = dT_i V_i + l_i, eq. 3);
    every other valid vehicle j is a "TV" with its own headway dT_j, lanes min..max of ``lanes[j]`` (own,
    target, measured), cell L_j = dT_j V_j + l_j + |dV| dt centred at s_j + dV dt / 2, extended backward by
    its braking distance (-a_j) dt^2 / 2 when its brake light is lit (a_j < brake_light). A vehicle in the
    ego's own lane in the middle row counts as front (ahead) or back (behind).
    """
    N = s.shape[0]
    W = 1.0  # lanes are passed as indices: ego "d" = lane centre in lane-width units
    brake = acc < brake_light
    tvs = cells.Vehicles(s=s, d=jnp.zeros_like(s), v=v, length=length, width=jnp.zeros_like(s),
                         signal=jnp.zeros_like(s), brake=brake.astype(s.dtype))
    ego = cells.Vehicles(s=s[i], d=lane_i + 0.5, v=v[i], length=length[i], width=0.0, signal=0.0, brake=0.0)
    cp = cells.CellParams(dT_hv=headway[i], dT_tv=headway, dt=cell_dt, a_brake=jnp.maximum(-acc, 0.0))
    others = valid & (jnp.arange(N) != i)
    occ, _ = cells.occupancy(ego, tvs, others, W, n_lanes, cp, lanes=(jnp.min(lanes, -1), jnp.max(lanes, -1)),
                             fold_own_lane=True)
    return cells.neighbour_bits(occ)


def safe_actions(b, lane, n_lanes):
    """(5,) bool: actions the 8 neighbour bits allow (the MDP's accident rule, kernels.traffic.unsafe)."""
    fam = traffic.family(lane, n_lanes)
    return ~jax.vmap(lambda a: traffic.unsafe(b, fam, a))(jnp.arange(traffic.N_ACTIONS))


def hv_view(state: SimState, params: SimParams, road: rd.Road):
    """What the HV's policy sees now: (neighbour bits, curvature mode, lane, full MDP state index)."""
    s, d, _ = rd.global_to_frenet(road, state.x[:, veh.X], state.x[:, veh.Y])
    N = s.shape[0]
    lanes = lane_sets(state.lane, state.target, rd.lane_of(road, d))
    length = params.types.length[state.vtype]
    lane = state.lane[HV]
    bits = occupancy(HV, s, state.x[:, veh.VX], length, headways(params, N), lanes, state.acc, state.valid,
                     road.n_lanes, lane, params.cell_dt, params.brake_light)
    kappa = rd.curvature_mode(road, s[HV], params.lookahead, params.kappa_threshold)
    idx = kappa * traffic.N_STATES + traffic.encode(bits, traffic.family(lane, road.n_lanes))
    return bits, kappa, lane, idx


def decide(state: SimState, key, params: SimParams, road: rd.Road, q, cfg: SimConfig, hv_action=None):
    """Decision instant: despawn/respawn TVs, then every vehicle (HV first) picks and starts a maneuver.

    The HV takes the first argmax of ``q[kappa, index]``, or ``hv_action`` (int, may be traced) if given;
    state.hv_action is the action executed (after the veto; the running maneuver while one is busy)."""
    if not cfg.cell_tvs and params.scenario is None:
        raise ParameterError("cell_tvs", "True without scenario TV models (sim.scenario)", False)
    N = state.x.shape[0]
    n_lanes = road.n_lanes
    types = params.types
    s, d, th = rd.global_to_frenet(road, state.x[:, veh.X], state.x[:, veh.Y])
    v = state.x[:, veh.VX]
    is_hv = jnp.arange(N) == HV
    far = jnp.abs(s - s[HV]) > params.despawn
    valid = state.valid & ~(far & ~is_hv)
    lanes0 = lane_sets(state.lane, state.target, rd.lane_of(road, d))
    kappa = rd.curvature_mode(road, s[HV], params.lookahead, params.kappa_threshold)
    keys = jax.random.split(key, N)
    headway = headways(params, N)

    # per-slot fields packed by dtype (F32, I32 with the lane sets, BOOL): a slot's spawn and its decision each
    # write one row per group (a dynamic-update-slice per group in the program, not one per field; same values)
    F0 = dict(s=s, v=v, length=types.length[state.vtype], timer=state.timer, v_set=state.v_set, lc_s0=state.lc_s0,
              lc_d0=state.lc_d0, acc=state.acc)
    I0 = dict(vtype=state.vtype, lane=state.lane, target=state.target, maneuver=state.maneuver, lc_k=state.lc_k)
    B0 = dict(valid=valid, born=jnp.zeros(N, bool))
    dtypes = {k: a.dtype for k, a in (F0 | I0 | B0).items()}
    col = {**{k: ("F", n) for n, k in enumerate(F0)}, **{k: ("I", n) for n, k in enumerate(I0)},
           **{k: ("B", n) for n, k in enumerate(B0)}}
    LANES = len(I0)  # the lane sets: columns LANES.. of I
    get = lambda c, name: c[col[name][0]][:, col[name][1]].astype(dtypes[name])
    field = lambda rows, name: rows[col[name][0]][col[name][1]].astype(dtypes[name])  # of one slot's group rows
    carry0 = dict(x=state.x, F=jnp.stack(list(F0.values()), -1), I=jnp.concatenate(
        [jnp.stack(list(I0.values()), -1), lanes0.astype(state.lane.dtype)], -1), B=jnp.stack(list(B0.values()), -1),
                  n_tv=jnp.sum(valid & ~is_hv), n_lc=jnp.zeros((), jnp.int32),
                  n_tv_lc=jnp.zeros((), jnp.int32), n_unsafe=jnp.zeros((), jnp.int32), hv_bits=state.hv_bits,
                  hv_index=state.hv_index, hv_action=state.hv_action)

    def put_rows(c, i, cond, vals, rows=None):
        """Row i of every group set to ``vals`` (name: value; lanes: (3,)) where ``cond``, kept elsewhere (``rows``:
        the groups' rows i when the caller has read them)."""
        for g in ("F", "I", "B"):
            row = c[g][i] if rows is None else rows[g]
            new = [vals.get(k, row[n]) for k, (gg, n) in col.items() if gg == g]
            if g == "I":
                new += list(vals["lanes"]) if "lanes" in vals else [row[LANES + k] for k in range(3)]
            new = jnp.stack([jnp.asarray(a).astype(c[g].dtype) for a in new])
            c[g] = c[g].at[i].set(jnp.where(cond, new, row))
        return c

    # every slot's random draws before the scan (they do not depend on it): one batched RNG call each instead of
    # one per slot inside the loop; the same values (keys[i] split into spawn, -, action, -)
    sub = jax.vmap(lambda k: jax.random.split(k, 4))(keys)
    u_spawn = jax.vmap(lambda k: jax.random.uniform(k, (6,)))(sub[:, 0])
    gumbel_act = jax.vmap(lambda k: jax.random.gumbel(k, (traffic.N_ACTIONS,), jnp.float32))(sub[:, 2])

    def body(c, xs):
        i, u, g_act = xs
        c = dict(c)
        g = lambda name: get(c, name)
        # ---- respawn slot i (TVs only), outside the HV's view
        dist = params.spawn_min + u[1] * (params.spawn_max - params.spawn_min)
        # the values read from the groups before their rows are written, computed once into buffers (XLA:CPU would
        # fuse the reads into later consumers, which then need a copy of each group per slot)
        rows0, s_hv = batching.materialize(({grp: c[grp][i] for grp in ("F", "I", "B")}, g("s")[HV]))
        s_new = s_hv + jnp.where(u[0] < 0.5, dist, -dist)
        lane_new = draw_lane(u[2], n_lanes)
        t_new = draw_type(u[3], params.type_probs)
        vmin, vmax = types.v_min[t_new], types.v_max[t_new]
        v_new = vmin + u[4] * (vmax - vmin)
        len_new = types.length[t_new]
        clear = spawn_clear(s_new, v_new, lane_new, len_new, g("s"), g("v"), c["I"][:, LANES:], g("valid"),
                            g("length"), params)
        under = (params.keep_tvs < 0) | (c["n_tv"] < params.keep_tvs)  # the scene's TV count (density) held
        do_spawn = (i != HV) & ~field(rows0, "valid") & ~state.wreck[i] & (params.spawn > 0.5) \
            & (u[5] < params.spawn_prob) & clear & under  # a wreck's slot stays it
        c["n_tv"] = c["n_tv"] + do_spawn
        Xn, Yn, thn = rd.frenet_to_global(road, s_new, rd.lane_center(road, lane_new))
        x_new = vehicle_state(v_new, Xn, Yn, thn, types.vehicle.wheel_radius[t_new])
        c["x"] = c["x"].at[i].set(jnp.where(do_spawn, x_new, c["x"][i]))
        c = put_rows(c, i, do_spawn, dict(s=s_new, v=v_new, valid=True, vtype=t_new, length=len_new, lane=lane_new,
                                       target=lane_new, maneuver=MAINTAIN, timer=0.0, v_set=v_new, acc=0.0, born=True,
                                       lanes=(lane_new,) * 3), rows0)
        # ---- decision of vehicle i: own view (HV: cell_dt) and the stricter tv_cell_dt view both must allow it
        rows = batching.materialize({grp: c[grp][i] for grp in ("F", "I", "B")})
        r = lambda name: field(rows, name)
        lane_i = r("lane")
        busy = (r("target") != lane_i) | (r("timer") > 0.0)
        decide_i = r("valid") & ~busy
        cell_i = jnp.where(i == HV, params.cell_dt, params.tv_cell_dt)
        view = lambda dt: occupancy(i, g("s"), g("v"), g("length"), headway, c["I"][:, LANES:], g("acc"), g("valid"),
                                    n_lanes, lane_i, dt, params.brake_light)
        # both views as one vmapped occupancy (one copy of the cell test in the program)
        views = lambda: jax.vmap(view)(jnp.stack([jnp.asarray(cell_i, jnp.float32),
                                                  jnp.asarray(params.tv_cell_dt, jnp.float32)]))
        if cfg.cell_tvs:
            bits_view, bits_strict = views()
        else:  # a TV's bits decide nothing (it maintains, below): only the HV's are computed (i is unbatched)
            none = lambda: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(views))
            bits_view, bits_strict = jax.lax.cond(i == HV, views, none)
        safe = safe_actions(bits_view, lane_i, n_lanes) & safe_actions(bits_strict, lane_i, n_lanes)
        idx = traffic.encode(bits_view, traffic.family(lane_i, n_lanes))
        a_hv = (jnp.argmax(q[kappa, idx]) if hv_action is None else jnp.asarray(hv_action)).astype(jnp.int32)
        w = params.tv_probs * safe
        w = jnp.where(params.tv_random > 0.5, w, jnp.eye(traffic.N_ACTIONS)[MAINTAIN])
        a_tv = jnp.argmax(g_act + jnp.log(jnp.maximum(w, 1e-30)))  # jax.random.categorical's Gumbel-max draw
        a_tv = jnp.where(safe[a_tv], a_tv, MAINTAIN)
        if params.scenario is not None:  # IDM + MOBIL TVs change lanes every mobil_period (sim.lanechange)
            a_tv = jnp.where(params.scenario.model[i] == events.CELL, a_tv, MAINTAIN)
        a_raw = jnp.where(i == HV, a_hv, a_tv)
        ok = safe[a_raw] & (a_raw >= 0) & (a_raw < traffic.N_ACTIONS)  # an invalid action counts as unsafe
        a = jnp.where(ok, a_raw, MAINTAIN)
        # ---- start the maneuver: speed set-point (never overriding the gap of eq. 22) or a lane change
        vi = r("v")
        vt = r("vtype")
        v_top = jnp.where(i == HV, params.hv_v_max, types.v_max[vt])
        v_low = jnp.where(i == HV, 0.0, types.v_min[vt])
        lc = (a == LEFT) | (a == RIGHT)
        base = jnp.where(a == ACCELERATE, jnp.maximum(r("v_set"), vi), vi)
        target_v = ctl.speed_target(jnp.where(lc, MAINTAIN, a), base, params.ctrl)
        v_set = jnp.where(a == BRAKE, jnp.maximum(target_v, v_low), jnp.minimum(target_v, v_top))
        hold = jnp.where((i != HV) & (a == MAINTAIN), params.tv_maintain_hold, params.hv_hold)
        hold = jnp.where(a == BRAKE, params.brake_hold, hold)
        if params.scenario is not None:  # IDM TVs hold nothing: their timer is sim.lanechange's rest
            hold = jnp.where(params.scenario.model[i] == events.CELL, hold, 0.0)
        tgt = lane_i + jnp.where(a == LEFT, -1, jnp.where(a == RIGHT, 1, 0))
        lc_k = events.path_index(vi, params) if params.scenario is None else events.tv_path_index(i, vi, params)
        lanes_i = rows["I"][LANES:]
        c = put_rows(c, i, decide_i, dict(maneuver=a, v_set=v_set, timer=jnp.where(lc, 0.0, hold), target=tgt,
                                       lc_k=jnp.where(lc, lc_k, r("lc_k")),
                                       lc_s0=jnp.where(lc, r("s"), r("lc_s0")),
                                       lc_d0=jnp.where(lc, rd.lane_center(road, lane_i), r("lc_d0")),
                                       lanes=(lanes_i[0], tgt, lanes_i[2])), rows)
        is0 = decide_i & (i == HV)
        c["n_lc"] = c["n_lc"] + (is0 & lc)
        c["n_tv_lc"] = c["n_tv_lc"] + (decide_i & (i != HV) & lc)
        c["n_unsafe"] = c["n_unsafe"] + (is0 & ~ok)
        c["hv_bits"] = jnp.where(i == HV, bits_view, c["hv_bits"])
        c["hv_index"] = jnp.where(i == HV, kappa * traffic.N_STATES + idx, c["hv_index"])
        c["hv_action"] = jnp.where(i == HV, jnp.where(busy, r("maneuver"), a), c["hv_action"])  # busy: kept
        return c, None

    c, _ = jax.lax.scan(body, batching.like(carry0, keys, q), (jnp.arange(N), u_spawn, gumbel_act))  # batched
    c = c | {k: get(c, k) for k in col}
    m = state.metrics
    m = m._replace(lane_changes=m.lane_changes + c["n_lc"], tv_lane_changes=m.tv_lane_changes + c["n_tv_lc"],
                   unsafe_actions=m.unsafe_actions + c["n_unsafe"])
    fresh = c["valid"] != state.valid  # a vehicle that just left or (re)spawned cannot be in an old overlap
    overlap = state.overlap & ~fresh[:, None] & ~fresh[None, :]
    lc_wish = jnp.where(fresh | c["born"], 0.0, state.lc_wish)  # a new vehicle: no wish
    return state._replace(x=c["x"], valid=c["valid"], vtype=c["vtype"], lane=c["lane"], target=c["target"],
                          maneuver=c["maneuver"], timer=c["timer"], v_set=c["v_set"], lc_k=c["lc_k"],
                          lc_s0=c["lc_s0"], lc_d0=c["lc_d0"], acc=c["acc"], overlap=overlap,
                          hv_bits=c["hv_bits"], hv_index=c["hv_index"], hv_action=c["hv_action"], metrics=m,
                          lc_wish=lc_wish)


def close_lane_changes(state: SimState, params: SimParams, road: rd.Road, s, d, th):
    """Lane changes that ended: past the path's end within lc_done_dist / lc_done_angle of the target lane
    centre (done), or lc_timeout beyond it (force-closed in the measured lane). Returns (lane, target,
    maneuver, changing-before, timed out)."""
    changing = state.target != state.lane
    u = s - state.lc_s0
    lc_len = params.lc_len[state.lc_k]
    psi_rel = ctl.wrap_angle(state.x[:, veh.PSI] - th)
    done = changing & (u >= lc_len) & (jnp.abs(d - rd.lane_center(road, state.target)) < params.lc_done_dist) & (
        jnp.abs(psi_rel) < params.lc_done_angle)
    timeout = changing & (u > lc_len + params.lc_timeout)
    new_lane = jnp.where(timeout, rd.lane_of(road, d), state.target)
    close = done | timeout
    lane = jnp.where(close, new_lane, state.lane)
    target = jnp.where(close, new_lane, state.target)
    maneuver = jnp.where(close, MAINTAIN, state.maneuver)
    return lane, target, maneuver, changing, timeout
