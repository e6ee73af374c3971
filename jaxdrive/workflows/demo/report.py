"""out/REPORT.md: the demo's figures, GIFs and numbers in one page."""

from __future__ import annotations

import datetime
from pathlib import Path

from jaxdrive import files
from jaxdrive.files import fmt
from jaxdrive.workflows.demo import steps as registry


def _table(cols, rows):
    out = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(fmt(get(r)) for _, get in cols) + " |")
    return out + [""]


def _figures(out_dir: Path, key: str):
    d = out_dir / key
    if not d.exists():
        return []
    figs = sorted(p for p in d.rglob("*") if p.suffix in (".png", ".gif"))
    lines = []
    for p in figs:
        lines += [f"![{p.stem}]({p.relative_to(out_dir).as_posix()})", ""]
    return lines


def paths_section(res):
    lines = [f"Lane width W = {fmt(res.get('W'))} m. Curvature measured on the dense path; "
             "heading errors are relative to the lane direction.", ""]
    cols = [("κ̄_max", lambda r: r["kappa_max"]), ("max κ on path", lambda r: r["max_curvature"]),
            ("length along lane [m]", lambda r: r["longitudinal_length"]),
            ("offset [m]", lambda r: r["lateral_offset"]),
            ("start heading err [°]", lambda r: r["start_heading_error_deg"]),
            ("end heading err [°]", lambda r: r["end_heading_error_deg"])]
    for key, title in (("quartic", "Algorithm 2 (quartic, corrected)"), ("paper", "Algorithm 2 as printed"),
                       ("quadratic", "Algorithm 1 (joint quadratic, corrected)")):
        if res.get(key):
            lines += [f"**{title}**", ""] + _table(cols, res[key])
    return lines


def policies_section(res):
    lines = []
    runs = res.get("runs", {})
    if runs:
        rows = [dict(name=k, **v) for k, v in runs.items() if "transitions" in v]
        lines += _table([("run", lambda r: r["name"]), ("transitions", lambda r: r["transitions"]),
                         ("episodes", lambda r: r["episodes"]), ("wall s", lambda r: r["wall_seconds"]),
                         ("own-style predicate failures", lambda r: r["style_failures"]),
                         ("agreement with exact", lambda r: r["agreement_with_exact"])], rows)
    if res.get("table_markdown"):
        lines += ["Failing states per behaviour predicate (O1-O7 overtaking, T1-T7 tailgating; "
                  "each policy should pass its own style's seven):", "", res["table_markdown"], ""]
    return lines


def tracking_section(res):
    lines = [f"Mode `{res.get('mode')}`, step {fmt(res.get('dt'))} s, controller period "
             f"{fmt(res.get('control_period'))} s.", ""]
    cols = [("κ̄_max", lambda r: r["kappa_max"]), ("max abs Δy [m]", lambda r: r["max_lateral_error"]),
            ("RMS [m]", lambda r: r["rms_lateral_error"]), ("max steer [°]", lambda r: r["max_steer_deg"]),
            ("max a_y [m/s²]", lambda r: r["max_lateral_accel"]), ("completed", lambda r: r["completed"])]
    for v, rows in res.get("panels", {}).items():
        lines += [f"**V = {v} m/s**", ""] + _table(cols, rows)
    if res.get("sweep"):
        lines += [f"Breakdown (first κ̄ with max error > {fmt(res.get('breakdown_error_threshold'))} m) "
                  "against κ_max = μg/V²:", ""]
        lines += _table([("V [m/s]", lambda r: r["speed"]), ("μg/V²", lambda r: r["kappa_limit"]),
                         ("last tracked κ̄", lambda r: r["last_tracked_kappa"]),
                         ("breakdown κ̄", lambda r: r["breakdown_kappa"])], res["sweep"])
    return lines


def _getter(key):
    return lambda r: r.get(key, "")


def scenarios_section(res):
    lines = [f"Vehicle model: {res.get('vehicle_model', '?')}; decision period "
             f"{fmt(res.get('decision_period_s'))} s; policy: {res.get('policy', '?')}.", ""]
    rows = [dict(name=k, description=v.get("description", ""), final_speed=v.get("final_speed"),
                 **v.get("metrics", {})) for k, v in res.get("scenarios", {}).items()]
    if rows:
        for r in rows:
            lines += [f"- **{r['name']}**: {r['description']}"]
        lines.append("")
        keys = ["collisions", "lane_changes", "unsafe_actions", "mean_speed", "final_speed", "min_gap",
                "min_ttc", "hard_brakes"]
        lines += _table([("scenario", lambda r: r["name"])] + [(k, _getter(k)) for k in keys], rows)
    return lines


def safety_section(res):
    lines = [res.get("summary", ""), ""]
    keys = ["scenes", "seconds_per_scene", "hv_km_driven", "scenes_with_collision", "collision_rate_ci95",
            "tv_caused_collisions", "hv_caused_collisions", "lane_changes_per_km", "unsafe_actions_vetoed",
            "hard_brakes", "lane_departures", "off_road", "mean_speed", "mean_speed_ci95", "min_gap",
            "min_gap_p05", "min_ttc", "min_ttc_p05", "simulated_vehicle_seconds_per_wall_second"]
    rows = [(k, res[k]) for k in keys if k in res]
    show = lambda v: "[" + ", ".join(fmt(x) for x in v) + "]" if isinstance(v, list | tuple) else v
    return lines + _table([("metric", lambda r: r[0]), ("value", lambda r: show(r[1]))], rows)


def _stats_row(name, st):
    return (name, st.get("mean"), st.get("min"), st.get("max")) if isinstance(st, dict) else (name, st, None, None)


def sweep_section(res):
    lines = [f"{res.get('n_learners')} learners (axes: "
             + ", ".join(f"{k} × {v}" for k, v in (res.get("axes") or {}).items())
             + f"), {fmt(res.get('transitions'))} transitions in all, trained in one compiled call per chunk and "
             "certified against the exact policy of each learner's own weights (batched value iteration). "
             f"{res.get('learners_with_zero_style_failures')} of {res.get('n_learners')} learners pass all seven "
             f"{res.get('style')} predicates.", ""]
    rows = [_stats_row(k, res.get(k)) for k in ("agreement_with_exact", "agreement_all_states", "style_failures",
                                                "mean_return")]
    return lines + _table([("metric", lambda r: r[0]), ("mean", lambda r: r[1]), ("min", lambda r: r[2]),
                           ("max", lambda r: r[3])], rows)


def ppo_section(res):
    return [f"PPO (purejaxrl-style, one jitted `lax.scan`, gymnax API only) on `GridEnv`, "
            f"{fmt(res.get('timesteps'))} environment steps in {fmt(res.get('train_seconds'), 3)} s: greedy mean "
            f"return {fmt(res.get('eval_return_ppo'))} against {fmt(res.get('eval_return_exact'))} for the exact "
            f"policy (`jaxdrive solve`) on the same evaluation episodes (ratio {fmt(res.get('ratio_to_exact'), 3)}; "
            "the exact policy is optimal for γ = 0.5 on the expected-state model, PPO maximises the undiscounted "
            "return). Details: ppo.json.", ""]


def tune_section(res):
    rows = [(k, res.get(k)) for k in ("parametrisation", "train_cost_before", "train_cost_after",
                                      "heldout_cost_before", "heldout_cost_after", "min_stability_margin_before",
                                      "min_stability_margin", "controller_file") if k in res]
    return ["Gradient tuning of the ORT gain schedule (optax) on a distribution of lane changes; held-out "
            "costs on unseen speeds, curvatures and μ; the stability margin is minus the closed loop's "
            "spectral abscissa, minimised over speed [1/s].", ""] + _table(
        [("metric", lambda r: r[0]), ("value", lambda r: r[1])], rows)


def traffic_section(res):
    rows = [dict(name=k, **v) for k, v in res.items() if isinstance(v, dict)]
    return ["Scene 0 of each traffic preset (`jaxdrive simulate --scenario NAME`), event moved to t = 3 s so "
            "the GIF shows it; both-axle braking, per-scene μ, IDM/MOBIL and aggressive TVs mixed with the "
            "paper's cell-policy TVs.", ""] + _table(
        [("preset", lambda r: r["name"]), ("event", lambda r: r["event"]), ("event t [s]", lambda r: r["event_t"]),
         ("HV collisions", lambda r: r["hv_collisions"]), ("all collisions", lambda r: r["collisions"]),
         ("hard brakes", lambda r: r["hard_brakes"])], rows)


def write_report(out_dir, results: dict, timings: dict, total_s: float, quick=False, steps=None) -> Path:
    """out_dir/REPORT.md: timings, then per result a section (the step's title and renderer from ``steps``,
    default the demo registry), its figures and a link to its result.json."""
    out_dir = Path(out_dir)
    by_name = {s.name: s for s in (steps if steps is not None else registry.STEPS)}
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# jaxdrive demo report",
        "",
        f"Generated {now}{' in quick mode (small sizes: numbers are not the reference ones)' if quick else ''}; "
        f"total {total_s:.0f} s. Reproduces the figures and behaviours of You, Lu, Filev, Tsiotras, "
        "*Autonomous Planning and Control for Intelligent Vehicles in Traffic* (IEEE T-ITS 2019).",
        "",
    ]
    if timings:
        lines += _table([("step", lambda r: r[0]), ("seconds", lambda r: r[1])], list(timings.items()))
    for key, res in results.items():
        step = by_name.get(key)
        lines += [f"## {step.title if step else key}", ""]
        render = registry.resolve(step.render) if step else None
        if isinstance(res, dict) and render is not None:
            try:
                lines += render(res)
            except (KeyError, TypeError) as e:  # a result of another shape: still show the figures
                lines += [f"(numbers not tabulated: {e!r}; see {key}/result.json)", ""]
        lines += _figures(out_dir, key)
        lines += [f"All numbers: [{key}/result.json]({key}/result.json)", ""]
    return files.write_text(out_dir / "REPORT.md", "\n".join(lines) + "\n")
