"""Planar Bézier curves and the path tables sampled from them (Section IV, docs/model.md §4).

Pure JAX, jit/vmap-able (orders and sample counts static). A curve is given by its control points
``(order + 1, 2)``, parameterised on t ∈ [0, 1]: point and derivatives (eqs. 10, 13), signed curvature
(eqs. 11, 15), heading, arc length (Gauss-Legendre), de Casteljau split. A path is a list of such *pieces*
``(n_pieces, order + 1, 2)``; ``path_table`` samples it on a fixed grid, with straight lead-in / lead-out
segments, into a :class:`LaneChangeTable`, and ``project`` finds the nearest point of a table to a query point.
The lane-change planners that produce the pieces (Theorems 4.1-4.3, Algorithms 1 and 2) are kernels.bezier.

Frame: (X, Y) right-handed, heading ψ counter-clockwise from +X; curvature κ = dψ/ds > 0 when turning left.
"""

from __future__ import annotations

from math import comb
from typing import NamedTuple

import jax
import jax.numpy as jnp


# ----------------------------------------------------------------------------------------------------------
# Generic Bézier curves
# ----------------------------------------------------------------------------------------------------------
def bernstein(order: int, t):
    """Bernstein basis B_i^n(t), i = 0..n (eq. 13), stacked on the last axis."""
    t = jnp.asarray(t)
    return jnp.stack([comb(order, i) * t**i * (1.0 - t) ** (order - i) for i in range(order + 1)], axis=-1)


def derivative_points(ctrl):
    """Control points of the derivative curve: n·(P_{i+1} − P_i) (order n−1)."""
    n = ctrl.shape[-2] - 1
    return n * (ctrl[..., 1:, :] - ctrl[..., :-1, :])


def bezier_point(ctrl, t):
    """γ(t) = Σ B_i^n(t) P_i (eqs. 10, 13) for control points ctrl (n+1, dim) and scalar/array t."""
    ctrl = jnp.asarray(ctrl)
    if ctrl.shape[0] == 1:
        return jnp.broadcast_to(ctrl[0], jnp.shape(t) + ctrl.shape[1:])
    return bernstein(ctrl.shape[0] - 1, t) @ ctrl


def bezier_derivatives(ctrl, t, k: int = 2):
    """(γ, γ', ..., γ^(k)) at t; derivatives of order > n are zero."""
    ctrl = jnp.asarray(ctrl)
    out = [bezier_point(ctrl, t)]
    c = ctrl
    for _ in range(k):
        if c.shape[0] > 1:
            c = derivative_points(c)
            out.append(bezier_point(c, t))
        else:
            out.append(jnp.zeros_like(out[0]))
    return tuple(out)


def cross2(a, b):
    """z-component of the planar cross product a × b."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_curvature(d1, d2):
    """κ = (γ' × γ'')/|γ'|³ (eq. 11/15 without the absolute value; positive = turning left)."""
    sp = jnp.sqrt(jnp.sum(d1 * d1, axis=-1))
    return cross2(d1, d2) / jnp.maximum(sp, 1e-30) ** 3


def bezier_curvature(ctrl, t):
    """Signed curvature of a planar Bézier curve at t."""
    _, d1, d2 = bezier_derivatives(ctrl, t, 2)
    return signed_curvature(d1, d2)


def bezier_heading(ctrl, t):
    """Tangent direction atan2(γ'_y, γ'_x) at t (wrapped to (−π, π])."""
    d1 = bezier_derivatives(ctrl, t, 1)[1]
    return jnp.arctan2(d1[..., 1], d1[..., 0])


_GL_X = (-0.9061798459386640, -0.5384693101056831, 0.0, 0.5384693101056831, 0.9061798459386640)
_GL_W = (0.2369268850561891, 0.4786286704993665, 0.5688888888888889, 0.4786286704993665, 0.2369268850561891)


def _gauss_legendre(a, b):
    """5-point Gauss-Legendre nodes and weights on [a, b] (broadcast over a, b)."""
    x = jnp.asarray(_GL_X)
    w = jnp.asarray(_GL_W)
    a = jnp.asarray(a)[..., None]
    b = jnp.asarray(b)[..., None]
    return 0.5 * (a + b) + 0.5 * (b - a) * x, 0.5 * (b - a) * w


def arc_length(ctrl, t0=0.0, t1=1.0, n_sub: int = 16):
    """∫_{t0}^{t1} |γ'(t)| dt by composite 5-point Gauss-Legendre over n_sub sub-intervals."""
    edges = t0 + (t1 - t0) * jnp.linspace(0.0, 1.0, n_sub + 1)
    nodes, w = _gauss_legendre(edges[:-1], edges[1:])
    d1 = bezier_derivatives(ctrl, nodes, 1)[1]
    return jnp.sum(w * jnp.sqrt(jnp.sum(d1 * d1, axis=-1)))


def de_casteljau_split(ctrl, t=0.5):
    """Split a Bézier curve at t: control points of the pieces on [0, t] and [t, 1]."""
    pts = jnp.asarray(ctrl)
    left, right = [pts[0]], [pts[-1]]
    while pts.shape[0] > 1:
        pts = (1.0 - t) * pts[:-1] + t * pts[1:]
        left.append(pts[0])
        right.append(pts[-1])
    return jnp.stack(left), jnp.stack(right[::-1])


def rotate(points, angle):
    """Rotate points (..., 2) counter-clockwise by angle about the origin."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * points[..., 0] - s * points[..., 1], s * points[..., 0] + c * points[..., 1]], -1)


# ----------------------------------------------------------------------------------------------------------
# Path tables and projection
# ----------------------------------------------------------------------------------------------------------
class LaneChangeTable(NamedTuple):
    """A sampled lane change (pytree; arrays of shape (N,) unless noted), global frame: the reference path a
    controller follows (the fields of kernels.control.PathTable: x, y, heading, curvature, s) plus where the
    manoeuvre lies on it.

    x, y: position; heading: tangent angle (continuous/unwrapped); curvature: signed κ (left > 0);
    s: arc length from the table's first sample; start/end: (3,) poses (x, y, ψ) of the manoeuvre's first and
    last point; s_begin/s_end: arc length at which the manoeuvre (the Bézier part) begins and ends;
    length: total arc length s[-1] (lead-in + manoeuvre + lead-out); i_begin/i_end: sample indices of the
    manoeuvre's first and last point.
    """

    x: jax.Array
    y: jax.Array
    heading: jax.Array
    curvature: jax.Array
    s: jax.Array
    start: jax.Array
    end: jax.Array
    s_begin: jax.Array
    s_end: jax.Array
    length: jax.Array
    i_begin: jax.Array
    i_end: jax.Array


def _unwrap(a):
    d = jnp.diff(a)
    d = (d + jnp.pi) % (2 * jnp.pi) - jnp.pi
    return jnp.concatenate([a[:1], a[0] + jnp.cumsum(d)])


def path_table(pieces, n: int = 2001, lead_in=0.0, lead_out=0.0, n_lead: int = 8):
    """Sample Bézier pieces (P, order+1, 2) on n points (uniform in the piece parameter; samples fall on the
    joints when (n − 1) is a multiple of P) plus n_lead straight samples of length lead_in before and lead_out
    after along the end tangents. Table length N = n + 2·n_lead."""
    pieces = jnp.asarray(pieces)
    P = pieces.shape[0]
    u = jnp.linspace(0.0, float(P), n)
    idx = jnp.minimum(jnp.floor(u).astype(jnp.int32), P - 1)
    t = u - idx
    pos, d1, d2 = jax.vmap(lambda c, tt: bezier_derivatives(c, tt, 2))(pieces[idx], t)
    kap = signed_curvature(d1, d2)
    head = _unwrap(jnp.arctan2(d1[:, 1], d1[:, 0]))
    # arc length between consecutive samples (Gauss-Legendre on each interval, within its piece)
    mid_idx = jnp.minimum(jnp.floor(0.5 * (u[:-1] + u[1:])).astype(jnp.int32), P - 1)
    ta, tb = u[:-1] - mid_idx, u[1:] - mid_idx
    nodes, w = _gauss_legendre(ta, tb)
    dn = jax.vmap(lambda c, tt: bezier_derivatives(c, tt, 1)[1])(pieces[mid_idx], nodes)
    ds = jnp.sum(w * jnp.sqrt(jnp.sum(dn * dn, axis=-1)), axis=-1)
    s_curve = jnp.concatenate([jnp.zeros(1, ds.dtype), jnp.cumsum(ds)])
    lead_in = jnp.asarray(lead_in, pos.dtype)
    lead_out = jnp.asarray(lead_out, pos.dtype)
    h0, h1 = head[0], head[-1]
    e0 = jnp.stack([jnp.cos(h0), jnp.sin(h0)])
    e1 = jnp.stack([jnp.cos(h1), jnp.sin(h1)])
    f_in = jnp.arange(n_lead, 0, -1, dtype=pos.dtype) / max(n_lead, 1)  # 1 .. 1/n_lead (start excluded)
    f_out = jnp.arange(1, n_lead + 1, dtype=pos.dtype) / max(n_lead, 1)
    pin = pos[0] - (lead_in * f_in)[:, None] * e0
    pout = pos[-1] + (lead_out * f_out)[:, None] * e1
    xy = jnp.concatenate([pin, pos, pout])
    heading = jnp.concatenate([jnp.full(n_lead, h0), head, jnp.full(n_lead, h1)])
    curvature = jnp.concatenate([jnp.zeros(n_lead, kap.dtype), kap, jnp.zeros(n_lead, kap.dtype)])
    s = jnp.concatenate([lead_in * (1.0 - f_in), lead_in + s_curve, lead_in + s_curve[-1] + lead_out * f_out])
    start = jnp.concatenate([pos[0], h0[None]])
    end = jnp.concatenate([pos[-1], h1[None]])
    return LaneChangeTable(xy[:, 0], xy[:, 1], heading, curvature, s, start, end, lead_in,
                           lead_in + s_curve[-1], s[-1],
                           jnp.asarray(n_lead, jnp.int32), jnp.asarray(n_lead + n - 1, jnp.int32))


class Projection(NamedTuple):
    """Nearest point of a path to a query point."""

    s: jax.Array  # arc length of the foot point (extrapolated < 0 / > length beyond the table's ends)
    lateral_error: jax.Array  # signed distance, positive when the point is LEFT of the path
    heading: jax.Array  # path heading ψ_t at the foot point
    curvature: jax.Array  # path curvature ρ_ref at the foot point
    index: jax.Array  # table segment [index, index+1] holding the foot point


def project(table, point) -> Projection:
    """Project a point onto a table's polyline (a LaneChangeTable or kernels.control.PathTable): exact nearest
    point over all segments, linear interpolation of s/heading/curvature inside the segment; straight
    extrapolation past both ends."""
    p = jnp.asarray(point)
    xy = jnp.stack([table.x, table.y], axis=-1)
    A, B = xy[:-1], xy[1:]
    AB = B - A
    len2 = jnp.sum(AB * AB, axis=-1)
    safe = jnp.maximum(len2, 1e-24)
    lam = jnp.clip(jnp.sum((p - A) * AB, axis=-1) / safe, 0.0, 1.0)
    lam = jnp.where(len2 > 1e-24, lam, 0.0)
    foot = A + lam[:, None] * AB
    dist2 = jnp.sum((p - foot) ** 2, axis=-1)
    # rays past the ends, along the end headings
    e0 = jnp.stack([jnp.cos(table.heading[0]), jnp.sin(table.heading[0])])
    e1 = jnp.stack([jnp.cos(table.heading[-1]), jnp.sin(table.heading[-1])])
    a0 = jnp.minimum(jnp.dot(p - xy[0], e0), 0.0)
    a1 = jnp.maximum(jnp.dot(p - xy[-1], e1), 0.0)
    r0, r1 = xy[0] + a0 * e0, xy[-1] + a1 * e1
    d0, d1 = jnp.sum((p - r0) ** 2), jnp.sum((p - r1) ** 2)
    k = jnp.argmin(dist2)
    seg_dir = jnp.where(len2[k] > 1e-24, AB[k] / jnp.sqrt(safe[k]),
                        jnp.stack([jnp.cos(table.heading[k]), jnp.sin(table.heading[k])]))
    lk = lam[k]
    lerp = lambda v: v[k] + lk * (v[k + 1] - v[k])
    cand = (lerp(table.s), cross2(seg_dir, p - foot[k]), lerp(table.heading), lerp(table.curvature))
    best = jnp.minimum(dist2[k], jnp.minimum(d0, d1))
    use0 = (d0 <= best) & (d0 < dist2[k]) & (a0 < 0)
    use1 = (d1 <= best) & (d1 < dist2[k]) & (a1 > 0) & ~use0
    s = jnp.where(use0, a0, jnp.where(use1, table.s[-1] + a1, cand[0]))
    lat = jnp.where(use0, cross2(e0, p - r0), jnp.where(use1, cross2(e1, p - r1), cand[1]))
    head = jnp.where(use0, table.heading[0], jnp.where(use1, table.heading[-1], cand[2]))
    kap = jnp.where(use0 | use1, 0.0, cand[3])
    index = jnp.where(use0, 0, jnp.where(use1, xy.shape[0] - 2, k))
    return Projection(s, lat, head, kap, index)

