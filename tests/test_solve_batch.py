"""``mdp.solve_batch`` with repeated rows: every row equals its own one-row solve bit for bit (rows with the same
bytes are solved once and the distinct rows padded; a row's solve must not depend on its batch mates)."""

import numpy as np
from jaxdrive.kernels import traffic as T

from jaxdrive import mdp


def test_repeated_rows_equal_their_own_solves():
    rng = np.random.default_rng(3)
    w = np.asarray([T.W_OVERTAKING, T.W_TAILGATING, *rng.normal(0.0, 0.3, (3, T.N_FEATURES))])
    w[3, 0] = 0.0
    w[4] = w[3]
    w[4, 0] = -0.0  # equal as numbers, different bytes: solved as its own row
    g = np.asarray([0.5, 0.9, 0.3, 0.7, 0.7])
    rows = [0, 1, 0, 0, 2, 3, 4, 1, 3]  # 5 distinct rows of 9: padded to 8
    q, opt, reach = mdp.solve_batch(w[rows], g[rows], 3)
    assert q.shape == (len(rows), 3, T.N_STATES, T.N_ACTIONS) and opt.shape == q.shape
    for i, r in enumerate(rows):
        q1, opt1, reach1 = mdp.solve_batch(w[r:r + 1], g[r:r + 1], 3)
        assert q[i].tobytes() == q1[0].tobytes()
        np.testing.assert_array_equal(opt[i], opt1[0])
        np.testing.assert_array_equal(reach, reach1)
    assert not np.array_equal(q[0], q[1])  # each row solved for its own weights and γ


def test_two_to_eight_distinct_rows_share_one_solver_program():
    """Chunks of 16 learners with 2, 5 and 8 distinct (weights, γ) rows: the distinct rows are padded to 8, so
    one compiled solver serves all three, and each row is still its own solve."""
    rng = np.random.default_rng(5)
    w = np.asarray([T.W_OVERTAKING, T.W_TAILGATING, *rng.normal(0.0, 0.3, (6, T.N_FEATURES))])
    g = rng.uniform(0.3, 0.9, 8)
    q2, _, _ = mdp.solve_batch(w[np.arange(16) % 2], g[np.arange(16) % 2], 3)
    compiled = mdp._solve_batched(3)._cache_size()
    for k in (5, 8):
        q, _, _ = mdp.solve_batch(w[np.arange(16) % k], g[np.arange(16) % k], 3)
        assert q[:2].tobytes() == q2[:2].tobytes()  # rows 0 and 1 equal their solves beside other mates
    assert mdp._solve_batched(3)._cache_size() == compiled
