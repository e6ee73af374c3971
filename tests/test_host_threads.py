"""host_threads.SplitBatch: a batch split over concurrent calls of one executable gives one call's bits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive import host_threads, sim, tracking
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams


def _loop(x, scale):
    """A vmapped scan whose rows are independent (the shape of every jaxdrive batch program)."""
    def one(r):
        def body(c, _):
            return jnp.sin(c) * scale + 0.1 * c, c.sum()
        return jax.lax.scan(body, r, None, length=20)
    return jax.vmap(one)(x)


@pytest.mark.parametrize("n", [1, 5, 6, 7, 64])
def test_split_equals_one_call_with_padding_and_shared_args(n):
    f = jax.jit(_loop)
    x = {"a": jnp.linspace(-3.0, 3.0, n * 3).reshape(n, 3)}["a"]
    ref = f(x, 1.3)
    sb = host_threads.SplitBatch(f, n_batched=1, threads=3, min_slice=1)
    k, m = sb.plan(n)
    assert k == min(3, n) and k * m >= n and (k - 1) * m < n
    got = sb(x, 1.3)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
        assert a.shape == b.shape and np.array_equal(np.asarray(a), np.asarray(b))
    sb(x, 0.7)  # a new value of the shared argument: no new executable
    assert sb.cache_size() == 1


def test_small_batches_and_one_thread_run_as_one_call():
    sb = host_threads.SplitBatch(jax.jit(_loop), n_batched=1, threads=4)  # default min_slice
    assert sb.plan(host_threads.MIN_SLICE * 2 - 1) == (1, host_threads.MIN_SLICE * 2 - 1)
    assert sb.plan(host_threads.MIN_SLICE * 8)[0] == 4
    assert host_threads.SplitBatch(None, 1, threads=1).plan(10_000) == (1, 10_000)
    assert host_threads.default_threads() >= 1


def test_tracers_go_to_the_jitted_function_and_unbatched_outputs_are_refused():
    f = jax.jit(_loop)
    sb = host_threads.SplitBatch(f, n_batched=1, threads=2, min_slice=1)
    x = jnp.linspace(0.0, 1.0, 12).reshape(4, 3)
    got = jax.jit(lambda y: sb(y, 0.5))(x)  # inside jit: one traced call, not a split
    assert np.array_equal(np.asarray(got[0]), np.asarray(f(x, 0.5)[0]))
    assert jax.vmap(lambda y: sb(y, 0.5)[0])(x[None]).shape == (1, 4, 3)
    bad = host_threads.SplitBatch(jax.jit(lambda y: (y * 2, y.sum(0))), n_batched=1, threads=2, min_slice=1)
    with pytest.raises(ValueError, match="batched along axis 0"):
        bad(x)


def test_prng_key_arrays_split_and_join():
    f = jax.jit(jax.vmap(lambda k: (jax.random.normal(k, (4,)), jax.random.split(k, 2)[0])))
    keys = jax.random.split(jax.random.key(3), 9)
    ref = f(keys)
    got = host_threads.SplitBatch(f, 1, threads=2, min_slice=1)(keys)
    assert np.array_equal(np.asarray(ref[0]), np.asarray(got[0]))
    assert np.array_equal(np.asarray(jax.random.key_data(ref[1])), np.asarray(jax.random.key_data(got[1])))


@pytest.mark.slow  # make test-all: test_split_equals_one_call_with_padding_and_shared_args keeps the claim
def test_tracking_runner_split_over_threads_gives_one_calls_bits():
    """130 lane changes (two slices of 65, the last padded) against the same batch as one execution."""
    cfg = tracking.make_config(0.6, 8.0, "rolling", 5e-3, record=True, record_every=10)
    params = (VehicleParams(), TyreParams(), ControllerParams())
    rng = np.random.default_rng(1)
    sp = rng.uniform(8.0, 12.0, 130)
    tabs = [tracking.lane_change_path(4.0, k, n=201) for k in (0.02, 0.05)]
    tab = jax.tree.map(lambda *a: jnp.stack(a)[jnp.asarray(rng.integers(0, 2, 130))], *tabs)
    gains = tracking.stack_gains([tracking.design_gains([v]) for v in (9.0, 11.0)] * 65)
    args = (tracking.initial_states(sp, params[0]), tab, gains, jnp.asarray(sp, jnp.float32), *params)
    one = tracking.compiled_runner(cfg, *params, threads=1)
    two = tracking.compiled_runner(cfg, *params, threads=2)
    assert two.plan(130) == (2, 65) and one.plan(130) == (1, 130)
    for a, b in zip(jax.tree.leaves(one(*args)), jax.tree.leaves(two(*args))):
        assert a.shape == b.shape and np.array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_simulator_split_over_threads_gives_one_calls_bits():
    from jaxdrive import scenarios

    sc = scenarios.get("dense", n_vehicles=8)
    cfg = sim.SimConfig(n_vehicles=8)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(129))
    scenes = jax.jit(jax.vmap(sc.make_scene))(keys)
    args = (keys, scenes, sc.params, sc.road, sim.overtaking_q(sc.road.n_lanes))
    ref = sim.compiled(cfg, 2, True, threads=1)(*args)
    got = sim.compiled(cfg, 2, True, threads=2)(*args)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
        assert a.shape == b.shape and np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
