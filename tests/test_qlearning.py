"""Batched Q-learning and value iteration (docs/model.md §1) against numpy / brute-force references."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh
from jaxdrive.kernels import qlearning as QL

from jaxdrive import mdp

NAMES = ["FL", "FC", "FR", "L", "R", "BL", "BC", "BR"]
OFFS = {"FL": (-1, -1), "FC": (-1, 0), "FR": (-1, 1), "L": (0, -1), "R": (0, 1), "BL": (1, -1), "BC": (1, 0),
        "BR": (1, 1)}


def np_model(n, w, kappa):
    """Independent expected-state model: reward, unsafe, next (lane, bits) for every (lane, b, a)."""
    R = np.zeros((n, 256, 5))
    bad = np.zeros((n, 256, 5), bool)
    nxt = np.zeros((n, 256, 5, 2), int)
    for lane in range(n):
        for bits in range(256):
            c = {k: ((bits >> (7 - i)) & 1) if 0 <= lane + OFFS[k][1] < n else 0 for i, k in enumerate(NAMES)}
            for a in range(5):
                u = ((a == 1 and c["FC"]) or (a == 2 and c["BC"]) or (a == 3 and (lane == 0 or c["L"]))
                     or (a == 4 and (lane == n - 1 or c["R"])))
                inner = {0: 3, 1: None, 2: 4}[kappa]
                ft = c["FL"] if a == 3 else c["FR"]
                ov = kappa != 1 and a == inner and not u and ft != c["FC"]
                phi = [a == 1, a == 2, a == 0, a == 3, a == 4, lane == 0, ov, bool(c["FC"]) and not u, bool(u)]
                R[lane, bits, a] = np.dot(w, np.array(phi, float))
                bad[lane, bits, a] = bool(u)
                dr0, l0 = {1: (-1, lane), 2: (1, lane), 3: (0, lane - 1), 4: (0, lane + 1)}.get(a, (0, lane))
                if u:
                    l0, dr0 = lane, 0
                grid = {(dr, lane + dl): c[k] for k, (dr, dl) in OFFS.items()}
                nb = 0
                for i, k in enumerate(NAMES):
                    dr, dl = OFFS[k]
                    if 0 <= l0 + dl < n:
                        nb |= grid.get((dr0 + dr, l0 + dl), 0) << (7 - i)
                nxt[lane, bits, a] = (l0, nb)
    return R, bad, nxt


@pytest.mark.parametrize("style", ["overtaking", "tailgating"])
def test_value_iteration_bellman_float64(style):
    n, gamma = 5, 0.5
    sol = mdp.solve(style, n_lanes=n, gamma=gamma)
    w = np.asarray(mdp.STYLES[style])
    for kappa in range(3):
        R, bad, nxt = np_model(n, w, kappa)
        q = sol.q_lane[kappa]
        lanes = np.arange(n)[:, None]
        # only in-road neighbour patterns are states
        for lane in range(n):
            valid = [b for b in range(256) if all(((b >> (7 - i)) & 1) == 0 or 0 <= lane + OFFS[k][1] < n
                                                  for i, k in enumerate(NAMES))]
            qs = q[lane, valid]
            v_next = q.max(-1)[nxt[lane, valid, :, 0], nxt[lane, valid, :, 1]]
            bellman = R[lane, valid] + gamma * np.where(bad[lane, valid], 0.0, v_next)
            assert np.max(np.abs(qs - bellman)) < 1e-9
        del lanes


def np_predicate_failures(pol, style):
    """Section VI-C predicates written out per state (independent of kernels.traffic.behaviour_failures)."""
    fails = 0
    for kappa in range(3):
        for s in range(320):
            if s < 32:
                fam, t = 0, s
                c = dict(FL=0, L=0, BL=0, FC=(t >> 4) & 1, FR=(t >> 3) & 1, R=(t >> 2) & 1, BC=(t >> 1) & 1, BR=t & 1)
            elif s >= 288:
                fam, t = 2, s - 288
                c = dict(FR=0, R=0, BR=0, FL=(t >> 4) & 1, FC=(t >> 3) & 1, L=(t >> 2) & 1, BL=(t >> 1) & 1, BC=t & 1)
            else:
                fam, t = 1, s - 32
                c = {k: (t >> (7 - i)) & 1 for i, k in enumerate(NAMES)}
            a = pol[kappa, s]
            has_l, has_r = fam != 0, fam != 2
            lav = has_l and not c["L"]
            rav = has_r and not c["R"]
            if style == "overtaking":
                ok_l, ok_r, pre = lav and not c["FL"], rav and not c["FR"], bool(c["FC"])
                first = a == 1 if not c["FC"] else None
            else:
                ok_l, ok_r, pre = lav and c["FL"], rav and c["FR"], not c["FC"]
                first = a == 0 if c["FC"] else None
            inner = {0: 3, 1: None, 2: 4}[kappa]
            good = a != 2 and not ((a == 3 and (not has_l or c["L"])) or (a == 4 and (not has_r or c["R"]))
                                   or (a == 1 and c["FC"]))
            if first is not None:
                good &= first
            else:
                if not ok_l and not ok_r:
                    good &= a == (0 if style == "overtaking" else 1)
                elif ok_l and ok_r:
                    good &= (a == inner) if inner else a in (3, 4)
                else:
                    good &= a == (3 if ok_l else 4)
            if a == 3:
                good &= pre and ok_l
            if a == 4:
                good &= pre and ok_r
            fails += not good
    return fails


@pytest.mark.parametrize("style", ["overtaking", "tailgating"])
def test_exact_greedy_policy_satisfies_all_predicates(style):
    sol = mdp.solve(style)
    own = mdp.PREDICATE_PREFIX[style]
    assert all(len(v) == 0 for k, v in sol.failures.items() if k.startswith(own))
    assert np_predicate_failures(sol.policy, style) == 0
    # ties occur only between left and right on a straight road
    ties = np.argwhere(sol.optimal.sum(-1) > 1)
    assert len(ties) > 0
    for kappa, s in ties:
        assert kappa == 1 and set(np.flatnonzero(sol.optimal[kappa, s])) == {3, 4}


def test_predicates_detect_violations():
    sol = mdp.solve("overtaking")
    pol = sol.policy.copy()
    pol[1, 32] = 2  # brake in an internal state with everything empty
    f = mdp.failing_states(pol)
    assert (1, 32) in f["O6"] and (1, 32) in f["O1"]
    assert np_predicate_failures(pol, "overtaking") == 1


def test_combine_updates_matches_bruteforce_and_is_order_free():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(3, 320, 5)).astype(np.float32)
    sa = rng.integers(0, 40, size=500)  # many collisions
    tg = rng.normal(size=500).astype(np.float32)
    alpha = 0.75
    want = q.reshape(-1).astype(np.float64).copy()
    for idx in np.unique(sa):
        m = tg[sa == idx].astype(np.float64).mean()
        want[idx] += alpha * (m - want[idx])
    got, cnt = QL.combine_updates(jnp.asarray(q), jnp.asarray(sa), jnp.asarray(tg), alpha)
    np.testing.assert_allclose(np.asarray(got).reshape(-1), want, atol=1e-5)
    assert int(cnt.sum()) == 500
    perm = rng.permutation(500)
    got2, _ = QL.combine_updates(jnp.asarray(q), jnp.asarray(sa[perm]), jnp.asarray(tg[perm]), alpha)
    np.testing.assert_allclose(np.asarray(got2), np.asarray(got), atol=1e-6)


@pytest.mark.slow  # make test-all
def test_learner_alone_equals_learner_inside_vmap():
    n, envs, steps = 5, 64, 30
    p1 = mdp.make_params(np.asarray(mdp.STYLES["overtaking"]))
    p2 = mdp.make_params(np.asarray(mdp.STYLES["tailgating"]), epsilon=0.2)
    keys = [jax.random.key(3), jax.random.key(4)]
    run = jax.jit(lambda st, p: QL.train_steps(st, p, steps, n))
    alone = [run(QL.init_learner(k, envs, p, n), p) for k, p in zip(keys, (p1, p2))]
    st = jax.tree.map(lambda *x: jnp.stack(x), *[QL.init_learner(k, envs, p, n) for k, p in zip(keys, (p1, p2))])
    pb = jax.tree.map(lambda *x: jnp.stack(x), p1, p2)
    batched = jax.jit(jax.vmap(lambda s, p: QL.train_steps(s, p, steps, n)))(st, pb)
    for i in range(2):
        np.testing.assert_array_equal(np.asarray(batched.q[i]), np.asarray(alone[i].q))
        np.testing.assert_array_equal(np.asarray(batched.visits[i]), np.asarray(alone[i].visits))
    assert int(alone[0].visits.sum()) == envs * steps


@pytest.mark.slow  # make test-all: one compiled rollout per learner
@pytest.mark.parametrize("bootstrap", ["expected", "sampled"])
def test_materialized_steps_equal_rollouts_one_at_a_time(bootstrap):
    """learner_step (decisions and bootstrap values materialized once, V gathered on its own) and
    learner_step_batched equal each rollout's own rollout_step combined by combine_updates (brute-forced above)."""
    n, envs = 5, 64
    ps = [mdp.make_params(np.asarray(mdp.STYLES[s]), epsilon=e) for s, e in (("overtaking", 0.3), ("tailgating", 0.1))]
    sts = [QL.init_learner(jax.random.key(k), envs, p, n) for k, p in zip((5, 6), ps)]
    rng = np.random.default_rng(1)  # a Q with ties (rounded) and distinct entries
    sts = [s._replace(q=jnp.asarray(np.round(rng.normal(size=(3, 320, 5)), 1), jnp.float32), step=jnp.int32(9))
           for s in sts]

    @jax.jit
    def reference(st, p):
        qf = st.q.reshape(-1, 5)
        one = lambda env, seed: QL.rollout_step((jnp.max(qf, -1), QL.greedy_mask(qf)), env, seed, st.step, p, n,
                                                bootstrap)
        sa, target, env, _ = jax.vmap(one)(st.env, st.seeds)
        q, cnt = QL.combine_updates(st.q, sa, target, p.alpha)
        return q, st.visits + cnt, env

    single = jax.jit(lambda s, p: QL.learner_step(s, p, n, bootstrap))
    stack = lambda *x: jnp.stack(x)
    batched = jax.jit(lambda s, p: QL.learner_step_batched(s, p, n, bootstrap))(jax.tree.map(stack, *sts),
                                                                                 jax.tree.map(stack, *ps))
    for i, (st, p) in enumerate(zip(sts, ps)):
        q, visits, env = reference(st, p)
        for got in (single(st, p), jax.tree.map(lambda x, i=i: x[i], batched)):
            np.testing.assert_array_equal(np.asarray(got.q), np.asarray(q))
            np.testing.assert_array_equal(np.asarray(got.visits), np.asarray(visits))
            for a, b in zip(got.env, env):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_epsilon_greedy_frequencies():
    gmask = jnp.int32(0b00110)  # actions 1, 2 greedy
    u = jnp.arange(0, 65536, 7, dtype=jnp.int32)
    a = jax.jit(jax.vmap(lambda ue, up: QL.epsilon_greedy(gmask, ue, up, 0.25)))(u, (u * 40503) % 65536)  # one program
    a = np.asarray(a)
    frac = np.bincount(a, minlength=5) / len(a)
    np.testing.assert_allclose(frac, [0.25 / 3, 0.375, 0.375, 0.25 / 3, 0.25 / 3], atol=0.01)


@pytest.mark.parametrize("style", ["overtaking", "tailgating"])
def test_qlearning_defaults_reach_exact_behaviours(style):
    res = mdp.train(style, steps=1500, envs=1024, seed=0, progress=False)
    m = res.metrics
    own = mdp.PREDICATE_PREFIX[style]
    assert m["transitions"] == 1500 * 1024
    assert m["visited_states"] == 960
    assert all(v == 0 for k, v in m["behaviour_failures"].items() if k.startswith(own))
    assert m["agreement_with_exact"] == 1.0  # every visited state's greedy action is exactly optimal


@pytest.mark.slow  # make test-all
def test_sharded_train_steps_on_one_device_equals_train_steps():
    """shard_map + all-gather of the (index, target) pairs: with one device it is exactly train_steps."""
    n, envs, steps = 5, 64, 20
    p = mdp.make_params(np.asarray(mdp.STYLES["overtaking"]))
    st = QL.init_learner(jax.random.key(11), envs, p, n)
    want = jax.jit(lambda s, q: QL.train_steps(s, q, steps, n))(st, p)
    mesh = Mesh(np.array(jax.devices()[:1]), ("rollouts",))
    got = QL.sharded_train_steps(mesh, steps, n)(st, p)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(got.visits.sum()) == envs * steps and int(got.episodes) > 0


@pytest.mark.slow  # make test-all: a child process with 2 host devices
def test_sharded_train_steps_on_two_devices_equals_train_steps_bit_for_bit():
    """Rollouts split over 2 host devices (a child process: the device count is fixed at JAX start-up)."""
    code = """
import jax, numpy as np
from jax.sharding import Mesh
from jaxdrive import mdp
from jaxdrive.kernels import qlearning as QL
p = mdp.make_params(np.asarray(mdp.STYLES["tailgating"]))
st = QL.init_learner(jax.random.key(3), 96, p, 4)
want = jax.jit(lambda s, q: QL.train_steps(s, q, 40, 4))(st, p)
got = QL.sharded_train_steps(Mesh(np.array(jax.devices()[:2]), ("rollouts",)), 40, 4)(st, p)
assert len(jax.devices()) == 2
print(all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want))))
"""
    env = {"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "True"
