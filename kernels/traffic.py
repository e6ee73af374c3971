"""Traffic MDP of Section II (docs/model.md §1): HV-centred 5 × n window, 960-state index, features Φ, reward wᵀΦ.

Representation (all pure JAX, single environment; batch with ``vmap``):

* The window is a ``uint32`` bitmask ``occ``: bit ``row * n_lanes + lane`` is set when that cell holds a
  TV (row 0 front … row 4 back, lane 0 left … n-1 right). ``n_lanes`` is static and limited to 2..6 so that
  the 5·n cells fit in 32 bits. The HV sits in row 2, lane ``lane`` (traced int32); its cell is never set.
* The 8 neighbour bits ``b`` use the internal-lane layout
  ``b = FL·128 + FC·64 + FR·32 + L·16 + R·8 + BL·4 + BC·2 + BR`` (off-road cells are 0).
* Actions: 0 maintain, 1 accelerate, 2 brake, 3 left, 4 right.
  Features (Table III order): accelerate, brake, maintain, left, right, HV position, overtake, tailgate, accident.
* Randomness: a counter-based hash (``rand_words``) keyed by a per-environment ``uint32`` seed that the caller
  derives from a ``jax.random`` key. Same seed and step ⇒ same words, whatever the batch layout. Threefry
  costs ~14 ns per 32-bit word on the 2-core CPU this was tuned on, ten times the whole step budget.
* TV moves ("every TV moves once in a random order", step 4): two TVs can influence each other's allowed
  moves only if their cells are within Manhattan distance 2. The cells are split into 5 colour classes
  ``(row + L·lane + c) mod 5`` (L = ±2) whose members are ≥ 3 apart, so every class moves simultaneously and
  exactly as in a sequential pass. The order is a random one of 20 class orders (L, shift c, direction), which
  puts every interacting pair in either order with probability ½; the no-TV-accident rule is exact.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

N_ROWS = 5
HV_ROW = 2
N_ACTIONS = 5
N_STATES = 320
N_FEATURES = 9
MAINTAIN, ACCELERATE, BRAKE, LEFT, RIGHT = range(5)
LEFT_CURVE, STRAIGHT, RIGHT_CURVE = range(3)
FEATURE_NAMES = ("accelerate", "brake", "maintain", "left_turn", "right_turn", "hv_position", "overtake",
                 "tailgate", "accident")
NEIGHBOUR_NAMES = ("FL", "FC", "FR", "L", "R", "BL", "BC", "BR")
TV_PROBS = (0.2522, 0.2126, 0.1494, 0.1936, 0.1922)  # maintain, accelerate, brake, left, right [code]
W_OVERTAKING = (0.075, -0.625, 0.0, -0.05, -0.05, 0.0, 0.05, 0.0, -0.15)  # Table III w1
W_TAILGATING = (0.05, -0.5, 0.0, -0.025, -0.025, 0.0, 0.025, 0.225, -0.15)  # Table III w2
STYLES = {"overtaking": W_OVERTAKING, "tailgating": W_TAILGATING}  # the one table of named styles
STYLE_PREDICATE_PREFIX = {"overtaking": "O", "tailgating": "T"}  # Section VI-C: O1..O7 / T1..T7
ACTION_NAMES = ("maintain", "accelerate", "brake", "left", "right")
# docs/model.md §1 default hyper-parameters (the fields of MDPParams besides tv_probs / weights)
DEFAULT_HYPER = {"epsilon": 0.08, "alpha": 0.75, "gamma": 0.5, "episode_len": 200, "init_density": 0.3,
                 "kappa_period": 5}


class MDPParams(NamedTuple):
    """Traced MDP / learning parameters (a pytree; vmap over any leaf for sweeps)."""

    tv_probs: jax.Array  # (5,) TV action probabilities, Section II [code]
    weights: jax.Array  # (9,) reward weights w, R = wᵀΦ (Table III)
    epsilon: jax.Array  # ε-greedy exploration
    alpha: jax.Array  # learning rate
    gamma: jax.Array  # discount
    episode_len: jax.Array  # int32, episode ends after this many steps
    init_density: jax.Array  # probability that a window cell is occupied at reset
    kappa_period: jax.Array  # int32, curvature mode changes every kappa_period steps

    @property
    def max_steps_in_episode(self):
        """gymnax's name of the episode length (gymnax clients read it)."""
        return self.episode_len


def default_params(weights=W_OVERTAKING) -> MDPParams:
    """docs/model.md §1 defaults (``DEFAULT_HYPER``: γ = 0.5, α = 0.75, ε = 0.08, 200 steps, density 0.3, period 5)."""
    h = DEFAULT_HYPER
    return MDPParams(jnp.asarray(TV_PROBS, jnp.float32), jnp.asarray(weights, jnp.float32),
                     jnp.float32(h["epsilon"]), jnp.float32(h["alpha"]), jnp.float32(h["gamma"]),
                     jnp.int32(h["episode_len"]), jnp.float32(h["init_density"]), jnp.int32(h["kappa_period"]))


def _u32(x):
    return jnp.asarray(x, jnp.uint32)


def _bit(occ, cell, valid=True):
    """Bit ``cell`` of ``occ`` as int32 (0 where ``valid`` is False or cell is outside 0..31)."""
    ok = jnp.logical_and(valid, jnp.logical_and(cell >= 0, cell < 32))
    c = jnp.clip(cell, 0, 31).astype(jnp.uint32)
    return jnp.where(ok, ((occ >> c) & _u32(1)).astype(jnp.int32), 0)


# ----------------------------------------------------------------------------------------------- PRNG

def hash32(x):
    """lowbias32 integer hash (Wellons): a bijection of uint32 with good avalanche."""
    x = _u32(x)
    x = x ^ (x >> 16)
    x = x * _u32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * _u32(0x846CA68B)
    return x ^ (x >> 16)


def rand_words(seed, step, n_words: int):
    """``n_words`` pseudo-random uint32 words for (environment seed, step); counter-based, order free."""
    return jnp.stack(rand_word_list(seed, step, n_words), axis=-1)


def rand_word_list(seed, step, n_words: int):
    """rand_words as a tuple of ``n_words`` scalars (same bits): under vmap each word is its own (N,) array, so
    XLA fuses its hash into the consumers instead of materialising an interleaved (N, n_words) table."""
    base = hash32(_u32(seed) ^ hash32(_u32(step) * _u32(0x9E3779B1) + _u32(0x632BE5AB)))
    return tuple(hash32(base + _u32(((j + 1) * 0x85EBCA77) & 0xFFFFFFFF)) for j in range(n_words))


def n_words(n_lanes: int) -> int:
    """Random words one step uses (ε-greedy, spawn counts, class order, row priorities, TV actions)."""
    return 3 + n_lanes + (N_ROWS * n_lanes + 1) // 2


def _uniform_int(u16, m):
    """U{0..m-1} from a 16-bit uniform (bias ≤ m/65536)."""
    return (u16 * m) >> 16


uniform_int = _uniform_int  # public name for other kernels


def hv_bit(lane, n_lanes: int):
    return _u32(1) << (HV_ROW * n_lanes + jnp.asarray(lane, jnp.int32)).astype(jnp.uint32)


# ------------------------------------------------------------------------------------------ state index

def neighbour_bits(occ, lane, n_lanes: int):
    """The 8 neighbour bits b = FL·128+FC·64+FR·32+L·16+R·8+BL·4+BC·2+BR (off-road cells 0) [docs/model.md §1]."""
    lane = jnp.asarray(lane, jnp.int32)
    b = jnp.int32(0)
    k = 7
    for dr in (-1, 0, 1):
        for dl in (-1, 0, 1):
            if dr == 0 and dl == 0:
                continue
            ln = lane + dl
            on = jnp.logical_and(ln >= 0, ln < n_lanes)
            b = b + (_bit(occ, (HV_ROW + dr) * n_lanes + ln, on) << k)
            k -= 1
    return b


def _nb(b, name):
    return (b >> (7 - NEIGHBOUR_NAMES.index(name))) & 1


def encode(b, family):
    """State index 0..319 from neighbour bits and lane family (0 left edge, 1 internal, 2 right edge)."""
    left = (_nb(b, "FC") * 16 + _nb(b, "FR") * 8 + _nb(b, "R") * 4 + _nb(b, "BC") * 2 + _nb(b, "BR"))
    right = 288 + (_nb(b, "FL") * 16 + _nb(b, "FC") * 8 + _nb(b, "L") * 4 + _nb(b, "BL") * 2 + _nb(b, "BC"))
    return jnp.where(family == 0, left, jnp.where(family == 2, right, 32 + b)).astype(jnp.int32)


def decode(s):
    """State index 0..319 → (neighbour bits b, family)."""
    s = jnp.asarray(s, jnp.int32)
    fam = jnp.where(s < 32, 0, jnp.where(s < 288, 1, 2))
    t = s - jnp.where(fam == 2, 288, 0)
    left = (((t >> 4) & 1) << 6) | (((t >> 3) & 1) << 5) | (((t >> 2) & 1) << 3) | (((t >> 1) & 1) << 1) | (t & 1)
    right = (((t >> 4) & 1) << 7) | (((t >> 3) & 1) << 6) | (((t >> 2) & 1) << 4) | (((t >> 1) & 1) << 2) | (
        (t & 1) << 1)
    b = jnp.where(fam == 0, left, jnp.where(fam == 2, right, s - 32))
    return b.astype(jnp.int32), fam.astype(jnp.int32)


def family(lane, n_lanes: int):
    """Lane family: 0 left edge (lane 0), 2 right edge (lane n-1), 1 internal."""
    return jnp.where(lane == 0, 0, jnp.where(lane == n_lanes - 1, 2, 1)).astype(jnp.int32)


def state_index(occ, lane, n_lanes: int):
    """HV state index 0..319 of the window (docs/model.md §1 "State")."""
    return encode(neighbour_bits(occ, lane, n_lanes), family(lane, n_lanes))


def kappa_mode(t, phase, period):
    """Curvature mode ((t + phase) // period) mod 3: 0 left curve, 1 straight, 2 right curve [choice].

    The floor division is a float32 estimate corrected by one integer step (exact for |t + phase| < 2**20):
    XLA:CPU scalarises a vector integer division by a traced divisor.
    """
    x = jnp.asarray(t + phase, jnp.int32)
    per = jnp.asarray(period, jnp.int32)
    q = jnp.floor((x.astype(jnp.float32) + 0.5) / per.astype(jnp.float32)).astype(jnp.int32)
    rem = x - q * per
    q = q + (rem >= per).astype(jnp.int32) - (rem < 0).astype(jnp.int32)
    return q % 3


# --------------------------------------------------------------------------------- features and reward

def unsafe(b, fam, a):
    """Accident: accelerate into FC, brake into BC, lane change into an occupied side cell or off the road."""
    return ((a == ACCELERATE) & (_nb(b, "FC") == 1)) | ((a == BRAKE) & (_nb(b, "BC") == 1)) | (
        (a == LEFT) & ((fam == 0) | (_nb(b, "L") == 1))) | ((a == RIGHT) & ((fam == 2) | (_nb(b, "R") == 1)))


def inner_action(kappa):
    """Lane change toward the inner curb: left in a left curve, right in a right curve, -1 on a straight."""
    return jnp.where(kappa == LEFT_CURVE, LEFT, jnp.where(kappa == RIGHT_CURVE, RIGHT, -1))


def features(b, fam, a, kappa, lane=None):
    """Binary features Φ(s, a, κ) in Table III order (docs/model.md §1 definitions); HV position uses lane 0 ⇔ fam 0."""
    a = jnp.asarray(a, jnp.int32)
    bad = unsafe(b, fam, a)
    safe = ~bad
    fc = _nb(b, "FC")
    front_target = jnp.where(a == LEFT, _nb(b, "FL"), _nb(b, "FR"))
    overtake = (kappa != STRAIGHT) & (a == inner_action(kappa)) & safe & (front_target != fc)
    tailgate = (fc == 1) & safe
    hvpos = (fam == 0) if lane is None else (lane == 0)
    parts = jnp.broadcast_arrays(a == ACCELERATE, a == BRAKE, a == MAINTAIN, a == LEFT, a == RIGHT, hvpos,
                                 overtake, tailgate, bad)
    return jnp.stack(parts).astype(jnp.float32)


def reward_scalar(b, fam, a, kappa, lane, weights):
    """(R = wᵀΦ(s, a, κ), accident flag) with scalar arithmetic (the fast path of ``features``)."""
    w = jnp.asarray(weights, jnp.float32)
    bad = unsafe(b, fam, a)
    fc = _nb(b, "FC")
    front_target = jnp.where(a == LEFT, _nb(b, "FL"), _nb(b, "FR"))
    overtake = (kappa != STRAIGHT) & (a == inner_action(kappa)) & ~bad & (front_target != fc)
    w_act = jnp.where(a == ACCELERATE, w[0], jnp.where(a == BRAKE, w[1], jnp.where(a == MAINTAIN, w[2], jnp.where(
        a == LEFT, w[3], w[4]))))  # nested where: jnp.select lowers to a scalar argmax loop on XLA:CPU
    r = (w_act + w[5] * (lane == 0) + w[6] * overtake + w[7] * ((fc == 1) & ~bad) + w[8] * bad)
    return r, bad


def reward(b, fam, a, kappa, weights):
    """R = wᵀΦ(s, a, κ) (Table III)."""
    return jnp.dot(jnp.asarray(weights, jnp.float32), features(b, fam, a, kappa))


def expected_next(b, lane, a, n_lanes: int):
    """Expected next observation ŝ': HV moves, TVs stay, newly exposed cells empty [code] → (b', lane')."""
    n = {k: _nb(b, k) for k in NEIGHBOUR_NAMES}

    def pack(FL=0, FC=0, FR=0, L=0, R=0, BL=0, BC=0, BR=0):
        return FL * 128 + FC * 64 + FR * 32 + L * 16 + R * 8 + BL * 4 + BC * 2 + BR

    acc = pack(L=n["FL"], R=n["FR"], BL=n["L"], BR=n["R"])
    brk = pack(FL=n["L"], FR=n["R"], L=n["BL"], R=n["BR"])
    lft = pack(FC=n["FL"], FR=n["FC"], BC=n["BL"], BR=n["BC"])
    rgt = pack(FL=n["FC"], FC=n["FR"], BL=n["BC"], BC=n["BR"])
    bn = jnp.where(a == ACCELERATE, acc, jnp.where(a == BRAKE, brk, jnp.where(a == LEFT, lft, jnp.where(
        a == RIGHT, rgt, b))))
    ln = jnp.clip(lane + jnp.where(a == LEFT, -1, jnp.where(a == RIGHT, 1, 0)), 0, n_lanes - 1)
    return bn.astype(jnp.int32), ln.astype(jnp.int32)


# ------------------------------------------------------------------------------------------- dynamics
# Written with Python loops over lanes on per-environment scalars, so that under vmap every array is (N,)
# and XLA fuses the whole step into a few elementwise loops (small trailing axes were 4× slower).


def _u16(words, i: int):
    """The i-th 16-bit uniform (int32) of a step's words (lo half of word i//2 first)."""
    w = words[i // 2]
    return ((w >> 16) if i % 2 else (w & _u32(0xFFFF))).astype(jnp.int32)


u16 = _u16  # public name for other kernels


def _key_less(prios, n_lanes: int):
    """lt[m][l] = (key m < key l) for the unique keys prios·8 + lane (10 comparisons, shared by two spawns)."""
    lt = {}
    for m in range(n_lanes):
        for ln in range(m + 1, n_lanes):
            lt[m, ln] = prios[m] <= prios[ln]
            lt[ln, m] = ~lt[m, ln]
    return lt


def _select_k(occ, row: int, lt, k, n_lanes: int):
    """Bits of a uniform random k-subset of the vacant cells of ``row`` (``lt`` from ``_key_less``: random order)."""
    cells = [row * n_lanes + ln for ln in range(n_lanes)]
    vac = [((occ >> _u32(c)) & _u32(1)) == 0 for c in cells]
    out = _u32(0)
    for ln in range(n_lanes):
        rank = sum((vac[m] & lt[m, ln]).astype(jnp.int32) for m in range(n_lanes) if m != ln)
        out = out | jnp.where(vac[ln] & (rank < k), _u32(1 << cells[ln]), _u32(0))
    return out


def _popcount_row(occ, row: int, n_lanes: int):
    return jax.lax.population_count(occ & _u32(((1 << n_lanes) - 1) << (row * n_lanes))).astype(jnp.int32)


def _spawn_priorities(words, row: int, n_lanes: int):
    base = 6 + (0 if row == 0 else n_lanes)
    return [_u16(words, base + ln) for ln in range(n_lanes)]


def hv_move_and_spawn(occ, lane, a, words, n_lanes: int):
    """Steps 2–3: move the HV (shift / lane change), spawn a new row, then edge-spawn rows 0 and 4.

    Returns (occ after step 2, occ after step 3, lane'); ``words`` from ``rand_words`` (u16 slots 2–4 spawn
    counts, 6.. row priorities). Row 0 reuses its priorities for both spawns: the edge spawn then takes the next
    lanes of the same random order, which is again a uniform subset of the remaining vacant cells.
    """
    n = n_lanes
    win = _u32((1 << (N_ROWS * n)) - 1)
    occ = _u32(occ)
    prio0 = _key_less(_spawn_priorities(words, 0, n), n)
    prio4 = _key_less(_spawn_priorities(words, 4, n), n)
    shifted = jnp.where(a == ACCELERATE, (occ << _u32(n)) & win, jnp.where(a == BRAKE, occ >> _u32(n), occ))
    k = _uniform_int(_u16(words, 2), n)
    sp0 = _select_k(_u32(0), 0, prio0, k, n)  # used only after accelerate, when the shifted row 0 is empty
    sp4 = _select_k(_u32(0), 4, prio4, k, n)  # used only after brake, when the shifted row 4 is empty
    occ2 = shifted | jnp.where(a == ACCELERATE, sp0, _u32(0)) | jnp.where(a == BRAKE, sp4, _u32(0))
    lane2 = jnp.clip(lane + jnp.where(a == LEFT, -1, jnp.where(a == RIGHT, 1, 0)), 0, n - 1).astype(jnp.int32)
    v0 = n - _popcount_row(occ2, 0, n)
    v4 = n - _popcount_row(occ2, 4, n)
    e0 = _select_k(occ2, 0, prio0, _uniform_int(_u16(words, 3), jnp.maximum(v0, 1)), n)
    e4 = _select_k(occ2, 4, prio4, _uniform_int(_u16(words, 4), jnp.maximum(v4, 1)), n)
    return occ2, occ2 | e0 | e4, lane2


def _tv_cell_slot(n_lanes: int):
    return 6 + 2 * n_lanes


def tv_moves(occ, pending, lane, words, tv_probs, n_lanes: int):
    """Step 4: each TV in ``pending`` moves once (no-accident rule exact) → (occ', codes, rank).

    ``codes`` (5·n,) per cell: -1 no pending TV, else 0 maintain, 1 accelerate (row up, leaves at row 0),
    2 brake (row down, leaves at row 4), 3 left, 4 right. ``rank`` (5·n,): the cell's colour class position
    0..4 in the processing order. A move is allowed into a cell that is empty, not the HV's, not vacated
    earlier in the step and on the road; probabilities are ``tv_probs`` restricted and renormalised.
    """
    n = n_lanes
    p = jnp.asarray(tv_probs, jnp.float32)
    v = _uniform_int(_u16(words, 5), 20)
    lat = jnp.where(v % 2 == 0, 2, 3)  # L = +2 or -2 (≡ 3 mod 5)
    shift = (v // 2) % 5
    rev = v >= 10
    win = _u32((1 << (N_ROWS * n)) - 1)
    occ = _u32(occ) & win
    pending = _u32(pending)
    hv = hv_bit(lane, n)
    vac = _u32(0)
    one = _u32(1)
    zero = _u32(0)
    cell_of = []
    base = _tv_cell_slot(n)
    for k in range(N_ROWS):
        kk = jnp.where(rev, N_ROWS - 1 - k, k)
        # free[d] bit c: the neighbour of cell c in direction d is free (off the window through rows 0 / 4 is free)
        free = ~(occ | vac | hv)
        free_up, free_dn, free_lf, free_rt = ~(~free << _u32(n)), ~(~free >> _u32(n)), free << one, free >> one
        mu = md = ml = mr = zero
        r = kk - shift  # class row of lane 0: (kk - L·lane - shift) mod 5, then step by -L per lane
        r = jnp.where(r < 0, r + N_ROWS, r)
        for ln in range(n):
            if ln:
                r = r - lat
                r = jnp.where(r < 0, r + N_ROWS, r)
            c = r * n + ln
            cu = c.astype(jnp.uint32)
            has = ((pending >> cu) & one) == 1
            up_ok = ((free_up >> cu) & one) == 1
            dn_ok = ((free_dn >> cu) & one) == 1
            lf_ok = (((free_lf >> cu) & one) == 1) if ln > 0 else False
            rt_ok = (((free_rt >> cu) & one) == 1) if ln < n - 1 else False
            c1 = p[0] + p[1] * up_ok
            c2 = c1 + p[2] * dn_ok
            c3 = c2 + p[3] * lf_ok
            tot = c3 + p[4] * rt_ok
            x = (_u16(words, base + k * n + ln).astype(jnp.float32) + 0.5) * (tot * (1.0 / 65536.0))
            # consecutive intervals [p0, c1) [c1, c2) [c2, c3) [c3, tot): a blocked move's interval is empty
            # (and x < tot), so no "& ok" is needed; each threshold is compared once
            g1, g2, g3 = x >= c1, x >= c2, x >= c3
            m_up = (x >= p[0]) & ~g1
            m_dn = g1 & ~g2
            m_lf = g2 & ~g3
            m_rt = g3
            bit = one << cu
            mu = mu | jnp.where(m_up, bit, zero)
            md = md | jnp.where(m_dn, bit, zero)
            if ln > 0:
                ml = ml | jnp.where(m_lf, bit, zero)
            if ln < n - 1:
                mr = mr | jnp.where(m_rt, bit, zero)
            code = jnp.where(m_up, 1, jnp.where(m_dn, 2, jnp.where(m_lf, 3, jnp.where(m_rt, 4, 0))))
            cell_of.append((c, jnp.where(has, code, -1), k))
        mu, md, ml, mr = mu & pending, md & pending, ml & pending, mr & pending
        moved = mu | md | ml | mr
        occ = (occ & ~moved) | (mu >> _u32(n)) | ((md << _u32(n)) & win) | (ml >> one) | (mr << one)
        vac = vac | moved
    # every cell is in exactly one (pass, lane) slot: place the slots by one-hot sums (cheaper to compile than
    # a batched scatter; dead code when only occ' is used)
    cells = jnp.stack([c for c, _, _ in cell_of])  # (5n,)
    hit = cells[:, None] == jnp.arange(N_ROWS * n)[None, :]  # (slot, cell)
    codes = jnp.sum(jnp.where(hit, jnp.stack([x for _, x, _ in cell_of])[:, None] + 1, 0), axis=0) - 1
    rank_of = jnp.sum(jnp.where(hit, jnp.asarray([k for _, _, k in cell_of])[:, None], 0), axis=0)
    return occ, codes.astype(jnp.int32), rank_of.astype(jnp.int32)


def env_step(occ, lane, a, words, tv_probs, n_lanes: int):
    """Steps 2–4 of docs/model.md §1 for a (safe) HV action → (occ', lane'); ``words`` from ``rand_words``."""
    occ2, occ3, lane2 = hv_move_and_spawn(occ, lane, a, words, n_lanes)
    occ4, _, _ = tv_moves(occ3, occ2, lane2, words, tv_probs, n_lanes)
    return occ4, lane2


def reset(words, init_density, n_lanes: int, period=5):
    """Initial state [choice]: random lane, each window cell occupied w.p. ``init_density``, random phase.

    Uses the step's spawn and TV-move words (the step they drive is discarded when an episode resets).
    """
    n = n_lanes
    lane = _uniform_int(_u16(words, 2), n).astype(jnp.int32)
    phase = _uniform_int(_u16(words, 3), 3 * period).astype(jnp.int32)
    thr = jnp.round(init_density * 65536.0).astype(jnp.int32)
    base = _tv_cell_slot(n)
    occ = _u32(0)
    for c in range(N_ROWS * n):
        occ = occ | jnp.where(_u16(words, base + c) < thr, _u32(1 << c), _u32(0))
    return occ & ~hv_bit(lane, n), lane, phase



# --------------------------------------------------------------------------------- behaviour predicates

PREDICATES = ("O1", "O2", "O3", "O4", "O5", "O6", "O7", "T1", "T2", "T3", "T4", "T5", "T6", "T7")


def behaviour_failures(policy):
    """Section VI-C predicates on greedy actions ``policy`` (3, 320) → dict name → (3, 320) bool "fails".

    Entries with policy < 0 (never visited) never fail.
    """
    a = jnp.asarray(policy, jnp.int32)
    b, fam = decode(jnp.arange(N_STATES))
    b, fam = b[None, :], fam[None, :]
    kappa = jnp.arange(3)[:, None]
    valid = a >= 0
    fc = _nb(b, "FC") == 1
    l_emp = (fam != 0) & (_nb(b, "L") == 0)
    r_emp = (fam != 2) & (_nb(b, "R") == 0)
    ov_l, ov_r = l_emp & (_nb(b, "FL") == 0), r_emp & (_nb(b, "FR") == 0)
    tg_l, tg_r = l_emp & (_nb(b, "FL") == 1), r_emp & (_nb(b, "FR") == 1)
    inner = inner_action(kappa)
    change = (a == LEFT) | (a == RIGHT)
    bad = unsafe(b, fam, a)

    def both_rule(ok_l, ok_r):
        both = ok_l & ok_r
        curve = kappa != STRAIGHT
        return both & jnp.where(curve, a != inner, ~change)

    def one_rule(ok_l, ok_r):
        return ((ok_l & ~ok_r) & (a != LEFT)) | ((ok_r & ~ok_l) & (a != RIGHT))

    def target_rule(ok_l, ok_r, pre):
        return ((a == LEFT) & ~(pre & ok_l)) | ((a == RIGHT) & ~(pre & ok_r))

    out = {
        "O1": ~fc & (a != ACCELERATE),
        "O2": fc & ~ov_l & ~ov_r & (a != MAINTAIN),
        "O3": fc & one_rule(ov_l, ov_r),
        "O4": fc & both_rule(ov_l, ov_r),
        "O5": target_rule(ov_l, ov_r, fc),
        "O6": a == BRAKE,
        "O7": bad,
        "T1": fc & (a != MAINTAIN),
        "T2": ~fc & ~tg_l & ~tg_r & (a != ACCELERATE),
        "T3": ~fc & one_rule(tg_l, tg_r),
        "T4": ~fc & both_rule(tg_l, tg_r),
        "T5": target_rule(tg_l, tg_r, ~fc),
        "T6": a == BRAKE,
        "T7": bad,
    }
    return {k: v & valid for k, v in out.items()}
