"""Tyre kernels: slips (6), Pacejka magic formula (7), combined-slip friction (8), load transfer (27)-(28),
friction-limited rear force bounds (30). Pure JAX; any argument may be batched with vmap.

Road friction: the peak factor is scaled by TyreParams.mu_scale (Pacejka's lambda_mu), so the peak friction
coefficient is mu* = D mu_scale (peak_mu) in eq. (7), eq. (30) and the cornering stiffness; mu_scale = 1 is
the paper's tyre. Domain: slips finite (any sign), loads f_z >= 0, tyre fields as TyreParams validates.

Sign conventions (docs/model.md §3): s_x = (V_x - wR)/(wR) is negative when the wheel drives, and the friction
force f_k = -(s_k/s) mu f_z points against the slip, so a driving wheel pushes the car forward.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import trig

GRAVITY = 9.81  # [m/s^2]: friction forces mu f_z and the bound mu g
SLIP_EPS = 1e-6  # s = sqrt(sx^2 + sy^2 + eps^2): forces exactly 0 at zero slip, finite gradients
SPEED_EPS = 0.1  # eq. (6) denominator regularisation max(wR, 0.1 m/s) [m/s]

# Cephes atan (double precision rational approximation, 1 ulp in float64) in plain arithmetic. XLA:CPU's
# atan/atan2 round differently in its vectorised and scalar loops, so row i of a batch of 7 differed from
# row i of a batch of 64 by an ulp; + - * / and where are lane-independent, which makes results bit-identical
# for any batch size.
_T3P8 = 2.41421356237309504880  # tan(3 pi / 8)
_MOREBITS = 6.123233995736765886130e-17
_AP = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
       -1.228866684490136173410e2, -6.485021904942025371773e1)
_AQ = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
       4.853903996359136964868e2, 1.945506571482613964425e2)


# float32 inputs use Cephes atanf (one division, polynomial; max rel. error ~2e-7 over the reals) and float64
# inputs Cephes atan with its rational approximation; the range reduction is one division in both.
_T3P8F, _TP8F = 2.414213562373095, 0.4142135623730950  # tan(3 pi / 8), tan(pi / 8)
_APF = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)


@jax.custom_jvp
def _atan(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    a = jnp.abs(x)
    if x.dtype == jnp.float32:
        big = a > _T3P8F
        mid = (a > _TP8F) & ~big
        t = jnp.where(big, -1.0, jnp.where(mid, a - 1.0, a)) / jnp.where(big, a, jnp.where(mid, a + 1.0, 1.0))
        y0 = jnp.where(big, jnp.float32(jnp.pi / 2), jnp.where(mid, jnp.float32(jnp.pi / 4), 0.0))
        z = t * t
        r = y0 + ((((_APF[0] * z + _APF[1]) * z + _APF[2]) * z + _APF[3]) * z * t + t)
        return jnp.where(x < 0, -r, r)
    big = a > _T3P8
    mid = (a > 0.66) & ~big
    t = jnp.where(big, -1.0, jnp.where(mid, a - 1.0, a)) / jnp.where(big, a, jnp.where(mid, a + 1.0, 1.0))
    y0 = jnp.where(big, jnp.pi / 2, jnp.where(mid, jnp.pi / 4, 0.0))
    corr = jnp.where(big, _MOREBITS, jnp.where(mid, 0.5 * _MOREBITS, 0.0))
    z = t * t
    p = (((_AP[0] * z + _AP[1]) * z + _AP[2]) * z + _AP[3]) * z + _AP[4]
    q = ((((z + _AQ[0]) * z + _AQ[1]) * z + _AQ[2]) * z + _AQ[3]) * z + _AQ[4]
    r = y0 + (t * (z * p / q) + t + corr)
    return jnp.where(x < 0, -r, r)


@_atan.defjvp
def _atan_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _atan(x), dx / (1.0 + x * x)


# jit: traced once per argument type, not at every call site (a custom_jvp is re-traced at each one); inline: the
# jaxpr is spliced into the caller's, so gradients see the same graph as without the jit (a nested call costs
# the tuning gradient ~7%)
@functools.partial(jax.jit, inline=True)
def atan(x):
    """arctan(x) with batch-size-independent rounding (Cephes atan / atanf), derivative 1/(1+x^2)."""
    return _atan(x)


def slips(v_x, v_y, omega_r, speed_eps=SPEED_EPS):
    """Longitudinal, lateral and combined slip of eq. (6), denominator max(wR, speed_eps).

    Domain: finite speeds (standstill and a locked or reversed wheel included: the denominator is >= speed_eps)."""
    den = jnp.maximum(omega_r, speed_eps)
    s_x = (v_x - omega_r) / den
    s_y = v_y / den
    return s_x, s_y, combined_slip(s_x, s_y)


def combined_slip(s_x, s_y):
    """s = sqrt(s_x^2 + s_y^2), smoothed by SLIP_EPS so s > 0 and d s finite at zero slip."""
    return jnp.sqrt(s_x * s_x + s_y * s_y + SLIP_EPS**2)


def is_static_zero(v):
    """True when v is a concrete Python/NumPy zero (a compile-time constant), so a term in v can be dropped."""
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool) and v == 0


def peak_mu(tyre):
    """Peak friction coefficient mu* = D mu_scale (D itself when mu_scale is the static 1.0 default)."""
    scale = getattr(tyre, "mu_scale", 1.0)
    return tyre.D if isinstance(scale, int | float) and not isinstance(scale, bool) and scale == 1 \
        else tyre.D * scale


def _mf_core(x, tyre):
    bx = tyre.B * x
    d = peak_mu(tyre)
    if is_static_zero(tyre.E):  # E = 0 (Table II): eq. (7) is D sin(C atan(B x)), one atan
        return d * trig.sin_near(tyre.C * atan(bx))  # |C atan(.)| <= C pi / 2 <= 5 pi (C <= 10)
    return d * trig.sin_near(tyre.C * atan(bx - tyre.E * (bx - atan(bx))))


# B s* where eq. (7) has no finite peak (E = 1, tan(pi/2C) >= pi/2): float32 mu there is within 1e-4 of its
# supremum D sin(C atan(pi/2)); beyond ~1e4 the phase u - E (u - atan u) loses more to cancellation than it gains
PEAK_U_CAP = 3e3


def _peak_u(tyre, iters):
    t = jnp.tan(jnp.pi / (2.0 * tyre.C))
    if is_static_zero(tyre.E):
        return t
    # solve u - E (u - atan u) = t for u = B s (monotone for E <= 1); u = t when E = 0. At E = 1 it is atan u = t:
    # u = tan t, and no finite peak when t >= pi/2 (mu rises to its supremum): then PEAK_U_CAP (Newton's
    # derivative vanishes there and would overflow)
    at_one = jnp.asarray(tyre.E) >= 1.0
    E = jnp.where(at_one, 0.0, tyre.E)
    u = t * jnp.ones_like(jnp.asarray(tyre.E, dtype=jnp.result_type(float)))

    def newton(u):
        g = u - E * (u - atan(u)) - t
        dg = 1.0 - E * (1.0 - 1.0 / (1.0 + u * u))
        return u - g / dg

    for _ in range(iters):
        u = newton(u)
    below = 1.5707963  # the largest float32 below pi/2 (tan of it is positive)
    u_one = jnp.where(t <= below, jnp.minimum(jnp.tan(jnp.minimum(t, below)), PEAK_U_CAP), PEAK_U_CAP)
    return jnp.where(at_one, u_one, u)


def peak_slip(tyre, iters=12):
    """Slip s* at the peak of eq. (7): tan(pi/2C)/B + S_h when E = 0, Newton on the E-term otherwise.

    Cost note: this is per-parameter work; callers evaluating many forces with the same tyre compute it once
    and pass it on (``s_star=`` of magic_formula / friction_forces / rear_force_bounds_tan)."""
    u = _peak_u(tyre, iters)
    return u / tyre.B if is_static_zero(tyre.Sh) else u / tyre.B + tyre.Sh


def magic_formula(s, tyre, beyond_peak: str = "literal", s_star=None):
    """Friction coefficient mu(s) of eq. (7) [fix: atan(B S_E)]; "saturate" holds mu at its peak past s*.

    Domain: any finite s (|mu| <= mu* + |S_v|); "literal" follows eq. (7) past the peak, where with Table II's
    C = 5.4 it turns negative for s > 0.1686 (a locked wheel then pushes forward: use "saturate" there)."""
    if beyond_peak not in ("literal", "saturate"):
        raise ValueError(f"beyond_peak must be 'literal' or 'saturate', got {beyond_peak!r}")
    static_sh = is_static_zero(tyre.Sh)
    se = s if static_sh else s - tyre.Sh
    if beyond_peak == "saturate":
        s_star = peak_slip(tyre) if s_star is None else s_star
        se = jnp.minimum(se, s_star if static_sh else s_star - tyre.Sh)
    mu = _mf_core(se, tyre)
    return mu if is_static_zero(tyre.Sv) else mu + tyre.Sv


def friction_forces(s_x, s_y, f_z, tyre, beyond_peak: str = "literal", s_star=None):
    """Combined-slip friction forces (f_x, f_y) = -(s_k/s) mu(s) f_z of eq. (8).

    Domain: finite slips (0 included: forces exactly 0, finite gradients), f_z >= 0."""
    s = combined_slip(s_x, s_y)
    mu = magic_formula(s, tyre, beyond_peak, s_star)
    scale = -mu * f_z / s
    return scale * s_x, scale * s_y


def cornering_stiffness(vehicle, tyre):
    """Axle cornering stiffnesses C_f, C_r = B C D f_z (slope of eq. 7 at 0, static loads) [N/rad]."""
    bcd = tyre.B * tyre.C * peak_mu(tyre)
    return bcd * vehicle.fz_front, bcd * vehicle.fz_rear


def rear_normal_load(mu_rx, vehicle):
    """Rear load with longitudinal transfer, eq. (27) solved with f_Rx = mu_Rx f_Rz: m g l_f/(L - h mu_Rx).

    Domain: |mu_Rx| <= mu* with h mu* < L (VehicleParams keeps h <= 0.4 L, so L - h mu* >= 0.2 L for mu* <= 2)."""
    m_g = vehicle.mass * vehicle.gravity
    return m_g * vehicle.lf / (vehicle.wheelbase - vehicle.cg_height * mu_rx)


def rear_force_from_mu(mu_rx, vehicle):
    """Rear longitudinal force for a given mu_Rx, eq. (28): m g l_f / (L/mu_Rx - h)."""
    return mu_rx * rear_normal_load(mu_rx, vehicle)


def rear_force_bounds(beta, vehicle, tyre, s_star=None):
    """(f_upper, f_lower) of eq. (30): extreme rear forces with total slip |s| <= s* along s_y = (1+s_x) tan b.

    Valid for |tan beta| < s*; beyond it the slip line leaves the circle on the braking side, so tan beta is
    clipped to s* there (f_lower -> 0) and the bounds keep their signs (f_upper >= 0 >= f_lower). s_star:
    peak_slip(tyre) when the caller has it.
    """
    return rear_force_bounds_tan(jnp.tan(beta), vehicle, tyre, s_star)


def rear_force_bounds_tan(tan_beta, vehicle, tyre, s_star=None):
    """rear_force_bounds of eq. (30) taking tan(beta) = V_y/V_x directly (no atan/tan round trip), s* optional.

    Domain: any finite tan(beta) (clipped to s* beyond eq. (30)'s validity), validated vehicle and tyre."""
    A, base, h_mu, q, t2 = _eq30_terms(tan_beta, vehicle, tyre, s_star)
    up = A * (q + t2) / (base - h_mu * (q + t2))
    lo = -A * (q - t2) / (base + h_mu * (q - t2))
    return jnp.maximum(up, 0.0), jnp.minimum(lo, 0.0)


def _eq30_terms(tan_beta, vehicle, tyre, s_star):
    """Shared terms of eq. (30): (m g l_f mu*, L s* sec^2, h mu*, q, tan^2 beta clipped to s*^2)."""
    s_star = peak_slip(tyre) if s_star is None else s_star
    mu_star = peak_mu(tyre)
    t2 = jnp.minimum(tan_beta * tan_beta, s_star * s_star)
    sec2 = 1.0 + t2
    q = jnp.sqrt(jnp.maximum(sec2 * s_star * s_star - t2, 0.0))
    return (vehicle.mass * vehicle.gravity * vehicle.lf * mu_star, vehicle.wheelbase * s_star * sec2,
            vehicle.cg_height * mu_star, q, t2)


def clip_rear_force(f_cmd, tan_beta, vehicle, tyre, s_star=None):
    """clip(f_cmd, f_lower, f_upper) with the bounds of eq. (30) (rear_force_bounds_tan): the same value with
    one division, as only the bound on f_cmd's side is evaluated. Domain: as rear_force_bounds_tan."""
    A, base, h_mu, q, t2 = _eq30_terms(tan_beta, vehicle, tyre, s_star)
    up = f_cmd >= 0
    qt = jnp.where(up, q + t2, q - t2)
    bound = (jnp.where(up, A, -A) * qt) / (base + jnp.where(up, -h_mu, h_mu) * qt)
    return jnp.where(up, jnp.minimum(f_cmd, jnp.maximum(bound, 0.0)), jnp.maximum(f_cmd, jnp.minimum(bound, 0.0)))
