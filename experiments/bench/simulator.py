"""Benchmark: simulated vehicle-seconds per wall-second of the continuous traffic simulator
(policy + cells + maneuvers + ORT/speed control + nonlinear single-track with Pacejka lateral tyres), for
batches of 1, 256 and 4096 scenes x 16 vehicles, rolling mode (RK4 and Heun, dt = 10 ms) and full mode
(RK4, dt = 1 ms); and, when highway-env is importable, its highway-fast-v0 (kinematic bicycle) in the same run.

One unit = one vehicle simulated for one second (valid vehicles only). Compile time excluded.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def bench_jax(batch, seconds, mode="rolling", dt=0.01, integrator="rk4", n_vehicles=16):
    import jax
    import jax.numpy as jnp

    from jaxdrive import benchmark, scenarios, sim

    sc = scenarios.get("dense", n_vehicles=n_vehicles)
    q = sim.overtaking_q(sc.road.n_lanes)
    cfg = sim.SimConfig(n_vehicles=n_vehicles, dt=dt, mode=mode, integrator=integrator)
    f = sim.compiled(cfg, seconds, True)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(batch))
    scenes = jax.jit(jax.vmap(sc.make_scene))(keys)
    t0 = time.perf_counter()
    st, _ = f(keys, scenes, sc.params, sc.road, q)
    jax.block_until_ready(st)
    first = time.perf_counter() - t0
    best = benchmark.time_call(f, keys, scenes, sc.params, sc.road, q, repeats=1, warmup=0)
    n_valid = float(np.asarray(st.valid).sum())
    return n_valid * seconds / best, {"first_call_s": round(first, 1), "wall_s": round(best, 3),
                                      "mode": mode, "dt": dt, "integrator": integrator, "seconds": seconds,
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


def main(argv=None):
    from jaxdrive import benchmark

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    out = sys.stderr if a.json else sys.stdout
    results = []
    runs = ([(1, 2), (64, 2)] if a.quick else [(1, 5), (256, 3), (4096, 2)])
    for batch, secs in runs:
        for integ in ("rk4", "heun"):
            per_s, extra = bench_jax(batch, secs, integrator=integ)
            results.append(benchmark.result("jax", batch, per_s, **extra))
            print(f"jax rolling {integ} dt=10ms  scenes={batch:5d}: {per_s:10.4g} vehicle-s/s", file=out)
    fb = 16 if a.quick else 256
    per_s, extra = bench_jax(fb, 1, mode="full", dt=0.001)
    results.append(benchmark.result("jax", fb, per_s, **extra))
    print(f"jax full rk4 dt=1ms  scenes={fb:5d}: {per_s:10.4g} vehicle-s/s", file=out)
    for freq in (None, 100):
        hw = bench_highway_env(3.0 if a.quick else 10.0, freq)
        if hw is None:
            print("highway-env not importable: peer skipped", file=out)
            break
        results.append(benchmark.result("highway-env", 1, hw[0], **hw[1]))
        print(f"highway-env highway-fast-v0 sim {hw[1]['simulation_frequency']} Hz: {hw[0]:10.4g} vehicle-s/s",
              file=out)
    peers = [r for r in results if r["impl"] == "highway-env"]
    best_jax = max(r["per_s"] for r in results if r["impl"] == "jax" and r.get("mode") == "rolling")
    for p in peers:
        print(f"ratio jax (best rolling) / highway-env @ {p['simulation_frequency']} Hz: {best_jax / p['per_s']:.1f}x",
              file=out)
    benchmark.emit("vehicle_seconds", results, a.json, issue=6, bench="simulator")


if __name__ == "__main__":
    main()
