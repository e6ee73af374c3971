"""Benchmark: vehicle RK4 steps per second, JAX (jit+vmap, and sharded over 2 CPU devices) vs NumPy vectorised.

One "vehicle RK4 step" = one classical RK4 step (4 evaluations of eqs. 5a-5c, 25, tyres 6-8, load transfer 27)
of one vehicle. Fidelity levels: "full" (wheel-speed state, dt = 1 ms), "rolling" (zero-slip wheel, dt = 5 ms)
and "kinematic" (kinematic bicycle, dt = 50 ms); each result also reports vehicle-seconds per wall-second
(steps/s x dt).
N vehicles x 1000 steps, constant per-vehicle inputs. "jax" carries the state's 7 columns through the scan
(vehicle.rk4_soa, as the simulator and tracking loops do); "jax-vector" carries the (N, 7) array through
vehicle.rk4_step. The NumPy model below is written independently of kernels/ (same equations) and is timed
over fewer steps at large N (per-step throughput is reported).

    python experiments/bench/dynamics.py [--quick] [--json]
"""

from __future__ import annotations

import os
import sys
import time

_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=2").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from harness import emit, quick_json_args, result, time_call  # noqa: E402
from jax.sharding import Mesh, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402
from jaxdrive.kernels import vehicle as V  # noqa: E402

from jaxdrive.params import TyreParams, VehicleParams  # noqa: E402

MODES = {"full": 0.001, "rolling": 0.005, "kinematic": 0.05}
METRIC = "vehicle RK4 steps"


# ----------------------------------------------------------------------------- NumPy reference model


def _np_mu(s, ty):
    bx = ty.B * s
    return ty.D * np.sin(ty.C * np.arctan(bx - ty.E * (bx - np.arctan(bx))))


def np_derivs(x, u, veh, ty, mode):
    """Single-track model, state rows [vx, vy, r, omega, X, Y, psi] x N, inputs [delta, torque] x N."""
    vx, vy, r, om, _, _, psi = x
    delta, torque = u
    m, g, lf, lr, L, h, rw = veh.mass, veh.gravity, veh.lf, veh.lr, veh.wheelbase, veh.cg_height, veh.wheel_radius
    v_ry = vy - lr * r
    if mode == "kinematic":  # CG bicycle: r = V_x tan(delta)/L, V_y = l_r r; eq. (30) at beta = 0 bounds the force
        up, lo = m * g * lf * ty.D / (L - h * ty.D), -m * g * lf * ty.D / (L + h * ty.D)
        dvx = np.clip(torque / (rw + veh.wheel_inertia / (m * rw)), lo, up) / m
        k = np.tan(delta) / L
        r, vy = vx * k, lr * vx * k
        cp, sp = np.cos(psi), np.sin(psi)
        return np.stack([dvx, lr * k * dvx, k * dvx, dvx / rw, vx * cp - vy * sp, vx * sp + vy * cp, r])
    if mode == "full":
        wr = om * rw
        den = np.maximum(wr, 0.1)
        sx, sy = (vx - wr) / den, v_ry / den
        s = np.sqrt(sx * sx + sy * sy + 1e-12)
        mu = _np_mu(s, ty)
        mu_rx = -mu * sx / s
        f_rz = m * g * lf / (L - h * mu_rx)
        f_rx, f_ry = mu_rx * f_rz, -mu * sy / s * f_rz
    else:
        tb = vy / np.maximum(vx, 0.1)
        s_star = np.tan(np.pi / (2 * ty.C)) / ty.B
        t2 = np.minimum(tb * tb, s_star**2)
        q = np.sqrt(np.maximum((1 + t2) * s_star**2 - t2, 0.0))
        up = m * g * lf * ty.D * (q + t2) / (L * s_star * (1 + t2) - h * ty.D * (q + t2))
        lo = -m * g * lf * ty.D * (q - t2) / (L * s_star * (1 + t2) + h * ty.D * (q - t2))
        f_rx = np.clip(torque / (rw + veh.wheel_inertia / (m * rw)), np.minimum(lo, 0), np.maximum(up, 0))
        f_rz = (m * g * lf + h * f_rx) / L
        sy = v_ry / np.maximum(vx, 0.1)
        s = np.sqrt(sy * sy + 1e-12)
        f_ry = -_np_mu(s, ty) * sy / s * f_rz
    c, sn = np.cos(delta), np.sin(delta)
    v_lat = vy + lf * r
    s_fy = (-vx * sn + v_lat * c) / np.maximum(vx * c + v_lat * sn, 0.1)
    s_f = np.sqrt(s_fy * s_fy + 1e-12)
    f_fy = -_np_mu(s_f, ty) * s_fy / s_f * (m * g - f_rz)
    dvx = (-f_fy * sn + f_rx) / m + vy * r
    dvy = (f_fy * c + f_ry) / m - vx * r
    dr = (f_fy * c * lf - f_ry * lr) / veh.yaw_inertia
    dom = (torque - f_rx * rw) / veh.wheel_inertia if mode == "full" else dvx / rw
    cp, sp = np.cos(psi), np.sin(psi)
    return np.stack([dvx, dvy, dr, dom, vx * cp - vy * sp, vx * sp + vy * cp, r])


def np_rollout(x, u, dt, steps, veh, ty, mode):
    for _ in range(steps):
        k1 = np_derivs(x, u, veh, ty, mode)
        k2 = np_derivs(x + 0.5 * dt * k1, u, veh, ty, mode)
        k3 = np_derivs(x + 0.5 * dt * k2, u, veh, ty, mode)
        k4 = np_derivs(x + dt * k3, u, veh, ty, mode)
        x = x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        if mode == "kinematic":  # V_y, r, omega algebraic in V_x and delta
            k = np.tan(u[0]) / veh.wheelbase
            x[1], x[2], x[3] = veh.lr * x[0] * k, x[0] * k, x[0] / veh.wheel_radius
    return x


# ----------------------------------------------------------------------------- JAX


def make_jax(steps, dt, veh, ty, mode, layout="columns"):
    """jit(vmap) of ``steps`` RK4 steps under a constant input. layout "columns": the scan carries the state's
    7 columns (vehicle.split_state, how the simulator and tracking loops run it); "vector": it carries the
    (N, 7) state through vehicle.rk4_step, whose stacked output XLA:CPU evaluates element by element once
    the step is fused into it (4x slower in rolling mode on this CPU)."""
    mc = V.model_constants(veh, ty, mode=mode)

    def one(x0, u):
        if layout == "vector":
            return jax.lax.scan(lambda x, _: (V.rk4_step(x, u, dt, veh, ty, mode=mode), None), x0, None,
                                length=steps)[0]
        ui = V.input_terms(u, veh)
        s = jax.lax.scan(lambda s, _: (V.rk4_soa(s, ui, mc, dt, veh, ty, mode=mode), None), V.split_state(x0),
                         None, length=steps)[0]
        return V.stack_state(s)

    return jax.jit(jax.vmap(one))


def inputs(n, seed=0, mode="full"):
    """Random speeds and constant inputs; kinematic runs (50 s) use driving torques only (no standstill)."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(5.0, 25.0, n).astype(np.float32)
    x0 = np.zeros((n, 7), np.float32)
    x0[:, 0], x0[:, 3] = v, v / VehicleParams().wheel_radius
    t_lo = 0.0 if mode == "kinematic" else -100.0
    u = np.stack([rng.uniform(-0.05, 0.05, n), rng.uniform(t_lo, 200.0, n)], -1).astype(np.float32)
    return x0, u


def bench(sizes, steps, np_budget_steps, repeats):
    veh, ty = VehicleParams(), TyreParams()
    cpus = jax.devices("cpu")
    mesh = Mesh(np.array(cpus[:2]), ("batch",)) if len(cpus) >= 2 else None
    results = []
    for mode, dt in MODES.items():
        fn = make_jax(steps, dt, veh, ty, mode)
        for n in sizes:
            x0, u = inputs(n, mode=mode)
            xj, uj = jnp.asarray(x0), jnp.asarray(u)
            reps = repeats if n * steps < 10**7 else 1  # the largest size takes tens of seconds per call on CPU
            t0 = time.perf_counter()
            compiled = fn.lower(xj, uj).compile()  # compile excluded from timing without a warm-up run
            comp = time.perf_counter() - t0
            t = time_call(compiled, xj, uj, repeats=reps, warmup=0)
            out = np.asarray(compiled(xj, uj))
            results.append(result("jax", n, n * steps / t, compile_s=comp, mode=mode, dt=dt, steps=steps,
                                  layout="columns", vehicle_s_per_s=n * steps * dt / t))
            if n > 1:  # the (N, 7) carry of rk4_step, for the record
                t0 = time.perf_counter()
                cv = make_jax(steps, dt, veh, ty, mode, "vector").lower(xj, uj).compile()
                comp_v = time.perf_counter() - t0
                tv = time_call(cv, xj, uj, repeats=reps, warmup=0)
                dv = float(np.abs(np.asarray(cv(xj, uj)) - out).max())
                results.append(result("jax-vector", n, n * steps / tv, compile_s=comp_v, mode=mode, dt=dt,
                                      steps=steps, layout="vector", vehicle_s_per_s=n * steps * dt / tv,
                                      max_abs_diff_vs_jax=dv))
            # numpy: fewer steps at large N; check it against JAX over the same number of steps
            ns = int(min(steps, max(5, np_budget_steps // n)))
            t0 = time.perf_counter()
            xn = np_rollout(x0.T.astype(np.float64), u.T.astype(np.float64), dt, ns, veh, ty, mode)
            tn = time.perf_counter() - t0
            ref = np.asarray(make_jax(ns, dt, veh, ty, mode)(xj, uj)) if ns != steps else out
            err = float(np.abs(xn.T[:, :4] - ref[:, :4]).max())
            results.append(result("numpy", n, n * ns / tn, mode=mode, dt=dt, steps=ns, max_abs_diff_vs_jax=err,
                                  vehicle_s_per_s=n * ns * dt / tn))
            if mesh is not None and n % 2 == 0:
                sh = NamedSharding(mesh, P("batch"))
                xs, us = jax.device_put(xj, sh), jax.device_put(uj, sh)
                t0 = time.perf_counter()
                compiled_sh = fn.lower(xs, us).compile()
                comp_sh = time.perf_counter() - t0
                ts = time_call(compiled_sh, xs, us, repeats=reps, warmup=0)
                outs = compiled_sh(xs, us)
                diff = np.abs(np.asarray(outs) - out)
                # per-shard code is compiled separately: equal to float32 rounding per step, not always bit-for-bit,
                # and ulp differences grow over 1000 steps near the saturated force bound; report relative to the
                # column scale of each state component
                rel = float((diff / np.maximum(np.abs(out).max(0), 1e-6)).max())
                results.append(result("jax-sharded", n, n * steps / ts, compile_s=comp_sh, mode=mode, dt=dt,
                                      steps=steps, devices=2,
                                      vehicle_s_per_s=n * steps * dt / ts,
                                      shards=len(outs.sharding.device_set), bit_equal_to_unsharded=bool(
                                          np.array_equal(np.asarray(outs), out)), max_abs_diff=float(diff.max()),
                                      max_rel_diff=rel))
            print(f"[{mode} dt={dt}s n={n}] done", file=sys.stderr)
    return results


def rolling_vs_full(n, steps, rounds):
    """Per-step rate of rolling over full at N = n, timed alternately (best of ``rounds`` each), so drift in
    the machine's speed during the run does not enter the ratio."""
    veh, ty = VehicleParams(), TyreParams()
    calls = {}
    for mode in ("full", "rolling"):
        x0, u = inputs(n, mode=mode)
        args = (jnp.asarray(x0), jnp.asarray(u))
        calls[mode] = (make_jax(steps, MODES[mode], veh, ty, mode).lower(*args).compile(), args)
    best = {m: float("inf") for m in calls}
    for _ in range(rounds):
        for m, (f, args) in calls.items():
            best[m] = min(best[m], time_call(f, *args, repeats=1, warmup=0))
    return best["full"] / best["rolling"]


def main(argv=None):
    args = quick_json_args(__doc__, argv)
    if args.quick:
        sizes, steps, budget, repeats = (1, 256), 100, 256 * 20, 2
    else:
        sizes, steps, budget, repeats = (1, 1024, 65536), 1000, 65536 * 20, 3
    res = bench(sizes, steps, budget, repeats)
    pick = lambda impl: max((r for r in res if r["impl"] == impl and r["mode"] == "full"), key=lambda r: r["n"],
                            default=None)
    j, nmp, sh = pick("jax"), pick("numpy"), pick("jax-sharded")
    out = sys.stderr if args.json else sys.stdout
    for mode in MODES:
        for n in sizes:
            row = {r["impl"]: r for r in res if r["mode"] == mode and r["n"] == n}
            ratio = row["jax"]["per_s"] / row["numpy"]["per_s"]
            shs = f", sharded/jax = {row['jax-sharded']['per_s'] / row['jax']['per_s']:.2f}x" \
                if "jax-sharded" in row else ""
            shs += f", vector-carry/jax = {row['jax-vector']['per_s'] / row['jax']['per_s']:.2f}x" \
                if "jax-vector" in row else ""
            print(f"{mode:>7} dt={MODES[mode] * 1e3:g} ms n={n:<6d} jax {row['jax']['per_s']:.3e}/s  numpy "
                  f"{row['numpy']['per_s']:.3e}/s ({row['numpy']['steps']} steps)  jax/numpy = {ratio:.1f}x{shs}",
                  file=out)
    big = {m: max((r for r in res if r["impl"] == "jax" and r["mode"] == m), key=lambda r: r["n"]) for m in MODES}
    ratio_rf = rolling_vs_full(big["full"]["n"], steps, 2 if args.quick else 4)
    print(f"rolling / full per step at n={big['full']['n']} (alternating, best of each): {ratio_rf:.2f}", file=out)
    emit(METRIC, res, args.json, jax_steps_per_s=j["per_s"], numpy_steps_per_s=nmp["per_s"],
         ratio=j["per_s"] / nmp["per_s"], sharded_steps_per_s=sh["per_s"] if sh else None,
         headline=f"full mode, dt=1 ms, n={j['n']}, {j['steps']} steps (numpy over {nmp['steps']} steps)",
         steps_per_s_by_level={m: big[m]["per_s"] for m in MODES},
         rolling_over_full_per_step=ratio_rf,
         rolling_over_full_sequential=big["rolling"]["per_s"] / big["full"]["per_s"],
         vehicle_s_per_s_by_level={m: big[m]["vehicle_s_per_s"] for m in MODES},
         modes={"full": "dt=1 ms, wheel-speed state (eq. 25)", "rolling": "dt=5 ms, zero-slip rolling wheel",
                "kinematic": "dt=50 ms, kinematic bicycle (no tyre slip)"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
