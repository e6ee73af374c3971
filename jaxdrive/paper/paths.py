"""Figures 10-12: Algorithm 2 / Algorithm 1 lane-change paths and curvature profiles, W = 4 m,
kappa_max in {0.05, 0.1, 0.15, 0.2, 0.25}; plus the printed-vs-corrected Algorithm 2 comparison (end headings)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxdrive import path as jp
from jaxdrive.files import save_figure, write_json

KAPPAS = (0.05, 0.1, 0.15, 0.2, 0.25)
W = 4.0


def demo_step(out_dir: Path, quick: bool) -> dict:
    """Figures 10-12 and the printed-vs-corrected comparison into out_dir; returns the numbers."""
    import matplotlib  # slow to import: only for the figures

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 801 if quick else 4001
    numbers = {"W": W, "kappa_max": list(KAPPAS), "n_samples": n, "quartic": [], "quadratic": [], "paper": []}
    tables = {}
    for alg, variant, key in (("quartic", "corrected", "quartic"), ("quadratic", "corrected", "quadratic"),
                              ("quartic", "paper", "paper")):
        for kb in KAPPAS:
            plan = jp.plan_lane_change(W, kb, algorithm=alg, variant=variant, side=1.0)
            tab = jp.table_jit(plan.pieces, n=n)
            tables[key, kb] = tab
            meas = jp.summary(tab, (0.0, 0.0, 0.0))  # relative to the lane (start pose of the manoeuvre)
            numbers[key].append({"kappa_max": kb, **meas, "parameters": jp.plan_parameters(plan)})

    colors = plt.cm.viridis(np.linspace(0, 0.9, len(KAPPAS)))
    files = {}

    def profile_fig(key, title, fname, field, ylabel, lanes=False):
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for c, kb in zip(colors, KAPPAS):
            t = tables[key, kb]
            ax.plot(np.asarray(t.x), np.asarray(getattr(t, field)), color=c, label=f"κ̄max = {kb:g}")
        if lanes:
            ax.axhline(0, color="0.7", lw=0.6, ls="--")
            ax.axhline(W, color="0.7", lw=0.6, ls="--")
        ax.set_xlabel("X (along the lane) [m]")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.legend(fontsize=7)
        files[fname] = str(save_figure(fig, f"{out_dir}/{fname}"))
        plt.close(fig)

    profile_fig("quartic", "Fig. 10: fourth-order Bézier lane changes (Algorithm 2, corrected)", "fig10_paths.png",
                "y", "Y (lateral) [m]", lanes=True)
    profile_fig("quartic", "Fig. 11: curvature of the fourth-order Bézier paths", "fig11_curvature_quartic.png",
                "curvature", "curvature [1/m]")
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6))
    for c, kb in zip(colors, KAPPAS):
        t = tables["quadratic", kb]
        a1.plot(np.asarray(t.x), np.asarray(t.y), color=c, label=f"κ̄max = {kb:g}")
        a2.plot(np.asarray(t.x), np.asarray(t.curvature), color=c)
    a1.set_ylabel("Y [m]")
    a1.set_title("Fig. 12: joint quadratic Bézier paths (Algorithm 1, corrected) and their curvature")
    a1.legend(fontsize=7)
    a2.set_xlabel("X (along the lane) [m]")
    a2.set_ylabel("curvature [1/m]")
    files["fig12_quadratic.png"] = str(save_figure(fig, f"{out_dir}/fig12_quadratic.png"))
    plt.close(fig)

    # printed vs corrected Algorithm 2
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.6))
    for c, kb in zip(colors, KAPPAS):
        tc, tpp = tables["quartic", kb], tables["paper", kb]
        a1.plot(np.asarray(tc.x), np.asarray(tc.y), color=c, label=f"corrected κ̄={kb:g}")
        a1.plot(np.asarray(tpp.x), np.asarray(tpp.y), color=c, ls="--")
    a1.set_title("Algorithm 2: corrected (solid) vs printed (dashed)")
    a1.set_xlabel("X [m]")
    a1.set_ylabel("Y [m]")
    a1.legend(fontsize=7)
    ks = np.array(KAPPAS)
    for key, mk, lab in (("quartic", "o-", "corrected"), ("paper", "s--", "printed")):
        e0 = [abs(r["start_heading_error_deg"]) for r in numbers[key]]
        e1 = [abs(r["end_heading_error_deg"]) for r in numbers[key]]
        a2.plot(ks, e0, mk, label=f"{lab}: start")
        a2.plot(ks, e1, mk, alpha=0.5, label=f"{lab}: end")
    a2.set_xlabel("κ̄max [1/m]")
    a2.set_ylabel("|heading − lane direction| [deg]")
    a2.set_title("End-heading error, W = 4 m")
    a2.legend(fontsize=7)
    fig.tight_layout()
    files["alg2_printed_vs_corrected.png"] = str(save_figure(fig, f"{out_dir}/alg2_printed_vs_corrected.png"))
    plt.close(fig)

    numbers["files"] = files
    write_json(f"{out_dir}/fig10_12_paths.json", numbers)
    return numbers
