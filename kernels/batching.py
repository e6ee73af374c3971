"""Loop carries under vmap. A scan carry leaf born a constant (zeros of a fresh accumulator) is unbatched, and
vmap's scan rule promotes such leaves to batched one fixpoint pass at a time, each pass re-batching the whole
(nested) loop body. Carries made functions of a batched input start batched: one pass. Same values, derivatives
and bits; only the trace is shorter."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def like(tree, *refs):
    """``tree`` with every leaf a function of the arrays ``refs`` (batched wherever one of them is): the same
    values."""
    c = True
    for r in refs:
        if jnp.issubdtype(r.dtype, jax.dtypes.prng_key):
            r = jax.random.key_data(r)
        x = jnp.ravel(r)[0]
        c = c & (x == x)  # False for NaN: both branches are the leaf anyway
    return jax.tree.map(lambda a: jnp.where(c, a, a), tree)
