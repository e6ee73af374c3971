"""Program-structure helpers. ``like``, loop carries under vmap: a scan carry leaf born a constant (zeros of a
fresh accumulator) is unbatched, and vmap's scan rule promotes such leaves to batched one fixpoint pass at a time,
each pass re-batching the whole (nested) loop body; carries made functions of a batched input start batched: one
pass (same values, derivatives and bits; only the trace is shorter). ``materialize``: a fusion boundary on
XLA:CPU. ``chunked_vmap``: vmap, or lax.map over chunks of a large batch."""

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


def materialize(tree, token=None):
    """``tree`` unchanged, computed once into buffers: a ``lax.cond`` on the traced scalar ``token`` (any value)
    is a fusion boundary on XLA:CPU (``optimization_barrier`` is removed before fusion there). Without it XLA
    fuses a producer into each of its consumers and computes it there: the ε-greedy action six times
    (kernels.qlearning; with it a step of one N = 16384 learner (16 × 1024) takes 0.66 (0.71) of the CPU time, same
    bits), a per-vehicle value once per vehicle pair (the simulator). Under vmap of ``token`` it is a select: the
    default token, ``optimization_barrier(jnp.int32(0))`` made here, is never batched."""
    if token is None:
        token = jax.lax.optimization_barrier(jnp.int32(0))

    def copy(t):
        return jax.tree.map(lambda x: x | False if x.dtype == jnp.bool_ else x + jnp.zeros((), x.dtype), t)

    return jax.lax.cond(jnp.asarray(token) >= 0, lambda t: t, copy, tree)


def chunked_vmap(fn, n_batched: int, chunk: int):
    """``fn`` mapped over a leading axis of its first ``n_batched`` arguments (the rest shared): vmap, or for a
    batch larger than ``chunk`` (> 0) lax.map over chunks of ``chunk`` (a cache-sized working set)."""

    def f(*args):
        batched, shared = args[:n_batched], args[n_batched:]
        if chunk <= 0 or jax.tree.leaves(batched[0])[0].shape[0] <= chunk:
            return jax.vmap(fn, in_axes=(0,) * n_batched + (None,) * len(shared))(*args)
        return jax.lax.map(lambda a: fn(*a, *shared), batched, batch_size=chunk)

    return f
