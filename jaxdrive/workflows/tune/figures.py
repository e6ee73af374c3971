"""Figures of a tuning run: cost vs step, held-out lateral-error traces, the gain schedule G(V), H(V) of
eqs. (32)-(33), closed-loop eigenvalues vs speed and, with the CMA-ES baseline, best cost vs wall time."""

from __future__ import annotations

import numpy as np

from jaxdrive import tracking
from jaxdrive.files import save_figure

from .problem import check_speeds, gain_table, loop_config, nominal_params


def eig_table(theta, spec, speeds, nominal=None):
    """Closed-loop eigenvalues [n, 4] of A + B G(V) (32) on the host (float64), G interpolated as in the rollout."""
    vehicle, tyre, _ = nominal or nominal_params()
    g = gain_table(theta, spec, vehicle, tyre)
    sp, G = np.asarray(g.v, float), np.asarray(g.G, float)
    out = []
    for v in speeds:
        A, B, _, _ = tracking.lateral_matrices(v, vehicle, tyre)
        Gv = np.array([np.interp(v, sp, G[:, i]) for i in range(4)]) if sp.size > 1 else G[0]
        out.append(np.linalg.eigvals(A + np.outer(B, Gv)))
    return np.array(out)


def make_figures(out, spec, theta0, theta, history, cma, before_ho, after_ho, held_cases, n_traces=4):
    """Cost vs step, held-out lateral-error traces, gain schedule, eigenvalues vs speed, cost vs wall time."""
    import matplotlib  # matplotlib: slow to import, needed only when figures are asked for

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vehicle, tyre, _ = nominal_params()
    files = {}
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(history["step"], history["loss"], label="train (objective + barrier)")
    ax.semilogy(history["heldout_step"], history["heldout"], "o-", label="held-out")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("cost")
    ax.legend()
    files["cost_vs_step"] = str(save_figure(fig, out / "cost_vs_step.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    cfg = loop_config(spec)
    t = np.arange(cfg.n_ctrl) * cfg.period
    e0, e1 = np.asarray(before_ho["lateral_error"]), np.asarray(after_ho["lateral_error"])
    worst = np.argsort(-np.max(np.abs(e0), axis=1))[:n_traces]
    for c, i in enumerate(worst):
        lab = (f"V={held_cases['speed'][i]:.1f}, k={held_cases['kappa_frac'][i]:.2f} mu g/V^2, "
               f"mu={held_cases['mu'][i]:.2f}")
        ax.plot(t, e0[i], f"C{c}--", lw=1)
        ax.plot(t, e1[i], f"C{c}-", lw=1.5, label=lab)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("lateral error e_cg [m]")
    ax.set_title("held-out lane changes: before (dashed) / after tuning")
    ax.legend(fontsize=7)
    files["heldout_traces"] = str(save_figure(fig, out / "heldout_traces.png"))
    plt.close(fig)

    fine = np.linspace(min(check_speeds(spec)), max(check_speeds(spec)), 41)
    g0, g1 = gain_table(theta0, spec, vehicle, tyre), gain_table(theta, spec, vehicle, tyre)
    fig, axs = plt.subplots(1, 5, figsize=(15, 3))
    names = ["G_beta", "G_r", "G_dy", "G_dpsi", "H"]
    for k, ax in enumerate(axs):
        for g, color, ls, lab in ((g0, "k", "--", "start"), (g1, "C0", "-", "tuned")):
            col = np.asarray(g.H if k == 4 else g.G[:, k], float)
            v = np.asarray(g.v, float)
            ax.plot(fine, np.interp(fine, v, col), color=color, ls=ls, label=lab)
            ax.plot(v, col, "o", color=color, ms=3)
        ax.set_title(names[k])
        ax.set_xlabel("V [m/s]")
    axs[0].legend()
    fig.tight_layout()
    files["gain_schedule"] = str(save_figure(fig, out / "gain_schedule.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for th, sty, lab in ((theta0, "k.", "start"), (theta, "C0.", "tuned")):
        ev = eig_table(th, spec, fine)
        for j in range(ev.shape[1]):
            ax.plot(fine, ev[:, j].real, sty, ms=3, label=lab if j == 0 else None)
    ax.axhline(-spec.sigma, color="C3", lw=1, label=f"-sigma = {-spec.sigma:g}")
    ax.set_xlabel("V [m/s]")
    ax.set_ylabel("Re eig(A + B G(V))  [1/s]")
    ax.legend()
    files["eigenvalues"] = str(save_figure(fig, out / "eigenvalues.png"))
    plt.close(fig)

    if cma is not None:
        fig, ax = plt.subplots(figsize=(6, 4))
        best = np.minimum.accumulate(np.asarray(history["loss"]))
        ax.semilogy(history["wall"], best, label="gradient (optax)")
        ax.semilogy(cma["wall"], cma["best"], label=f"CMA-ES (evosax, pop {cma['popsize']})")
        ax.set_xlabel("wall time [s] (compile excluded)")
        ax.set_ylabel("best train cost")
        ax.legend()
        files["cost_vs_wall"] = str(save_figure(fig, out / "cost_vs_wall.png"))
        plt.close(fig)
    return files
