"""Benchmark: the roofline of the kinematic highway-idm block (docs/performance.md). Each piece of
sim.rollout.block is compiled alone, vmapped over the scenes, from a state 2 s into the run (its inputs computed
by the pieces before it, as the block does): XLA's cost analysis gives its flops and bytes per vehicle-block,
the best wall time of ``--repeats`` calls its rate. The machine's ceilings are measured in the same run with
XLA:CPU on every core: a float32 matrix product (compute) and a streaming triad a = b + 3 c (memory).
``per_s``: vehicle-blocks per second of each piece; the block itself and the whole rollout (decisions
included, per vehicle-block) are rows too; ``roof_fraction``: the achieved flop/s over the roof at the piece's
intensity, the roof built from the cache triad (XLA's bytes accessed are per-fusion operands and results,
mostly cache-resident at these sizes). ``--plot F.png`` draws the roofline with both triads.

    python experiments/bench/roofline.py --json [--scenes 512] [--dt 0.1] [--repeats 10] [--plot docs/roofline.png]
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

import harness as benchmark
import jax
import jax.numpy as jnp
import traffic_ab

GEMM_N = 2048  # matrix size of the compute ceiling
TRIAD_N = {"memory": 1 << 25, "cache": 1 << 17}  # float32 elements per triad array: 128 MiB (DRAM), 512 KiB (cache)


def ceilings(repeats):
    """(flop/s of a float32 GEMM, {"memory" | "cache": bytes/s of a triad}) on this machine's XLA:CPU device; the
    cache triad's arrays (1.5 MiB in all) stay in the caches, as a block's per-fusion operands mostly do."""
    a = jax.random.normal(jax.random.key(0), (GEMM_N, GEMM_N), jnp.float32)
    gemm = jax.jit(lambda x: x @ x)
    flops = 2.0 * GEMM_N**3 / benchmark.time_call(gemm, a, repeats=repeats)
    bw = {}
    for name, n in TRIAD_N.items():
        k = max(1, (1 << 25) // n)  # small arrays: k triads in one call on the same arrays (a = 0.5 a + 3 c)
        b, c = jnp.ones(n, jnp.float32), jnp.full(n, 2.0, jnp.float32)
        triad = jax.jit(lambda b, c, k=k: jax.lax.fori_loop(0, k, lambda i, a: 0.5 * a + 3.0 * c, b))
        bw[name] = 3.0 * 4.0 * n * k / benchmark.time_call(triad, b, c, repeats=repeats)
    return flops, bw


def pieces(m, cfg, keys, scs, values, draw, apply, road, st):
    """{name: (jitted per-scene piece vmapped, its arguments)} of one block: sim.rollout.block's stages in its
    order, each fed by the ones before it."""
    ev, ro = m["sim.events"], m["sim.rollout"]
    phys, dec = (importlib.import_module(f"jaxdrive.sim.{n}") for n in ("physics", "decide"))
    sp = jax.jit(jax.vmap(draw))(keys, scs, values)
    P = apply
    vm = lambda f: jax.jit(jax.vmap(f))
    out = {}

    def piece(name, f, *args):
        out[name] = (vm(f), args)
        return out[name][0](*args)

    st1 = piece("event", lambda st, sp: ev.event_step(st, P(sp), road), st, sp)
    sd = piece("projection", lambda x: ro.frenet(x, road)[:2], st1.x)
    st2 = piece("lane changes (MOBIL)", lambda st, sp, sd: ro.lane_change_step(st, P(sp), road, cfg, sd), st1, sp, sd)
    st2 = st2._replace(leader=piece("leaders", lambda st, sd: ro.leaders_of(st, road, sd), st2, sd))
    x, acc = piece("physics", lambda st, sp, sd: phys.physics(st, P(sp), road, cfg, st.leader, cfg.steps_per_block,
                                                               sd), st2, sp, sd)
    st3 = st2._replace(x=x, acc=acc, t=st2.t + cfg.block_period)
    sdt = vm(lambda x: ro.frenet(x, road))(x)
    closed = piece("lane-change closing", lambda st, sp, sdt: dec.close_lane_changes(st, P(sp), road, *sdt),
                   st3, sp, sdt)
    piece("measures (collisions, metrics)", lambda st, sp, sdt, c: ro.finish(st, P(sp), road, cfg, sdt, c),
          st3, sp, sdt, closed)
    out["block"] = (vm(lambda st, sp: ro.block(st, P(sp), road, cfg)[0]), (st, sp))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=512, help="scenes (1-4096)")
    ap.add_argument("--dt", type=float, default=0.1, help="physics step [s]: 0.05 or 0.1")
    ap.add_argument("--repeats", type=int, default=10, help="timed calls per piece, best kept (1-100)")
    ap.add_argument("--plot", default=None, help="write the roofline figure (PNG) here")
    ap.add_argument("--json", action="store_true", help="one JSON line on stdout")
    a = ap.parse_args(argv)
    if not 1 <= a.scenes <= 4096:
        ap.error(f"--scenes must be in [1, 4096], got {a.scenes}")
    if a.dt not in (0.05, 0.1):
        ap.error(f"--dt must be 0.05 or 0.1, got {a.dt}")
    if not 1 <= a.repeats <= 100:
        ap.error(f"--repeats must be in [1, 100], got {a.repeats}")
    if a.plot is not None and not os.path.isdir(os.path.dirname(os.path.abspath(a.plot))):
        ap.error(f"--plot: the folder of {a.plot} does not exist")
    say = sys.stderr if a.json else sys.stdout
    m = traffic_ab.load()
    cfg, args, n_veh = traffic_ab.build(m, a.scenes, a.dt)
    keys, scs, values, (draw, apply), road, st = traffic_ab.block_inputs(m, cfg, args)
    n = a.scenes * n_veh  # vehicle slots: one vehicle-block each per block
    peak, bws = ceilings(a.repeats)
    bw = bws["cache"]
    print(f"ceilings: {peak:.3g} flop/s (float32 GEMM), triad {bws['memory']:.3g} B/s (memory), "
          f"{bw:.3g} B/s (cache)", file=say)
    rows = []
    for name, (f, fargs) in pieces(m, cfg, keys, scs, values, draw, apply, road, st).items():
        exe = f.lower(*fargs).compile()
        c = traffic_ab.cost_per(exe, n)
        t = benchmark.time_call(exe, *fargs, repeats=a.repeats)
        fl, by = c["flops_per_vehicle_block"], c["bytes_per_vehicle_block"]
        ai = fl / max(by, 1e-12)
        rows.append(benchmark.result("jax", n, n / t, piece=name, seconds_per_call=t, flops_per_vehicle_block=fl,
                                     bytes_per_vehicle_block=by, intensity_flops_per_byte=ai,
                                     flops_per_s=fl * n / t, bytes_per_s=by * n / t,
                                     roof_fraction=fl * n / t / min(peak, bw * ai)))
        print(f"{name:32s} {t * 1e3:8.2f} ms  {fl:9.3g} flop {by:9.3g} B per vehicle-block  "
              f"{fl * n / t:9.3g} flop/s ({rows[-1]['roof_fraction']:.1%} of the roof)", file=say)
    roll = m["sim.scenario"].compiled_scenarios(cfg, 10, threads=1)
    roll = roll.program(args[2]) if hasattr(roll, "program") else roll
    exe = roll.jitted.lower(*args).compile()
    blocks = 10 * cfg.blocks_per_decision
    t = benchmark.time_call(exe, *args, repeats=max(a.repeats // 3, 1))
    # no cost row: XLA's cost analysis counts a loop body once, so it does not give the rollout's work per block
    rows.append(benchmark.result("jax", n, n * blocks / t, piece="rollout (10 s, decisions included)",
                                 seconds_per_call=t))
    if a.plot:
        _plot(rows, peak, bws, a.plot)
    benchmark.emit("vehicle-blocks", rows, a.json, preset=traffic_ab.PRESET, scenes=a.scenes, dt=a.dt,
                   peak_flops_per_s=peak, bandwidth_bytes_per_s=bws, ridge_flops_per_byte=peak / bw,
                   load=os.getloadavg()[0])


def _plot(rows, peak, bws, path):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7.5, 5))
    pts = [r for r in rows if "intensity_flops_per_byte" in r]
    lo = min(r["intensity_flops_per_byte"] for r in pts) / 4
    hi = max(max(r["intensity_flops_per_byte"] for r in pts) * 4, 4 * peak / bws["memory"])
    xs = [lo * (hi / lo) ** (k / 200) for k in range(201)]
    for name, style in (("cache", "k-"), ("memory", "k--")):
        ax.loglog(xs, [min(peak, bws[name] * x) for x in xs], style, lw=2 if name == "cache" else 1,
                  label=f"roof: float32 GEMM {peak:.2g} flop/s, {name} triad {bws[name]:.2g} B/s")
    for r in pts:
        big = r["piece"] == "block"
        ax.loglog(r["intensity_flops_per_byte"], r["flops_per_s"], "*" if big else "o", ms=14 if big else 8,
                  label=f"{r['piece']}: {r['roof_fraction']:.1%} of the cache roof")
    ax.set_xlabel("arithmetic intensity [flop / byte] (XLA cost analysis)")
    ax.set_ylabel("achieved [flop / s] (wall clock, all cores)")
    ax.set_title(f"kinematic highway-idm block, {pts[0]['n']} vehicle slots, XLA:CPU")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
