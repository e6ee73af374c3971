"""Table III / Section VI-C: learn pi*_1 (overtaking, w1) and pi*_2 (tailgating, w2) by batched Q-learning,
check the 14 behaviour predicates, agreement with the exact (value-iteration) solution, and the "sampled"
bootstrap for contrast. Writes table3.json, table3.md and table3_policies.png."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxdrive import files, mdp
from jaxdrive.kernels.traffic import ACTION_NAMES

ACTIONS = list(ACTION_NAMES)
KAPPA = ["left curve", "straight", "right curve"]


def _policy_figure(policies, path):
    import matplotlib.pyplot as plt  # slow to import: only for the figure
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["#dddddd", "#4c72b0", "#55a868", "#c44e52", "#8172b2", "#ccb974"])
    fams = [("left-edge lane (s 0–31)", slice(0, 32), (4, 8)), ("internal lane (s 32–287)", slice(32, 288),
                                                                  (16, 16)),
            ("right-edge lane (s 288–319)", slice(288, 320), (4, 8))]
    fig, axes = plt.subplots(len(policies), 9, figsize=(18, 2.6 * len(policies)),
                             gridspec_kw={"width_ratios": [1, 2, 1] * 3})
    axes = np.atleast_2d(axes)
    for row, (name, pol) in enumerate(policies.items()):
        for k in range(3):
            for j, (fname, sl, shape) in enumerate(fams):
                ax = axes[row, 3 * k + j]
                ax.imshow(pol[k, sl].reshape(shape) + 1, cmap=cmap, vmin=0, vmax=5, interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                if row == 0:
                    ax.set_title(f"{KAPPA[k]}\n{fname}", fontsize=7)
            if k == 0:
                axes[row, 0].set_ylabel(name, fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(i + 1)) for i in range(5)]
    fig.legend(handles, ACTIONS, loc="lower center", ncol=5)
    fig.suptitle("Greedy action per state index (row-major cell = state, grey = never visited)")
    files.save_figure(fig, path)
    plt.close(fig)


def demo_step(out_dir: Path, quick: bool) -> dict:
    """Table III runs, predicate table and policy figure into out_dir; returns the numbers."""
    steps, envs = (600, 512) if quick else (1500, 1024)
    doc = {"steps": steps, "envs": envs, "runs": {}}
    policies = {}
    for style in ("overtaking", "tailgating"):
        exact = mdp.solve(style)
        policies[f"exact {style}"] = exact.policy
        for bootstrap in ("expected", "sampled"):
            res = mdp.train(style, steps=steps, envs=envs, seed=0, bootstrap=bootstrap, progress=False)
            m = res.metrics
            doc["runs"][f"{style}/{bootstrap}"] = {
                k: m[k] for k in ("transitions", "episodes", "wall_seconds", "behaviour_failures", "style_failures",
                                  "agreement_with_exact", "visited_states")}
            policies[f"{style} ({bootstrap})"] = np.asarray(m["policy"])
        doc["runs"][f"{style}/exact"] = {"behaviour_failures": {k: len(v) for k, v in exact.failures.items()},
                                         "ties": int((exact.optimal.sum(-1) > 1).sum())}
    rows = ["| predicate | π*1 exact | π*1 Q-learning | π*1 sampled | π*2 exact | π*2 Q-learning | π*2 sampled |",
            "|---|---|---|---|---|---|---|"]
    for p in [f"O{i}" for i in range(1, 8)] + [f"T{i}" for i in range(1, 8)]:
        cells = [doc["runs"][f"{s}/{b}"]["behaviour_failures"][p] for s in ("overtaking", "tailgating")
                 for b in ("exact", "expected", "sampled")]
        rows.append(f"| {p} | " + " | ".join(str(c) for c in cells) + " |")
    doc["table_markdown"] = "\n".join(rows)
    files.write_text(f"{out_dir}/table3.md", doc["table_markdown"] + "\n")
    _policy_figure(policies, f"{out_dir}/table3_policies.png")
    files.write_json(f"{out_dir}/table3.json", files.to_jsonable(doc))
    return doc
