"""Single-track model against closed forms (linear model, steady state, stiffness), brute force and finite
differences; batching, tracing and precision properties."""

from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import control as ctl
from jaxdrive.kernels import tire
from jaxdrive.kernels import vehicle as V

from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

VEH = VehicleParams()
TYRE = TyreParams()
G = 9.81


def np_linear(vx, veh=VEH, ty=TYRE):
    """Textbook bicycle model in [beta, r] written out in numpy, C = B C D f_z with static axle loads."""
    m, iz, lf, lr, L = veh.mass, veh.yaw_inertia, veh.lf, veh.lr, veh.wheelbase
    k = ty.B * ty.C * ty.D * m * veh.gravity / L
    cf, cr = k * lr, k * lf
    A = np.array([[-(cf + cr) / (m * vx), (lr * cr - lf * cf) / (m * vx * vx) - 1.0],
                  [(lr * cr - lf * cf) / iz, -(lf * lf * cf + lr * lr * cr) / (iz * vx)]])
    B = np.array([cf / (m * vx), lf * cf / iz])
    return A, B


@partial(jax.jit, static_argnames=("mode", "beyond_peak", "steps"))
def speed_hold(deltas, v_ref, dt, *, mode, steps, beyond_peak="literal", kp=3000.0):
    """Closed-loop runs (one per steer angle): constant steer, P-controller on torque holding V_x near v_ref.

    Returns states [n, steps, 7] and the CG lateral acceleration a_y = dV_y/dt + V_x r [n, steps]."""

    def one(delta):
        def body(x, _):
            u = jnp.stack([delta, kp * (v_ref - x[V.VX])])
            dx = V.single_track(x, u, VEH, TYRE, mode=mode, beyond_peak=beyond_peak)
            xn = V.rk4_step(x, u, dt, VEH, TYRE, mode=mode, beyond_peak=beyond_peak)
            return xn, (xn, dx[V.VY] + x[V.VX] * x[V.R])

        return jax.lax.scan(body, V.initial_state(v_ref, vehicle=VEH), None, length=steps)[1]

    return jax.vmap(one)(deltas)


@partial(jax.jit, static_argnames=("mode",))
def jac(x, u, mode):
    return jax.jacfwd(V.single_track, argnums=(0, 1))(x, u, VEH, TYRE, mode=mode)


@partial(jax.jit, static_argnames=("mode", "beyond_peak"))
def roll(x0, us, dt, mode, beyond_peak="literal"):
    return V.rollout(x0, us, dt, VEH, TYRE, mode=mode, beyond_peak=beyond_peak)


@partial(jax.jit, static_argnames=("mode",))
def roll_final_batch(x0, us, dt, mode):
    return jax.vmap(lambda x, u: V.rollout_final(x, u, dt, VEH, TYRE, mode=mode))(x0, us)


# ---------------------------------------------------------------- linearisation and stiffness


@pytest.mark.parametrize("mode", ["full", "rolling"])
def test_jacobian_at_straight_driving_equals_linear_model(mode):
    for vx in (5.0, 12.0, 30.0):
        with jax.enable_x64(True):
            x = V.initial_state(vx, vehicle=VEH)
            u = jnp.zeros(2)
            jx, ju = (np.asarray(j) for j in jac(x, u, mode))
            A, B = (np.asarray(a) for a in V.linear_model(vx, VEH, TYRE))
            f0 = np.asarray(V.single_track(x, u, VEH, TYRE, mode=mode))
        # beta = V_y / V_x at constant V_x: d beta/dt = (dV_y/dt) / V_x
        A_jac = np.array([[jx[V.VY, V.VY], jx[V.VY, V.R] / vx], [jx[V.R, V.VY] * vx, jx[V.R, V.R]]])
        B_jac = np.array([ju[V.VY, 0] / vx, ju[V.R, 0]])
        A_np, B_np = np_linear(vx)
        np.testing.assert_allclose(A_jac, A_np, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(B_jac, B_np, rtol=1e-7)
        np.testing.assert_allclose(A, A_np, rtol=1e-12)
        np.testing.assert_allclose(B, B_np, rtol=1e-12)
        # straight driving is an equilibrium and lateral/longitudinal motions decouple
        np.testing.assert_allclose(f0[:4], 0.0, atol=1e-9)
        assert abs(jx[V.VX, V.VY]) < 1e-9 and abs(jx[V.VY, V.VX]) < 1e-9


def test_wheel_speed_eigenvalue_matches_spec_stiffness_claim():
    for vx in (5.0, 10.0, 20.0):
        with jax.enable_x64(True):
            x = V.initial_state(vx, vehicle=VEH)
            jf = np.asarray(jac(x, jnp.zeros(2), "full")[0])
            jr = np.asarray(jac(x, jnp.zeros(2), "rolling")[0])
        # docs/model.md §3: lambda ~ -R_w^2 B C D f_z / (I_w V) for the wheel-speed state of eq. (25)
        claim = VEH.wheel_radius**2 * 3.9 * 5.4 * 0.7 * VEH.fz_rear / (VEH.wheel_inertia * vx)
        fastest = np.linalg.eigvals(jf[:4, :4]).real.min()
        # the claim ignores the body-mass coupling (factor 1 + I_w/(m R_w^2) = 1.0073): within 1 %
        assert fastest == pytest.approx(-claim, rel=0.01)
        if vx == 10.0:
            assert claim == pytest.approx(1.2e3, rel=0.05)
        # rolling mode keeps only the slow lateral modes (~6-30 1/s)
        assert np.abs(np.linalg.eigvals(jr[:4, :4])).max() < 35.0


# ---------------------------------------------------------------- steady-state cornering

DELTAS = np.array([0.004, 0.05, 0.15, 0.4])


@pytest.mark.parametrize(("mode", "dt", "steps"),
                         [("rolling", 0.005, 800), pytest.param("full", 0.001, 3000, marks=pytest.mark.slow)])
@pytest.mark.parametrize("beyond_peak", ["literal", "saturate"])
def test_steady_state_cornering_linear_at_small_steer_and_friction_limited(mode, dt, steps, beyond_peak):
    with jax.enable_x64(True):
        xs, a_y = (np.asarray(a) for a in speed_hold(jnp.asarray(DELTAS), 12.0, dt, mode=mode, steps=steps,
                                                      beyond_peak=beyond_peak))
    # (a) small steer: closed-form linear steady state x_ss = -A^-1 B delta, a_y = V r
    x = xs[0, -1]
    np.testing.assert_allclose(xs[0, -50:, V.R], x[V.R], rtol=1e-6)  # settled
    vx = x[V.VX]
    A, B = np_linear(vx)
    beta_ss, r_ss = -np.linalg.solve(A, B * DELTAS[0])
    assert vx * x[V.R] == pytest.approx(vx * r_ss, rel=3e-3)
    assert x[V.VY] / vx == pytest.approx(beta_ss, rel=1e-2, abs=1e-5)
    assert a_y[0, -1] == pytest.approx(vx * x[V.R], rel=1e-6)  # dV_y/dt = 0 at steady state
    # (b) at any steer the lateral acceleration never exceeds D g (|mu| <= D, f_Fz + f_Rz = m g)
    assert np.all(np.isfinite(a_y))
    assert np.abs(a_y).max() <= 0.7 * G * (1 + 1e-9)
    if beyond_peak == "saturate":
        assert np.abs(a_y[:, -1]).max() > 0.9 * 0.7 * G  # and large steer really reaches the limit


# ---------------------------------------------------------------- kinematics, energy, RK4 order


@pytest.mark.parametrize("mode", ["full", "rolling"])
def test_pure_rolling_straight_line_advances_v_t(mode):
    # the compiled rollouts of the energy test (full) and of the flat-road test (rolling); zero slip: the
    # beyond-peak choice plays no part
    dt, T = (0.001, 3000) if mode == "full" else (0.005, 1200)
    with jax.enable_x64(True):
        x0 = V.initial_state(13.0, X0=5.0, Y0=-2.0, psi0=0.3, vehicle=VEH)
        if mode == "full":
            xs = np.asarray(roll(x0, jnp.zeros((T, 2)), dt, "full", beyond_peak="saturate"))
        else:
            xs = np.asarray(_roll(x0, jnp.zeros((T, 2), jnp.float32), dt, VEH, TYRE, mode="rolling", brakes="rear",
                                  beyond_peak="saturate"))
    t = dt * np.arange(T + 1)
    np.testing.assert_allclose(xs[:, V.X], 5.0 + 13.0 * np.cos(0.3) * t, atol=1e-9)
    np.testing.assert_allclose(xs[:, V.Y], -2.0 + 13.0 * np.sin(0.3) * t, atol=1e-9)
    np.testing.assert_allclose(xs[:, V.VX], 13.0, atol=1e-10)
    np.testing.assert_allclose(xs[:, [V.VY, V.R]], 0.0, atol=1e-12)


def test_energy_never_increases_without_torque():
    # friction opposes slip velocity, so with T_R = 0 kinetic energy (body, yaw, wheel) only decreases
    dt, T = 0.0005, 3000
    with jax.enable_x64(True):
        us = jnp.stack([0.12 * jnp.sin(jnp.linspace(0, 6, T)), jnp.zeros(T)], -1)
        x0 = V.initial_state(15.0, vehicle=VEH)
        x0 = x0.at[V.OMEGA].multiply(1.05)  # start with a spinning rear wheel as well
        xs = np.asarray(roll(x0, us, dt, "full", beyond_peak="saturate"))
    e = (0.5 * VEH.mass * (xs[:, 0] ** 2 + xs[:, 1] ** 2) + 0.5 * VEH.yaw_inertia * xs[:, 2] ** 2
         + 0.5 * VEH.wheel_inertia * xs[:, 3] ** 2)
    assert np.all(np.diff(e) <= 1e-9 * e[0])
    assert e[-1] < e[0] * 0.999


@partial(jax.jit, static_argnames=("mode",))
def _steps_with_dts(x0, u, dts, mode):
    """RK4 steps with a per-step dt (trailing zeros are no-ops), so all step sizes share one compilation."""
    return jax.lax.scan(lambda x, dt: (V.rk4_step(x, u, dt, VEH, TYRE, mode=mode), None), x0, dts)[0]


@pytest.mark.parametrize(("mode", "dts", "t_end"), [("full", (0.0005, 0.00025), 0.4), ("rolling", (0.02, 0.01), 1.0)])
def test_rk4_fourth_order_convergence(mode, dts, t_end):
    with jax.enable_x64(True):
        x0 = jnp.array([10.0, 0.3, 0.2, 10.0 / VEH.wheel_radius, 0.0, 0.0, 0.0])
        u = jnp.array([0.08, 60.0])
        n_max = int(round(t_end / (dts[1] / 8)))

        def final(dt):
            n = int(round(t_end / dt))
            return np.asarray(_steps_with_dts(x0, u, jnp.concatenate([jnp.full(n, dt), jnp.zeros(n_max - n)]), mode))

        ref = final(dts[1] / 8)
        e1, e2 = (np.abs(final(dt) - ref)[:4].max() for dt in dts)
    # halving dt divides the error by 2^4 = 16 (full mode: stiff wheel mode, |lambda dt| = 0.6, still ~19)
    assert 16 / 1.4 < e1 / e2 < 16 * 1.4, (e1, e2)


# ---------------------------------------------------------------- robustness: standstill, zero slip


@partial(jax.jit, static_argnames=("mode",))
def _everything(x, u, mode):
    return (V.single_track(x, u, VEH, TYRE, mode=mode), V.tyre_forces(x, u, VEH, TYRE, mode=mode), jac(x, u, mode),
            jax.grad(lambda p, q: V.single_track(x, u, p, q, mode=mode).sum(), argnums=(0, 1))(VEH, TYRE))


@pytest.mark.parametrize("mode", ["full", "rolling"])
def test_standstill_and_zero_slip_give_finite_forces_and_gradients(mode):
    states = [np.zeros(7), [0.0, 0.0, 0.0, 3.0, 0, 0, 0], [0.05, -0.02, 0.1, 0.0, 0, 0, 0],
              [10.0, 0, 0, 10.0 / 0.311, 0, 0, 0], [-0.3, 0.0, 0.0, 0.0, 0, 0, 0]]
    for x in states:
        for u in ([0.2, 80.0], [0.0, 0.0]):
            chex.assert_tree_all_finite(_everything(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32), mode))


# ---------------------------------------------------------------- batching, tracing, determinism, precision


def _batch(n, seed=0):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    x0 = jax.vmap(lambda v: V.initial_state(v, vehicle=VEH))(jax.random.uniform(k1, (n,), minval=3.0, maxval=25.0))
    steer = 0.1 * jax.random.normal(k2, (n, 1, 1)) * jnp.sin(jnp.arange(300) * 0.02)[None, :, None]
    torque = 300.0 * jax.random.uniform(k3, (n, 1, 1), minval=-1.0) * jnp.ones((1, 300, 1))
    return x0, jnp.concatenate([steer, torque], -1)


@pytest.mark.parametrize(("mode", "dt"), [pytest.param("full", 0.001, marks=pytest.mark.slow), ("rolling", 0.005)])
def test_jit_and_jit_vmap_agree_and_batch_size_bit_identical(mode, dt):
    x0, us = _batch(64)
    b64 = np.asarray(roll_final_batch(x0, us, dt, mode))
    b7 = np.asarray(roll_final_batch(x0[:7], us[:7], dt, mode))
    assert np.all(np.isfinite(b64))
    np.testing.assert_array_equal(b7, b64[:7])  # row i of a batch of 7 == row i of a batch of 64
    single = _final_rolling if mode == "rolling" else jax.jit(lambda x, u, veh, ty: V.rollout_final(
        x, u, dt, veh, ty, mode=mode))
    one = np.stack([np.asarray(single(x0[i], us[i], VEH, TYRE)) for i in range(3)])
    # unbatched (scalar) code may round differently in the last bit (XLA:CPU scalar vs vector codegen)
    np.testing.assert_allclose(one, b64[:3], rtol=1e-5, atol=1e-5)


# one unbatched rolling run at dt 0.005 with the parameters as arguments: traced once for all the calls below
_final_rolling = jax.jit(chex.assert_max_traces(lambda x0, us, veh, ty: V.rollout_final(x0, us, 0.005, veh, ty,
                                                                                        mode="rolling"), n=1))


def test_no_retrace_when_only_values_change():
    f = _final_rolling
    x0, us = _batch(4)
    f(x0[0], us[0], VEH, TYRE)
    f(x0[1], us[1] * 0.5, VEH, TYRE)
    f(x0[2], us[2], VEH.replace(mass=990.0, yaw_inertia=1700.0), TyreParams(B=4.2, C=1.9, D=1.0, E=0.3))
    chex.clear_trace_counter()


# full: make test-all (the rolling level keeps the claim in make test)
@pytest.mark.parametrize(("mode", "dt"), [pytest.param("full", 0.001, marks=pytest.mark.slow), ("rolling", 0.005)])
def test_float32_and_float64_agree(mode, dt):
    x0, us = _batch(7)
    r32 = np.asarray(roll_final_batch(x0, us, dt, mode))
    with jax.enable_x64(True):
        r64 = np.asarray(roll_final_batch(jnp.asarray(np.asarray(x0), jnp.float64),
                                          jnp.asarray(np.asarray(us), jnp.float64), dt, mode))
    assert r32.dtype == np.float32 and r64.dtype == np.float64
    # stated tolerance after 300 steps: 1e-4 relative on velocities / wheel speed, 1e-3 m on position
    assert np.abs(r32[:, :4] - r64[:, :4]).max() / np.abs(r64[:, :4]).max() < 1e-4
    assert np.abs(r32[:, 4:6] - r64[:, 4:6]).max() < 1e-3


def test_vmap_over_params_matches_individual_runs():
    masses = np.array([700.0, 850.0, 1200.0])
    ds = np.array([0.5, 0.7, 0.9])
    x0, us = _batch(1, seed=2)
    run = jax.jit(jax.vmap(lambda veh, ty: V.rollout_final(x0[0], us[0], 0.005, veh, ty, mode="rolling")))
    stack = lambda p, **kw: jax.tree_util.tree_map(lambda a: jnp.full((3,), a), p).replace(**kw)
    batched = np.asarray(run(stack(VEH, mass=masses), stack(TYRE, D=ds)))
    for i in range(3):  # the same compiled function with every row set to parameter set i
        one = np.asarray(run(stack(VEH, mass=np.full(3, masses[i])), stack(TYRE, D=np.full(3, ds[i]))))
        np.testing.assert_array_equal(one, np.broadcast_to(one[0], one.shape))
        np.testing.assert_array_equal(batched[i], one[0])
    # and an unbatched run (the jit-and-vmap test's, parameters as arguments) agrees to float32 rounding
    single = np.asarray(_final_rolling(x0[0], us[0], VEH.replace(mass=1200.0), TYRE.replace(D=0.9)))
    np.testing.assert_allclose(batched[2], single, rtol=2e-5, atol=2e-5)
    assert len({round(float(b), 4) for b in batched[:, V.Y]}) == 3  # the params really differ per row


@pytest.mark.parametrize(("mode", "dt", "fields"),
                         [pytest.param("rolling", 0.005, ("mass", "D"), marks=pytest.mark.slow),
                          pytest.param("full", 0.001, ("yaw_inertia", "C"), marks=pytest.mark.slow)])
def test_rollout_gradient_wrt_params_matches_central_differences(mode, dt, fields):
    with jax.enable_x64(True):
        steps = 200
        t = jnp.arange(steps) * dt
        us = jnp.stack([0.08 * jnp.sin(3.0 * t), 150.0 * jnp.ones(steps)], -1)
        x0 = V.initial_state(14.0, vehicle=VEH)
        owner = lambda f: TYRE if f in TyreParams._data_fields else VEH

        @jax.jit
        @jax.value_and_grad
        def loss(p):  # params rebuilt as pytrees with leaves p (no validation of tracers)
            veh, ty = VEH, TYRE
            for f, v in zip(fields, p):
                veh = _with(veh, f, v) if owner(f) is VEH else veh
                ty = _with(ty, f, v) if owner(f) is TYRE else ty
            return _obj(V.rollout_final(x0, us, dt, veh, ty, mode=mode))

        p0 = jnp.array([float(getattr(owner(f), f)) for f in fields])
        g = np.asarray(loss(p0)[1])
        assert np.all(np.isfinite(g))
        for i in range(len(fields)):
            h = 1e-4 * float(p0[i])
            e = jnp.zeros(len(fields)).at[i].set(h)
            fd = (float(loss(p0 + e)[0]) - float(loss(p0 - e)[0])) / (2 * h)
            assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-9), fields[i]


def _obj(xT):
    return xT[V.Y] + 3.0 * xT[V.PSI] + 0.1 * xT[V.VX]


def _with(params, name, value):
    leaves, treedef = jax.tree_util.tree_flatten(params)
    names = type(params)._data_fields
    leaves = [value if n == name else leaf for n, leaf in zip(names, leaves)]
    return jax.tree_util.tree_unflatten(treedef, leaves)


# ------------------------------------------------------- braking, road friction, kinematic level

_roll = jax.jit(V.rollout, static_argnames=("mode", "beyond_peak", "load_transfer", "brakes"))


# The braking tests share one compiled rollout per (mode, brakes): two road frictions, 20 s at the mode's dt.
T_BRAKE = 20.0


@partial(jax.jit, static_argnames=("mode", "brakes"))
def _friction_pair(v0, us, dt, mus, mode, brakes):
    """Rollouts from straight driving at v0 under inputs us, one per road friction mu in mus (vmapped)."""
    x0 = V.initial_state(v0, vehicle=VEH)
    return jax.vmap(lambda m: V.rollout(x0, us, dt, VEH, TYRE.replace(mu_scale=m / TYRE.D), mode=mode,
                                        brakes=brakes))(mus)


def _pair(v0, us, dt, mus, mode, brakes):
    assert len(mus) == 2 and us.shape[0] == int(round(T_BRAKE / dt))
    with jax.enable_x64(True):
        # float32 inputs (not weak-typed): every caller hits the same compiled program
        return np.asarray(_friction_pair(v0, jnp.asarray(us).astype(jnp.float32), dt, jnp.asarray(mus, jnp.float64),
                                         mode, brakes))


def _brake_run(v0, mus, dt, mode, brakes, t_react=1.0, torque=-6000.0):
    """Coast (T_R = 0) for the reaction time, then a brake torque beyond the friction limit, T_BRAKE s."""
    n, n_r = int(round(T_BRAKE / dt)), int(round(t_react / dt))
    return _pair(v0, jnp.zeros((n, 2)).at[n_r:, 1].set(torque), dt, mus, mode, brakes)


@pytest.mark.parametrize(("mode", "dt"), [("rolling", 0.01), ("kinematic", 0.05),
                                          pytest.param("full", 0.0005, marks=pytest.mark.slow)])
def test_stopping_distance_both_axles_equals_closed_form_to_0_01pct(mode, dt):
    v0, t_r, mus = 30.0, 1.0, np.array([0.9, 0.4])
    xs = _brake_run(v0, mus, dt, mode, "both", t_react=t_r)
    want = v0 * t_r + v0**2 / (2 * mus * G)  # reaction distance + v^2 / (2 mu g)
    np.testing.assert_array_equal(xs[:, -1, V.VX], 0.0)
    if mode == "full":  # README limitation: the full level's ABS path stops 5.5-6.6% beyond v^2/(2 mu g)
        brake = (xs[:, -1, V.X] - v0 * t_r) / (want - v0 * t_r)
        assert np.all((brake > 1.0) & (brake < 1.07)), brake
    else:
        np.testing.assert_allclose(xs[:, -1, V.X], want, rtol=1e-4)  # the stated 0.01% (measured error 3e-7)
    if mode == "rolling":  # the paper's rear-only model stops much later (decel capped near mu g l_f/(L + h mu))
        rear = _brake_run(v0, mus, dt, mode, "rear", t_react=t_r)
        assert np.all((rear[:, -1, V.X] > 1.2 * want) | (rear[:, -1, V.VX] > 0))


@pytest.mark.parametrize(("mode", "dt"), [("rolling", 0.01), pytest.param("full", 0.0005, marks=pytest.mark.slow),
                                          ("kinematic", 0.05)])
@pytest.mark.parametrize("brakes", ["rear", "both"])
@pytest.mark.parametrize("row", [0, 1])  # mu 0.7, 0.9
def test_no_reversing_20s_braking_from_30(mode, dt, brakes, row):
    xs = _brake_run(30.0, (0.7, 0.9), dt, mode, brakes, t_react=0.0, torque=-8000.0)[row]
    assert np.all(np.isfinite(xs))
    assert np.all(xs[:, V.VX] >= 0.0) and xs[-1, V.VX] == 0.0
    assert np.all(xs[:, V.OMEGA] >= 0.0)
    assert np.all(np.diff(xs[:, V.X]) >= -1e-3)  # never moves backwards (by more than one step's rounding)
    stopped = np.argmax(xs[:, V.VX] == 0.0)
    assert stopped * dt < 15.0
    np.testing.assert_array_equal(xs[stopped + 1:, V.X], xs[stopped + 1, V.X])  # stays where it stopped


@pytest.mark.parametrize(("mode", "dt"), [("rolling", 0.005), ("kinematic", 0.05)])
def test_no_speed_gain_without_torque_on_flat_road(mode, dt, brakes="rear"):  # T_R = 0: "both" is the same model
    n = int(6.0 / dt)
    t = jnp.arange(n) * dt
    us = jnp.stack([0.1 * jnp.sin(1.7 * t) * jnp.cos(0.3 * t), jnp.zeros(n)], -1)
    with jax.enable_x64(True):
        # "saturate": eq. (7) "literal" turns negative past s = 0.1686, where friction would feed energy in
        xs = np.asarray(_roll(V.initial_state(20.0, vehicle=VEH), us, dt, VEH, TYRE, mode=mode, brakes=brakes,
                              beyond_peak="saturate"))
    if mode == "kinematic":  # no tyre slip: V_x exactly constant
        np.testing.assert_array_equal(xs[:, V.VX], 20.0)
    else:  # kinetic energy (body + yaw) never increases: tyre forces oppose slip
        e = 0.5 * VEH.mass * (xs[:, 0] ** 2 + xs[:, 1] ** 2) + 0.5 * VEH.yaw_inertia * xs[:, 2] ** 2
        assert np.all(np.diff(e) <= 1e-9 * e[0]) and e[-1] < e[0]


@pytest.mark.parametrize("delta", [0.02, 0.1, -0.25])
def test_kinematic_level_equals_closed_form_circular_motion(delta):
    v, dt, n = 15.0, 0.01, 1000
    L, lr = VEH.wheelbase, VEH.lr
    with jax.enable_x64(True):
        x0 = V.initial_state(v, X0=3.0, Y0=-1.0, psi0=0.4, vehicle=VEH)
        xs = np.asarray(_roll(x0, jnp.tile(jnp.array([delta, 0.0]), (n, 1)), dt, VEH, TYRE, mode="kinematic"))
    t = dt * np.arange(n + 1)
    # KS model at the CG: yaw rate v tan(delta) / L, side slip beta = atan(l_r tan(delta) / L), speed v / cos beta
    r = v * np.tan(delta) / L
    beta = np.arctan(lr * np.tan(delta) / L)
    R = v / np.cos(beta) / r
    psi = 0.4 + r * t
    np.testing.assert_allclose(xs[:, V.PSI], psi, atol=1e-9)
    np.testing.assert_allclose(xs[:, V.X], 3.0 + R * (np.sin(psi + beta) - np.sin(0.4 + beta)), atol=1e-6)
    np.testing.assert_allclose(xs[:, V.Y], -1.0 - R * (np.cos(psi + beta) - np.cos(0.4 + beta)), atol=1e-6)
    np.testing.assert_allclose(xs[1:, V.R], r, rtol=1e-12)
    np.testing.assert_allclose(xs[1:, V.VY], lr * r, rtol=1e-12)


@pytest.mark.parametrize("mu", [None, 0.45])
def test_default_braking_is_rear_only_at_the_closed_form_limit(mu):
    """Default brakes: the paper's rear wheel alone, saturated at eq. (30b) at beta = 0, i.e. a deceleration of
    g l_f mu* / (L + h mu*) (3.746 m/s^2 for Table II's D = 0.7: "about 3.7 m/s^2"), written out from
    docs/model.md §3/§5; mu=None is the paper's tyre (mu_scale 1, mu* = D)."""
    dt, v0 = 0.01, 20.0
    mu_star = TYRE.D if mu is None else mu
    decel = G * VEH.lf * mu_star / (VEH.wheelbase + VEH.cg_height * mu_star)
    if mu is None:
        assert decel == pytest.approx(3.746, abs=5e-4)
    # far beyond the friction limit; mu_scale = mu* / D, 1 for the paper's tyre (a traced 1: the same forces,
    # test_road_friction_scales_tyre_and_controller_bounds); row 1 is a second road friction
    row, mus = (0, (mu_star, 0.9)) if mu is None else (1, (TYRE.D, mu_star))
    xs = _brake_run(v0, mus, dt, "rolling", "rear", t_react=0.0)[row]
    t = dt * np.arange(len(xs))
    moving = v0 - decel * t > 0.5
    np.testing.assert_allclose(xs[moving, V.VX], (v0 - decel * t)[moving], rtol=1e-9, atol=1e-9)
    # "both" changes only braking: with a driving torque it is the rear-only model
    t = jnp.arange(int(round(T_BRAKE / dt))) * dt
    up = jnp.stack([0.1 * jnp.sin(2 * t), jnp.abs(300.0 * jnp.cos(1.3 * t) - 100)], -1)
    np.testing.assert_allclose(_pair(15.0, up, dt, mus, "rolling", "both"), _pair(15.0, up, dt, mus, "rolling", "rear"),
                               rtol=1e-6, atol=1e-6)


def _np_brake_brute(f_cmd, mu, veh, phi, n=20001):
    """Brute force: the total |F| = min(|f_cmd|, mu m g) (loads from F, eq. (27)) and, on a grid of front
    forces within both axles' friction limits, the one closest to the nominal share phi F."""
    m_g, L, h = veh.mass * veh.gravity, veh.wheelbase, veh.cg_height
    F = max(f_cmd, -mu * m_g)
    f_fz, f_rz = (m_g * veh.lr - h * F) / L, (m_g * veh.lf + h * F) / L
    grid, tol = np.linspace(F, 0.0, n), abs(F) / (n - 1)
    ok = (grid >= -mu * f_fz - tol) & (F - grid >= -mu * f_rz - tol)
    cand = grid[ok]
    return F, cand[np.argmin(np.abs(cand - phi * F))], tol


@pytest.mark.parametrize("phi", [0.0, 0.3, 0.65, 1.0])
@pytest.mark.parametrize("mu", [0.2, 0.9, 1.4])
def test_brake_split_reaches_the_command_up_to_mu_m_g_each_axle_within_its_limit(phi, mu):
    # ideal ABS + EBD: the commanded force is reached up to mu m g whatever the nominal split; each axle stays
    # within mu x its load (with transfer); the front share is the feasible one nearest brake_front
    with jax.enable_x64(True):
        veh = VEH.replace(brake_front=phi)
        m_g, L, h = veh.mass * G, veh.wheelbase, veh.cg_height
        for f_cmd in (-100.0, -2000.0, -5000.0, -9000.0, -1e6):
            f_fx, f_rx, F = (float(x) for x in V.brake_split(jnp.asarray(f_cmd), veh, mu))
            F_b, f_fx_b, step = _np_brake_brute(f_cmd, mu, veh, phi)
            assert F == pytest.approx(F_b, rel=1e-12)
            assert f_fx == pytest.approx(f_fx_b, abs=2 * step + 1e-9)
            assert f_fx + f_rx == pytest.approx(F, rel=1e-12)
            f_fz, f_rz = (m_g * veh.lr - h * F) / L, (m_g * veh.lf + h * F) / L
            assert f_fx >= -mu * f_fz * (1 + 1e-9) and f_rx >= -mu * f_rz * (1 + 1e-9)
        assert float(V.brake_split(jnp.asarray(-1e6), veh, mu)[2]) == pytest.approx(-mu * m_g)


def test_road_friction_scales_tyre_and_controller_bounds():
    s = jnp.linspace(0.0, 0.5, 11)
    one = jax.jit(tire.magic_formula)(s, TYRE.replace(mu_scale=jnp.asarray(1.0)))  # a traced mu_scale = 1: the paper
    np.testing.assert_array_equal(np.asarray(one), np.asarray(jax.jit(tire.magic_formula)(s, TYRE)))
    half = TYRE.replace(mu_scale=0.5)
    np.testing.assert_allclose(np.asarray(tire.magic_formula(s, half)), 0.5 * np.asarray(tire.magic_formula(s, TYRE)),
                               rtol=1e-6)
    b = jnp.linspace(-0.1, 0.1, 5)  # eq. (30) with mu* = D mu_scale is eq. (30) of a tyre with D' = D mu_scale
    for got, want in zip(tire.rear_force_bounds(b, VEH, half), tire.rear_force_bounds(b, VEH, TYRE.replace(D=0.35))):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
    ctrl = ControllerParams()
    lo, hi = ctl.accel_bounds(0.0, VEH, half, ctrl, brakes="both")
    assert float(lo) == pytest.approx(-0.35 * G) and float(hi) == pytest.approx(float(ctl.accel_bounds(
        0.0, VEH, half, ctrl)[1]))
    assert float(ctl.accel_bounds(0.0, VEH, TYRE.replace(mu_scale=1.5), ctrl, brakes="both")[0]) == pytest.approx(
        -1.05 * G)
    assert float(ctl.accel_bounds(0.0, VEH, TYRE.replace(mu_scale=2.5), ctrl, brakes="both")[0]) == ctrl.accel_min
