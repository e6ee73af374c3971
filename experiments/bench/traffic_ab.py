"""Benchmark: CPU-time A/B of the kinematic highway-idm simulator in one process (time.process_time of
alternating calls), outputs compared bit for bit; compile times (wall and CPU) reported separately.

Variants (``impl``):
- default: the block's fusion barriers (sim.rollout.block: jax.lax.optimization_barrier) against the same
  program without them (the barrier traced as the identity), "jax" / "jax-no-barrier";
- ``--against REV``: the work tree ("jax") against git revision REV ("jax@REV"), that revision's package
  loaded from ``git archive`` into a temporary folder and compiled in the same process;
- ``--xla KEY=VALUE`` (repeatable): the work tree with each extra XLA:CPU compiler option ("jax+KEY=VALUE",
  one variant per option) against it without ("jax")
  without ("jax"; options as xla_options.SIMULATOR);
- every ``--dt`` given (comma list): each variant at each physics step (same simulated time: equal work).

Pieces: ``rollout`` (sim.scenario.compiled_scenarios' program, decisions included) or ``block`` (one
vmapped sim.rollout.block from a state 2 s into the run, the scene's scenario drawn inside; its XLA cost
analysis as flops and bytes per vehicle-block). Each row also splits its compile: CPU seconds of tracing
(``trace_cpu_s``), lowering (``lower_cpu_s``) and XLA (``xla_cpu_s``, and per thread ``xla_threads_cpu_s``),
with the program's ``stablehlo_lines`` and ``fusions``.

    python experiments/bench/traffic_ab.py --json [--against REV] [--piece rollout|block] [--scenes 64]
        [--seconds 10] [--dt 0.05,0.1] [--repeats 3] [--xla KEY=VALUE]
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time

import harness as benchmark
import jax
import jax.numpy as jnp
import numpy as np

PRESET = "highway-idm"
REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
WARM_BLOCKS = 20  # blocks run before the timed block call (lane changes under way)


def _purge():
    for name in [m for m in sys.modules if m == "jaxdrive" or m.startswith("jaxdrive.")]:
        del sys.modules[name]


def load(root=None):
    """jaxdrive's modules from ``root`` (a source tree; None: the installed work tree), freshly imported."""
    _purge()
    if root is not None:
        sys.path.insert(0, root)
    try:
        mods = {n: importlib.import_module(f"jaxdrive.{n}") for n in ("scenarios", "sim", "sim.scenario",
                                                                        "sim.rollout", "sim.events", "sim.state",
                                                                        "scenarios.dist")}
    finally:
        if root is not None:
            sys.path.remove(root)
    return mods


def checkout(rev, where):
    """``git archive`` of REV under ``where`` (jaxdrive.kernels lives in kernels/: linked into the package)."""
    out = subprocess.run(["git", "-C", REPO, "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", where], input=out, check=True)
    os.symlink(os.path.join(where, "kernels"), os.path.join(where, "jaxdrive", "kernels"))
    return where


def build(m, scenes, dt):
    dist = m["scenarios.dist"].preset(PRESET)
    sc = m["scenarios"].get(dist.road, n_vehicles=dist.n_vehicles)
    cfg = m["sim"].SimConfig(n_vehicles=dist.n_vehicles, dt=dt, mode="kinematic", brakes="both")
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(scenes))
    sc_, values = m["scenarios"].dist_batch(dist, keys, np.arange(scenes), 0, sc)
    args = (keys, sc_, values, sc.params, sc.road, m["sim"].overtaking_q(sc.road.n_lanes))
    return cfg, args, dist.n_vehicles


def _thread_cpu():
    """{thread id: CPU seconds} of this process's threads (Linux /proc; {} elsewhere)."""
    out = {}
    for tid in (os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else []):
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                f = fh.read().rsplit(")", 1)[1].split()
            out[tid] = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return out


def _timed_compile(jitted, *args):
    """(executable, wall s, CPU s of XLA's compile, split): the split holds CPU seconds of tracing, lowering
    and XLA's compile, the compile's CPU per thread (largest first, the threads that ran it) and the program's
    size (StableHLO lines, fusions in the optimised HLO)."""
    c0 = time.process_time()
    traced = jitted.trace(*args)
    c1 = time.process_time()
    lowered = traced.lower()
    t2, c2, th = time.perf_counter(), time.process_time(), _thread_cpu()
    exe = lowered.compile()
    t3, c3, th3 = time.perf_counter(), time.process_time(), _thread_cpu()
    per = sorted((v - th.get(k, 0.0) for k, v in th3.items()), reverse=True)
    split = {"trace_cpu_s": round(c1 - c0, 2), "lower_cpu_s": round(c2 - c1, 2), "xla_cpu_s": round(c3 - c2, 2),
             "xla_threads_cpu_s": [round(x, 2) for x in per if x >= 0.05],
             "stablehlo_lines": lowered.as_text().count("\n"), "fusions": exe.as_text().count(" fusion(")}
    return exe, t3 - t2, c3 - c2, split


def program(m, piece, scenes, seconds, dt, xla=None):
    """(call(), compile wall s, compile CPU s, cost dict | None, vehicles) of one variant; ``xla``: extra compiler
    options (added to xla_options.SIMULATOR while it compiles)."""
    opts = m["sim.rollout"].xla_options.SIMULATOR
    saved = dict(opts)
    opts.update(xla or {})
    try:
        return _program(m, piece, scenes, seconds, dt)
    finally:
        opts.clear()
        opts.update(saved)


def _program(m, piece, scenes, seconds, dt):
    cfg, args, n_veh = build(m, scenes, dt)
    if piece == "rollout":
        f = m["sim.scenario"].compiled_scenarios(cfg, seconds, threads=1)
        f = f.program(args[2]) if hasattr(f, "program") else f  # the values' program (sim.scenario.ScenarioBatch)
        exe, cw, cc, split = _timed_compile(f.jitted, *args)
        m["sim.scenario"].compiled_scenarios.cache_clear()
        return (lambda: exe(*args)), cw, cc, split, n_veh
    keys, scs, values, (draw, apply), road, st = block_inputs(m, cfg, args, warm=0)
    one = lambda key, st, scene, vals: m["sim.rollout"].block(st, apply(draw(key, scene, vals)), road, cfg)[0]
    exe, cw, cc, split = _timed_compile(jax.jit(jax.vmap(one), **m["sim.rollout"].xla_options.jit_kwargs(
        m["sim.rollout"].xla_options.SIMULATOR)), keys, st, scs, values)
    for _ in range(WARM_BLOCKS):
        st = exe(keys, st, scs, values)
    cost = {**cost_per(exe, scenes * n_veh), **split}
    return (lambda: exe(keys, st, scs, values)), cw, cc, cost, n_veh


def cost_per(exe, n):
    """XLA's cost analysis of a compiled program per ``n`` units: flops and bytes accessed."""
    ca = exe.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return {"flops_per_vehicle_block": float(ca.get("flops", 0.0)) / n,
            "bytes_per_vehicle_block": float(ca.get("bytes accessed", 0.0)) / n}


def block_inputs(m, cfg, args, warm=WARM_BLOCKS):
    """(keys, scenes, values, (draw, apply), road, state) of a scenario block: ``apply(draw(key, scene, values))``
    one scene's SimParams with its scenario drawn (as sim.scenario), ``state`` the vmapped scenes' SimState
    ``warm`` blocks into the run (lane changes under way)."""
    ev, st_mod, ro = m["sim.events"], m["sim.state"], m["sim.rollout"]
    keys, scs, values, params, road, _ = args
    draw = lambda key, scene, vals: (ev.scenario_params(key, vals, scene.s.shape[0]),
                                     (jnp.sum(scene.valid) - 1).astype(jnp.float32))
    apply = lambda scn_keep: ev.with_scenario(params, scn_keep[0]).replace(keep_tvs=scn_keep[1])

    def params_of(key, scene, vals):
        return apply(draw(key, scene, vals))

    def init(key, scene, vals):
        st = st_mod.init_state(scene, params_of(key, scene, vals), road)
        n = scene.s.shape[0]
        return st._replace(event=ev.event_log0(), lc_wish=jnp.zeros(n, jnp.float32), lc_scale=jnp.ones(n, jnp.float32))

    st = jax.jit(jax.vmap(init))(keys, scs, values)
    if warm:
        step = jax.jit(jax.vmap(lambda key, st, scene, vals: ro.block(st, params_of(key, scene, vals), road, cfg)[0]))
        for _ in range(warm):
            st = step(keys, st, scs, values)
    return keys, scs, values, (draw, apply), road, st


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=64, help="scenes (1-4096)")
    ap.add_argument("--seconds", type=int, default=10, help="simulated seconds of the rollout piece (1-600)")
    ap.add_argument("--dt", default="0.1", help="physics step(s) [s], comma list of 0.05 and 0.1")
    ap.add_argument("--repeats", type=int, default=3, help="alternating timed calls per variant (1-50)")
    ap.add_argument("--piece", default="rollout", help="rollout or block")
    ap.add_argument("--against", default=None, help="git revision compared with the work tree (default: the "
                                                    "barrier A/B)")
    ap.add_argument("--xla", action="append", default=None,
                    help="KEY=VALUE: an XLA:CPU compiler option compared with none (repeatable: one variant each)")
    ap.add_argument("--json", action="store_true", help="one JSON line on stdout")
    a = ap.parse_args(argv)
    if not 1 <= a.scenes <= 4096:
        ap.error(f"--scenes must be in [1, 4096], got {a.scenes}")
    if not 1 <= a.seconds <= 600:
        ap.error(f"--seconds must be in [1, 600], got {a.seconds}")
    try:
        dts = [float(x) for x in a.dt.split(",")]
    except ValueError:
        dts = []
    if not dts or any(x not in (0.05, 0.1) for x in dts):
        ap.error(f"--dt must be 0.05, 0.1 or both comma-separated, got {a.dt}")
    if not 1 <= a.repeats <= 50:
        ap.error(f"--repeats must be in [1, 50], got {a.repeats}")
    if a.piece not in ("rollout", "block"):
        ap.error(f"--piece must be rollout or block, got {a.piece}")
    tmp, extra = None, {}
    for opt in a.xla or []:
        key, sep, val = opt.partition("=")
        if not sep or not key:
            ap.error(f"--xla must be KEY=VALUE, got {opt}")
        num = int(val) if val.lstrip("-").isdigit() else val
        extra[f"jax+{opt}"] = {key: {"true": True, "false": False}.get(val.lower(), num)}
        try:  # an option this jaxlib's XLA lacks fails at compile: checked on a tiny program before any work
            jax.jit(lambda x: x + 1.0, compiler_options=extra[f"jax+{opt}"]).lower(1.0).compile()
        except jax.errors.JaxRuntimeError as e:
            ap.error(f"--xla must name an XLA compile option of this jaxlib with a valid value, got {opt} "
                     f"({str(e).splitlines()[0]})")
    if a.against is not None and a.xla is not None:
        ap.error("--against and --xla cannot be combined")
    if a.xla is not None:
        roots = {"jax": None, **{impl: None for impl in extra}}
    elif a.against is not None:
        ok = subprocess.run(["git", "-C", REPO, "rev-parse", "--verify", "--quiet", a.against + "^{commit}"],
                            capture_output=True).returncode == 0
        if not ok:
            ap.error(f"--against must name a git revision of {REPO}, got {a.against}")
        tmp = tempfile.TemporaryDirectory(prefix="traffic_ab_")
        roots = {f"jax@{a.against}": checkout(a.against, tmp.name), "jax": None}
    else:
        roots = {"jax-no-barrier": None, "jax": None}
    barrier = jax.lax.optimization_barrier
    fns, comp, comp_cpu, cost, n_veh = {}, {}, {}, {}, None
    for impl, root in roots.items():
        m = load(root)
        for dt in dts:
            name = impl if len(dts) == 1 else f"{impl} dt={dt:g}"
            print(f"compiling {name} ...", file=sys.stderr)
            jax.lax.optimization_barrier = (lambda x: x) if impl == "jax-no-barrier" else barrier
            try:
                fns[name], comp[name], comp_cpu[name], cost[name], n_veh = program(
                    m, a.piece, a.scenes, a.seconds, dt, extra.get(impl))
            finally:
                jax.lax.optimization_barrier = barrier
    load(None)
    if tmp is not None:
        tmp.cleanup()
    outs = {k: jax.tree.leaves(jax.block_until_ready(f())[0] if a.piece == "rollout" else f()) for k, f in
            fns.items()}
    names = list(fns)
    same = {}
    for dt in dts:
        grp = [k for k in names if len(dts) == 1 or k.endswith(f"dt={dt:g}")]
        same[f"{dt:g}"] = all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
                              for other in grp[1:] for x, y in zip(outs[grp[0]], outs[other]))
    cpu = {k: [] for k in fns}
    for _ in range(a.repeats):
        for k, f in fns.items():
            t0 = time.process_time()
            jax.block_until_ready(f())
            cpu[k].append(time.process_time() - t0)
    if a.piece == "rollout":
        work, unit = a.scenes * n_veh * a.seconds, "vehicle-seconds per CPU-second"
    else:  # one block = 0.1 s for every vehicle
        work, unit = a.scenes * n_veh * 0.1, "vehicle-seconds per CPU-second (one block)"
    rows = [benchmark.result(k, a.scenes * n_veh, work / min(cpu[k]), comp[k], compile_cpu_s=round(comp_cpu[k], 2),
                             cpu_s=[round(x, 4) for x in cpu[k]], unit=unit,
                             **({} if cost[k] is None else cost[k])) for k in fns]
    base, new = names[0], names[-1] if len(dts) == 1 else names[len(dts)]
    benchmark.emit(unit, rows, a.json, preset=PRESET, piece=a.piece, scenes=a.scenes, seconds=a.seconds,
                   dt=a.dt, against=a.against, same_bits=bool(all(same.values())), same_bits_by_dt=same,
                   load=os.getloadavg()[0], speedup=min(cpu[base]) / min(cpu[new]))


if __name__ == "__main__":
    main()
