"""Traced per-scene scenario hooks of the continuous simulator (docs/model.md §9): road friction, the TV
behaviour model of every slot (the paper's cell policy, IDM + MOBIL, aggressive IDM + MOBIL, kernels.idm) with
per-slot driver parameters, and one adversarial event per scene (cut-in ahead of the HV, hard braking of the
HV's leader, a slow / stopped jam tail ahead), logged with its time and parameters in ``EventLog``.

``ScenarioValues`` holds one value per scene (batch it along a leading axis); the per-slot models and drivers
are drawn inside the compiled function from the scene key (``scenario_params``), so one compile serves a
campaign of different scenes (sim.scenario.compiled_scenarios). ``physics`` (``accel``), ``decide``
(``tv_path_index``), ``lanechange`` and ``rollout`` (``event_step``) call these hooks only when
``SimParams.scenario`` is set; without a scenario the simulator's code path is the paper's.

Events: from ``event_time`` on, at the first block where the placement is clear, the event fires once.
cut_in: the last slot is placed in a lane next to the HV, ``cutin_gap`` ahead of the HV's bumper at HV speed
+ ``cutin_rel_speed``, and starts an Algorithm-2 lane change into the HV's lane, holding its speed; that
slot's previous vehicle (if any) leaves. hard_brake: the HV's leader brakes at ``brake_decel`` x mu g to a
stop and stays there. jam_tail: the last slot is placed in the HV's lane ``jam_distance`` ahead at
``jam_speed`` and holds it. An event vehicle makes no decisions of its own while the event lasts (until it
leaves the scene).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdrive import road as rd
from jaxdrive.kernels import idm, tire
from jaxdrive.kernels import vehicle as veh
from jaxdrive.kernels.batching import materialize
from jaxdrive.kernels.reductions import argmax, argmin
from jaxdrive.kernels.traffic import LEFT, MAINTAIN, RIGHT
from jaxdrive.params import GRAVITY, road_tyre
from jaxdrive.sim.config import HV, SimParams
from jaxdrive.sim.state import lane_sets, vehicle_state

CELL, IDM, AGGRESSIVE = 0, 1, 2  # TV behaviour models per slot
EVENTS = ("none", "cut_in", "hard_brake", "jam_tail")  # names of ScenarioValues.event (the spec's "event")
EV_NONE, EV_CUT_IN, EV_HARD_BRAKE, EV_JAM = range(4)
HOLD = 1.0e6  # maneuver timer of an event vehicle [s]: busy, it takes no decision of its own
PLACE_MARGIN = 2.0  # clearance of a placed event vehicle beyond body contact [m]
V0_SPREAD = 0.1  # per-driver uniform spread of the desired speed around the scene's value [choice]
IDM_LC_KAPPA = 0.4  # kappa_bar scale of IDM / MOBIL lane-change paths (tv_path_index) [choice]
SLOT_STREAM = 0x5CE7E  # fold_in constant of the per-slot model / driver draws (decisions use 0..n-1)


class ScenarioValues(NamedTuple):
    """One value per scene (leading scene axis when batched); names and ranges: jaxdrive.scenarios.dist.SCHEMA."""

    mu: jax.Array  # road peak friction mu* (tyre D mu_scale)
    tv_frac_idm: jax.Array  # fraction of TVs driven by IDM + MOBIL (scene's idm_* drivers)
    tv_frac_aggressive: jax.Array  # fraction of aggressive IDM + MOBIL TVs (kernels.idm.PRESETS)
    idm_v0: jax.Array
    idm_T: jax.Array
    idm_s0: jax.Array
    idm_a: jax.Array
    idm_b: jax.Array
    mobil_politeness: jax.Array
    mobil_b_safe: jax.Array
    mobil_threshold: jax.Array
    event: jax.Array  # int32 index of EVENTS
    event_time: jax.Array  # [s]
    cutin_gap: jax.Array  # [m]
    cutin_rel_speed: jax.Array  # [m/s]
    brake_decel: jax.Array  # fraction of mu g
    jam_speed: jax.Array  # [m/s]
    jam_distance: jax.Array  # [m]


_NORMAL = idm.PRESETS["normal"]  # the IDM + MOBIL driver of non-aggressive slots (delta)


class ScenarioParams(NamedTuple):
    """SimParams.scenario: the scene's values plus its per-slot TV models (N,) and drivers (N,)."""

    values: ScenarioValues
    model: jax.Array  # (N,) int32 CELL / IDM / AGGRESSIVE (slot 0 = HV: CELL, unused)
    driver: idm.DriverParams  # (N,) per-slot IDM + MOBIL parameters


class EventLog(NamedTuple):
    """SimState.event: the scene's event once fired (inf / -1 / nan before)."""

    fired: jax.Array  # bool
    active: jax.Array  # bool: the event vehicle is still commanded (in the scene)
    t: jax.Array  # firing time [s]
    slot: jax.Array  # event vehicle slot
    gap: jax.Array  # its bumper gap ahead of the HV at firing [m]
    rel_speed: jax.Array  # its speed minus the HV's at firing [m/s]
    decel: jax.Array  # commanded deceleration [m/s^2] (hard_brake; jam_tail: mu g braking limit)
    speed: jax.Array  # its speed at firing [m/s]


def event_log0() -> EventLog:
    f = lambda v: jnp.asarray(v, jnp.float32)
    return EventLog(jnp.zeros((), bool), jnp.zeros((), bool), f(jnp.inf), jnp.asarray(-1, jnp.int32),
                    f(jnp.nan), f(jnp.nan), f(jnp.nan), f(jnp.nan))


def scenario_params(key, values: ScenarioValues, n_vehicles: int) -> ScenarioParams:
    """Per-slot TV models and drivers of one scene, drawn from fold_in(key, SLOT_STREAM) (traced)."""
    u = jax.random.uniform(jax.random.fold_in(key, SLOT_STREAM), (n_vehicles, 2))
    f_idm, f_agg = values.tv_frac_idm, values.tv_frac_aggressive
    model = jnp.where(u[:, 0] < f_idm, IDM, jnp.where(u[:, 0] < f_idm + f_agg, AGGRESSIVE, CELL))
    model = model.at[HV].set(CELL).astype(jnp.int32)
    scale = 1.0 + V0_SPREAD * (2.0 * u[:, 1] - 1.0)
    agg = idm.PRESETS["aggressive"]
    is_agg = model == AGGRESSIVE
    sel = lambda a, b: jnp.where(is_agg, jnp.float32(b), a) * jnp.ones(n_vehicles, jnp.float32)
    drv = idm.DriverParams(v0=sel(values.idm_v0, agg["v0"]) * scale, T=sel(values.idm_T, agg["T"]),
                           s0=sel(values.idm_s0, agg["s0"]), a=sel(values.idm_a, agg["a"]),
                           b=sel(values.idm_b, agg["b"]), delta=sel(_NORMAL["delta"], agg["delta"]),
                           politeness=sel(values.mobil_politeness, agg["politeness"]),
                           b_safe=sel(values.mobil_b_safe, agg["b_safe"]),
                           a_thr=sel(values.mobil_threshold, agg["a_thr"]))
    return ScenarioParams(values, model, drv)


def with_scenario(params: SimParams, scn: ScenarioParams) -> SimParams:
    """SimParams carrying the scene's scenario, its tyre on a road of friction mu* = values.mu."""
    tyre = road_tyre(scn.values.mu, params.tyre)
    return params.replace(scenario=scn, tyre=tyre)


def mu_g(params: SimParams):
    """Friction-limited deceleration mu* g of the scene's road [m/s^2]."""
    return tire.peak_mu(params.tyre) * GRAVITY


def path_index(v, params: SimParams, scale=1.0):
    """Lane-change path of a vehicle at speed v: kappa_bar = scale min(kappa_design, margin mu* g / V^2) on
    LC_KAPPAS."""
    kbar = scale * jnp.minimum(params.kappa_design, params.kappa_margin * mu_g(params) / jnp.maximum(v, 1.0) ** 2)
    n = params.lc_kappa.shape[0]
    # the last grid point <= kbar (the grid ascends): one max reduction (a count lowered to a slow reduce-window)
    last = jnp.max(jnp.where(params.lc_kappa <= kbar, jnp.arange(n), -1))
    return jnp.clip(last, 0, n - 1).astype(jnp.int32)


# ----------------------------------------------------------------------------------------- IDM + MOBIL

def tv_path_index(i, v, params: SimParams):
    """Lane-change path of slot i: path_index, kappa_bar scaled by IDM_LC_KAPPA for IDM / AGGRESSIVE slots.
    The HV's paths (kappa_design) track badly on a 12 m truck: it overshoots the target lane by up to a lane
    width into vehicles that never saw it (highway-idm: 22 TV-TV collisions in 1024 x 60 s, all trucks)."""
    scale = jnp.where(params.scenario.model[i] == CELL, 1.0, IDM_LC_KAPPA)
    return path_index(v, params, scale)


def lane_neighbours(i, s, v, length, lanes, valid, lane):
    """((gap, speed) of the nearest vehicle ahead, (gap, speed) behind, slot behind) of vehicle i in ``lane``
    (vehicles occupying it: any of their lane set); gap = inf when there is none (kernels.idm convention).
    Ties go to the lower slot; with none ahead (behind) the slot read is 0, as argmin / argmax."""
    N = s.shape[0]
    inl = jnp.any(lanes == lane, -1) & valid & (jnp.arange(N) != i)
    ds = s - s[i]
    ahead, behind = inl & (ds > 0), inl & (ds <= 0)
    da = jnp.where(ahead, ds, jnp.inf)
    db = jnp.where(behind, ds, -jnp.inf)
    (ma, ja), (mb, jb) = argmin(da), argmax(db)
    li = length[i]  # none ahead (behind): ma = inf (mb = -inf), so the gap is inf (finite lengths)
    g_a = ma - 0.5 * (li + length[ja])
    g_b = -mb - 0.5 * (li + length[jb])
    return (g_a, v[ja]), (g_b, v[jb]), jb


def with_type_speeds(params: SimParams, vtype) -> SimParams:
    """SimParams whose scenario drivers' desired speed v0 is capped at each slot's vehicle-type top speed (the
    one v0 of IDM accelerations and MOBIL decisions)."""
    scn = params.scenario
    return params.replace(scenario=scn._replace(driver=scn.driver._replace(
        v0=jnp.minimum(scn.driver.v0, params.types.v_max[vtype]))))


SAFE_DECEL = 0.8  # Krauss safe-speed bound of IDM TVs: follower and leader brake at 0.8 mu* g [choice]


def accel(a_cmd, vx, v_lead, gap, has_leader, t, state, params: SimParams, dt=None, tau=None):
    """Commanded accelerations (N,) before saturation: IDM for IDM / AGGRESSIVE slots (gap inf = free
    road), bounded so the speed after a step dt stays below the Krauss safe speed (kernels.idm.safe_speed,
    reaction tau, braking SAFE_DECEL mu* g) when dt is given, the event command (kernels.idm.event_command) for
    the active event vehicle, else a_cmd."""
    scn = params.scenario
    N = vx.shape[0]
    ev = state.event
    is_ev = ev.active & (jnp.arange(N) == ev.slot)
    drv = with_type_speeds(params, state.vtype).scenario.driver
    gap_l = jnp.where(has_leader, gap, jnp.inf)
    a_idm = idm.idm_accel(vx, v_lead, gap_l, drv)
    if dt is not None:
        a_idm = jnp.minimum(a_idm, (idm.safe_speed(v_lead, gap_l, SAFE_DECEL * mu_g(params), tau) - vx) / dt)
    a = jnp.where((scn.model != CELL) & ~is_ev, a_idm, a_cmd)
    kind = scn.values.event
    ek = jnp.where(kind == EV_HARD_BRAKE, idm.HARD_BRAKE, jnp.where(kind == EV_JAM, idm.SLOW, idm.NO_EVENT))
    evp = idm.EventParams(kind=ek, t0=ev.t, duration=jnp.float32(jnp.inf), decel=ev.decel,
                          target_lane=jnp.int32(0), target_speed=scn.values.jam_speed)
    mu = tire.peak_mu(params.tyre)
    a_ev, _, on = idm.event_command(t, evp, vx, 0, a_cmd, mu, GRAVITY)
    a_ev = jnp.where(kind == EV_JAM, jnp.minimum(a_ev, a_cmd), a_ev)  # a jam tail still keeps its own gap
    return jnp.where(is_ev & on, a_ev, a)


# ------------------------------------------------------------------------------------------- events

def _clear(s_new, len_new, lane_new, s, lanes, valid, length, skip):
    """No valid vehicle (but ``skip``) in lane_new overlapping [s_new -+ half lengths + PLACE_MARGIN]."""
    inl = jnp.any(lanes == lane_new, -1) & valid & ~skip
    return ~jnp.any(inl & (jnp.abs(s - s_new) < 0.5 * (length + len_new) + PLACE_MARGIN))


def event_step(state, params: SimParams, road: rd.Road):
    """Start of a block: fire the scene's event if due and placeable; track whether it is still active."""
    scn, log = params.scenario, state.event
    vals = scn.values
    N = state.x.shape[0]
    types = params.types
    s, d, _ = rd.global_to_frenet(road, state.x[:, veh.X], state.x[:, veh.Y])
    v = state.x[:, veh.VX]
    lanes = lane_sets(state.lane, state.target, rd.lane_of(road, d))
    length = types.length[state.vtype]
    hv_lane, s_hv, v_hv = state.lane[HV], s[HV], v[HV]
    due = (vals.event != EV_NONE) & ~log.fired & (state.t >= vals.event_time - 1e-4)
    slot_p = N - 1  # placement events use the last slot
    skip = (jnp.arange(N) == slot_p) | (jnp.arange(N) == HV)
    len_new = types.length[0]
    # cut-in: next to the HV (left preferred), gap ahead of its bumper; the HV's lane must be free up to there
    s_cut = s_hv + 0.5 * (length[HV] + len_new) + vals.cutin_gap
    v_cut = jnp.maximum(v_hv + vals.cutin_rel_speed, 0.0)
    own_free = ~jnp.any(jnp.any(lanes == hv_lane, -1) & state.valid & ~skip & (s > s_hv)
                        & (s < s_cut + 0.5 * (len_new + length) + PLACE_MARGIN))
    # placements (cut-in left, cut-in right, jam tail: in the HV's lane, jam_distance ahead) as one vmapped test
    s_jam = s_hv + vals.jam_distance
    clear_l, clear_r, jam_ok = jax.vmap(lambda sn, ln: _clear(sn, len_new, ln, s, lanes, state.valid, length, skip))(
        jnp.stack([s_cut, s_cut, s_jam]), jnp.stack([hv_lane - 1, hv_lane + 1, hv_lane]))
    ok_l = (hv_lane > 0) & clear_l
    ok_r = (hv_lane < road.n_lanes - 1) & clear_r
    cut_lane = jnp.where(ok_l, hv_lane - 1, hv_lane + 1)
    cut_ok = (ok_l | ok_r) & own_free
    # hard brake: the HV's current leader
    lead = state.leader[HV]
    kind = vals.event
    place = (kind == EV_CUT_IN) | (kind == EV_JAM)
    ok = jnp.where(kind == EV_CUT_IN, cut_ok, jnp.where(kind == EV_JAM, jam_ok, lead >= 0))
    fire = due & ok
    slot = jnp.where(place, slot_p, jnp.maximum(lead, 0)).astype(jnp.int32)
    s_new = jnp.where(kind == EV_CUT_IN, s_cut, s_jam)
    v_new = jnp.where(kind == EV_CUT_IN, v_cut, vals.jam_speed)
    lane_new = jnp.where(kind == EV_CUT_IN, cut_lane, hv_lane).astype(jnp.int32)
    tgt_new = hv_lane.astype(jnp.int32)
    Xn, Yn, thn = rd.frenet_to_global(road, s_new, rd.lane_center(road, lane_new))
    x_new = vehicle_state(v_new, Xn, Yn, thn, types.vehicle.wheel_radius[0])
    at = jnp.arange(N) == slot
    # the placed vehicle's row computed once into a buffer (fused into the select, XLA:CPU computes it per element)
    x_new, put = materialize((x_new, fire & place & at))  # put: (N,)
    wh = lambda new, old: jnp.where(put.reshape((N,) + (1,) * (old.ndim - 1)), new, old)
    man_new = jnp.where(kind == EV_CUT_IN, jnp.where(tgt_new < lane_new, LEFT, RIGHT), MAINTAIN)
    state = state._replace(
        x=wh(x_new[None, :], state.x), valid=wh(True, state.valid), vtype=wh(0, state.vtype),
        lane=wh(lane_new, state.lane), target=wh(jnp.where(kind == EV_CUT_IN, tgt_new, lane_new), state.target),
        maneuver=wh(man_new, state.maneuver), v_set=wh(v_new, state.v_set),
        lc_k=wh(path_index(v_new, params), state.lc_k), lc_s0=wh(s_new, state.lc_s0),
        lc_d0=wh(rd.lane_center(road, lane_new), state.lc_d0), acc=wh(0.0, state.acc),
        lc_scale=state.lc_scale if state.lc_scale is None else wh(1.0, state.lc_scale),
        overlap=state.overlap & ~put[:, None] & ~put[None, :],
        timer=jnp.where(fire & at, HOLD, state.timer))
    v_ev = jnp.where(place, v_new, v[slot])
    s_ev = jnp.where(place, s_new, s[slot])
    gap = s_ev - s_hv - 0.5 * (length[HV] + jnp.where(place, len_new, length[slot]))
    dec = jnp.where(kind == EV_HARD_BRAKE, vals.brake_decel * mu_g(params), mu_g(params))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    log = EventLog(
        fired=log.fired | fire,
        active=(log.active | fire) & state.valid[jnp.where(fire, slot, log.slot)]
        & (state.timer[jnp.where(fire, slot, log.slot)] > 0.5 * HOLD),
        t=jnp.where(fire, f32(state.t), log.t), slot=jnp.where(fire, slot, log.slot),
        gap=jnp.where(fire, f32(gap), log.gap), rel_speed=jnp.where(fire, f32(v_ev - v_hv), log.rel_speed),
        decel=jnp.where(fire, f32(dec), log.decel), speed=jnp.where(fire, f32(v_ev), log.speed))
    return state._replace(event=log)
