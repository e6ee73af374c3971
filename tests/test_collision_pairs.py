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


def test_rest_followers_equal_the_pairwise_follower_count():
    rng = np.random.default_rng(4)
    n = 10
    for t in range(300):
        on = np.triu(rng.random((n, n)) < [0.02, 0.1, 0.4][t % 3], 1)
        s = rng.choice(np.float32([0.0, 5.0, 10.0, 20.0]), n) if t % 2 else rng.uniform(0, 50, n).astype(np.float32)
        first, second, cnt = metrics.first_two_pairs(jnp.asarray(on))
        got = metrics.rest_followers(jnp.asarray(on), jnp.asarray(s), first, second, cnt)
        rest = on.copy()
        for (a, b) in _reference(on)[:2]:
            rest[a, b] = False
        ar = np.arange(n)
        fol = np.where(s[:, None] <= s[None, :], ar[:, None], ar[None, :])  # docs/model.md §14: the follower
        assert (int(got[0]), int(got[1])) == (int(np.sum(rest & (fol == 0))), int(np.sum(rest & (fol != 0))))
