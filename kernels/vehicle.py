"""Nonlinear single-track vehicle (5a)-(5c) with rear-wheel drive and wheel dynamics (25), a kinematic
bicycle, the linear model (9a)-(9b), RK4 and a lax.scan rollout. Pure JAX: write for one vehicle, batch
with vmap.

State x = [V_x, V_y, r, omega, X, Y, psi] (body velocities at the CG [m/s], yaw rate [rad/s], rear wheel
speed [rad/s], global pose). Input u = [delta, T_R] (front steer [rad], wheel torque [N m]; T_R < 0 brakes).
Domain: |delta| < pi/2, finite T_R, V_x >= 0 (standstill included), |V_y|, |r| finite.

Fidelity ladder (static ``mode``), docs/model.md §3:
- "full": omega is a state, eq. (25). Stiff: |lambda| ~ R_w^2 B C D f_z/(I_w V) ~ 1.2e3 1/s at 10 m/s,
  so RK4 needs dt <~ 2 ms at 10 m/s (less at low speed).
- "rolling": zero-slip rolling V_x = omega R_w (Section V-A); the rear longitudinal force is the torque
  command mapped through eq. (26), f = T_R/(R_w + I_w/(m R_w)), saturated to the bounds of eq. (30);
  omega tracks V_x/R_w. Only the lateral modes (~15-20 1/s) remain: 5-10 ms steps are stable.
- "kinematic": kinematic bicycle at the CG (no tyre slip; CommonRoad's KS model / highway-env's level):
  r = V_x tan(delta)/L, V_y = l_r r, dV_x/dt = f/m with f the rolling-mode longitudinal force at beta = 0.
  V_y, r and omega are algebraic: rk4_soa sets them from V_x and delta after each step. Valid for low lateral
  acceleration (|a_y| << mu g); any dt for which the policy's zero-order hold is acceptable (e.g. 0.1 s).

Braking (static ``brakes``): "rear" (default, the paper's model: the rear wheel alone, eq. (30) bounds) or
"both": a braking command T_R < 0 is a total brake force f = T_R/(R_w + I_w/(m R_w)) split front/rear by
VehicleParams.brake_front, each axle held at its friction limit mu* f_z (ideal ABS) with longitudinal load
transfer and the surplus of a saturated axle moved to the other (EBD, brake_split), so every deceleration up
to mu* g is reached as commanded (mu* = D mu_scale, tire.peak_mu); a straight-line limit
(lateral slip does not reduce it, unlike eq. (30)). Driving (T_R >= 0) is rear-wheel drive in both. In "full"
mode the front axle force is the ABS-ideal one (no front wheel state) and the rear brake torque is held below
ABS_MARGIN of the peak force.

No reversing (rk4_soa): a vehicle at rest (V_x <= 0) under a braking command is held by its brakes (the
command acting over the step is zero), and after a step under braking V_x, omega are clamped >= 0, so a
braking vehicle stops and stays stopped. Both are no-ops while V_x > 0 (the default path is bit-identical to
the paper model there). With brakes="both" and in "kinematic" mode the derivatives also hold V_x (omega)
at standstill. single_track alone (derivatives for another integrator) has no step clamp: integrate with
rk4_step / rk4_soa / rollout for standstill.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import batching, tire, trig

VX, VY, R, OMEGA, X, Y, PSI = range(7)
STATE_DIM = 7
MODES = ("full", "rolling", "kinematic")
BRAKES = ("rear", "both")
ABS_MARGIN = 0.9  # "full" mode, brakes="both": rear brake torque <= 0.9 mu* f_Rz R_w (ideal ABS, no lock)


class Forces(NamedTuple):
    """Tyre forces and loads at one instant (for diagnostics and tests)."""

    f_fy: jax.Array
    f_rx: jax.Array
    f_ry: jax.Array
    f_fz: jax.Array
    f_rz: jax.Array
    f_fx: jax.Array | float = 0.0  # front longitudinal (braking) force, wheel frame (brakes="both")


def initial_state(v_x, X0=0.0, Y0=0.0, psi0=0.0, vehicle=None, wheel_radius=None):
    """Straight-driving state at speed v_x with rolling rear wheel omega = V_x / R_w."""
    rw = wheel_radius if wheel_radius is not None else vehicle.wheel_radius
    v_x = jnp.asarray(v_x, dtype=jnp.result_type(float))
    z = jnp.zeros_like(v_x)
    return jnp.stack([v_x, z, z, v_x / rw, z + X0, z + Y0, z + psi0])


class ModelConstants(NamedTuple):
    """Parameter-derived constants of the model, computed once per RK4 step or rollout (not per evaluation)."""

    s_star: jax.Array | None  # peak slip of eq. (7) (rolling mode / "saturate"), else None
    inv_mass: jax.Array  # 1 / m
    inv_yaw_inertia: jax.Array  # 1 / I_z
    m_g: jax.Array  # m g
    m_g_lf: jax.Array  # m g l_f
    kin_bounds: tuple | None = None  # (f_upper, f_lower) of eq. (30) at beta = 0 (kinematic mode)


class InputTerms(NamedTuple):
    """Input-derived terms held over an RK4 step (zero-order hold): cos/sin of the steer angle, torque."""

    cos_delta: jax.Array
    sin_delta: jax.Array
    torque: jax.Array
    f_cmd: jax.Array  # T_R / (R_w + I_w / (m R_w)), eq. (26) inverted (rolling mode)


def model_constants(vehicle, tyre, *, mode="full", beyond_peak="literal"):
    """ModelConstants of (vehicle, tyre): s* of eq. (7) only where eq. (30) or "saturate" needs it."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    need = mode in ("rolling", "kinematic") or beyond_peak == "saturate"
    m_g = vehicle.mass * vehicle.gravity
    s_star = tire.peak_slip(tyre) if need else None
    kin = tire.rear_force_bounds_tan(0.0, vehicle, tyre, s_star) if mode == "kinematic" else None
    return ModelConstants(s_star, 1.0 / vehicle.mass, 1.0 / vehicle.yaw_inertia, m_g, m_g * vehicle.lf, kin)


def peak_slip_of(mc: ModelConstants, tyre):
    """Eq. (30)'s s*: the model constants' copy where they hold one, else tire.peak_slip(tyre)."""
    return mc.s_star if mc.s_star is not None else tire.peak_slip(tyre)


def _check(mode, brakes):
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if brakes not in BRAKES:
        raise ValueError(f"brakes must be one of {BRAKES}, got {brakes!r}")


def input_terms(u, vehicle):
    """InputTerms of u = [delta, T_R]."""
    delta, torque = u[0], u[1]
    scale = 1.0 / (vehicle.wheel_radius + vehicle.wheel_inertia / (vehicle.mass * vehicle.wheel_radius))
    cd, sd = trig.sincos(delta)
    return InputTerms(cd, sd, torque, torque * scale)


def split_state(x):
    """State vector [..., 7] -> tuple of its 7 components (structure-of-arrays form used by the integrators)."""
    return tuple(x[..., i] for i in range(STATE_DIM))


def stack_state(s):
    """Inverse of split_state: tuple of 7 components -> state vector [..., 7]."""
    return jnp.stack(s, axis=-1)


def _lateral_force(s_y, f_z, tyre, beyond_peak, s_star):
    """Pure lateral force of eq. (8) with s_x = 0: -(s_y / s) mu(s) f_z."""
    s = jnp.sqrt(s_y * s_y + tire.SLIP_EPS**2)
    mu = tire.magic_formula(s, tyre, beyond_peak, s_star)
    return (-mu * f_z / s) * s_y


def brake_split(f_cmd, vehicle, mu, load_transfer=True):
    """Both-axle braking of a total brake force command f_cmd < 0: (f_Fx, f_Rx, F = f_Fx + f_Rx).

    Ideal ABS with electronic brake-force distribution: the total F = max(f_cmd, -mu m g) is split
    brake_front F, (1 - brake_front) F, and an axle's share beyond its friction limit -mu f_z goes to the
    other axle, loads with longitudinal transfer f_Fz = (m g l_r - h F)/L, f_Rz = (m g l_f + h F)/L (eq. (27)
    with the total force). The limits sum to mu m g >= |F|, so |F| = min(|f_cmd|, mu m g) is always reached:
    f_Fx = clip(phi F, -mu f_Fz, F + mu f_Rz). Domain: f_cmd <= 0, mu in (0, 2], h mu < L."""
    phi, m_g, L = vehicle.brake_front, vehicle.mass * vehicle.gravity, vehicle.wheelbase
    F = jnp.maximum(f_cmd, -mu * m_g)
    f_fz = (m_g * vehicle.lr - vehicle.cg_height * F) / L if load_transfer else vehicle.fz_front + 0.0 * F
    f_rz = m_g - f_fz
    f_fx = jnp.minimum(jnp.maximum(phi * F, -mu * f_fz), F + mu * f_rz)
    return f_fx, F - f_fx, F


def forces_soa(s, ui, mc, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
               brakes="rear"):
    """Forces of eqs. (6)-(8) (+ (27)) from split state s, InputTerms ui and ModelConstants mc.

    Kinematic mode: only the longitudinal force (f_Rx, f_Fx) and static loads; lateral forces are 0."""
    vx, vy, r, omega = s[VX], s[VY], s[R], s[OMEGA]
    v_ry = vy - vehicle.lr * r
    both = brakes == "both"
    if mode == "kinematic":
        f_up, f_lo = mc.kin_bounds
        f_rx, f_fx = jnp.clip(ui.f_cmd, f_lo, f_up), 0.0
        if both:
            fb_f, fb_r, _ = brake_split(ui.f_cmd, vehicle, tire.peak_mu(tyre), load_transfer)
            braking = ui.f_cmd < 0
            f_rx, f_fx = jnp.where(braking, fb_r, f_rx), jnp.where(braking, fb_f, 0.0)
        z = 0.0 * vx
        return Forces(z, f_rx, z, vehicle.fz_front + z, vehicle.fz_rear + z, f_fx)
    f_fx = 0.0
    if mode == "full":
        wr = omega * vehicle.wheel_radius
        inv = 1.0 / jnp.maximum(wr, tire.SPEED_EPS)  # eq. (6), one division for both slips
        s_x, s_y = (vx - wr) * inv, v_ry * inv
        sc = tire.combined_slip(s_x, s_y)
        k = -tire.magic_formula(sc, tyre, beyond_peak, mc.s_star) / sc
        mu_rx = k * s_x
        if both:  # front ABS force: max(phi f, saturated fixed point of f = -mu (m g - f_Rz(f)))
            mu = tire.peak_mu(tyre)
            if load_transfer:
                den = vehicle.wheelbase - vehicle.cg_height * mu_rx
                f_sat = -mu * mc.m_g * (den - vehicle.lf) / (den - vehicle.cg_height * mu)
            else:
                f_sat = -mu * vehicle.fz_front
            f_fx = jnp.where(ui.f_cmd < 0, jnp.maximum(vehicle.brake_front * ui.f_cmd, f_sat), 0.0)
            f_rz = (mc.m_g_lf + vehicle.cg_height * f_fx) / den if load_transfer else vehicle.fz_rear + 0.0 * vx
        else:
            f_rz = mc.m_g_lf / (vehicle.wheelbase - vehicle.cg_height * mu_rx) if load_transfer \
                else vehicle.fz_rear + 0.0 * vx
        f_rx = mu_rx * f_rz
        f_ry = k * s_y * f_rz
        if both:  # a braked wheel never pushes forward (eq. (7) "literal" turns negative past the peak slip)
            f_rx = jnp.where(ui.f_cmd < 0, jnp.minimum(f_rx, 0.0), f_rx)
    else:
        inv = 1.0 / jnp.maximum(vx, tire.SPEED_EPS)
        f_rx = tire.clip_rear_force(ui.f_cmd, vy * inv, vehicle, tyre, mc.s_star)  # (30), tan(beta) = V_y / V_x
        f_long = f_rx
        if both:
            fb_f, fb_r, fb = brake_split(ui.f_cmd, vehicle, tire.peak_mu(tyre), load_transfer)
            braking = ui.f_cmd < 0
            f_rx, f_fx, f_long = jnp.where(braking, fb_r, f_rx), jnp.where(braking, fb_f, 0.0), \
                jnp.where(braking, fb, f_rx)
        f_rz = (mc.m_g_lf + vehicle.cg_height * f_long) / vehicle.wheelbase if load_transfer \
            else vehicle.fz_rear + 0.0 * vx
        f_ry = _lateral_force(v_ry * inv, f_rz, tyre, beyond_peak, mc.s_star)
    f_fz = mc.m_g - f_rz
    v_lat = vy + vehicle.lf * r
    v_fx = vx * ui.cos_delta + v_lat * ui.sin_delta  # wheel-frame velocity of the front axle
    v_fy = -vx * ui.sin_delta + v_lat * ui.cos_delta
    f_fy = _lateral_force(v_fy / jnp.maximum(v_fx, tire.SPEED_EPS), f_fz, tyre, beyond_peak, mc.s_star)
    return Forces(f_fy, f_rx, f_ry, f_fz, f_rz, f_fx)


def kinematic_lateral(vx, ui, vehicle):
    """(V_y, r) of the kinematic bicycle at the CG: r = V_x tan(delta) / L, V_y = l_r r."""
    r = vx * (ui.sin_delta / ui.cos_delta) / vehicle.wheelbase
    return vehicle.lr * r, r


def derivatives(s, ui, mc, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
                heading_trig=None,
                brakes="rear"):
    """single_track on the split state: tuple of the 7 derivatives of eqs. (5a)-(5c), (25) and the pose.

    heading_trig: (cos psi, sin psi) if already known (rk4_soa rotates them between stages)."""
    _check(mode, brakes)
    f = forces_soa(s, ui, mc, vehicle, tyre, mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer,
                   brakes=brakes)
    vx, vy, r, psi = s[VX], s[VY], s[R], s[PSI]
    c, sn = ui.cos_delta, ui.sin_delta
    braking = ui.torque < 0
    cp, sp = trig.sincos(psi) if heading_trig is None else heading_trig
    if mode == "kinematic":
        dvx = (f.f_rx + f.f_fx * c) * mc.inv_mass
        dvx = jnp.where(braking & (vx <= 0), jnp.maximum(dvx, 0.0), dvx)  # held at standstill
        vx = jnp.where(braking, jnp.maximum(vx, 0.0), vx)  # an RK4 stage past standstill does not back up
        vy, r = kinematic_lateral(vx, ui, vehicle)  # the pose moves with the algebraic V_y, r
        tan_l = (sn / c) / vehicle.wheelbase
        return (dvx, vehicle.lr * tan_l * dvx, tan_l * dvx, dvx / vehicle.wheel_radius, vx * cp - vy * sp,
                vx * sp + vy * cp, r)
    if brakes == "both":  # (5a)-(5c) with the front braking force f_Fx
        f_fx_x, f_fx_y = f.f_fx * c, f.f_fx * sn
        dvx = (f.f_rx + f_fx_x - f.f_fy * sn) * mc.inv_mass + vy * r  # (5a)
        dvy = (f_fx_y + f.f_fy * c + f.f_ry) * mc.inv_mass - vx * r  # (5b)
        dr = ((f_fx_y + f.f_fy * c) * vehicle.lf - f.f_ry * vehicle.lr) * mc.inv_yaw_inertia  # (5c)
    else:
        dvx = (f.f_rx - f.f_fy * sn) * mc.inv_mass + vy * r  # (5a), f_Fx = 0
        dvy = (f.f_fy * c + f.f_ry) * mc.inv_mass - vx * r  # (5b)
        dr = (f.f_fy * c * vehicle.lf - f.f_ry * vehicle.lr) * mc.inv_yaw_inertia  # (5c)
    if brakes == "both":  # (the default path leaves standstill to rk4_soa's clamp: its graph stays as before)
        dvx = jnp.where(braking & (vx <= 0), jnp.maximum(dvx, 0.0), dvx)  # held at standstill
    if mode == "full":
        if brakes == "both":  # rear share, ABS-limited below the peak force so the rear wheel does not lock
            t_abs = -ABS_MARGIN * tire.peak_mu(tyre) * f.f_rz * vehicle.wheel_radius
            torque = jnp.where(braking, jnp.maximum((1.0 - vehicle.brake_front) * ui.torque, t_abs), ui.torque)
        else:
            torque = ui.torque
        domega = (torque - f.f_rx * vehicle.wheel_radius) / vehicle.wheel_inertia  # (25)
        if brakes == "both":
            domega = jnp.where(braking & (s[OMEGA] <= 0), jnp.maximum(domega, 0.0), domega)  # locked, no spin-back
    else:
        domega = dvx / vehicle.wheel_radius
    return (dvx, dvy, dr, domega, vx * cp - vy * sp, vx * sp + vy * cp, r)


def _hold_input(s, ui):
    """A vehicle at rest (V_x <= 0) under a braking command is held by its brakes: the command acting on it
    over the step is zero force / torque (at rest with no slip nothing moves it), so it stays where it is."""
    held = (ui.torque < 0) & (s[VX] <= 0)
    return ui._replace(torque=jnp.where(held, 0.0, ui.torque), f_cmd=jnp.where(held, 0.0, ui.f_cmd))


def _stop_clamp(s, ui, vehicle, mode):
    """After a step under a braking command: V_x, omega >= 0 (a vehicle reaching V_x < 0 within the step ends
    it at rest; a no-op while V_x, omega > 0). Kinematic mode: V_y, r, omega set from V_x and delta."""
    braking = ui.torque < 0
    vx = jnp.where(braking, jnp.maximum(s[VX], 0.0), s[VX])
    om = jnp.where(braking, jnp.maximum(s[OMEGA], 0.0), s[OMEGA])
    if mode == "kinematic":
        vy, r = kinematic_lateral(vx, ui, vehicle)
        return (vx, vy, r, vx / vehicle.wheel_radius) + tuple(s[4:])
    return (vx, s[VY], s[R], om) + tuple(s[4:])


hold_input, stop_clamp = _hold_input, _stop_clamp  # public for the RK4 adjoint (kernels/rk4_adjoint.py)


def _cos_sin_small(d):
    """(cos d, sin d) by Taylor polynomials to d^8 / d^9: truncation error < |d|^10 / 10! (< 3e-10 for |d| <= 0.5,
    < 3e-17 for |d| <= 0.1; an RK4 stage turns the heading by |d| = h |r|, h <= dt)."""
    z = d * d
    c = 1.0 - 0.5 * z * (1.0 - z / 12.0 * (1.0 - z / 30.0 * (1.0 - z / 56.0)))
    sn = d * (1.0 - z / 6.0 * (1.0 - z / 20.0 * (1.0 - z / 42.0 * (1.0 - z / 72.0))))
    return c, sn


def _rk4_stage(s, k, h, ui, mc, heading_trig, vehicle, tyre, kw):
    """Derivatives at the RK4 stage s + h k; heading_trig = (cos, sin) of psi of s, rotated by the small angle
    h k[psi] for the stage heading."""
    c0, s0 = heading_trig
    cd, sd = _cos_sin_small(h * k[PSI])
    st = tuple(ai + h * ki for ai, ki in zip(s, k))
    return derivatives(st, ui, mc, vehicle, tyre, heading_trig=(c0 * cd - s0 * sd, s0 * cd + c0 * sd), **kw)


def rk4_soa(s, ui, mc, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True, k1=None,
            brakes="rear"):
    """One RK4 step on the split state (inputs and constants shared by the 4 stages; k1 if already known).

    cos/sin of the stage headings psi + h k[psi] are those of psi rotated by the small angle h k[psi] (one
    cos/sin pair per step instead of four). Ends with the standstill clamp (module docstring)."""
    _check(mode, brakes)
    kw = dict(mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer, brakes=brakes)
    ui_cmd, ui = ui, _hold_input(s, ui)
    c0, s0 = trig.sincos(s[PSI])

    def stage(h, k):
        return _rk4_stage(s, k, h, ui, mc, (c0, s0), vehicle, tyre, kw)

    k1 = derivatives(s, ui, mc, vehicle, tyre, heading_trig=(c0, s0), **kw) if k1 is None else k1
    k2 = stage(0.5 * dt, k1)
    k3 = stage(0.5 * dt, k2)
    k4 = stage(dt, k3)
    out = tuple(a + (dt / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4))
    return _stop_clamp(out, ui_cmd, vehicle, mode)


def rk4_scan(s, ui, mc, dt, n, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
             brakes="rear", remat_stage=False):
    """n rk4_soa steps at a held input (zero-order hold) as one lax.scan over the 4 n stages.

    Same arithmetic as n rk4_soa steps (standstill hold and clamp included), but one copy of the model in the
    compiled graph instead of 4 n: a differentiated closed loop with 2 RK4 steps per controller step compiles and
    runs about 1.5x faster than with rk4_soa. n is static. remat_stage: jax.checkpoint each stage, so reverse mode
    stores only the loop carry per stage and recomputes the stage (same values; a cheaper gradient on XLA:CPU)."""
    _check(mode, brakes)
    kw = dict(mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer, brakes=brakes)
    dtype = s[0].dtype
    hs = jnp.tile(jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype) * dt, n)  # stage nodes: k1 at s + 0 k
    ws = jnp.tile(jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype), n)  # k1 + 2 k2 + 2 k3 + k4, summed in that order
    last = jnp.tile(jnp.asarray([False, False, False, True]), n)

    def stage(carry, hwl):
        base, cs, k, acc = carry
        h, w, end = hwl
        k = _rk4_stage(base, k, h, _hold_input(base, ui), mc, cs, vehicle, tyre, kw)
        acc = tuple(a + w * b for a, b in zip(acc, k))
        out = _stop_clamp(tuple(a + (dt / 6.0) * b for a, b in zip(base, acc)), ui, vehicle, mode)
        base = tuple(jnp.where(end, o, a) for o, a in zip(out, base))
        cs = tuple(jnp.where(end, t, c) for t, c in zip(trig.sincos(base[PSI]), cs))
        acc = tuple(jnp.where(end, 0.0, a) for a in acc)
        return (base, cs, k, acc), None

    z = batching.like(tuple(jnp.zeros_like(a) for a in s), s[0])  # batched from the start (kernels.batching)
    body = jax.checkpoint(stage, prevent_cse=False) if remat_stage else stage
    return jax.lax.scan(body, (s, trig.sincos(s[PSI]), z, z), (hs, ws, last))[0][0]


def tyre_forces(x, u, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
        brakes="rear"):
    """Forces of eqs. (6)-(8) (+ (27) load transfer) at state x, input u."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)
    return forces_soa(split_state(x), input_terms(u, vehicle), mc, vehicle, tyre, mode=mode,
                      beyond_peak=beyond_peak, load_transfer=load_transfer, brakes=brakes)


def single_track(x, u, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
        brakes="rear"):
    """dx/dt of eqs. (5a)-(5c), (25) and the global pose kinematics."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)
    return stack_state(derivatives(split_state(x), input_terms(u, vehicle), mc, vehicle, tyre, mode=mode,
                                   beyond_peak=beyond_peak, load_transfer=load_transfer, brakes=brakes))


def linear_model(v_x, vehicle, tyre=None, cf=None, cr=None):
    """(A, B) of the linear model (9a)-(9b) in [beta, r] with input delta at constant V_x.

    Domain: V_x > 0; the model is singular at standstill, so V_x < tire.SPEED_EPS (0.1 m/s, incl. 0 and
    negative values) is evaluated at V_x = 0.1 m/s (finite; identical to before for V_x >= 0.1)."""
    v_x = jnp.maximum(v_x, tire.SPEED_EPS)
    if cf is None or cr is None:
        cf0, cr0 = tire.cornering_stiffness(vehicle, tyre)
        cf = cf0 if cf is None else cf
        cr = cr0 if cr is None else cr
    m, iz, lf, lr = vehicle.mass, vehicle.yaw_inertia, vehicle.lf, vehicle.lr
    a11 = -(cf + cr) / (m * v_x)
    a12 = (lr * cr - lf * cf) / (m * v_x**2) - 1.0
    a21 = (lr * cr - lf * cf) / iz
    a22 = -(lr**2 * cr + lf**2 * cf) / (iz * v_x)
    A = jnp.stack([jnp.stack([a11, a12]), jnp.stack([a21 + 0.0 * a11, a22])])
    B = jnp.stack([cf / (m * v_x), lf * cf / iz + 0.0 * v_x])
    return A, B


def rk4_step(x, u, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
        brakes="rear"):
    """RK4 step of the single-track model (s* and cos/sin(delta) evaluated once for the 4 stages).

    In a time loop carry split_state(x) through rk4_soa instead: with an (N, 7) carry XLA:CPU fuses the
    step into the stacked output and evaluates it element by element (experiments/bench/dynamics.py)."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)
    return stack_state(rk4_soa(split_state(x), input_terms(u, vehicle), mc, dt, vehicle, tyre, mode=mode,
                               beyond_peak=beyond_peak, load_transfer=load_transfer, brakes=brakes))


def rollout(x0, us, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
        brakes="rear"):
    """lax.scan over inputs us [T, 2]; returns states [T+1, 7] (x0 first)."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)

    def body(s, u):
        sn = rk4_soa(s, input_terms(u, vehicle), mc, dt, vehicle, tyre, mode=mode, beyond_peak=beyond_peak,
                     load_transfer=load_transfer, brakes=brakes)
        return sn, sn

    _, xs = jax.lax.scan(body, split_state(x0), us)
    return jnp.concatenate([x0[None], stack_state(xs)], axis=0)


def rollout_final(x0, us, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True,
        brakes="rear"):
    """Like rollout but keeps only the final state (no [T, 7] trajectory in memory)."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)

    def body(s, u):
        return rk4_soa(s, input_terms(u, vehicle), mc, dt, vehicle, tyre, mode=mode, beyond_peak=beyond_peak,
                       load_transfer=load_transfer, brakes=brakes), None

    return stack_state(jax.lax.scan(body, split_state(x0), us)[0])
