"""Simulator state pytrees: the initial Scene, the running SimState with its Metrics, per-block Records.

One scene has N slots (fixed shape, padded): slot 0 is the HV (config.HV), slots 1..N-1 TVs with a
validity mask.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxdrive import road as rd
from jaxdrive.sim.config import SimParams


class Scene(NamedTuple):
    """Initial scene (N slots, slot 0 = HV): Frenet position, lane, speed, type, validity."""

    s: jax.Array
    lane: jax.Array
    v: jax.Array
    vtype: jax.Array
    valid: jax.Array


class Metrics(NamedTuple):
    """Per-scene safety / behaviour metrics (docs/model.md §8); counts are onsets, minima are inf when unmeasured."""

    collisions: jax.Array  # all colliding pairs (onsets)
    hv_collisions: jax.Array  # pairs involving the HV
    tv_caused: jax.Array  # collisions whose responsible vehicle is a TV
    hv_caused: jax.Array  # collisions whose responsible vehicle is the HV
    first_collision_t: jax.Array  # time of the first collision (inf if none)
    lane_changes: jax.Array  # HV lane changes started
    tv_lane_changes: jax.Array
    unsafe_actions: jax.Array  # HV actions the cells marked unsafe (replaced by maintain)
    lc_timeouts: jax.Array  # lane changes force-closed
    hard_brakes: jax.Array  # HV decelerations below hard_brake (onsets)
    lane_departures: jax.Array  # HV off its lane centre by > W/2 while not changing lane (onsets)
    off_road: jax.Array  # HV body beyond the road edge (onsets)
    min_gap: jax.Array  # HV bumper gap to its leader [m] (inf: never had a leader)
    min_ttc: jax.Array  # HV time-to-collision to its leader [s] (inf: never closing in)
    speed_sum: jax.Array
    n_samples: jax.Array
    distance: jax.Array  # HV arc length travelled [m]
    # collision record (docs/model.md §14): the first collision involving the HV, else the scene's first one
    coll_t: jax.Array  # time of first contact [s] (inf: none)
    coll_a: jax.Array  # the two slots (a = HV when involved; -1: none)
    coll_b: jax.Array
    coll_speed_a: jax.Array  # speed of each at contact [m/s] (0 while coll_a = -1: none)
    coll_speed_b: jax.Array
    coll_dv: jax.Array  # |v_a - v_b|, the relative velocity at contact [m/s]
    coll_heading: jax.Array  # psi_b - psi_a at contact [rad]
    coll_config: jax.Array  # 0 none, 1 rear-end, 2 side-swipe, 3 angle (metrics.CONFIGURATIONS)
    coll_fault: jax.Array  # slot at fault (-1: none)
    # HV criticality (docs/model.md §14)
    drac_max: jax.Array  # max deceleration rate to avoid a crash with its leader [m/s^2] (0: never closing)
    req_decel_max: jax.Array  # max required deceleration, the leader's deceleration included [m/s^2]
    pet_min: jax.Array  # min post-encroachment time at lane changes into / out of its lane [s] (inf: none)
    min_headway: jax.Array  # min time headway to its leader [s] (inf: never had one)
    peak_decel: jax.Array  # peak deceleration of the HV [m/s^2] (>= 0)


class SimState(NamedTuple):
    x: jax.Array  # (N, 7) vehicle states (kernels.vehicle layout)
    valid: jax.Array  # (N,) bool
    vtype: jax.Array  # (N,) int32
    lane: jax.Array  # (N,) current (origin) lane
    target: jax.Array  # (N,) target lane (= lane when not changing)
    maneuver: jax.Array  # (N,) current action 0..4
    timer: jax.Array  # (N,) remaining hold [s]
    v_set: jax.Array  # (N,) speed set-point [m/s]
    lc_k: jax.Array  # (N,) lane-change path index
    lc_s0: jax.Array  # (N,) path start s
    lc_d0: jax.Array  # (N,) path start d (origin lane centre)
    acc: jax.Array  # (N,) last commanded acceleration
    leader: jax.Array  # (N,) leader slot or -1
    overlap: jax.Array  # (N, N) bool, pairs overlapping at the last block
    flags: jax.Array  # (3,) HV onset flags: hard brake, lane departure, off-road
    v_prev: jax.Array  # HV speed at the previous block
    s_start: jax.Array  # HV s at reset
    t: jax.Array  # time [s]
    hv_bits: jax.Array  # HV neighbour bits at the last decision
    hv_index: jax.Array  # HV full state index (kappa*320 + s) at the last decision
    hv_action: jax.Array  # HV executed action at the last decision
    wreck: jax.Array  # (N,) bool: stopped after a collision, out of traffic (valid False), kept for display
    lc_end_t: jax.Array  # (N,) time the vehicle's last lane change ended [s] (-inf: none)
    lane_meas: jax.Array  # (N,) lane of the CG at the last block
    metrics: Metrics
    event: Any = None  # scenario.EventLog of the scene's adversarial event (None without a scenario)
    lc_wish: Any = None  # (N,) seconds an IDM TV's lane-change wish has held, + right / - left (sim.lanechange;
    # init_state: zeros)
    lc_scale: Any = None  # (N,) lateral scale of the lane-change path: 1, or an abort's return offset / W
    # (sim.lanechange; ones in scenario runs, None = 1 elsewhere)


class Record(NamedTuple):
    """Per-block snapshot (with SimConfig.record)."""

    pose: jax.Array  # (N, 3) X, Y, psi
    s: jax.Array  # (N,)
    d: jax.Array
    v: jax.Array
    valid: jax.Array
    vtype: jax.Array
    signal: jax.Array  # (N,) +1 left, -1 right, 0 off
    brake: jax.Array  # (N,) bool
    hv_bits: jax.Array
    hv_action: jax.Array
    t: jax.Array
    wreck: Any = None  # (N,) bool: stopped after a collision (drawn, not in traffic)


def metrics0() -> Metrics:
    z = jnp.zeros((), jnp.int32)
    inf = jnp.asarray(jnp.inf, jnp.float32)
    zf = jnp.zeros((), jnp.float32)
    m1 = jnp.full((), -1, jnp.int32)
    return Metrics(z, z, z, z, inf, z, z, z, z, z, z, z, inf, inf, zf, z, zf,
                   coll_t=inf, coll_a=m1, coll_b=m1, coll_speed_a=zf, coll_speed_b=zf, coll_dv=zf,
                   coll_heading=zf, coll_config=z, coll_fault=m1, drac_max=zf, req_decel_max=zf, pet_min=inf,
                   min_headway=inf, peak_decel=zf)


def vehicle_state(v, X, Y, psi, wheel_radius):
    """(..., 7) states driving straight at speed v with rolling wheels (kernels.vehicle layout)."""
    z = jnp.zeros_like(v)
    return jnp.stack([v, z, z, v * (1.0 / wheel_radius), X, Y, psi], axis=-1)


def lane_sets(lane, target, lane_measured):
    """(N, 3) lanes a vehicle occupies: origin, target and the lane its CG is in."""
    return jnp.stack([lane, target, lane_measured], axis=-1)


def init_state(scene: Scene, params: SimParams, road: rd.Road) -> SimState:
    """SimState from a Scene: vehicles on their lane centres, heading along the road, rolling wheels."""
    N = scene.s.shape[0]
    s = jnp.asarray(scene.s, jnp.float32)
    lane = jnp.asarray(scene.lane, jnp.int32)
    v = jnp.asarray(scene.v, jnp.float32)
    vtype = jnp.asarray(scene.vtype, jnp.int32)
    valid = jnp.asarray(scene.valid, bool)
    d = rd.lane_center(road, lane)
    X, Y, th = rd.frenet_to_global(road, s, d)
    x = vehicle_state(v, X, Y, th, params.types.vehicle.wheel_radius[vtype])
    z = jnp.zeros_like(v)
    zi = jnp.zeros(N, jnp.int32)
    return SimState(x=x, valid=valid, vtype=vtype, lane=lane, target=lane, maneuver=zi, timer=z, v_set=v,
                    lc_k=zi, lc_s0=s, lc_d0=d, acc=z, leader=zi - 1, overlap=jnp.zeros((N, N), bool),
                    flags=jnp.zeros(3, bool), v_prev=v[0], s_start=s[0], t=jnp.zeros((), jnp.float32),
                    hv_bits=jnp.zeros((), jnp.int32), hv_index=jnp.zeros((), jnp.int32),
                    hv_action=jnp.zeros((), jnp.int32), wreck=jnp.zeros(N, bool),
                    lc_end_t=jnp.full(N, -jnp.inf, jnp.float32), lane_meas=lane, metrics=metrics0(), lc_wish=z)
