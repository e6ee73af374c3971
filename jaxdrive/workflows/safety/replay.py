"""Replays of a campaign's listed scenes: the stored row of a scene seed, the exact re-run through the campaign's
own runner (bit for bit: the same compiled chunk), its animated GIF, and the GIFs of the first collisions."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from jaxdrive import files, render, sim
from jaxdrive.errors import UsageError
from jaxdrive.scenarios import catalog
from jaxdrive.scenarios import dist as sd
from jaxdrive.workflows.safety.runners import SimRunner
from jaxdrive.workflows.safety.store import json_safe, part_path, plain, read_manifest, read_part


def find_scene(out_dir, seed: int):
    """(manifest, distribution, stored parameters (1-row arrays), stored outcomes) of listed scene ``seed``."""
    out = Path(out_dir)
    m = read_manifest(out, "--replay")
    dist = sd.from_dict(m["dist"])
    _, stream, index = sd.split_scene_seed(seed)
    phase = "main" if stream == 0 else f"ce{stream}"
    part = part_path(out, phase, index // m["chunk"])
    if not part.is_file():
        raise UsageError(f"--scene: scene {seed} is not in {out} (no {part.relative_to(out)})")
    params, o, _, seeds = read_part(part, dist)
    j = np.flatnonzero(seeds == seed)
    if not len(j):
        raise UsageError(f"--scene: scene {seed} is not in {out}")
    j = int(j[0])
    return m, dist, {k: v[j : j + 1] for k, v in params.items()}, {k: v[j] for k, v in o.items()}


def replay_scene(out_dir, seed: int, record: bool = True, check: bool = True):
    """Re-run one listed scene of a campaign exactly: (scene, params, record); params are the stored per-scene
    parameters plus 'stored_outcomes' and (``check``: re-run through the campaign's compiled chunk, the
    bit-identity check) 'replayed_outcomes'."""
    m, dist, params, stored = find_scene(out_dir, int(seed))
    if m["runner"].get("runner") != "sim":
        raise UsageError("--replay: this campaign did not use the simulator runner (nothing to replay)")
    runner = SimRunner(m.get("policy"), dist, m["seconds"], m["chunk"])
    seeds = np.asarray([int(seed)], np.int64)
    replayed = {k: v[0] for k, v in runner(params, seeds).items()} if check else None  # the campaign's path
    one = jax.tree.map(lambda a: a[0], runner.scenes(params, seeds)[1])
    cfg = dataclasses.replace(runner.cfg, record=bool(record))
    _, rec = runner.simulate(params, seeds, cfg, sim.CHUNK)
    rec = jax.tree.map(lambda a: a[0], rec) if rec is not None else None
    out = {k: v[0] for k, v in params.items()}
    out.update(stored_outcomes=stored, replayed_outcomes=replayed)
    return one, out, rec


def replay_gif(out_dir, seed: int, path, check: bool = True) -> dict:
    """Re-run listed scene ``seed`` of a campaign and write its animated GIF to ``path``; returns the stored
    parameters and outcomes and (``check``) whether the re-run reproduced them bit for bit."""
    path = files.check_output_path("--gif", path, kind="file", suffixes=(".gif",))
    _, params, rec = replay_scene(out_dir, int(seed), record=True, check=check)
    dist = find_scene(out_dir, int(seed))[1]
    sc = catalog.get(dist.road, n_vehicles=dist.n_vehicles)
    frames = render.save_gif(path, rec, sc.road, sc.params, every=5)
    stored, replayed = params.pop("stored_outcomes"), params.pop("replayed_outcomes")
    same = None if replayed is None else all(np.array_equal(stored[k], replayed[k]) for k in stored)
    return json_safe({"scene_seed": int(seed), "gif": str(path), "frames": frames, "bit_identical": same,
                      "params": {k: plain(v) for k, v in params.items()},
                      "outcomes": {k: plain(v) for k, v in stored.items()}})


def crash_gifs(out_dir, n: int = 2, seeds=None) -> list[Path]:
    """Animated GIFs out_dir/crash_<seed>.gif of the first ``n`` listed collisions (simulator campaigns)."""
    out = Path(out_dir)
    res = json.loads((out / "result.json").read_text())
    return [Path(replay_gif(out, int(s), out / f"crash_{int(s)}.gif", check=False)["gif"])
            for s in (seeds if seeds is not None else res["collision_seeds"][:n])]


def replay(out_dir, seed: int, gif=None) -> dict:
    """Re-run listed scene ``seed`` (with its GIF at ``gif``, if given) and check it against the stored row:
    {"scene_seed", "gif", ("frames",) "bit_identical", "params", "outcomes"} (JSON-safe)."""
    if gif is not None:
        return replay_gif(out_dir, seed, gif, check=True)
    _, params, _ = replay_scene(out_dir, seed, record=False, check=True)
    stored, replayed = params.pop("stored_outcomes"), params.pop("replayed_outcomes")
    return json_safe({"scene_seed": int(seed), "gif": None,
                      "bit_identical": all(np.array_equal(stored[k], replayed[k]) for k in stored),
                      "params": {k: plain(v) for k, v in params.items()},
                      "outcomes": {k: plain(v) for k, v in stored.items()}})
