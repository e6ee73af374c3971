"""Compose docs/overview.png (the README figure) from a demo output folder: Figs. 10/11, 13 and 14."""

from __future__ import annotations

import argparse
import io as _io
from pathlib import Path

from PIL import Image


def _row(images, width):
    hs = [round(im.height * (width / len(images)) / im.width) for im in images]
    h = max(hs)
    row = Image.new("RGB", (width, h), "white")
    x = 0
    for im, hi in zip(images, hs):
        w = width // len(images)
        row.paste(im.convert("RGB").resize((w, hi), Image.LANCZOS), (x, (h - hi) // 2))
        x += w
    return row


def compose(out_dir, dest, width=1600):
    out = Path(out_dir)
    rows = [
        [out / "paths/fig10_paths.png", out / "paths/fig11_curvature_quartic.png"],
        [out / "tracking/fig13_tracking.png"],
        [out / "scenarios/fig14_fig14-brake.png"],
    ]
    ims = [_row([Image.open(p) for p in r], width) for r in rows]
    canvas = Image.new("RGB", (width, sum(i.height for i in ims)), "white")
    y = 0
    for im in ims:
        canvas.paste(im, (0, y))
        y += im.height
    canvas = canvas.resize((width // 2 * 2 * 3 // 4, round(canvas.height * 3 / 4)), Image.LANCZOS)
    buf = _io.BytesIO()
    canvas.save(buf, format="PNG", optimize=True)
    from jaxdrive import files

    return files.write_bytes(dest, buf.getvalue())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="out", help="demo output folder")
    ap.add_argument("--dest", default="docs/overview.png")
    a = ap.parse_args()
    print(compose(a.out, a.dest))
