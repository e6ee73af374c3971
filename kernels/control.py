"""Speed control (22)-(26), preview tracking errors (31), ORT lane-switching control (32)-(33) and a
closed-loop lane-change rollout. Pure JAX: write for one vehicle, batch with vmap.

Sign convention of eq. (22): the paper prints e1 = Y_A - Y_B - dL, e2 = V_A - V_B and
dV_B/dt = dV_A/dt - lambda1 e1 - lambda2 e2 with lambda's "chosen so the error dynamics are stable",
i.e. lambda1, lambda2 < 0. ControllerParams stores positive gains gap_gain = k1 = -lambda1 and
speed_gain = k2 = -lambda2, so dV_B/dt = dV_A/dt + k1 e1 + k2 e2 and the error dynamics
de2/dt = -k1 e1 - k2 e2 are stable for k1, k2 > 0.

Lateral errors (docs/model.md §6, Fig. 9): M is the CG's projection on the path (heading psi_t, curvature
rho_ref), dpsi = psi_t - psi, and dy is minus the signed left offset of the preview point A = CG +
l_s (cos psi, sin psi) from the path tangent at M: dy = -(e_cg + l_s sin(psi - psi_t)). Differentiating
it gives eq. (31) at first order. dy > 0 means the path is to the left of A.

Gain scheduling: gains are a table over a speed grid (``Gains``); G(V) and H(V) are linearly
interpolated at the current V_x inside the rollout (a single grid point = fixed gains per run).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import batching, tire
from . import vehicle as veh

# ----------------------------------------------------------------------------------------------- speed


ERR_MAX = 1e4  # gap / speed errors of eq. (22) are clipped to +-ERR_MAX [m, m/s] (finite with no leader)


def gap_accel(y_b, v_b, y_a, v_a, a_a, gap, ctrl):
    """Distance-keeping command of eq. (22): dV_B = dV_A + k1 (Y_A - Y_B - dL) + k2 (V_A - V_B).

    Domain: finite speeds and accelerations; positions / gap in [-inf, inf] with at most one of them
    infinite (an absent leader: y_a = inf or gap = inf): e1, e2 are clipped to +-ERR_MAX, so the command is
    finite (and the same as unclipped for |errors| <= 1e4)."""
    e1 = jnp.clip(y_a - y_b - gap, -ERR_MAX, ERR_MAX)
    e2 = jnp.clip(v_a - v_b, -ERR_MAX, ERR_MAX)
    return a_a + ctrl.gap_gain * e1 + ctrl.speed_gain * e2


def speed_accel(v_b, v_target, ctrl, a_target=0.0):
    """Constant-speed set-point (maintain / accelerate / brake), eq. (22) with no gap term. Domain: finite."""
    return a_target + ctrl.speed_gain * (v_target - v_b)


def speed_target(action, v_set, ctrl, v_front=float("inf")):
    """Set-point of the three speed maneuvers: 0 maintain v_set, 1 accelerate (capped by v_front), 2 brake."""
    up = jnp.minimum(v_set + ctrl.accel_increment, jnp.maximum(v_front, v_set))
    return jnp.where(action == 1, up, jnp.where(action == 2, ctrl.brake_factor * v_set, v_set))


def accel_bounds(beta, vehicle, tyre, ctrl, brakes="rear", s_star=None):
    """(a_min, a_max): friction bounds of eq. (30) divided by m, intersected with the accel limits.

    brakes="both" (kernels/vehicle.py): braking on both axles reaches -mu* g (mu* = tire.peak_mu), so a_min =
    max(-mu* g, accel_min); a_max stays eq. (30) (rear-wheel drive). Domain: |beta| < pi/2 (bounds hold their
    signs beyond eq. (30)'s validity |tan beta| < s*). s_star: tire.peak_slip(tyre) when the caller has it."""
    f_up, f_lo = tire.rear_force_bounds(beta, vehicle, tyre, s_star)
    hi = jnp.minimum(f_up / vehicle.mass, ctrl.accel_max)
    if brakes == "both":
        return jnp.maximum(-tire.peak_mu(tyre) * vehicle.gravity + 0.0 * f_lo, ctrl.accel_min), hi
    if brakes != "rear":
        raise ValueError(f"brakes must be 'rear' or 'both', got {brakes!r}")
    return jnp.maximum(f_lo / vehicle.mass, ctrl.accel_min), hi


def saturate_accel(a_cmd, beta, vehicle, tyre, ctrl, brakes="rear", s_star=None):
    """sat(dV_B) of eq. (24), bounds of eq. (30) (or both-axle braking) and the acceleration limits."""
    lo, hi = accel_bounds(beta, vehicle, tyre, ctrl, brakes, s_star)
    return jnp.clip(a_cmd, lo, hi)


def wheel_torque(a_sat, vehicle):
    """Rear wheel torque of eq. (26): T_R = sat(dV_B) (R_w m + I_w / R_w). Domain: finite a_sat."""
    return a_sat * (vehicle.wheel_radius * vehicle.mass + vehicle.wheel_inertia / vehicle.wheel_radius)


# ------------------------------------------------------------------------------------------- lateral


def lateral_model(v_x, vehicle, tyre=None, cf=None, cr=None):
    """(A, B, E, C) of eqs. (9) + (31): x = [beta, r, dy, dpsi], u = delta, w = rho_ref, y = dy.

    Domain: V_x > 0; like veh.linear_model, V_x < 0.1 m/s (incl. 0) is evaluated at 0.1 m/s (finite)."""
    a2, b2 = veh.linear_model(v_x, vehicle, tyre, cf, cr)
    ls = vehicle.preview
    v = jnp.maximum(v_x, tire.SPEED_EPS) + 0.0 * a2[0, 0]
    z = 0.0 * v
    row_dy = jnp.stack([-v, -ls + z, z, v])
    row_dpsi = jnp.stack([z, -1.0 + z, z, z])
    top = jnp.concatenate([a2, jnp.zeros((2, 2), a2.dtype) + z], axis=1)
    A = jnp.concatenate([top, row_dy[None], row_dpsi[None]], axis=0)
    B = jnp.concatenate([b2, jnp.stack([z, z])])
    E = jnp.stack([z, z, v * ls, v])
    C = jnp.array([0.0, 0.0, 1.0, 0.0], dtype=A.dtype)
    return A, B, E, C


def ort_feedforward(A, B, E, C, G):
    """Regulator equations (33): [A B; C 0][Pi; Gamma] = [-E; 0], H = Gamma - G Pi; returns (H, Pi, Gamma).

    Domain: [A B; C 0] nonsingular, which holds for lateral_model at every V_x (V_x < 0.1 evaluated at 0.1)."""
    n = A.shape[0]
    M = jnp.block([[A, B[:, None]], [C[None, :], jnp.zeros((1, 1), A.dtype)]])
    rhs = jnp.concatenate([-E, jnp.zeros((1,), A.dtype)])
    sol = jnp.linalg.solve(M, rhs)
    Pi, Gamma = sol[:n], sol[n]
    return Gamma - G @ Pi, Pi, Gamma


def closed_loop_matrix(A, B, G):
    """A + B G of the ORT feedback (32)."""
    return A + B[:, None] * G[None, :]


class Gains(NamedTuple):
    """ORT gains (32) on a speed grid: v [K], G [K, 4], H [K]; interpolated linearly in V_x, clamped."""

    v: jax.Array
    G: jax.Array
    H: jax.Array


def gains_at(gains, v_x):
    """(G(V), H(V)) by linear interpolation of the gain table (gain scheduling over speed)."""
    if gains.v.shape[-1] == 1:  # one grid point: fixed gains (what interp returns), no per-step search
        return gains.G[0], gains.H[0]
    G = jax.vmap(lambda col: jnp.interp(v_x, gains.v, col), in_axes=1)(gains.G)
    return G, jnp.interp(v_x, gains.v, gains.H)


def ort_steer(x_err, rho, G, H):
    """ORT steering law (32): delta = G x + H rho_ref, x = [beta, r, dy, dpsi] (leading axes broadcast).

    Written as four products rather than G @ x: under vmap a batch of 4-vector dots becomes a dot_general
    that XLA:CPU hands to a library call per batch (a fifth of the simulator's physics step)."""
    return (G[..., 0] * x_err[..., 0] + G[..., 1] * x_err[..., 1] + G[..., 2] * x_err[..., 2]
            + G[..., 3] * x_err[..., 3] + H * rho)


# ----------------------------------------------------------------------------------------- path table


class PathTable(NamedTuple):
    """Reference path on a fine grid: x, y, heading, curvature, s (the first fields of curves.LaneChangeTable)."""

    x: jax.Array
    y: jax.Array
    heading: jax.Array
    curvature: jax.Array
    s: jax.Array


def wrap_angle(a):
    """Angle wrapped to [-pi, pi] (same as wrap_pi: no transcendental calls, batch-size independent)."""
    return wrap_pi(a)


WRAP_EXACT = 2.0**20  # |a| below: a - 2 pi round(a / 2 pi); above: fmod-based (exact remainder of the float)


def wrap_pi(a):
    """Angle wrapped to [-pi, pi] by removing the nearest multiple of 2 pi: exact (a itself) for |a| <= pi,
    no transcendental calls, lane-independent rounding (bit-identical for any batch size).

    Domain: finite a (non-finite gives NaN). For |a| >= 2^20 rad (where a - 2 pi n loses the result to
    rounding) the exact floating remainder fmod(a, 2 pi) is used, so huge angles (1e30) still land in [-pi, pi]."""
    near = a - (2.0 * jnp.pi) * jnp.round(a * (0.5 / jnp.pi))
    far = jnp.remainder(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    return jnp.where(jnp.abs(a) < WRAP_EXACT, near, far)


def pack_table(table):
    """Path table as one [n, 5] array (x, y, s, heading, curvature) for project_packed (pack once per run)."""
    return jnp.stack([table.x, table.y, table.s, table.heading, table.curvature], axis=-1)


def project_near(table, point, index, window: int = 16):
    """Projection of point on the path searching +-window grid points around index (warm start).

    Domain: finite point, 0 <= index < len(table), a table of >= 2 distinct points.

    Returns (s, e, heading, curvature, index): e is the signed offset of the point, positive to the left
    of the path; s, heading and curvature are interpolated on the nearest segment. Differentiable in
    point for a fixed nearest index.
    """
    return project_packed(pack_table(table), point, index, window)


def _argmin_tree(d):
    """argmin of a short 1-D array (first minimum) as a pairwise tournament of static slices: elementwise
    compare/select only, which vectorises along a vmapped batch (a min-reduction over the window does not)."""
    items = [(d[i], i) for i in range(d.shape[0])]
    while len(items) > 1:
        nxt = []
        for a in range(0, len(items) - 1, 2):
            (da, ia), (db, ib) = items[a], items[a + 1]
            b = db < da  # ties keep the lower index
            nxt.append((jnp.where(b, db, da), jnp.where(b, ib, ia)))
        items = nxt + items[len(items) - len(items) % 2:]
    return jnp.asarray(items[0][1], jnp.int32)


def project_packed(tab, point, index, window: int = 16):
    """project_near on a pack_table array: one slice for the search window, one for the two segments at j."""
    n = tab.shape[0]
    w = min(2 * window + 1, n)
    start = jnp.clip(index - window, 0, n - w)
    win = jax.lax.dynamic_slice(tab, (start, jnp.zeros_like(start)), (w, 2))
    k = start + jnp.arange(w)
    d2 = (win[:, 0] - point[0]) ** 2 + (win[:, 1] - point[1]) ** 2
    d2 = jnp.where(jnp.abs(k - index) <= window, d2, jnp.inf)  # grid points index-window .. index+window
    j = start + (_argmin_tree(d2) if w <= 64 else jnp.argmin(d2).astype(jnp.int32))  # tree: small windows
    m = min(3, n)
    s3 = jnp.clip(j - 1, 0, n - m)
    rows = jax.lax.dynamic_slice(tab, (s3, jnp.zeros_like(s3)), (m, 5))  # vertices j-1, j, j+1 (clipped at the ends)

    def seg(kk):
        first = (kk - s3) == 0
        r0 = jnp.where(first, rows[0], rows[1])
        r1 = jnp.where(first, rows[1], rows[m - 1])
        dx, dy = r1[0] - r0[0], r1[1] - r0[1]
        l2 = dx * dx + dy * dy
        px, py = point[0] - r0[0], point[1] - r0[1]
        t = jnp.clip((px * dx + py * dy) / l2, 0.0, 1.0)
        dist2 = (px - t * dx) ** 2 + (py - t * dy) ** 2
        return t, dist2, (dx * py - dy * px) / jnp.sqrt(l2), r0, r1

    ka, kb = jnp.clip(j - 1, 0, n - 2), jnp.clip(j, 0, n - 2)  # the two segments meeting at vertex j
    ta, da, ea, a0, a1 = seg(ka)
    tb, db, eb, b0, b1 = seg(kb)
    use_a = da < db
    t, e = jnp.where(use_a, ta, tb), jnp.where(use_a, ea, eb)
    r0, r1 = jnp.where(use_a, a0, b0), jnp.where(use_a, a1, b1)
    val = r0[2:] + t * (r1[2:] - r0[2:])  # s, heading, curvature on the nearest segment
    return val[0], e, val[1], val[2], j


def preview_errors(x, table, index, preview, window: int = 16):
    """ORT error state of eq. (31) from the vehicle state: ([beta, r, dy, dpsi], rho_ref, e_cg, s, index).

    Domain: the vehicle-state domain (V_x >= 0: beta uses max(V_x, 0.1)), finite pose."""
    s, e, h_t, rho, j = project_near(table, x[jnp.array([veh.X, veh.Y])], index, window)
    dpsi = wrap_angle(h_t - x[veh.PSI])
    dy = -(e - preview * jnp.sin(dpsi))
    beta = tire.atan(x[veh.VY] / jnp.maximum(x[veh.VX], tire.SPEED_EPS))
    return jnp.stack([beta, x[veh.R], dy, dpsi]), rho, e, s, j


def _preview_errors_soa(st, tab, index, preview, window):
    """preview_errors on the split state and a packed table; tan(beta) = V_y / V_x also returned (eq. 30)."""
    s, e, h_t, rho, j = project_packed(tab, (st[veh.X], st[veh.Y]), index, window)
    dpsi = wrap_pi(h_t - st[veh.PSI])
    dy = -(e - preview * jnp.sin(dpsi))
    tan_beta = st[veh.VY] / jnp.maximum(st[veh.VX], tire.SPEED_EPS)
    return (tire.atan(tan_beta), st[veh.R], dy, dpsi), tan_beta, rho, e, s, j


# ------------------------------------------------------------------------------------------ closed loop


def ort_control(st, packed, index, gains, v_ref, vehicle, tyre, ctrl, s_star, *, window: int = 16, brakes="rear"):
    """One controller instant of a lane change: the errors of (31) on the split state ``st`` and a pack_table
    array, ORT steering (32) clipped to steer_max, and the speed hold (22) saturated (24) by the bounds of (30)
    (brakes="both": braking bound -mu* g) as the wheel torque of (26).

    s_star: vehicle.peak_slip_of(ModelConstants, tyre). Returns (u = [delta, T_R], err = (beta, r, dy, dpsi),
    e_cg, s, index of the nearest path point)."""
    err, tan_beta, rho, e, s, j = _preview_errors_soa(st, packed, index, vehicle.preview, window)
    G, H = gains_at(gains, st[veh.VX])
    steer = ort_steer(jnp.stack(err), rho, G, H)  # (32)
    delta = jnp.clip(steer, -ctrl.steer_max, ctrl.steer_max)
    f_up, f_lo = tire.rear_force_bounds_tan(tan_beta, vehicle, tyre, s_star)  # (30)
    a_lo = -tire.peak_mu(tyre) * vehicle.gravity if brakes == "both" else f_lo / vehicle.mass
    lo = jnp.maximum(a_lo, ctrl.accel_min)
    hi = jnp.minimum(f_up / vehicle.mass, ctrl.accel_max)
    a = jnp.clip(speed_accel(st[veh.VX], v_ref, ctrl), lo, hi)  # (22), (24)
    return jnp.stack([delta, wheel_torque(a, vehicle)]), err, e, s, j


class Metrics(NamedTuple):
    """Closed-loop lane-change metrics (per vehicle)."""

    max_lateral_error: jax.Array  # max |e_cg| over the run [m]
    rms_lateral_error: jax.Array  # RMS of e_cg at the controller instants [m]
    max_preview_error: jax.Array  # max |dy| (preview point) [m]
    max_steer: jax.Array  # max |delta| [rad]
    max_lateral_accel: jax.Array  # max |dV_y/dt + V_x r| [m/s^2]
    final_lane_offset: jax.Array  # signed offset of the CG from the target-lane line at the end [m]
    final_heading_error: jax.Array  # psi - lane heading at the end [rad]
    final_speed: jax.Array  # V_x at the end [m/s]
    completed: jax.Array  # |final_lane_offset| < 0.1 m and |final_heading_error| < 3 deg


class Trajectory(NamedTuple):
    """Decimated closed-loop trajectory: one row per recorded controller instant."""

    t: jax.Array
    X: jax.Array
    Y: jax.Array
    psi: jax.Array
    v_x: jax.Array
    delta: jax.Array
    torque: jax.Array
    lateral_error: jax.Array
    preview_error: jax.Array
    s: jax.Array


def lane_change_closed_loop(x0, table, gains, v_ref, vehicle, tyre, ctrl, *, dt, n_records, record_every,
                            sub_steps, mode="full", beyond_peak="literal", window=16, record=True, unroll=1,
                            brakes="rear"):
    """Closed-loop tracking of a path table: ORT steering (32) + speed hold (22)-(26), RK4 at dt.

    The controller runs every sub_steps RK4 steps (zero-order hold); the run lasts
    n_records * record_every * sub_steps steps. Returns (Metrics, Trajectory or None).
    Controller work (projection, gains, eq. 30 bounds, cos/sin of the steer) is done once per controller
    step; the state is carried as 7 separate components (vectorises along the batch under vmap).
    brakes="both": both-axle braking (kernels/vehicle.py), braking bound -mu* g instead of eq. (30)'s.
    """
    kw = dict(mode=mode, beyond_peak=beyond_peak)
    vkw = dict(kw, brakes=brakes) if brakes != "rear" else kw
    mc = veh.model_constants(vehicle, tyre, **kw)
    s_star = veh.peak_slip_of(mc, tyre)
    n_ctrl = n_records * record_every

    packed = pack_table(table)

    def ctrl_step(carry, _):
        st, idx, acc = carry
        u, err, e, s, j = ort_control(st, packed, idx, gains, v_ref, vehicle, tyre, ctrl, s_star, window=window,
                                      brakes=brakes)
        ui = veh.input_terms(u, vehicle)
        k1 = veh.derivatives(st, ui, mc, vehicle, tyre, **vkw)  # also the lateral acceleration sample
        a_y = k1[veh.VY] + st[veh.VX] * st[veh.R]
        st1 = veh.rk4_soa(st, ui, mc, dt, vehicle, tyre, k1=k1, **vkw)
        if sub_steps == 2:  # no one-trip loop (each loop level costs an executor run per step on XLA:CPU)
            st1 = veh.rk4_soa(st1, ui, mc, dt, vehicle, tyre, **vkw)
        elif sub_steps > 2:
            st1 = jax.lax.scan(lambda ss, _: (veh.rk4_soa(ss, ui, mc, dt, vehicle, tyre, **vkw), None), st1, None,
                               length=sub_steps - 1, unroll=unroll)[0]
        mx_e, se2, mx_dy, mx_d, mx_ay = acc
        acc = (jnp.maximum(mx_e, jnp.abs(e)), se2 + e * e, jnp.maximum(mx_dy, jnp.abs(err[2])),
               jnp.maximum(mx_d, jnp.abs(u[0])), jnp.maximum(mx_ay, jnp.abs(a_y)))
        rec = (st[veh.X], st[veh.Y], st[veh.PSI], st[veh.VX], u[0], u[1], e, err[2], s) if record else None
        return (st1, j.astype(idx.dtype), acc), rec

    def rec_step(carry, k):
        if record_every == 1:
            return ctrl_step(carry, None)
        carry, recs = jax.lax.scan(ctrl_step, carry, None, length=record_every)
        return carry, (jax.tree.map(lambda r: r[0], recs) if record else None)

    z = batching.like(jnp.zeros((), x0.dtype), x0)  # batched from the start (kernels.batching)
    idx0 = project_near(table, x0[jnp.array([veh.X, veh.Y])], jnp.zeros((), jnp.int32),
                        window=table.x.shape[0])[4]
    carry0 = (veh.split_state(x0), idx0.astype(jnp.int32), (z, z, z, z, z))
    (sT, _, acc), recs = jax.lax.scan(rec_step, carry0, jnp.arange(n_records))
    xT = veh.stack_state(sT)
    mx_e, se2, mx_dy, mx_d, mx_ay = acc
    # target lane: the line through the last table point along the last heading
    h_end = table.heading[-1]
    px, py = xT[veh.X] - table.x[-1], xT[veh.Y] - table.y[-1]
    off = jnp.cos(h_end) * py - jnp.sin(h_end) * px
    herr = wrap_angle(xT[veh.PSI] - h_end)
    done = (jnp.abs(off) < 0.1) & (jnp.abs(herr) < jnp.deg2rad(3.0)) & jnp.all(jnp.isfinite(xT))
    metrics = Metrics(mx_e, jnp.sqrt(se2 / n_ctrl), mx_dy, mx_d, mx_ay, off, herr, xT[veh.VX], done)
    if not record:
        return metrics, None
    t = jnp.arange(n_records) * (record_every * sub_steps) * dt
    return metrics, Trajectory(t, *recs)
