"""Tyre kernels against independent numpy transcriptions, dense-grid brute force and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import tire

from jaxdrive.params import TyreParams, VehicleParams

VEH = VehicleParams()
TYRE = TyreParams()


def np_magic(s, B, C, D, E=0.0, Sh=0.0, Sv=0.0):
    """Eq. (7) written out in numpy: D sin(C atan(B x - E (B x - atan(B x)))) + Sv, x = s - Sh."""
    x = np.asarray(s, dtype=np.float64) - Sh
    return D * np.sin(C * np.arctan(B * x - E * (B * x - np.arctan(B * x)))) + Sv


def np_peak(ty):
    """Argmax of eq. (7) on a dense grid over the first lobe (C atan(.) <= pi; C > 3 has a second peak)."""
    s = np.linspace(ty.Sh, ty.Sh + 2.0, 400001)
    mu = np_magic(s, ty.B, ty.C, ty.D, ty.E, ty.Sh, ty.Sv)
    x = ty.B * (s - ty.Sh)
    lobe = ty.C * np.arctan(x - ty.E * (x - np.arctan(x))) <= np.pi
    return s[np.argmax(np.where(lobe, mu, -np.inf))], s[1] - s[0]


TYRES = [
    TyreParams(),
    TyreParams(B=10.0, C=1.9, D=1.0, E=0.97),
    TyreParams(B=8.0, C=1.6, D=1.1, E=-0.5, Sh=0.01, Sv=0.02),
    TyreParams(B=5.0, C=2.5, D=0.9, E=0.5),
]


@pytest.mark.parametrize("ty", TYRES)
def test_magic_formula_matches_numpy(ty):
    s = np.linspace(0.0, 1.5, 3001)
    with jax.enable_x64(True):
        got = np.asarray(tire.magic_formula(jnp.asarray(s), ty))
    np.testing.assert_allclose(got, np_magic(s, ty.B, ty.C, ty.D, ty.E, ty.Sh, ty.Sv), rtol=0, atol=1e-12)
    got32 = np.asarray(tire.magic_formula(jnp.asarray(s, jnp.float32), ty))
    np.testing.assert_allclose(got32, np_magic(s, ty.B, ty.C, ty.D, ty.E, ty.Sh, ty.Sv), rtol=0, atol=1e-5)


def test_magic_formula_table2_turns_negative_past_01686():
    # docs/model.md §3: with C = 5.4 the literal formula is negative for s > 0.1686 (C atan(B s) > pi)
    s_zero = np.tan(np.pi / 5.4) / 3.9
    assert abs(s_zero - 0.1686) < 5e-4
    mu = np.asarray(tire.magic_formula(jnp.array([s_zero - 0.01, s_zero + 0.01]), TYRE))
    assert mu[0] > 0 > mu[1]


def test_magic_formula_rejects_unknown_mode():
    with pytest.raises(ValueError, match="beyond_peak"):
        tire.magic_formula(0.1, TYRE, beyond_peak="clip")


@pytest.mark.parametrize("ty", TYRES)
def test_peak_slip_is_argmax_on_dense_grid(ty):
    s_grid, step = np_peak(ty)
    with jax.enable_x64(True):
        s_star = float(tire.peak_slip(ty))
    assert abs(s_star - s_grid) <= 2 * step
    assert abs(np_magic(s_star, ty.B, ty.C, ty.D, ty.E, ty.Sh, ty.Sv) - (ty.D + ty.Sv)) < 1e-10


def test_peak_slip_closed_form_table2():
    s_star = float(tire.peak_slip(TYRE))
    assert s_star == pytest.approx(np.tan(np.pi / (2 * 5.4)) / 3.9, rel=1e-6)


@pytest.mark.parametrize("ty", [TyreParams(), TyreParams(B=10.0, C=1.9, D=1.0, E=0.97)])
def test_saturate_holds_peak_beyond_s_star(ty):
    s_star, step = np_peak(ty)
    s = np.linspace(0.0, 3.0, 2001)
    s = s[np.abs(s - s_star) > 2 * step]  # grid points away from the (grid-resolved) peak
    with jax.enable_x64(True):
        sat = np.asarray(tire.magic_formula(jnp.asarray(s), ty, beyond_peak="saturate"))
    lit = np_magic(s, ty.B, ty.C, ty.D, ty.E)
    below = s <= s_star
    np.testing.assert_allclose(sat[below], lit[below], atol=1e-12)
    np.testing.assert_allclose(sat[~below], ty.D, atol=1e-9)
    assert np.all(sat <= ty.D + 1e-12)


@pytest.mark.parametrize("ty", TYRES[:2])
def test_cornering_stiffness_is_slope_at_zero(ty):
    h = 1e-6
    slope = (np_magic(h, ty.B, ty.C, ty.D, ty.E) - np_magic(-h, ty.B, ty.C, ty.D, ty.E)) / (2 * h)
    cf, cr = tire.cornering_stiffness(VEH, ty)
    m_g = 850.0 * 9.81
    np.testing.assert_allclose(float(cf), slope * m_g * 0.9 / 2.4, rtol=1e-6)
    np.testing.assert_allclose(float(cr), slope * m_g * 1.5 / 2.4, rtol=1e-6)


def test_slips_eq6_and_regularised_denominator():
    s_x, s_y, s = tire.slips(10.0, 0.5, 9.0)
    assert float(s_x) == pytest.approx(1.0 / 9.0, rel=1e-6)
    assert float(s_y) == pytest.approx(0.5 / 9.0, rel=1e-6)
    assert float(s) == pytest.approx(np.hypot(1 / 9, 0.5 / 9), rel=1e-5)
    # standstill: denominator floored at 0.1 m/s, everything finite
    s_x, s_y, s = tire.slips(0.0, 0.0, 0.0)
    assert np.isfinite([float(s_x), float(s_y), float(s)]).all()
    s_x, _, _ = tire.slips(0.05, 0.0, 0.0)
    assert float(s_x) == pytest.approx(0.5, rel=1e-6)


def test_friction_forces_eq8_direction_and_magnitude():
    sx, sy, fz = -0.03, 0.04, 4000.0
    with jax.enable_x64(True):
        fx, fy = (float(v) for v in tire.friction_forces(sx, sy, fz, TYRE))
    s = 0.05
    mu = np_magic(s, 3.9, 5.4, 0.7)
    assert fx == pytest.approx(-sx / s * mu * fz, rel=1e-8)
    assert fy == pytest.approx(-sy / s * mu * fz, rel=1e-8)
    assert fx > 0 > fy  # driving wheel (s_x < 0) pushes forward; force opposes lateral slip


def test_friction_forces_finite_at_zero_slip_with_finite_gradients():
    def f(sx, sy):
        fx, fy = tire.friction_forces(sx, sy, 5000.0, TYRE)
        return fx + 2.0 * fy

    assert float(f(0.0, 0.0)) == 0.0
    g = jax.jit(jax.grad(f, argnums=(0, 1)))(0.0, 0.0)  # one program, not per-operation dispatch
    assert np.all(np.isfinite(g))
    # gradient at zero slip is the linear stiffness -B C D f_z
    np.testing.assert_allclose(np.array(g), -3.9 * 5.4 * 0.7 * 5000.0 * np.array([1.0, 2.0]), rtol=1e-4)


def test_load_transfer_eq27_28():
    mu = np.array([-0.6, -0.2, 0.0, 0.3, 0.7])
    fz = np.asarray(tire.rear_normal_load(jnp.asarray(mu), VEH))
    fx = np.asarray(tire.rear_force_from_mu(jnp.asarray(mu), VEH))
    # eq. (27): f_Rz = (m g l_f + h f_Rx) / L with f_Rx = mu f_Rz  (solve the 1-unknown linear equation)
    m_g = 850.0 * 9.81
    np.testing.assert_allclose(fz * 2.4, m_g * 1.5 + 0.5 * mu * fz, rtol=1e-5)
    np.testing.assert_allclose(fx, mu * fz, rtol=1e-6)
    nz = mu != 0
    np.testing.assert_allclose(fx[nz], m_g * 1.5 / (2.4 / mu[nz] - 0.5), rtol=1e-5)  # eq. (28)


def _brute_bounds(beta, veh=VEH, ty=TYRE, n=400001):
    """Extremes of mu_Rx = -mu(s) s_x / s along s_y = (1+s_x) tan beta inside |s| <= s*, as forces via (28)."""
    s_star = np.tan(np.pi / (2 * ty.C)) / ty.B
    sx = np.linspace(-1.5 * s_star, 1.5 * s_star, n)
    sy = (1.0 + sx) * np.tan(beta)
    s = np.hypot(sx, sy)
    inside = (s <= s_star) & (s > 0)
    mu_rx = -np_magic(s[inside], ty.B, ty.C, ty.D) * sx[inside] / s[inside]
    m_g_lf = veh.mass * veh.gravity * veh.lf
    force = lambda m: m_g_lf / (veh.wheelbase / m - veh.cg_height)  # eq. (28)
    return force(mu_rx.max()), force(mu_rx.min())


@pytest.mark.parametrize("beta", [-0.07, -0.04, -0.01, 0.003, 0.02, 0.05, 0.075])
def test_rear_force_bounds_eq30_vs_brute_force(beta):
    up_bf, lo_bf = _brute_bounds(beta)
    with jax.enable_x64(True):
        up, lo = (float(v) for v in tire.rear_force_bounds(beta, VEH, TYRE))
    # grid step 3 s*/4e5 on s_x: relative error of the extremum well under 1e-4
    assert up == pytest.approx(up_bf, rel=1e-4)
    assert lo == pytest.approx(lo_bf, rel=1e-4, abs=1e-6)
    assert up > 0 > lo


def test_rear_force_bounds_other_vehicle_and_tyre():
    veh = VehicleParams(mass=1500.0, lf=1.2, lr=1.4, wheelbase=2.6, cg_height=0.6)
    ty = TyreParams(B=6.0, C=2.2, D=1.0)
    for beta in (-0.1, 0.0, 0.08):
        up_bf, lo_bf = _brute_bounds(beta, veh, ty)
        with jax.enable_x64(True):
            up, lo = (float(v) for v in tire.rear_force_bounds(beta, veh, ty))
        assert up == pytest.approx(up_bf, rel=1e-4)
        assert lo == pytest.approx(lo_bf, rel=1e-4)


def test_rear_force_bounds_straight_closed_form_and_signs_beyond_validity():
    # beta = 0: slip line is s_y = 0, extremes at s_x = -/+ s*, mu_Rx = +/- D
    up, lo = (float(v) for v in tire.rear_force_bounds(0.0, VEH, TYRE))
    m_g_lf = 850 * 9.81 * 1.5
    assert up == pytest.approx(m_g_lf / (2.4 / 0.7 - 0.5), rel=1e-5)
    assert lo == pytest.approx(m_g_lf / (2.4 / -0.7 - 0.5), rel=1e-5)
    # |tan beta| > s*: documented clip keeps f_upper >= 0 >= f_lower, finite, and continuous at the edge
    betas = jnp.array([0.2, 0.5, -1.0])
    up, lo = jax.vmap(tire.rear_force_bounds, (0, None, None))(betas, VEH, TYRE)
    assert np.all(np.isfinite(up)) and np.all(np.isfinite(lo))
    assert np.all(np.asarray(up) > 0) and np.all(np.asarray(lo) == 0)


def test_atan_float32_and_float64_accuracy_and_batch_independence():
    x = np.concatenate([np.linspace(-60.0, 60.0, 200001), np.logspace(-9, 9, 2001), -np.logspace(-9, 9, 2001)])
    ref = np.arctan(x)
    got32 = np.asarray(tire.atan(jnp.asarray(x, jnp.float32)), np.float64)
    ref32 = np.arctan(x.astype(np.float32).astype(np.float64))
    assert np.max(np.abs(got32 - ref32) / np.maximum(np.abs(ref32), 1e-30)) < 3e-7
    with jax.enable_x64(True):
        got64 = np.asarray(tire.atan(jnp.asarray(x)))
    assert np.max(np.abs(got64 - ref) / np.maximum(np.abs(ref), 1e-300)) < 1e-15
    f = jax.jit(jax.vmap(tire.atan))
    xs = jnp.asarray(x[:640], jnp.float32)
    np.testing.assert_array_equal(np.asarray(f(xs[:7])), np.asarray(f(xs))[:7])


@pytest.mark.parametrize("beta", [-0.07, -0.02, 0.0, 0.01, 0.06])
def test_rear_force_bounds_tan_entry_vs_brute_force(beta):
    up_bf, lo_bf = _brute_bounds(beta) if beta != 0.0 else (None, None)
    with jax.enable_x64(True):
        up, lo = (float(v) for v in tire.rear_force_bounds_tan(np.tan(beta), VEH, TYRE))
        up_s, lo_s = (float(v) for v in tire.rear_force_bounds_tan(np.tan(beta), VEH, TYRE,
                                                                     s_star=np.tan(np.pi / 10.8) / 3.9))
    if beta == 0.0:  # closed form: mu_Rx = +/- D at s_x = -/+ s*
        m_g_lf = 850 * 9.81 * 1.5
        up_bf, lo_bf = m_g_lf / (2.4 / 0.7 - 0.5), m_g_lf / (2.4 / -0.7 - 0.5)
    assert up == pytest.approx(up_bf, rel=1e-4) and up_s == pytest.approx(up_bf, rel=1e-4)
    assert lo == pytest.approx(lo_bf, rel=1e-4, abs=1e-6) and lo_s == pytest.approx(lo_bf, rel=1e-4, abs=1e-6)


def test_static_zero_E_path_equals_traced_E_zero():
    s = jnp.linspace(0.0, 0.6, 301, dtype=jnp.float32)
    ty0 = TyreParams(B=6.0, C=1.8, D=0.9, E=0.0)
    traced = jax.jit(lambda e: tire.magic_formula(s, ty0.replace(E=e)))(jnp.float32(0.0))
    static = jax.jit(lambda s: tire.magic_formula(s, ty0))(s)  # E = 0.0 a Python float: the static path
    np.testing.assert_allclose(np.asarray(static), np_magic(np.asarray(s), 6.0, 1.8, 0.9),
                               rtol=0, atol=2e-6)
    np.testing.assert_allclose(np.asarray(traced), np_magic(np.asarray(s), 6.0, 1.8, 0.9), rtol=0, atol=2e-6)
    s_star = float(jax.jit(lambda e: tire.peak_slip(ty0.replace(E=e)))(jnp.float32(0.0)))
    assert s_star == pytest.approx(np.tan(np.pi / 3.6) / 6.0, rel=1e-6)
    assert float(tire.peak_slip(ty0)) == pytest.approx(np.tan(np.pi / 3.6) / 6.0, rel=1e-6)


@pytest.mark.parametrize("ty", TYRES)
def test_clip_rear_force_is_clip_to_eq30_bounds(ty):
    """One-division clip equals clip(f, f_lower, f_upper) of eq. (30), over both signs, the bounds and beyond."""
    tb = np.tile(np.linspace(-0.4, 0.4, 161), 41)
    up, lo = (np.asarray(v, np.float64) for v in jax.jit(jax.vmap(lambda t: tire.rear_force_bounds_tan(t, VEH, ty)))(
        tb))
    f = np.repeat(np.linspace(-1.5, 1.5, 41), 161) * np.where(np.repeat(np.linspace(-1.5, 1.5, 41), 161) > 0,
                                                               up, -lo)
    got = np.asarray(jax.jit(jax.vmap(lambda c, t: tire.clip_rear_force(c, t, VEH, ty)))(f, tb), np.float64)
    ref = np.clip(np.asarray(f, np.float32), lo, up)
    scale = np.max(np.maximum(up, -lo))  # float32 rounding where q - t2 cancels (lower bound -> 0)
    np.testing.assert_allclose(got, ref, rtol=2e-6, atol=1e-6 * scale)
    assert np.all((got > 0) == (ref > 0)) and np.all(np.abs(got) <= np.maximum(up, -lo) * (1 + 2e-6))


def test_cornering_stiffness_of_table_ii_is_the_stated_46_1_and_76_8_kn_per_rad():
    # docs/model.md §3: "46.1 kN/rad and 76.8 kN/rad for Table II" (three significant digits)
    cf, cr = tire.cornering_stiffness(VehicleParams(), TyreParams())
    assert abs(float(cf) / 1e3 - 46.1) <= 0.05 and abs(float(cr) / 1e3 - 76.8) <= 0.05


def test_peak_slip_at_e_one_closed_form_and_no_finite_peak():
    """E = 1: eq. (7)'s phase is atan(B s), so the peak is at B s* = tan(tan(pi/2C)) (C = 2, 3); with
    tan(pi/2C) >= pi/2 (C = 1.5) mu rises to its supremum D sin(C atan(pi/2)) and s* is the finite cap, where mu
    is within 1e-4 of it."""
    import jax.numpy as jnp
    from jaxdrive.kernels import tire as tk

    from jaxdrive.params import TyreParams
    for C in (2.0, 3.0):
        ty = TyreParams(B=7.0, C=C, D=0.9, E=1.0, mu_scale=1.0)
        ty = type(ty)(**{k: jnp.float32(getattr(ty, k)) for k in ("B", "C", "D", "E", "mu_scale")})
        assert abs(float(tk.peak_slip(ty)) - np.tan(np.tan(np.pi / (2 * C))) / 7.0) < 1e-5
    ty = TyreParams(B=1.0, C=1.5, D=1.0, E=1.0, mu_scale=1.0)
    ty = type(ty)(**{k: jnp.float32(getattr(ty, k)) for k in ("B", "C", "D", "E", "mu_scale")})
    s = float(tk.peak_slip(ty))
    assert np.isfinite(s) and s == tk.PEAK_U_CAP
    assert abs(float(tk.magic_formula(jnp.float32(s), ty)) - np.sin(1.5 * np.arctan(np.pi / 2))) < 1e-4
