"""Bézier lane-change planning (docs/model.md §4) against brute force and independent NumPy re-implementations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from jaxdrive.kernels import bezier as bz
from jaxdrive.kernels import curves

from jaxdrive import path as jp
from jaxdrive.errors import ParameterError


# ---------------------------------------------------------------- independent NumPy helpers (not the kernel)
def np_bezier(ctrl, t, k=0):
    """k-th derivative of a Bézier curve by repeated de Casteljau on difference points."""
    P = np.asarray(ctrl, dtype=float)
    for _ in range(k):
        P = (P.shape[0] - 1) * np.diff(P, axis=0)
    t = np.asarray(t, dtype=float)[:, None, None]
    pts = np.broadcast_to(P, (t.shape[0],) + P.shape).copy()
    while pts.shape[1] > 1:
        pts = (1 - t) * pts[:, :-1] + t * pts[:, 1:]
    return pts[:, 0]


def np_dense(pieces, m=4001):
    """Dense samples of a piecewise path: positions, heading, signed curvature (NumPy, float64)."""
    t = np.linspace(0, 1, m)
    pos, head, kap = [], [], []
    for c in np.asarray(pieces, dtype=float):
        p, d1, d2 = np_bezier(c, t), np_bezier(c, t, 1), np_bezier(c, t, 2)
        pos.append(p)
        head.append(np.arctan2(d1[:, 1], d1[:, 0]))
        kap.append((d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.hypot(d1[:, 0], d1[:, 1]) ** 3)
    return np.concatenate(pos), np.concatenate(head), np.concatenate(kap)


def wrapdeg(a):
    return math.degrees((a + math.pi) % (2 * math.pi) - math.pi)


def quad_maxk(p0, p1, p2, m=4001):
    t = np.linspace(0, 1, m)
    d1 = 2 * ((1 - t)[:, None] * (p1 - p0) + t[:, None] * (p2 - p1))
    d2 = 2 * (p2 - 2 * p1 + p0)
    return np.max(np.abs(d1[:, 0] * d2[1] - d1[:, 1] * d2[0]) / np.hypot(d1[:, 0], d1[:, 1]) ** 3)


# ---------------------------------------------------------------- generic evaluation
def test_evaluation_derivatives_against_numpy_and_finite_differences():
    rng = np.random.default_rng(1)
    for order in (1, 2, 3, 4, 6):
        c = rng.normal(size=(order + 1, 2))
        t = np.linspace(0, 1, 11)
        pos, d1, d2 = curves.bezier_derivatives(jnp.asarray(c), jnp.asarray(t), 2)
        np.testing.assert_allclose(pos, np_bezier(c, t), atol=1e-5)
        np.testing.assert_allclose(d1, np_bezier(c, t, 1), atol=1e-4)
        if order >= 2:
            np.testing.assert_allclose(d2, np_bezier(c, t, 2), atol=1e-3)
        # finite differences of the position (float64 NumPy)
        h = 1e-5
        tm = np.clip(t, h, 1 - h)
        fd = (np_bezier(c, tm + h) - np_bezier(c, tm - h)) / (2 * h)
        np.testing.assert_allclose(np_bezier(c, tm, 1), fd, atol=1e-6)


def test_curvature_of_circle_arc_and_arc_length():
    # quadratic approximating nothing special: compare arc length to a fine polyline
    c = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0], [4.0, 0.5]])
    p = np_bezier(c, np.linspace(0, 1, 200001))
    ref = np.sum(np.hypot(*np.diff(p, axis=0).T))
    assert float(jax.jit(curves.arc_length)(jnp.asarray(c))) == pytest.approx(ref, rel=1e-5)
    # the quadratic (-1, 1), (0, -1), (1, 1) is the parabola y = x², κ = 2/(1 + 4x²)^(3/2)
    cc = np.array([[-1.0, 1.0], [0.0, -1.0], [1.0, 1.0]])
    t = np.linspace(0, 1, 101)
    xs = 2 * t - 1
    kap = np.asarray(curves.bezier_curvature(jnp.asarray(cc), jnp.asarray(t)))
    np.testing.assert_allclose(kap, 2 / (1 + 4 * xs**2) ** 1.5, rtol=1e-5)
    head = np.asarray(curves.bezier_heading(jnp.asarray(cc), jnp.asarray(t)))
    np.testing.assert_allclose(head, np.arctan(2 * xs), atol=1e-6)
    assert np.all(kap > 0)  # counter-clockwise = positive


def test_de_casteljau_split_matches_reparameterised_curve():
    c = np.random.default_rng(2).normal(size=(5, 2))
    left, right = curves.de_casteljau_split(jnp.asarray(c), 0.3)
    t = np.linspace(0, 1, 9)
    np.testing.assert_allclose(np_bezier(np.asarray(left), t), np_bezier(c, 0.3 * t), atol=1e-5)
    np.testing.assert_allclose(np_bezier(np.asarray(right), t), np_bezier(c, 0.3 + 0.7 * t), atol=1e-5)


# ---------------------------------------------------------------- Theorem 4.1 / Algorithm 1
@pytest.mark.parametrize("W,L", [(4.0, 10.0), (4.0, 3.0), (3.5, 20.0), (4.0, 1.5)])
def test_theorem41_p1_minimises_max_curvature_on_AN(W, L):
    p0, p2 = np.zeros(2), np.array([W / 2, L])
    ny = L / 2 + W**2 / (8 * L)
    ps = np.linspace(L / 2, ny, 801)
    ks = np.array([quad_maxk(p0, np.array([0.0, p]), p2, 2001) for p in ps])
    i = int(np.argmin(ks))
    assert 0 < i < len(ps) - 1  # interior minimum on AN
    # the grid outside AN (on P0D) is worse
    outside = [quad_maxk(p0, np.array([0.0, p]), p2, 2001) for p in (0.3 * L, 0.45 * L, 1.05 * ny, 0.95 * L)]
    assert min(outside) > ks[i]
    p1 = np.asarray(bz.theorem41_p1(jnp.float32(W), jnp.float32(L)))
    assert p1[1] == pytest.approx(ps[i], abs=2 * (ps[1] - ps[0]))
    phi = math.atan(W / (2 * L))
    kstar = float(bz.theorem41_kappa(jnp.float32(phi), jnp.float32(W)))
    assert kstar == pytest.approx(ks[i], rel=1e-4)
    assert quad_maxk(p0, p1, p2, 20001) == pytest.approx(kstar, rel=1e-4)
    # the printed angle (2T in the denominator) gives a worse P1
    T = math.tan(phi)
    psi_printed = math.atan((math.sqrt(8 * T * T + 9) - 3) / (2 * T))
    p_printed = np.array([0.0, L / 2 + W / 4 * math.tan(phi - psi_printed)])
    assert quad_maxk(p0, p_printed, p2) > kstar * (1 + 1e-4)


def test_theorem41_max_curvature_decreases_then_increases_along_P0D():
    W, L = 4.0, 5.0
    p0, p2 = np.zeros(2), np.array([W / 2, L])
    ps = np.linspace(0.05 * L, 0.95 * L, 400)
    ks = np.array([quad_maxk(p0, np.array([0.0, p]), p2, 2001) for p in ps])
    i = int(np.argmin(ks))
    assert np.all(np.diff(ks[: i + 1]) < 0) and np.all(np.diff(ks[i:]) > 0)


def test_printed_algorithm1_reaches_only_about_a_quarter():
    """docs/model.md §4: the literal printed Algorithm 1 (2T, W/(2 sin φ), L = W/tan φ) gives ~¼ of κ̄_max."""
    from scipy.optimize import brentq

    W, kb = 4.0, 0.1

    def printed(phi):
        T = math.tan(phi)
        psi = math.atan((math.sqrt(8 * T * T + 9) - 3) / (2 * T))
        return 3 * math.tan(psi) / (W / (2 * math.sin(phi)) * math.cos(psi)), psi

    phi = brentq(lambda p: printed(p)[0] - kb, 1e-6, math.pi / 2 - 1e-6)
    psi = printed(phi)[1]
    L = W / math.tan(phi)
    k = quad_maxk(np.zeros(2), np.array([0, L / 2 + W * math.tan(phi - psi) / 4]), np.array([W / 2, L]))
    assert 0.2 < k / kb < 0.3


# ---------------------------------------------------------------- Theorem 4.2
def np_quartic_kappa(delta, q, t):
    G = q / 2 - 2 * delta
    x = t * (1 - t)
    d1 = 4 * delta + 12 * x[:, None] * G
    return 24 * (1 - 2 * t) * (delta[0] * q[1] - delta[1] * q[0]) / np.hypot(d1[:, 0], d1[:, 1]) ** 3


def test_eq15_matches_generic_curvature_of_eq14():
    rng = np.random.default_rng(3)
    for _ in range(5):
        p0, delta, p4 = rng.normal(size=(3, 2))
        ctrl = np.stack([p0, p0 + delta, (p0 + p4) / 2, p4 - delta, p4])
        t = np.linspace(0, 1, 21)
        d1, d2 = np_bezier(ctrl, t, 1), np_bezier(ctrl, t, 2)
        kap = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.hypot(d1[:, 0], d1[:, 1]) ** 3
        np.testing.assert_allclose(np_quartic_kappa(delta, p4 - p0, t), kap, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(bz.symmetric_quartic(p0, delta, p4)), ctrl, atol=1e-6)


@settings(max_examples=20, deadline=None)
@given(ang=st.floats(0.05, 1.4), qn=st.floats(1.0, 20.0), frac=st.floats(0.02, 0.9))
def test_theorem42_monotonicity_and_max(ang, qn, frac):
    q = qn * np.array([math.sin(ang), math.cos(ang)])
    delta = np.array([0.0, frac * q[1]])  # along P0D = +y; L = q_y
    ratio = np.linalg.norm(delta) / q[1] * 32  # monotone iff ≤ 9
    t = np.linspace(0, 0.5, 200001)
    ak = np.abs(np_quartic_kappa(delta, q, t))
    mono_sampled = bool(np.all(np.diff(ak) <= 1e-12 * ak.max()))
    kmax, tstar, mono = bz.theorem42_max_curvature(jnp.asarray(delta, jnp.float32), jnp.asarray(q, jnp.float32))
    if abs(ratio - 9) > 0.05:  # away from the boundary, where the bump is below grid resolution
        assert bool(mono) == (ratio <= 9) == mono_sampled
    assert float(kmax) == pytest.approx(ak.max(), rel=2e-4)
    if not bool(mono):
        assert float(tstar) == pytest.approx(t[np.argmax(ak)], abs=2e-3)
    # eq. 17 is the numerator of dκ/dt: same sign as a finite difference of κ (F ≠ 0 regions)
    ts = np.linspace(0.01, 0.49, 25)
    F = np.asarray(jax.vmap(lambda x: bz.theorem42_F(x, jnp.asarray(delta), jnp.asarray(q)))(ts * (1 - ts)))
    h = 1e-6
    dk = np.abs(np_quartic_kappa(delta, q, ts + h)) - np.abs(np_quartic_kappa(delta, q, ts - h))
    big = np.abs(F) > 1e-3 * np.abs(F).max()
    assert np.all(np.sign(F[big]) == np.sign(dk[big]))


# ---------------------------------------------------------------- Theorem 4.3
def test_theorem43_jerk_energy_against_quadrature():
    p0, p4 = np.array([0.0, 0.0]), np.array([1.3, 7.0])
    u = np.array([0.0, 1.0])
    t = np.linspace(0, 1, 4001)
    mags = np.linspace(0.2, 4.0, 77)
    E_num, E_cf = [], []
    for m in mags:
        ctrl = np.stack([p0, p0 + m * u, (p0 + p4) / 2, p4 - m * u, p4])
        j = np_bezier(ctrl, t, 3)
        E_num.append(np.trapezoid(np.sum(j * j, axis=1), t))
        E_cf.append(float(bz.jerk_energy(jnp.asarray(ctrl))))
    np.testing.assert_allclose(E_cf, E_num, rtol=1e-4)
    dstar = np.asarray(bz.theorem43_delta(p0, p4, u))
    assert np.linalg.norm(dstar) == pytest.approx(7.0 / 4, rel=1e-6)
    assert mags[int(np.argmin(E_num))] == pytest.approx(7.0 / 4, abs=mags[1] - mags[0])
    # general control polygon: closed form vs quadrature
    c = np.random.default_rng(4).normal(size=(5, 2))
    j = np_bezier(c, t, 3)
    assert float(bz.jerk_energy(jnp.asarray(c))) == pytest.approx(np.trapezoid(np.sum(j * j, 1), t), rel=1e-4)


# ---------------------------------------------------------------- Algorithms 1 and 2 on dense paths
def measure(plan, start):
    pos, head, kap = np_dense(plan.pieces)
    t0 = np.array([math.cos(start[2]), math.sin(start[2])])
    n0 = np.array([-t0[1], t0[0]])
    dv = pos[-1] - np.asarray(start[:2])
    return dict(maxk=np.abs(kap).max(), lon=dv @ t0, lat=dv @ n0, h0=wrapdeg(head[0] - start[2]),
                h1=wrapdeg(head[-1] - start[2]), k0=kap[0], k1=kap[-1], kap=kap, pos=pos, start_err=
                np.linalg.norm(pos[0] - np.asarray(start[:2])))


@settings(max_examples=15, deadline=None)
@given(W=st.floats(2.0, 6.0), kb=st.floats(0.01, 0.6), side=st.sampled_from([1.0, -1.0]),
       psi=st.floats(-3.1, 3.1), alg=st.sampled_from(["quartic", "quadratic"]))
def test_dense_path_hits_kappa_and_offset(W, kb, side, psi, alg):
    start = (3.0, -2.0, psi)
    plan = jp.plan_lane_change(W, kb, algorithm=alg, side=side, start=start)
    m = measure(plan, start)
    assert m["maxk"] == pytest.approx(kb, rel=1e-4)
    assert m["lat"] == pytest.approx(side * W, abs=2e-4 * W)
    assert m["start_err"] < 1e-5 * (1 + abs(start[0]))
    assert abs(m["h0"]) < 0.01 and abs(m["h1"]) < 0.01  # both algorithms start/end along the lane
    assert np.all(np.diff(m["pos"] @ np.array([math.cos(psi), math.sin(psi)])) >= -1e-5)  # never backwards
    if alg == "quartic":
        assert abs(m["k0"]) < 1e-4 * kb and abs(m["k1"]) < 1e-4 * kb
        assert np.max(np.abs(np.diff(m["kap"]))) < 0.01 * kb  # continuous curvature (4001 samples/piece)
        assert m["lon"] == pytest.approx(float(plan.K) * W, rel=1e-4)
        assert np.sign(m["kap"][len(m["kap"]) // 8]) == side  # turns towards the target lane first
    else:
        assert m["lon"] == pytest.approx(2 * float(plan.L), rel=1e-4)


def test_algorithm2_matches_literal_step8_construction():
    """Steps 5-10 evaluated literally on τ (NumPy), against the kernel's pieces (paper frame → global)."""
    W, kb = 4.0, 0.15
    for variant in ("corrected", "paper"):
        if variant == "corrected":
            K = math.sqrt((math.sqrt(1 + 256 / (W * kb) ** 2) - 1) / 2)
            d = math.sqrt(1 + K * K) * W / (3 * K)
            ell = 1.5 * K * d
        else:
            K = math.sqrt((math.sqrt(1 + 144 / (W * kb) ** 2) - 1) / 2)
            d = math.sqrt(1 + K * K) * W / (4 * K)
            ell = 2 * K * d
        theta = math.atan(K) if variant == "corrected" else math.atan(ell / (2 * d))
        for sgn in (1.0, -1.0):  # paper ±: +1 = towards +x = right of travel
            base = np.array([[0, 0], [0, ell / 4], [sgn * d / 2, ell / 2], [sgn * d, 3 * ell / 4], [sgn * d, ell]])
            tau = np.linspace(0, 1, 401)
            out = []
            for ta in tau:
                if ta < 0.25:
                    g = np_bezier(base, [0.5 - 2 * ta])[0]
                    z = 2 * np.array([g[0], 0.0]) - g  # 2(γ̂·i, 0) − γ̂
                elif ta <= 0.75:
                    z = np_bezier(base, [2 * ta - 0.5])[0]
                else:
                    g = np_bezier(base, [2.5 - 2 * ta])[0]
                    z = 2 * np.array([g[0], ell]) - g  # 2(γ̂·i, ℓ) − γ̂
                z = z + np.array([-sgn * d / 2, ell / 2])
                a = -sgn * (math.pi / 2 - theta)
                out.append([math.cos(a) * z[0] - math.sin(a) * z[1], math.sin(a) * z[0] + math.cos(a) * z[1]])
            out = np.array(out)
            lane = np.stack([out[:, 1], -out[:, 0]], 1)  # paper (x right, y along) → (forward, left)
            plan = bz.algorithm2(W, kb, side=-sgn, variant=variant)
            np.testing.assert_allclose(plan.K, K, rtol=1e-5)
            np.testing.assert_allclose(plan.d, d, rtol=1e-5)
            np.testing.assert_allclose(plan.ell, ell, rtol=1e-5)
            pos = np.concatenate([np_bezier(c, np.linspace(0, 1, 101))[:-1] for c in np.asarray(plan.pieces)]
                                 + [np.asarray(plan.pieces)[-1, -1:]])
            np.testing.assert_allclose(pos, lane, atol=1e-4)
            assert lane[-1] @ [0, 1] == pytest.approx(-sgn * W, rel=1e-5)


@pytest.mark.parametrize("kb,expected", [(0.05, 2.57), (0.1, None), (0.15, None), (0.2, None), (0.25, 5.35)])
def test_paper_variant_kappa_offset_and_heading_error(kb, expected):
    W = 4.0
    plan = jp.plan_lane_change(W, kb, variant="paper")
    m = measure(plan, (0.0, 0.0, 0.0))
    K = math.sqrt((math.sqrt(1 + 144 / (W * kb) ** 2) - 1) / 2)
    err = math.degrees(math.atan(1 / K) - math.atan(3 / (4 * K)))  # printed P1P3 tangent vs true (3/2)Q − 2Δ
    assert m["maxk"] == pytest.approx(kb, rel=1e-4)
    assert m["lat"] == pytest.approx(W, rel=1e-5) and m["lon"] == pytest.approx(K * W, rel=1e-5)
    assert abs(m["h0"]) == pytest.approx(err, abs=1e-3) and abs(m["h1"]) == pytest.approx(err, abs=1e-3)
    if expected is not None:  # docs/model.md: 2.6° at κ̄ = 0.05, 5.4° at κ̄ = 0.25 (hand computation: 2.57°, 5.35°)
        assert abs(m["h0"]) == pytest.approx(expected, abs=0.01)
    assert 2.6 - 0.05 <= abs(m["h0"]) <= 5.4


def test_algorithm1_phi_is_jittable_vmappable_and_differentiable():
    W = jnp.array([3.0, 4.0, 5.0])
    kb = jnp.array([0.05, 0.1, 0.3])
    phi = jax.jit(jax.vmap(bz.algorithm1_phi))(W, kb)
    np.testing.assert_allclose(jax.vmap(bz.theorem41_kappa)(phi, W), kb, rtol=1e-5)
    g = jax.jit(jax.grad(bz.algorithm1_phi, argnums=1))(4.0, 0.1)
    h = 1e-3
    f = jax.jit(bz.algorithm1_phi)
    fd = (f(4.0, 0.1 + h) - f(4.0, 0.1 - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-2)
    # infeasible under jit: W·κ̄ clipped just below 6√3 (φ finite, near π/2); the plan says valid=False
    phi_inf = float(f(4.0, 3.0))
    assert math.isfinite(phi_inf) and float(bz.theorem41_kappa(phi_inf, 4.0)) == pytest.approx(6 * math.sqrt(3) / 4,
                                                                                                rel=1e-3)
    assert not bool(jax.jit(bz.algorithm1)(4.0, 3.0).valid) and bool(jax.jit(bz.algorithm1)(4.0, 0.3).valid)


# jit and vmap over every input (start pose included); the kernel-domain test below calls it too
TABLE = jax.jit(jax.vmap(lambda w, k, s, x0: bz.lane_change_table(w, k, side=s, start=x0, n=401, lead_in=2.0)))


def test_lane_change_table_jit_vmap_over_traced_inputs():
    tab = TABLE(jnp.array([3.5, 4.0]), jnp.array([0.1, 0.2]), jnp.array([1.0, -1.0]), jnp.zeros((2, 3)))
    assert tab.x.shape == (2, 401 + 16)
    assert np.asarray(tab.end)[:, 1] == pytest.approx([3.5, -4.0], abs=1e-4)
    assert np.all(np.diff(np.asarray(tab.s), axis=1) >= 0)


# ---------------------------------------------------------------- tables and projection
def test_table_values_against_numpy_and_leads():
    start = (1.0, 2.0, 0.7)
    plan = jp.plan_lane_change(4.0, 0.2, algorithm="quartic", side=-1.0, start=start)
    tab = jp.table_jit(plan.pieces, n=801, lead_in=5.0, lead_out=7.0, n_lead=8)
    ib, ie = int(tab.i_begin), int(tab.i_end)
    x, y = np.asarray(tab.x), np.asarray(tab.y)
    # positions: compare to NumPy evaluation on the same global parameter grid
    u = np.linspace(0, 4, 801)
    idx = np.minimum(np.floor(u).astype(int), 3)
    ref = np.array([np_bezier(np.asarray(plan.pieces)[i], [uu - i])[0] for i, uu in zip(idx, u)])
    np.testing.assert_allclose(np.stack([x, y], 1)[ib:ie + 1], ref, atol=1e-4)
    # arc length against the polyline length of a much finer sampling
    pos, _, _ = np_dense(plan.pieces, 20001)
    arc = np.sum(np.hypot(*np.diff(pos, axis=0).T))
    assert float(tab.s_end - tab.s_begin) == pytest.approx(arc, rel=1e-6)
    assert float(tab.length) == pytest.approx(arc + 12.0, rel=1e-6)
    # lead segments: straight, along the lane, zero curvature
    d0 = np.array([math.cos(0.7), math.sin(0.7)])
    np.testing.assert_allclose([x[0], y[0]], np.array(start[:2]) - 5.0 * d0, atol=1e-4)
    np.testing.assert_allclose([x[-1], y[-1]], ref[-1] + 7.0 * d0, atol=1e-4)
    assert np.all(np.asarray(tab.curvature)[:ib] == 0)


PROJECT = jax.jit(curves.project)


def brute_project(px, py, P):
    d = np.hypot(P[:, 0] - px, P[:, 1] - py)
    return int(np.argmin(d)), d.min()


def test_projection_against_brute_force_dense_sampling():
    start = (0.0, 0.0, 0.3)
    plan = jp.plan_lane_change(4.0, 0.15, algorithm="quartic", side=1.0, start=start)
    tab = jp.table_jit(plan.pieces, n=1001, lead_in=3.0, lead_out=3.0)
    pos, head, kap = np_dense(plan.pieces, 40001)  # ~160k points, 0.1 mm spacing
    seg = np.hypot(*np.diff(pos, axis=0).T)
    s_ref = np.concatenate([[0], np.cumsum(seg)]) + 3.0
    rng = np.random.default_rng(5)
    pts = pos[rng.integers(0, len(pos), 40)] + rng.uniform(-1.0, 1.0, (40, 2))
    proj = jax.jit(jax.vmap(curves.project, in_axes=(None, 0)))(tab, jnp.asarray(pts, jnp.float32))
    for j, (px, py) in enumerate(pts):
        i, dist = brute_project(px, py, pos)
        if i in (0, len(pos) - 1):
            continue  # foot point on a lead segment
        t = np.array([math.cos(head[i]), math.sin(head[i])])
        side = np.sign(t[0] * (py - pos[i, 1]) - t[1] * (px - pos[i, 0]))
        assert float(proj.lateral_error[j]) == pytest.approx(side * dist, abs=2e-4)
        assert float(proj.s[j]) == pytest.approx(s_ref[i], abs=2e-3)
        assert wrapdeg(float(proj.heading[j]) - head[i]) == pytest.approx(0, abs=0.05)
        assert float(proj.curvature[j]) == pytest.approx(kap[i], abs=2e-3 * 0.15 + 1e-4)


def test_projection_beyond_ends_and_gradient():
    tab = jp.lane_change_table(4.0, 0.1, side=1.0, start=(0.0, 0.0, 0.0), n=401, lead_in=2.0, lead_out=2.0)
    L = float(tab.end[0])
    p = PROJECT(tab, jnp.array([-10.0, 0.5]))  # behind the start: straight extrapolation
    assert float(p.s) == pytest.approx(-8.0, abs=1e-4) and float(p.lateral_error) == pytest.approx(0.5, abs=1e-5)
    p = PROJECT(tab, jnp.array([L + 10.0, 4.0 - 0.25]))
    assert float(p.s) == pytest.approx(float(tab.length) + 8.0, abs=1e-3)
    assert float(p.lateral_error) == pytest.approx(-0.25, abs=1e-4)
    # gradient of the lateral error w.r.t. the point: finite and equal to the left normal of the path
    q = jnp.array([0.5 * L, 2.3])
    g = jax.jit(jax.grad(lambda z: curves.project(tab, z).lateral_error))(q)
    h = float(PROJECT(tab, q).heading)
    np.testing.assert_allclose(np.asarray(g), [-math.sin(h), math.cos(h)], atol=2e-3)
    gs = jax.jit(jax.grad(lambda z: curves.project(tab, z).s))(q)
    assert np.all(np.isfinite(np.asarray(gs)))
    fd = (PROJECT(tab, q + jnp.array([1e-2, 0])).s - PROJECT(tab, q - jnp.array([1e-2, 0])).s) / 2e-2
    assert float(gs[0]) == pytest.approx(float(fd), rel=5e-2)


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize("kw,name", [
    (dict(width=4.0, kappa_max=0.0), "kappa_max"), (dict(width=4.0, kappa_max=-0.1), "kappa_max"),
    (dict(width=0.0, kappa_max=0.1), "width"), (dict(width=-4.0, kappa_max=0.1), "width"),
    (dict(width=float("nan"), kappa_max=0.1), "width"), (dict(width=4.0, kappa_max=float("nan")), "kappa_max"),
    (dict(width=4.0, kappa_max=2.6, algorithm="quadratic"), "kappa_max"),
    (dict(width=4.0, kappa_max=0.1, side=0.0), "side"),
    (dict(width=4.0, kappa_max=0.1, algorithm="quadratic", variant="paper"), "variant"),
    (dict(width=1e30, kappa_max=0.1), "width"), (dict(width=1e-30, kappa_max=0.1), "width"),
    (dict(width=4.0, kappa_max=1e30), "kappa_max"), (dict(width=4.0, kappa_max=1e-30), "kappa_max"),
    (dict(width="4", kappa_max=0.1), "width"), (dict(width=4.0, kappa_max=[0.1, float("inf")]), "kappa_max"),
    (dict(width=4.0, kappa_max=0.1, start=(0.0, 0.0, 1e3)), "start"),
    (dict(width=4.0, kappa_max=0.1, start=(1e30, 0.0, 0.0)), "start"),
    (dict(width=4.0, kappa_max=0.1, lead_in=-1.0), "lead_in"),
    (dict(width=4.0, kappa_max=0.1, lead_out=1e30), "lead_out"),
])
def test_infeasible_inputs_raise_parameter_error(kw, name):
    with pytest.raises(ParameterError) as e:
        jp.lane_change_table(**kw)
    assert e.value.name == name and name in str(e.value)


def test_algorithm1_limit_is_sharp():
    W = 4.0
    kb = 0.999 * 6 * math.sqrt(3) / W  # just below the supremum: still feasible
    plan = jp.plan_lane_change(W, kb, algorithm="quadratic")
    assert measure(plan, (0, 0, 0))["maxk"] == pytest.approx(kb, rel=1e-3)


# ---------------------------------------------------------------- kernel domain: finite everywhere, valid flag
EDGE = [0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, float("nan"), float("inf"), -float("inf"), -4.0, 1e-4, 10.0, 0.1,
        100.0]
PLAN = {alg: jax.jit(jax.vmap(lambda w, k, s, alg=alg: bz.lane_change(w, k, alg, "corrected", s)))
        for alg in ("quartic", "quadratic")}


def _in_domain_np(w, k, s, alg):
    f32 = lambda b: float(np.float32(b))  # the kernel compares float32 inputs with float32 bounds
    ok = (f32(0.1) <= w <= f32(100.0)) and (f32(1e-4) <= k <= f32(10.0)) and s in (1.0, -1.0)
    return ok and (alg == "quartic" or w * k < 6 * math.sqrt(3) * (1 - 1e-6))


@settings(max_examples=30, deadline=None)
@given(w=st.one_of(st.sampled_from(EDGE), st.floats(allow_nan=True, allow_infinity=True, width=32)),
       k=st.one_of(st.sampled_from(EDGE), st.floats(allow_nan=True, allow_infinity=True, width=32)),
       s=st.sampled_from([1.0, -1.0, 0.0, float("nan"), 2.0]), alg=st.sampled_from(["quartic", "quadratic"]))
@example(w=1.0, k=1e-4, s=1.0, alg="quartic")  # float32(1e-4) < 1e-4: on the bound in the kernel's precision
def test_planners_finite_for_any_input_and_valid_flag_matches_domain(w, k, s, alg):
    """Every input (edges 0, ±1e±30, NaN, ±inf, negative): finite control points and parameters; valid ⇔ the
    documented domain (NumPy re-statement); inside it, the path is the one the host validation accepts."""
    args = (jnp.full(2, w, jnp.float32), jnp.full(2, k, jnp.float32), jnp.full(2, s, jnp.float32))
    plan = PLAN[alg](*args)
    for leaf in jax.tree_util.tree_leaves(plan):
        assert np.all(np.isfinite(np.asarray(leaf, dtype=float)))
    w32, k32 = float(np.float32(w)), float(np.float32(k))
    assert bool(plan.valid[0]) == _in_domain_np(w32, k32, s, alg)
    if bool(plan.valid[0]):  # lateral offset = side·W: not a mirrored path
        end = np.asarray(plan.pieces)[0, -1, -1]
        assert end[1] == pytest.approx(s * w32, rel=1e-4, abs=1e-4)
    if alg == "quartic":
        tab = TABLE(*args, jnp.zeros((2, 3), jnp.float32))
        for leaf in jax.tree_util.tree_leaves(tab):
            assert np.all(np.isfinite(np.asarray(leaf, dtype=float)))


def test_negative_or_zero_inputs_are_flagged_not_mirrored():
    plan = PLAN["quartic"](jnp.array([-4.0, 4.0, 4.0, 0.0]), jnp.array([0.1, -0.1, 0.0, 0.1]), jnp.ones(4))
    assert np.asarray(plan.valid).tolist() == [False, False, False, False]
    # clipped to the domain's lower ends: the lateral offset keeps the sign of side (left), never mirrored
    assert np.all(np.asarray(plan.pieces)[:, -1, -1, 1] > 0)


def test_theorem42_43_degenerate_edges():
    """Δ = 0 or Δ ∥ Q: all control points on a line → straight segment, κ_max = 0; zero direction → Δ* = 0."""
    z = jnp.zeros(2)
    for delta, q in [(z, jnp.array([1.0, 5.0])), (jnp.array([0.0, 1.0]), jnp.array([0.0, 4.0])), (z, z),
                     (jnp.array([0.0, 1.0]), z)]:
        k, t, mono = jax.jit(bz.theorem42_max_curvature)(delta, q)
        assert float(k) == 0.0 and float(t) == 0.0 and bool(mono)
    # Q = 4Δ + small lateral part: a = 90|G|² → 0 edge of eq. 19, still finite and equal to a dense sample
    delta, q = np.array([0.0, 1.0]), np.array([1e-3, 4.0])
    k, _, _ = bz.theorem42_max_curvature(jnp.asarray(delta), jnp.asarray(q))
    tt = np.linspace(0, 0.5, 20001)
    ctrl = np.stack([np.zeros(2), delta, q / 2, q - delta, q])
    d1, d2 = np_bezier(ctrl, tt, 1), np_bezier(ctrl, tt, 2)
    ref = np.max(np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.hypot(d1[:, 0], d1[:, 1]) ** 3)
    assert math.isfinite(float(k)) and float(k) == pytest.approx(ref, rel=1e-3)
    d = np.asarray(jax.jit(bz.theorem43_delta)(jnp.zeros(2), jnp.array([1.0, 7.0]), jnp.zeros(2)))
    assert np.all(d == 0.0)


@pytest.mark.parametrize("alg,W,kb", [
    ("quartic", 0.1, 1e-4), ("quartic", 100.0, 1e-4), ("quartic", 0.1, 10.0), ("quartic", 100.0, 10.0),
    ("quadratic", 0.1, 1e-4), ("quadratic", 100.0, 1e-4), ("quadratic", 0.1, 10.0), ("quadratic", 100.0, 0.1),
])
def test_domain_corners_are_accepted_and_meet_the_targets(alg, W, kb):
    """At the corners of WIDTH_RANGE × KAPPA_RANGE the validated planner gives the target curvature and offset
    (dense float64 evaluation of its control points), not just finite numbers."""
    plan = jp.plan_lane_change(W, kb, algorithm=alg, side=-1.0)
    assert bool(plan.valid)
    m = measure(plan, (0.0, 0.0, 0.0))
    assert m["maxk"] == pytest.approx(kb, rel=2e-2)
    assert m["lat"] == pytest.approx(-W, rel=1e-3, abs=1e-4)
