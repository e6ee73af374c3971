"""Parameter validation at construction: bad values raise ParameterError naming the field."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdrive.errors import ParameterError
from jaxdrive.params import ControllerParams, TyreParams, VehicleParams


@pytest.mark.parametrize(
    ("cls", "kw", "field"),
    [
        (VehicleParams, {"mass": 0.0}, "VehicleParams.mass"),
        (VehicleParams, {"mass": -850.0}, "VehicleParams.mass"),
        (VehicleParams, {"yaw_inertia": -1.0}, "VehicleParams.yaw_inertia"),
        (VehicleParams, {"wheel_inertia": -0.6}, "VehicleParams.wheel_inertia"),
        (VehicleParams, {"wheelbase": 2.5}, "VehicleParams.wheelbase"),
        (VehicleParams, {"lf": 1.6}, "VehicleParams.wheelbase"),
        (VehicleParams, {"mass": float("nan")}, "VehicleParams.mass"),
        (VehicleParams, {"lr": float("inf")}, "VehicleParams.lr"),
        (VehicleParams, {"cg_height": 3.0}, "VehicleParams.cg_height"),
        (VehicleParams, {"wheel_radius": 0.0}, "VehicleParams.wheel_radius"),
        (TyreParams, {"C": 1.0}, "TyreParams.C"),
        (TyreParams, {"C": 0.5}, "TyreParams.C"),
        (TyreParams, {"B": float("nan")}, "TyreParams.B"),
        (TyreParams, {"D": 0.0}, "TyreParams.D"),
        (TyreParams, {"E": 1.5}, "TyreParams.E"),
        (ControllerParams, {"control_period": 0.0}, "ControllerParams.control_period"),
        (ControllerParams, {"accel_min": 1.0}, "ControllerParams.accel_min"),
    ],
)
def test_invalid_params_raise_naming_field(cls, kw, field):
    with pytest.raises(ParameterError) as ei:
        cls(**kw)
    assert ei.value.name == field
    assert field in str(ei.value)


def test_batched_params_validated_elementwise():
    VehicleParams(mass=np.array([800.0, 900.0]))
    with pytest.raises(ParameterError, match="VehicleParams.mass"):
        VehicleParams(mass=np.array([800.0, -1.0]))


def test_valid_defaults_and_pytree_roundtrip_without_revalidation():
    v = VehicleParams()
    assert v.lf + v.lr == pytest.approx(v.wheelbase)
    assert v.fz_front + v.fz_rear == pytest.approx(v.mass * v.gravity)
    leaves, tdef = jax.tree_util.tree_flatten(v)
    assert len(leaves) == 10
    # jit traces params (rebuilt from tracers without re-validation) and sees new values without retracing
    f = jax.jit(lambda p: p.mass * p.gravity)
    assert float(f(v)) == pytest.approx(850 * 9.81, rel=1e-6)
    assert float(f(v.replace(mass=1000.0))) == pytest.approx(1000 * 9.81, rel=1e-6)
    assert float(jax.vmap(f)(jax.tree_util.tree_map(lambda x: jnp.full((3,), x), v))[0]) == pytest.approx(
        850 * 9.81, rel=1e-6
    )
