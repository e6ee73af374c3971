"""jaxdrive's IDM / keep-right MOBIL traffic against SUMO (IDM + LC2013) on the same 5-lane road, density and
drivers: lane changes per vehicle-km, mean speed and flow at three densities (docs/model.md §9).

jaxdrive: highway-idm traffic with fixed driver parameters around the HV (kinematic level). A scene keeps its TV
count (SimParams.keep_tvs: a TV that leaves the HV's +-despawn window is replaced), so its density holds; the
initial density is set so that the window holds the requested one, and the density reported is the one measured
in the HV's +-140 m window after a warm-up. SUMO: a 5-lane ring of that density, the same IDM parameters,
vehicle types (lengths, top speeds, mix) and +-10 % desired-speed spread, LC2013 lane changing (SUMO's
default, keep-right included), warmed up before the measurement; ``--sumo-seeds`` rings pooled. Each side's
lane-change rate carries its standard error (``lane_changes_per_km_stderr``: over scenes, over rings). Needs
the optional extra ``peers``; without SUMO only the jaxdrive rows are written and the SUMO rows say why.

    python experiments/validate_sumo.py --json [--scenes 32] [--seconds 60] [--sumo-seeds 8]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from importlib import metadata

import numpy as np

from jaxdrive.errors import ParameterError, check_int, flag_int
from jaxdrive.scenarios import dist as sd
from jaxdrive.scenarios import runs
from jaxdrive.sim import design
from jaxdrive.sim.config import SimParams

DRIVER = dict(v0=30.0, T=1.5, s0=2.0, a=1.5, b=2.0, politeness=0.2, b_safe=4.0, threshold=0.2)
WINDOW = 140.0  # half-width of the HV window that measures jaxdrive's density [m]
JAX_WARMUP = 20.0  # seconds of each jaxdrive scene left out of the measurement [s]
GOALS = {"lane_changes_per_km": 0.25, "mean_speed": 0.10, "flow": 0.10}


def lane_change_breakdown(v, valid, sig, block=0.1, start=0):
    """Lane-change starts of TVs (signal onsets) per vehicle-km by the vehicle's age in the scene (0-10, 10-30,
    over 30 s), the keep-right (rightward) share, and of successive changes of one vehicle the median interval
    and the share that reverses direction within 10 s (ping-pong); records before ``start`` left out."""
    tv = valid[:, :, 1:]
    age = np.zeros(tv.shape)
    for t in range(1, tv.shape[1]):
        age[:, t] = np.where(tv[:, t] & tv[:, t - 1], age[:, t - 1] + block, 0.0)
    tv[:, :start] = False
    on = (sig[:, 1:, 1:] != 0) & (sig[:, :-1, 1:] == 0) & tv[:, 1:]
    a_on = age[:, 1:][on]
    out = {}
    for lo, hi in ((0, 10), (10, 30), (30, np.inf)):
        m = (age[:, 1:] >= lo) & (age[:, 1:] < hi) & tv[:, 1:]
        km = float((v[:, 1:, 1:] * m).sum() * block / 1000.0)
        out[f"per_km_age_{lo}_{hi:g}s"] = float(((a_on >= lo) & (a_on < hi)).sum() / max(km, 1e-9))
    gaps, rev = [], []
    for b, n in zip(*np.nonzero(on.any(axis=1))):
        ts = np.nonzero(on[b, :, n])[0]
        for k in range(1, len(ts)):
            if age[b, ts[k] + 1, n] > (ts[k] - ts[k - 1]) * block:  # the same vehicle (no respawn between)
                gaps.append((ts[k] - ts[k - 1]) * block)
                rev.append(np.sign(sig[b, ts[k] + 1, n + 1]) != np.sign(sig[b, ts[k - 1] + 1, n + 1]))
    gaps, rev = np.asarray(gaps), np.asarray(rev, bool)
    out["repeat_median_s"] = float(np.median(gaps)) if len(gaps) else None
    out["reversal_within_10s_share"] = float((rev & (gaps < 10)).sum() / max(len(gaps), 1))
    return out


def jax_rows(density, scenes, seconds, dt):
    """jaxdrive's row at a target window density [veh/km/lane] (the initial one scaled from the placement span
    to the despawn window)."""
    init = density * 2.0 * design_despawn() / 1000.0 / sd.SPAN_KM
    spec = {"name": f"validate-{density:g}", "road": "dense", "n_vehicles": 48,
            "parameters": {"density": init, "mu": "dry", "event": "none", "tv_frac_idm": 1.0,
                           "tv_frac_aggressive": 0.0, "idm_v0": DRIVER["v0"], "idm_T": DRIVER["T"],
                           "idm_s0": DRIVER["s0"], "idm_a": DRIVER["a"], "idm_b": DRIVER["b"],
                           "mobil_politeness": DRIVER["politeness"], "mobil_b_safe": DRIVER["b_safe"],
                           "mobil_threshold": DRIVER["threshold"]}}
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(spec, f)
    rs = runs.run_spec(scenario_dist=f.name, scenes=scenes, seconds=seconds, mode="kinematic", dt=dt)
    os.unlink(f.name)
    summ, rec, sc = runs.simulate(rs, record=True)
    k0 = int(round(JAX_WARMUP / 0.1))
    s, v, valid, sig = (np.asarray(a) for a in (rec.s, rec.v, rec.valid, rec.signal))
    parts = lane_change_breakdown(v, valid.copy(), sig, start=k0)
    s, v, valid, sig = s[:, k0:], v[:, k0:], valid[:, k0:], sig[:, k0:]
    tv = valid[:, :, 1:]
    near = tv & (np.abs(s[:, :, 1:] - s[:, :, :1]) <= WINDOW)
    n_lanes = sc.road.n_lanes
    dens = near.sum(axis=2).mean() / (2 * WINDOW / 1000.0 * n_lanes)
    km = float((v[:, :, 1:] * tv).sum() * 0.1 / 1000.0)
    on = (sig[:, 1:, 1:] != 0) & (sig[:, :-1, 1:] == 0) & tv[:, 1:]
    speed = float((v[:, :, 1:] * near).sum() / near.sum())
    right = float((on & (sig[:, 1:, 1:] < 0)).sum() / max(on.sum(), 1))
    per_scene = on.sum(axis=(1, 2)) / np.maximum((v[:, :, 1:] * tv).sum(axis=(1, 2)) * 0.1 / 1000.0, 1e-9)
    return dict(impl="jax", density=float(dens), lane_changes_per_km=float(on.sum() / km), mean_speed=speed,
                flow=float(dens * speed * 3.6), keep_right_share=right, scenes=scenes,
                lane_changes_per_km_stderr=float(np.std(per_scene, ddof=1) / np.sqrt(scenes)) if scenes > 1 else None,
                vehicle_km=km, collisions=int(summ["aggregate"]["collisions"]), initial_density=init,
                **parts)


def design_despawn():
    """The simulator's despawn distance (half the window a scene's TVs stay in) [m]."""
    return float(SimParams.despawn)


def sumo_home():
    """SUMO's install folder from the eclipse-sumo distribution (None when absent), found without importing its
    ``sumo`` package (experiments/bench/sumo.py shadows that name)."""
    try:
        return str(metadata.distribution("eclipse-sumo").locate_file("sumo"))
    except metadata.PackageNotFoundError:
        return None


def _sumo_net(d, circumference, n_lanes, home):
    r = circumference / (2 * np.pi)
    arc = lambda a0, a1: " ".join(f"{r * np.cos(a):.2f},{r * np.sin(a):.2f}" for a in np.linspace(a0, a1, 40))
    with open(f"{d}/n.nod.xml", "w") as f:
        f.write(f'<nodes><node id="a" x="{r:.2f}" y="0"/><node id="b" x="{-r:.2f}" y="0"/></nodes>')
    with open(f"{d}/e.edg.xml", "w") as f:
        f.write(f'<edges><edge id="ab" from="a" to="b" numLanes="{n_lanes}" speed="50" shape="{arc(0, np.pi)}"/>'
                f'<edge id="ba" from="b" to="a" numLanes="{n_lanes}" speed="50" shape="{arc(np.pi, 2 * np.pi)}"/>'
                '</edges>')
    subprocess.run([os.path.join(home, "bin", "netconvert"), "-n", f"{d}/n.nod.xml", "-e",
                    f"{d}/e.edg.xml", "-o", f"{d}/net.xml", "--no-warnings", "--no-turnarounds"], check=True,
                   capture_output=True, timeout=300)


def sumo_row(density, seconds, warmup, dt, circumference=2000.0, n_lanes=5, seed=1, measure=True, drivers=None,
             insert_all=False):
    """SUMO on the ring: the validation row, or with measure=False only the timed stepping (vehicles running at
    the window's start and end, collisions, run_s). ``drivers``: IDM parameter sets (dicts like DRIVER, one
    vehicle-type mix each, equally likely) instead of DRIVER; ``insert_all``: every vehicle inserted at its
    departPos at t = 0 without SUMO's insertion checks (else vehicles wait for a safe gap)."""
    home = sumo_home()
    try:
        import libsumo as traci  # noqa: PLC0415
    except ImportError:
        import traci  # noqa: PLC0415
    d = tempfile.mkdtemp()
    _sumo_net(d, circumference, n_lanes, home)
    tt = design.TYPE_TABLE
    drivers = [DRIVER] if drivers is None else list(drivers)
    types = "".join(
        f'<vType id="t{k}d{j}" carFollowModel="IDM" laneChangeModel="LC2013" accel="{dv["a"]}" decel="{dv["b"]}"'
        f' emergencyDecel="9" tau="{dv["T"]}" minGap="{dv["s0"]}" length="{tt["length"][k]}"'
        f' maxSpeed="{min(dv["v0"], tt["v_max"][k])}" speedFactor="normc(1,0.0577,0.9,1.1)" delta="4"'
        f' probability="{design.TYPE_PROBS[k] / len(drivers)}"/>' for j, dv in enumerate(drivers) for k in range(3))
    checks = ' insertionChecks="none"' if insert_all else ""
    n = int(round(density * circumference / 1000.0 * n_lanes))
    rng = np.random.default_rng(seed)
    veh = []
    per_lane = int(np.ceil(n / n_lanes))
    for j in range(n):
        lane, slot = j % n_lanes, j // n_lanes
        pos = (slot + 0.5 * rng.uniform()) * circumference / per_lane
        edge, p = ("ab", pos) if pos < circumference / 2 else ("ba", pos - circumference / 2)
        veh.append(f'<vehicle id="v{j}" type="mix" route="r_{edge}" depart="0" departLane="{lane}"'
                   f' departPos="{min(p, circumference / 2 - 1):.1f}" departSpeed="avg"{checks}/>')
    with open(f"{d}/r.rou.xml", "w") as f:
        f.write(f'<routes><vTypeDistribution id="mix">{types}</vTypeDistribution>'
                '<route id="r_ab" edges="ab ba" repeat="1000"/><route id="r_ba" edges="ba ab" repeat="1000"/>'
                + "".join(veh) + "</routes>")
    traci.start([os.path.join(home, "bin", "sumo"), "-n", f"{d}/net.xml", "-r", f"{d}/r.rou.xml",
                 "--step-length", str(dt), "--no-step-log", "--no-warnings", "--seed", str(seed),
                 "--collision.action", "warn", "--time-to-teleport", "-1"])
    t0 = time.perf_counter()
    try:
        for _ in range(max(int(warmup / dt), 1)):
            traci.simulationStep()
        ids = traci.vehicle.getIDList()
        if not measure:
            collisions = 0
            t1 = time.perf_counter()
            for _ in range(int(seconds / dt)):
                traci.simulationStep()
                collisions += traci.simulation.getCollidingVehiclesNumber()
            run_s = time.perf_counter() - t1
            return dict(vehicles=len(ids), vehicles_end=traci.vehicle.getIDCount(), requested=n,
                        collisions=int(collisions), run_s=run_s)
        last = {i: (traci.vehicle.getRoadID(i), traci.vehicle.getLaneIndex(i)) for i in ids}
        changes = right = 0
        dist = speed_sum = samples = 0.0
        collisions = 0
        for _ in range(int(seconds / dt)):
            traci.simulationStep()
            collisions += traci.simulation.getCollidingVehiclesNumber()
            for i in ids:
                road, lane = traci.vehicle.getRoadID(i), traci.vehicle.getLaneIndex(i)
                if road == last[i][0] and lane != last[i][1]:
                    changes += 1
                    right += lane < last[i][1]  # SUMO's lane 0 is the rightmost
                last[i] = (road, lane)
                v = traci.vehicle.getSpeed(i)
                dist += v * dt
                speed_sum += v
                samples += 1
    finally:
        traci.close()
    km = dist / 1000.0
    speed = speed_sum / samples
    dens = len(ids) / (circumference / 1000.0 * n_lanes)
    return dict(impl="sumo", density=float(dens), lane_changes_per_km=changes / km, mean_speed=float(speed),
                flow=float(dens * speed * 3.6), keep_right_share=right / max(changes, 1), vehicle_km=km,
                collisions=int(collisions), wall_s=time.perf_counter() - t0)


def sumo_pooled(density, seconds, warmup, dt, seeds):
    """SUMO's validation row over ``seeds`` rings (seeds 1..K: placements, speed factors, LC2013's draws), pooled:
    lane changes over all vehicle-km, mean speed and density averaged; ``lane_changes_per_km_stderr`` the
    standard error of the per-ring rate (one ring of ~100 vehicles carries ~100-250 changes, and rings differ
    by more than their counting noise)."""
    rows = [sumo_row(density, seconds, warmup, dt, seed=k) for k in range(1, seeds + 1)]
    km = sum(r["vehicle_km"] for r in rows)
    changes = sum(r["lane_changes_per_km"] * r["vehicle_km"] for r in rows)
    right = sum(r["keep_right_share"] * r["lane_changes_per_km"] * r["vehicle_km"] for r in rows)
    dens = float(np.mean([r["density"] for r in rows]))
    speed = float(np.mean([r["mean_speed"] for r in rows]))
    per = [r["lane_changes_per_km"] for r in rows]
    return dict(impl="sumo", density=dens, lane_changes_per_km=changes / km, mean_speed=speed,
                flow=dens * speed * 3.6, keep_right_share=right / max(changes, 1e-9), seeds=seeds,
                lane_changes_per_km_stderr=float(np.std(per, ddof=1) / np.sqrt(seeds)) if seeds > 1 else None,
                lane_changes_per_km_by_seed=per, vehicle_km=km, collisions=sum(r["collisions"] for r in rows),
                wall_s=sum(r["wall_s"] for r in rows))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--densities", default="8,14,20", help="densities to compare [veh/km/lane], comma list")
    ap.add_argument("--scenes", type=flag_int(1, 4096), default=32, help="jaxdrive scenes per density (1-4096)")
    ap.add_argument("--seconds", type=flag_int(30, 3600), default=60,
                    help="simulated seconds per scene (the first 20 left out) / SUMO measurement (30-3600)")
    ap.add_argument("--dt", type=float, default=0.1, help="step of both simulators [s] (0.05 or 0.1)")
    ap.add_argument("--sumo-seeds", type=flag_int(1, 64), default=8,
                    help="SUMO rings per density, pooled (1-64; default 8)")
    ap.add_argument("--json", action="store_true", help="one JSON line on stdout")
    a = ap.parse_args(argv)
    try:
        check_int("--scenes", a.scenes, 1, 4096), check_int("--seconds", a.seconds, 30, 3600)
        check_int("--sumo-seeds", a.sumo_seeds, 1, 64)
    except ParameterError as e:
        ap.error(str(e))
    if a.dt not in (0.05, 0.1):
        ap.error(f"--dt must be 0.05 or 0.1, got {a.dt}")
    try:
        dens = [float(x) for x in a.densities.split(",")]
    except ValueError:
        ap.error(f"--densities must be a comma list of numbers, got {a.densities!r}")
    if len(dens) < 1 or not all(sd.SCHEMA["density"].lo <= x <= sd.SCHEMA["density"].hi for x in dens):
        ap.error(f"--densities must lie in [{sd.SCHEMA['density'].lo:g}, {sd.SCHEMA['density'].hi:g}], "
                 f"got {a.densities!r}")
    have_sumo = sumo_home() is not None
    rows, compare = [], []
    for x in dens:
        print(f"jaxdrive at density {x:g} ...", file=sys.stderr)
        j = jax_rows(x, a.scenes, a.seconds, a.dt)
        rows.append(j)
        if not have_sumo:
            rows.append(dict(impl="sumo", density=x, skipped="eclipse-sumo not installed (pip install .[peers])"))
            continue
        print(f"SUMO at density {j['density']:.2f} ...", file=sys.stderr)
        s = sumo_pooled(j["density"], max(a.seconds, 120), 120.0, a.dt, a.sumo_seeds)
        rows.append(s)
        compare.append({k: (j[k] - s[k]) / s[k] for k in GOALS} | {"density": s["density"]})
    met = {k: all(abs(c[k]) <= g for c in compare) for k, g in GOALS.items()} if compare else None
    out = {"metric": "lane changes per vehicle-km, mean speed [m/s], flow [veh/h/lane]", "results": rows,
           "relative_difference": compare, "goals": GOALS, "goals_met": met, "driver": DRIVER}
    if a.json:
        print(json.dumps(out))
    else:
        for r in rows:
            print(r)
    return out


if __name__ == "__main__":
    main()
