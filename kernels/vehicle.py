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


def _front_lateral(x, delta, f_fz, vehicle, tyre, beyond_peak):
    vx, vy, r = x[VX], x[VY], x[R]
    c, s = jnp.cos(delta), jnp.sin(delta)
    v_lat = vy + vehicle.lf * r
    v_fx = vx * c + v_lat * s  # wheel-frame velocity of the front axle
    v_fy = -vx * s + v_lat * c
    s_fy = v_fy / jnp.maximum(v_fx, tire.SPEED_EPS)
    _, f_fy = tire.friction_forces(jnp.zeros_like(s_fy), s_fy, f_fz, tyre, beyond_peak)
    return f_fy


def tyre_forces(x, u, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """Forces of eqs. (6)-(8) (+ (27) load transfer) at state x, input u."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    vx, vy, r, omega = x[VX], x[VY], x[R], x[OMEGA]
    delta, torque = u[0], u[1]
    m_g = vehicle.mass * vehicle.gravity
    v_ry = vy - vehicle.lr * r
    if mode == "full":
        s_x, s_y, s = tire.slips(vx, v_ry, omega * vehicle.wheel_radius)
        mu = tire.magic_formula(s, tyre, beyond_peak)
        mu_rx = -mu * s_x / s
        f_rz = tire.rear_normal_load(mu_rx, vehicle) if load_transfer else vehicle.fz_rear + 0.0 * vx
        f_rx = mu_rx * f_rz
        f_ry = -mu * s_y / s * f_rz
    else:
        beta = tire.atan(vy / jnp.maximum(vx, tire.SPEED_EPS))
        f_up, f_lo = tire.rear_force_bounds(beta, vehicle, tyre)
        f_cmd = torque / (vehicle.wheel_radius + vehicle.wheel_inertia / (vehicle.mass * vehicle.wheel_radius))
        f_rx = jnp.clip(f_cmd, f_lo, f_up)
        f_rz = (m_g * vehicle.lf + vehicle.cg_height * f_rx) / vehicle.wheelbase if load_transfer \
            else vehicle.fz_rear + 0.0 * vx
        s_y = v_ry / jnp.maximum(vx, tire.SPEED_EPS)
        _, f_ry = tire.friction_forces(jnp.zeros_like(s_y), s_y, f_rz, tyre, beyond_peak)
    f_fz = m_g - f_rz
    f_fy = _front_lateral(x, delta, f_fz, vehicle, tyre, beyond_peak)
    return Forces(f_fy, f_rx, f_ry, f_fz, f_rz)


def single_track(x, u, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """dx/dt of eqs. (5a)-(5c), (25) and the global pose kinematics."""
    f = tyre_forces(x, u, vehicle, tyre, mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer)
    vx, vy, r, psi = x[VX], x[VY], x[R], x[PSI]
    delta, torque = u[0], u[1]
    c, s = jnp.cos(delta), jnp.sin(delta)
    m = vehicle.mass
    dvx = (-f.f_fy * s + f.f_rx) / m + vy * r  # (5a), f_Fx = 0
    dvy = (f.f_fy * c + f.f_ry) / m - vx * r  # (5b)
    dr = (f.f_fy * c * vehicle.lf - f.f_ry * vehicle.lr) / vehicle.yaw_inertia  # (5c)
    if mode == "full":
        domega = (torque - f.f_rx * vehicle.wheel_radius) / vehicle.wheel_inertia  # (25)
    else:
        domega = dvx / vehicle.wheel_radius
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    return jnp.stack([dvx, dvy, dr, domega, vx * cp - vy * sp, vx * sp + vy * cp, r])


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
    """RK4 step of the single-track model."""
    f = lambda x_, u_: single_track(x_, u_, vehicle, tyre, mode=mode, beyond_peak=beyond_peak,
                                    load_transfer=load_transfer)
    return rk4(f, x, u, dt)


def rollout(x0, us, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """lax.scan over inputs us [T, 2]; returns states [T+1, 7] (x0 first)."""

    def body(x, u):
        xn = rk4_step(x, u, dt, vehicle, tyre, mode=mode, beyond_peak=beyond_peak, load_transfer=load_transfer)
        return xn, xn

    _, xs = jax.lax.scan(body, x0, us)
    return jnp.concatenate([x0[None], xs], axis=0)


def rollout_final(x0, us, dt, vehicle, tyre, *, mode="full", beyond_peak="literal", load_transfer=True):
    """Like rollout but keeps only the final state (no [T, 7] trajectory in memory)."""

    def body(x, u):
        return rk4_step(x, u, dt, vehicle, tyre, mode=mode, beyond_peak=beyond_peak,
                        load_transfer=load_transfer), None

    return jax.lax.scan(body, x0, us)[0]
