"""Figure 13 (closed-loop tracking): thin caller of jaxdrive.paper.tracking.demo_step.

    python experiments/fig13_tracking.py [--out out/fig13] [--quick]
"""

from __future__ import annotations

import argparse

from jaxdrive.paper.tracking import demo_step as main

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/fig13")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    d = main(a.out, a.quick)
    for r in d["sweep"]:
        print(f"V={r['speed']:5.1f}  mu g/V^2={r['kappa_limit']:.4f}  last tracked {r['last_tracked_kappa']}  "
              f"breakdown {r['breakdown_kappa']}")
