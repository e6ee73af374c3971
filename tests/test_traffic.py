"""Traffic MDP (docs/model.md §1) against independent pure-Python re-implementations."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import traffic as T
from scipy import stats

NAMES = ["FL", "FC", "FR", "L", "R", "BL", "BC", "BR"]
OFFS = {"FL": (-1, -1), "FC": (-1, 0), "FR": (-1, 1), "L": (0, -1), "R": (0, 1), "BL": (1, -1), "BC": (1, 0),
        "BR": (1, 1)}
P_TV = np.array([0.2522, 0.2126, 0.1494, 0.1936, 0.1922])


def py_index(window, lane):
    """docs/model.md §1 index, written from the table (window: (5, n) 0/1 list, HV in row 2)."""
    n = len(window[0])
    c = {}
    for k, (dr, dl) in OFFS.items():
        ln = lane + dl
        c[k] = window[2 + dr][ln] if 0 <= ln < n else 0
    if lane == 0:
        return c["FC"] * 16 + c["FR"] * 8 + c["R"] * 4 + c["BC"] * 2 + c["BR"]
    if lane == n - 1:
        return 288 + c["FL"] * 16 + c["FC"] * 8 + c["L"] * 4 + c["BL"] * 2 + c["BC"]
    return (32 + c["FL"] * 128 + c["FC"] * 64 + c["FR"] * 32 + c["L"] * 16 + c["R"] * 8 + c["BL"] * 4
            + c["BC"] * 2 + c["BR"])


def to_bits(window):
    n = len(window[0])
    return sum(int(window[r][l]) << (r * n + l) for r in range(5) for l in range(n))


@pytest.mark.parametrize("n", [2, 3, 5, 6])
def test_index_bijection_and_edges(n):
    rng = np.random.default_rng(n)
    f = jax.jit(jax.vmap(lambda o, ln: T.state_index(o, ln, n)))
    for lane in range(n):
        present = [k for k, (dr, dl) in OFFS.items() if 0 <= lane + dl < n]
        occs, lanes, want = [], [], []
        for bits in itertools.product([0, 1], repeat=len(present)):
            w = rng.integers(0, 2, size=(5, n)).tolist()  # random cells outside the block
            w[2][lane] = 0
            for k in NAMES:
                dr, dl = OFFS[k]
                if 0 <= lane + dl < n:
                    w[2 + dr][lane + dl] = 0
            for k, v in zip(present, bits):
                dr, dl = OFFS[k]
                w[2 + dr][lane + dl] = v
            occs.append(to_bits(w))
            lanes.append(lane)
            want.append(py_index(w, lane))
        got = np.asarray(f(jnp.asarray(occs, jnp.uint32), jnp.asarray(lanes, jnp.int32)))
        np.testing.assert_array_equal(got, want)
        assert len(set(got.tolist())) == 2 ** len(present)  # injective on the neighbourhood
        fam_range = range(0, 32) if lane == 0 else range(288, 320) if lane == n - 1 else range(32, 288)
        assert set(got.tolist()) == set(fam_range)  # onto the family's index block


def test_decode_inverts_encode():
    s = jnp.arange(320)
    b, fam = T.decode(s)
    np.testing.assert_array_equal(np.asarray(T.encode(b, fam)), np.arange(320))


def py_unsafe(c, lane, n, a):
    return ((a == 1 and c["FC"]) or (a == 2 and c["BC"]) or (a == 3 and (lane == 0 or c["L"]))
            or (a == 4 and (lane == n - 1 or c["R"])))


def py_features(c, lane, n, a, kappa):
    bad = bool(py_unsafe(c, lane, n, a))
    inner = {0: 3, 1: None, 2: 4}[kappa]
    ft = c["FL"] if a == 3 else c["FR"]
    over = kappa != 1 and a == inner and not bad and ft != c["FC"]
    return [a == 1, a == 2, a == 0, a == 3, a == 4, lane == 0, over, bool(c["FC"]) and not bad, bad]


def test_features_and_reward_all_states():
    n = 5
    w = np.array(T.W_TAILGATING)
    f = jax.jit(lambda b, fam, a, k, ln: (T.features(b, fam, a, k, ln), T.reward_scalar(b, fam, a, k, ln, w)))
    for lane in (0, 2, 4):
        for bits in range(256):
            c = {k: (bits >> (7 - i)) & 1 for i, k in enumerate(NAMES)}
            for k in NAMES:
                if not 0 <= lane + OFFS[k][1] < n:
                    c[k] = 0
            b = sum(c[k] << (7 - i) for i, k in enumerate(NAMES))
            fam = 0 if lane == 0 else 2 if lane == n - 1 else 1
            if bits % 37:  # subsample for speed, all actions and curvatures
                continue
            for a in range(5):
                for kap in range(3):
                    phi, (r, bad) = f(b, fam, a, kap, lane)
                    want = np.array(py_features(c, lane, n, a, kap), float)
                    np.testing.assert_array_equal(np.asarray(phi), want)
                    assert float(r) == pytest.approx(float(w @ want), abs=1e-6)
                    assert bool(bad) == bool(want[8])


def py_expected_next(c, lane, n, a):
    """Move the HV in a window that holds only the known 3×3 block; TVs stay; read the new block."""
    grid = {}
    for k, (dr, dl) in OFFS.items():
        if 0 <= lane + dl < n:
            grid[(dr, lane + dl)] = c[k]
    r0, l0 = 0, lane
    if a == 1:
        r0 = -1
    elif a == 2:
        r0 = 1
    elif a == 3:
        l0 = lane - 1
    elif a == 4:
        l0 = lane + 1
    out = {}
    for k, (dr, dl) in OFFS.items():
        out[k] = grid.get((r0 + dr, l0 + dl), 0) if 0 <= l0 + dl < n else 0
    return out, l0


def test_expected_next_matches_window_model():
    n = 5
    f = jax.jit(lambda b, ln, a: T.expected_next(b, ln, a, n))
    rng = np.random.default_rng(1)
    for _ in range(150):
        lane = int(rng.integers(0, n))
        c = {k: int(rng.integers(0, 2)) if 0 <= lane + OFFS[k][1] < n else 0 for k in NAMES}
        safe = [a for a in range(5) if not py_unsafe(c, lane, n, a)]
        a = int(rng.choice(safe))
        want, l2 = py_expected_next(c, lane, n, a)
        b = sum(c[k] << (7 - i) for i, k in enumerate(NAMES))
        bn, ln = f(b, lane, a)
        assert int(ln) == l2
        assert int(bn) == sum(want[k] << (7 - i) for i, k in enumerate(NAMES))


def window(occ, n):
    return [[(occ >> (r * n + l)) & 1 for l in range(n)] for r in range(5)]


# The step tests share three compiled programs for a batch of N_ENV five-lane environments.
N_ENV = 24
step2 = jax.jit(jax.vmap(lambda o, ln, a, w: T.hv_move_and_spawn(o, ln, a, w, 5)))
step4 = jax.jit(jax.vmap(lambda o, p, ln, w: T.tv_moves(o, p, ln, w, jnp.asarray(P_TV, jnp.float32), 5)))
words_f = jax.jit(jax.vmap(lambda s, t: T.rand_words(s, t, T.n_words(5)), in_axes=(0, None)))


def test_random_steps_invariants_and_tv_frequencies():
    """Replay every TV move in the kernel's class order with the rules of docs/model.md §1, independently."""
    n, n_env, n_steps = 5, N_ENV, 30
    rng = np.random.default_rng(7)
    occ = np.zeros(n_env, np.uint32)
    lane = rng.integers(0, n, n_env).astype(np.int32)
    seeds = np.arange(n_env, dtype=np.uint32) * 7919 + 11
    for t in range(n_steps):
        acts = []
        for e in range(n_env):
            w = window(int(occ[e]), n)
            c = {k: (w[2 + dr][lane[e] + dl] if 0 <= lane[e] + dl < n else 0) for k, (dr, dl) in OFFS.items()}
            acts.append(int(rng.choice([a for a in range(5) if not py_unsafe(c, int(lane[e]), n, a)])))
        acts = np.asarray(acts, np.int32)
        words = words_f(jnp.asarray(seeds), t)
        o2, o3, l2 = (np.asarray(x) for x in step2(jnp.asarray(occ), jnp.asarray(lane), jnp.asarray(acts), words))
        o4, codes, rank = (np.asarray(x) for x in step4(jnp.asarray(o3), jnp.asarray(o2), jnp.asarray(l2), words))
        for e in range(n_env):
            before, a = window(int(occ[e]), n), acts[e]
            w2, w3 = window(int(o2[e]), n), window(int(o3[e]), n)
            # step 2: shift / lane change, a spawned row never full
            exp_lane = lane[e] + (a == 4) - (a == 3)
            assert l2[e] == exp_lane
            if a == 1:
                assert all(w2[r][l] == before[r - 1][l] for r in range(1, 5) for l in range(n))
                assert sum(w2[0]) < n
            elif a == 2:
                assert all(w2[r][l] == before[r + 1][l] for r in range(4) for l in range(n))
                assert sum(w2[4]) < n
            else:
                assert w2 == before
            # step 3: only rows 0 and 4 gain TVs, never filling a row that had a vacancy
            for r in range(5):
                for l in range(n):
                    assert w3[r][l] >= w2[r][l]
                    if r in (1, 2, 3):
                        assert w3[r][l] == w2[r][l]
            for r in (0, 4):
                if sum(w2[r]) < n:
                    assert sum(w3[r]) < n
            # step 4: replay in class order
            hv = (2, int(l2[e]))
            g = [row[:] for row in w3]
            vacated = set()
            exits = 0
            order = sorted(range(5 * n), key=lambda cc: rank[e][cc])
            for cell in order:
                r, l = divmod(cell, n)
                code = codes[e][cell]
                if not w2[r][l]:
                    assert code == -1
                    continue
                assert code >= 0 and g[r][l] == 1

                def free(rr, ll, g=g, vacated=vacated, hv=hv):
                    return 0 <= ll < n and g[rr][ll] == 0 and (rr, ll) not in vacated and (rr, ll) != hv

                allowed = [True, r == 0 or free(r - 1, l), r == 4 or free(r + 1, l), free(r, l - 1), free(r, l + 1)]
                assert allowed[code], (e, t, cell, code)
                if code == 0:
                    continue
                dr, dl = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)][code]
                g[r][l] = 0
                vacated.add((r, l))
                if 0 <= r + dr < 5:
                    g[r + dr][l + dl] = 1
                else:
                    exits += 1
            assert g == window(int(o4[e]), n)
            assert g[2][int(l2[e])] == 0
            assert sum(map(sum, g)) == sum(map(sum, w3)) - exits  # counts change only by spawns and exits
        occ, lane = o4.astype(np.uint32), l2.astype(np.int32)


def _lone_tv_codes(occ, seeds):
    """Step-4 action codes of a board whose TVs are all pending (HV in lane 2), one row per seed (step 1)."""
    o, ln = np.full(N_ENV, occ, np.uint32), np.full(N_ENV, 2, np.int32)
    return np.concatenate([np.asarray(step4(o, o, ln, words_f(jnp.asarray(seeds[i:i + N_ENV]), 1))[1])
                           for i in range(0, len(seeds), N_ENV)])


@pytest.mark.parametrize("cell,allowed", [((1, 3), [1, 1, 1, 1, 1]), ((1, 0), [1, 1, 1, 0, 1]),
                                          ((4, 4), [1, 1, 1, 1, 0])])
def test_tv_action_frequencies_chi_square(cell, allowed):
    """A lone TV's moves follow the configured probabilities restricted to its allowed moves."""
    n, m = 5, 834 * N_ENV
    r, l = cell
    codes = _lone_tv_codes(1 << (r * n + l), np.arange(m, dtype=np.uint32) + 99)
    got = np.bincount(np.asarray(codes)[:, r * n + l], minlength=5)
    q = P_TV * np.asarray(allowed)
    keep = np.asarray(allowed) == 1
    assert np.all(got[~keep] == 0)
    assert stats.chisquare(got[keep], (q / q.sum() * m)[keep]).pvalue > 1e-3, got


def test_reset_density_and_hv_cell():
    n = 5
    # one compiled program (not one eager dispatch per operation)
    occ, lane, phase = jax.jit(jax.vmap(lambda s: T.reset(T.rand_words(s, 3, T.n_words(n)), 0.3, n)))(
        jnp.arange(4000, dtype=jnp.uint32))
    occ, lane, phase = map(np.asarray, (occ, lane, phase))
    cells = (occ[:, None] >> np.arange(25, dtype=np.uint32)) & 1
    assert np.all(cells[np.arange(4000), 2 * n + lane] == 0)
    other = cells.sum() / (4000 * 24)
    assert abs(other - 0.3) < 0.01
    assert set(lane.tolist()) == set(range(n)) and set(phase.tolist()) == set(range(15))


def test_kappa_cycle():
    t = jnp.arange(30)
    np.testing.assert_array_equal(np.asarray(T.kappa_mode(t, 0, 5)), (np.arange(30) // 5) % 3)


def test_kappa_cycle_matches_integer_floor_division():
    """The float-estimate floor division in kappa_mode equals Python's // over a wide range, traced periods."""
    t = np.arange(-3000, 60000, 7)
    phase = np.arange(t.size) % 23
    f = jax.jit(T.kappa_mode)
    for period in (1, 2, 3, 5, 7, 11, 64, 97):
        got = np.asarray(f(jnp.asarray(t, jnp.int32), jnp.asarray(phase, jnp.int32), jnp.int32(period)))
        np.testing.assert_array_equal(got, ((t + phase) // period) % 3)
