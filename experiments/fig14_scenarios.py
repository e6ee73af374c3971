"""Figure 14 (traffic scenarios): thin caller of jaxdrive.paper.scenarios.demo_step.

    python experiments/fig14_scenarios.py [--out out/fig14] [--quick]
"""

from __future__ import annotations

import argparse
import sys

from jaxdrive.paper.scenarios import demo_step as main

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/fig14")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    res = main(a.out, a.quick)
    for k, v in res["scenarios"].items():
        print(k, v["metrics"], file=sys.stderr)
