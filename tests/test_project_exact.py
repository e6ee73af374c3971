"""kernels.qlearning.project_exact against a pure-Python reading of docs/model.md §1: the state-index table
(left edge 0-31, internal 32-287, right edge 288-319), the internal states' Q from the middle internal lane,
an action optimal for an internal index only when optimal in every internal lane, internal states
unreachable on a 2-lane road."""

import itertools

import jax
import numpy as np
import pytest
from jaxdrive.kernels import qlearning as QL

NAMES = ("FL", "FC", "FR", "L", "R", "BL", "BC", "BR")  # bit 7 … bit 0 of the 8-cell pattern


def pattern(cells: dict) -> int:
    return sum(int(cells.get(n, 0)) << (7 - k) for k, n in enumerate(NAMES))


def by_table(s: int):
    """(family, 8-cell pattern) of state index s, read from the table of docs/model.md §1."""
    if s < 32:
        bits = dict(zip(("FC", "FR", "R", "BC", "BR"), (s >> 4 & 1, s >> 3 & 1, s >> 2 & 1, s >> 1 & 1, s & 1)))
        return "left", pattern(bits)
    if s < 288:
        t = s - 32
        return "internal", pattern({n: t >> (7 - k) & 1 for k, n in enumerate(NAMES)})
    t = s - 288
    bits = dict(zip(("FL", "FC", "L", "BL", "BC"), (t >> 4 & 1, t >> 3 & 1, t >> 2 & 1, t >> 1 & 1, t & 1)))
    return "right", pattern(bits)


def reference(q_lane, n_lanes, rtol):
    q_lane = np.asarray(q_lane, np.float64)
    tol = rtol * max(1.0, float(np.max(np.abs(q_lane))))
    internal = list(range(1, n_lanes - 1))
    q = np.zeros((3, 320, 5))
    opt = np.zeros((3, 320, 5), bool)
    reach = np.zeros(320, bool)
    for k, s in itertools.product(range(3), range(320)):
        fam, b = by_table(s)
        lanes = [0] if fam == "left" else [n_lanes - 1] if fam == "right" else internal
        reach[s] = bool(lanes)
        if not lanes:
            continue
        q[k, s] = q_lane[k, lanes[len(lanes) // 2], b]
        for a in range(5):
            opt[k, s, a] = all(q_lane[k, ln, b, a] >= q_lane[k, ln, b].max() - tol for ln in lanes)
    return q, opt, reach


@pytest.mark.parametrize("n_lanes", [2, 3, 5, 6])
def test_project_exact_equals_the_state_table_of_the_docs(n_lanes):
    rng = np.random.default_rng(n_lanes)
    q_lane = rng.normal(size=(3, n_lanes, 256, 5)).round(1)  # rounding plants ties within a lane
    same = rng.random((3, 256)) < 0.5  # and, in half the patterns, one Q row shared by every lane
    q_lane = np.where(same[:, None, :, None], q_lane[:, :1], q_lane)
    with jax.enable_x64(True):
        # compiled as mdp.solve compiles it (inside jit): one program, not one per operation
        project = jax.jit(QL.project_exact, static_argnums=(1,), static_argnames=("rtol",))
        q, opt, reach = (np.asarray(x) for x in project(q_lane, n_lanes, rtol=1e-9))
    rq, ropt, rreach = reference(q_lane, n_lanes, 1e-9)
    np.testing.assert_array_equal(reach, rreach)
    np.testing.assert_array_equal(q[:, reach], rq[:, reach])
    np.testing.assert_array_equal(opt[:, reach], ropt[:, reach])
    if n_lanes >= 4:  # the data exercise the rule: for some internal patterns one lane's optimal set is larger
        one = q_lane[:, 1]
        one_lane = one >= one.max(-1, keepdims=True) - 1e-9 * max(1.0, np.abs(q_lane).max())
        assert (one_lane[:, np.arange(256)] != ropt[:, 32:288]).any()
