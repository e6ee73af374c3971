"""The differentiable tuning problem of the ORT lane-change controller (eqs. 22-33, docs/model.md §6): batches of
perturbed lane changes, the parametrisations of the gains, the stability barrier and the closed-loop cost.

Parametrisations (all give a gain table ``kernels.control.Gains`` on ``spec.grid``, interpolated in V_x by
``control.gains_at`` as in the rollout):

- ``lqr``: Q = diag(softplus(q)), R = softplus(r) -> G(V) = -R^-1 B' P by a differentiable Riccati solve
  (``kernels.riccati``); stabilising by construction.
- ``gain``: one G for every speed, a log barrier keeping the spectral abscissa of A + B G (32) below -sigma.
- ``schedule``: G(V) on the grid, the same barrier at every speed of a fine check grid.

H(V) of the regulator equations (33) is recomputed from G inside the differentiated function (nominal
vehicle), so the controller does not know the sampled mass, friction or tyre stiffness of each run.
The closed loop (``rollout_cost``) is checkpointed per controller step and per RK4 stage (jax.checkpoint): the
reverse pass stores only the loop carries and recomputes each step, the fastest gradient measured on XLA:CPU
(docs/performance.md, Gain tuning); per-segment checkpoints (spec.segment) and the hand-written RK4 adjoint
(``adjoint="vjp"`` / ``"jacobian"``, kernels.rk4_adjoint; slower there, same gradient) are options of loop_config.
``compiled(spec, devices=K)`` splits the runs of a batch over K local devices (``batch_cost``, shard_map; host CPUs:
``XLA_FLAGS=--xla_force_host_platform_device_count=K``). One device: XLA:CPU already spreads the program over both
cores of a 2-core host, and the split costs more CPU time there (docs/performance.md, Gain tuning).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from jaxdrive import tracking
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import batching, control, riccati, rk4_adjoint
from jaxdrive.kernels import vehicle as veh
from jaxdrive.params import GRAVITY, ControllerParams, TyreParams, VehicleParams, road_tyre

from .spec import Distribution, Objective, TuneSpec

# ------------------------------------------------------------------------------------------------ the batch


class Batch(NamedTuple):
    """One distribution's lane changes as arrays (leading axis = run)."""

    x0: object  # [N, 7] initial states
    packed: object  # [N, n, 5] control.pack_table of each path
    end: object  # [N, 3] last path point (x, y, heading): the target-lane line
    v_ref: object  # [N] held speeds
    mass_scale: object  # [N] mass and yaw-inertia multiplier of the plant
    mu_scale: object  # [N] road friction scaling mu* / D of the plant's tyre (params.road_tyre)
    stiffness_scale: object  # [N] tyre stiffness-factor (B) multiplier of the plant


CASE_FIELDS = ("speed", "kappa_frac", "width", "lateral_error", "heading_error", "mu", "mass_scale",
               "stiffness_scale", "side")


def sample_cases(dist: Distribution) -> dict:
    """Per-run parameters drawn uniformly; run i uses fold_in(PRNGKey(seed), i), so any n gives the same runs.
    Adds kappa = kappa_frac mu g / V^2 [1/m], the path curvature bound of the run."""
    key = jax.random.PRNGKey(dist.seed)
    u = np.asarray(jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (len(CASE_FIELDS),)))(
        np.arange(dist.n)), float)
    out = {}
    for j, nm in enumerate(CASE_FIELDS):
        lo, hi = getattr(dist, nm)
        out[nm] = lo + (hi - lo) * u[:, j]
    out["side"] = np.where(out["side"] < 0, -1.0, 1.0) if dist.side != (1.0, 1.0) else np.ones(dist.n)
    out["kappa"] = out["kappa_frac"] * out["mu"] * GRAVITY / out["speed"] ** 2
    return out


def make_batch(dist: Distribution, spec: TuneSpec, vehicle=None, tyre=None) -> tuple[Batch, dict]:
    """Batch of closed-loop runs for a distribution (path tables from Algorithm 2, perturbed plants)."""
    vehicle, tyre = vehicle or VehicleParams(), tyre or TyreParams()
    c = sample_cases(dist)
    tabs = [tracking.lane_change_path(w, k, side=s, n=spec.table_points)
            for w, k, s in zip(c["width"], c["kappa"], c["side"])]
    packed = jnp.stack([control.pack_table(t) for t in tabs]).astype(jnp.float32)
    end = jnp.asarray(np.array([[float(t.x[-1]), float(t.y[-1]), float(t.heading[-1])] for t in tabs]), jnp.float32)
    n = dist.n
    bc = lambda a: jnp.broadcast_to(jnp.asarray(a, jnp.float32), (n,))
    x0 = jax.vmap(lambda v, y, p: veh.initial_state(v, 0.0, y, p, wheel_radius=vehicle.wheel_radius))(
        bc(c["speed"]), bc(c["lateral_error"]), bc(c["heading_error"]))
    mu_scale = road_tyre(c["mu"], tyre).mu_scale
    return Batch(x0, packed, end, bc(c["speed"]), bc(c["mass_scale"]), bc(mu_scale), bc(c["stiffness_scale"])), c


def plant(vehicle, tyre, mass_scale, mu_scale, stiffness_scale):
    """The perturbed (vehicle, tyre) of one run; other fields stay compile-time constants (XLA folds E = 0)."""
    return (vehicle.replace(mass=vehicle.mass * mass_scale, yaw_inertia=vehicle.yaw_inertia * mass_scale),
            tyre.replace(mu_scale=mu_scale, B=tyre.B * stiffness_scale))


# ------------------------------------------------------------------------------------ parametrisations


def _softplus_inv(y):
    y = np.maximum(np.asarray(y, float), 1e-4)
    return y + np.log(-np.expm1(-y))


def initial_theta(spec: TuneSpec, ctrl=None):
    """Starting parameters: the default LQR design (ControllerParams weights) in each parametrisation."""
    ctrl = ctrl or ControllerParams()
    if spec.parametrisation == "lqr":
        q = [ctrl.lqr_q_beta, ctrl.lqr_q_r, ctrl.lqr_q_dy, ctrl.lqr_q_dpsi]
        th = {"q": jnp.asarray(_softplus_inv(q), jnp.float32), "r": jnp.asarray(_softplus_inv(ctrl.lqr_r), jnp.float32)}
    else:
        if spec.init_G is not None:
            G = np.asarray(spec.init_G, float)
            if spec.parametrisation == "schedule" and G.ndim == 1:
                G = np.tile(G, (len(spec.grid), 1))
        elif spec.parametrisation == "gain":
            G = tracking.ort_feedback_gain(float(np.median(spec.grid)), ctrl=ctrl)
        else:
            G = np.stack([tracking.ort_feedback_gain(v, ctrl=ctrl) for v in spec.grid])
        th = {"G": jnp.asarray(G, jnp.float32)}
    if spec.tune_speed_gain:
        th["k2"] = jnp.asarray(_softplus_inv(ctrl.speed_gain), jnp.float32)
    return th


def gain_table(theta, spec: TuneSpec, vehicle, tyre):
    """kernels.control.Gains on spec.grid from the parameters (jnp; H from eq. 33 at each grid speed)."""
    grid = jnp.asarray(spec.grid, jnp.result_type(float))
    A, B, E, C = jax.vmap(lambda v: control.lateral_model(v, vehicle, tyre))(grid)
    if spec.parametrisation == "lqr":
        Q = jnp.diag(jax.nn.softplus(theta["q"]))
        R = jax.nn.softplus(theta["r"])
        G = jax.vmap(lambda a, b: riccati.lqr_gain_jnp(a, b, Q, R))(A, B)
    elif spec.parametrisation == "gain":
        G = jnp.broadcast_to(theta["G"], (grid.shape[0], 4))
    else:
        G = theta["G"]
    H = jax.vmap(lambda a, b, e, c, g: control.ort_feedforward(a, b, e, c, g)[0])(A, B, E, C, G)
    return control.Gains(grid, G, H)


def ctrl_of(theta, ctrl):
    """ControllerParams with the tuned speed gain k2 of eq. (22) (softplus of theta["k2"]) when it is tuned."""
    if "k2" in theta:
        return ctrl.replace(speed_gain=jax.nn.softplus(theta["k2"]))
    return ctrl


# ----------------------------------------------------------------------------------------------- stability


def check_speeds(spec: TuneSpec, n_sub=4):
    """Speeds where the stability margin is checked: the grid and n_sub - 1 points inside each interval,
    spanning the training and held-out speed ranges."""
    lo = min(spec.grid[0], spec.train.speed[0], spec.heldout.speed[0])
    hi = max(spec.grid[-1], spec.train.speed[1], spec.heldout.speed[1])
    pts = [lo, hi, *spec.grid]
    for a, b in zip(spec.grid, spec.grid[1:]):
        pts += list(np.linspace(a, b, n_sub + 1)[1:-1])
    return tuple(sorted(set(round(float(p), 6) for p in pts)))


def abscissae(gains, speeds, vehicle, tyre):
    """Spectral abscissa max Re eig(A + B G(V)) of (32) at each speed, G(V) as the rollout interpolates it."""

    def one(v):
        A, B, _, _ = control.lateral_model(v, vehicle, tyre)
        G, _ = control.gains_at(gains, v)
        return jnp.max(jnp.linalg.eigvals(control.closed_loop_matrix(A, B, G)).real)

    return jax.vmap(one)(jnp.asarray(speeds, jnp.result_type(float)))


def barrier(alpha, sigma, weight, d0=1.0):
    """Log barrier on the margin d = -sigma - alpha: weight * sum (log(d / d0))^2 for d < d0, inf for d <= 0."""
    d = -sigma - alpha
    ok = d > 0
    ds = jnp.where(ok, d, 1.0)
    b = jnp.where(ds < d0, jnp.log(ds / d0) ** 2, 0.0)
    return weight * jnp.sum(jnp.where(ok, b, jnp.inf))


# ----------------------------------------------------------------------------------------------- closed loop


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of the differentiable closed loop."""

    dt: float
    sub_steps: int
    n_seg: int
    seg_len: int
    mode: str = "rolling"
    beyond_peak: str = "literal"  # kernels.vehicle's tyre past its peak slip
    window: int = 16
    remat: bool = False  # jax.checkpoint per segment of seg_len controller steps
    record: bool = False
    step_remat: bool = True  # jax.checkpoint per controller step: its reverse pass stores the carry only
    stage_remat: bool = True  # jax.checkpoint per RK4 stage (vehicle.rk4_scan remat_stage)
    adjoint: str = ""  # "vjp" / "jacobian": the RK4 steps' hand-written reverse rule (kernels.rk4_adjoint)

    @property
    def period(self):
        return self.dt * self.sub_steps

    @property
    def n_ctrl(self):
        return self.n_seg * self.seg_len


def loop_config(spec: TuneSpec, ctrl=None, remat=False, record=False, step_remat=True, stage_remat=True,
                adjoint="") -> LoopConfig:
    """RK4 steps per controller period (dt at most spec.dt), the segments covering spec.duration and where the
    reverse pass recomputes instead of storing: per segment (remat), per controller step, per RK4 stage. The
    default (step and stage, no segments) is the fastest gradient measured (docs/performance.md, Gain tuning)."""
    period = float((ctrl or ControllerParams()).control_period)
    sub = max(1, int(math.ceil(period / spec.dt - 1e-9)))
    n_ctrl = max(1, int(math.ceil(spec.duration / period - 1e-9)))
    seg = min(spec.segment, n_ctrl)
    return LoopConfig(period / sub, sub, int(math.ceil(n_ctrl / seg)), seg, spec.mode, spec.beyond_peak,
                      remat=remat, record=record, step_remat=step_remat, stage_remat=stage_remat, adjoint=adjoint)


def rollout_cost(x0, packed, end, v_ref, gains, vehicle, tyre, ctrl, w: Objective, cfg: LoopConfig):
    """One closed-loop lane change (ORT steering (32) + speed hold (22)-(26) by control.ort_control, RK4 by
    vehicle.rk4_scan) and its cost terms.

    Returns (cost, info): info holds the final offset/heading error, completion flag, max |e| and, with
    cfg.record, the lateral error at every controller instant.
    """
    kw = dict(mode=cfg.mode, beyond_peak=cfg.beyond_peak)
    mc = veh.model_constants(vehicle, tyre, **kw)
    s_star = veh.peak_slip_of(mc, tyre)
    rate = 1.0 / cfg.period

    def ctrl_step(carry, _):
        st, idx, d_prev, ay_prev, acc = carry
        u, err, e, _, j = control.ort_control(st, packed, idx, gains, v_ref, vehicle, tyre, ctrl, s_star,
                                              window=cfg.window)
        delta, dpsi = u[0], err[3]
        ui = veh.input_terms(u, vehicle)
        if cfg.adjoint:
            st1 = rk4_adjoint.rk4_scan_adjoint(st, ui, (mc, vehicle, tyre), cfg.dt, cfg.sub_steps, kw["mode"],
                                               kw["beyond_peak"], cfg.adjoint)
        else:
            st1 = veh.rk4_scan(st, ui, mc, cfg.dt, cfg.sub_steps, vehicle, tyre, remat_stage=cfg.stage_remat, **kw)
        a_y = (st1[veh.VY] - st[veh.VY]) * rate + st[veh.VX] * st[veh.R]  # mean dV_y/dt over the period + V r
        terms = jnp.stack([e * e, dpsi * dpsi, delta * delta, ((delta - d_prev) * rate) ** 2,
                           ((a_y - ay_prev) * rate) ** 2])
        acc = (acc[0] + terms, jnp.maximum(acc[1], jnp.abs(e)))
        return (st1, j.astype(idx.dtype), delta, a_y, acc), (e if cfg.record else None)

    step_fn = jax.checkpoint(ctrl_step, prevent_cse=False) if cfg.step_remat else ctrl_step

    def segment(carry, _):
        return jax.lax.scan(step_fn, carry, None, length=cfg.seg_len)

    seg_fn = jax.checkpoint(segment) if cfg.remat else segment
    z = jnp.zeros((), x0.dtype)
    tab_xy = packed[:, :2]
    idx0 = jnp.argmin(jnp.sum((tab_xy - x0[jnp.array([veh.X, veh.Y])]) ** 2, axis=-1)).astype(jnp.int32)
    carry0 = (veh.split_state(x0), idx0, *batching.like((z, z, (jnp.zeros(5, x0.dtype), z)), x0))
    (sT, _, _, _, (sums, max_e)), rec = jax.lax.scan(seg_fn, carry0, None, length=cfg.n_seg)
    px, py = sT[veh.X] - end[0], sT[veh.Y] - end[1]
    off = jnp.cos(end[2]) * py - jnp.sin(end[2]) * px
    herr = control.wrap_pi(sT[veh.PSI] - end[2])
    mean = sums / cfg.n_ctrl
    wv = jnp.asarray([w.lateral, w.heading, w.steer, w.steer_rate, w.jerk], x0.dtype)
    cost = jnp.sum(wv * mean) + w.completion * (off * off + herr * herr)
    cost = jnp.where(jnp.isfinite(cost), cost, 1e6)  # a diverged run costs a large finite number
    done = (jnp.abs(off) < 0.1) & (jnp.abs(herr) < jnp.deg2rad(3.0))
    info = {"final_offset": off, "final_heading_error": herr, "completed": done, "max_lateral_error": max_e,
            "terms": mean}
    if cfg.record:
        info["lateral_error"] = rec.reshape(-1)
    return cost, info


def batch_cost(theta, batch: Batch, nominal, spec: TuneSpec, cfg: LoopConfig, with_barrier=True, devices=1):
    """Mean cost over a batch (+ the stability barrier for 'gain'/'schedule'); returns (cost, info).

    devices > 1 (a divisor of the batch size, else ParameterError): the runs are split over the first ``devices``
    local devices (shard_map; host CPUs need ``XLA_FLAGS=--xla_force_host_platform_device_count``), so a gradient
    runs on as many cores; the gain table (computed once) is replicated and its cotangents summed over the
    devices."""
    vehicle, tyre, ctrl = nominal
    gains = gain_table(theta, spec, vehicle, tyre)

    def runs(gains, c, *cols):
        def f(x0, pk, en, v, ms, mu_s, ss):
            vb, tb = plant(vehicle, tyre, ms, mu_s, ss)
            return rollout_cost(x0, pk, en, v, gains, vb, tb, c, spec.objective, cfg)

        return jax.vmap(f)(*cols)

    cols = (batch.x0, batch.packed, batch.end, batch.v_ref, batch.mass_scale, batch.mu_scale, batch.stiffness_scale)
    if devices > 1:
        if batch.x0.shape[0] % devices:
            raise ParameterError("devices", f"a divisor of the batch size {batch.x0.shape[0]}", devices)
        mesh = Mesh(np.asarray(jax.local_devices()[:devices]), ("batch",))
        runs = jax.shard_map(runs, mesh=mesh, in_specs=(P(), P()) + (P("batch"),) * len(cols), out_specs=P("batch"),
                             check_vma=False)
    costs, info = runs(gains, ctrl_of(theta, ctrl), *cols)
    total = jnp.mean(costs)
    alpha = abscissae(gains, check_speeds(spec), vehicle, tyre)
    if with_barrier and spec.parametrisation != "lqr":
        total = total + barrier(alpha, spec.sigma, spec.barrier_weight)
    info = {**info, "costs": costs, "alpha": alpha}
    return total, info


# ------------------------------------------------------------------------------------------ compile cache


class Compiled(NamedTuple):
    value_and_grad: object
    value: object
    alpha: object
    traces: dict


def nominal_params():
    """The nominal (vehicle, tyre, controller) the gains are designed for: Table II."""
    return VehicleParams(), TyreParams(), ControllerParams()


def graph_key(spec: TuneSpec) -> TuneSpec:
    """The spec with the fields that do not change the compiled graph reset (budget, optimiser, data, baseline)."""
    base = TuneSpec()
    return dataclasses.replace(spec, train=Distribution(speed=spec.train.speed),  # speeds set the check grid
                               heldout=Distribution(speed=spec.heldout.speed), **{f: getattr(base, f) for f in (
                                   "init_G", "optimiser", "steps", "checkpoint_every", "eval_every", "cma",
                                   "cma_popsize", "cma_std", "baseline_seconds", "table_points")})


def compiled(spec: TuneSpec, remat: bool = False, nominal=None, devices=1):
    """Cached ``_compiled`` for the spec's graph (specs differing only in budget or data share it). devices: local
    devices the batches are split over when their size divides by it (batch_cost)."""
    return _compiled(graph_key(spec), remat, nominal, int(devices))


@functools.lru_cache(maxsize=8)
def _compiled(spec: TuneSpec, remat: bool = False, nominal=None, devices=1):
    """Jitted (value_and_grad, value, abscissae) of the batch cost over (theta, batch); the nominal params are
    compile-time constants (hashable); ``value`` also records the lateral error at every controller instant.
    traces["grad"] / traces["value"] count (re)traces."""
    nominal = nominal or nominal_params()
    cfg = loop_config(spec, nominal[2], remat=remat)
    cfg_rec = dataclasses.replace(cfg, record=True, remat=False)
    traces = {"grad": 0, "value": 0}

    def loss(theta, batch):
        traces["grad"] += 1
        return batch_cost(theta, batch, nominal, spec, cfg, devices=devices)[0]

    def value(theta, batch):
        traces["value"] += 1
        return batch_cost(theta, batch, nominal, spec, cfg_rec, devices=devices)

    def alpha(theta):
        vehicle, tyre, _ = nominal
        return abscissae(gain_table(theta, spec, vehicle, tyre), check_speeds(spec), vehicle, tyre)

    return Compiled(jax.jit(jax.value_and_grad(loss)), jax.jit(value), jax.jit(alpha), traces)


def stability_margins(theta, spec: TuneSpec, fn):
    """(speeds, margin = -max Re eig(A + B G(V))) on the check grid (nominal vehicle)."""
    return np.asarray(check_speeds(spec)), -np.asarray(fn.alpha(theta), float)


def check_start(theta, spec: TuneSpec, fn):
    """Refuse a start that is not stable with the required margin (clear message naming the speed)."""
    speeds, margin = stability_margins(theta, spec, fn)
    need = spec.sigma if spec.parametrisation != "lqr" else 0.0
    i = int(np.argmin(margin))
    if not margin[i] > need:
        what = "init_G" if spec.init_G is not None else "the default LQR start"
        raise ParameterError(what, f"a start whose closed loop A + B G (eq. 32) has spectral abscissa < "
                             f"-sigma = {-need:g} 1/s at every speed; at V = {speeds[i]:g} m/s it is "
                             f"{-margin[i]:.4g} (refused: a destabilising start)", None)
    return margin
