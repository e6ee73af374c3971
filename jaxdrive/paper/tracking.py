"""Figure 13: ORT tracking of Algorithm-2 lane changes at 10 and 7 m/s, and where tracking breaks down
against the friction limit kappa_max = mu_max g / V^2. Full vehicle mode, RK4 at dt <= 1 ms."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from jaxdrive import tracking
from jaxdrive.files import save_figure, to_jsonable, write_json

FIG13 = {10.0: [0.01, 0.03, 0.05, 0.07, 0.09], 7.0: [0.01, 0.05, 0.07, 0.10, 0.15, 0.17]}
BREAKDOWN_ERROR = 0.25  # tracking has broken down when max |e_cg| exceeds this [m]


def sweep(speeds, kappas, mode="full"):
    """Closed-loop runs over the (speed, kappa_max) grid: per speed the max errors and where tracking breaks
    down (first kappa with max |e_cg| > BREAKDOWN_ERROR); also the runs' RunConfig."""
    sp = np.repeat(speeds, len(kappas))
    ka = np.tile(kappas, len(speeds))
    res = tracking.track_batch(sp, ka, mode=mode, record=False)
    err = res["metrics"].max_lateral_error.reshape(len(speeds), len(kappas))
    out = []
    for i, v in enumerate(speeds):
        bad = np.nonzero(~(err[i] <= BREAKDOWN_ERROR))[0]
        first = int(bad[0]) if bad.size else None
        out.append({
            "speed": float(v), "kappa_limit": tracking.kappa_limit(v),
            "max_lateral_error": err[i].tolist(),
            "completed": res["metrics"].completed.reshape(len(speeds), len(kappas))[i].tolist(),
            "breakdown_kappa": None if first is None else float(kappas[first]),
            "last_tracked_kappa": float(kappas[first - 1]) if first else (float(kappas[-1]) if first is None else None),
        })
    return out, res["config"]


def demo_step(out_dir: Path, quick: bool) -> dict:
    """Figure 13 panels and the breakdown sweep into out_dir; returns the numbers."""
    import matplotlib  # slow to import: only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = time.perf_counter()
    panels = {}
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2))
    for ax, (v, ks) in zip(axes[:2], FIG13.items()):
        res = tracking.track_batch([v] * len(ks), ks, mode="full")
        tr, m = res["trajectory"], res["metrics"]
        rows = []
        for i, k in enumerate(ks):
            tab = res["tables"][i]
            ax.plot(np.asarray(tab.y), np.asarray(tab.x), "k--", lw=0.8)
            ax.plot(tr.Y[i], tr.X[i], lw=1.4, label=f"kappa_max={k:g}: max err {m.max_lateral_error[i]:.2g} m")
            rows.append({"kappa_max": k, **tracking.summary(res, i)})
        panels[str(v)] = rows
        ax.set_xlim(-8, 12)
        ax.set_ylim(bottom=-5)
        ax.set_xlabel("lateral Y [m]")
        ax.set_ylabel("along the lane X [m]")
        ax.set_title(f"V = {v:g} m/s (dashed: reference; mu g/V^2 = {tracking.kappa_limit(v):.3f} 1/m)")
        ax.legend(fontsize=7, loc="lower right")
    speeds = np.array([7.0, 10.0]) if quick else np.array([6.0, 7.0, 8.0, 10.0, 12.0, 14.0])
    kappas = np.array([0.03, 0.06, 0.09, 0.12, 0.15, 0.18]) if quick else np.round(np.arange(0.02, 0.241, 0.01), 3)
    sw, cfg = sweep(speeds, kappas)
    ax = axes[2]
    vv = np.linspace(5.5, 15, 100)
    ax.plot(vv, [tracking.kappa_limit(v) for v in vv], "k-", label="mu_max g / V^2")
    lo = [r["last_tracked_kappa"] for r in sw]
    hi = [r["breakdown_kappa"] for r in sw]
    ax.plot(speeds, [np.nan if h is None else h for h in hi], "rv",
            label=f"first kappa with max err > {BREAKDOWN_ERROR} m")
    ax.plot(speeds, [np.nan if x is None else x for x in lo], "g^", label="last kappa tracked")
    ax.scatter([10, 7], [0.07, 0.14], marker="*", s=120, c="C1", zorder=5, label="paper: 0.07 @ 10, 0.14 @ 7")
    ax.set_xlabel("V [m/s]")
    ax.set_ylabel("kappa_max [1/m]")
    ax.set_title("tracking breakdown vs friction limit")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, f"{out_dir}/fig13_tracking.png")
    plt.close(fig)
    data = to_jsonable({"figure": "13", "mode": cfg.mode, "dt": cfg.dt, "control_period": cfg.dt * cfg.sub_steps,
                        "breakdown_error_threshold": BREAKDOWN_ERROR, "panels": panels, "sweep": sw,
                        "seconds": time.perf_counter() - t0, "quick": quick})
    write_json(f"{out_dir}/fig13_tracking.json", data)
    return data
