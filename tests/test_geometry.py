"""kernels.geometry: SAT box overlap vs dense point sampling, leader search vs a Python loop."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxdrive.kernels import geometry


def _overlap_brute(b1, b2, n=120):
    """Boxes (x, y, psi, L, W) overlap iff a grid point of box 1 lies inside box 2 (dense sampling)."""
    x, y, p, L, W = b1
    u, v = np.meshgrid(np.linspace(-L / 2, L / 2, n), np.linspace(-W / 2, W / 2, n // 3))
    px = x + u * np.cos(p) - v * np.sin(p)
    py = y + u * np.sin(p) + v * np.cos(p)
    x2, y2, p2, L2, W2 = b2
    du, dv = px - x2, py - y2
    lu = du * np.cos(p2) + dv * np.sin(p2)
    lv = -du * np.sin(p2) + dv * np.cos(p2)
    return bool(np.any((np.abs(lu) <= L2 / 2) & (np.abs(lv) <= W2 / 2)))


def test_sat_overlap_vs_brute_force():
    rng = np.random.default_rng(1)
    agree = 0
    boxes = [[(rng.uniform(-4, 4), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi), rng.uniform(1, 8),
               rng.uniform(0.5, 2.5)) for _ in range(2)] for _ in range(60)]
    arr = [jnp.asarray([[bb[k] for bb in b] for b in boxes]) for k in range(5)]
    sat = np.asarray(jax.jit(jax.vmap(geometry.sat_overlap))(*arr))
    assert not sat[:, 0, 0].any() and np.array_equal(sat[:, 0, 1], sat[:, 1, 0])  # no self-overlap, symmetric
    for b, got in zip(boxes, sat[:, 0, 1]):
        got = bool(got)
        ref = _overlap_brute(b[0], b[1]) or _overlap_brute(b[1], b[0])
        # sampling can miss a sliver overlap; accept only SAT-positive, sampling-negative slivers
        if got != ref:
            assert got and not ref
        else:
            agree += 1
    assert agree >= 55


def _sat64(b1, b2):
    """Separating-axis test in float64 (NumPy): boxes (x, y, psi, L, W) overlap unless apart on one of 4 axes."""
    corners = []
    for x, y, p, L, W in (b1, b2):
        c, s = np.cos(p), np.sin(p)
        corners.append([(x + u * c - v * s, y + u * s + v * c) for u in (-L / 2, L / 2) for v in (-W / 2, W / 2)])
    for _, _, p, _, _ in (b1, b2):
        for ax in ((np.cos(p), np.sin(p)), (-np.sin(p), np.cos(p))):
            pr = [[cx * ax[0] + cy * ax[1] for cx, cy in cs] for cs in corners]
            if max(pr[0]) < min(pr[1]) or max(pr[1]) < min(pr[0]):
                return False
    return True


def test_sat_overlap_near_contact_vs_float64():
    """Boxes placed a known distance apart along a random direction (0.5 mm apart or into each other), at 50-150 m
    from the origin: float32 rounding there is ~8 um, so the answer must be the float64 one."""
    rng = np.random.default_rng(8)
    pairs, want = [], []
    for _ in range(400):
        L1, W1, L2, W2 = rng.uniform(3, 12), rng.uniform(1.5, 2.6), rng.uniform(3, 12), rng.uniform(1.5, 2.6)
        p1, p2 = rng.normal(0, 0.2), rng.normal(0, 0.2)
        x1, y1 = rng.uniform(50, 150), rng.uniform(-8, 8)
        gap = rng.choice([-5e-4, 5e-4])
        lo, hi = 0.0, 40.0  # along a random heading, the centre distance of first contact (bisection in float64)
        h = rng.uniform(-np.pi, np.pi)
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            b2 = (x1 + mid * np.cos(h), y1 + mid * np.sin(h), p2, L2, W2)
            lo, hi = (mid, hi) if _sat64((x1, y1, p1, L1, W1), b2) else (lo, mid)
        dist = hi + gap
        b1, b2 = (x1, y1, p1, L1, W1), (x1 + dist * np.cos(h), y1 + dist * np.sin(h), p2, L2, W2)
        pairs.append((b1, b2))
        want.append(_sat64(b1, b2))
    arr = [jnp.asarray([[bb[k] for bb in b] for b in pairs], jnp.float32) for k in range(5)]
    got = np.asarray(jax.jit(jax.vmap(geometry.sat_overlap))(*arr))[:, 0, 1]
    assert np.array_equal(got, np.array(want)) and 0 < sum(want) < len(want)


def test_box_corners_axis_aligned():
    c = np.asarray(geometry.box_corners(jnp.asarray(1.0), jnp.asarray(2.0), jnp.asarray(0.0), jnp.asarray(4.0),
                                        jnp.asarray(2.0)))
    assert sorted(map(tuple, c.round(6))) == [(-1.0, 1.0), (-1.0, 3.0), (3.0, 1.0), (3.0, 3.0)]


def test_leaders_vs_loop():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = 7
        s = rng.uniform(0, 100, n).astype(np.float32)
        lanes = rng.integers(0, 3, (n, 3))
        valid = rng.random(n) < 0.8
        got = np.asarray(geometry.leaders(jnp.asarray(s), jnp.asarray(lanes), jnp.asarray(valid)))
        for i in range(n):
            best, ref = np.inf, -1
            for j in range(n):
                if i != j and valid[i] and valid[j] and s[j] > s[i] and set(lanes[i]) & set(lanes[j]):
                    if s[j] - s[i] < best:
                        best, ref = s[j] - s[i], j
            assert got[i] == ref
