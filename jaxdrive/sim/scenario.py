"""Running scenes under their scenario values (sim.events): one scene's rollout with its per-slot TV models,
drivers, friction and event, the compiled batched form, and the fired events as JSON lists.

Everything per scene is traced, so one compile of ``compiled_scenarios`` per (config, decisions, batch shape)
serves a campaign of different scenes; same key => same slots, events and result.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import host_threads, xla_options
from jaxdrive import road as rd
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import batching
from jaxdrive.params import is_concrete
from jaxdrive.sim.config import SimConfig, SimParams
from jaxdrive.sim.events import EventLog, ScenarioValues, event_log0, scenario_params, with_scenario
from jaxdrive.sim.rollout import CHUNK, rollout
from jaxdrive.sim.state import Scene, SimState, init_state


def scene_params(key, scene: Scene, values: ScenarioValues, params: SimParams) -> SimParams:
    """One scene's SimParams under its scenario values (scenario_params drawn from ``key``); respawns keep the
    scene's density."""
    p = with_scenario(params, scenario_params(key, values, scene.s.shape[0]))
    return p.replace(keep_tvs=(jnp.sum(scene.valid) - 1).astype(jnp.float32))


def scene_state(scene: Scene, params: SimParams, road: rd.Road) -> SimState:
    """The state a scenario run starts from: init_state with an empty event log, no lane-change wish and
    full-size lane-change paths."""
    n = scene.s.shape[0]
    return init_state(scene, params, road)._replace(event=event_log0(), lc_wish=jnp.zeros(n, jnp.float32),
                                                    lc_scale=jnp.ones(n, jnp.float32))


def simulate_scenario(key, scene: Scene, values: ScenarioValues, params: SimParams, road: rd.Road, q,
                      cfg: SimConfig, n_decisions: int):
    """One scene under its scenario values: (final state, records). Same key => same slots, events, result."""
    p = scene_params(key, scene, values, params)
    return rollout(key, scene_state(scene, p, road), p, road, q, cfg, n_decisions)


def cell_tvs(values: ScenarioValues) -> bool:
    """Whether a TV of these (concrete) scenes can follow the MDP's cells: scenario_params draws u < 1 in float32
    and gives CELL only where u >= tv_frac_idm + tv_frac_aggressive."""
    total = np.asarray(values.tv_frac_idm, np.float32) + np.asarray(values.tv_frac_aggressive, np.float32)
    return bool(np.any(total < np.float32(1.0)))


class ScenarioBatch:
    """``compiled_scenarios``' callable: each call runs the program of its values' kind (``program``); one
    SplitBatch per SimConfig.cell_tvs, compiled when first used."""

    def __init__(self, cfg: SimConfig, n_decisions: int, chunk: int, threads: int | None):
        self.cfg, self.n_decisions, self.chunk, self.threads = cfg, n_decisions, chunk, threads
        self._programs: dict = {}

    def program(self, values, auto: bool = True) -> host_threads.SplitBatch:
        """The SplitBatch that runs ``values``: without a TV that follows the MDP's cells (cell_tvs), the one with
        SimConfig.cell_tvs=False; traced values or ``auto=False``: the one of the config as given."""
        if not all(is_concrete(x) for x in jax.tree.leaves(values)):  # under a transformation: the config's
            return self._program(self.cfg)
        cells = cell_tvs(values)
        if cells and not self.cfg.cell_tvs:
            raise ParameterError("cell_tvs", "True for scenes whose TVs may follow the MDP's cells "
                                 "(tv_frac_idm + tv_frac_aggressive < 1)", False)
        return self._program(dataclasses.replace(self.cfg, cell_tvs=False) if auto and not cells else self.cfg)

    def _program(self, cfg: SimConfig) -> host_threads.SplitBatch:
        if cfg not in self._programs:
            self._programs[cfg] = _split_batch(cfg, self.n_decisions, self.chunk, self.threads)
        return self._programs[cfg]

    def precompile(self, keys, scenes, values, *rest):
        self.program(values).precompile(keys, scenes, values, *rest)
        return self

    def __call__(self, keys, scenes, values, *rest):
        return self.program(values)(keys, scenes, values, *rest)


@functools.lru_cache(maxsize=16)
def compiled_scenarios(cfg: SimConfig, n_decisions: int, chunk: int = CHUNK, threads: int | None = None):
    """jit(vmap(simulate_scenario)) over (keys, scenes, values) with shared params / road / q; batches larger
    than ``chunk`` run as lax.map over chunks. One compile per (cfg, n_decisions, batch shape, whether a TV
    follows the MDP's cells). The scenes split over ``threads`` concurrent calls on one device (sim.compiled)."""
    return ScenarioBatch(cfg, n_decisions, chunk, threads)


def _split_batch(cfg: SimConfig, n_decisions: int, chunk: int, threads: int | None) -> host_threads.SplitBatch:
    one = lambda k, sc, vals, params, road, q: simulate_scenario(k, sc, vals, params, road, q, cfg, n_decisions)
    f = batching.chunked_vmap(one, 3, chunk)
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
