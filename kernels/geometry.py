"""Geometry of vehicles in a scene: oriented-box collision (separating-axis test) and leader search.

Pure JAX on the N slots of one scene (pairwise (N, N) tables); batch scenes with vmap.
"""

from __future__ import annotations

import jax.numpy as jnp

from .batching import materialize
from .reductions import argmin


def box_corners(X, Y, psi, length, width):
    """Corners (..., 4, 2) of oriented boxes centred at (X, Y) with heading psi."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    hl, hw = 0.5 * length, 0.5 * width
    lx = jnp.array([1.0, 1.0, -1.0, -1.0])
    ly = jnp.array([1.0, -1.0, -1.0, 1.0])
    dx = hl[..., None] * lx * c[..., None] - hw[..., None] * ly * s[..., None]
    dy = hl[..., None] * lx * s[..., None] + hw[..., None] * ly * c[..., None]
    return jnp.stack([X[..., None] + dx, Y[..., None] + dy], axis=-1)


def sat_overlap(X, Y, psi, length, width):
    """(N, N) bool: boxes i and j overlap (separating-axis test on the 2 + 2 box axes of each pair).

    Closed form per axis: on box i's axis u_i the boxes are apart when |d.u_i| > l_i/2 + l_j/2 |cos r| +
    w_j/2 |sin r| (r = psi_j - psi_i, d the centres' offset), and likewise on v_i, u_j, v_j: the test of
    projecting the four corners (box_corners) in exact arithmetic, one elementwise pass over the pairs. In float32
    the two round differently, so boxes within rounding of touching (a few um at 100 m) can come out either way."""
    # per vehicle, computed once into buffers: fused into the pair test, XLA:CPU evaluates them per pair
    c, s = materialize((jnp.cos(psi), jnp.sin(psi)))
    hl, hw = 0.5 * length, 0.5 * width
    dx, dy = X[None, :] - X[:, None], Y[None, :] - Y[:, None]  # (i, j): centre of j from centre of i
    cr = jnp.abs(c[:, None] * c[None, :] + s[:, None] * s[None, :])  # |cos(psi_j - psi_i)|
    sr = jnp.abs(s[None, :] * c[:, None] - c[None, :] * s[:, None])  # |sin(psi_j - psi_i)|
    hl_i, hw_i, hl_j, hw_j = hl[:, None], hw[:, None], hl[None, :], hw[None, :]
    sep = jnp.abs(dx * c[:, None] + dy * s[:, None]) > hl_i + hl_j * cr + hw_j * sr  # axis u_i
    sep |= jnp.abs(dy * c[:, None] - dx * s[:, None]) > hw_i + hl_j * sr + hw_j * cr  # v_i
    sep |= jnp.abs(dx * c[None, :] + dy * s[None, :]) > hl_j + hl_i * cr + hw_i * sr  # u_j
    sep |= jnp.abs(dy * c[None, :] - dx * s[None, :]) > hw_j + hl_i * sr + hw_i * cr  # v_j
    return ~sep & ~jnp.eye(X.shape[0], dtype=bool)


def share_lane(la, lb):
    """Lane sets la (..., K), lb (..., K) -> True where they have a lane in common (the K x K tests as one
    expression: a reduce inside a pair table is an inner loop per pair on XLA:CPU)."""
    out = None
    for a in range(la.shape[-1]):
        for b in range(lb.shape[-1]):
            t = la[..., a] == lb[..., b]
            out = t if out is None else out | t
    return out


def leaders(s, lanes, valid):
    """(N,) int32: slot of the nearest valid vehicle strictly ahead (larger s) sharing a lane, -1 if none.

    ``lanes`` (N, K) is each vehicle's set of lanes (e.g. origin, target and measured lane)."""
    N = s.shape[0]
    ahead = s[None, :] - s[:, None]  # (i, j): s_j - s_i
    same = share_lane(lanes[:, None, :], lanes[None, :, :])
    ok = valid[None, :] & valid[:, None] & same & (ahead > 0) & ~jnp.eye(N, dtype=bool)
    dist = jnp.where(ok, ahead, jnp.inf)
    near, j = argmin(dist, axis=1)
    return jnp.where(jnp.isfinite(near), j, -1).astype(jnp.int32)
