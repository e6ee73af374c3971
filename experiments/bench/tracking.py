"""Benchmark: complete closed-loop lane changes per second (5 s of driving, RK4, controller at 100 Hz),
JAX (one compiled lax.scan, vmapped in chunks; the batch split over concurrent calls from host threads on
one device, jaxdrive.host_threads; "jax-one-call": the batch as a single execution) against a NumPy time
loop of the same model written independently here (vectorised over the batch); "jax-sharded" splits the
batch over 2 host-CPU devices (shard_map, one per core). The NumPy loop is timed on a shorter horizon and its rate
scaled to 5 s of driving (its cost is linear in the horizon).

Usage: python experiments/bench/tracking.py [--json] [--quick] [--mode full|rolling|both]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:  # 2 host devices for the jax-sharded impl
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=2").strip()

HORIZON = 5.0  # seconds of driving per lane change
PERIOD = 0.01  # control period; the RK4 step is tracking.make_config's default for the mode (capped by its
# stability bound at the slowest speed, 8 m/s)


# ----------------------------------------------------------------------------- independent NumPy model
class NpModel:
    def __init__(self, vp, tp, cp):
        self.m, self.iz, self.iw = vp.mass, vp.yaw_inertia, vp.wheel_inertia
        self.lf, self.lr, self.L, self.h = vp.lf, vp.lr, vp.wheelbase, vp.cg_height
        self.ls, self.rw, self.g = vp.preview, vp.wheel_radius, vp.gravity
        self.B, self.C, self.D = tp.B, tp.C, tp.D
        self.s_star = np.tan(np.pi / (2 * tp.C)) / tp.B
        self.k2, self.amax, self.amin, self.steer_max = cp.speed_gain, cp.accel_max, cp.accel_min, cp.steer_max

    def mu(self, s):
        return self.D * np.sin(self.C * np.arctan(self.B * s))

    def bounds(self, beta):
        t2 = np.minimum(np.tan(beta) ** 2, self.s_star**2)
        sec2 = 1 + t2
        q = np.sqrt(np.maximum(sec2 * self.s_star**2 - t2, 0))
        num = self.m * self.g * self.lf * self.D
        up = num * (q + t2) / (self.L * self.s_star * sec2 - self.h * self.D * (q + t2))
        lo = -num * (q - t2) / (self.L * self.s_star * sec2 + self.h * self.D * (q - t2))
        return np.maximum(up, 0), np.minimum(lo, 0)

    def deriv(self, x, delta, torque, mode):
        vx, vy, r, om, psi = x[0], x[1], x[2], x[3], x[6]
        mg = self.m * self.g
        vry = vy - self.lr * r
        if mode == "full":
            wr = om * self.rw
            den = np.maximum(wr, 0.1)
            sx, sy = (vx - wr) / den, vry / den
            s = np.sqrt(sx * sx + sy * sy + 1e-12)
            mu = self.mu(s)
            murx = -mu * sx / s
            frz = mg * self.lf / (self.L - self.h * murx)
            frx = murx * frz
            fry = -mu * sy / s * frz
        else:
            beta = np.arctan2(vy, np.maximum(vx, 0.1))
            up, lo = self.bounds(beta)
            frx = np.clip(torque / (self.rw + self.iw / (self.m * self.rw)), lo, up)
            frz = (mg * self.lf + self.h * frx) / self.L
            sy = vry / np.maximum(vx, 0.1)
            s = np.sqrt(sy * sy + 1e-12)
            fry = -self.mu(s) * sy / s * frz
        ffz = mg - frz
        c, sd = np.cos(delta), np.sin(delta)
        vlat = vy + self.lf * r
        vfx, vfy = vx * c + vlat * sd, -vx * sd + vlat * c
        sfy = vfy / np.maximum(vfx, 0.1)
        sf = np.sqrt(sfy * sfy + 1e-12)
        ffy = -self.mu(sf) * sfy / sf * ffz
        dvx = (-ffy * sd + frx) / self.m + vy * r
        dvy = (ffy * c + fry) / self.m - vx * r
        dr = (ffy * c * self.lf - fry * self.lr) / self.iz
        dom = (torque - frx * self.rw) / self.iw if mode == "full" else dvx / self.rw
        cp_, sp_ = np.cos(psi), np.sin(psi)
        return np.stack([dvx, dvy, dr, dom, vx * cp_ - vy * sp_, vx * sp_ + vy * cp_, r])

    def run(self, x, tab, idx, G, H, v_ref, n_ctrl, sub, dt, mode, window=16):
        tx, ty, th, tk = tab
        b = np.arange(x.shape[1])
        n = tx.shape[1]
        max_e = np.zeros(x.shape[1])
        for _ in range(n_ctrl):
            cand = np.clip(idx[:, None] + np.arange(-window, window + 1)[None], 0, n - 1)
            d2 = (tx[b[:, None], cand] - x[4][:, None]) ** 2 + (ty[b[:, None], cand] - x[5][:, None]) ** 2
            j = cand[b, np.argmin(d2, axis=1)]
            best = None
            for k in (np.clip(j - 1, 0, n - 2), np.clip(j, 0, n - 2)):
                dx, dy = tx[b, k + 1] - tx[b, k], ty[b, k + 1] - ty[b, k]
                l2 = dx * dx + dy * dy
                px, py = x[4] - tx[b, k], x[5] - ty[b, k]
                t = np.clip((px * dx + py * dy) / l2, 0, 1)
                dist = (px - t * dx) ** 2 + (py - t * dy) ** 2
                e = (dx * py - dy * px) / np.sqrt(l2)
                cur = (dist, k, t, e)
                if best is None:
                    best = cur
                else:
                    use = cur[0] < best[0]
                    best = tuple(np.where(use, c_, b_) for c_, b_ in zip(cur, best))
            _, k, t, e = best
            k = k.astype(int)
            ht = th[b, k] + t * (th[b, k + 1] - th[b, k])
            rho = tk[b, k] + t * (tk[b, k + 1] - tk[b, k])
            dpsi = np.arctan2(np.sin(ht - x[6]), np.cos(ht - x[6]))
            dyp = -(e - self.ls * np.sin(dpsi))
            beta = np.arctan2(x[1], np.maximum(x[0], 0.1))
            delta = G[:, 0] * beta + G[:, 1] * x[2] + G[:, 2] * dyp + G[:, 3] * dpsi + H * rho
            delta = np.clip(delta, -self.steer_max, self.steer_max)
            up, lo = self.bounds(beta)
            a_lo, a_hi = np.maximum(lo / self.m, self.amin), np.minimum(up / self.m, self.amax)
            a = np.clip(self.k2 * (v_ref - x[0]), a_lo, a_hi)
            torque = a * (self.rw * self.m + self.iw / self.rw)
            for _ in range(sub):
                k1 = self.deriv(x, delta, torque, mode)
                k2 = self.deriv(x + 0.5 * dt * k1, delta, torque, mode)
                k3 = self.deriv(x + 0.5 * dt * k2, delta, torque, mode)
                k4 = self.deriv(x + dt * k3, delta, torque, mode)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            idx = j
            max_e = np.maximum(max_e, np.abs(e))
        return x, max_e


# ---------------------------------------------------------------------------------------------- bench
def setup(n, seed=0):
    import jax
    import jax.numpy as jnp

    from jaxdrive import tracking
    from jaxdrive.params import VehicleParams

    rng = np.random.default_rng(seed)
    kap_set = np.array([0.02, 0.03, 0.04, 0.05])
    sp = rng.uniform(8.0, 12.0, n)
    kid = rng.integers(0, len(kap_set), n)
    tabs = [tracking.lane_change_path(4.0, k, n=501) for k in kap_set]
    tab = jax.tree.map(lambda *a: jnp.stack(a)[jnp.asarray(kid)], *tabs)
    # gains designed on a speed grid, scheduled per run at its own speed (one LQR per grid point)
    grid = np.arange(8.0, 12.01, 0.5)
    sched = tracking.design_gains(grid)
    G = np.stack([np.interp(sp, grid, np.asarray(sched.G)[:, i]) for i in range(4)], 1)
    H = np.interp(sp, grid, np.asarray(sched.H))
    from jaxdrive.kernels import control

    gains = control.Gains(jnp.asarray(sp[:, None], jnp.float32), jnp.asarray(G[:, None], jnp.float32),
                          jnp.asarray(H[:, None], jnp.float32))
    x0 = tracking.initial_states(sp, VehicleParams())
    return sp, tab, gains, x0, G, H


def bench_jax(n, mode, quick, devices=1, threads=None):
    import jax
    import jax.numpy as jnp
    from harness import time_call

    from jaxdrive import tracking
    from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

    sp, tab, gains, x0, _, _ = setup(n)
    cfg = tracking.make_config(HORIZON, 8.0, mode, None, record=False)
    params = (VehicleParams(), TyreParams(), ControllerParams())
    fn = tracking.compiled_runner(cfg, *params, devices=devices, threads=threads)
    args = (x0, tab, gains, jnp.asarray(sp, jnp.float32), *params)
    t0 = time.perf_counter()
    fn = fn.precompile(*args) if devices == 1 else fn.lower(*args).compile()  # AOT: compile timed on its own
    compile_s = time.perf_counter() - t0
    m, _ = jax.block_until_ready(fn(*args))
    best = time_call(fn, *args, repeats=1 if quick else 2, warmup=0)
    return n / best, float(np.mean(np.asarray(m.completed))), compile_s, cfg, m


def bench_numpy(n, mode, cfg, t_np):
    from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

    sp, tab, _, x0, G, H = setup(n)
    model = NpModel(VehicleParams(), TyreParams(), ControllerParams())
    tabn = tuple(np.asarray(getattr(tab, f), float) for f in ("x", "y", "heading", "curvature"))
    sub, dt = cfg.sub_steps, cfg.dt
    n_ctrl = max(1, int(round(t_np / PERIOD)))
    x = np.asarray(x0, float).T.copy()
    t0 = time.perf_counter()
    model.run(x, tabn, np.zeros(n, int), G, H, sp, n_ctrl, sub, dt, mode)
    el = time.perf_counter() - t0
    return n / (el * HORIZON / (n_ctrl * PERIOD))


def parity(cfg):
    """Max |Y_jax - Y_numpy| after 1 s of closed-loop driving, 8 runs (sanity check of the baseline)."""
    import jax
    import jax.numpy as jnp
    from jaxdrive.kernels import control

    from jaxdrive.params import ControllerParams, TyreParams, VehicleParams

    vp, tp, cp = VehicleParams(), TyreParams(), ControllerParams()
    mode, dt, sub = cfg.mode, cfg.dt, cfg.sub_steps
    sp, tab, gains, x0, G, H = setup(8)
    f = jax.jit(jax.vmap(lambda x, t, g, v: control.lane_change_closed_loop(
        x, t, g, v, vp, tp, cp, dt=dt, n_records=101, record_every=1, sub_steps=sub, mode=mode)[1]))
    tr = f(x0, tab, gains, jnp.asarray(sp, jnp.float32))
    tabn = tuple(np.asarray(getattr(tab, fl), float) for fl in ("x", "y", "heading", "curvature"))
    xn, _ = NpModel(vp, tp, cp).run(np.asarray(x0, float).T.copy(), tabn, np.zeros(8, int), G, H, sp, 100, sub, dt,
                                    mode)
    return float(np.max(np.abs(np.asarray(tr.Y)[:, 100] - xn[5]))), float(np.max(np.abs(np.asarray(tr.Y)[:, 100])))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--mode", choices=["full", "rolling", "both"], default="both")
    ap.add_argument("--n", type=int, default=None)
    a = ap.parse_args(argv)
    n = a.n or (256 if a.quick else 4096)
    t_np = 0.05 if a.quick else 0.5
    log = sys.stderr if a.json else sys.stdout
    from harness import emit, result

    results = []
    modes = ["full", "rolling"] if a.mode == "both" else [a.mode]
    import jax

    n_dev = 2 if len(jax.devices()) >= 2 and n % 2 == 0 else 1
    from jaxdrive import host_threads

    jax_threads = host_threads.SplitBatch(None, 1).plan(n)[0]
    for mode in modes:
        per_s, done, comp, cfg, m1 = bench_jax(n, mode, a.quick)
        one_per_s, _, one_comp, _, m0 = bench_jax(n, mode, a.quick, threads=1)
        same = bool(np.array_equal(np.asarray(m0.max_lateral_error), np.asarray(m1.max_lateral_error)))
        np_per_s = bench_numpy(n, mode, cfg, t_np)
        dev, ymax = parity(cfg)
        print(f"[{mode}] parity: max |Y_jax - Y_numpy| after 1 s = {dev:.2e} m (|Y| up to {ymax:.2f} m)", file=log)
        print(f"[{mode}, dt {cfg.dt * 1e3:g} ms, {HORIZON:g} s] jax {per_s:.1f} lane changes/s (compile {comp:.1f} s, "
              f"completed {done:.3f}); numpy {np_per_s:.2f}/s (timed over {t_np:g} s, scaled); "
              f"ratio {per_s / np_per_s:.1f}x", file=log)
        print(f"[{mode}] jax-one-call (the batch as one execution) {one_per_s:.1f}/s (compile {one_comp:.1f} s), "
              f"ratio {one_per_s / np_per_s:.1f}x; jax ({jax_threads} threads) / one call {per_s / one_per_s:.2f}x, "
              f"same bits {same}", file=log)
        results.append(result("jax", n, per_s, compile_s=comp, threads=jax_threads, mode=mode, dt=cfg.dt,
                              horizon_s=HORIZON, completed=done, parity_m=dev))
        results.append(result("jax-one-call", n, one_per_s, compile_s=one_comp, mode=mode, dt=cfg.dt,
                              horizon_s=HORIZON, threads=1, same_bits_as_jax=same))
        results.append(result("numpy", n, np_per_s, mode=mode, dt=cfg.dt, horizon_s=HORIZON, timed_s=t_np))
        if n_dev > 1:
            sh_per_s, sh_done, sh_comp, _, m2 = bench_jax(n, mode, a.quick, devices=n_dev)
            diff = float(np.max(np.abs(np.asarray(m2.max_lateral_error) - np.asarray(m1.max_lateral_error))))
            print(f"[{mode}] jax-sharded ({n_dev} devices) {sh_per_s:.1f} lane changes/s (compile {sh_comp:.1f} s); "
                  f"ratio {sh_per_s / np_per_s:.1f}x vs numpy, {sh_per_s / per_s:.2f}x vs jax; "
                  f"max |diff| of max lateral error vs jax {diff:.1e} m", file=log)
            results.append(result("jax-sharded", n, sh_per_s, compile_s=sh_comp, mode=mode, dt=cfg.dt,
                                  horizon_s=HORIZON, devices=n_dev,
                                  completed=sh_done, max_lateral_error_diff_vs_jax=diff))
    emit("lane_changes", results, a.json, issue=4, bench="tracking")
    return 0


if __name__ == "__main__":
    sys.exit(main())
