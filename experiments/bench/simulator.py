"""Benchmark: simulated vehicle-seconds per wall-second of the continuous traffic simulator
(policy + cells + maneuvers + ORT/speed control + nonlinear single-track with Pacejka lateral tyres) at
1, 256 and 4096 scenes x 16 vehicles: rolling mode (RK4 and Heun, dt = 10 ms), full mode (RK4, dt = 1 ms);
"jax" splits the scenes over concurrent calls from host threads on one device (jaxdrive.host_threads;
"jax-one-call": the batch as a single execution); scenes split over 2 host devices (impl "jax-sharded",
child process with XLA_FLAGS=--xla_force_host_platform_device_count=2) and, when highway-env is importable, its
highway-fast-v0 (kinematic bicycle) in the same run, also at the kinematic level's step frequency. Fidelity
ladder: kinematic (dt 50 ms), rolling, full; and sim.scenario's IDM/MOBIL traffic (impl "jax-idm").

One unit = one vehicle simulated for one second (valid vehicles only). Compile time excluded (AOT).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import harness as benchmark
import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import scenarios, sim
from jaxdrive.scenarios import dist as sd

SHARD_DEVICES = 2


def bench_jax(batch, seconds, mode="rolling", dt=None, integrator="rk4", n_vehicles=16, sharded=False, threads=None):
    sc = scenarios.get("dense", n_vehicles=n_vehicles)
    q = sim.overtaking_q(sc.road.n_lanes)
    cfg = sim.SimConfig(n_vehicles=n_vehicles, dt=dt, mode=mode, integrator=integrator)
    f = sim.compiled_sharded(cfg, seconds) if sharded else sim.compiled(cfg, seconds, True, threads=threads)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(batch))
    scenes = jax.jit(jax.vmap(sc.make_scene))(keys)
    args = (keys, scenes, sc.params, sc.road, q)
    t0 = time.perf_counter()
    c = f.lower(*args).compile() if sharded else f.precompile(*args)  # AOT: compile timed on its own
    compile_s = time.perf_counter() - t0
    best = benchmark.time_call(c, keys, scenes, sc.params, sc.road, q, repeats=3, warmup=0)  # best of 3
    st, _ = c(keys, scenes, sc.params, sc.road, q)
    n_valid = float(np.asarray(st.valid).sum())
    return n_valid * seconds / best, {"compile_s": round(compile_s, 1), "wall_s": round(best, 3), "mode": mode,
                                      "dt": cfg.dt, "integrator": integrator, "seconds": seconds,
                                      "vehicles_per_scene": round(n_valid / batch, 2),
                                      "devices": len(jax.devices()) if sharded else 1,
                                      "threads": 1 if sharded else f.plan(batch)[0]}


def bench_scenario(batch, seconds, mode="rolling", n_vehicles=16):
    """sim.scenario path: the highway-idm preset (IDM/MOBIL TVs, per-scene drivers and density)."""
    dist = sd.preset("highway-idm").with_vehicles(n_vehicles)
    sc = scenarios.get(dist.road, n_vehicles=n_vehicles)
    cfg = sim.SimConfig(n_vehicles=n_vehicles, mode=mode, brakes="both")
    keys = jax.vmap(jax.random.PRNGKey)(jax.numpy.arange(batch))
    scenes, values = scenarios.dist_batch(dist, keys, np.arange(batch), 0, sc)
    q = sim.overtaking_q(sc.road.n_lanes)
    f = sim.compiled_scenarios(cfg, seconds)
    t0 = time.perf_counter()
    c = f.precompile(keys, scenes, values, sc.params, sc.road, q)
    compile_s = time.perf_counter() - t0
    best = benchmark.time_call(c, keys, scenes, values, sc.params, sc.road, q, repeats=3, warmup=0)
    st, _ = c(keys, scenes, values, sc.params, sc.road, q)
    n_valid = float(np.asarray(st.valid).sum())
    return n_valid * seconds / best, {"compile_s": round(compile_s, 1), "wall_s": round(best, 3), "mode": mode,
                                      "dt": cfg.dt, "integrator": "rk4", "seconds": seconds, "preset": "highway-idm",
                                      "vehicles_per_scene": round(n_valid / batch, 2)}


def bench_highway_env(seconds, sim_freq=None):
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("highway-fast-v0")
    if sim_freq is not None:
        env.unwrapped.configure({"simulation_frequency": sim_freq, "policy_frequency": 1})
    cfg = env.unwrapped.config
    env.reset(seed=0)
    steps, veh_s = 0, 0.0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(1)  # IDLE
        steps += 1
        veh_s += len(env.unwrapped.road.vehicles) / cfg["policy_frequency"]
        if term or trunc:
            env.reset(seed=steps)
    wall = time.perf_counter() - t0
    extra = {"env_steps_per_s": round(steps / wall, 1), "simulation_frequency": cfg["simulation_frequency"],
             "policy_frequency": cfg["policy_frequency"], "vehicles": cfg["vehicles_count"] + 1}
    return veh_s / wall, extra


def _sharded_child(runs):
    """Run the sharded cases in a child process with SHARD_DEVICES host devices; returns result dicts."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={SHARD_DEVICES}").strip()
    cmd = [sys.executable, os.path.abspath(__file__), "--_sharded_child", json.dumps(runs)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        print(f"sharded child failed:\n{p.stderr[-2000:]}", file=sys.stderr)
        return []
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--_sharded_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._sharded_child is not None:
        out = []
        for batch, secs, integ in json.loads(a._sharded_child):
            per_s, extra = bench_jax(batch, secs, integrator=integ, sharded=True)
            out.append(benchmark.result("jax-sharded", batch, per_s, **extra))
        print(json.dumps(out))
        return
    out = sys.stderr if a.json else sys.stdout
    results = []
    big = 64 if a.quick else 4096
    runs = ([(1, 2, "rk4"), (64, 2, "rk4"), (64, 2, "heun")] if a.quick else
            [(1, 5, "rk4"), (256, 2, "rk4"), (4096, 1, "rk4"), (4096, 1, "heun")])
    for batch, secs, integ in runs:
        per_s, extra = bench_jax(batch, secs, integrator=integ)
        results.append(benchmark.result("jax", batch, per_s, **extra))
        print(f"jax rolling {integ:4s} dt=10ms  scenes={batch:5d}: {per_s:10.4g} vehicle-s/s "
              f"(compile {extra['compile_s']} s)", file=out)
    per_s, extra = bench_jax(big, 2 if a.quick else 1, threads=1)  # the batch as one execution
    results.append(benchmark.result("jax-one-call", big, per_s, **extra))
    print(f"jax-one-call rolling rk4 dt=10ms  scenes={big:5d}: {per_s:10.4g} vehicle-s/s "
          f"(compile {extra['compile_s']} s)", file=out)
    sh = _sharded_child([(big, 2 if a.quick else 1, "rk4"), (big, 2 if a.quick else 1, "heun")])
    for r in sh:
        print(f"jax-sharded x{r['devices']} rolling {r['integrator']:4s} scenes={r['n']:5d}: {r['per_s']:10.4g} "
              "vehicle-s/s", file=out)
    results += sh
    fb = 16 if a.quick else 256
    per_s, extra = bench_jax(fb, 1, mode="full")
    results.append(benchmark.result("jax", fb, per_s, **extra))
    print(f"jax full rk4 dt=1ms  scenes={fb:5d}: {per_s:10.4g} vehicle-s/s", file=out)
    # fidelity ladder, kinematic level (dt = sim.default_dt("kinematic"), 20 Hz): the paper traffic and
    # sim.scenario's IDM/MOBIL traffic (highway-idm preset, both-axle braking)
    per_s, extra = bench_jax(big, 2, mode="kinematic")
    results.append(benchmark.result("jax", big, per_s, **extra))
    print(f"jax kinematic rk4 dt={extra['dt']:g}s scenes={big:5d}: {per_s:10.4g} vehicle-s/s", file=out)
    for mode, nb in (("kinematic", big), ("rolling", fb)):
        per_s, extra = bench_scenario(nb, 2, mode)
        results.append(benchmark.result("jax-idm", nb, per_s, **extra))
        print(f"jax-idm (highway-idm) {mode} scenes={nb:5d}: {per_s:10.4g} vehicle-s/s", file=out)
    kin_hz = int(round(1.0 / results[-2]["dt"]))
    for freq in (None, 100, kin_hz):
        hw = bench_highway_env(3.0 if a.quick else 10.0, freq)
        if hw is None:
            print("highway-env not importable: peer skipped", file=out)
            break
        results.append(benchmark.result("highway-env", 1, hw[0], **hw[1]))
        print(f"highway-env highway-fast-v0 sim {hw[1]['simulation_frequency']} Hz: {hw[0]:10.4g} vehicle-s/s",
              file=out)
    rolling_big = [r for r in results if r["impl"] in ("jax", "jax-sharded") and r.get("mode") == "rolling"
                   and r["n"] == big]
    best = max(rolling_big, key=lambda r: r["per_s"])
    best_rk4 = max((r for r in rolling_big if r["integrator"] == "rk4"), key=lambda r: r["per_s"])
    keys = {"vehicle_seconds_per_s": best["per_s"], "best_impl": f"{best['impl']} rolling {best['integrator']}",
            "vehicle_seconds_per_s_rk4": best_rk4["per_s"], "scenes": big, "vehicles_per_scene_slots": 16}
    peers = [r for r in results if r["impl"] == "highway-env"]
    if peers:
        hw0 = peers[0]  # highway-fast-v0 as shipped
        keys["highway_env_vehicle_seconds_per_s"] = hw0["per_s"]
        keys["ratio_vs_highway_env"] = best["per_s"] / hw0["per_s"]
        keys["ratio_rk4_vs_highway_env"] = best_rk4["per_s"] / hw0["per_s"]
        for p in peers:
            print(f"ratio jax (best rolling @ {big} scenes: {keys['best_impl']}) / highway-env @ "
                  f"{p['simulation_frequency']} Hz: {best['per_s'] / p['per_s']:.1f}x", file=out)
    for mode in ("kinematic", "rolling", "full"):
        rs = [r for r in results if r["impl"] in ("jax", "jax-sharded") and r.get("mode") == mode]
        keys[f"vehicle_seconds_per_s_{mode}"] = max(r["per_s"] for r in rs)
    if peers:
        matched = [p for p in peers if p["simulation_frequency"] == kin_hz] or peers[:1]
        keys["ratio_kinematic_vs_highway_env"] = keys["vehicle_seconds_per_s_kinematic"] / matched[0]["per_s"]
        keys["highway_env_matched_hz"] = matched[0]["simulation_frequency"]
    benchmark.emit("vehicle_seconds", results, a.json, issue=6, bench="simulator", **keys)


if __name__ == "__main__":
    main()
