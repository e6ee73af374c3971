"""Batched tabular Q-learning (docs/model.md §1) and exact value iteration on the expected-state model.

One learner = one Q table (3, 320, 5) fed by N parallel rollouts. Simultaneous updates of the same (s, a)
are combined by averaging: all N transitions of a step read the same Q, the TD targets of the k visitors
of (s, a) are summed with a scatter-add and divided by k, and one α-step is taken toward the mean:
``Q ← Q + α (mean target − Q)``. It is deterministic and independent of the order of the rollouts in the
batch (up to float rounding of the sum); with N = 1 it is textbook Q-learning. Independent learners (seeds,
weights, hyper-parameters) are batched by ``vmap`` over ``LearnerState`` and ``MDPParams``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import traffic as T
from .batching import materialize

N_SA = 3 * T.N_STATES * T.N_ACTIONS


class EnvState(NamedTuple):
    occ: jax.Array  # uint32 window bitmask
    lane: jax.Array  # int32 HV lane
    t: jax.Array  # int32 step within the episode
    phase: jax.Array  # int32 curvature phase


class LearnerState(NamedTuple):
    q: jax.Array  # (3, 320, 5) float32
    visits: jax.Array  # (3, 320, 5) int32 update counts
    env: EnvState  # leaves with leading axis N
    seeds: jax.Array  # (N,) uint32 per-rollout PRNG seeds
    step: jax.Array  # int32 global step counter (transitions = step · N)
    episodes: jax.Array  # int32 finished episodes


def init_learner(key, n_envs: int, params, n_lanes: int) -> LearnerState:
    """Zero Q table and N freshly reset rollouts; all randomness derives from ``key``."""
    s0 = jax.random.bits(key, (), jnp.uint32)
    seeds = T.hash32(s0 ^ T.hash32(jnp.arange(1, n_envs + 1, dtype=jnp.uint32)))
    words = jax.vmap(lambda sd: T.rand_words(sd ^ jnp.uint32(0xA511E9B3), 0, T.n_words(n_lanes)))(seeds)
    occ, lane, phase = jax.vmap(lambda w: T.reset(w, params.init_density, n_lanes, params.kappa_period))(words)
    env = EnvState(occ, lane, jnp.zeros(n_envs, jnp.int32), phase)
    z = jnp.zeros((3, T.N_STATES, T.N_ACTIONS))
    return LearnerState(z.astype(jnp.float32), z.astype(jnp.int32), env, seeds, jnp.int32(0), jnp.int32(0))


def greedy_mask(q):
    """Bit i set where action i is an argmax of q[..., :] (exact ties) → int32 (...)."""
    qmax = jnp.max(q, axis=-1, keepdims=True)
    return jnp.sum((q >= qmax).astype(jnp.int32) << jnp.arange(T.N_ACTIONS), axis=-1).astype(jnp.int32)


def epsilon_greedy(gmask, u_explore, u_pick, epsilon):
    """ε-greedy [code]: w.p. 1-ε uniform among argmax actions (bits of ``gmask``), w.p. ε among the others."""
    greedy = [((gmask >> i) & 1) == 1 for i in range(T.N_ACTIONS)]
    n_greedy = sum(g.astype(jnp.int32) for g in greedy)
    explore = (u_explore < jnp.round(epsilon * 65536.0).astype(jnp.int32)) & (n_greedy < T.N_ACTIONS)
    m = [jnp.where(explore, ~g, g) for g in greedy]
    k = T.uniform_int(u_pick, jnp.where(explore, T.N_ACTIONS - n_greedy, n_greedy))
    a = jnp.int32(T.N_ACTIONS - 1)
    run = jnp.int32(0)
    found = jnp.bool_(False)
    for i in range(T.N_ACTIONS):  # index of the k-th allowed action
        run = run + m[i].astype(jnp.int32)
        hit = ~found & (run > k)
        a = jnp.where(hit, i, a)
        found = found | hit
    return a.astype(jnp.int32)


class Decision(NamedTuple):
    """What a rollout's step decides before its random TV moves (``rollout_decide``); leaves (N,) under vmap."""

    kappa: jax.Array  # int32 curvature mode
    fam: jax.Array  # int32 lane family
    b: jax.Array  # int32 neighbour bits
    s: jax.Array  # int32 state index
    a: jax.Array  # int32 action
    done: jax.Array  # bool: the episode ends after this step
    boot: jax.Array  # int32 index of the expected next state's entry in V (-1 for the sampled bootstrap)


def rollout_decide(tables, env: EnvState, seed, step, params, n_lanes: int, offset=0,
                   bootstrap: str = "expected") -> Decision:
    """First half of ``rollout_step``: state index, ε-greedy action, episode end and the bootstrap's V index."""
    _, g_tab = tables
    words = T.rand_word_list(seed, step, 1)
    kappa = T.kappa_mode(env.t, env.phase, params.kappa_period)
    fam = T.family(env.lane, n_lanes)
    b = T.neighbour_bits(env.occ, env.lane, n_lanes)
    s = T.encode(b, fam)
    a = epsilon_greedy(g_tab[offset + kappa * T.N_STATES + s], T.u16(words, 0), T.u16(words, 1),
                       params.epsilon)
    done = T.unsafe(b, fam, a) | (env.t + 1 >= params.episode_len)
    if bootstrap == "expected":
        bn, ln = T.expected_next(b, env.lane, a, n_lanes)
        boot = offset + kappa * T.N_STATES + T.encode(bn, T.family(ln, n_lanes))
    else:
        boot = jnp.full_like(a, -1)
    return Decision(kappa, fam, b, s, a, done, boot)


def rollout_advance(tables, env: EnvState, dec: Decision, seed, step, params, n_lanes: int,
                    bootstrap: str = "expected", offset=0, v_next=None):
    """Second half of ``rollout_step``: reward, TD target, HV and TV moves, reset → (sa, target, next, done).

    ``v_next``: V at ``dec.boot`` when the caller gathered it (expected bootstrap), else read here."""
    v_tab, _ = tables
    kappa, fam, b, s, a, done, boot = dec
    words = T.rand_word_list(seed, step, T.n_words(n_lanes))
    r, bad = T.reward_scalar(b, fam, a, kappa, env.lane, params.weights)
    occ2, lane2 = T.env_step(env.occ, env.lane, a, words, params.tv_probs, n_lanes)
    t2 = env.t + 1
    if bootstrap == "expected":
        v = v_tab[boot] if v_next is None else v_next
    elif bootstrap == "sampled":
        sn, kn = T.state_index(occ2, lane2, n_lanes), T.kappa_mode(t2, env.phase, params.kappa_period)
        v = v_tab[offset + kn * T.N_STATES + sn]
    else:
        raise ValueError(f"bootstrap must be 'expected' or 'sampled', got {bootstrap!r}")
    target = r + params.gamma * jnp.where(bad, 0.0, v)
    ro, rl, rp = T.reset(words, params.init_density, n_lanes, params.kappa_period)
    nxt = EnvState(jnp.where(done, ro, occ2), jnp.where(done, rl, lane2), jnp.where(done, 0, t2),
                   jnp.where(done, rp, env.phase))
    sa = (kappa * T.N_STATES + s) * T.N_ACTIONS + a
    return sa, target.astype(jnp.float32), nxt, done


def rollout_step(tables, env: EnvState, seed, step, params, n_lanes: int, bootstrap: str = "expected",
                 offset=0):
    """One transition of one rollout → (flat (κ,s,a) index, TD target, next EnvState, episode done).

    ``tables`` = (V, G): V (960,) = max_a Q, G (960,) greedy-action bitmask, both from the Q of this step.
    ``offset``: where this learner's 960 entries start when the tables of several learners are concatenated
    (``train_steps_batched``).
    """
    dec = rollout_decide(tables, env, seed, step, params, n_lanes, offset, bootstrap)
    return rollout_advance(tables, env, dec, seed, step, params, n_lanes, bootstrap, offset)


def _step_rollouts(tables, env, seeds, step, params, n_lanes, bootstrap, offsets=None):
    """``rollout_step`` of N rollouts (leading axis of env and seeds; with ``offsets`` (L,) a further leading axis
    L of learners, params batched too). The decisions and the bootstrap values are materialized once: the
    gather of V runs on its own (a gather in a fusion keeps XLA:CPU from vectorizing the fusion's loop)."""
    decide = jax.vmap(rollout_decide, in_axes=(None, 0, 0, None, None, None, None, None))
    advance = jax.vmap(rollout_advance, in_axes=(None, 0, 0, 0, None, None, None, None, None, 0))
    if offsets is None:
        dec = decide(tables, env, seeds, step, params, n_lanes, 0, bootstrap)
        token = step
    else:
        decide = jax.vmap(decide, in_axes=(None, 0, 0, 0, 0, None, 0, None))
        advance = jax.vmap(advance, in_axes=(None, 0, 0, 0, 0, 0, None, None, 0, 0))
        dec = decide(tables, env, seeds, step, params, n_lanes, offsets, bootstrap)
        token = step[0]
    dec = materialize(dec, token)
    v = materialize(tables[0][dec.boot], token) if bootstrap == "expected" else None
    return advance(tables, env, dec, seeds, step, params, n_lanes, bootstrap, 0 if offsets is None else offsets, v)


def combine_updates(q, sa, target, alpha):
    """Average the TD targets of all simultaneous visitors of each (κ,s,a), then one α-step → (q', counts)."""
    return _apply_sums(q, _target_sums(sa, target), alpha)


def _target_sums(sa, target):
    """(N_SA, 2) float32 (sum of targets, visitor count) per (κ,s,a): two scatter-adds of (N,) columns (a
    scatter of (N, 2) pairs made XLA:CPU build the targets interleaved, element by element).

    Counts are exact in float32 up to 2**24 visitors per step.
    """
    tsum = jnp.zeros(N_SA, jnp.float32).at[sa].add(jnp.asarray(target, jnp.float32))
    cnt = jnp.zeros(N_SA, jnp.float32).at[sa].add(jnp.ones(jnp.shape(target), jnp.float32))
    return jnp.stack([tsum, cnt], -1)


def _apply_sums(q, sums, alpha):
    """Q ← Q + α (mean target − Q) where visited → (q', int32 counts)."""
    qf = q.reshape(-1)
    tsum, cntf = sums[:, 0], sums[:, 1]
    mean = tsum / jnp.maximum(cntf, 1.0)
    qf = jnp.where(cntf > 0, qf + alpha * (mean - qf), qf)
    return qf.reshape(q.shape), cntf.astype(jnp.int32).reshape(q.shape)


def learner_step(state: LearnerState, params, n_lanes: int, bootstrap: str = "expected",
                 axis_name: str | None = None) -> LearnerState:
    """One synchronous step of all N rollouts and the combined Q update.

    With ``axis_name`` (inside ``shard_map`` with the rollouts split in contiguous blocks over that axis and Q
    replicated) the shards' (index, target) pairs are all-gathered in rollout order and every shard applies the
    same scatter: the update, and so the whole run, is bit-identical to the unsplit one for any split.
    """
    qf = state.q.reshape(-1, T.N_ACTIONS)
    tables = (jnp.max(qf, axis=-1), greedy_mask(qf))
    sa, target, env, done = _step_rollouts(tables, state.env, state.seeds, state.step, params, n_lanes, bootstrap)
    n_done = jnp.sum(done.astype(jnp.int32))
    if axis_name is not None:
        sa, target = (jax.lax.all_gather(v, axis_name, tiled=True) for v in (sa, target))
        n_done = jax.lax.psum(n_done, axis_name)
    q, cnt = _apply_sums(state.q, _target_sums(sa, target), params.alpha)
    return LearnerState(q, state.visits + cnt, env, state.seeds, state.step + 1, state.episodes + n_done)


def train_steps(state: LearnerState, params, n_steps: int, n_lanes: int, bootstrap: str = "expected",
                axis_name: str | None = None):
    """``n_steps`` learner steps as one lax.scan (jit with n_steps, n_lanes, bootstrap static)."""
    def body(st, _):
        return learner_step(st, params, n_lanes, bootstrap, axis_name), None

    return jax.lax.scan(body, state, None, length=n_steps)[0]


def learner_step_batched(state: LearnerState, params, n_lanes: int, bootstrap: str = "expected") -> LearnerState:
    """``learner_step`` of L independent learners (leading axis L on every leaf of state and params).

    Same result as ``vmap(learner_step)`` bit for bit, ~30% faster on XLA:CPU: the L tables are read from one
    concatenated (L·960,) table and the TD targets of all learners go through one flat scatter-add (each
    learner's visitors are added in the same order as in its own step).
    """
    L = state.q.shape[0]
    qf = state.q.reshape(L, -1, T.N_ACTIONS)
    tables = (jnp.max(qf, axis=-1).reshape(-1), greedy_mask(qf).reshape(-1))
    offsets = jnp.arange(L, dtype=jnp.int32) * (3 * T.N_STATES)
    sa, target, env, done = _step_rollouts(tables, state.env, state.seeds, state.step, params, n_lanes, bootstrap,
                                           offsets)
    flat = (jnp.arange(L, dtype=jnp.int32)[:, None] * N_SA + sa).reshape(-1)
    pairs = jnp.stack([target.reshape(-1), jnp.ones(flat.shape, jnp.float32)], -1)
    sums = jnp.zeros((L * N_SA, 2), jnp.float32).at[flat].add(pairs).reshape(L, N_SA, 2)
    q, cnt = jax.vmap(_apply_sums)(state.q, sums, params.alpha)
    n_done = jnp.sum(done.astype(jnp.int32), axis=-1)
    return LearnerState(q, state.visits + cnt, env, state.seeds, state.step + 1, state.episodes + n_done)


def train_steps_batched(state: LearnerState, params, n_steps: int, n_lanes: int, bootstrap: str = "expected"):
    """``n_steps`` of ``learner_step_batched`` as one lax.scan (L learners, leading axis)."""
    def body(st, _):
        return learner_step_batched(st, params, n_lanes, bootstrap), None

    return jax.lax.scan(body, state, None, length=n_steps)[0]


def sharded_train_steps(mesh, n_steps: int, n_lanes: int, bootstrap: str = "expected"):
    """jit(shard_map(train_steps)): rollouts split over the 1-D ``mesh`` axis, Q / counters replicated.

    The mesh may span processes (jax.distributed; ``mdp.train`` builds the global arrays). N must divide by the
    mesh size. Results equal ``train_steps`` bit for bit (learner_step's axis_name rule).
    """
    from jax.sharding import PartitionSpec as P

    ax = mesh.axis_names[0]
    env_spec = EnvState(P(ax), P(ax), P(ax), P(ax))
    spec = LearnerState(P(), P(), env_spec, P(ax), P(), P())

    def run(state, params):
        return train_steps(state, params, n_steps, n_lanes, bootstrap, axis_name=ax)

    # check_vma off: all_gather's result is typed as varying although every shard holds the same values
    return jax.jit(jax.shard_map(run, mesh=mesh, in_specs=(spec, P()), out_specs=spec, check_vma=False))


def greedy_policy(q, visits=None):
    """Greedy action per (κ, s) (first argmax), -1 where the state was never visited."""
    a = jnp.argmax(q, axis=-1).astype(jnp.int32)
    if visits is None:
        return a
    return jnp.where(jnp.sum(visits, axis=-1) > 0, a, -1)


# -------------------------------------------------------------------------------- exact solution

def expected_model(n_lanes: int):
    """Deterministic expected-state model over (lane, b): next state index, unsafe flag, family → arrays.

    Returns (next_lane, next_b, bad, fam) each (n_lanes, 256, 5) plus masked b (n_lanes, 256).
    """
    lanes = jnp.arange(n_lanes)[:, None, None]
    b = jnp.arange(256)[None, :, None]
    a = jnp.arange(T.N_ACTIONS)[None, None, :]
    fam = T.family(lanes, n_lanes)
    left_mask = 0b01101011  # cells existing in the left-edge family: FC FR R BC BR
    right_mask = 0b11010110  # FL FC L BL BC
    b = jnp.where(fam == 0, b & left_mask, jnp.where(fam == 2, b & right_mask, b))
    b = jnp.broadcast_to(b, (n_lanes, 256, T.N_ACTIONS))
    bn, ln = T.expected_next(b, jnp.broadcast_to(lanes, b.shape), a, n_lanes)
    bad = T.unsafe(b, fam, a)
    return ln, bn, bad, jnp.broadcast_to(fam, b.shape), b


def value_iteration(weights, gamma, n_lanes: int, iters: int = 200, tol=None):
    """Exact optimal Q(κ, lane, b, a) of the expected-state model (docs/model.md §1 "Exact solution").

    The dtype follows ``weights`` (pass float64 under ``jax.enable_x64`` for 1e-9 accuracy). Without ``tol``:
    exactly ``iters`` Bellman sweeps. With ``tol``: sweeps until the error bound γ/(1-γ)·max|ΔQ| (contraction)
    is ≤ tol·max(1, max|Q|), at most ``iters``; γ is traced either way. Under vmap each learner stops at its
    own sweep (the batched while_loop freezes converged members), so batched = single solve bit for bit.
    """
    w = jnp.asarray(weights)
    ln, bn, bad, fam, b = expected_model(n_lanes)
    a = jnp.arange(T.N_ACTIONS)[None, None, :]
    def rew(k):  # Σ_f w_f Φ_f summed in a fixed order: the same bits batched or not
        phi = T.features(b, fam, a, k).astype(w.dtype)
        r = phi[0] * w[..., 0]
        for f in range(1, T.N_FEATURES):
            r = r + phi[f] * w[..., f]
        return r

    r = jnp.stack([rew(k) for k in range(3)])  # (3, n, 256, 5)
    keep = (~bad).astype(w.dtype)

    def sweep(q):
        v = jnp.max(q, axis=-1)  # (3, n, 256)
        return r + gamma * keep * v[:, ln, bn]

    if tol is None:
        return jax.lax.scan(lambda q, _: (sweep(q), None), jnp.zeros_like(r), None, length=iters)[0]
    g = jnp.asarray(gamma, w.dtype)

    def cond(c):
        q, err, i = c
        return (err > tol * jnp.maximum(1.0, jnp.max(jnp.abs(q)))) & (i < iters)

    def body(c):
        q, _, i = c
        qn = sweep(q)
        return qn, g / jnp.maximum(1.0 - g, 1e-12) * jnp.max(jnp.abs(qn - q)), i + 1

    big = jnp.asarray(jnp.inf, w.dtype)
    return jax.lax.while_loop(cond, body, (jnp.zeros_like(r), big, jnp.int32(0)))[0]


def project_exact(q_lane, n_lanes: int, rtol: float = 1e-6):
    """(3, n, 256, 5) → (q (3,320,5) from a representative lane, optimal-action mask (3,320,5), reachable (320,)).

    Internal states take Q from the middle internal lane; an action is optimal for an internal index only
    if it is optimal in every internal lane (for n = 5 the greedy actions of lanes 1–3 agree).
    """
    b, fam = T.decode(jnp.arange(T.N_STATES))
    tol = rtol * jnp.maximum(1.0, jnp.max(jnp.abs(q_lane)))
    opt = q_lane >= jnp.max(q_lane, axis=-1, keepdims=True) - tol  # (3, n, 256, 5)
    internal = list(range(1, n_lanes - 1))
    mid = internal[len(internal) // 2] if internal else 0
    lane_of = jnp.where(fam == 0, 0, jnp.where(fam == 2, n_lanes - 1, mid))
    q = q_lane[:, lane_of, b]
    o_int = jnp.all(opt[:, jnp.asarray(internal)], axis=1) if internal else jnp.ones_like(opt[:, 0])
    o = jnp.where((fam == 1)[None, :, None], o_int[:, b], opt[:, lane_of, b])
    reachable = (fam != 1) | bool(internal)
    return q, o, jnp.broadcast_to(reachable, (T.N_STATES,))


# ------------------------------------------------------------------------- certification and curves

def first_greedy(gmask):
    """First argmax action from a ``greedy_mask`` (its lowest set bit; ``jnp.argmax`` of the same q) → int32."""
    a = jnp.zeros(jnp.shape(gmask), jnp.int32)
    for i in reversed(range(T.N_ACTIONS)):
        a = jnp.where(((gmask >> i) & 1) == 1, i, a)
    return a


def policy_agreement(q, visits, optimal, reachable):
    """Counts for "greedy (first argmax) action ∈ exact optimal set" → (ok visited, visited, ok reachable, reachable).

    ``optimal`` (3, 320, 5) bool and ``reachable`` (320,) bool from ``project_exact``; int32 counts over the
    960 (κ, s) entries. ok visited / visited is ``agreement_with_exact`` of ``jaxdrive train``.
    """
    return mask_agreement(greedy_mask(q), jnp.sum(visits, axis=-1) > 0, optimal, reachable)


def mask_agreement(gmask, vis, optimal, reachable):
    """``policy_agreement`` from the greedy mask (3, 320) and the visited entries (3, 320) bool."""
    greedy = first_greedy(gmask)
    ok = jnp.take_along_axis(optimal, greedy[..., None], -1)[..., 0]
    reach = jnp.broadcast_to(reachable[None, :], ok.shape)

    def count(m):
        return jnp.sum(m.astype(jnp.int32))

    return count(ok & vis), count(vis), count(ok & reach), count(reach)


def _episode_start(seed, params, n_lanes: int):
    """A greedy episode's reset from its seed → (carry (occ, lane, alive, return), phase)."""
    words = T.rand_words(seed ^ jnp.uint32(0xA511E9B3), 0, T.n_words(n_lanes))
    occ, lane, phase = T.reset(words, params.init_density, n_lanes, params.kappa_period)
    return (occ, lane, jnp.bool_(True), jnp.float32(0.0)), phase


def _episode_step(g_tab, params, seed, phase, c, t, n_lanes: int):
    """Step ``t`` of a greedy episode: the return grows by wᵀΦ while the episode is alive."""
    occ, lane, alive, ret = c
    w = T.rand_words(seed, t + 1, T.n_words(n_lanes))
    kappa = T.kappa_mode(t, phase, params.kappa_period)
    fam = T.family(lane, n_lanes)
    b = T.neighbour_bits(occ, lane, n_lanes)
    s = T.encode(b, fam)
    a = epsilon_greedy(g_tab[kappa * T.N_STATES + s], T.u16(w, 0), T.u16(w, 1), 0.0)
    r, bad = T.reward_scalar(b, fam, a, kappa, lane, params.weights)
    occ2, lane2 = T.env_step(occ, lane, a, w, params.tv_probs, n_lanes)
    ret = ret + jnp.where(alive, r, 0.0)
    alive = alive & ~bad & (t + 1 < params.episode_len)
    return occ2, lane2, alive, ret


def greedy_return(q, params, seeds, n_steps: int, n_lanes: int, learners: bool = False, gmask=None):
    """Undiscounted returns Σ wᵀΦ (one per seed) of the greedy policy of ``q`` on fixed episodes.

    Each episode starts from the reset of its seed and runs until an accident, ``params.episode_len`` or
    ``n_steps`` steps (static). Greedy ties are broken uniformly by the seed's words; same seeds ⇒ same episodes
    for every learner, so returns compare across a sweep. ``learners``: ``q`` and ``params`` carry a leading
    axis L (→ (L, M) returns). ``gmask``: ``greedy_mask`` of q flattened to (..., 960), given instead of q. One
    scan over the steps whose body is batched over learners and seeds (a scan under vmap is traced again by
    its batching rule: a slower compile, same bits).
    """
    g_tab = greedy_mask(q.reshape(q.shape[:-3] + (-1, T.N_ACTIONS))) if gmask is None else gmask.astype(jnp.int32)
    start = jax.vmap(_episode_start, in_axes=(0, None, None))
    step = jax.vmap(_episode_step, in_axes=(None, None, 0, 0, 0, None, None))
    if learners:
        start = jax.vmap(start, in_axes=(None, 0, None))
        step = jax.vmap(step, in_axes=(0, 0, None, 0, 0, None, None))
    c0, phase = start(seeds, params, n_lanes)

    def body(c, t):
        return step(g_tab, params, seeds, phase, c, t, n_lanes), None

    return jax.lax.scan(body, c0, jnp.arange(n_steps, dtype=jnp.int32))[0][3]


def train_curve(keys, params, n_envs: int, segments: tuple, n_lanes: int, bootstrap: str = "expected"):
    """L learners (leading axis on ``keys`` and ``params``): ``init_learner`` each from its key, then training in
    segments, the greedy mask and visited entries kept after each for its learning-curve point (``curve_points``).

    ``segments`` (static) = (k, n_full, rem): n_full segments of k steps then one of rem (0: none). Each learner
    equals ``init_learner`` + ``train_steps`` of the same total bit for bit, whatever its batch mates.
    Returns (LearnerState, gmask (L, points, 960) int8, visited (L, points, 960) bool).
    """
    k, n_full, rem = segments
    st = jax.vmap(lambda kk, p: init_learner(kk, n_envs, p, n_lanes))(keys, params)

    def snap(st):
        q = st.q.reshape(st.q.shape[0], -1, T.N_ACTIONS)
        return greedy_mask(q).astype(jnp.int8), jnp.sum(st.visits.reshape(q.shape), axis=-1) > 0

    def seg(st, _):
        st = train_steps_batched(st, params, k, n_lanes, bootstrap)
        return st, snap(st)

    st, (gm, vis) = jax.lax.scan(seg, st, None, length=n_full)  # (n_full, L, 960)
    gm, vis = jnp.swapaxes(gm, 0, 1), jnp.swapaxes(vis, 0, 1)
    if rem:
        st = train_steps_batched(st, params, rem, n_lanes, bootstrap)
        g, v = snap(st)
        gm, vis = jnp.concatenate([gm, g[:, None]], 1), jnp.concatenate([vis, v[:, None]], 1)
    return st, gm, vis


def curve_points(gmask, visited, params, optimal, reachable, eval_seeds, n_lanes: int, eval_steps: int = 200):
    """Learning-curve points of ``train_curve``'s snapshots (L, P, 960): the ``policy_agreement`` counts
    (L, P, 4) int32 and the greedy returns on the ``eval_seeds`` episodes (L, P, M) float32 (ratios and means
    are left to the host, so no float reduction depends on the batch)."""
    L, P = gmask.shape[:2]
    shape = (L, 3, T.N_STATES)
    counts = jax.vmap(jax.vmap(lambda g, v, o: jnp.stack(mask_agreement(g.reshape(shape[1:]), v.reshape(shape[1:]),
                                                                         o, reachable)), (0, 0, None)))(
        gmask, visited, optimal)
    rep = jax.tree.map(lambda x: jnp.repeat(x, P, axis=0), params)  # one (learner, point) per row
    rets = greedy_return(None, rep, eval_seeds, eval_steps, n_lanes, learners=True, gmask=gmask.reshape(L * P, -1))
    return counts, rets.reshape(L, P, -1)
