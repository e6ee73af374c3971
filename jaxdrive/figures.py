"""Figures of the single-manoeuvre commands: a planned lane change (``jaxdrive plan --plot``) and a tracked one
(``jaxdrive track --plot``). matplotlib is imported on first use (slow to import, only needed for a figure)."""

from __future__ import annotations

import numpy as np

from jaxdrive.files import save_figure


def _pyplot():
    import matplotlib  # slow to import: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def lane_change_figure(table, pieces, kappa_max: float, title: str):
    """Path with its Bézier control points (top) and curvature against arc length with the bound ±κ̄max."""
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6))
    a1.plot(np.asarray(table.x), np.asarray(table.y), "b-", label="path")
    cp = np.asarray(pieces).reshape(-1, 2)
    a1.plot(cp[:, 0], cp[:, 1], "o--", color="0.6", ms=3, lw=0.8, label="control points")
    a1.set_aspect("equal", adjustable="datalim")
    a1.set_xlabel("X [m]")
    a1.set_ylabel("Y [m]")
    a1.legend(fontsize=8)
    a1.set_title(title)
    a2.plot(np.asarray(table.s), np.asarray(table.curvature), "r-")
    a2.axhline(kappa_max, color="k", ls=":", lw=0.8)
    a2.axhline(-kappa_max, color="k", ls=":", lw=0.8)
    a2.set_xlabel("arc length s [m]")
    a2.set_ylabel("curvature [1/m]")
    fig.tight_layout()
    return fig


def tracking_figure(res, i: int, info: dict):
    """Reference and closed-loop path of run ``i`` of ``tracking.track_batch`` (top), lateral error and steering
    against time (bottom); ``info`` supplies speed, kappa_max and completed for the title."""
    plt = _pyplot()
    tab, tr = res["tables"][i], res["trajectory"]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(8, 6))
    a0.plot(np.asarray(tab.x), np.asarray(tab.y), "k--", lw=1, label="reference (Algorithm 2)")
    a0.plot(tr.X[i], tr.Y[i], "C0", lw=1.5, label="closed loop")
    a0.set_xlabel("X [m]")
    a0.set_ylabel("Y [m]")
    a0.legend(loc="best")
    a0.set_title(f"V = {info['speed']:g} m/s, kappa_max = {info['kappa_max']:g} 1/m, completed = {info['completed']}")
    a1.plot(tr.t[i], tr.lateral_error[i], label="lateral error e_cg [m]")
    a1.plot(tr.t[i], np.degrees(tr.delta[i]) / 10, label="steer / 10 [deg]")
    a1.set_xlabel("t [s]")
    a1.legend(loc="best")
    fig.tight_layout()
    return fig


def save(fig, path) -> None:
    """Write ``fig`` atomically (files.save_figure) and close it."""
    save_figure(fig, path)
    _pyplot().close(fig)
