"""Where importance runs undersample the failure region: each run's final proposal q (CE component and defensive
share, from its result.json) evaluated at the collisions of the naive cut-in-stratum reference campaigns,
r = q / p with p the rare distribution's density. Prints per run the share of the collisions with r < 5 and the
median r, and where those collisions lie (docs/performance.md, Safety campaigns).

    python experiments/rare_event_fringe.py --runs /tmp/rare_event_runs --reference DIR [DIR ...] [--dist rare_1e-4]
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from jaxdrive.scenarios import dist as sd
from jaxdrive.workflows.safety.proposal import Mixture
from jaxdrive.workflows.safety.store import read_part

HERE = Path(__file__).resolve().parent / "rare_event"


def reference_collisions(dirs, dist) -> dict:
    """Parameters of every collision in the naive campaigns' main-phase chunks (safety.store.read_part)."""
    parts = [read_part(f, dist)[:2] for d in dirs for f in sorted(glob.glob(f"{d}/parts/main/*.parquet"))]
    hit = [np.asarray(o["collision"], bool) for _, o in parts]
    return {k: np.concatenate([p[k][h] for (p, _), h in zip(parts, hit)]) for k in dist.names}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="rare_event.py --work folder")
    ap.add_argument("--reference", nargs="+", required=True, help="naive cut-in stratum campaign folders")
    ap.add_argument("--dist", default="rare_1e-4", choices=["rare_1e-3", "rare_1e-4"])
    a = ap.parse_args(argv)
    nom = sd.load_spec(HERE / f"{a.dist}.json")
    batch = reference_collisions(a.reference, nom)
    lp = nom.log_prob(batch)
    ref = json.loads((HERE / "reference.json").read_text())["distributions"][a.dist]["estimate"]
    print(f"{len(lp)} reference collisions; reference probability {ref:.4g}")
    for res_path in sorted(Path(a.runs).glob(f"{a.dist}_seed*/result.json"), key=lambda p: int(p.parent.name[
            len(a.dist) + 5:])):
        res = json.loads(res_path.read_text())
        imp, cp = res["importance"], res["collision_probability"]
        ce = nom.replace(**{k: sd.parse_marginal(k, v) for k, v in imp["proposal"].items() if k in nom.sampled})
        spread = imp.get("spread_share", 0.0) / (1 - imp["defensive"])  # 0 for runs before the q_S share
        r = np.exp(Mixture(nom, ce, imp["defensive"], spread).log_prob(batch) - lp)
        low = r < 5
        cover = cp["low"] is not None and cp["low"] <= ref <= cp["high"]
        where = ", ".join(f"{k} {np.median(batch[k][low]):.3g} (rest {np.median(batch[k][~low]):.3g})"
                          for k in ("cutin_gap", "cutin_rel_speed", "event_time")) if low.any() else "-"
        print(f"{res_path.parent.name}: {'covers' if cover else 'MISSES'}, estimate {cp['estimate']:.3g}, "
              f"median r {np.median(r):.0f}, share r < 5: {low.mean():.3f}; medians there: {where}")


if __name__ == "__main__":
    main()
