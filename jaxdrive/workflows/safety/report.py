"""The safety campaign's demo step for ``jaxdrive demo``: a short campaign of the trained pi*_1 on the
random-traffic preset, with the summary keys the demo report tabulates."""

from __future__ import annotations

from pathlib import Path

from jaxdrive import files, mdp
from jaxdrive.scenarios import dist as sd
from jaxdrive.workflows.safety.run import run


def demo_step(out_dir: Path, quick: bool) -> dict:
    """The demo's short safety campaign: the trained pi*_1 (trained into out_dir/policy unless present) on the
    random-traffic preset, naive sampling with exact intervals; REPORT.md in out_dir/campaign. Returns the
    campaign result plus the summary keys the demo report tabulates and a one-line summary."""
    out = files.check_output_path("out", out_dir, kind="dir")
    pol = out / "policy"
    if not (pol / "q.npz").exists():
        mdp.train("overtaking", out=pol, progress=True)
    scenes, seconds = (64, 20) if quick else (1024, 60)
    camp = out / "campaign"
    res = run(sd.preset("random-traffic"), camp, policy=pol, scenes=scenes, seconds=seconds,
              chunk=64 if quick else 256, resume=(camp / "manifest.json").exists())
    p = res["collision_probability"]
    km = res["km_driven"]
    res.update({"scenes_with_collision": res["collisions"], "seconds_per_scene": seconds, "hv_km_driven": km,
                "collision_rate": p["estimate"], "collision_rate_ci95": [p["low"], p["high"]],
                "tv_caused_collisions": int(res["rates"]["by_cause"]["TV"]["per_1e6_km"]["count"]),
                "hv_caused_collisions": int(res["rates"]["by_cause"]["HV"]["per_1e6_km"]["count"]),
                "min_gap_p05": (res["distributions"]["min_gap"] or {}).get("quantiles", {}).get("p05", {})
                .get("estimate"),
                "min_ttc_p05": (res["distributions"]["min_ttc"] or {}).get("quantiles", {}).get("p05", {})
                .get("estimate"),
                "report": str(camp / "REPORT.md")})
    res["summary"] = (f"{res['scenes']} random-traffic scenes (4-15 TVs) x {seconds} s ({km:.0f} HV-km): "
                      f"{res['collisions']} with an HV collision, probability {p['estimate']:.3g} "
                      f"[{p['low']:.3g}, {p['high']:.3g}] (exact Clopper-Pearson 95%); "
                      f"{res['unsafe_actions_vetoed']} unsafe actions vetoed by the cells.")
    return res
