"""Geometry of vehicles in a scene: oriented-box collision (separating-axis test) and leader search.

Pure JAX on the N slots of one scene (pairwise (N, N) tables); batch scenes with vmap.
"""

from __future__ import annotations

import jax.numpy as jnp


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
    """(N, N) bool: boxes i and j overlap (separating-axis test on the 2 + 2 box axes of each pair)."""
    corners = box_corners(X, Y, psi, length, width)  # (N, 4, 2)
    axes = jnp.stack([jnp.stack([jnp.cos(psi), jnp.sin(psi)], -1), jnp.stack([-jnp.sin(psi), jnp.cos(psi)], -1)],
                     axis=1)  # (N, 2, 2)
    proj = jnp.einsum("jcx,iax->ijac", corners, axes)  # corners of j on the axes of i: (i, j, 2, 4)
    centre = jnp.einsum("ix,iax->ia", jnp.stack([X, Y], -1), axes)  # (i, 2)
    half = jnp.stack([0.5 * length, 0.5 * width], -1)  # (i, 2)
    lo = jnp.min(proj, -1)
    hi = jnp.max(proj, -1)
    sep_i = (lo > centre[:, None, :] + half[:, None, :]) | (hi < centre[:, None, :] - half[:, None, :])
    sep_i = jnp.any(sep_i, -1)  # separated along an axis of i
    sep = sep_i | sep_i.T
    return ~sep & ~jnp.eye(X.shape[0], dtype=bool)


def share_lane(la, lb):
    """Lane sets la (..., K), lb (..., K) -> True where they have a lane in common."""
    return jnp.any(la[..., :, None] == lb[..., None, :], axis=(-1, -2))


def leaders(s, lanes, valid):
    """(N,) int32: slot of the nearest valid vehicle strictly ahead (larger s) sharing a lane, -1 if none.

    ``lanes`` (N, K) is each vehicle's set of lanes (e.g. origin, target and measured lane)."""
    N = s.shape[0]
    ahead = s[None, :] - s[:, None]  # (i, j): s_j - s_i
    same = share_lane(lanes[:, None, :], lanes[None, :, :])
    ok = valid[None, :] & valid[:, None] & same & (ahead > 0) & ~jnp.eye(N, dtype=bool)
    dist = jnp.where(ok, ahead, jnp.inf)
    j = jnp.argmin(dist, axis=1)
    return jnp.where(jnp.isfinite(jnp.min(dist, axis=1)), j, -1).astype(jnp.int32)
