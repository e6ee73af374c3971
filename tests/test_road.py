"""Road geometry vs an independent numpy integration of the centreline and a brute-force projection."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive import road as rd
from jaxdrive.errors import ParameterError

SEGS = ((120.0, 0.0), (200.0, 1 / 300.0), (80.0, 0.0), (150.0, -1 / 250.0))


def centreline_numpy(segs, ds=0.01):
    """Euler integration of heading' = kappa, (x, y)' = (cos, sin) heading on a fine grid."""
    s_all, x_all, y_all, th_all = [0.0], [0.0], [0.0], [0.0]
    x = y = th = s = 0.0
    for L, k in segs:
        n = int(round(L / ds))
        for _ in range(n):
            thm = th + 0.5 * k * ds
            x += ds * np.cos(thm)
            y += ds * np.sin(thm)
            th += k * ds
            s += ds
            s_all.append(s), x_all.append(x), y_all.append(y), th_all.append(th)
    return np.array(s_all), np.array(x_all), np.array(y_all), np.array(th_all)


@pytest.fixture(scope="module")
def road():
    return rd.make_road(SEGS, n_lanes=4, lane_width=3.5)


@pytest.fixture(scope="module")
def ref():
    return centreline_numpy(SEGS, ds=0.05)


def test_frenet_to_global_matches_integration(road, ref):
    s, x, y, th = ref
    idx = np.arange(0, s.size, 97)
    d = np.linspace(-6, 6, idx.size)
    X, Y, T = jax.jit(rd.frenet_to_global)(road, jnp.asarray(s[idx]), jnp.asarray(d))
    Xr = x[idx] - d * np.sin(th[idx])
    Yr = y[idx] + d * np.cos(th[idx])
    np.testing.assert_allclose(np.asarray(X), Xr, atol=2e-2)
    np.testing.assert_allclose(np.asarray(Y), Yr, atol=2e-2)
    np.testing.assert_allclose(np.asarray(T), th[idx], atol=1e-4)


def test_global_to_frenet_brute_force(road, ref):
    s, x, y, th = ref
    rng = np.random.default_rng(0)
    k = rng.integers(200, s.size - 200, 60)
    d_true = rng.uniform(-6, 6, 60)
    P = np.stack([x[k] - d_true * np.sin(th[k]), y[k] + d_true * np.cos(th[k])], -1)
    # brute force: nearest sample of the dense centreline
    dist = np.hypot(P[:, None, 0] - x[None], P[:, None, 1] - y[None])
    j = np.argmin(dist, axis=1)
    sf, df, tf = jax.jit(rd.global_to_frenet)(road, jnp.asarray(P[:, 0]), jnp.asarray(P[:, 1]))
    np.testing.assert_allclose(np.asarray(sf), s[j], atol=0.06)
    np.testing.assert_allclose(np.abs(np.asarray(df)), dist[np.arange(60), j], atol=0.02)
    np.testing.assert_allclose(np.asarray(df), d_true, atol=0.02)


def test_beyond_ends_is_straight(road):
    L = float(road.length)
    X, Y, T = jax.jit(rd.frenet_to_global)(road, jnp.asarray([-30.0, L + 50.0]), jnp.asarray([1.0, -2.0]))
    s, d, _ = jax.jit(rd.global_to_frenet)(road, X, Y)  # compiled programs, not per-operation dispatch
    np.testing.assert_allclose(np.asarray(s), [-30.0, L + 50.0], atol=1e-2)
    np.testing.assert_allclose(np.asarray(d), [1.0, -2.0], atol=1e-3)
    assert float(T[0]) == 0.0


def test_lanes_and_curvature_mode(road):
    centres = np.asarray(rd.lane_center(road, jnp.arange(4)))
    np.testing.assert_allclose(centres, [5.25, 1.75, -1.75, -5.25])
    assert np.array_equal(np.asarray(rd.lane_of(road, jnp.asarray(centres + 0.4))), [0, 1, 2, 3])
    modes = rd.curvature_mode(road, jnp.asarray([0.0, 150.0, 330.0, 460.0]), lookahead=30.0)
    # s + 30 = 30 (straight), 180 (left arc), 360 (straight), 490 (right arc)
    assert np.asarray(modes).tolist() == [rd.STRAIGHT, rd.LEFT, rd.STRAIGHT, rd.RIGHT]


@pytest.mark.parametrize("kw", [dict(segments=((100.0, 0.0),), n_lanes=1), dict(segments=((-5.0, 0.0),)),
                                dict(segments=((100.0, 0.3),)), dict(segments=((100.0, 0.0),), lane_width=0.0),
                                dict(segments=((np.nan, 0.0),))])
def test_bad_roads(kw):
    with pytest.raises(ParameterError):
        rd.make_road(**kw)


def test_atan2_all_quadrants_vs_numpy():
    rng = np.random.default_rng(0)
    y, x = rng.uniform(-5, 5, (2, 4000)).astype(np.float32)
    edge = np.array([0.0, 0.0, 1.0, -1.0, 0.0, 2.0, -2.0, 3.0], np.float32)
    edge_x = np.array([0.0, 1.0, 0.0, 0.0, -1.0, 2.0, -2.0, -3.0], np.float32)
    y, x = np.concatenate([y, edge]), np.concatenate([x, edge_x])
    got = np.asarray(jax.jit(rd.atan2)(jnp.asarray(y), jnp.asarray(x)))
    ref = np.arctan2(y.astype(float), x.astype(float))
    ref[(y == 0) & (x < 0)] = np.pi  # +0 and the branch cut: +pi
    assert np.abs(got - ref).max() < 5e-7


def test_projection_bits_independent_of_batch_size():
    road = rd.highway(4000.0, pattern="mixed", n_lanes=5)
    rng = np.random.default_rng(0)
    s = rng.uniform(0, 3900, 33).astype(np.float32)
    d = rng.uniform(-9, 9, 33).astype(np.float32)
    X, Y, _ = jax.jit(rd.frenet_to_global)(road, jnp.asarray(s), jnp.asarray(d))
    f = jax.jit(lambda x, y: rd.global_to_frenet(road, x, y))
    batch = [np.asarray(a) for a in f(X, Y)]
    for i in range(len(s)):
        for k, a in enumerate(f(X[i], Y[i])):
            assert np.asarray(a).view(np.uint32) == batch[k][i].view(np.uint32)
