"""Float32 min / max as int32 reductions: XLA:CPU hands a float reduction to a library kernel (YNNPACK) that
needs its input written out to memory first, while an integer reduction is fused with the elementwise code that
produces its input. On the simulator's (scene, slot, lane, slot) neighbour searches that write-out was most of
the lane-change pass's time (docs/performance.md)."""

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
