"""RL example: PPO (jaxdrive.rl.ppo, purejaxrl style, gymnax API only) on GridEnv, compared with the exact
solution's policy on the same evaluation episodes; learning curve → ppo_curve.png, numbers → ppo.json.

    python experiments/ppo.py [--out out/ppo] [--quick] [--json] [--sim]

``--sim`` also runs the same algorithm, unchanged, for a few updates on SimEnv (the continuous simulator).
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxdrive import files
from jaxdrive.rl import example


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/ppo")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--sim", action="store_true", help="also run PPO on SimEnv (sparse, 4 vehicles)")
    args = ap.parse_args(argv)
    out = files.check_output_path("--out", args.out, kind="dir")
    res = example.demo_step(out, args.quick)
    if args.sim:
        sim = example.train_sim()
        res["sim"] = {k: sim[k] for k in ("scenario", "n_vehicles", "train_seconds", "curve_return")}
    print(f"PPO {res['eval_return_ppo']:.3f} vs exact policy {res['eval_return_exact']:.3f} "
          f"({100 * res['ratio_to_exact']:.1f}%), {res['timesteps']} steps in {res['train_seconds']:.1f} s",
          file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(files.to_jsonable(res)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
