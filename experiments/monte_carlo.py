"""Monte Carlo safety evaluation: the Q-learned overtaking policy pi*_1 in random dense traffic.

A thin caller of jaxdrive.safety (monte_carlo / monte_carlo_demo); `jaxdrive safety` is the full campaign.
"""

from __future__ import annotations

import argparse
import json

from jaxdrive.safety import monte_carlo as run  # noqa: F401  (the demo and tests use these names)
from jaxdrive.safety import monte_carlo_demo, wilson  # noqa: F401


def main(out_dir="out/monte_carlo", quick=False, resume=False) -> dict:
    return monte_carlo_demo(out_dir, quick, resume=resume)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/monte_carlo")
    ap.add_argument("--scenes", type=int, default=1024)
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default=None, help="train --out folder; default: train pi*_1 first")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = run(a.out, a.scenes, a.seconds, a.batch, a.scenario, seed=a.seed, resume=a.resume, policy=a.policy)
    print(json.dumps(res) if a.json else json.dumps(res, indent=1))
