"""Float32 min / max as int32 reductions, exact: XLA:CPU hands a float reduction to a library kernel (YNNPACK)
that needs its input written out to memory first, while an integer reduction is fused with the elementwise code
that produces its input. On the simulator's (scene, slot, lane, slot) neighbour searches that write-out was most
of the lane-change pass's time (docs/performance.md)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_LOW31 = 0x7FFFFFFF


def order_key(x):
    """float32 -> int32 keys in the floats' order (-0.0 just below +0.0, NaN above +inf); from_key inverts it."""
    b = jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.int32)
    return jnp.where(b < 0, b ^ jnp.int32(_LOW31), b)


def from_key(k):
    """The float32 of an order_key."""
    return jax.lax.bitcast_convert_type(jnp.where(k < 0, k ^ jnp.int32(_LOW31), k), jnp.float32)


def fmin(x, axis=None):
    """jnp.min of NaN-free float32 x, the same value (of -0.0 and +0.0: -0.0), as an int32 reduction."""
    return from_key(jnp.min(order_key(x), axis=axis))


def fmax(x, axis=None):
    """jnp.max of NaN-free float32 x, the same value (of -0.0 and +0.0: +0.0), as an int32 reduction."""
    return from_key(jnp.max(order_key(x), axis=axis))
