"""Figure 14: the two overtaking scenarios of Section VI in the continuous traffic simulator.

Row 1 (fig14-overtake): no TV ahead, the HV overtakes the two trucks in the neighbouring lanes and holds
its high speed. Row 2 (fig14-brake): the HV behind a TV changes left, accelerates and brakes to keep its
gap behind a newly detected TV. Policy: the exact overtaking policy pi*_1 (value iteration, Table III w1).
Vehicle model: rolling-wheel single-track, RK4, dt = 10 ms; decisions every 1 s.
Writes fig14_<scenario>.png (frame strip), fig14_<scenario>.gif and result.json.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from jaxdrive import files, render, scenarios, sim


def run_scenario(name, seconds=None, record=True, seed=0):
    """One named scenario, one scene: (Scenario, final SimState, records)."""
    sc = scenarios.get(name)
    secs = int(round(seconds or sc.seconds))
    q = sim.overtaking_q(sc.road.n_lanes)
    cfg = sim.SimConfig(n_vehicles=sc.n_vehicles, record=record)
    f = sim.compiled(cfg, secs, False)
    st, rec = f(jax.random.PRNGKey(seed), sc.make_scene(jax.random.PRNGKey(seed)), sc.params, sc.road, q)
    return sc, st, rec


def demo_step(out_dir: Path, quick: bool) -> dict:
    """Both Figure 14 rows: frame strips, GIFs (full mode) and metrics into out_dir; returns the numbers."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = {"vehicle_model": "rolling-wheel single-track + Pacejka lateral tyres, RK4, dt = 0.01 s",
               "decision_period_s": 1.0, "policy": "exact overtaking policy pi*_1 (value iteration, w1)",
               "scenarios": {}}
    for name in ("fig14-overtake", "fig14-brake"):
        sc, st, rec = run_scenario(name, seconds=12 if quick else None)
        r = jax.tree.map(np.asarray, rec)
        summ = sim.summarize(jax.tree.map(lambda a: a[None], st.metrics))["aggregate"]
        n = r.t.shape[0]
        blocks = list(np.linspace(0, n - 1, 5 if not quick else 3).astype(int))
        render.strip_png(out / f"fig14_{name}.png", r, sc.road, sc.params, blocks, title=sc.description)
        if not quick:
            render.save_gif(out / f"fig14_{name}.gif", r, sc.road, sc.params, every=5)
        hv = {"t": r.t[::10].tolist(), "s": r.s[::10, 0].tolist(), "d": r.d[::10, 0].tolist(),
              "v": r.v[::10, 0].tolist(), "action": r.hv_action[::10].tolist()}
        results["scenarios"][name] = {"description": sc.description, "metrics": summ, "hv_trace_1s": hv,
                                      "final_speed": float(r.v[-1, 0])}
    files.write_json(out / "result.json", results)
    return results
