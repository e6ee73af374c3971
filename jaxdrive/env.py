"""Functional environments in the gymnax style: ``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, done, info)``. ``self`` holds only static
configuration; params and state are pytrees, so ``jax.jit(env.step)`` and ``jax.vmap`` over keys/states/params
work without re-tracing. Both environments auto-reset on ``done`` (the returned obs/state are the new episode's).

- :class:`GridEnv`: the traffic MDP of Section II (kernels.traffic), one step = one MDP transition;
  obs = (8 neighbour bits, lane one-hot, curvature-mode one-hot), reward = wᵀΦ (Table III).
- :class:`SimEnv`: the continuous simulator (jaxdrive.sim), one step = one decision period (1 s of
  ms-scale physics); the action is the HV's MDP action; obs = (8 dynamic-cell bits, lane/(n-1),
  curvature-mode one-hot, v / v_max); reward = wᵀΦ at the decision, minus ``collision_penalty`` per HV
  collision; done on an HV collision or after ``max_steps`` decisions.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxdrive.errors import ParameterError
from jaxdrive.kernels import traffic as T

# ------------------------------------------------------------------------------------------- grid MDP

class GridParams(NamedTuple):
    weights: jax.Array  # (9,) Table III weights
    tv_probs: jax.Array  # (5,)
    init_density: jax.Array
    kappa_period: jax.Array  # int32
    max_steps: jax.Array  # int32


class GridState(NamedTuple):
    occ: jax.Array
    lane: jax.Array
    t: jax.Array
    phase: jax.Array


class GridEnv:
    """Traffic MDP (SPEC.md §1) as a functional environment; n_lanes static (2..6)."""

    num_actions = T.N_ACTIONS

    def __init__(self, n_lanes: int = 5):
        if int(n_lanes) != n_lanes or not 2 <= n_lanes <= 6:
            raise ParameterError("n_lanes", "an integer in [2, 6]", n_lanes)
        self.n_lanes = int(n_lanes)

    @property
    def obs_size(self):
        return 8 + self.n_lanes + 3

    def default_params(self, style="overtaking", max_steps=200) -> GridParams:
        w = {"overtaking": T.W_OVERTAKING, "tailgating": T.W_TAILGATING}.get(style)
        if w is None:
            raise ParameterError("style", "'overtaking' or 'tailgating'", style)
        return GridParams(jnp.asarray(w, jnp.float32), jnp.asarray(T.TV_PROBS, jnp.float32), jnp.float32(0.3),
                          jnp.int32(5), jnp.int32(max_steps))

    def _obs(self, st: GridState, params):
        b = T.neighbour_bits(st.occ, st.lane, self.n_lanes)
        kappa = T.kappa_mode(st.t, st.phase, params.kappa_period)
        bits = ((b >> jnp.arange(7, -1, -1)) & 1).astype(jnp.float32)
        return jnp.concatenate([bits, jax.nn.one_hot(st.lane, self.n_lanes), jax.nn.one_hot(kappa, 3)])

    def _words(self, key):
        return jax.random.bits(key, (T.n_words(self.n_lanes),), jnp.uint32)

    def reset(self, key, params: GridParams):
        occ, lane, phase = T.reset(self._words(key), params.init_density, self.n_lanes, params.kappa_period)
        st = GridState(occ, lane, jnp.int32(0), phase)
        return self._obs(st, params), st

    def state_index(self, st: GridState, params: GridParams):
        """Full 960-state index kappa*320 + s."""
        kappa = T.kappa_mode(st.t, st.phase, params.kappa_period)
        return kappa * T.N_STATES + T.state_index(st.occ, st.lane, self.n_lanes)

    def step(self, key, st: GridState, action, params: GridParams):
        a = jnp.asarray(action, jnp.int32)
        kw, kr = jax.random.split(key)
        b = T.neighbour_bits(st.occ, st.lane, self.n_lanes)
        fam = T.family(st.lane, self.n_lanes)
        kappa = T.kappa_mode(st.t, st.phase, params.kappa_period)
        r, bad = T.reward_scalar(b, fam, a, kappa, st.lane, params.weights)
        occ2, lane2 = T.env_step(st.occ, st.lane, a, self._words(kw), params.tv_probs, self.n_lanes)
        nxt = GridState(occ2, lane2, st.t + 1, st.phase)
        done = bad | (nxt.t >= params.max_steps)
        info = {"accident": bad, "state_index": self.state_index(st, params)}
        _, st0 = self.reset(kr, params)
        nxt = jax.tree.map(lambda x0, x1: jnp.where(done, x0, x1), st0, nxt)
        return self._obs(nxt, params), nxt, r, done, info


# --------------------------------------------------------------------------------------- continuous sim

class SimEnvParams(NamedTuple):
    sim: Any  # sim.SimParams
    road: Any  # road.Road
    weights: jax.Array  # (9,)
    collision_penalty: jax.Array
    max_steps: jax.Array  # int32 decisions per episode


class SimEnvState(NamedTuple):
    sim: Any  # sim.SimState
    step: jax.Array


class SimEnv:
    """Continuous traffic simulator as a functional env; one step = one decision period of the HV."""

    num_actions = T.N_ACTIONS
    obs_size = 8 + 1 + 3 + 1

    def __init__(self, scenario: str = "dense", n_vehicles: int = 16, cfg=None):
        from jaxdrive import scenarios, sim

        self.scenario = scenarios.get(scenario, n_vehicles=n_vehicles)
        self.cfg = cfg or sim.SimConfig(n_vehicles=n_vehicles)
        if self.cfg.n_vehicles != n_vehicles:
            raise ParameterError("cfg.n_vehicles", f"equal to n_vehicles = {n_vehicles}", self.cfg.n_vehicles)

    def default_params(self, max_steps=60, collision_penalty=1.0) -> SimEnvParams:
        return SimEnvParams(self.scenario.params, self.scenario.road, jnp.asarray(T.W_OVERTAKING, jnp.float32),
                            jnp.float32(collision_penalty), jnp.int32(max_steps))

    def _obs(self, st, params: SimEnvParams):
        from jaxdrive import road as rd
        from jaxdrive import sim

        road = params.road
        s, d, _ = rd.global_to_frenet(road, st.x[sim.HV, 4], st.x[sim.HV, 5])
        kappa = rd.curvature_mode(road, s, params.sim.lookahead, params.sim.kappa_threshold)
        from jaxdrive.kernels import traffic

        lane = st.lane[sim.HV]
        fam = traffic.family(lane, road.n_lanes)
        b = sim.occupancy(sim.HV, *self._cells_args(st, params), road.n_lanes, lane, params.sim.cell_dt)
        bits = ((b >> jnp.arange(7, -1, -1)) & 1).astype(jnp.float32)
        obs = jnp.concatenate([bits, (lane / max(road.n_lanes - 1, 1))[None].astype(jnp.float32),
                               jax.nn.one_hot(kappa, 3), (st.x[sim.HV, 0] / params.sim.hv_v_max)[None]])
        return obs, b, fam, kappa

    def _cells_args(self, st, params):
        from jaxdrive import road as rd
        from jaxdrive import sim

        s, d, _ = rd.global_to_frenet(params.road, st.x[:, 4], st.x[:, 5])
        N = st.x.shape[0]
        headway = jnp.where(jnp.arange(N) == sim.HV, params.sim.hv_headway, params.sim.tv_headway)
        lanes = jnp.stack([st.lane, st.target, rd.lane_of(params.road, d)], -1)
        length = jnp.asarray(params.sim.types["length"])[st.vtype]
        return s, st.x[:, 0], length, headway, lanes, st.acc, st.valid

    def reset(self, key, params: SimEnvParams):
        from jaxdrive import sim

        st = sim.init_state(self.scenario.make_scene(key), params.sim, params.road)
        es = SimEnvState(st, jnp.int32(0))
        return self._obs(st, params)[0], es

    def step(self, key, es: SimEnvState, action, params: SimEnvParams):
        from jaxdrive import sim

        a = jnp.asarray(action, jnp.int32)
        kd, kr = jax.random.split(key)
        _, b, fam, kappa = self._obs(es.sim, params)
        r, bad = T.reward_scalar(b, fam, a, kappa, es.sim.lane[sim.HV], params.weights)
        q = jnp.broadcast_to(jax.nn.one_hot(a, T.N_ACTIONS), (3, T.N_STATES, T.N_ACTIONS))  # greedy = action
        before = es.sim.metrics.hv_collisions
        st, _ = sim.period(es.sim, kd, params.sim, params.road, q, self.cfg)
        hits = st.metrics.hv_collisions - before
        r = r - params.collision_penalty * hits
        step = es.step + 1
        done = (hits > 0) | (step >= params.max_steps)
        info = {"accident": bad, "executed_action": st.hv_action, "hv_collisions": hits,
                "state_index": st.hv_index, "speed": st.x[sim.HV, 0]}
        obs0, es0 = self.reset(kr, params)
        nxt = SimEnvState(st, step)
        nxt = jax.tree.map(lambda x0, x1: jnp.where(done, x0, x1), es0, nxt)
        obs = jnp.where(done, obs0, self._obs(st, params)[0])
        return obs, nxt, r, done, info
