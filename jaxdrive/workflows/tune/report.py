"""The tune step of ``jaxdrive demo``: a short tuning run with its figures (gradient vs CMA-ES)."""

from __future__ import annotations

from pathlib import Path

from .run import run
from .spec import spec_from_dict


def demo_step(out_dir: Path, quick: bool) -> dict:
    """A short tune with figures for ``jaxdrive demo`` (quick: 8 runs x 4 s, 6 steps, 5 s of CMA-ES)."""
    d = {"steps": 6, "checkpoint_every": 3, "eval_every": 2, "duration": 4.0, "train": {"n": 8},
         "heldout": {"n": 8}, "baseline_seconds": 5.0} if quick else {"steps": 40}
    return run(spec_from_dict(d), out_dir, progress=False)
