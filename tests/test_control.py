"""kernels/control.py against closed forms, numpy re-implementations, SciPy and brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st
from jaxdrive.kernels import control, curves
from jaxdrive.kernels import vehicle as veh

from jaxdrive.params import AUTHORS_G, ControllerParams, TyreParams, VehicleParams

VP, TP, CP = VehicleParams(), TyreParams(), ControllerParams()


def np_lateral(v, cf, cr, p=VP):
    """Eqs. (9a)-(9b) + (31) written out by hand."""
    m, iz, lf, lr, ls = p.mass, p.yaw_inertia, p.lf, p.lr, p.preview
    A = np.array([
        [-(cf + cr) / (m * v), (lr * cr - lf * cf) / (m * v * v) - 1.0, 0.0, 0.0],
        [(lr * cr - lf * cf) / iz, -(lf * lf * cf + lr * lr * cr) / (iz * v), 0.0, 0.0],
        [-v, -ls, 0.0, v],
        [0.0, -1.0, 0.0, 0.0],
    ])
    B = np.array([cf / (m * v), lf * cf / iz, 0.0, 0.0])
    E = np.array([0.0, 0.0, v * ls, v])
    return A, B, E


def steady_state_closed_form(v, cf, cr, p=VP):
    """Textbook steady cornering per unit curvature: Gamma = L + K_us V^2, beta_ss = l_r - m l_f V^2/(L C_r)."""
    L = p.lf + p.lr
    k_us = p.mass * (p.lr * cr - p.lf * cf) / (L * cf * cr)
    beta = p.lr - p.mass * p.lf * v * v / (L * cr)
    return L + k_us * v * v, np.array([beta, v, 0.0, beta])


def test_lateral_model_matches_hand_written():
    with jax.enable_x64(True):
        A, B, E, C = control.lateral_model(12.0, VP, TP, 40000.0, 70000.0)
    A0, B0, E0 = np_lateral(12.0, 40000.0, 70000.0)
    np.testing.assert_allclose(A, A0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B, B0, rtol=1e-12)
    np.testing.assert_allclose(E, E0, rtol=1e-12)
    np.testing.assert_array_equal(C, [0, 0, 1, 0])


@given(v=st.floats(2.0, 40.0), cf=st.floats(1e4, 2e5), cr=st.floats(1e4, 2e5), ls=st.floats(0.0, 5.0),
       g=st.lists(st.floats(-5, 5), min_size=4, max_size=4))
def test_regulator_general_solve_equals_closed_form(v, cf, cr, ls, g):
    p = VP.replace(preview=ls)
    G = np.array(g)
    with jax.enable_x64(True):
        A, B, E, C = control.lateral_model(v, p, TP, cf, cr)
        H, Pi, Gam = control.ort_feedforward(A, B, E, C, jnp.asarray(G))
    gam0, pi0 = steady_state_closed_form(v, cf, cr, p)
    np.testing.assert_allclose(Gam, gam0, rtol=1e-9)
    np.testing.assert_allclose(Pi, pi0, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(H, gam0 - G @ pi0, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("ls", [0.0, 1.0, 2.5, 7.0])
def test_authors_gains_give_H_14_4363(ls):
    with jax.enable_x64(True):
        A, B, E, C = control.lateral_model(15.0, VP.replace(preview=ls), TP, 42000.0, 81000.0)
        H, _, _ = control.ort_feedforward(A, B, E, C, jnp.asarray(AUTHORS_G))
    assert abs(float(H) - 14.4363) < 5e-5
    A0, B0, _ = np_lateral(15.0, 42000.0, 81000.0, VP.replace(preview=ls))
    assert np.max(np.linalg.eigvals(A0 + np.outer(B0, AUTHORS_G)).real) < 0


def test_feedforward_differentiable_wrt_G_and_params():
    def H_of(G, cf):
        A, B, E, C = control.lateral_model(10.0, VP, TP, cf, 80000.0)
        return control.ort_feedforward(A, B, E, C, G)[0]

    with jax.enable_x64(True):
        G = jnp.asarray(AUTHORS_G)
        gG, gcf = jax.jit(jax.grad(H_of, argnums=(0, 1)))(G, 42000.0)  # one program, not per-operation dispatch
        _, pi0 = steady_state_closed_form(10.0, 42000.0, 80000.0)
        np.testing.assert_allclose(gG, -pi0, rtol=1e-9, atol=1e-12)  # dH/dG = -Pi
        h = 1.0
        fd = (steady_state_closed_form(10.0, 42000.0 + h, 80000.0)[0] - steady_state_closed_form(
            10.0, 42000.0 - h, 80000.0)[0]) / (2 * h)
        fd -= G @ (steady_state_closed_form(10.0, 42000.0 + h, 80000.0)[1]
                   - steady_state_closed_form(10.0, 42000.0 - h, 80000.0)[1]) / (2 * h)
        np.testing.assert_allclose(gcf, fd, rtol=1e-6)


def test_linear_closed_loop_regulates_dy_on_constant_curvature():
    from jaxdrive import tracking

    rho = 0.02
    for v in (5.0, 10.0, 20.0):
        G = tracking.ort_feedback_gain(v)
        H = tracking.feedforward(G, v)[0]
        cf, cr = 3.9 * 5.4 * 0.7 * VP.fz_front, 3.9 * 5.4 * 0.7 * VP.fz_rear
        A, B, E = np_lateral(v, cf, cr)
        Acl = A + np.outer(B, G)
        w = (B * H + E) * rho
        # x(T) from x(0) = 0 by the augmented matrix exponential
        M = np.zeros((5, 5))
        M[:4, :4], M[:4, 4] = Acl, w
        xT = scipy.linalg.expm(M * 30.0)[:4, 4]
        assert abs(xT[2]) < 1e-6
        _, pi0 = steady_state_closed_form(v, cf, cr)
        np.testing.assert_allclose(xT, pi0 * rho, atol=1e-6)
        # a wrong feedforward does not regulate (the test can fail)
        xw = scipy.linalg.expm(np.block([[Acl, (B * (H + 0.5) + E)[:, None] * rho], [np.zeros((1, 5))]]) * 30)
        assert abs(xw[2, 4]) > 1e-3


def circle_table(R, length=300.0, n=3001):
    s = np.linspace(0.0, length, n)
    return control.PathTable(jnp.asarray(R * np.sin(s / R)), jnp.asarray(R * (1 - np.cos(s / R))),
                             jnp.asarray(s / R), jnp.full(n, 1.0 / R), jnp.asarray(s))


# the full level's variant in make test-all (its own compiled 20 s loop); the rolling level keeps the claim here
@pytest.mark.parametrize("mode", ["rolling", pytest.param("full", marks=pytest.mark.slow)])
def test_nonlinear_closed_loop_constant_curvature_under_1mm(mode):
    from jaxdrive import tracking

    v, R = 10.0, 100.0
    gains = tracking.design_gains([v])
    with jax.enable_x64(True):
        gains = control.Gains(*(jnp.asarray(np.asarray(a), jnp.float64) for a in gains))
        x0 = veh.initial_state(v, vehicle=VP)
        m, tr = jax.jit(lambda x0, tab: control.lane_change_closed_loop(
            x0, tab, gains, v, VP, TP, CP, dt=1e-3, n_records=20, record_every=100, sub_steps=10,
            mode=mode))(x0, circle_table(R))
        dy = np.asarray(tr.preview_error)
        assert np.all(np.isfinite(dy))
        assert abs(dy[-1]) < 1e-3  # 20 s of driving on the arc
        assert np.max(np.abs(dy[5:])) < 1e-3
        assert abs(float(m.final_speed) - v) < 0.05


def test_preview_error_signs_straight_path():
    n = 101
    s = np.linspace(0, 100, n)
    tab = control.PathTable(jnp.asarray(s), jnp.zeros(n), jnp.zeros(n), jnp.zeros(n), jnp.asarray(s))
    x = jnp.array([10.0, 0.0, 0.0, 10 / 0.311, 20.3, 0.5, 0.1])  # left of the path, heading further left
    err, rho, e, s_m, j = jax.jit(lambda x: control.preview_errors(x, tab, jnp.int32(15), 1.0))(x)
    np.testing.assert_allclose(e, 0.5, atol=1e-6)
    np.testing.assert_allclose(s_m, 20.3, atol=1e-5)
    np.testing.assert_allclose(err[3], -0.1, atol=1e-6)  # dpsi = psi_t - psi
    np.testing.assert_allclose(err[2], -(0.5 + np.sin(0.1)), atol=1e-6)  # preview point 1 m ahead
    assert int(j) == 20


def test_project_near_matches_brute_force_and_curves_project():

    from jaxdrive import tracking

    tab = tracking.lane_change_path(4.0, 0.1, n=401)
    xy = np.stack([np.asarray(tab.x), np.asarray(tab.y)], 1)
    rng = np.random.default_rng(1)
    k = rng.integers(10, len(xy) - 10, 40)
    pts = xy[k] + rng.normal(0, 0.3, (40, 2))
    hint = np.array([np.argmin(np.linalg.norm(xy - p, axis=1)) for p in pts]) + rng.integers(-8, 9, 40)
    s, e, h, c, j = jax.jit(jax.vmap(lambda p, i: control.project_near(tab, p, i, window=16)))(
        jnp.asarray(pts, jnp.float32), jnp.asarray(hint, jnp.int32))
    # brute force: nearest point of the polyline, dense sampling of every segment
    t = np.linspace(0, 1, 201)[:, None, None]
    seg = xy[:-1][None] + t * (xy[1:] - xy[:-1])[None]
    d = np.array([np.linalg.norm(seg - p, axis=-1).min() for p in pts])
    np.testing.assert_allclose(np.abs(e), d, atol=2e-4)
    ref = jax.jit(jax.vmap(lambda p: curves.project(tab, p)))(jnp.asarray(pts, jnp.float32))
    for a, b in ((s, ref.s), (e, ref.lateral_error), (h, ref.heading), (c, ref.curvature)):
        np.testing.assert_allclose(a, b, atol=2e-4)


# ----------------------------------------------------------------------------------------------- speed


def np_force_bounds(beta, p=VP, t=TP):
    """Eq. (30) as printed (docs/model.md §5), numpy."""
    s_star = np.tan(np.pi / (2 * t.C)) / t.B
    mu = t.D
    tb2, sec2 = np.tan(beta) ** 2, 1 / np.cos(beta) ** 2
    q = np.sqrt(sec2 * s_star**2 - tb2)
    num = p.mass * p.gravity * p.lf * mu
    up = num * (q + tb2) / (p.wheelbase * s_star * sec2 - p.cg_height * mu * (q + tb2))
    lo = -num * (q - tb2) / (p.wheelbase * s_star * sec2 + p.cg_height * mu * (q - tb2))
    return up, lo


@given(a=st.floats(-50, 50), beta=st.floats(-0.075, 0.075))  # |tan beta| < s* = 0.0789
def test_saturated_force_within_eq30_bounds(a, beta):
    sat = float(control.saturate_accel(a, beta, VP, TP, CP))
    up, lo = np_force_bounds(beta)
    f = sat * VP.mass
    assert lo * (1 + 1e-5) - 1e-3 <= f <= up * (1 + 1e-5) + 1e-3
    assert CP.accel_min - 1e-6 <= sat <= CP.accel_max + 1e-6
    hi_a, lo_a = min(up / VP.mass, CP.accel_max), max(lo / VP.mass, CP.accel_min)
    np.testing.assert_allclose(sat, np.clip(a, lo_a, hi_a), rtol=1e-5, atol=1e-5)


def test_wheel_torque_eq26_and_gap_law():
    assert np.isclose(float(control.wheel_torque(2.0, VP)), 2.0 * (0.311 * 850 + 0.6 / 0.311), rtol=1e-6)
    # eq. (22) with lambda1 = -gap_gain, lambda2 = -speed_gain
    a = control.gap_accel(10.0, 12.0, 45.0, 11.0, 0.3, 30.0, CP)
    assert np.isclose(float(a), 0.3 - (-CP.gap_gain) * 5.0 - (-CP.speed_gain) * (-1.0), rtol=1e-6)
    tgt = [float(control.speed_target(k, 10.0, CP, 11.0)) for k in (0, 1, 2)]
    assert tgt == pytest.approx([10.0, 11.0, 8.0])
    assert float(control.speed_target(1, 10.0, CP)) == pytest.approx(12.0)


@pytest.mark.parametrize("mode", ["rolling", "full"])
def test_gap_and_speed_errors_converge_with_vehicle(mode):
    """HV behind a lead at 12 m/s with a 20 m target gap, straight road, eqs. (22)-(26) on the nonlinear car."""
    dt, n_sub, n = 1e-3, 10, 4000
    v_a, gap = 12.0, 20.0

    def step(carry, k):
        x, y_a = carry
        beta = jnp.arctan2(x[veh.VY], x[veh.VX])
        a_cmd = control.gap_accel(x[veh.X], x[veh.VX], y_a, v_a, 0.0, gap, CP)
        a = control.saturate_accel(a_cmd, beta, VP, TP, CP)
        u = jnp.stack([0.0, control.wheel_torque(a, VP)])
        x = jax.lax.scan(lambda x, _: (veh.rk4_step(x, u, dt, VP, TP, mode=mode), None), x, None, n_sub)[0]
        y_a = y_a + v_a * dt * n_sub
        return (x, y_a), (x[veh.X], x[veh.VX], y_a, a)

    x0 = veh.initial_state(8.0, vehicle=VP)
    _, (yb, vb, ya, acc) = jax.jit(lambda x0: jax.lax.scan(step, (x0, 45.0), jnp.arange(n)))(x0)
    e1 = np.asarray(ya) - np.asarray(yb) - gap
    e2 = v_a - np.asarray(vb)
    assert abs(e1[0]) > 20 and np.max(np.asarray(acc)) >= CP.accel_max - 1e-4  # starts far off, saturated
    assert abs(e1[-1]) < 0.05 and abs(e2[-1]) < 0.01


def test_project_near_window_semantics_at_path_ends_vs_numpy():
    n = 60
    s = np.linspace(0.0, 30.0, n)
    x, y = s, 0.02 * s**2
    tab = control.PathTable(*(jnp.asarray(a, jnp.float32) for a in (x, y, np.arctan(0.04 * s), 0.04 + 0 * s, s)))
    rng = np.random.default_rng(3)
    pts = np.stack([rng.uniform(-3.0, 33.0, 200), rng.uniform(-2.0, 20.0, 200)], 1)
    hint = rng.integers(0, n, 200)
    for w in (3, 16):
        j = np.asarray(jax.jit(jax.vmap(lambda p, i, w=w: control.project_near(tab, p, i, window=w)[4]))(
            jnp.asarray(pts, jnp.float32), jnp.asarray(hint, jnp.int32)))
        for p, i, jj in zip(pts, hint, j):  # nearest grid point among index-w .. index+w (clipped), first on ties
            cand = np.arange(max(0, i - w), min(n - 1, i + w) + 1)
            d2 = (x[cand] - p[0]) ** 2 + (y[cand] - p[1]) ** 2
            best = np.flatnonzero(d2 <= d2.min() * (1 + 1e-5) + 1e-9)  # float32 near-ties
            assert jj in cand[best]


def test_wrap_pi_exact_inside_and_wraps_outside():
    a = np.linspace(-3.1, 3.1, 1001).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(control.wrap_pi(jnp.asarray(a))), a)
    b = np.array([3.5, -3.5, 7.0, -10.0, 20.0])
    got = np.asarray(control.wrap_pi(jnp.asarray(b, jnp.float32)))
    np.testing.assert_allclose(got, np.angle(np.exp(1j * b)), atol=2e-6)
