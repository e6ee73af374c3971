"""Float32 min / max, argmin and argmax as int32 reductions: XLA:CPU hands a float reduction to a library kernel
(YNNPACK) that needs its input written out to memory first, while an integer reduction is fused with the
elementwise code that produces its input. On the simulator's (scene, slot, lane, slot) neighbour searches that
write-out was most of the lane-change pass's time (docs/performance.md)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_LOW31 = 0x7FFFFFFF
_INT_MIN, _INT_MAX = -(2**31), 2**31 - 1


def order_key(x, nan_key=_INT_MAX):
    """float32 -> int32 keys in the floats' order (-0.0 just below +0.0); every NaN gets ``nan_key``. from_key
    inverts it (a NaN key to a NaN)."""
    x = jnp.asarray(x, jnp.float32)
    b = jax.lax.bitcast_convert_type(x, jnp.int32)
    return jnp.where(jnp.isnan(x), jnp.int32(nan_key), jnp.where(b < 0, b ^ jnp.int32(_LOW31), b))


def from_key(k):
    """The float32 of an order_key."""
    return jax.lax.bitcast_convert_type(jnp.where(k < 0, k ^ jnp.int32(_LOW31), k), jnp.float32)


def fmin(x, axis=None):
    """NumPy's min of float32 x as an int32 reduction: of -0.0 and +0.0 the -0.0, NaN if any is NaN, subnormals
    kept (XLA:CPU's own float reduction may flush them to zero)."""
    return from_key(jnp.min(order_key(x, _INT_MIN), axis=axis))


def fmax(x, axis=None):
    """NumPy's max of float32 x as an int32 reduction (fmin's rules; of -0.0 and +0.0 the +0.0)."""
    return from_key(jnp.max(order_key(x, _INT_MAX), axis=axis))


def first_index(mask, axis=-1):
    """Index of the first True along ``axis`` (n - 1 when none): argmin / argmax's tie rule, as one int reduction
    (XLA:CPU's (value, index) reduction is several times slower)."""
    n = mask.shape[axis]
    idx = jnp.arange(n).reshape((n,) + (1,) * (mask.ndim - 1 - axis % mask.ndim))
    return jnp.minimum(jnp.min(jnp.where(mask, idx, n), axis=axis), n - 1).astype(jnp.int32)


def argmin(x, axis=-1):
    """(jnp.min, jnp.argmin) of NaN-free float32 x along ``axis`` (first index of the minimum; 0 when all are
    +inf), as int reductions."""
    m = fmin(x, axis=axis)
    return m, first_index(x == jnp.expand_dims(m, axis), axis)


def argmax(x, axis=-1):
    """(jnp.max, jnp.argmax) of NaN-free float32 x along ``axis`` (first index of the maximum; 0 when all are
    -inf), as int reductions."""
    m = fmax(x, axis=axis)
    return m, first_index(x == jnp.expand_dims(m, axis), axis)
