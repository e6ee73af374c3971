"""The hand-written RK4 adjoint (kernels.rk4_adjoint): gradients against jax.grad of vehicle.rk4_scan and against
central finite differences, for one RK4 interval and for the tuning problem's closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import rk4_adjoint as ra
from jaxdrive.kernels import vehicle as veh

from jaxdrive.params import TyreParams, VehicleParams
from jaxdrive.workflows import tune

HOWS = ("vjp", "jacobian")


def _loss(mode, how, x0_scale=1.0, dt=2e-3, n=3):
    vehicle, tyre = VehicleParams(), TyreParams()
    mc = veh.model_constants(vehicle, tyre, mode=mode)
    w = jnp.array([0.3, -1.1, 0.7, 0.2, 0.5, 0.9, -0.4])

    def f(x, u):
        s, ui = veh.split_state(x), veh.input_terms(u, vehicle)
        if how is None:
            out = veh.rk4_scan(s, ui, mc, dt, n, vehicle, tyre, mode=mode)
        else:
            out = ra.rk4_scan_adjoint(s, ui, (mc, vehicle, tyre), dt, n, mode, "literal", how)
        return jnp.sum(w * jnp.stack(out) ** 2)

    return f


# the adjoint is an option off by default (slower than jax.grad, docs/performance.md): its checks run in make test-all
@pytest.mark.slow
@pytest.mark.parametrize("mode,how", [("rolling", "vjp"), pytest.param("rolling", "jacobian", marks=pytest.mark.slow),
                                      pytest.param("full", "vjp", marks=pytest.mark.slow),
                                      pytest.param("full", "jacobian", marks=pytest.mark.slow)])
def test_rk4_adjoint_matches_autodiff_and_differences(mode, how):
    vehicle = VehicleParams()
    with jax.enable_x64(True):
        x0 = jnp.array([12.0, 0.3, 0.2, 12.1 / vehicle.wheel_radius, 1.0, -2.0, 0.4])
        u0 = jnp.array([0.05, 150.0])
        ref = jax.jit(jax.value_and_grad(_loss(mode, None), (0, 1)))  # one compile: gradient and differences
        v, (gx, gu) = jax.jit(jax.value_and_grad(_loss(mode, how), (0, 1)))(x0, u0)
        v0, (rx, ru) = ref(x0, u0)
        assert float(v) == float(v0)  # the primal is rk4_scan's
        np.testing.assert_allclose(np.asarray(gx), np.asarray(rx), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(gu), np.asarray(ru), rtol=1e-9, atol=1e-12)
        # central differences of the plain rk4_scan (independent of any derivative code)
        z = np.concatenate([np.asarray(x0), np.asarray(u0)])
        f = lambda v: float(ref(jnp.asarray(v[:7]), jnp.asarray(v[7:]))[0])
        fd = np.array([(f(z + h * e) - f(z - h * e)) / (2 * h) for e, h in
                       zip(np.eye(9), [1e-6] * 7 + [1e-7, 1e-3])])
        np.testing.assert_allclose(np.concatenate([gx, gu]), fd, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("how", HOWS)
def test_rk4_adjoint_braking_to_rest(how):
    """Braking through standstill within the interval (the clamp and the hold act): same gradient as jax.grad."""
    vehicle = VehicleParams()
    with jax.enable_x64(True):
        x0 = jnp.array([0.004, 0.0, 0.0, 0.004 / vehicle.wheel_radius, 0.0, 0.0, 0.1])
        u0 = jnp.array([0.02, -800.0])
        v, g = jax.jit(jax.value_and_grad(_loss("rolling", how, dt=5e-3, n=4), (0, 1)))(x0, u0)
        v0, g0 = jax.jit(jax.value_and_grad(_loss("rolling", None, dt=5e-3, n=4), (0, 1)))(x0, u0)
        assert float(v) == float(v0)
        for a, b in zip(g, g0):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_closed_loop_gradient_with_adjoint_matches_jax_grad_and_differences():
    spec = tune.spec_from_dict({"train": {"n": 2}, "heldout": {"n": 2, "speed": [8.0, 14.0]}, "duration": 1.0,
                                "segment": 10, "table_points": 201, "cma": False, "parametrisation": "lqr",
                                "tune_speed_gain": True})
    batch, _ = tune.make_batch(spec.train, spec)
    with jax.enable_x64(True):
        b64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a, batch)
        th = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tune.initial_theta(spec))

        def vg(**kw):
            cfg = tune.loop_config(spec, **kw)
            return jax.jit(jax.value_and_grad(lambda t: tune.batch_cost(t, b64, tune.nominal_params(), spec,
                                                                        cfg)[0]))

        ref = vg()
        v0, g0 = ref(th)
        rng = np.random.default_rng(1)
        d = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), th)
        h = 1e-6
        shift = lambda s: jax.tree.map(lambda a, b: a + s * b, th, d)
        fd = (float(ref(shift(h))[0]) - float(ref(shift(-h))[0])) / (2 * h)
        dot = lambda g: sum(float(jnp.sum(a * b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(d)))
        for kw in (dict(adjoint="vjp", step_remat=False), dict(adjoint="jacobian", step_remat=False)):
            v, g = vg(**kw)(th)
            assert float(v) == float(v0)
            for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g0)):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-12)
            np.testing.assert_allclose(dot(g), fd, rtol=1e-5, err_msg=f"{kw}: {dot(g)} vs {dot(g0)}, fd {fd}")
        assert abs(fd) > 1e-8
