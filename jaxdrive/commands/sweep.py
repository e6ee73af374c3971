"""`jaxdrive sweep`: many Q-learners trained in one compiled call per chunk, each certified."""

from __future__ import annotations

import json
import sys

from jaxdrive import distributed, files
from jaxdrive.workflows import sweep


def add_arguments(p):
    p.add_argument("spec", metavar="SPEC", help=(
        "sweep spec (.json or .toml). Top level: style, steps, envs, n_lanes, bootstrap, weights, tv_probs, "
        "alpha, gamma, epsilon, episode_len, init_density, kappa_period, seed (base values), chunk (learners per "
        "compiled call), curve_every (steps), eval_episodes, eval_seed, max_learners, closed_loop {scenes, "
        "duration, seed}, axes {name: values}. Axes: weights, mix, weights.<feature>, tv_probs, "
        "tv_probs.<action>, alpha, gamma, epsilon, episode_len, init_density, kappa_period, bootstrap, seed, "
        "n_lanes, envs. Values: a list, {grid|log_grid|uniform|log_uniform: [lo, hi], num, seed} or "
        "{range: [start, stop]}; mix: {styles: [a, b], values: [λ...]}. Rows: the product of the axes in the "
        "order given, last fastest."))
    p.add_argument("--out", required=True, help="output folder (results.parquet/.csv, curves.*, policies.npy, "
                                                "figures/, chunks/ checkpoints)")
    p.add_argument("--resume", action="store_true", help="continue a killed sweep from its chunk checkpoints")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    distributed.add_arguments(p)


def run(args) -> int:
    distributed.check_args(args)
    spec = sweep.load_spec(args.spec)
    distributed.initialize(args)
    summary = sweep.run(spec, args.out, resume=args.resume, progress=True)
    if not distributed.is_writer():  # process 0 writes and prints
        return 0
    if not args.no_figures:
        summary["figures"] = sweep.sweep_figures(args.out)
    if args.json:
        print(json.dumps(files.to_jsonable(summary)))
    else:
        a = summary["agreement_with_exact"]
        print(f"{summary['n_learners']} learners in {summary['wall_seconds']:.1f} s; agreement with exact "
              f"{a['mean']:.4f} (min {a['min']:.4f}); {summary['learners_with_zero_style_failures']} with 0 "
              f"style failures; wrote {args.out}", file=sys.stdout)
    return 0
