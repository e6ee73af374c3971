"""Time structure of a run (lax.scan; physics' steps a fori_loop): a decision every decision_period, then blocks
of block_period (leaders, physics steps of dt, lane-change closing, metrics); one scene per call, vmapped over scenes,
chunked with lax.map for large batches, optionally sharded over devices."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from jaxdrive import host_threads, xla_options
from jaxdrive import road as rd
from jaxdrive.kernels import batching, geometry
from jaxdrive.kernels import vehicle as veh
from jaxdrive.sim import events
from jaxdrive.sim.config import SimConfig, SimParams
from jaxdrive.sim.decide import close_lane_changes, decide
from jaxdrive.sim.lanechange import mobil_step
from jaxdrive.sim.metrics import measure
from jaxdrive.sim.physics import physics
from jaxdrive.sim.state import Record, Scene, SimState, init_state, lane_sets

CHUNK = 512  # scenes per vmapped chunk in batched runs (cache-sized working set; ~10% faster at 4096 on CPU)


def frenet(x, road):
    """(s, d, theta) of the slots' poses x [N, 7] on the road."""
    return rd.global_to_frenet(road, x[:, veh.X], x[:, veh.Y])


# The stages of a block, in its order (block composes them; experiments/bench/roofline.py times each alone):
# events.event_step, frenet, lane_change_step, leaders_of, physics, frenet, close_lane_changes, finish.

def lane_change_step(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig, sd, lane_changes=True):
    """IDM / MOBIL lane changes (keep-right, abort) where ``lane_changes`` (a bool, traced or not, unbatched),
    from the block start's (s, d) ``sd``; a slot the event re-placed is no wreck."""
    mobil = lambda st: mobil_step(st, params, road, cfg.mobil_period, sd)
    state = mobil(state) if lane_changes is True else jax.lax.cond(lane_changes, mobil, lambda st: st, state)
    return state._replace(wreck=state.wreck & ~state.valid)


def leaders_of(state: SimState, road: rd.Road, sd):
    """Each slot's leader (geometry.leaders) in its lane and target lane, from (s, d) ``sd``."""
    s, d = sd
    return geometry.leaders(s, lane_sets(state.lane, state.target, rd.lane_of(road, d)), state.valid)


def finish(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig, sdt, closed):
    """The block's end after physics: lane-change end times, collisions and metrics (metrics.measure) from the
    new (s, d, theta) ``sdt`` and close_lane_changes' ``closed``, then the slots' lanes, manoeuvres, timers."""
    s, d, _ = sdt
    lane, target, maneuver, changing, timeout = closed
    ty = params.types.of(state.vtype)
    state = state._replace(lc_end_t=jnp.where(changing & (lane == target), state.t, state.lc_end_t))
    state = measure(state, params, road, s, d, ty.length, ty.width, changing, lane, target, timeout,
                    cfg.block_period)
    return state._replace(lane=lane, target=target, maneuver=maneuver,
                          timer=jnp.maximum(state.timer - cfg.block_period, 0.0))


def block(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig, lane_changes=True):
    """One block: (scenario event, IDM / MOBIL lane changes where ``lane_changes``: a bool, traced or not,
    unbatched,) leaders, steps_per_block physics steps, then lane-change closing, collisions and metrics."""
    # barriers (same bits): XLA:CPU would otherwise fuse the event's placement into every consumer of the state,
    # the lane-change decisions into every (i, j) pair of the leader search and the physics step (and the
    # projection) into each of its three to four consumer loops
    if state.event is not None:
        state = batching.materialize(events.event_step(state, params, road))
        sd = jax.lax.optimization_barrier(frenet(state.x, road)[:2])  # one projection: MOBIL, leaders, physics
        state = jax.lax.optimization_barrier(lane_change_step(state, params, road, cfg, sd, lane_changes))
    else:
        sd = frenet(state.x, road)[:2]
    leader = jax.lax.optimization_barrier(leaders_of(state, road, sd))
    state = state._replace(leader=leader)
    x, acc = jax.lax.optimization_barrier(physics(state, params, road, cfg, leader, cfg.steps_per_block, sd))
    state = state._replace(x=x, acc=acc, t=state.t + cfg.block_period)
    sdt = jax.lax.optimization_barrier(frenet(x, road))
    state = finish(state, params, road, cfg, sdt, close_lane_changes(state, params, road, *sdt))
    rec = None
    if cfg.record:
        s, d, _ = sdt
        signal = jnp.sign(state.lane - state.target).astype(jnp.int32)  # +1 = towards lane 0 = left
        rec = Record(pose=x[:, [veh.X, veh.Y, veh.PSI]], s=s, d=d, v=x[:, veh.VX], valid=state.valid,
                     vtype=state.vtype, signal=signal, brake=state.acc < params.brake_light, hv_bits=state.hv_bits,
                     hv_action=state.hv_action, t=state.t, wreck=state.wreck)
    return state, rec


def period(state: SimState, key, params: SimParams, road: rd.Road, q, cfg: SimConfig, hv_action=None):
    """One decision period: decision instant, then blocks_per_decision blocks. Returns (state, records|None)."""
    st = decide(state, key, params, road, q, cfg, hv_action)
    fresh = st.valid & ~state.valid  # (re)spawned: no lane change of its own yet
    st = st._replace(lc_end_t=jnp.where(fresh, -jnp.inf, st.lc_end_t),
                     lane_meas=jnp.where(fresh, st.lane, st.lane_meas))
    return blocks(st, params, road, cfg)


def blocks(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig):
    """The blocks_per_decision blocks that follow a decision instant, lane changes decided in every
    blocks_per_mobil-th from the first. Returns (state, records|None)."""
    k = cfg.blocks_per_mobil
    return jax.lax.scan(lambda st, j: block(st, params, road, cfg, True if k == 1 else j % k == 0), state,
                        jnp.arange(cfg.blocks_per_decision))


def step_with_action(state: SimState, key, params: SimParams, road: rd.Road, q, cfg: SimConfig, action):
    """One decision period with the HV's MDP action given explicitly (0 maintain, 1 accelerate, 2 brake,
    3 left, 4 right; int or traced int32) instead of the greedy choice of ``q``; ``q`` is then unused (pass
    any (3, 320, 5) table, e.g. zeros).

    Returns ``(state, executed_action, records)``: ``executed_action`` is the action actually executed at
    this decision, i.e. ``action`` unless the dynamic cells' safety veto replaced it by maintain (or the
    action is outside 0..4), or the running maneuver (lane change or hold) while the HV was still busy and
    did not decide. Also in ``state.hv_action``; ``state.metrics.unsafe_actions`` counts the vetoes.
    Same key, state and action => the same result as ``period`` with a Q whose greedy action is ``action``."""
    state, rec = period(state, key, params, road, q, cfg, hv_action=action)
    return state, state.hv_action, rec


def rollout(key, state: SimState, params: SimParams, road: rd.Road, q, cfg: SimConfig, n_decisions: int):
    """lax.scan over n_decisions periods; decision k uses fold_in(key, k). Returns (state, records|None)."""

    def body(st, k):
        return period(st, jax.random.fold_in(key, k), params, road, q, cfg)

    state, recs = jax.lax.scan(body, batching.like(state, key, q), jnp.arange(n_decisions))
    if recs is not None:
        recs = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), recs)
    return state, recs


def simulate(key, scene: Scene, params: SimParams, road: rd.Road, q, cfg: SimConfig, n_decisions: int):
    """Single scene from its initial Scene: (final state, records). jit with static cfg/n_decisions; vmap."""
    return rollout(key, init_state(scene, params, road), params, road, q, cfg, n_decisions)


def simulate_batch(cfg: SimConfig, n_decisions: int, chunk: int = CHUNK, batched_params: bool = False):
    """vmap(simulate) over (key, scene[, params]); batches larger than ``chunk`` run as lax.map over chunks.
    Not jitted: for use inside another transformation (``compiled`` is its jitted form for concrete inputs)."""
    one = lambda key, scene, params, road, q: simulate(key, scene, params, road, q, cfg, n_decisions)
    return batching.chunked_vmap(one, 3 if batched_params else 2, chunk)


@functools.lru_cache(maxsize=16)
def compiled(cfg: SimConfig, n_decisions: int, batched: bool, chunk: int = CHUNK, batched_params: bool = False,
             threads: int | None = None):
    """jit(simulate), or over (keys, scenes) with shared params/road/q a host_threads.SplitBatch of
    jit(vmap(simulate)) (chunked, see CHUNK): the scenes split over ``threads`` concurrent calls on one device
    (default: the usable cores on CPU, 1 elsewhere). ``batched_params=True``: params carry a leading scene
    axis too (config.stack_params)."""
    kw = xla_options.jit_kwargs(xla_options.SIMULATOR)
    if not batched:
        return jax.jit(lambda key, scene, params, road, q: simulate(key, scene, params, road, q, cfg, n_decisions),
                       **kw)
    return host_threads.SplitBatch(jax.jit(simulate_batch(cfg, n_decisions, chunk, batched_params), **kw),
                                   n_batched=3 if batched_params else 2, threads=threads)


@functools.lru_cache(maxsize=8)
def compiled_sharded(cfg: SimConfig, n_decisions: int, chunk: int = CHUNK):
    """jit(shard_map(batched simulate)): scenes split over all local devices (e.g. host CPUs exposed with
    ``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>``); the batch must divide by the device count."""
    mesh = Mesh(np.asarray(jax.devices()), ("scenes",))
    f = jax.shard_map(simulate_batch(cfg, n_decisions, chunk), mesh=mesh,
                      in_specs=(P("scenes"), P("scenes"), P(), P(), P()), out_specs=P("scenes"), check_vma=False)
    return jax.jit(f, **xla_options.jit_kwargs(xla_options.SIMULATOR))
