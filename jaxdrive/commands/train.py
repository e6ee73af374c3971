"""`jaxdrive train`: batched tabular Q-learning of a Table III driving style (SPEC §1)."""

from __future__ import annotations

import json
import sys

HELP = "learn a driving style (overtaking / tailgating) with batched tabular Q-learning"


def add_arguments(p):
    p.add_argument("--style", choices=["overtaking", "tailgating"], default="overtaking")
    p.add_argument("--weights", metavar="FILE.json", help="reward weights: 9 numbers or {feature: value}")
    p.add_argument("--steps", type=int, default=1500, help="synchronous steps (transitions = steps × envs)")
    p.add_argument("--envs", type=int, default=1024, help="parallel rollouts feeding the one Q table")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bootstrap", choices=["expected", "sampled"], default="expected")
    p.add_argument("--lanes", type=int, default=5, help="number of lanes (2..6)")
    p.add_argument("--chunk", type=int, default=250, help="steps per compiled chunk (checkpoint interval)")
    p.add_argument("--out", required=True, help="output directory (q.npz, config.json, metrics.json, checkpoint)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON document")


def run(args) -> int:
    from jaxdrive import io, mdp

    res = mdp.train(args.style, steps=args.steps, envs=args.envs, seed=args.seed, bootstrap=args.bootstrap,
                    weights=args.weights, n_lanes=args.lanes, out=args.out, resume=args.resume,
                    chunk=args.chunk, progress=sys.stderr.isatty() or not args.json)
    m = res.metrics
    if args.json:
        print(json.dumps(io.to_jsonable({k: v for k, v in m.items() if k != "failing_states"})))
    else:
        print(f"{m['transitions']} transitions, {m['episodes']} episodes in {m['wall_seconds']:.1f} s; "
              f"{m['visited_states']} states visited; style failures {m['style_failures']}; "
              f"agreement with exact {m['agreement_with_exact']:.4f}; wrote {args.out}")
    return 0
