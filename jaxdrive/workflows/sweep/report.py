"""Figures of a finished sweep folder: behaviour maps over two swept axes, learning-curve bands
over seeds, a sensitivity chart; and the small sweep that `jaxdrive demo` runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxdrive import files
from jaxdrive.workflows.sweep.run import run
from jaxdrive.workflows.sweep.spec import PREDICATES
from jaxdrive.workflows.sweep.store import axis_column, load_results

METRICS = tuple(f"fail_{p}" for p in PREDICATES) + ("agreement_with_exact", "mean_return")


def _swept(spec, res):
    """[(axis, column, sorted distinct values)] of the axes with more than one value (seed excluded)."""
    out = []
    for ax in spec.axes:
        col = axis_column(ax)
        vals = np.unique(res[col])
        if ax.name != "seed" and len(vals) > 1:
            out.append((ax, col, vals))
    return out


def _cell_means(res, cols, vals, metric):
    """Mean of ``metric`` per combination of the ``cols`` values (over all other axes and seeds)."""
    grids = np.full(tuple(len(v) for v in vals), np.nan)
    for ix in np.ndindex(grids.shape):
        m = np.ones(len(res["learner"]), bool)
        for c, v, i in zip(cols, vals, ix):
            m &= res[c] == v[i]
        if m.any():
            grids[ix] = np.mean(res[metric][m])
    return grids


def behaviour_map(spec, res, path, axes=None):
    """Fraction of learners for which each of the 14 predicates holds (0 failures), and agreement, over two axes."""
    import matplotlib  # slow to import: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sw = _swept(spec, res)
    if axes is not None:
        sw = [s for a in axes for s in sw if s[0].name == a]
    if not sw:
        return None
    sw = sw[:2] if len(sw) >= 2 else sw + [(None, None, np.asarray([0]))]
    cols = [c for _, c, _ in sw if c is not None]
    vals = [v for ax, _, v in sw if ax is not None]
    names = [*(f"holds_{p}" for p in PREDICATES), "agreement_with_exact"]
    data = dict(res)
    for p in PREDICATES:
        data[f"holds_{p}"] = (res[f"fail_{p}"] == 0).astype(float)
    fig, axs = plt.subplots(3, 5, figsize=(15, 8.5), constrained_layout=True)
    for axp, name in zip(axs.flat, names):
        g = _cell_means(data, cols, vals, name)
        g = g if g.ndim == 2 else g[:, None]
        im = axp.imshow(g.T, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="viridis")
        axp.set_title(name.replace("holds_", "") + (" holds" if name.startswith("holds") else ""), fontsize=9)
        axp.set_xticks(range(len(vals[0])), [f"{v:.3g}" for v in vals[0]], fontsize=7, rotation=45)
        if len(vals) > 1:
            axp.set_yticks(range(len(vals[1])), [f"{v:.3g}" for v in vals[1]], fontsize=7)
        else:
            axp.set_yticks([])
    fig.colorbar(im, ax=axs, shrink=0.6, label="fraction of learners / agreement")
    fig.supxlabel(cols[0])
    if len(cols) > 1:
        fig.supylabel(cols[1])
    fig.suptitle(f"behaviour map ({len(res['learner'])} learners; other axes and seeds averaged)")
    files.save_figure(fig, path)
    plt.close(fig)
    return str(path)


def learning_curves(spec, res, cur, path, max_configs=8):
    """Agreement with the exact policy vs transitions: mean and min–max band over seeds, per configuration."""
    import matplotlib  # slow to import: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sw = _swept(spec, res)
    cols = [c for _, c, _ in sw]
    keys = [tuple(res[c][i] for c in cols) for i in range(len(res["learner"]))]
    configs = list(dict.fromkeys(keys))[:max_configs]
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    for cfg in configs:
        members = [i for i, k in enumerate(keys) if k == cfg]
        for axp, metric in zip(axs, ("agreement_with_exact", "mean_return")):
            ys, xs = [], None
            for i in members:
                m = cur["learner"] == res["learner"][i]
                xs, y = cur["transitions"][m], cur[metric][m]
                ys.append(y)
            ys = np.asarray(ys)
            label = ", ".join(f"{c}={v:.3g}" for c, v in zip(cols, cfg)) or "all"
            (line,) = axp.plot(xs, ys.mean(0), label=label)
            axp.fill_between(xs, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.2)
    axs[0].set_ylabel("agreement with exact (visited states)")
    axs[1].set_ylabel("mean return (fixed evaluation episodes)")
    for axp in axs:
        axp.set_xlabel("transitions per learner")
    axs[0].legend(fontsize=7)
    fig.suptitle("learning curves: mean and min–max over seeds")
    files.save_figure(fig, path)
    plt.close(fig)
    return str(path)


def sensitivity(spec, res, path):
    """Per swept axis and metric: spread (max − min) of the metric's mean over the axis values, scaled per metric."""
    import matplotlib  # slow to import: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sw = _swept(spec, res)
    if not sw:
        return None
    s = np.zeros((len(sw), len(METRICS)))
    for i, (_, col, vals) in enumerate(sw):
        for j, m in enumerate(METRICS):
            g = _cell_means(res, [col], [vals], m)
            s[i, j] = np.nanmax(g) - np.nanmin(g)
    scale = np.maximum(np.abs(np.asarray([np.ptp(res[m]) for m in METRICS])), 1e-12)
    fig, axp = plt.subplots(figsize=(12, 1.2 + 0.5 * len(sw)), constrained_layout=True)
    im = axp.imshow(s / scale, aspect="auto", vmin=0, vmax=1, cmap="magma")
    axp.set_yticks(range(len(sw)), [c for _, c, _ in sw])
    axp.set_xticks(range(len(METRICS)), [m.replace("fail_", "") for m in METRICS], rotation=45, fontsize=8)
    fig.colorbar(im, label="spread of the mean / spread over all learners")
    axp.set_title("sensitivity: which axes change which behaviours (failures per predicate, agreement, return)")
    files.save_figure(fig, path)
    plt.close(fig)
    return str(path)


def sweep_figures(out_dir) -> list:
    """All figures of a finished sweep folder into DIR/figures/ → list of written paths."""
    spec, res, cur = load_results(out_dir)
    fig_dir = Path(out_dir) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = [behaviour_map(spec, res, fig_dir / "behaviour_map.png"),
             learning_curves(spec, res, cur, fig_dir / "learning_curves.png"),
             sensitivity(spec, res, fig_dir / "sensitivity.png")]
    return [p for p in paths if p is not None]


DEMO_SPEC = {"style": "overtaking", "steps": 1500, "envs": 1024,
             "axes": {"mix": {"styles": ["overtaking", "tailgating"], "grid": [0, 1], "num": 5},
                      "alpha": [0.25, 0.75], "seed": [0, 1, 2]}}


def demo_step(out_dir: Path, quick: bool) -> dict:
    """The demo's sweep: a convex mix of the two Table III styles × α × 3 seeds, trained, certified, plotted.

    quick: 3 mix values × 2 α × 2 seeds, 300 steps × 256 rollouts. Returns the summary with figure paths.
    """
    out_dir = Path(out_dir)
    spec = dict(DEMO_SPEC)
    if quick:
        spec = {**spec, "steps": 300, "envs": 256,
                "axes": {"mix": {"styles": ["overtaking", "tailgating"], "values": [0, 0.5, 1]},
                         "alpha": [0.25, 0.75], "seed": [0, 1]}}
    resume = (out_dir / "spec.json").exists()
    summary = run(spec, out_dir, resume=resume, progress=False)
    summary["figures"] = sweep_figures(out_dir)
    return summary
