"""Per-scene scenario parameters of the continuous simulator: road friction, the TV behaviour
model of every slot (the paper's cell policy, IDM + MOBIL, aggressive IDM + MOBIL, kernels.idm) with
per-slot driver parameters, and one adversarial event per scene (cut-in ahead of the HV, hard braking of the
HV's leader, a slow / stopped jam tail ahead), logged with its time and parameters in ``EventLog``.

Everything is traced: ``ScenarioValues`` holds one value per scene (batch it along a leading axis), the
per-slot models and drivers are drawn inside the compiled function from the scene key
(``scenario_params``), so one compile of ``compiled_scenarios`` serves a campaign of different scenes.
Without a scenario (``SimParams.scenario is None``) the simulator's code path is exactly today's.

Events: from ``event_time`` on, at the first block where the placement is clear, the event fires once.
cut_in: the last slot is placed in a lane next to the HV, ``cutin_gap`` ahead of the HV's bumper at HV speed
+ ``cutin_rel_speed``, and starts an Algorithm-2 lane change into the HV's lane, holding its speed; that
slot's previous vehicle (if any) leaves. hard_brake: the HV's leader brakes at ``brake_decel`` x mu g to a
stop and stays there. jam_tail: the last slot is placed in the HV's lane ``jam_distance`` ahead at
``jam_speed`` and holds it. An event vehicle makes no decisions of its own while the event lasts (until it
leaves the scene).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import host_threads, xla_options
from jaxdrive import road as rd
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import idm, tire
from jaxdrive.kernels import vehicle as veh
from jaxdrive.kernels.traffic import LEFT, MAINTAIN, RIGHT
from jaxdrive.params import GRAVITY
from jaxdrive.sim.config import HV, SimParams

CELL, IDM, AGGRESSIVE = 0, 1, 2  # TV behaviour models per slot
EVENTS = ("none", "cut_in", "hard_brake", "jam_tail")  # = jaxdrive.scenarios.dist.EVENTS
EV_NONE, EV_CUT_IN, EV_HARD_BRAKE, EV_JAM = range(4)
HOLD = 1.0e6  # maneuver timer of an event vehicle [s]: busy, it takes no decision of its own
PLACE_MARGIN = 2.0  # clearance of a placed event vehicle beyond body contact [m]
V0_SPREAD = 0.1  # per-driver uniform spread of the desired speed around the scene's value [choice]
IDM_LC_KAPPA = 0.4  # kappa_bar scale of IDM / MOBIL lane-change paths (tv_path_index) [choice]
SLOT_STREAM = 0x5CE7E  # fold_in constant of the per-slot model / driver draws (decisions use 0..n-1)


class ScenarioValues(NamedTuple):
    """One value per scene (leading scene axis when batched); names as jaxdrive.scenarios.dist.SCHEMA."""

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


_NORMAL = idm.PRESETS["normal"]
DEFAULTS = dict(mu=None, tv_frac_idm=0.0, tv_frac_aggressive=0.0, idm_v0=_NORMAL["v0"], idm_T=_NORMAL["T"],
                idm_s0=_NORMAL["s0"], idm_a=_NORMAL["a"], idm_b=_NORMAL["b"],
                mobil_politeness=_NORMAL["politeness"], mobil_b_safe=_NORMAL["b_safe"],
                mobil_threshold=_NORMAL["a_thr"], event="none", event_time=0.0, cutin_gap=10.0,
                cutin_rel_speed=-5.0, brake_decel=0.8, jam_speed=0.0, jam_distance=150.0)
IGNORED = ("density", "n_tvs", "curvature")  # handled by the scene builder (n_tvs) or not per scene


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


def scenario_values(batch: dict, n: int, tyre=None) -> ScenarioValues:
    """Host: ScenarioValues for n scenes from a scenario_dist batch (``ScenarioDist.sample``: name -> (n,)
    arrays; categories as names) or scalars; missing names take DEFAULTS (mu: the tyre's peak friction).
    Values outside scenario_dist.SCHEMA's ranges are a ParameterError."""
    from jaxdrive.params import TyreParams
    from jaxdrive.scenarios import dist as sd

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


def _set(obj, **kw):
    """Copy of a frozen pytree dataclass with fields replaced, no validation (traced values)."""
    new = object.__new__(type(obj))
    new.__dict__.update(obj.__dict__)
    for k, v in kw.items():
        object.__setattr__(new, k, v)
    return new


def with_scenario(params: SimParams, scn: ScenarioParams) -> SimParams:
    """SimParams carrying the scene's scenario, its tyre on a road of friction mu* = values.mu."""
    tyre = _set(params.tyre, mu_scale=scn.values.mu / params.tyre.D)
    return _set(params, scenario=scn, tyre=tyre)


def mu_g(params: SimParams):
    """Friction-limited deceleration mu* g of the scene's road [m/s^2]."""
    return tire.peak_mu(params.tyre) * GRAVITY


def path_index(v, params: SimParams, scale=1.0):
    """Lane-change path of a vehicle at speed v: kappa_bar = scale min(kappa_design, margin mu* g / V^2) on
    LC_KAPPAS."""
    kbar = scale * jnp.minimum(params.kappa_design, params.kappa_margin * mu_g(params) / jnp.maximum(v, 1.0) ** 2)
    return jnp.clip(jnp.sum(params.lc_kappa <= kbar) - 1, 0, params.lc_kappa.shape[0] - 1).astype(jnp.int32)


# ----------------------------------------------------------------------------------------- IDM + MOBIL

def tv_path_index(i, v, params: SimParams):
    """Lane-change path of slot i: path_index, kappa_bar scaled by IDM_LC_KAPPA for IDM / AGGRESSIVE slots.
    The HV's paths (kappa_design) track badly on a 12 m truck: it overshoots the target lane by up to a lane
    width into vehicles that never saw it (highway-idm: 22 TV-TV collisions in 1024 x 60 s, all trucks)."""
    scale = jnp.where(params.scenario.model[i] == CELL, 1.0, IDM_LC_KAPPA)
    return path_index(v, params, scale)


def lane_neighbours(i, s, v, length, lanes, valid, lane):
    """((gap, speed) of the nearest vehicle ahead, (gap, speed) behind, slot behind) of vehicle i in ``lane``
    (vehicles occupying it: any of their lane set); gap = inf when there is none (kernels.idm convention)."""
    N = s.shape[0]
    inl = jnp.any(lanes == lane, -1) & valid & (jnp.arange(N) != i)
    ds = s - s[i]
    ahead, behind = inl & (ds > 0), inl & (ds <= 0)
    ja = jnp.argmin(jnp.where(ahead, ds, jnp.inf))
    jb = jnp.argmax(jnp.where(behind, ds, -jnp.inf))
    g_a = jnp.where(jnp.any(ahead), ds[ja] - 0.5 * (length[i] + length[ja]), jnp.inf)
    g_b = jnp.where(jnp.any(behind), -ds[jb] - 0.5 * (length[i] + length[jb]), jnp.inf)
    return (g_a, v[ja]), (g_b, v[jb]), jb


def tv_action(i, a_cell, safe, s, v, length, lanes, valid, lane, n_lanes: int, params: SimParams):
    """Action of TV i: its cell-policy draw ``a_cell`` (CELL slots) or MOBIL's (IDM / AGGRESSIVE slots): the
    adjacent lane with the larger incentive among those MOBIL accepts (Kesting et al. 2007, eqs. 2-3) and the
    cells' veto allows, else maintain."""
    scn = params.scenario
    p = jax.tree.map(lambda a: a[i], scn.driver)
    lead, old_follow, j_of = lane_neighbours(i, s, v, length, lanes, valid, lane)
    drv = lambda j: jax.tree.map(lambda a: a[j], scn.driver)

    def side(dl, act):  # followers judged with their own IDM parameters (safety: the new follower's decel)
        new_lead, new_follow, j_nf = lane_neighbours(i, s, v, length, lanes, valid, lane + dl)
        m = idm.mobil_decision(v[i], lead, new_lead, new_follow, old_follow, p, p_new_follow=drv(j_nf),
                               p_old_follow=drv(j_of), length=length[i])
        ok = m.change & safe[act] & (lane + dl >= 0) & (lane + dl < n_lanes)
        return ok, jnp.where(ok, m.incentive, -jnp.inf)

    ok_l, inc_l = side(-1, LEFT)
    ok_r, inc_r = side(1, RIGHT)
    a_idm = jnp.where(ok_l & (inc_l >= inc_r), LEFT, jnp.where(ok_r, RIGHT, jnp.where(ok_l, LEFT, MAINTAIN)))
    return jnp.where(scn.model[i] == CELL, a_cell, a_idm).astype(jnp.int32)


def accel(a_cmd, vx, v_lead, gap, has_leader, t, state, params: SimParams):
    """Commanded accelerations (N,) before saturation: IDM for IDM / AGGRESSIVE slots (gap inf = free
    road), the event command (kernels.idm.event_command) for the active event vehicle, else a_cmd."""
    scn = params.scenario
    N = vx.shape[0]
    ev = state.event
    is_ev = ev.active & (jnp.arange(N) == ev.slot)
    drv = scn.driver._replace(v0=jnp.minimum(scn.driver.v0, params.types.v_max[state.vtype]))  # type's top speed
    a_idm = idm.idm_accel(vx, v_lead, jnp.where(has_leader, gap, jnp.inf), drv)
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
    from jaxdrive.sim.decide import lane_sets
    from jaxdrive.sim.state import vehicle_state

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
    ok_l = (hv_lane > 0) & _clear(s_cut, len_new, hv_lane - 1, s, lanes, state.valid, length, skip)
    ok_r = (hv_lane < road.n_lanes - 1) & _clear(s_cut, len_new, hv_lane + 1, s, lanes, state.valid, length, skip)
    cut_lane = jnp.where(ok_l, hv_lane - 1, hv_lane + 1)
    cut_ok = (ok_l | ok_r) & own_free
    # jam tail: in the HV's lane, jam_distance ahead
    s_jam = s_hv + vals.jam_distance
    jam_ok = _clear(s_jam, len_new, hv_lane, s, lanes, state.valid, length, skip)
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
    put = fire & place & at  # (N,) slot rows replaced by the placed vehicle
    wh = lambda new, old: jnp.where(put.reshape((N,) + (1,) * (old.ndim - 1)), new, old)
    man_new = jnp.where(kind == EV_CUT_IN, jnp.where(tgt_new < lane_new, LEFT, RIGHT), MAINTAIN)
    state = state._replace(
        x=wh(x_new[None, :], state.x), valid=wh(True, state.valid), vtype=wh(0, state.vtype),
        lane=wh(lane_new, state.lane), target=wh(jnp.where(kind == EV_CUT_IN, tgt_new, lane_new), state.target),
        maneuver=wh(man_new, state.maneuver), v_set=wh(v_new, state.v_set),
        lc_k=wh(path_index(v_new, params), state.lc_k), lc_s0=wh(s_new, state.lc_s0),
        lc_d0=wh(rd.lane_center(road, lane_new), state.lc_d0), acc=wh(0.0, state.acc),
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


# ------------------------------------------------------------------------------------------- running

def simulate_scenario(key, scene, values: ScenarioValues, params: SimParams, road: rd.Road, q, cfg, n_decisions):
    """One scene under its scenario values: (final state, records). Same key => same slots, events, result."""
    from jaxdrive.sim.rollout import rollout
    from jaxdrive.sim.state import init_state

    p = with_scenario(params, scenario_params(key, values, scene.s.shape[0]))
    st = init_state(scene, p, road)._replace(event=event_log0())
    return rollout(key, st, p, road, q, cfg, n_decisions)


@functools.lru_cache(maxsize=16)
def compiled_scenarios(cfg, n_decisions: int, chunk: int = 512, threads: int | None = None):
    """jit(vmap(simulate_scenario)) over (keys, scenes, values) with shared params / road / q; batches larger
    than ``chunk`` run as lax.map over chunks. One compile per (cfg, n_decisions, batch shape). A
    host_threads.SplitBatch: the scenes split over ``threads`` concurrent calls on one device (sim.compiled)."""
    one = lambda k, sc, vals, params, road, q: simulate_scenario(k, sc, vals, params, road, q, cfg, n_decisions)
    vm = jax.vmap(one, in_axes=(0, 0, 0, None, None, None))

    def f(keys, scenes, values, params, road, q):
        if chunk <= 0 or keys.shape[0] <= chunk:
            return vm(keys, scenes, values, params, road, q)
        return jax.lax.map(lambda a: one(a[0], a[1], a[2], params, road, q), (keys, scenes, values),
                           batch_size=chunk)

    return host_threads.SplitBatch(jax.jit(f, **xla_options.jit_kwargs(xla_options.SIMULATOR)), n_batched=3,
                                   threads=threads)


def summarize_events(log: EventLog) -> dict:
    """Per-scene event lists for JSON (None = not fired / not applicable)."""
    lg = jax.tree.map(lambda a: np.atleast_1d(np.asarray(a)), log)
    fin = lambda a: [None if not np.isfinite(x) else float(x) for x in a]
    return {"event_fired": [bool(x) for x in lg.fired], "event_t": fin(lg.t),
            "event_slot": [int(x) if f else None for x, f in zip(lg.slot, lg.fired)],
            "event_gap": fin(lg.gap), "event_rel_speed": fin(lg.rel_speed), "event_decel": fin(lg.decel),
            "event_speed": fin(lg.speed)}


def scene_tvs(batch: dict, n: int, road_name: str, n_lanes: int, n_vehicles: int) -> np.ndarray:
    """(n,) TV counts of a scenario_dist batch: n_tvs, else from density, else the road's default (dense
    roads fill every slot, others a third)."""
    from jaxdrive.scenarios import dist as sd

    if "n_tvs" in batch:
        return np.clip(np.asarray(batch["n_tvs"], np.int64), 0, n_vehicles - 1)
    if "density" in batch:
        return sd.density_to_n_tvs(batch["density"], n_lanes, n_vehicles)
    return np.full(n, n_vehicles - 1 if road_name.startswith("dense") else max(1, (n_vehicles - 1) // 3), np.int64)


def dist_batch(dist, keys, index, seed: int, sc, stream: int = 0):
    """Host: (scenes, ScenarioValues) of scenes ``index`` of a scenario distribution on scenario ``sc``
    (jaxdrive.scenarios): parameters from dist.sample(seed, stream, index), random scenes from ``keys``."""
    from jaxdrive.sim.scenes import random_scene

    index = np.asarray(index, np.int64)
    batch = dist.sample(seed, stream, index)
    n, N = len(index), int(dist.n_vehicles)
    tvs = scene_tvs(batch, n, dist.road, sc.road.n_lanes, N)
    make = jax.jit(jax.vmap(lambda k, m: random_scene(k, N, sc.params, sc.road, n_tvs=m)))
    scenes = make(keys, jnp.asarray(tvs, jnp.int32))
    return scenes, scenario_values(batch, n, sc.params.tyre)


def preset_run(name: str, scenes: int, seconds: int, seed: int = 0, mode: str = "rolling", brakes: str = "both",
               q=None, record: bool = False, n_vehicles: int | None = None):
    """Host: run ``scenes`` scenes x ``seconds`` of a scenario_dist preset (or ScenarioDist) under the exact
    overtaking policy (or Q ``q``). Returns (final states, records | None, values, dist, scenario)."""
    from jaxdrive import scenarios
    from jaxdrive.scenarios import dist as sd
    from jaxdrive.sim import overtaking_q
    from jaxdrive.sim.config import SimConfig

    dist = sd.preset(name) if isinstance(name, str) else name
    sd.check_supported(dist)
    if n_vehicles is not None and n_vehicles != dist.n_vehicles:
        dist = sd.ScenarioDist(dist.marginals, dist.name, dist.description, dist.road, int(n_vehicles))
    sc = scenarios.get(dist.road, n_vehicles=dist.n_vehicles)
    cfg = SimConfig(n_vehicles=dist.n_vehicles, mode=mode, brakes=brakes, record=record)
    seeds = np.arange(scenes) + seed
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    scenes_, values = dist_batch(dist, keys, np.arange(scenes), seed, sc)
    q = overtaking_q(sc.road.n_lanes) if q is None else q
    st, rec = compiled_scenarios(cfg, int(seconds))(keys, scenes_, values, sc.params, sc.road, q)
    return jax.block_until_ready(st), rec, values, dist, sc


def preset_rates(name: str, scenes: int, seconds: int, seed: int = 0, mode: str = "rolling",
                 brakes: str = "both", q=None) -> dict:
    """HV collision rate of a preset with its exact Clopper-Pearson 95% interval, plus TV-only collisions,
    hard brakes and the events fired."""
    from jaxdrive.workflows.safety import clopper_pearson

    st, _, _, _, _ = preset_run(name, scenes, seconds, seed, mode, brakes, q)
    m = jax.tree.map(np.asarray, st.metrics)
    k = int(np.sum(m.hv_collisions > 0))
    lo, hi = clopper_pearson(k, scenes)
    return {"preset": name, "scenes": scenes, "seconds": seconds, "fidelity": mode, "brakes": brakes,
            "hv_collision_scenes": k, "hv_collision_rate": k / scenes, "ci95": [lo, hi],
            "tv_only_collisions": int(np.sum(m.collisions - m.hv_collisions)),
            "hard_brakes": int(np.sum(m.hard_brakes)), "events_fired": int(np.sum(np.asarray(st.event.fired)))}


def demo_gifs(out_dir, quick: bool) -> dict:
    """Demo step: one GIF per adversarial / traffic preset (scene 0 of a short run) and the run's counts."""
    from pathlib import Path

    from jaxdrive import files, render

    out = files.check_output_path("out", out_dir, kind="dir")
    out.mkdir(parents=True, exist_ok=True)
    res = {}
    for name in ("highway-idm", "cut-in", "hard-brake", "wet", "jam"):
        secs = 15 if quick else 20
        dist = _early_event(name)
        st, rec, values, dist, sc = preset_run(dist, 1, secs, seed=0, record=True)
        r0 = jax.tree.map(lambda a: np.asarray(a[0]), rec)
        path = Path(out) / f"{name}.gif"
        frames = render.save_gif(path, r0, sc.road, sc.params, every=5)
        m = jax.tree.map(lambda a: np.asarray(a)[0], st.metrics)
        res[name] = {"gif": str(path), "frames": int(frames), "event": EVENTS[int(np.asarray(values.event)[0])],
                     "event_t": summarize_events(st.event)["event_t"][0], "hv_collisions": int(m.hv_collisions),
                     "collisions": int(m.collisions), "hard_brakes": int(m.hard_brakes)}
    return res


def _early_event(name: str):
    """The preset with its event moved to t = 3 s (so a short GIF shows it)."""
    from jaxdrive.scenarios import dist as sd

    dist = sd.preset(name)
    if "event_time" in dist.marginals:
        dist = dist.replace(event_time=sd.parse_marginal("event_time", 3.0))
    return dist
