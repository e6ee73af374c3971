"""Figures 10-12 (lane-change paths): thin caller of jaxdrive.paper.paths.demo_step.

    .venv/bin/python experiments/fig10_12_paths.py [--out out/fig10_12] [--quick]
"""

from __future__ import annotations

import argparse

from jaxdrive.paper.paths import demo_step as main

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/fig10_12")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    r = main(a.out, a.quick)
    for key in ("quartic", "quadratic", "paper"):
        for row in r[key]:
            print(f"{key:9s} κ̄={row['kappa_max']:.2f}: max|κ|={row['max_curvature']:.5f} "
                  f"lon={row['longitudinal_length']:.3f} lat={row['lateral_offset']:.4f} "
                  f"heading err start/end={row['start_heading_error_deg']:+.3f}/{row['end_heading_error_deg']:+.3f}°")
    print("wrote", ", ".join(r["files"].values()))
