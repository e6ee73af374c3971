"""Table III (driving styles by Q-learning): thin caller of jaxdrive.paper.policies.demo_step.

    python experiments/table3_policies.py [--out out/table3] [--quick]
"""

from __future__ import annotations

import argparse

from jaxdrive.paper.policies import demo_step as main

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/table3")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    d = main(a.out, a.quick)
    print(d["table_markdown"])
    for k, v in d["runs"].items():
        if "agreement_with_exact" in v:
            print(f"{k}: agreement {v['agreement_with_exact']:.4f}, {v['transitions']} transitions, "
                  f"{v['wall_seconds']:.1f} s")
