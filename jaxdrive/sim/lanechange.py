"""Lane changes of the IDM / MOBIL TVs (docs/model.md §9), decided per vehicle every mobil_period
(SimConfig; sim.rollout.blocks):

- keep-right MOBIL (kernels.idm.mobil_keep_right, Kesting, Treiber & Helbing 2007, European rules: a bias to the
  right lane, no overtaking on the right above V_CRIT) over the lanes left and right of the vehicle;
- MOBIL's safety criterion held for the whole manoeuvre (kernels.idm.gap_safe over the path's duration at
  constant speeds), for the new follower and for the vehicle behind its new leader;
- a wish (the same side chosen at every decision) held PERSIST_LEFT / PERSIST_RIGHT before the change starts (SUMO
  LC2013's hysteresis), and a rest of LC_REST after a lane change before the next decision;
- one claim per gap: of two vehicles starting into the same lane within CLAIM_HEADWAY of each other in the same
  decision, the lower slot goes first (the other decides again at the next);
- abort: while its body centre is still in the origin lane, a lane change whose new follower would have to
  brake harder than ABORT_FACTOR x b_safe returns to the origin lane centre on a fresh path from where it is:
  the path table scaled to the offset left (SimState.lc_scale), so the reference heading steps to 0, not to the
  mirrored path's opposite heading; a return is not aborted again.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxdrive import road as rd
from jaxdrive.kernels import idm
from jaxdrive.kernels import vehicle as veh
from jaxdrive.kernels.batching import materialize
from jaxdrive.kernels.reductions import argmin
from jaxdrive.kernels.traffic import LEFT, MAINTAIN, RIGHT
from jaxdrive.sim.config import MOBIL_PERIOD, SimParams
from jaxdrive.sim.events import CELL, HOLD, lane_neighbours, tv_path_index, with_type_speeds
from jaxdrive.sim.state import SimState, lane_sets

ABORT_FACTOR = 1.5  # abort when the new follower needs more than this x b_safe of braking [choice]
LC_REST = 3.0  # a vehicle decides again this long after the end of its last lane change [s] [choice]
CLAIM_HEADWAY = 2.0  # two starts into one lane closer than 0.5 (l_i + l_j) + this x speed clash [s] [choice]
# A wish must hold this long before the change starts [s], SUMO LC2013's accumulators (Erdmann 2014): keep right
# after KEEP_RIGHT_TIME = 5 s of a free right lane, a speed gain after ~2 s (a 10 % gain against its 0.2 threshold)
PERSIST_LEFT = 2.0
PERSIST_RIGHT = 5.0
KEEP_RIGHT_ACCEPTANCE = 7.0  # SUMO LC2013: acceptance time = this x max(1, v) [s per m/s]


def manoeuvre_time(i, v, params: SimParams, k=None):
    """Duration [s] of slot i's lane change at speed v: its path's length over the speed (floored at 1 m/s);
    ``k``: the path index (tv_path_index) when the caller has it."""
    return params.lc_len[tv_path_index(i, v, params) if k is None else k] / jnp.maximum(v, 1.0)


def lane_leaders(i, s, v, length, lanes, valid, n_lanes: int):
    """((gap, speed) ahead, (gap, speed) behind, slot behind) of vehicle i in every lane 0..n_lanes-1, stacked
    along a leading lane axis (events.lane_neighbours vmapped over the lanes: one copy in the program)."""
    return jax.vmap(lambda ln: lane_neighbours(i, s, v, length, lanes, valid, ln))(jnp.arange(n_lanes))


def keep_right_accels(vi, ahead, p, n_lanes: int):
    """(n_lanes,) IDM acceleration of vehicle i (speed vi, parameters p) behind the leader of each lane, limited
    by the slower leaders of every lane to its left (kernels.idm.keep_right_accel applied lane by lane: no
    overtaking on the right, generalised from two lanes to n)."""
    g, vl = ahead
    # computed once into a buffer: fused into the stack below, XLA:CPU evaluates lane k's output from all k lanes
    raw = materialize(idm.idm_accel(vi, vl, g, p))
    out, lim = [], jnp.inf
    for ln in range(n_lanes):
        out.append(jnp.minimum(raw[ln], lim))
        lim = jnp.minimum(lim, idm.keep_right_accel(jnp.inf, raw[ln], vi, vl[ln], g[ln]))
    return jnp.stack(out)


def mobil_choice(i, s, v, length, lanes, valid, lane, n_lanes: int, params: SimParams):
    """(action LEFT / RIGHT / MAINTAIN, margin over the threshold) of IDM slot i in ``lane``: keep-right MOBIL,
    safe for the manoeuvre's duration; of two acceptable sides the larger margin (the right one on a tie)."""
    return _mobil(i, s, v, length, lanes, valid, lane, n_lanes, params)[:2]


def _mobil(i, s, v, length, lanes, valid, lane, n_lanes: int, params: SimParams, horizon=None):
    """mobil_choice's (action, margin), the (gap, speed) ahead and ((gap, speed) behind, slot behind) in every
    lane (lane_leaders). ``horizon``: slot i's manoeuvre_time when the caller has it."""
    drivers = params.scenario.driver
    drv = lambda j: jax.tree.map(lambda a: a[j], drivers)
    p = drv(i)
    vi = v[i]
    ahead, behind, j_behind = lane_leaders(i, s, v, length, lanes, valid, n_lanes)
    eur = keep_right_accels(vi, ahead, p, n_lanes)
    at = lambda tree, ln: jax.tree.map(lambda a: a[jnp.clip(ln, 0, n_lanes - 1)], tree)
    lead, old_follow, j_of = at(ahead, lane), at(behind, lane), at(j_behind, lane)
    horizon = manoeuvre_time(i, vi, params) if horizon is None else horizon

    def side(dl):
        new_lead, new_follow, j_nf = at(ahead, lane + dl), at(behind, lane + dl), at(j_behind, lane + dl)
        m = idm.mobil_decision(vi, lead, new_lead, new_follow, old_follow, p, drv(j_nf), drv(j_of), length[i],
                               to_right=dl > 0, own=(at(eur, lane), at(eur, lane + dl)), horizon=horizon)
        ok = m.change & (lane + dl >= 0) & (lane + dl < n_lanes)
        return ok, jnp.where(ok, m.margin, -jnp.inf)

    ok_l, m_l = side(-1)
    ok_r, m_r = side(1)
    act = jnp.where(ok_r & (m_r >= m_l), RIGHT, jnp.where(ok_l, LEFT, MAINTAIN))
    return act.astype(jnp.int32), jnp.maximum(m_l, m_r), ahead, (behind, j_behind)


def keep_right_rate(i, s, v, length, lanes, valid, lane, params: SimParams):
    """Rate in [0, 1] at which a wish to the right accumulates (SUMO LC2013's keep-right): the seconds the lane
    to the right lets the vehicle drive at its top speed v_max (its driver's v0) before it reaches that lane's
    slower leader, (gap - s0 - v_max T) / (v_max - v_leader), over the acceptance time KEEP_RIGHT_ACCEPTANCE
    max(1, v); a leader as fast or none: 1."""
    (g, vl), _, _ = lane_neighbours(i, s, v, length, lanes, valid, lane + 1)
    return _keep_right_rate(g, vl, v[i], jax.tree.map(lambda a: a[i], params.scenario.driver))


def _keep_right_rate(g, vl, vi, p):
    """keep_right_rate from the (gap, speed) of the right lane's leader, the speed vi and driver p."""
    accept = KEEP_RIGHT_ACCEPTANCE * jnp.maximum(vi, 1.0)
    free_s = jnp.maximum(g - p.s0 - p.v0 * p.T, 0.0) / jnp.maximum(p.v0 - vl, 1e-3)
    free_s = jnp.where(jnp.isfinite(g) & (vl < p.v0), free_s, accept)
    return jnp.clip(free_s / accept, 0.0, 1.0)


def left_leaders(s, v, length, lanes, valid, n_lanes: int, params: SimParams, exclude=None):
    """(N,) slot of the leader that limits each IDM slot under "no overtaking on the right" (-1: none): of the
    nearest vehicles ahead in the lanes left of the vehicle's lanes, slower than it, the one whose IDM
    acceleration is the lowest; ``exclude`` (N,) bool: slots without one. Chosen at a block's start;
    keep_right_cap applies it at every step."""
    N = s.shape[0]
    drivers = params.scenario.driver
    idx = jnp.arange(N)

    def one(i):
        p = jax.tree.map(lambda a: a[i], drivers)
        own = jnp.min(lanes[i])

        def lane(ln):  # nearest vehicle ahead in lane ln, its IDM acceleration, whether it limits i
            inl = jnp.any(lanes == ln, -1) & valid & (idx != i) & (s > s[i])
            near, j = argmin(jnp.where(inl, s, jnp.inf))
            gap = s[j] - s[i] - 0.5 * (length[i] + length[j])
            # near != inf: some vehicle ahead in the lane (positions are finite; a NaN one counts, as in any(inl))
            return j, idm.idm_accel(v[i], v[j], gap, p), (near != jnp.inf) & (ln < own) & (v[j] < v[i])

        js, accs, uses = jax.vmap(lane)(jnp.arange(n_lanes - 1))  # one copy in the program
        best, a_best = jnp.int32(-1), jnp.inf
        for ln in range(n_lanes - 1):
            use = uses[ln] & (accs[ln] < a_best)
            best, a_best = jnp.where(use, js[ln], best), jnp.where(use, accs[ln], a_best)
        mine = params.scenario.model[i] != CELL
        return jnp.where(mine if exclude is None else mine & ~exclude[i], best, -1).astype(jnp.int32)

    return jax.vmap(one)(idx)


def keep_right_cap(a_cmd, vx, s, left, len_pair_left, params: SimParams):
    """a_cmd capped by kernels.idm.keep_right_accel behind each vehicle's left leader ``left`` (left_leaders;
    -1 none) at the step's speeds and positions; len_pair_left = half the two vehicles' lengths summed."""
    val = lambda a: jnp.where(left >= 0, a[jnp.maximum(left, 0)], 0.0)
    gap = jnp.where(left >= 0, val(s) - s - len_pair_left, jnp.inf)
    a_left = idm.idm_accel(vx, val(vx), gap, params.scenario.driver)
    return idm.keep_right_accel(a_cmd, a_left, vx, val(vx), gap)


def mobil_step(state: SimState, params: SimParams, road: rd.Road, period=MOBIL_PERIOD, sd=None) -> SimState:
    """A decision at the start of a block, ``period`` (SimConfig.mobil_period) after the last: IDM / MOBIL
    slots not changing lane decide (mobil_choice, one claim per gap); those changing abort when their new
    follower's gap closes. The event vehicle and the HV are left alone.
    ``sd``: the (s, d) projection of state.x when the caller has it (one projection in the program)."""
    params = with_type_speeds(params, state.vtype)
    scn = params.scenario
    N = state.x.shape[0]
    idx = jnp.arange(N)
    s, d = rd.global_to_frenet(road, state.x[:, veh.X], state.x[:, veh.Y])[:2] if sd is None else sd
    v = state.x[:, veh.VX]
    length = params.types.length[state.vtype]
    lanes = lane_sets(state.lane, state.target, rd.lane_of(road, d))
    ev = state.event
    is_ev = ev.active & (idx == ev.slot) | (state.timer > 0.5 * HOLD)
    mine = (scn.model != CELL) & state.valid & ~is_ev
    changing = state.target != state.lane
    drivers = scn.driver
    k_new = jax.vmap(lambda i: tv_path_index(i, v[i], params))(idx)  # each slot's path, once a decision
    horizon = manoeuvre_time(idx, v, params, k_new)

    def choice(i):  # the action, the keep-right rate (the right lane's leader: clipped, read only when RIGHT is
        # chosen, i.e. when lane + 1 exists) and the new follower's IDM deceleration (the target lane's follower,
        # for the abort below) from the same lane neighbours
        act, _, (g, vl), ((g_b, v_b), j_b) = _mobil(i, s, v, length, lanes, state.valid, state.lane[i], road.n_lanes,
                                                    params, horizon[i])
        right = jnp.clip(state.lane[i] + 1, 0, road.n_lanes - 1)
        rate = _keep_right_rate(g[right], vl[right], v[i],
                                jax.tree.map(lambda a: a[i], drivers))
        tgt_i = jnp.clip(state.target[i], 0, road.n_lanes - 1)
        g_nf, v_nf, j_nf = g_b[tgt_i], v_b[tgt_i], j_b[tgt_i]
        a = idm.idm_accel(v_nf, v[i], g_nf, jax.tree.map(lambda a: a[j_nf], drivers))
        return act, rate, jnp.where(jnp.isfinite(g_nf), a, 0.0)

    act, rate, a_nf = jax.vmap(choice)(idx)
    lc = (act == LEFT) | (act == RIGHT)
    free = mine & ~changing & (state.timer <= 0.0)
    wish = jnp.where(free & (act == RIGHT), 1.0, jnp.where(free & (act == LEFT), -1.0, 0.0))
    # seconds the same wish has held, signed: + right, - left
    same = (wish != 0.0) & (jnp.sign(state.lc_wish) == wish)
    lc_wish = jnp.where(same, state.lc_wish, 0.0) + wish * period * jnp.where(wish > 0, rate, 1.0)
    held = jnp.abs(lc_wish) >= jnp.where(act == RIGHT, PERSIST_RIGHT, PERSIST_LEFT) - 0.5 * period
    want = free & lc & held
    tgt = state.lane + jnp.where(act == LEFT, -1, jnp.where(act == RIGHT, 1, 0))
    near = jnp.abs(s[:, None] - s[None, :]) < 0.5 * (length[:, None] + length[None, :]) + CLAIM_HEADWAY * jnp.maximum(
        v[:, None], v[None, :])
    # clash: a lower slot near i starting into i's target lane; the decisions computed once into buffers (XLA:CPU
    # would fuse them into the (i, j) pair test and compute them N times)
    want, tgt = materialize((want, tgt))
    clash = jnp.any(near & (idx[None, :] < idx[:, None]) & want[None, :] & (tgt[None, :] == tgt[:, None]), axis=1)
    go = want & ~clash
    # abort: the new follower (in the target lane) would brake harder than ABORT_FACTOR b_safe
    W = params.lane_width
    offset = jnp.abs(d - state.lc_d0)
    returning = state.lc_scale < 1.0  # an abort's return is not aborted again
    abort = mine & changing & ~returning & (a_nf < -ABORT_FACTOR * drivers.b_safe) & (offset < 0.5 * W)
    flip = jnp.where(state.maneuver == LEFT, RIGHT, LEFT)
    lane = jnp.where(abort, state.target, state.lane)
    target = jnp.where(go, tgt, jnp.where(abort, state.lane, state.target))
    m = state.metrics
    return state._replace(
        lane=lane, target=target,
        maneuver=jnp.where(go, act, jnp.where(abort, flip, state.maneuver)),
        lc_k=jnp.where(go, k_new, state.lc_k),
        timer=jnp.where(go, horizon + LC_REST, state.timer),
        # abort: a fresh path from here back to the origin lane centre, the table scaled to the offset left
        lc_s0=jnp.where(go | abort, s, state.lc_s0),
        lc_d0=jnp.where(go, rd.lane_center(road, state.lane), jnp.where(abort, d, state.lc_d0)),
        lc_scale=jnp.where(go | ~changing, 1.0, jnp.where(abort, offset / W, state.lc_scale)),
        lc_wish=jnp.where(go, 0.0, lc_wish),
        metrics=m._replace(tv_lane_changes=m.tv_lane_changes + jnp.sum(go)))
