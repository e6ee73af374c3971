"""Bézier lane-change planning (Section IV, docs/model.md §4): Theorems 4.1-4.3, Algorithms 1 and 2.

Pure JAX: every function is jit/vmap-able; sizes (sample counts, Bézier order) and flags (algorithm,
variant) are static Python values, everything else may be traced.

Frames
------
* **Global frame** (what callers see): (X, Y) right-handed, heading ψ measured counter-clockwise from +X,
  so ψ = 0 drives along +X and +Y is to the left. Curvature κ = dψ/ds, positive when turning left.
  A lane change starts at ``start = (X0, Y0, ψ0)`` and ends at
  ``(X0, Y0) + L·(cos ψ0, sin ψ0) + side·W·(−sin ψ0, cos ψ0)``: ``side = +1`` is a *left* lane change,
  ``side = −1`` a right one; L is the longitudinal length of the manoeuvre.
* **Paper frame** (internal only, Figs. 5-7): y along the lane, x lateral (+x to the right of travel).
  Control points are built there exactly as in the paper and mapped to the lane frame by
  (x, y) → (u, v) = (y, −x) (u along the lane, v to the left), then rigidly to the global frame.

Paths are lists of Bézier *pieces*: an array ``(n_pieces, order + 1, 2)`` of global control points, each
piece parameterised on t ∈ [0, 1]. Algorithm 1 gives 2 quadratic pieces, Algorithm 2 gives 4 quartic pieces
(the Fig. 7 reflections of the two halves of the base quartic, split by de Casteljau at t = ½). The curve
evaluation, the sampled path tables and the projection onto them are kernels.curves; ``lane_change_table``
plans and samples in one call.

Corrections of the printed paper used here (each checked by brute force in tests/test_bezier.py):
Theorem 4.1 ``tan ψ* = (√(8T²+9) − 3)/(4T)``; Algorithm 1 ``|P0M| = W/(4 sin φ)``, ``L = W/(2 tan φ)``;
eq. (17) and eq. (21) as in docs/model.md; Algorithm 2 ``variant="corrected"`` uses the true tangent at t = ½.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .curves import cross2, de_casteljau_split, path_table, rotate

SQRT3 = 3.0**0.5
ALG1_KAPPA_W_LIMIT = 6.0 * SQRT3  # sup over φ of W·κ*(φ) for Algorithm 1 (φ → π/2)

# Domain of the planners (Algorithms 1, 2, lane_change, lane_change_table). Inside it every output is finite
# in float32; outside it the kernels clip the inputs to it (NaN → the lower end, side ≥ 0 or NaN → left) and
# report ``valid = False`` (a kernel cannot raise under jit). The host layer (jaxdrive.path.validate) refuses
# such inputs with a ParameterError before any work starts.
WIDTH_RANGE = (0.1, 100.0)  # lane width / lateral offset W [m]
KAPPA_RANGE = (1e-4, 10.0)  # curvature bound κ̄_max [1/m] (turning radius 0.1 m .. 10 km)
ALG1_MARGIN = 1.0 - 1e-6  # Algorithm 1 also needs W·κ̄_max < 6√3·ALG1_MARGIN


def paper_to_global(points, start):
    """Paper frame (x lateral to the right, y along the lane) → lane frame (u, v) = (y, −x) → global frame."""
    start = jnp.asarray(start)
    lane = jnp.stack([points[..., 1], -points[..., 0]], axis=-1)
    return start[:2] + rotate(lane, start[2])


def _clip_nan(x, lo, hi):
    return jnp.clip(jnp.where(jnp.isnan(x), lo, x), lo, hi)


def in_domain(width, kappa_max, algorithm: str = "quartic", side=1.0, start=(0.0, 0.0, 0.0)):
    """True where (W, κ̄_max, side, start) lie in the planners' domain (WIDTH_RANGE, KAPPA_RANGE, side = ±1,
    finite start; Algorithm 1 also W·κ̄_max < 6√3·ALG1_MARGIN). Broadcasts over scalar inputs."""
    w = jnp.asarray(width, dtype=jnp.result_type(float))
    k = jnp.asarray(kappa_max, dtype=w.dtype)
    side = jnp.asarray(side, dtype=w.dtype)
    ok = (w >= WIDTH_RANGE[0]) & (w <= WIDTH_RANGE[1]) & (k >= KAPPA_RANGE[0]) & (k <= KAPPA_RANGE[1])
    ok &= (side == 1.0) | (side == -1.0)
    ok &= jnp.all(jnp.isfinite(jnp.asarray(start, w.dtype)), axis=-1)
    if algorithm == "quadratic":
        ok &= w * k < ALG1_KAPPA_W_LIMIT * ALG1_MARGIN
    return ok


def _domain(width, kappa_max, side, start, algorithm):
    """Inputs clipped into the domain (finite outputs everywhere) and the validity flag."""
    w = jnp.asarray(width, dtype=jnp.result_type(float))
    k = jnp.asarray(kappa_max, dtype=w.dtype)
    ok = in_domain(w, k, algorithm, side, start)
    wc = _clip_nan(w, *WIDTH_RANGE)
    kc = _clip_nan(k, *KAPPA_RANGE)
    if algorithm == "quadratic":
        kc = jnp.minimum(kc, ALG1_KAPPA_W_LIMIT * ALG1_MARGIN / wc)
    sp = jnp.where(jnp.asarray(side, w.dtype) < 0, 1.0, -1.0).astype(w.dtype)  # paper-frame lateral sign
    st = jnp.asarray(start, w.dtype)
    st = jnp.where(jnp.isfinite(st), st, 0.0)
    return wc, kc, sp, st, ok


# ----------------------------------------------------------------------------------------------------------
# Theorem 4.1 and Algorithm 1: joint quadratic Bézier curves
# ----------------------------------------------------------------------------------------------------------
def theorem41_psi(phi):
    """ψ = ∠NMP1* of Thm 4.1 [fix]: tan ψ = (√(8T²+9) − 3)/(4T), T = tan φ (stable form 2T/(√(8T²+9)+3))."""
    T = jnp.tan(phi)
    return jnp.arctan(2.0 * T / (jnp.sqrt(8.0 * T * T + 9.0) + 3.0))


def theorem41_kappa(phi, width):
    """Minimal maximum curvature κ* = 3 tan ψ / (|P0M| cos ψ), |P0M| = W/(4 sin φ) (eq. 12 [fix])."""
    psi = theorem41_psi(phi)
    return 12.0 * jnp.sin(phi) * jnp.tan(psi) / (width * jnp.cos(psi))


def theorem41_p1(width, L):
    """Optimal P1* = (0, L/2 + (W/4) tan(φ − ψ)) on segment AN for P0 = 0, P2 = (W/2, L) (Thm 4.1, paper frame)."""
    phi = jnp.arctan(width / (2.0 * L))
    psi = theorem41_psi(phi)
    return jnp.stack([jnp.zeros_like(L), L / 2.0 + 0.25 * width * jnp.tan(phi - psi)])


def algorithm1_phi(width, kappa_max, n_bisect: int = 40, n_newton: int = 3):
    """Solve κ*(φ) = κ̄_max for φ ∈ (0, π/2) (Alg. 1 step 1): fixed bisection, then Newton steps (differentiable).

    Domain: W·κ̄_max ∈ (0, 6√3) (no joint-quadratic path reaches a larger curvature). Outside it the product
    is clipped to [1e-12, 6√3·ALG1_MARGIN] (NaN → 1e-12), so φ is always finite in (0, π/2); check
    ``in_domain(..., algorithm="quadratic")`` or ``algorithm1(...).valid`` for feasibility.
    """
    width = jnp.asarray(width, dtype=jnp.result_type(float))
    kappa_max = jnp.asarray(kappa_max, dtype=width.dtype)
    target = _clip_nan(width * kappa_max, 1e-12, ALG1_KAPPA_W_LIMIT * ALG1_MARGIN)
    g = lambda phi: theorem41_kappa(phi, 1.0) - target  # W·κ*(φ) − W·κ̄, increasing in φ

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = g(mid) > 0
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    lo, hi = jax.lax.fori_loop(0, n_bisect, body, (jnp.zeros_like(target), jnp.full_like(target, jnp.pi / 2)))
    phi = jax.lax.stop_gradient(0.5 * (lo + hi))
    dg = jax.grad(lambda p: g(p))
    for _ in range(n_newton):
        phi = jnp.clip(phi - g(phi) / dg(phi), 1e-9, jnp.pi / 2 - 1e-9)
    return phi


class Alg1Plan(NamedTuple):
    """Algorithm 1 output: 2 quadratic pieces (global frame) and the parameters of Fig. 5."""

    pieces: jax.Array  # (2, 3, 2)
    phi: jax.Array  # ∠P2P0D
    psi: jax.Array  # ∠NMP1*
    L: jax.Array  # distance along the lane from P0 to the joint P2 (total longitudinal length 2L)
    P1: jax.Array  # (2,) optimal P1* in the paper frame
    valid: jax.Array  # bool: inputs in the domain (in_domain); False → the path of the clipped inputs


def algorithm1(width, kappa_max, side=1.0, start=(0.0, 0.0, 0.0)):
    """Algorithm 1 [fix]: joint quadratic Bézier lane change with max curvature κ̄_max (Thm 4.1, eq. 12).

    Domain: in_domain(width, kappa_max, "quadratic", side, start); outside it the inputs are clipped (finite
    output) and ``valid`` is False.
    """
    width, kappa_max, sp, start, valid = _domain(width, kappa_max, side, start, "quadratic")
    phi = algorithm1_phi(width, kappa_max)
    psi = theorem41_psi(phi)
    L = width / (2.0 * jnp.tan(phi))
    P0 = jnp.zeros(2, width.dtype)
    P1 = jnp.stack([jnp.zeros_like(L), L / 2.0 + 0.25 * width * jnp.tan(phi - psi)])
    P2 = jnp.stack([sp * width / 2.0, L])
    first = jnp.stack([P0, P1, P2])
    end = jnp.stack([sp * width, 2.0 * L])
    second = end - first[::-1]  # point reflection through P2, traversed forward (Alg. 1 step 5)
    pieces = paper_to_global(jnp.stack([first, second]), start)
    return Alg1Plan(pieces, phi, psi, L, P1, valid)


# ----------------------------------------------------------------------------------------------------------
# Fourth-order symmetric Bézier: Theorems 4.2, 4.3 and Algorithm 2
# ----------------------------------------------------------------------------------------------------------
def symmetric_quartic(p0, delta, p4):
    """Control points of the symmetric quartic: P1 = P0+Δ, P2 = (P0+P4)/2, P3 = P4−Δ (eq. 14)."""
    p0, delta, p4 = jnp.asarray(p0), jnp.asarray(delta), jnp.asarray(p4)
    return jnp.stack([p0, p0 + delta, 0.5 * (p0 + p4), p4 - delta, p4])


def theorem42_F(x, delta, q):
    """F(x) = 16[90|Γ|²x² − (27|Γ|² − 24Δ·Γ)x − (2|Δ|² + 9Δ·Γ)], sign of dκ/dt on t ∈ [0, ½] (eq. 17 [fix])."""
    G = 0.5 * q - 2.0 * delta
    gg, dg, dd = jnp.dot(G, G), jnp.dot(delta, G), jnp.dot(delta, delta)
    return 16.0 * (90.0 * gg * x**2 - (27.0 * gg - 24.0 * dg) * x - (2.0 * dd + 9.0 * dg))


def theorem42_max_curvature(delta, q):
    """Closed-form max |κ| of the symmetric quartic (Thm 4.2, eqs. 15, 19): κ(0) if |Δ| ≤ 9L/32, else κ(t*).

    delta = Δ = P1 − P0, q = Q = P4 − P0; L = projection of Q on Δ. Returns (kappa_max, t_star, monotone).
    Domain: any finite Δ, Q. Degenerate edges give documented finite values: Δ × Q = 0 (all control points
    on one line, incl. Δ = 0 or Q = 0) is a straight segment → (0, 0, True).
    """
    delta, q = jnp.asarray(delta), jnp.asarray(q)
    cr = jnp.abs(cross2(delta, q))
    straight = cr == 0.0
    tiny = jnp.finfo(cr.dtype).tiny
    dd = jnp.dot(delta, delta)
    nd = jnp.sqrt(dd)
    L = jnp.dot(q, delta) / jnp.maximum(nd, tiny)
    monotone = (nd <= 9.0 * L / 32.0) | straight
    G = 0.5 * q - 2.0 * delta
    gg, dg = jnp.dot(G, G), jnp.dot(delta, G)
    a, b, c = 90.0 * gg, 27.0 * gg - 24.0 * dg, 2.0 * dd + 9.0 * dg
    disc = jnp.sqrt(jnp.maximum(b * b + 4.0 * a * c, 0.0))
    # smaller root (eq. 19) in the cancellation-free form −2c/(b + √(b² + 4ac)); F linear when a = 0
    den = b + disc
    x_star = jnp.where(den != 0.0, -2.0 * c / jnp.where(den != 0.0, den, 1.0), 0.0)
    x_star = jnp.clip(x_star, 0.0, 0.25)
    t_root = 0.5 * (1.0 - jnp.sqrt(jnp.maximum(1.0 - 4.0 * x_star, 0.0)))
    t_star = jnp.where(monotone, 0.0, t_root)
    x = t_star * (1.0 - t_star)
    d1 = 4.0 * delta + 12.0 * x * G
    sp3 = jnp.maximum(jnp.sqrt(jnp.dot(d1, d1)), tiny) ** 3
    k = 24.0 * (1.0 - 2.0 * t_star) * cr / sp3
    k0 = 3.0 * cr / (8.0 * jnp.maximum(nd, tiny) ** 3)
    kmax = jnp.where(straight, 0.0, jnp.where(monotone, k0, k))
    return kmax, t_star, monotone


def jerk_energy(ctrl):
    """∫₀¹ |γ'''|² dt = 48|Q0|² + 144|Q1|² for a quartic (eq. 21 [fix]); Q0 = P0−4P1+6P2−4P3+P4, Q1 = −P0+2P1−2P3+P4."""
    P = jnp.asarray(ctrl)
    Q0 = P[0] - 4 * P[1] + 6 * P[2] - 4 * P[3] + P[4]
    Q1 = -P[0] + 2 * P[1] - 2 * P[3] + P[4]
    return 48.0 * jnp.dot(Q0, Q0) + 144.0 * jnp.dot(Q1, Q1)


def theorem43_delta(p0, p4, direction):
    """Minimum-jerk Δ* along the unit start direction: |Δ*| = L/4, L = (P4−P0)·direction (Thm 4.3).

    Domain: finite inputs; a zero direction has no tangent, and Δ* = 0 is returned (documented edge).
    """
    d = jnp.asarray(direction)
    n = jnp.linalg.norm(d)
    u = jnp.where(n > 0, d / jnp.where(n > 0, n, 1.0), 0.0)
    return 0.25 * jnp.dot(jnp.asarray(p4) - jnp.asarray(p0), u) * u


class Alg2Plan(NamedTuple):
    """Algorithm 2 output: 4 quartic pieces (global frame) and the parameters of step 1-3."""

    pieces: jax.Array  # (4, 5, 2)
    K: jax.Array  # L / W
    L: jax.Array  # longitudinal length of the whole manoeuvre
    d: jax.Array  # lateral extent of the base quartic
    ell: jax.Array  # longitudinal extent of the base quartic
    theta: jax.Array  # rotation: the path is rotated by ∓(π/2 − θ)
    base: jax.Array  # (5, 2) base quartic P0..P4 in the paper frame
    valid: jax.Array  # bool: inputs in the domain (in_domain); False → the path of the clipped inputs


def algorithm2_params(width, kappa_max, variant: str = "corrected"):
    """Algorithm 2 steps 1-3: (K, L, d, ℓ, θ) for lane width W and max curvature κ̄_max (docs/model.md §4).

    Domain: W > 0, κ̄_max > 0 with (W·κ̄_max)² and 1/(W·κ̄_max)² finite (algorithm2 clips to WIDTH_RANGE,
    KAPPA_RANGE first); this raw step does not clip.
    """
    width = jnp.asarray(width, dtype=jnp.result_type(float))
    kappa_max = jnp.asarray(kappa_max, dtype=width.dtype)
    c = {"corrected": 256.0, "paper": 144.0}[variant]
    a = c / (width * kappa_max) ** 2
    K = jnp.sqrt(0.5 * a / (jnp.sqrt(1.0 + a) + 1.0))  # √((√(1+a) − 1)/2), cancellation-free
    s = jnp.sqrt(1.0 + K * K)
    if variant == "corrected":
        d = s * width / (3.0 * K)
        ell = 1.5 * K * d
    else:
        d = s * width / (4.0 * K)
        ell = 2.0 * K * d
    theta = jnp.arctan(K)  # = atan(ℓ/(2d)) for "paper", atan(2ℓ/(3d)) for "corrected"
    return K, K * width, d, ell, theta


def algorithm2(width, kappa_max, side=1.0, start=(0.0, 0.0, 0.0), variant: str = "corrected"):
    """Algorithm 2: symmetric quartic with Δ = (0, ℓ/4) (Thm 4.3), Fig. 7 end reflections, translation, rotation.

    Domain: in_domain(width, kappa_max, "quartic", side, start); outside it the inputs are clipped (finite
    output: W, κ̄ to WIDTH_RANGE, KAPPA_RANGE, NaN to the lower end, side ≥ 0 → left) and ``valid`` is False.
    """
    width, kappa_max, sp, start, valid = _domain(width, kappa_max, side, start, "quartic")
    K, L, d, ell, theta = algorithm2_params(width, kappa_max, variant)
    zero = jnp.zeros_like(d)
    base = symmetric_quartic(jnp.stack([zero, zero]), jnp.stack([zero, ell / 4.0]), jnp.stack([sp * d, ell]))
    h1, h2 = de_casteljau_split(base, 0.5)
    refl0 = jnp.array([1.0, -1.0])  # (x, y) → (x, −y): axis through P0 along i (step 8)
    piece_a = h1[::-1] * refl0  # γ̂(0.5 − 2τ) mirrored, τ ∈ [0, ¼)
    piece_d = h2[::-1] * refl0 + jnp.stack([zero, 2.0 * ell])  # (x, 2ℓ − y), τ ∈ (¾, 1]
    zeta = jnp.stack([piece_a, h1, h2, piece_d])
    zeta = zeta + jnp.stack([-sp * d / 2.0, ell / 2.0])  # step 9 (A = origin of the paper frame)
    zeta = rotate(zeta, -sp * (jnp.pi / 2.0 - theta))  # step 10, about A
    pieces = paper_to_global(zeta, start)
    return Alg2Plan(pieces, K, L, d, ell, theta, base, valid)


def lane_change(width, kappa_max, algorithm: str = "quartic", variant: str = "corrected", side=1.0,
                start=(0.0, 0.0, 0.0)):
    """Plan one lane change: Algorithm 2 (algorithm="quartic") or Algorithm 1 ("quadratic").

    Finite for every input; ``plan.valid`` is False where the inputs are outside in_domain (then clipped)."""
    if algorithm == "quartic":
        return algorithm2(width, kappa_max, side, start, variant)
    if algorithm == "quadratic":
        if variant != "corrected":
            raise ValueError("Algorithm 1 is only implemented in its corrected form")
        return algorithm1(width, kappa_max, side, start)
    raise ValueError(f"unknown algorithm {algorithm!r}")


def lane_change_table(width, kappa_max, *, algorithm: str = "quartic", variant: str = "corrected", side=1.0,
                      start=(0.0, 0.0, 0.0), n: int = 2001, lead_in=0.0, lead_out=0.0, n_lead: int = 8):
    """Plan a lane change and sample it: a curves.LaneChangeTable of n + 2·n_lead points.

    No validation (a kernel cannot raise): inputs outside in_domain(width, kappa_max, algorithm, side, start)
    are clipped into it, so the table is always finite; lead_in/lead_out must be finite and ≥ 0 (NaN/negative
    are replaced by 0). Check in_domain for the flag; jaxdrive.path.lane_change_table validates instead."""
    lead_in = jnp.asarray(lead_in, jnp.result_type(float))
    lead_out = jnp.asarray(lead_out, jnp.result_type(float))
    lead_in = jnp.where(jnp.isfinite(lead_in) & (lead_in > 0), lead_in, 0.0)
    lead_out = jnp.where(jnp.isfinite(lead_out) & (lead_out > 0), lead_out, 0.0)
    plan = lane_change(width, kappa_max, algorithm, variant, side, start)
    return path_table(plan.pieces, n=n, lead_in=lead_in, lead_out=lead_out, n_lead=n_lead)
