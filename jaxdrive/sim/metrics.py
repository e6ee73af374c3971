"""Per-block measurements (collisions with attribution, HV gap and time-to-collision, hard braking, lane
departure, off-road) accumulated into Metrics, and summarize() for JSON. Per-quantity measurements return
(value, valid) pairs in the style of waymax metrics; Metrics stores the running aggregate (onset counts,
minima with inf = never measured)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import road as rd
from jaxdrive.kernels import control as ctl
from jaxdrive.kernels import geometry
from jaxdrive.kernels import vehicle as veh
from jaxdrive.kernels.batching import materialize
from jaxdrive.sim.config import HV, SimParams
from jaxdrive.sim.physics import headways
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


REAR_END, SIDE_SWIPE, ANGLE = 1, 2, 3
CONFIGURATIONS = ("none", "rear-end", "side-swipe", "angle")  # names of Metrics.coll_config
ANGLE_HEADING = float(np.deg2rad(15.0))  # |relative heading| above this at contact: an angle collision [rad]


def global_velocity(x):
    """(N, 2) velocity in the global frame from the body-frame (vx, vy) and heading."""
    c, sn = jnp.cos(x[:, veh.PSI]), jnp.sin(x[:, veh.PSI])
    vx, vy = x[:, veh.VX], x[:, veh.VY]
    return jnp.stack([vx * c - vy * sn, vx * sn + vy * c], -1)


def contact_configuration(x, length, width, i, j):
    """(configuration, relative heading psi_j - psi_i) of the contact of boxes i and j (docs/model.md §14).

    Angle when |relative heading| > ANGLE_HEADING; otherwise the face that touched: in i's frame the
    penetration depth on each axis divided by the relative speed along it is the time since that axis stopped
    separating the boxes; the axis that closed last is the contact face: longitudinal -> rear-end, lateral ->
    side-swipe."""
    head = ctl.wrap_angle(x[j, veh.PSI] - x[i, veh.PSI])
    vel = global_velocity(x)
    cos, sin = jnp.cos(x[:, veh.PSI]), jnp.sin(x[:, veh.PSI])
    c, sn = cos[i], sin[i]
    px_, py_ = x[j, veh.X] - x[i, veh.X], x[j, veh.Y] - x[i, veh.Y]
    vx_, vy_ = vel[j, 0] - vel[i, 0], vel[j, 1] - vel[i, 1]
    dx, dy = px_ * c + py_ * sn, -px_ * sn + py_ * c
    ux, uy = vx_ * c + vy_ * sn, -vx_ * sn + vy_ * c
    px = jnp.maximum(0.5 * (length[i] + length[j]) - jnp.abs(dx), 0.0)
    py = jnp.maximum(0.5 * (width[i] + width[j]) - jnp.abs(dy), 0.0)
    tx = px / jnp.maximum(jnp.abs(ux), CLOSING_EPS)
    ty = py / jnp.maximum(jnp.abs(uy), CLOSING_EPS)
    cfg = jnp.where(jnp.abs(head) > ANGLE_HEADING, ANGLE, jnp.where(tx <= ty, REAR_END, SIDE_SWIPE))
    return cfg.astype(jnp.int32), head


def at_fault(i, j, config, s, changing, lc_end_t, t, headway, lane, target):
    """Slot at fault for the contact of i and j (docs/model.md §14). A vehicle *moved in* when it is changing
    lane or its lane change ended less than the follower's time headway before; it *entered the other's lane*
    when it moved in with its target lane the other's lane. Rear-end: the follower, unless the leader moved in
    and the follower did not enter the leader's lane. Side-swipe / angle: the one that moved in when exactly
    one did, else the one that entered the other's lane when exactly one did, else the follower."""
    fol = jnp.where(s[i] <= s[j], i, j)
    lead = jnp.where(s[i] <= s[j], j, i)
    moved = changing | (t - lc_end_t < headway[fol])
    e_i, e_j = moved[i] & (target[i] == lane[j]), moved[j] & (target[j] == lane[i])  # entered the other's lane
    rear = jnp.where(moved[lead] & ~jnp.where(fol == i, e_i, e_j), lead, fol)
    side = jnp.where(moved[i] != moved[j], jnp.where(moved[i], i, j), jnp.where(e_i != e_j, jnp.where(e_i, i, j), fol))
    return jnp.where(config == REAR_END, rear, side).astype(jnp.int32)


def collisions(x, length, width, valid, overlap_prev):
    """Collision onsets of one block: (overlap (N, N), new pairs i<j (N, N))."""
    N = x.shape[0]
    # computed once into a buffer: XLA:CPU would otherwise fuse the elementwise test into (recompute it in) each of
    # the table's consumers
    ov = materialize(geometry.sat_overlap(x[:, veh.X], x[:, veh.Y], x[:, veh.PSI], length, width))
    ov = ov & valid[:, None] & valid[None, :]
    onset_u = ov & ~overlap_prev & jnp.triu(jnp.ones((N, N), bool), 1)
    return ov, onset_u


def first_two_pairs(onset_u):
    """((i, j), (i2, j2), count) of the first two True of the upper-triangular (N, N) onsets in row-major order
    ((0, 0) where there is none; count capped at 2). With the HV in slot 0 its pairs fill row 0, so these are the
    first two pairs with HV pairs first (argmax of a score 2 for HV pairs, 1 for the others), found by int
    reductions per row instead of XLA:CPU's (value, index) reduction over the N^2 entries."""
    N = onset_u.shape[0]
    col = jnp.arange(N)
    c1 = jnp.min(jnp.where(onset_u, col[None, :], N), axis=1)  # each row's first onset column (N: none)
    c2 = jnp.min(jnp.where(onset_u & (col[None, :] > c1[:, None]), col[None, :], N), axis=1)  # its second
    has = c1 < N
    r1 = jnp.min(jnp.where(has, col, N))  # the first row with an onset
    r2 = jnp.min(jnp.where(has & (col > r1), col, N))  # the next one
    at = lambda a, r: jnp.min(jnp.where(col == r, a, N))  # a[r] (N for r = N), gather-free
    a1, a2, b1 = at(c1, r1), at(c2, r1), at(c1, r2)
    first = jnp.where(r1 < N, jnp.stack([r1, a1]), 0)
    second = jnp.where(a2 < N, jnp.stack([r1, a2]), jnp.where(b1 < N, jnp.stack([r2, b1]), 0))
    count = (r1 < N).astype(jnp.int32) + ((a2 < N) | (b1 < N))
    return (first[0], first[1]), (second[0], second[1]), count


def rest_followers(onset_u, s, first, second, n_on):
    """(onsets with the HV as follower, with a TV as follower) among the onsets other than first_two_pairs'
    (a pile-up's further pairs: the follower, the one at the smaller s, is at fault). The HV (slot 0) is in
    row 0 of the upper-triangular table only, so only that row is searched."""
    ar = jnp.arange(onset_u.shape[0])
    (i, j), (i2, j2) = first, second
    rest_hv = onset_u[HV] & ~((i == HV) & (ar == j)) & ~((i2 == HV) & (ar == j2)) & (s[HV] <= s)
    n_hv = jnp.sum(rest_hv.astype(jnp.int32))
    return n_hv, jnp.sum(onset_u.astype(jnp.int32)) - n_on - n_hv


def _record(m, state, onset_u, x, length, width, s, changing, headway, lane, target):
    """Metrics with the collision record set from this block's onsets: the first HV collision replaces a
    recorded TV-TV one; otherwise the first record stays. Also returns (n onsets at fault of the HV, of a TV):
    the rule is evaluated for the block's first two onset pairs (HV pairs first); any further simultaneous
    onsets of the same block count their follower (a pile-up within 0.1 s)."""
    (i, j), (i2, j2), n_on = first_two_pairs(onset_u)

    def rule(a, b):  # both pairs as one vmapped evaluation (one copy of the contact rules in the program)
        c, hd = contact_configuration(x, length, width, a, b)
        return c, hd, at_fault(a, b, c, s, changing, state.lc_end_t, state.t, headway, lane, target)

    cfgs, heads, faults = jax.vmap(rule)(jnp.stack([i, i2]), jnp.stack([j, j2]))
    cfg, head, fault, fault2 = cfgs[0], heads[0], faults[0], faults[1]
    on1, on2 = n_on >= 1, n_on >= 2
    n_rest_hv, n_rest_tv = rest_followers(onset_u, s, (i, j), (i2, j2), n_on)
    n_hv = (on1 & (fault == HV)).astype(jnp.int32) + (on2 & (fault2 == HV)) + n_rest_hv
    n_tv = (on1 & (fault != HV)).astype(jnp.int32) + (on2 & (fault2 != HV)) + n_rest_tv
    vel = global_velocity(x)
    sp = jnp.linalg.norm(vel, axis=-1)
    is_hv = on1 & (i == HV)
    have_hv = m.coll_a == HV
    put = on1 & (jnp.isinf(m.coll_t) | (is_hv & ~have_hv))
    w = lambda new, old: jnp.where(put, new, old).astype(old.dtype)
    m = m._replace(coll_t=w(state.t, m.coll_t), coll_a=w(i, m.coll_a), coll_b=w(j, m.coll_b),
                   coll_speed_a=w(sp[i], m.coll_speed_a), coll_speed_b=w(sp[j], m.coll_speed_b),
                   coll_dv=w(jnp.linalg.norm(vel[i] - vel[j]), m.coll_dv), coll_heading=w(head, m.coll_heading),
                   coll_config=w(cfg, m.coll_config), coll_fault=w(fault, m.coll_fault))
    return m, (n_hv, n_tv)


def criticality(s, v, length, leader, acc, alive, contact=False):
    """HV-to-leader (drac, required deceleration, headway) of one block (docs/model.md §14); 0 / 0 / inf when
    not measured. DRAC = (v - v_lead)^2 / (2 gap) while closing at a positive gap; required deceleration =
    DRAC - a_lead (the leader's acceleration kept constant), at least 0; headway = gap / v at a positive gap
    (0 at ``contact``)."""
    gap, ok = leader_gap(s, length, leader)
    ok = ok & alive
    lj = jnp.maximum(leader[HV], 0)
    closing = v[HV] - v[lj]
    act = ok & (closing > CLOSING_EPS) & (gap > 0.0)
    drac = jnp.where(act, closing**2 / (2.0 * jnp.maximum(gap, 1e-6)), 0.0)
    req = jnp.where(act, jnp.maximum(drac - acc[lj], 0.0), 0.0)
    hw = jnp.where(ok & (v[HV] > CLOSING_EPS) & ((gap > 0.0) | contact),
                   jnp.maximum(gap, 0.0) / jnp.maximum(v[HV], CLOSING_EPS), jnp.inf)
    return drac, req, hw


def post_encroachment(s, v, length, valid, lane_now, lane_prev, changing, target, alive):
    """Smallest PET of this block's lane-change encroachments between the HV and another vehicle: when the CG of
    the HV or of vehicle j (changing lane) crosses into its target lane and both are then in one lane, the
    time the follower needs at its current speed to reach the point the leader's rear occupies, gap / v_follower
    (docs/model.md §14); inf when none."""
    N = s.shape[0]
    crossed = valid & changing & (lane_now == target) & (lane_prev != target)
    same = valid & (lane_now == lane_now[HV]) & (jnp.arange(N) != HV)
    pair = same & (crossed | crossed[HV]) & alive
    gap = jnp.abs(s - s[HV]) - 0.5 * (length + length[HV])
    v_f = jnp.where(s < s[HV], v, v[HV])
    pet = jnp.where(v_f > CLOSING_EPS, jnp.maximum(gap, 0.0) / jnp.maximum(v_f, CLOSING_EPS), jnp.inf)
    return jnp.min(jnp.where(pair, pet, jnp.inf))


def measure(state: SimState, params: SimParams, road: rd.Road, s, d, length, width, changing, lane, target,
            timeouts, block_period):
    """Metrics and onset state after one block (state.x, state.t already advanced; lane/target closed).

    Vehicles in a new collision stop and leave traffic (SimState.wreck); HV metrics stop with the HV's."""
    x, valid = state.x, state.valid
    N = x.shape[0]
    headway = headways(params, N)
    ov, onset_u = collisions(x, length, width, valid, state.overlap)
    m, (n_hv, n_tv) = _record(state.metrics, state, onset_u, x, length, width, s, changing, headway, lane, target)
    n_on = jnp.sum(onset_u)
    hv_inv = onset_u & ((jnp.arange(N)[:, None] == HV) | (jnp.arange(N)[None, :] == HV))
    alive = ~state.wreck[HV]
    v = x[:, veh.VX]
    v0 = v[HV]
    gap, gap_ok = leader_gap(s, length, state.leader)
    ttc, ttc_ok = time_to_collision(gap, gap_ok, v, state.leader)
    # a closed bumper gap counts (TTC 0) only at contact: a leader still alongside (mid lane change) has none
    contact = jnp.any(onset_u[HV]) | jnp.any(onset_u[:, HV])
    ahead = (gap > 0.0) | contact
    ttc = jnp.where(ttc_ok & alive & ahead, ttc, jnp.inf)
    gap = jnp.where(gap_ok & alive, gap, jnp.inf)
    drac, req, hw = criticality(s, v, length, state.leader, state.acc, alive, contact)
    lane_now = rd.lane_of(road, d)
    pet = post_encroachment(s, v, length, valid, lane_now, state.lane_meas, changing, target, alive)
    a_meas = (v0 - state.v_prev) / block_period
    hb = a_meas < params.hard_brake
    dep = (lane[HV] == target[HV]) & (jnp.abs(d[HV] - rd.lane_center(road, lane[HV])) > 0.5 * road.lane_width)
    off = ~rd.on_road(road, d[HV], 0.5 * width[HV])
    flags = jnp.stack([hb, dep, off]) & alive
    onsets = flags & ~state.flags
    first_t = jnp.where(jnp.isinf(m.first_collision_t) & (n_on > 0), state.t, m.first_collision_t)
    m = m._replace(
        collisions=m.collisions + n_on,
        hv_collisions=m.hv_collisions + jnp.sum(hv_inv),
        tv_caused=m.tv_caused + n_tv,
        hv_caused=m.hv_caused + n_hv,
        first_collision_t=first_t,
        lc_timeouts=m.lc_timeouts + jnp.sum(timeouts & valid),
        hard_brakes=m.hard_brakes + onsets[0],
        lane_departures=m.lane_departures + onsets[1],
        off_road=m.off_road + onsets[2],
        min_gap=jnp.minimum(m.min_gap, gap),
        min_ttc=jnp.minimum(m.min_ttc, ttc),
        speed_sum=m.speed_sum + jnp.where(alive, v0, 0.0),
        n_samples=m.n_samples + alive.astype(jnp.int32),
        distance=s[HV] - state.s_start,
        drac_max=jnp.maximum(m.drac_max, drac),
        req_decel_max=jnp.maximum(m.req_decel_max, req),
        pet_min=jnp.minimum(m.pet_min, pet),
        min_headway=jnp.minimum(m.min_headway, hw),
        peak_decel=jnp.maximum(m.peak_decel, jnp.where(alive, jnp.maximum(-a_meas, 0.0), 0.0)),
    )
    # the vehicles of a new contact stop where they are and leave traffic
    hit = jnp.any(onset_u, 0) | jnp.any(onset_u, 1)
    stop = jnp.zeros(x.shape[1], bool).at[jnp.array([veh.VX, veh.VY, veh.R, veh.OMEGA])].set(True)
    x = jnp.where(hit[:, None] & stop[None, :], 0.0, x)
    return state._replace(x=x, valid=valid & ~hit, wreck=state.wreck | hit, overlap=ov & ~hit[:, None],
                          flags=flags, v_prev=v0, lane_meas=lane_now, metrics=m)


FAULTS = ("none", "HV", "TV")


def record_labels(coll_config, coll_fault):
    """(configuration names, fault names "HV" / "TV" / "none") of (batched) collision records."""
    cfg = np.asarray(CONFIGURATIONS, object)[np.clip(np.atleast_1d(np.asarray(coll_config)), 0, 3)]
    f = np.atleast_1d(np.asarray(coll_fault))
    fault = np.where(f < 0, "none", np.where(f == HV, "HV", "TV")).astype(object)
    return cfg, fault


def label_counts(labels, names) -> dict:
    """{name: count} over ``names`` (without "none") of a label array."""
    labels = np.asarray(labels, object)
    return {n: int(np.sum(labels == n)) for n in names if n != "none"}


def summarize(metrics: Metrics, seeds=None) -> dict:
    """Per-scene lists and aggregates of (batched) Metrics, JSON-ready (None = never measured)."""
    m = jax.tree.map(lambda a: np.atleast_1d(np.asarray(a)), metrics)
    n = m.collisions.shape[0]
    fin = lambda a: [None if not np.isfinite(x) else float(x) for x in a]
    mean_speed = m.speed_sum / np.maximum(m.n_samples, 1)
    cfg, fault = record_labels(m.coll_config, m.coll_fault)
    rec = lambda a: [float(x) if c >= 0 else None for x, c in zip(a, m.coll_a)]  # None: no collision recorded
    per = {
        "collisions": m.collisions.tolist(), "hv_collisions": m.hv_collisions.tolist(),
        "tv_caused_collisions": m.tv_caused.tolist(), "hv_caused_collisions": m.hv_caused.tolist(),
        "first_collision_t": fin(m.first_collision_t), "lane_changes": m.lane_changes.tolist(),
        "tv_lane_changes": m.tv_lane_changes.tolist(), "unsafe_actions": m.unsafe_actions.tolist(),
        "lc_timeouts": m.lc_timeouts.tolist(), "hard_brakes": m.hard_brakes.tolist(),
        "lane_departures": m.lane_departures.tolist(), "off_road": m.off_road.tolist(),
        "mean_speed": [float(x) for x in mean_speed], "min_gap": fin(m.min_gap), "min_ttc": fin(m.min_ttc),
        "distance": [float(x) for x in m.distance],
        "collision_time": fin(m.coll_t), "collision_slots": [[int(a), int(b)] if a >= 0 else None
                                                              for a, b in zip(m.coll_a, m.coll_b)],
        "impact_speed": rec(m.coll_speed_a), "impact_speed_other": rec(m.coll_speed_b), "delta_v": rec(m.coll_dv),
        "relative_heading_deg": rec(np.rad2deg(m.coll_heading)), "configuration": cfg.tolist(),
        "fault": fault.tolist(), "fault_slot": [int(x) if x >= 0 else None for x in m.coll_fault],
        "drac_max": fin(m.drac_max), "max_required_decel": fin(m.req_decel_max), "pet_min": fin(m.pet_min),
        "min_headway": fin(m.min_headway), "peak_decel": fin(m.peak_decel),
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
        "collisions_by_configuration": label_counts(cfg, CONFIGURATIONS),
        "collisions_by_fault": label_counts(fault, FAULTS),
        "drac_max": float(m.drac_max.max()), "peak_decel": float(m.peak_decel.max()),
        "pet_min": float(m.pet_min.min()) if np.isfinite(m.pet_min).any() else None,
    }
    if seeds is not None:
        agg["collision_seeds"] = [int(s) for s, c in zip(np.atleast_1d(seeds), m.collisions) if c > 0]
    return {"aggregate": agg, "per_scene": per}
