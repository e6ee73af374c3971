"""Nonlinear single-track vehicle (5a)-(5c) with rear-wheel drive and wheel dynamics (25), the linear
model (9a)-(9b), RK4 and a lax.scan rollout. Pure JAX: write for one vehicle, batch with vmap.

State x = [V_x, V_y, r, omega, X, Y, psi] (body velocities [m/s], yaw rate [rad/s], rear wheel speed
[rad/s], global pose). Input u = [delta, T_R] (front steer [rad], rear wheel torque [N m]).
Front wheel free-rolling (f_Fx = 0, s_Fx = 0); rear wheel driven.

Two modes (static ``mode``), SPEC.md §3:
- "full": omega is a state, eq. (25). Stiff: |lambda| ~ R_w^2 B C D f_z/(I_w V) ~ 1.2e3 1/s at 10 m/s,
  so RK4 needs dt <~ 2 ms at 10 m/s (less at low speed).
- "rolling": zero-slip rolling V_x = omega R_w (Section V-A); the rear longitudinal force is the torque
  command mapped through eq. (26), f = T_R/(R_w + I_w/(m R_w)), saturated to the bounds of eq. (30);
  omega tracks V_x/R_w. Only the lateral modes (~15-20 1/s) remain: 5-10 ms steps are stable.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import tire

VX, VY, R, OMEGA, X, Y, PSI = range(7)
STATE_DIM = 7
INPUT_DIM = 2
MODES = ("full", "rolling")


class Forces(NamedTuple):
    """Tyre forces and loads at one instant (for diagnostics and tests)."""

    f_fy: jax.Array
    f_rx: jax.Array
    f_ry: jax.Array
    f_fz: jax.Array
    f_rz: jax.Array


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
    need = mode == "rolling" or beyond_peak == "saturate"
    m_g = vehicle.mass * vehicle.gravity
    return ModelConstants(tire.peak_slip(tyre) if need else None, 1.0 / vehicle.mass, 1.0 / vehicle.yaw_inertia,
                          m_g, m_g * vehicle.lf)


def input_terms(u, vehicle):
    """InputTerms of u = [delta, T_R]."""
    delta, torque = u[0], u[1]
    scale = 1.0 / (vehicle.wheel_radius + vehicle.wheel_inertia / (vehicle.mass * vehicle.wheel_radius))
    return InputTerms(jnp.cos(delta), jnp.sin(delta), torque, torque * scale)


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


def forces_soa(s, ui, mc, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """Forces of eqs. (6)-(8) (+ (27)) from split state s, InputTerms ui and ModelConstants mc."""
    vx, vy, r, omega = s[VX], s[VY], s[R], s[OMEGA]
    v_ry = vy - vehicle.lr * r
    if mode == "full":
        wr = omega * vehicle.wheel_radius
        inv = 1.0 / jnp.maximum(wr, tire.SPEED_EPS)  # eq. (6), one division for both slips
        s_x, s_y = (vx - wr) * inv, v_ry * inv
        sc = tire.combined_slip(s_x, s_y)
        k = -tire.magic_formula(sc, tyre, beyond_peak, mc.s_star) / sc
        mu_rx = k * s_x
        f_rz = mc.m_g_lf / (vehicle.wheelbase - vehicle.cg_height * mu_rx) if load_transfer \
            else vehicle.fz_rear + 0.0 * vx
        f_rx = mu_rx * f_rz
        f_ry = k * s_y * f_rz
    else:
        inv = 1.0 / jnp.maximum(vx, tire.SPEED_EPS)
        f_up, f_lo = tire.rear_force_bounds_tan(vy * inv, vehicle, tyre, mc.s_star)  # tan(beta) = V_y / V_x
        f_rx = jnp.clip(ui.f_cmd, f_lo, f_up)
        f_rz = (mc.m_g_lf + vehicle.cg_height * f_rx) / vehicle.wheelbase if load_transfer \
            else vehicle.fz_rear + 0.0 * vx
        f_ry = _lateral_force(v_ry * inv, f_rz, tyre, beyond_peak, mc.s_star)
    f_fz = mc.m_g - f_rz
    v_lat = vy + vehicle.lf * r
    v_fx = vx * ui.cos_delta + v_lat * ui.sin_delta  # wheel-frame velocity of the front axle
    v_fy = -vx * ui.sin_delta + v_lat * ui.cos_delta
    f_fy = _lateral_force(v_fy / jnp.maximum(v_fx, tire.SPEED_EPS), f_fz, tyre, beyond_peak, mc.s_star)
    return Forces(f_fy, f_rx, f_ry, f_fz, f_rz)


def derivatives(s, ui, mc, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True, trig=None):
    """single_track on the split state: tuple of the 7 derivatives of eqs. (5a)-(5c), (25) and the pose.

    trig: (cos psi, sin psi) if already known (rk4_soa rotates them between stages)."""
    f = forces_soa(s, ui, mc, vehicle, tyre, mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer)
    vx, vy, r, psi = s[VX], s[VY], s[R], s[PSI]
    c, sn = ui.cos_delta, ui.sin_delta
    dvx = (f.f_rx - f.f_fy * sn) * mc.inv_mass + vy * r  # (5a), f_Fx = 0
    dvy = (f.f_fy * c + f.f_ry) * mc.inv_mass - vx * r  # (5b)
    dr = (f.f_fy * c * vehicle.lf - f.f_ry * vehicle.lr) * mc.inv_yaw_inertia  # (5c)
    if mode == "full":
        domega = (ui.torque - f.f_rx * vehicle.wheel_radius) / vehicle.wheel_inertia  # (25)
    else:
        domega = dvx / vehicle.wheel_radius
    cp, sp = (jnp.cos(psi), jnp.sin(psi)) if trig is None else trig
    return (dvx, dvy, dr, domega, vx * cp - vy * sp, vx * sp + vy * cp, r)


def _cos_sin_small(d):
    """(cos d, sin d) by Taylor polynomials to d^8 / d^9: truncation error < |d|^10 / 10! (< 3e-10 for |d| <= 0.5,
    < 3e-17 for |d| <= 0.1; an RK4 stage turns the heading by |d| = h |r|, h <= dt)."""
    z = d * d
    c = 1.0 - 0.5 * z * (1.0 - z / 12.0 * (1.0 - z / 30.0 * (1.0 - z / 56.0)))
    sn = d * (1.0 - z / 6.0 * (1.0 - z / 20.0 * (1.0 - z / 42.0 * (1.0 - z / 72.0))))
    return c, sn


def rk4_soa(s, ui, mc, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True, k1=None):
    """One RK4 step on the split state (inputs and constants shared by the 4 stages; k1 if already known).

    cos/sin of the stage headings psi + h k[psi] are those of psi rotated by the small angle h k[psi] (one
    cos/sin pair per step instead of four)."""
    kw = dict(mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer)
    c0, s0 = jnp.cos(s[PSI]), jnp.sin(s[PSI])

    def stage(h, k):
        cd, sd = _cos_sin_small(h * k[PSI])
        st = tuple(ai + h * ki for ai, ki in zip(s, k))
        return derivatives(st, ui, mc, vehicle, tyre, trig=(c0 * cd - s0 * sd, s0 * cd + c0 * sd), **kw)

    k1 = derivatives(s, ui, mc, vehicle, tyre, trig=(c0, s0), **kw) if k1 is None else k1
    k2 = stage(0.5 * dt, k1)
    k3 = stage(0.5 * dt, k2)
    k4 = stage(dt, k3)
    return tuple(a + (dt / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4))


def tyre_forces(x, u, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """Forces of eqs. (6)-(8) (+ (27) load transfer) at state x, input u."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)
    return forces_soa(split_state(x), input_terms(u, vehicle), mc, vehicle, tyre, mode=mode,
                      beyond_peak=beyond_peak, load_transfer=load_transfer)


def single_track(x, u, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """dx/dt of eqs. (5a)-(5c), (25) and the global pose kinematics."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)
    return stack_state(derivatives(split_state(x), input_terms(u, vehicle), mc, vehicle, tyre, mode=mode,
                                   beyond_peak=beyond_peak, load_transfer=load_transfer))


def linear_model(v_x, vehicle, tyre=None, cf=None, cr=None):
    """(A, B) of the linear model (9a)-(9b) in [beta, r] with input delta at constant V_x."""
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


def rk4(f, x, u, dt):
    """One classical RK4 step of dx/dt = f(x, u), u held constant."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_step(x, u, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """RK4 step of the single-track model (s* and cos/sin(delta) evaluated once for the 4 stages)."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)
    return stack_state(rk4_soa(split_state(x), input_terms(u, vehicle), mc, dt, vehicle, tyre, mode=mode,
                               beyond_peak=beyond_peak, load_transfer=load_transfer))


def rollout(x0, us, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """lax.scan over inputs us [T, 2]; returns states [T+1, 7] (x0 first)."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)

    def body(s, u):
        sn = rk4_soa(s, input_terms(u, vehicle), mc, dt, vehicle, tyre, mode=mode, beyond_peak=beyond_peak,
                     load_transfer=load_transfer)
        return sn, sn

    _, xs = jax.lax.scan(body, split_state(x0), us)
    return jnp.concatenate([x0[None], stack_state(xs)], axis=0)


def rollout_final(x0, us, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """Like rollout but keeps only the final state (no [T, 7] trajectory in memory)."""
    mc = model_constants(vehicle, tyre, mode=mode, beyond_peak=beyond_peak)

    def body(s, u):
        return rk4_soa(s, input_terms(u, vehicle), mc, dt, vehicle, tyre, mode=mode, beyond_peak=beyond_peak,
                       load_transfer=load_transfer), None

    return stack_state(jax.lax.scan(body, split_state(x0), us)[0])
