"""kernels.batching.like: the same values, bits and derivatives as its input, for any reference values."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxdrive.kernels import batching


def test_like_keeps_every_value_bit_for_bit_and_the_derivative():
    x = jnp.array([-0.0, 0.0, np.nan, np.inf, -np.inf, 1e-45, -3.5], jnp.float32)
    tree = (x, jnp.arange(3, dtype=jnp.int32), jnp.array([True, False]))
    for ref in (jnp.float32(np.nan), jnp.array([2.0, 1.0]), jnp.uint32(7), jax.random.key(0)):
        out = batching.like(tree, ref)
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(out)):
            assert a.dtype == b.dtype and np.asarray(a).tobytes() == np.asarray(b).tobytes()
    ref = jnp.array([np.nan, 1.0])
    g = jax.grad(lambda v: jnp.sum(batching.like(v, ref) * jnp.arange(3.0)))(jnp.ones(3))
    np.testing.assert_array_equal(g, [0.0, 1.0, 2.0])
    # under vmap (the batched reference) each row is its own input
    rows = jax.vmap(lambda r: batching.like(jnp.zeros(2), r))(jnp.array([[1.0], [np.nan]]))
    assert rows.shape == (2, 2) and np.all(rows == 0.0) and not np.any(np.signbit(rows))
