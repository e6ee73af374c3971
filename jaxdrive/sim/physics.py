"""One block of physics steps for every vehicle of a scene, maneuvers and leaders fixed: Frenet projection,
lateral reference (lane centre or the Algorithm-2 path in (s, d)), ORT steering (31)-(33) with the gain
schedule of design.GAIN_SPEEDS, speed / gap control (22)-(26) with saturation (24)/(30) from kernels.control,
then one step of the single-track model (kernels.vehicle)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxdrive import road as rd
from jaxdrive.kernels import control as ctl
from jaxdrive.kernels import tire
from jaxdrive.kernels import vehicle as veh
from jaxdrive.sim import events, lanechange
from jaxdrive.sim.config import HV, SimConfig, SimParams
from jaxdrive.sim.design import GAIN_SPEEDS
from jaxdrive.sim.state import SimState, lane_sets


def integrate(xs, ui, mc, vp, tyre, cfg: SimConfig):
    """One step dt of the single-track model (5), (25) on the split state (kernels.vehicle.split_state):
    RK4 (kernels.vehicle.rk4_soa) or Heun's method; ``ui`` from input_terms, ``mc`` from model_constants."""
    kw = dict(mode=cfg.mode, beyond_peak=cfg.beyond_peak, brakes=cfg.brakes)
    if cfg.integrator == "rk4":
        return veh.rk4_soa(xs, ui, mc, cfg.dt, vp, tyre, **kw)
    k1 = veh.derivatives(xs, ui, mc, vp, tyre, **kw)
    k2 = veh.derivatives(tuple(a + cfg.dt * b for a, b in zip(xs, k1)), ui, mc, vp, tyre, **kw)
    return tuple(a + 0.5 * cfg.dt * (b + c) for a, b, c in zip(xs, k1, k2))


def headways(params: SimParams, n: int):
    """(n,) time headway Delta T per slot: eq. (3) for the HV, eq. (4) for the TVs."""
    return jnp.where(jnp.arange(n) == HV, params.hv_headway, params.tv_headway)


def scheduled_gains(G_all, H_all, vtype, vx):
    """ORT gains at speed vx per vehicle: linear interpolation on the uniform grid GAIN_SPEEDS (clamped).

    G_all (n_types, n_v, 4), H_all (n_types, n_v), vtype, vx (N,) -> G (N, 4), H (N,). The uniform-grid form of
    kernels.control.gains_at (an O(1) index instead of jnp.interp's search); the two agree to float32
    rounding but not bit for bit, and the simulator's published numbers are kept bit-identical. Rows are
    gathered from the flattened tables by one index each (a (row, column) pair index costs an index build)."""
    gi = jnp.asarray(GAIN_SPEEDS, jnp.float32)
    n_v = G_all.shape[1]
    gv = jnp.clip((vx - gi[0]) / (gi[1] - gi[0]), 0.0, gi.shape[0] - 1.001)
    g0 = jnp.floor(gv).astype(jnp.int32)
    gw = gv - g0
    k = vtype * n_v + g0
    G_flat, H_flat = G_all.reshape(-1, G_all.shape[-1]), H_all.reshape(-1)
    G = G_flat[k] * (1.0 - gw[:, None]) + G_flat[k + 1] * gw[:, None]
    H = H_flat[k] * (1.0 - gw) + H_flat[k + 1] * gw
    return G, H


KIN_OMEGA = 1.2  # kinematic path tracking: closed-loop natural frequency [rad/s] [choice]
KIN_ZETA = 1.0  # ... and damping ratio (critically damped: no overshoot into the next lane)
KIN_V_MIN = 3.0  # speed floor of the gain schedule [m/s] (the gains grow as 1/V^2 towards standstill)


def kinematic_steer(e, psi_err, rho, vx, wheelbase, lr, steer_max):
    """Front steer of the kinematic bicycle tracking a reference of curvature rho: tan(delta) / L = u,
    u = rho - k_e e - k_psi psi_err, e the lateral and psi_err the heading error to the reference.

    With r = V u and the CG's side-slip l_r u, the linearised errors obey e' = V psi_err + V l_r u,
    psi_err' = V (u - rho): the characteristic polynomial s^2 + V (l_r k_e + k_psi) s + V^2 k_e, placed at
    natural frequency KIN_OMEGA and damping KIN_ZETA by k_e = w^2 / V^2, k_psi = 2 zeta w / V - l_r k_e."""
    v = jnp.maximum(vx, KIN_V_MIN)
    k_e = (KIN_OMEGA / v) ** 2
    k_psi = 2.0 * KIN_ZETA * KIN_OMEGA / v - lr * k_e
    u = rho - k_e * e - k_psi * psi_err
    return jnp.clip(jnp.arctan(wheelbase * u), -steer_max, steer_max)


def physics(state: SimState, params: SimParams, road: rd.Road, cfg: SimConfig, leader, n_steps: int, sd=None):
    """n_steps physics steps with fixed maneuvers and leaders; returns (x, commanded acceleration). ``sd``: the
    (s, d) projection of state.x when the caller has it."""
    N = state.x.shape[0]
    ty = params.types.of(state.vtype)
    vp, length = ty.vehicle, ty.length
    headway = headways(params, N)
    changing = state.target != state.lane
    side = jnp.sign(state.target - state.lane) * -1.0  # lane index grows to the right: left change = +1
    d_lane = rd.lane_center(road, state.lane)
    M = params.lc_table.shape[1]
    lc_flat = params.lc_table.reshape(-1, params.lc_table.shape[-1])  # (n_k M, 3): rows by one index each
    lc_base = state.lc_k * M
    lc_len = params.lc_len[state.lc_k]
    scale = 1.0 if state.lc_scale is None else state.lc_scale  # an abort's return path (sim.lanechange)
    has_leader = leader >= 0
    lj = jnp.maximum(leader, 0)
    len_pair = 0.5 * (length + length[lj])
    lead_1h = lj[:, None] == jnp.arange(N)[None, :]
    pick = lambda a: jnp.sum(jnp.where(lead_1h, a[None, :], 0.0), -1)  # leader's value (gather-free)
    ctrl = params.ctrl

    mc = jax.vmap(lambda v: veh.model_constants(v, params.tyre, mode=cfg.mode, beyond_peak=cfg.beyond_peak))(vp)
    s_star = veh.peak_slip_of(mc, params.tyre)  # eq. (30)'s s*, once per block
    if params.scenario is not None:  # no overtaking on the right (sim.lanechange): each IDM slot's left leader
        params = events.with_type_speeds(params, state.vtype)  # the drivers' v0 at most their type's top speed
        s_b, d_b = rd.global_to_frenet(road, state.x[:, veh.X], state.x[:, veh.Y])[:2] if sd is None else sd
        ev = state.event
        left = lanechange.left_leaders(s_b, state.x[:, veh.VX], length, lane_sets(state.lane, state.target,
                                                                                 rd.lane_of(road, d_b)),
                                       state.valid, road.n_lanes, params, ev.active & (jnp.arange(N) == ev.slot))
        len_left = 0.5 * (length + length[jnp.maximum(left, 0)])

    # the state is carried as its 7 columns (split_state): an (N, 7) carry made XLA:CPU fuse the whole RK4 step
    # into the interleaving select/stack, evaluated element by element (a quarter of the step's time)
    def step(_, carry):
        x, acc = carry
        s, d, th = rd.global_to_frenet(road, x[veh.X], x[veh.Y])
        vx = x[veh.VX]
        # lateral reference: lane centre or the lane-change path (in (s, d))
        u = jnp.clip((s - state.lc_s0) / lc_len, 0.0, 1.0) * (M - 1)
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, M - 2)
        w = (u - i0)[:, None]
        row = lc_flat[lc_base + i0] * (1.0 - w) + lc_flat[lc_base + i0 + 1] * w  # (N, 3)
        d_ref = jnp.where(changing, state.lc_d0 + side * (scale * row[:, 0]), d_lane)
        th_p = jnp.where(changing, side * (scale * row[:, 1]), 0.0)
        k_p = jnp.where(changing, side * (scale * row[:, 2]), 0.0)
        rho = rd.curvature_at(road, s) + k_p
        # preview errors (31) against the reference, ORT steering (32)
        psi_rel = ctl.wrap_angle(x[veh.PSI] - th)
        dpsi = th_p - psi_rel
        e = d - d_ref
        dy = -(e - vp.preview * jnp.sin(dpsi))
        beta = tire.atan(x[veh.VY] / jnp.maximum(vx, tire.SPEED_EPS))
        G, H = scheduled_gains(params.gains_G, params.gains_H, state.vtype, vx)
        xe = jnp.stack([beta, x[veh.R], dy, dpsi], -1)
        if cfg.mode == "kinematic":  # ORT's gains are designed for the tyre model (no side-slip state here)
            delta = kinematic_steer(e, -dpsi, rho, vx, vp.wheelbase, vp.lr, ctrl.steer_max)
        else:
            delta = jnp.clip(ctl.ort_steer(xe, rho, G, H), -ctrl.steer_max, ctrl.steer_max)
        # longitudinal: set-point and gap keeping (22), saturation (24)/(30), torque (26)
        a_spd = ctl.speed_accel(vx, state.v_set, ctrl)
        gap = pick(s) - s - len_pair
        gap_des = params.standstill_gap + headway * vx
        a_gap = ctl.gap_accel(0.0, vx, gap, pick(vx), pick(acc), gap_des, ctrl)
        a_cmd = jnp.where(has_leader, jnp.minimum(a_spd, a_gap), a_spd)
        if params.scenario is not None:  # IDM TVs and the event vehicle (sim.events)
            a_cmd = events.accel(a_cmd, vx, pick(vx), gap, has_leader, state.t, state, params, cfg.dt,
                                 cfg.block_period)
            a_cmd = lanechange.keep_right_cap(a_cmd, vx, s, left, len_left, params)
        if params.hv_input is not None:  # the HV driven by an external (acceleration, steer) input
            a_cmd, delta = a_cmd.at[HV].set(params.hv_input[0]), delta.at[HV].set(params.hv_input[1])
        a_sat = ctl.saturate_accel(a_cmd, beta, vp, params.tyre, ctrl, cfg.brakes, s_star)
        torque = ctl.wheel_torque(a_sat, vp)
        ui = jax.vmap(veh.input_terms)(jnp.stack([delta, torque], -1), vp)
        xn = jax.vmap(lambda xi, uii, mci, vpi: integrate(xi, uii, mci, vpi, params.tyre, cfg))(x, ui, mc, vp)
        xn = tuple(jnp.where(state.valid, a, b) for a, b in zip(xn, x))
        return xn, a_sat

    # the trip count passes an optimization barrier: XLA inlines a one-trip loop and then fuses the step into
    # (recomputes it in) each of its consumer loops; a loop at every step count (dt 0.1 no costlier than 0.05)
    n = jax.lax.optimization_barrier(jnp.int32(n_steps))
    x, acc = jax.lax.fori_loop(0, n, step, (veh.split_state(state.x), state.acc))
    return veh.stack_state(x), acc
