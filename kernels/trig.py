"""sin / cos / sincos in plain arithmetic (Cephes sinf / sin): vectorisable on every backend.

XLA:CPU lowers ``jnp.sin``/``jnp.cos`` to scalar libm calls whose cost jumps past |x| = pi/4 (about 14 ns an
element against 1 ns here, measured at 2^20 elements); the tyre's magic formula evaluates sin(C atan(B s)) with
C atan(.) up to C pi/2 ~ 8.5 rad, so that path dominated the rolling-mode vehicle step. Here: Cody-Waite
reduction by pi/4 in three parts, then the Cephes polynomials on [-pi/4, pi/4]; + - * floor and where only,
so the rounding is also the same for any batch size.

Domain: float32 |x| <= 8192 (error <= 1e-7 absolute), float64 |x| <= 1.07e9 (~1 ulp); beyond those bounds the
argument has lost its fractional bits and (like Cephes) 0 is returned for both sin and cos - finite, never NaN
for finite input (inf and NaN give NaN). Derivatives: d sin = cos dx, d cos = -sin dx (exact rules, not the
polynomial's).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

_FOPI = 1.27323954473516268615  # 4 / pi
# float32 (sinf.c): pi/4 = DP1 + DP2 + DP3
_DP_F = (0.78515625, 2.4187564849853515625e-4, 3.77489497744594108e-8)
_SIN_F = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS_F = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
_LOSS_F = 8192.0
# float64 (sin.c)
_DP_D = (7.85398125648498535156e-1, 3.77489470793079817668e-8, 2.69515142907905952645e-15)
_SIN_D = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
          -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS_D = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
          2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)
_LOSS_D = 1.073741824e9


def _poly(z, coefs):
    p = coefs[0]
    for c in coefs[1:]:
        p = p * z + c
    return p


@jax.custom_jvp
def _sincos(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    f32 = x.dtype != jnp.float64
    dp, sc, cc, loss = (_DP_F, _SIN_F, _COS_F, _LOSS_F) if f32 else (_DP_D, _SIN_D, _COS_D, _LOSS_D)
    a = jnp.abs(x)
    big = ~(a <= loss)  # also NaN: kept NaN below
    a = jnp.where(big, 0.0, a)
    y = jnp.floor(a * _FOPI)  # octant, exact as a float for a <= loss
    y = y + (y - 2.0 * jnp.floor(0.5 * y))  # odd octants round up: j even, z in [-pi/4, pi/4]
    j = y - 8.0 * jnp.floor(0.125 * y)  # 0, 2, 4 or 6
    z = ((a - y * dp[0]) - y * dp[1]) - y * dp[2]
    zz = z * z
    ps = z + z * zz * _poly(zz, sc)
    pc = 1.0 - 0.5 * zz + zz * zz * _poly(zz, cc)
    swap = (j == 2.0) | (j == 6.0)
    s = jnp.where(swap, pc, ps)
    c = jnp.where(swap, ps, pc)
    s_neg = (j >= 4.0) != (x < 0)
    c_neg = (j == 2.0) | (j == 4.0)
    s = jnp.where(s_neg, -s, s)
    c = jnp.where(c_neg, -c, c)
    out = jnp.where(jnp.isfinite(x), 0.0, jnp.nan)  # |x| past the bound: 0; inf, NaN: NaN (as libm)
    s = jnp.where(big, out, s)
    c = jnp.where(big, out, c)
    return c.astype(x.dtype), s.astype(x.dtype)


@_sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    c, s = _sincos(x)
    return (c, s), (-s * dx, c * dx)


@functools.partial(jax.jit, inline=True)  # traced once per argument type (see kernels.tire.atan)
def sincos(x):
    """(cos x, sin x) with one shared range reduction."""
    return _sincos(x)


def sin(x):
    """sin x (module docstring: domain, accuracy)."""
    return sincos(x)[1]


def cos(x):
    """cos x (module docstring: domain, accuracy)."""
    return sincos(x)[0]


# sin / cos of a moderate float32 argument (|x| <= 16): x = k pi + r with k = round(x / pi), |r| <= pi / 2, then
# Taylor polynomials to r^13 / r^14 (truncation < 7e-10 at r = pi / 2). Fewer operations than the octant
# reduction above; for the magic formula, whose argument C atan(.) is bounded by C pi / 2 <= 5 pi.
NEAR_MAX = 16.0
_PI_A, _PI_B = 3.140625, 9.67653589793116e-4  # pi = _PI_A + _PI_B; k _PI_A exact in float32 for |k| < 2^15
_SIN_T = (1.0 / 6227020800.0, -1.0 / 39916800.0, 1.0 / 362880.0, -1.0 / 5040.0, 1.0 / 120.0, -1.0 / 6.0)
_COS_T = (-1.0 / 87178291200.0, 1.0 / 479001600.0, -1.0 / 3628800.0, 1.0 / 40320.0, -1.0 / 720.0, 1.0 / 24.0,
          -0.5)


def _sincos_near(x):
    """(cos x, sin x): the k pi reduction in float32, sincos for other dtypes."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return sincos(x)
    k = jnp.round(x * (1.0 / jnp.pi))
    r = (x - k * _PI_A) - k * _PI_B
    rr = r * r
    s = r + r * rr * _poly(rr, _SIN_T)
    c = 1.0 + rr * _poly(rr, _COS_T)
    odd = (k - 2.0 * jnp.floor(0.5 * k)) != 0.0  # sin, cos (x) = (-1)^k sin, cos (r)
    return jnp.where(odd, -c, c), jnp.where(odd, -s, s)


@jax.custom_jvp
def _sin_near_d(x):
    return _sincos_near(x)[1]


@_sin_near_d.defjvp
def _sin_near_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    c, s = _sincos_near(x)
    return s, c * dx


@functools.partial(jax.jit, inline=True)
def sin_near(x):
    """sin x for float32 |x| <= NEAR_MAX (absolute error <= 2e-7 there; finite, slowly less accurate beyond, NaN
    for inf / NaN); other dtypes use sin. Derivative cos x dx."""
    return _sin_near_d(x)
