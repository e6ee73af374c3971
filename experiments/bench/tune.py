"""Benchmark: differentiable gain tuning (jaxdrive.workflows.tune): compile time of the first gradient, gradient step vs
forward pass of the same batch (scans checkpointed per controller step and RK4 stage), peak memory, and gradient
tuning (optax) against CMA-ES (evosax) on the same objective, batch and wall-clock budget.

Default size: 64 lane changes x 8.5 s at dt 5 ms (rolling mode, controller at 100 Hz). ``final_cost_vs_cma``: the
gradient run's final training cost over CMA-ES's on the same budget. ``--modes``: CPU time of one gradient by
reverse mode with checkpoints per controller step and RK4 stage (the default), per segment, per segment, step and
stage, without checkpoints, with the hand-written RK4 adjoint (kernels.rk4_adjoint, "vjp" and "jacobian", no
controller-step checkpoints) and by forward mode (a jvp per parameter, vmapped over the parameter basis), each over
the forward pass (``gradient_modes``).
``--host-devices K``: the host split into K XLA devices (re-runs itself with XLA_FLAGS set); the timed forward and
gradient then split the batch over them (tune.compiled devices=K), and the same two programs on one device are
timed beside them (``one_device``); the race runs on one device. ``--cores K``: the process restricted to K of its
CPUs (os.sched_setaffinity, before JAX starts), as ``taskset`` would.
Usage: python experiments/bench/tune.py [--json] [--quick] [--n N] [--steps S] [--parametrisation P] [--out DIR]
       [--modes] [--host-devices K] [--cores K]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from harness import emit, peak_rss_mb, result, time_call
from jax.flatten_util import ravel_pytree

from jaxdrive.errors import ParameterError, check_int, flag_int
from jaxdrive.workflows import tune


def cpu_time_call(fn, *args, repeats=3):
    """Least process CPU time (user + system, all threads) of fn(*args) over repeats: less sensitive to other
    processes sharing the cores than wall time."""
    def cpu():
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    best = float("inf")
    for _ in range(repeats):
        c0 = cpu()
        jax.block_until_ready(fn(*args))
        best = min(best, cpu() - c0)
    return best


def _modes(spec, theta, batch, fwd_cpu):
    """CPU time of one gradient over one forward pass, alternating the formulations in turn: reverse mode with
    checkpoints per controller step and RK4 stage (as ``tune`` runs), per segment of spec.segment steps, per
    segment, step and stage, without checkpoints, the RK4 adjoint ("vjp", "jacobian"), and forward mode (one jvp
    per parameter, vmapped over the basis of the parameters, the tangents carried through the same scans); the
    least of 10 calls each."""
    nominal = tune.nominal_params()

    def loss(cfg):
        return lambda th, b: tune.batch_cost(th, b, nominal, spec, cfg)[0]

    cfgs = {"reverse_step_stage_remat": {}, "reverse_remat": dict(remat=True, step_remat=False, stage_remat=False),
            "reverse_segment_step_stage_remat": dict(remat=True),
            "reverse_no_remat": dict(step_remat=False, stage_remat=False),
            "reverse_adjoint_vjp": dict(adjoint="vjp", step_remat=False),
            "reverse_adjoint_jacobian": dict(adjoint="jacobian", step_remat=False)}
    cfgs = {k: tune.loop_config(spec, nominal[2], **kw) for k, kw in cfgs.items()}
    plain = cfgs["reverse_no_remat"]
    flat, unravel = ravel_pytree(theta)

    def forward_mode(th, b):
        f = lambda x: loss(plain)(unravel(x), b)
        x = ravel_pytree(th)[0]
        vals, tangents = jax.vmap(lambda v: jax.jvp(f, (x,), (v,)))(jnp.eye(x.shape[0], dtype=x.dtype))
        return vals[0], unravel(tangents)

    fns = {k: jax.jit(jax.value_and_grad(loss(c))) for k, c in cfgs.items()}
    fns["forward_mode"] = jax.jit(forward_mode)
    for f in fns.values():
        jax.block_until_ready(f(theta, batch))  # compile
    best = {k: float("inf") for k in fns}
    for _ in range(10):  # A/B in turn: load changes hit every formulation alike
        for k, f in fns.items():
            best[k] = min(best[k], cpu_time_call(f, theta, batch, repeats=1))
    out = {k: v / fwd_cpu for k, v in best.items()}
    out["parameters"] = int(flat.shape[0])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="8 lane changes x 4 s, 6 steps")
    ap.add_argument("--n", type=flag_int(1, 4096), default=None, help="lane changes per batch (1-4096)")
    ap.add_argument("--steps", type=flag_int(1, 100_000), default=None, help="gradient steps of the tuning race")
    ap.add_argument("--parametrisation", choices=["lqr", "gain", "schedule"], default="schedule")
    ap.add_argument("--no-race", action="store_true", help="skip the gradient vs CMA-ES tuning race")
    ap.add_argument("--out", default=None, help="folder for the race's outputs (default: a temporary folder)")
    ap.add_argument("--modes", action="store_true", help="also time the other checkpoint placements and forward mode")
    ap.add_argument("--host-devices", type=flag_int(1, 1024), default=1,
                    help="split the host into K XLA devices and the batches over them (default 1)")
    ap.add_argument("--cores", type=int, default=None,
                    help="restrict the process to K of its CPUs before JAX starts (default: all)")
    a = ap.parse_args(argv)
    try:  # every numeric flag in its range before any work (ParameterError names the flag and the range)
        for flag, v, lo, hi in (("--n", a.n, 1, 4096), ("--steps", a.steps, 1, 100_000),
                                ("--host-devices", a.host_devices, 1, 1024)):
            if v is not None:
                check_int(flag, v, lo, hi)
    except ParameterError as e:
        ap.error(str(e))
    if a.cores is not None:
        cpus = sorted(os.sched_getaffinity(0))
        if not 1 <= a.cores <= len(cpus):
            ap.error(f"--cores: in [1, {len(cpus)}], got {a.cores}")
        os.sched_setaffinity(0, cpus[:a.cores])
    if a.host_devices > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
               + f" --xla_force_host_platform_device_count={a.host_devices}"}
        return subprocess.run([sys.executable, os.path.abspath(__file__), *(argv or sys.argv[1:])], env=env).returncode
    log = sys.stderr if a.json else sys.stdout
    n = a.n or (8 if a.quick else 64)
    steps = a.steps or (6 if a.quick else 30)
    devices = min(a.host_devices, len(jax.local_devices()))
    if n % devices:
        ap.error(f"--n: a multiple of --host-devices {devices}, got {n}")
    spec = tune.spec_from_dict({"train": {"n": n}, "heldout": {"n": n}, "duration": 4.0 if a.quick else 8.5,
                                "dt": 5e-3, "mode": "rolling", "parametrisation": a.parametrisation, "steps": steps,
                                "checkpoint_every": 10, "eval_every": 5})
    batch, _ = tune.make_batch(spec.train, spec)
    theta = tune.initial_theta(spec)
    fn = tune.compiled(spec, devices=devices)
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    jax.block_until_ready(fn.value(theta, batch))
    first_fwd = time.perf_counter() - t0
    fwd_s = time_call(fn.value, theta, batch, repeats=2 if a.quick else 3, warmup=0)
    rss_fwd = peak_rss_mb()
    t0 = time.perf_counter()
    jax.block_until_ready(fn.value_and_grad(theta, batch))
    first_grad = time.perf_counter() - t0
    grad_s = time_call(fn.value_and_grad, theta, batch, repeats=2 if a.quick else 3, warmup=0)
    rss_grad = peak_rss_mb()
    compile_fwd, compile_grad = max(first_fwd - fwd_s, 0.0), max(first_grad - grad_s, 0.0)
    fwd_cpu = grad_cpu = float("inf")
    for _ in range(3):  # in turn, so a change of load hits both
        fwd_cpu = min(fwd_cpu, cpu_time_call(fn.value, theta, batch, repeats=1))
        grad_cpu = min(grad_cpu, cpu_time_call(fn.value_and_grad, theta, batch, repeats=1))
    one = None
    if devices > 1:  # the same programs on one device, timed in turn with the sharded ones
        f1 = tune.compiled(spec, devices=1)
        jax.block_until_ready(f1.value(theta, batch))
        jax.block_until_ready(f1.value_and_grad(theta, batch))
        one = {k: float("inf") for k in ("forward_s", "gradient_s", "forward_cpu_s", "gradient_cpu_s")}
        for _ in range(3):
            for key, f in (("forward", f1.value), ("gradient", f1.value_and_grad)):
                one[key + "_s"] = min(one[key + "_s"], time_call(f, theta, batch, repeats=1, warmup=0))
                one[key + "_cpu_s"] = min(one[key + "_cpu_s"], cpu_time_call(f, theta, batch, repeats=1))
        one["gradient_over_forward"] = one["gradient_s"] / one["forward_s"]
        one["gradient_over_forward_cpu"] = one["gradient_cpu_s"] / one["forward_cpu_s"]
        print(f"one device: forward {one['forward_s']:.3f} s, gradient {one['gradient_s']:.3f} s "
              f"({one['gradient_over_forward']:.2f}x; CPU {one['gradient_over_forward_cpu']:.2f}x)", file=log)
    cfg = tune.loop_config(spec)
    print(f"{n} lane changes x {spec.duration:g} s at dt {cfg.dt * 1e3:g} ms ({cfg.n_ctrl} controller steps, "
          f"checkpoints per step and RK4 stage): compile forward {compile_fwd:.1f} s, first gradient "
          f"{compile_grad:.1f} s; forward {fwd_s:.3f} s, gradient {grad_s:.3f} s ({grad_s / fwd_s:.2f}x; CPU time "
          f"{fwd_cpu:.3f} / {grad_cpu:.3f} s = {grad_cpu / fwd_cpu:.2f}x); "
          f"peak RSS {rss0:.0f} -> {rss_fwd:.0f} (forward) -> {rss_grad:.0f} MB (gradient)", file=log)
    results = [result("forward", n, n / fwd_s, compile_s=round(compile_fwd, 2)),
               result("gradient", n, n / grad_s, compile_s=round(compile_grad, 2))]
    keys = {"compile_first_gradient_s": round(compile_grad, 2), "compile_forward_s": round(compile_fwd, 2),
            "forward_s": fwd_s, "gradient_s": grad_s, "gradient_over_forward": grad_s / fwd_s,
            "forward_cpu_s": fwd_cpu, "gradient_cpu_s": grad_cpu, "gradient_over_forward_cpu": grad_cpu / fwd_cpu,
            "peak_rss_forward_mb": round(rss_fwd, 1), "peak_rss_gradient_mb": round(rss_grad, 1),
            "n": n, "duration_s": spec.duration, "dt": cfg.dt, "mode": spec.mode,
            "parametrisation": spec.parametrisation, "host_devices": devices,
            "cores": len(os.sched_getaffinity(0))}
    if one is not None:
        keys["one_device"] = one
    if a.modes:
        keys["gradient_modes"] = _modes(spec, theta, batch, fwd_cpu)
        gm = keys["gradient_modes"]
        print(f"gradient / forward (CPU time, {gm['parameters']} parameters): " + ", ".join(
            f"{k} {v:.2f}x" for k, v in gm.items() if k != "parameters"), file=log)
    if not a.no_race:
        out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="jaxdrive-bench-tune-"))
        r = tune.run(spec, out, progress=False, figures=True, log=lambda m: print(m, file=log))
        keys.update({k: r[k] for k in ("train_cost_before", "train_cost_after", "heldout_cost_before",
                                       "heldout_cost_after", "min_stability_margin", "gradient_wall_s",
                                       "cma_final_cost", "cma_wall_s", "gradient_time_to_cma_final_s",
                                       "gradient_time_fraction_of_cma", "controller_file")})
        keys["race_out"] = str(out)
        keys["final_cost_vs_cma"] = r["train_cost_after"] / r["cma_final_cost"]
        frac = r["gradient_time_fraction_of_cma"]
        print(f"tuning race ({steps} gradient steps, {r['gradient_wall_s']:.1f} s): train cost "
              f"{r['train_cost_before']:.5g} -> {r['train_cost_after']:.5g}; CMA-ES (evosax, same budget) "
              f"{r['cma_final_cost']:.5g} after {r['cma_wall_s']:.1f} s; gradient reached it after "
              f"{r['gradient_time_to_cma_final_s']} s = {frac if frac is None else round(frac, 3)} of CMA-ES's time",
              file=log)
        cma = json.loads((out / "cma.json").read_text())
        results.append(result("tune-gradient", n, n * steps / max(r["gradient_wall_s"], 1e-9), steps=steps,
                              final_cost=r["train_cost_after"]))  # lane changes simulated (with gradient) / s
        results.append(result("tune-cma-es", n, cma["lane_changes"] / max(cma["wall"][-1], 1e-9),
                              generations=cma["generations"], final_cost=r["cma_final_cost"]))
    emit("lane_changes", results, a.json, issue=28, bench="tune", **keys)
    return 0


if __name__ == "__main__":
    sys.exit(main())
