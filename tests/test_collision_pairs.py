"""sim.metrics.first_two_pairs against the score argmax it stands for (NumPy): HV pairs (slot 0) first, then
row-major order, on random upper-triangular onset tables."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive.sim import metrics


def _reference(on):
    n = on.shape[0]
    ar = np.arange(n)
    score = np.where(on, np.where((ar[:, None] == 0) | (ar[None, :] == 0), 2, 1), 0).reshape(-1)
    k = int(np.argmax(score))
    score2 = score.copy()
    score2[k] = 0
    k2 = int(np.argmax(score2))
    return (k // n, k % n), (k2 // n, k2 % n), int(score[k] > 0) + int(score2[k2] > 0)


def test_first_two_pairs_equal_the_score_argmax():
    rng = np.random.default_rng(2)
    n = 12
    tables = []
    for t in range(600):
        p = [0.0, 0.005, 0.02, 0.1, 0.5][t % 5]
        on = np.triu(rng.random((n, n)) < p, 1)
        if t % 7 == 0:
            on[0] = False  # no HV pair
        tables.append(on)
    got = jax.jit(jax.vmap(metrics.first_two_pairs))(jnp.asarray(np.stack(tables)))
    (i, j), (i2, j2), cnt = [[np.asarray(a) for a in g] if isinstance(g, tuple) else np.asarray(g) for g in got]
    for t, on in enumerate(tables):
        ref = _reference(on)
        assert ((i[t], j[t]), (i2[t], j2[t]), cnt[t]) == ref, (t, on.nonzero())
