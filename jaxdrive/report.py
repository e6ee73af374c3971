"""out/REPORT.md: the demo's figures, GIFs and numbers in one page."""

from __future__ import annotations

import datetime
from pathlib import Path

from jaxdrive import io

TITLES = {
    "paths": "Lane-change paths (Figures 10-12)",
    "policies": "Driving styles: Table III behaviours",
    "tracking": "Closed-loop tracking (Figure 13)",
    "scenarios": "Traffic scenarios (Figure 14)",
}


def _scalars(d, prefix="", depth=0, out=None):
    out = [] if out is None else out
    if isinstance(d, dict) and depth < 3:
        for k, v in d.items():
            _scalars(v, f"{prefix}{k}.", depth + 1, out)
    elif isinstance(d, bool | int | float | str) and not (isinstance(d, str) and len(d) > 80):
        out.append((prefix.rstrip("."), d))
    return out


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _section(key, res, out_dir: Path):
    lines = [f"## {TITLES.get(key, key)}", ""]
    summary = res.get("summary") if isinstance(res, dict) else None
    if isinstance(summary, str):
        lines += [summary, ""]
    tables = res.get("tables", {}) if isinstance(res, dict) else {}
    for name, tab in tables.items():
        if tab and isinstance(tab, list) and isinstance(tab[0], dict):
            cols = list(tab[0].keys())
            lines += [f"**{name}**", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in tab]
            lines.append("")
    step_dir = out_dir / key
    figs = sorted(p for p in step_dir.rglob("*") if p.suffix in (".png", ".gif")) if step_dir.exists() else []
    for p in figs:
        rel = p.relative_to(out_dir)
        lines += [f"![{p.stem}]({rel.as_posix()})", ""]
    scal = [(k, v) for k, v in _scalars({k: v for k, v in res.items() if k not in ("tables", "summary")})
            if not isinstance(v, str) or len(v) < 60]
    if scal:
        lines += ["<details><summary>all numbers</summary>", "", "| key | value |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in scal[:200]]
        lines += ["", "</details>", ""]
    return lines


def write_report(out_dir, results: dict, timings: dict, total_s: float, quick=False) -> Path:
    out_dir = Path(out_dir)
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# jaxdrive demo report",
        "",
        f"Generated {now}{' (quick mode)' if quick else ''}; total {total_s:.0f} s. "
        "Reproduces the figures and behaviours of You, Lu, Filev, Tsiotras (T-ITS 2019).",
        "",
        "| step | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    lines.append("")
    for key, res in results.items():
        lines += _section(key, res if isinstance(res, dict) else {"value": res}, out_dir)
    return io.write_text(out_dir / "REPORT.md", "\n".join(lines) + "\n")
