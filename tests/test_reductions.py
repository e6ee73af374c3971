"""kernels.reductions: fmin / fmax against NumPy's min / max, bit for bit (signed zeros, infinities, subnormals,
NaN of either sign)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import reductions as red


def _draw(rng, shape):
    x = rng.standard_normal(shape).astype(np.float32) * np.float32(10.0) ** rng.integers(-30, 30, shape)
    special = np.array([0.0, -0.0, np.inf, -np.inf, 1e-45, -1e-45, 3.4e38, -3.4e38], np.float32)
    mask = rng.random(shape) < 0.2
    return np.where(mask, special[rng.integers(0, special.size, shape)], x).astype(np.float32)


@pytest.mark.parametrize("axis", [None, 0, 1, 2])
def test_fmin_fmax_equal_numpy_bit_for_bit(axis):
    rng = np.random.default_rng(7)
    x = _draw(rng, (64, 9, 33))
    got_min = np.asarray(jax.jit(red.fmin, static_argnums=1)(jnp.asarray(x), axis))
    got_max = np.asarray(jax.jit(red.fmax, static_argnums=1)(jnp.asarray(x), axis))
    ref_min, ref_max = np.min(x, axis=axis), np.max(x, axis=axis)
    assert np.array_equal(got_min, ref_min) and np.array_equal(got_max, ref_max)
    # where NumPy's min is a zero, fmin's sign is -0.0 if any -0.0 took part (fmax: +0.0 if any +0.0 did)
    neg0 = np.any((x == 0) & np.signbit(x), axis=axis)
    pos0 = np.any((x == 0) & ~np.signbit(x), axis=axis)
    assert np.array_equal(np.signbit(got_min)[ref_min == 0], neg0[ref_min == 0])
    assert np.array_equal(~np.signbit(got_max)[ref_max == 0], pos0[ref_max == 0])


def test_keys_invert_and_keep_the_order():
    rng = np.random.default_rng(3)
    y = _draw(rng, (4096,))
    back = np.asarray(red.from_key(red.order_key(jnp.asarray(y))))
    assert np.array_equal(back.view(np.int32), y.view(np.int32))  # every bit, signed zeros included
    order = np.argsort(np.asarray(red.order_key(jnp.asarray(y))), kind="stable")
    assert np.all(y[order][1:] >= y[order][:-1])


def test_nan_of_either_sign_propagates_like_numpy():
    rng = np.random.default_rng(9)
    x = _draw(rng, (50, 17))
    pos_nan, neg_nan = np.array([0x7FC00000, 0xFFC00000], np.uint32).view(np.float32)  # inf - inf on x86: neg_nan
    x[3, 5], x[7, 0], x[7, 16] = pos_nan, neg_nan, pos_nan
    for axis in (None, 0, 1):
        for f, ref in ((red.fmin, np.min), (red.fmax, np.max)):
            got = np.asarray(jax.jit(f, static_argnums=1)(jnp.asarray(x), axis))
            want = ref(x, axis=axis)
            assert np.array_equal(np.isnan(got), np.isnan(want))
            assert np.array_equal(got[~np.isnan(want)].view(np.int32), want[~np.isnan(want)].view(np.int32))


@pytest.mark.parametrize("axis", [0, 1, -1])
def test_argmin_equals_numpy_ties_and_all_inf_included(axis):
    rng = np.random.default_rng(13)
    x = rng.choice(np.float32([-3.0, -0.0, 0.0, 1.5, np.inf]), (40, 7))
    x[5] = np.inf  # a row with nothing but +inf
    m, j = jax.jit(red.argmin, static_argnums=1)(jnp.asarray(x), axis)
    assert np.array_equal(np.asarray(j), np.argmin(x, axis=axis))
    assert np.array_equal(np.asarray(m), np.min(x, axis=axis))
    mask = x > 1.0
    assert np.array_equal(np.asarray(red.first_index(jnp.asarray(mask), axis)),
                          np.where(mask.any(axis=axis), np.argmax(mask, axis=axis), mask.shape[axis] - 1))


@pytest.mark.parametrize("axis", [0, 1, -1])
def test_argmax_equals_numpy_ties_and_all_minus_inf_included(axis):
    rng = np.random.default_rng(17)
    x = rng.choice(np.float32([-np.inf, -3.0, -0.0, 0.0, 1.5]), (40, 7))
    x[5] = -np.inf  # a row with nothing but -inf
    m, j = jax.jit(red.argmax, static_argnums=1)(jnp.asarray(x), axis)
    assert np.array_equal(np.asarray(j), np.argmax(x, axis=axis))
    assert np.array_equal(np.asarray(m), np.max(x, axis=axis))
