"""Multi-lane road: a centreline of piecewise-constant-curvature segments and its Frenet frame (docs/model.md §8).

s is arc length along the centreline, d the lateral offset, positive to the LEFT (curvature positive to
the left). Lanes 0..n-1 run from left to right; lane i has centre d_i = ((n-1)/2 - i) W. Beyond both ends
the centreline continues as a straight line along its end tangent, so every (s, d) maps to the plane.
All conversions are pure jnp functions of a :class:`Road` pytree (jit/vmap-able; roads with the same number
of segments batch together). Segment geometry (start points and headings) is computed once on the host.
"""

from __future__ import annotations

from dataclasses import field

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive.errors import ParameterError
from jaxdrive.kernels import control, tire
from jaxdrive.params import pytree_dataclass, static

LEFT, STRAIGHT, RIGHT = 0, 1, 2  # curvature modes of the MDP (docs/model.md §1)


@pytree_dataclass
class Road:
    """Road geometry: K segments (length, curvature) and the derived start pose of each one."""

    seg_len: object = field(default=None)  # (K,) [m]
    seg_kappa: object = field(default=None)  # (K,) [1/m], + = left
    seg_s0: object = field(default=None)  # (K,) start arc length
    seg_x0: object = field(default=None)  # (K,) start X
    seg_y0: object = field(default=None)  # (K,) start Y
    seg_th0: object = field(default=None)  # (K,) start heading
    lane_width: float = 4.0  # W [m]
    n_lanes: int = static(5)

    @property
    def length(self):
        return self.seg_s0[-1] + self.seg_len[-1]


def _sinc(z):
    zs = jnp.where(jnp.abs(z) < 1e-4, 1.0, z)
    return jnp.where(jnp.abs(z) < 1e-4, 1.0 - z * z / 6.0, jnp.sin(zs) / zs)


def make_road(segments=((2000.0, 0.0),), n_lanes=5, lane_width=4.0, x0=0.0, y0=0.0, heading0=0.0) -> Road:
    """Build a Road from (length [m], curvature [1/m]) pairs; validated (host side)."""
    if int(n_lanes) != n_lanes or n_lanes < 2:
        raise ParameterError("n_lanes", "an integer >= 2", n_lanes)
    if not np.isfinite(lane_width) or lane_width <= 0:
        raise ParameterError("lane_width", "> 0 m", lane_width)
    seg = np.asarray(segments, dtype=float).reshape(-1, 2)
    if seg.shape[0] < 1:
        raise ParameterError("segments", "at least one (length, curvature) pair", segments)
    if not np.all(np.isfinite(seg)):
        raise ParameterError("segments", "finite numbers", segments)
    if np.any(seg[:, 0] <= 0):
        raise ParameterError("segments", "lengths > 0 m", seg[:, 0].tolist())
    half = (n_lanes / 2.0) * lane_width
    if np.any(np.abs(seg[:, 1]) * half >= 0.5):
        raise ParameterError("segments", f"|curvature| < 0.5/(half road width {half:g} m)", seg[:, 1].tolist())
    if np.any(np.abs(seg[:, 1]) * seg[:, 0] >= 1.9 * np.pi):
        raise ParameterError("segments", "arcs turning less than 1.9 pi rad each", seg.tolist())
    K = seg.shape[0]
    s0 = np.zeros(K)
    xs, ys, th = np.zeros(K), np.zeros(K), np.zeros(K)
    x, y, t, s = float(x0), float(y0), float(heading0), 0.0
    for k in range(K):
        L, kap = seg[k]
        s0[k], xs[k], ys[k], th[k] = s, x, y, t
        half_turn = 0.5 * kap * L
        sc = 1.0 if abs(half_turn) < 1e-12 else np.sin(half_turn) / half_turn
        x += L * np.cos(t + half_turn) * sc
        y += L * np.sin(t + half_turn) * sc
        t += kap * L
        s += L
    f = lambda a: jnp.asarray(a, dtype=jnp.float32)
    return Road(f(seg[:, 0]), f(seg[:, 1]), f(s0), f(xs), f(ys), f(th), float(lane_width), int(n_lanes))


def _segment_index(road: Road, s):
    return jnp.clip(jnp.searchsorted(road.seg_s0, s, side="right") - 1, 0, road.seg_len.shape[0] - 1)


def centreline(road: Road, s):
    """Centreline point and heading (X, Y, theta) at arc length s (straight extension beyond the ends)."""
    k = _segment_index(road, s)
    L, kap = road.seg_len[k], road.seg_kappa[k]
    u = s - road.seg_s0[k]
    u_in = jnp.clip(u, 0.0, L)
    th0 = road.seg_th0[k]
    ht = 0.5 * kap * u_in
    x = road.seg_x0[k] + u_in * jnp.cos(th0 + ht) * _sinc(ht)
    y = road.seg_y0[k] + u_in * jnp.sin(th0 + ht) * _sinc(ht)
    th = th0 + kap * u_in
    extra = u - u_in  # beyond the segment (only at the two road ends): straight tangent continuation
    return x + extra * jnp.cos(th), y + extra * jnp.sin(th), th


def curvature_at(road: Road, s):
    """Road centreline curvature at s (0 beyond the ends)."""
    inside = (s >= 0.0) & (s <= road.length)
    return jnp.where(inside, road.seg_kappa[_segment_index(road, s)], 0.0)


@jax.jit  # one compile per argument type for the host callers (render, export, scene set-up)
def frenet_to_global(road: Road, s, d):
    """(s, d) -> (X, Y, psi_road): the point offset d to the left of the centreline at s."""
    x, y, th = centreline(road, s)
    return x - d * jnp.sin(th), y + d * jnp.cos(th), th


def atan2(y, x):
    """Quadrant-correct arctan(y / x) in [-pi, pi] built on kernels.tire.atan: lane-independent rounding
    (jnp.arctan2's XLA:CPU rounding depends on the batch size), 0 at the origin."""
    swap = jnp.abs(y) > jnp.abs(x)
    num = jnp.where(swap, x, y)
    den = jnp.where(swap, y, x)
    r = tire.atan(num / jnp.where(den == 0, 1.0, den))  # in [-pi/4, pi/4]
    sy = jnp.where(y >= 0, 1.0, -1.0)
    return jnp.where(swap, sy * (0.5 * jnp.pi) - r, jnp.where(x < 0, r + sy * jnp.pi, r))


@jax.jit  # traced once per argument type, not at every call site (the simulator projects 3-5 times a block)
def global_to_frenet(road: Road, X, Y):
    """(X, Y) -> (s, d, theta_road) by closed-form projection on every segment (nearest valid one wins)."""
    X = jnp.asarray(X)
    Y = jnp.asarray(Y)
    px, py = X[..., None], Y[..., None]
    x0, y0, th0 = road.seg_x0, road.seg_y0, road.seg_th0
    L, kap = road.seg_len, road.seg_kappa
    c0, s0_ = jnp.cos(th0), jnp.sin(th0)
    # straight candidate
    dx, dy = px - x0, py - y0
    u_st = dx * c0 + dy * s0_
    d_st = -dx * s0_ + dy * c0
    # arc candidate: centre at start + n0/kappa
    is_arc = jnp.abs(kap) > 1e-9
    k_safe = jnp.where(is_arc, kap, 1.0)
    cx, cy = x0 - s0_ / k_safe, y0 + c0 / k_safe
    vx, vy = px - cx, py - cy
    sg = jnp.sign(k_safe)
    theta = atan2(sg * vx, -sg * vy)
    th_mid = th0 + 0.5 * kap * L
    u_arc = control.wrap_pi(theta - th_mid) / k_safe + 0.5 * L
    d_arc = 1.0 / k_safe - sg * jnp.sqrt(vx * vx + vy * vy)
    u = jnp.where(is_arc, u_arc, u_st)
    d = jnp.where(is_arc, d_arc, d_st)
    K = L.shape[0]
    first = jnp.arange(K) == 0
    last = jnp.arange(K) == K - 1
    ok = ((u >= -1e-3) | first) & ((u <= L + 1e-3) | last)
    # beyond the ends: straight continuation of first/last segment
    xe, ye, the = centreline(road, road.length)
    ce, se = jnp.cos(the), jnp.sin(the)
    ue = (X - xe) * ce + (Y - ye) * se
    de = -(X - xe) * se + (Y - ye) * ce
    ub = (X - x0[0]) * c0[0] + (Y - y0[0]) * s0_[0]
    db = -(X - x0[0]) * s0_[0] + (Y - y0[0]) * c0[0]
    cost = jnp.where(ok, jnp.abs(d), jnp.inf)
    cost = jnp.where(first & (u < 0), jnp.inf, cost)
    cost = jnp.where(last & (u > L), jnp.inf, cost)
    k = jnp.argmin(cost, axis=-1)
    take = lambda a: jnp.take_along_axis(a, k[..., None], axis=-1)[..., 0]
    s_in = road.seg_s0[k] + take(u)
    d_in = take(d)
    cost_min = take(cost)
    use_end = (ue > 0) & (jnp.abs(de) < cost_min)
    use_beg = (ub < 0) & (jnp.abs(db) < jnp.minimum(cost_min, jnp.where(use_end, jnp.abs(de), jnp.inf)))
    s = jnp.where(use_beg, ub, jnp.where(use_end, road.length + ue, s_in))
    d = jnp.where(use_beg, db, jnp.where(use_end, de, d_in))
    _, _, th = centreline(road, s)
    return s, d, th


def lane_center(road: Road, lane):
    """Lateral offset d of the centre of lane index ``lane`` (0 = leftmost)."""
    return ((road.n_lanes - 1) / 2.0 - lane) * road.lane_width


def lane_of(road: Road, d):
    """Nearest lane index of lateral offset d (clipped to the road)."""
    idx = jnp.round((road.n_lanes - 1) / 2.0 - d / road.lane_width)
    return jnp.clip(idx, 0, road.n_lanes - 1).astype(jnp.int32)


def on_road(road: Road, d, half_width=0.0):
    """True when a body of lateral half-width half_width at offset d lies inside the road edges."""
    return jnp.abs(d) + half_width <= 0.5 * road.n_lanes * road.lane_width


def curvature_mode(road: Road, s, lookahead=30.0, threshold=1e-3):
    """Policy curvature mode (0 left, 1 straight, 2 right) = sign of the road curvature lookahead ahead of s."""
    k = curvature_at(road, s + lookahead)
    return jnp.where(k > threshold, LEFT, jnp.where(k < -threshold, RIGHT, STRAIGHT)).astype(jnp.int32)


def highway(length=3000.0, kappa=1.0 / 400.0, n_lanes=5, lane_width=4.0, pattern="mixed") -> Road:
    """A default test highway: 'straight', or 'mixed' = straight / left arc / straight / right arc / ..."""
    if pattern == "straight":
        return make_road(((length, 0.0),), n_lanes, lane_width)
    if pattern != "mixed":
        raise ParameterError("pattern", "'straight' or 'mixed'", pattern)
    unit = [(300.0, 0.0), (300.0, kappa), (200.0, 0.0), (300.0, -kappa)]
    segs, tot = [], 0.0
    while tot < length:
        for seg in unit:
            segs.append(seg)
            tot += seg[0]
    return make_road(segs, n_lanes, lane_width)
