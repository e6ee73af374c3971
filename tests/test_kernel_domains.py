"""Property suite: for inputs drawn from each kernel's documented domain, edges included (standstill, zero
gap, no leader, huge angles), every output is finite; vehicle energy/speed sanity (no reversing under
braking, no speed gain without torque). Each kernel is jitted once (batches of 16 drawn inputs)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from jaxdrive.kernels import control as ctl
from jaxdrive.kernels import idm, tire
from jaxdrive.kernels import vehicle as V

from jaxdrive.params import AUTHORS_G, ControllerParams, TyreParams, VehicleParams

N = 16
SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
VEH, TYRE, CTRL = VehicleParams(), TyreParams(), ControllerParams()
INF = float("inf")
BIG = float(np.float32(1e30))  # float32-representable, as hypothesis requires of float32 elements


def dom(lo, hi, *edges):
    """Batch of N float32 values in [lo, hi] or at the named edges."""
    lo, hi = float(np.float32(lo)), float(np.float32(hi))
    el = st.one_of(st.floats(lo, hi, width=32), st.sampled_from([float(np.float32(e)) for e in (lo, hi) + edges]))
    return hnp.arrays(np.float32, N, elements=el)


def finite(*xs):
    for x in jax.tree.leaves(xs):
        assert np.all(np.isfinite(np.asarray(x))), x


# ----------------------------------------------------------------------------------------------- tyre

tyres = st.builds(lambda B, C, D, E, m: TyreParams(B=B, C=C, D=D, E=E, mu_scale=min(m, 2.0 / D)),
                  st.floats(0.5, 20.0), st.floats(1.05, 6.0), st.floats(0.05, 2.0), st.floats(-2.0, 1.0),
                  st.floats(0.1, 2.0))
_mf = jax.jit(jax.vmap(lambda s, ty: tire.magic_formula(s, ty, "saturate"), in_axes=(0, None)))
_mf_lit = jax.jit(jax.vmap(tire.magic_formula, in_axes=(0, None)))
_ff = jax.jit(jax.vmap(tire.friction_forces, in_axes=(0, 0, 0, None)))
_bounds = jax.jit(jax.vmap(lambda t, ty: tire.rear_force_bounds_tan(t, VEH, ty), in_axes=(0, None)))


@SETTINGS
@given(dom(0.0, 1e6, 1e-12), dom(-1e6, 1e6, 0.0), dom(0.0, 1e6, 0.0), tyres)
def test_tyre_kernels_finite_on_domain(s, sy, fz, ty):
    ty = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), ty)
    mu = np.asarray(_mf(s, ty))
    finite(mu, _mf_lit(s, ty), _ff(s, sy, fz, ty), tire.peak_slip(ty))
    assert np.all(np.abs(mu) <= float(tire.peak_mu(ty)) * (1 + 1e-5) + abs(float(ty.Sv)))
    up, lo = _bounds(sy, ty)
    finite(up, lo)
    assert np.all(np.asarray(up) >= 0) and np.all(np.asarray(lo) <= 0)


@SETTINGS
@given(hnp.arrays(np.float32, N, elements=st.one_of(st.floats(width=32, allow_nan=False),
                                                    st.sampled_from([0.0, BIG, -BIG, INF, -INF]))))
def test_atan_and_wrap_in_range_for_any_number(x):
    a = np.asarray(jax.jit(tire.atan)(x))
    assert np.all(np.abs(a) <= np.pi / 2 + 1e-6)
    fin = np.isfinite(x)
    w = np.asarray(jax.jit(ctl.wrap_angle)(x))[fin]
    assert np.all(np.abs(w) <= np.pi + 1e-6)
    xf = x[fin]
    inside = np.abs(xf) <= 3.0  # exact inside [-pi, pi] ...
    sub = np.abs(xf) < np.finfo(np.float32).tiny  # ... except that XLA:CPU flushes subnormals to zero
    np.testing.assert_array_equal(w[inside & ~sub], xf[inside & ~sub])
    assert np.all((w[sub] == xf[sub]) | (w[sub] == 0.0))


# ---------------------------------------------------------------------------------------------- vehicle

MODES = [("rolling", 0.005, "rear"), ("rolling", 0.005, "both"), ("full", 0.0005, "rear"), ("full", 0.0005, "both"),
         ("kinematic", 0.05, "rear"), ("kinematic", 0.05, "both")]


def _step(mode, dt, brakes):
    """RK4 step (its first stage is single_track at x, so a finite step needs finite derivatives there)."""
    return jax.jit(jax.vmap(lambda x, u, ty: V.rk4_step(x, u, dt, VEH, ty, mode=mode, brakes=brakes),
                            in_axes=(0, 0, None)))


FNS = {m: _step(*m) for m in MODES}


@st.composite
def states(draw):
    vx = draw(dom(0.0, 60.0, 1e-6, 0.1))
    vy = draw(dom(-5.0, 5.0, 0.0))
    r = draw(dom(-2.0, 2.0, 0.0))
    slip = draw(dom(0.5, 1.5, 1.0))
    om = vx / VEH.wheel_radius * slip
    z = np.zeros(N, np.float32)
    x = np.stack([vx, vy, r, om, z, z, draw(dom(-1e3, 1e3, 0.0))], -1)
    u = np.stack([draw(dom(-0.6, 0.6, 0.0)), draw(dom(-1e4, 1e4, 0.0))], -1)
    return x, u


@pytest.mark.slow  # make test-all: test_vehicle's standstill test stays in the default suite
@SETTINGS
@given(st.sampled_from(MODES), states(), st.sampled_from([0.1, 0.4, 0.9, 1.4]))
def test_vehicle_derivatives_and_steps_finite_incl_standstill(mode, xu, mu):
    x, u = xu
    ty = TYRE.replace(mu_scale=mu / TYRE.D)
    finite(FNS[mode](x, u, ty))


@SETTINGS
@given(st.sampled_from(MODES), dom(0.0, 0.5, 0.0, 1e-6), dom(-1e4, -1.0), dom(-0.6, 0.6, 0.0))
def test_braking_never_reverses_from_near_standstill(mode, vx, torque, delta):
    z = np.zeros(N, np.float32)
    x = np.stack([vx, z, z, vx / VEH.wheel_radius, z, z, z], -1)
    u = np.stack([delta, torque], -1)
    step = FNS[mode]
    for _ in range(5):
        x = np.asarray(step(x, u, TYRE))
        assert np.all(x[:, V.VX] >= 0.0) and np.all(x[:, V.OMEGA] >= 0.0)


@SETTINGS
@given(st.sampled_from(MODES), dom(0.0, 60.0, 0.0, 0.1))
def test_no_speed_gain_without_torque_straight(mode, vx):
    if mode[0] == "full":  # RK4 at dt is stable above V = dt / max_stable_dt(1 m/s); below it (and > 0) the
        # wheel mode amplifies the ulp slip of omega = V_x / R_w (0.25 m/s: +3.6e-6 relative in one step)
        from jaxdrive.tracking import max_stable_dt

        vx = np.where(vx == 0.0, vx, np.maximum(vx, np.float32(mode[1] / max_stable_dt(1.0) * 1.01)))
    z = np.zeros(N, np.float32)
    x = np.stack([vx, z, z, vx / VEH.wheel_radius, z, z, z], -1)
    x1 = np.asarray(FNS[mode](x, np.zeros((N, 2), np.float32), TYRE))
    assert np.all(x1[:, V.VX] <= vx * (1 + 1e-6) + 1e-7)  # float32: omega = V_x / R_w rounds by an ulp
    np.testing.assert_allclose(x1[:, V.VX], vx, rtol=1e-5, atol=1e-5)


_lat = jax.jit(jax.vmap(lambda v: ctl.lateral_model(v, VEH, TYRE)))
_ff_h = jax.jit(jax.vmap(lambda a, b, e, c: ctl.ort_feedforward(a, b, e, c, jnp.asarray(AUTHORS_G))))
_lin = jax.jit(jax.vmap(lambda v: V.linear_model(v, VEH, TYRE)))


@SETTINGS
@given(dom(0.0, 60.0, 1e-30, 1e-6, 0.1))
def test_linear_lateral_models_and_feedforward_finite_at_standstill(v):
    A, B, E, C = _lat(v)
    finite(_lin(v), A, B, E, C, _ff_h(A, B, E, C))


_gap = jax.jit(lambda yb, vb, ya, va, aa, g: ctl.gap_accel(yb, vb, ya, va, aa, g, CTRL))
_sat = jax.jit(jax.vmap(lambda a, b: ctl.saturate_accel(a, b, VEH, TYRE, CTRL), in_axes=(0, 0)))
_sat2 = jax.jit(jax.vmap(lambda a, b: ctl.saturate_accel(a, b, VEH, TYRE, CTRL, brakes="both"), in_axes=(0, 0)))


@SETTINGS
@given(dom(-1e4, 1e4, 0.0), dom(0.0, 60.0, 0.0), dom(-1e4, 1e4, INF), dom(0.0, 60.0, 0.0), dom(-12.0, 5.0, 0.0),
       dom(0.0, 1e3, 0.0, INF), dom(-1.5, 1.5, 0.0))
def test_speed_control_finite_incl_no_leader(yb, vb, ya, va, aa, gap, beta):
    a = _gap(yb, vb, ya, va, aa, np.where(np.isinf(ya), 10.0, gap))  # one infinite term at a time
    finite(a, _sat(a, beta), _sat2(a, beta), ctl.speed_target(np.ones(N, np.int32), vb, CTRL, v_front=INF))
    lo = np.asarray(_sat2(np.full(N, -1e3, np.float32), beta))
    np.testing.assert_allclose(lo, -float(tire.peak_mu(TYRE)) * VEH.gravity, rtol=1e-6)


# ------------------------------------------------------------------------------------------------- IDM

drivers = st.sampled_from(list(idm.PRESETS)).map(idm.driver_params)
_idm = jax.jit(jax.vmap(idm.idm_accel, in_axes=(0, 0, 0, None)))
_mobil = jax.jit(jax.vmap(lambda v, a, b, c, d, p: idm.mobil_decision(v, a, b, c, d, p),
                          in_axes=(0, 0, 0, 0, 0, None)))
_event = jax.jit(jax.vmap(idm.event_command, in_axes=(0, None, 0, None, 0, 0)))


@SETTINGS
@given(dom(0.0, 60.0, 0.0), dom(0.0, 60.0, 0.0), dom(0.0, 1e4, 0.0, 1e-9, INF), drivers)
def test_idm_finite_and_bounded_incl_zero_gap_and_no_leader(v, vl, gap, p):
    a = np.asarray(_idm(v, vl, gap, p))
    finite(a)
    assert np.all(a >= idm.A_FLOOR) and np.all(a <= float(p.a) + 1e-6)


@SETTINGS
@given(dom(0.0, 60.0, 0.0), dom(0.0, 1e3, 0.0, INF), dom(0.0, 1e3, 0.0, INF), dom(0.0, 1e3, 0.0, INF),
       dom(0.0, 1e3, 0.0, INF), dom(0.0, 60.0, 0.0), drivers)
def test_mobil_finite_incl_absent_neighbours(v, g1, g2, g3, g4, vn, p):
    m = _mobil(v, (g1, vn), (g2, vn), (g3, vn), (g4, vn), p)
    finite(m.incentive)


@SETTINGS
@given(dom(0.0, 100.0, 0.0), st.sampled_from(idm.EVENT_KINDS), dom(0.0, 60.0, 0.0), dom(-30.0, 5.0, 0.0),
       st.floats(0.05, 2.0), st.floats(0.1, 50.0))
def test_event_commands_finite_and_within_friction(t, kind, v, a_nom, mu, decel):
    ev = idm.event_params(kind, t0=5.0, duration=20.0, decel=decel, target_lane=1, target_speed=3.0)
    a, lane, on = _event(t, ev, v, 0, a_nom, np.full(N, mu, np.float32))
    a, on = np.asarray(a), np.asarray(on)
    finite(a, lane)
    assert np.all(a[on & (kind != "cut_in")] >= -mu * 9.81 * (1 + 1e-6))
