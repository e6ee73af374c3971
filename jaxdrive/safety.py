"""Monte Carlo safety evaluation of a policy in random traffic (the installed home of the safety demo).

``monte_carlo`` runs many random dense-traffic scenes (HV + 15 TVs, 5 lanes, rolling-wheel single-track,
RK4, dt = 10 ms, decisions every 1 s) in compiled batches, writing each finished batch atomically so an
interrupted run keeps what it has (``resume`` skips finished batches). ``monte_carlo_demo`` is the demo's
safety step.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

Z95 = statistics.NormalDist().inv_cdf(0.975)


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def mean_ci(x, z=Z95):
    """Mean of x and its normal-approximation 95% interval (mean, low, high)."""
    x = np.asarray(x, float)
    m = float(x.mean())
    h = float(z * x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    return m, m - h, m + h


def monte_carlo(out_dir, scenes=1024, seconds=60, batch=256, scenario="dense", seed=0, resume=False, policy=None,
                progress=True) -> dict:
    """Random-traffic Monte Carlo of a policy (trains pi*_1 into out_dir/policy when ``policy`` is None)."""
    import jax
    from tqdm import tqdm

    from jaxdrive import io, mdp, scenarios, sim
    from jaxdrive.errors import check_int

    scenes = check_int("scenes", scenes, 1, 10**9)
    seconds = check_int("seconds", seconds, 1, 10**6)
    batch = check_int("batch", batch, 1, 10**6)
    seed = check_int("seed", seed, 0, 2**31 - 1)
    out = io.check_output_path("out", out_dir, kind="dir")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if policy is None:
        pol_dir = out / "policy"
        if not (resume and (pol_dir / "q.npz").exists()):
            res = mdp.train("overtaking", out=pol_dir, progress=progress)
            print(f"trained pi*_1: {res.transitions} transitions in {res.wall_seconds:.1f} s, predicate failures "
                  f"{res.metrics.get('style_failures')}", file=sys.stderr)
        policy = pol_dir
    q = mdp.load_policy(policy)
    sc = scenarios.get(scenario, n_vehicles=16)
    cfg = sim.SimConfig(n_vehicles=16, record=False)
    f = sim.compiled(cfg, seconds, True)
    make = jax.jit(jax.vmap(sc.make_scene))
    batch = min(batch, scenes)
    starts = list(range(0, scenes, batch))
    bar = tqdm(total=scenes, unit="scene", desc=f"monte carlo {scenario}", disable=not progress, leave=False)
    per = []
    sim_wall, timed_scenes = 0.0, 0
    for i, b0 in enumerate(starts):
        path = out / "batches" / f"scenes_{seed + b0:07d}.json"
        n_b = min(batch, scenes - b0)
        if resume and path.exists():
            per.append(json.loads(path.read_text()))
        else:
            seeds = np.arange(seed + b0, seed + b0 + batch)  # full batch: one compiled shape
            keys = jax.vmap(jax.random.PRNGKey)(jax.numpy.asarray(seeds))
            t1 = time.perf_counter()
            st, _ = f(keys, make(keys), sc.params, sc.road, q)
            jax.block_until_ready(st)
            if i > 0 or len(starts) == 1:  # the first of several batches includes the compile
                sim_wall += time.perf_counter() - t1
                timed_scenes += batch
            s = sim.summarize(jax.tree.map(lambda a, k=n_b: a[:k], st.metrics), seeds[:n_b])["per_scene"]
            io.write_json(path, s)
            per.append(s)
        bar.update(n_b)
    bar.close()
    cat = {k: sum((p[k] for p in per), []) for k in per[0]}
    n = len(cat["collisions"])
    with_coll = sum(1 for c in cat["collisions"] if c > 0)
    km = sum(cat["distance"]) / 1000.0
    ms, ms_lo, ms_hi = mean_ci(cat["mean_speed"])
    gaps = np.array([g for g in cat["min_gap"] if g is not None])
    ttcs = np.array([t for t in cat["min_ttc"] if t is not None])
    summary = {
        "scenario": scenario, "scenes": n, "seconds_per_scene": seconds, "vehicles_per_scene": 16,
        "hv_km_driven": km,
        "scenes_with_collision": with_coll, "collision_rate": with_coll / n,
        "collision_rate_ci95": wilson(with_coll, n),
        "tv_caused_collisions": int(sum(cat["tv_caused_collisions"])),
        "hv_caused_collisions": int(sum(cat["hv_caused_collisions"])),
        "collision_seeds": [s for s, c in zip(cat["seed"], cat["collisions"]) if c > 0],
        "lane_changes": int(sum(cat["lane_changes"])), "lane_changes_per_km": sum(cat["lane_changes"]) / km,
        "unsafe_actions_vetoed": int(sum(cat["unsafe_actions"])), "hard_brakes": int(sum(cat["hard_brakes"])),
        "lane_departures": int(sum(cat["lane_departures"])), "off_road": int(sum(cat["off_road"])),
        "mean_speed": ms, "mean_speed_ci95": (ms_lo, ms_hi),
        "min_gap": float(gaps.min()) if gaps.size else None,
        "min_gap_p05": float(np.percentile(gaps, 5)) if gaps.size else None,
        "min_ttc": float(ttcs.min()) if ttcs.size else None,
        "min_ttc_p05": float(np.percentile(ttcs, 5)) if ttcs.size else None,
        "simulated_vehicle_seconds_per_wall_second": (16 * seconds * timed_scenes / sim_wall)
        if sim_wall > 0 else None,
        "wall_seconds": time.perf_counter() - t0,
    }
    _mc_figure(out / "monte_carlo.png", cat, summary)
    io.write_json(out / "summary.json", summary)
    return summary


def _mc_figure(path, cat, summary):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxdrive import io

    fig, ax = plt.subplots(1, 4, figsize=(15, 3.2))
    gaps = [g for g in cat["min_gap"] if g is not None]
    ttcs = [min(t, 30.0) for t in cat["min_ttc"] if t is not None]
    ax[0].hist(gaps, bins=40, color="#4477aa")
    ax[0].set(xlabel="minimum gap to front vehicle [m]", ylabel="scenes")
    ax[1].hist(ttcs, bins=40, color="#ee6677")
    ax[1].set(xlabel="minimum time-to-collision [s] (clipped at 30)")
    ax[2].hist(cat["mean_speed"], bins=40, color="#228833")
    ax[2].set(xlabel="HV mean speed [m/s]")
    ax[3].hist(cat["lane_changes"], bins=range(0, max(cat["lane_changes"]) + 2), color="#ccbb44", align="left")
    ax[3].set(xlabel="HV lane changes per scene")
    lo, hi = summary["collision_rate_ci95"]
    fig.suptitle(f"pi*_1 in {summary['scenario']} traffic: {summary['scenes']} scenes x "
                 f"{summary['seconds_per_scene']} s, scenes with a collision {summary['scenes_with_collision']} "
                 f"(95% CI {lo:.4f}-{hi:.4f})", fontsize=10)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def monte_carlo_demo(out_dir: Path, quick: bool, resume: bool = False) -> dict:
    """The demo's safety step: random dense traffic, collision counts with intervals, a one-line summary."""
    s = monte_carlo(out_dir, scenes=64 if quick else 1024, seconds=20 if quick else 60, batch=64 if quick else 256,
                    resume=resume)
    lo, hi = s["collision_rate_ci95"]
    s["summary"] = (f"{s['scenes']} random dense scenes x {s['seconds_per_scene']} s "
                    f"({s['hv_km_driven']:.0f} HV-km): {s['scenes_with_collision']} with a collision "
                    f"(95% CI {lo:.4f}-{hi:.4f}), TV-caused {s['tv_caused_collisions']}, HV-caused "
                    f"{s['hv_caused_collisions']}; {s['unsafe_actions_vetoed']} unsafe actions vetoed by the cells.")
    return s
