"""Monte Carlo safety evaluation: the Q-learned overtaking policy pi*_1 in random traffic.

A thin caller of ``jaxdrive.workflows.safety.demo_step`` (the demo's campaign); ``jaxdrive safety`` is the full tool.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jaxdrive.workflows.safety import demo_step

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/monte_carlo")
    ap.add_argument("--quick", action="store_true", help="64 scenes x 20 s instead of 1024 x 60 s")
    a = ap.parse_args()
    print(json.dumps(demo_step(Path(a.out), a.quick)))
