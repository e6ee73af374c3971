"""A Monte Carlo safety campaign (``jaxdrive safety``, docs/model.md §10): scenes sampled from a scenario
distribution (jaxdrive.scenarios.dist) run in compiled chunks through a scene runner (runners: ``SimRunner`` on
jaxdrive.sim, or any callable with the same contract), per-scene rows streamed to Parquet parts (store:
resumable after kill -9), constant-memory estimates (stats.Accumulator): collision probability per scene
(exact Clopper-Pearson, or cross-entropy importance sampling from a defensive mixture with its weight
diagnostics, reliability verdict, interval, ESS and variance reduction; docs/model.md §13),
collisions per 10^6 km / per hour by cause and event type, near misses, vetoed actions, TTC / gap / peak
deceleration quantiles with bootstrap intervals, strata and a post-stratified estimate; result.json, REPORT.md
with figures (markdown) and GIFs of the first collisions (replay).

Chunk c of stream s is a pure function of (seed, s, c) and the proposal, so chunks may be split over processes
(jaxdrive.distributed) with one writer per file.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxdrive import distributed, files, mdp
from jaxdrive.errors import ParameterError, UsageError, check_int, check_range
from jaxdrive.workflows.safety.forensics import CollisionTally
from jaxdrive.workflows.safety.markdown import write_campaign_report
from jaxdrive.workflows.safety.proposal import SPREAD_SHARE, Mixture, cross_entropy, mixture
from jaxdrive.workflows.safety.replay import crash_gifs
from jaxdrive.workflows.safety.runners import EXACT_POLICY, SimRunner
from jaxdrive.workflows.safety.stats import HIST, NEAR_MISS_GAP, NEAR_MISS_TTC, Z95, Accumulator
from jaxdrive.workflows.safety.store import Store, check_out, json_safe, plain

METHODS = ("naive", "importance")


def _config(dist, method, seed, chunk, seconds, scenes, rel_halfwidth, max_scenes, ce, runner, min_collisions,
            policy) -> dict:
    return {"dist": dist.to_json(), "method": method, "seed": seed, "chunk": chunk, "seconds": seconds,
            "scenes": scenes, "rel_halfwidth": rel_halfwidth, "max_scenes": max_scenes, "ce": ce,
            "runner": runner.describe() if hasattr(runner, "describe") else {"runner": type(runner).__name__},
            "min_collisions": min_collisions, "policy_sha256": policy_digest(policy)}


def policy_digest(policy):
    """SHA-256 of the policy's Q table (its content, wherever the file lies); None for the exact policy."""
    if policy is None or (isinstance(policy, str) and policy == EXACT_POLICY):
        return None
    q = mdp.load_policy(policy) if isinstance(policy, str | Path) else policy
    q = np.ascontiguousarray(np.asarray(q))
    return hashlib.sha256(f"{q.dtype.str}{q.shape}".encode() + q.tobytes()).hexdigest()



def run(dist, out_dir, runner=None, policy=None, scenes: int | None = None,
                 rel_halfwidth: float | None = None, seconds: int = 60, method: str = "naive", seed: int = 0,
                 resume: bool = False, chunk: int = 512, max_scenes: int = 10**7, ce_rounds: int = 6,
                 ce_scenes: int | None = None, ce_rho: float = 0.1, min_collisions: int = 10, progress: bool = True,
                 report: bool = True, gifs: int = 2, defensive: float = 0.1) -> dict:
    """A safety campaign over scenario distribution ``dist`` (see the module docstring).

    Exactly one of ``scenes`` (fixed size) or ``rel_halfwidth`` (stop once the collision-probability interval's
    half-width is at most that fraction of the estimate, with >= ``min_collisions`` collisions, or at
    ``max_scenes``). ``method="importance"`` first fits a proposal by ``ce_rounds`` cross-entropy rounds of
    ``ce_scenes`` scenes (streams 1..R; the estimate uses stream 0, from the defensive mixture of a ``defensive``
    share of the nominal and the CE proposal; 0: the CE proposal alone). The stop rule never stops on an
    unreliable importance estimate (docs/model.md §13). Writes out_dir/manifest.json, parts/,
    result.json and (``report``) REPORT.md with figures; returns the result dict.
    """
    if method not in METHODS:
        raise ParameterError("method", f"one of {', '.join(METHODS)}", method)
    if (scenes is None) == (rel_halfwidth is None):
        raise UsageError("give exactly one of --scenes N or --rel-halfwidth r")
    seed = check_int("seed", seed, 0, 2**31 - 1)
    chunk = check_int("chunk", chunk, 1, 1 << 20)
    seconds = check_int("seconds", seconds, 1, 3600)
    max_scenes = check_int("max_scenes", max_scenes, 1, (1 << 28) - 1)
    if scenes is not None:
        scenes = check_int("scenes", scenes, 1, (1 << 28) - 1)
    else:
        rel_halfwidth = check_range("rel_halfwidth", rel_halfwidth, 0, 1, lo_open=True)
    ce_rounds = check_int("ce_rounds", ce_rounds, 1, 15)
    ce_scenes = check_int("ce_scenes", ce_scenes if ce_scenes is not None else max(chunk, 1000), 2, 1 << 24)
    ce_rho = check_range("ce_rho", ce_rho, 0, 0.5, lo_open=True)
    min_collisions = check_int("min_collisions", min_collisions, 1, 10**6)
    defensive = check_range("defensive", defensive, 0, 1, hi_open=True)
    out = files.check_output_path("--out", out_dir, kind="dir")
    if method == "importance" and not dist.sampled:
        raise UsageError("--method importance needs at least one sampled (not fixed) scenario parameter")
    if runner is None:
        runner = SimRunner(policy, dist, seconds, chunk)
    ce = {"rounds": ce_rounds, "scenes": ce_scenes, "rho": ce_rho, "smoothing": 0.7, "defensive": defensive,
          "spread": SPREAD_SHARE} \
        if method == "importance" else None
    cfg = _config(dist, method, seed, chunk, seconds, scenes, rel_halfwidth, max_scenes, ce, runner, min_collisions,
                  policy)
    if isinstance(runner, SimRunner):
        cfg["policy"] = EXACT_POLICY if policy is None else str(Path(policy).resolve())
    man_path = check_out(out, cfg, resume)
    distributed.sync_processes("safety-checked")  # every process checked --out before process 0 writes
    out.mkdir(parents=True, exist_ok=True)
    if distributed.is_writer():
        files.write_json(man_path, {**cfg, "version": 1, "status": "running"})
    t0 = time.perf_counter()
    total = (scenes if scenes is not None else None)
    bar = tqdm(total=total, unit="scene", desc=f"safety {dist.name}", disable=not progress, leave=False)
    store = Store(out, dist, runner, seed, chunk, resume, bar)
    proposal, ce_log, ce_used = dist, [], 0
    acc = Accumulator(dist, defensive=defensive if method == "importance" else 0.0)
    if method == "importance":
        proposal, ce_log, ce_used, (nominal_params, nominal_out) = cross_entropy(dist, store, ce)
        proposal = mixture(dist, proposal, defensive, ce["spread"])
        acc.add_nominal(nominal_params, nominal_out)
        hit = np.asarray(nominal_out["collision"], bool)
        ph = {k: v[hit] for k, v in nominal_params.items()}
        acc.set_nominal_collisions(dist.log_prob(ph) - proposal.log_prob(ph) if hit.any() else [], len(hit))
    c, listed, tally = 0, [], CollisionTally()
    while True:
        done = c * chunk
        if scenes is not None and done >= scenes:
            break
        if scenes is None and (done >= max_scenes or (acc.k >= min_collisions and (method == "naive" or acc.reliable)
                                                        and acc.rel_halfwidth(method) <= rel_halfwidth)):
            break
        size = min(chunk, (scenes if scenes is not None else max_scenes) - done)
        params, o, log_w, seeds = store.get("main", 0, proposal, c, size,
                                            scenes if scenes is not None else max_scenes)
        nominal = proposal.nominal_mask(seed, 0, np.asarray(seeds) & ((1 << 28) - 1)) \
            if isinstance(proposal, Mixture) else None
        acc.update(params, o, log_w, seeds, nominal)
        tally.update(o)
        for j in np.flatnonzero(np.asarray(o["collision"], bool))[: max(0, 100 - len(listed))]:
            listed.append({"scene_seed": int(seeds[j]), "weight": float(np.exp(log_w[j])),
                           "cause": {1: "HV", 2: "TV"}.get(int(o["cause"][j]), "none"),
                           "params": {k: plain(v[j]) for k, v in params.items()}})
        p = acc.probability(method)
        acc.trace.append((acc.n, p["estimate"], p["low"], p["high"]))
        c += 1
    bar.close()
    res = _result(dist, acc, method, cfg, proposal, ce_log, ce_used, listed, store, time.perf_counter() - t0)
    res["processes"] = distributed.process()[1]
    res.update(tally.result())  # collisions_by_configuration, collisions_by_fault
    if not distributed.is_writer():  # the same result on every process; process 0 writes it
        return res
    files.write_json(out / "result.json", res)
    files.write_json(man_path, {**cfg, "version": 1, "status": "done", "proposal": proposal.to_json(),
                             "ce_rounds": ce_log})
    if report:
        sim_gifs = gifs and res["collisions"] and isinstance(runner, SimRunner)
        gifs = crash_gifs(out, gifs, runner=runner) if sim_gifs else []
        write_campaign_report(out, res, acc, dist, proposal, gifs)
    return res


def _result(dist, acc, method, cfg, proposal, ce_log, ce_used, listed, store, wall) -> dict:
    p = acc.probability(method)
    rates = {"collisions_per_1e6_km": acc.rate("collisions", method, "km"),
             "collisions_per_hour": acc.rate("collisions", method, "h"),
             "by_cause": {c: {"per_1e6_km": acc.rate(n, method, "km"), "per_hour": acc.rate(n, method, "h")}
                          for c, n in (("HV", "hv_caused"), ("TV", "tv_caused"))},
             "by_event": {e: {"per_1e6_km": acc.rate(f"event:{e}", method, "km"),
                              "per_hour": acc.rate(f"event:{e}", method, "h")} for e in sorted(acc.events)},
             "near_misses_per_km": {k: (v / 1e6 if k in ("estimate", "low", "high") else v)
                                    for k, v in acc.rate("near_misses", method, "km").items()},
             "vetoes_per_km": {k: (v / 1e6 if k in ("estimate", "low", "high") else v)
                               for k, v in acc.rate("vetoes", method, "km").items()}}
    res = {"scenario": dist.name, "method": method, "seed": cfg["seed"], "seconds": cfg["seconds"],
           "scenes": acc.n, "ce_scenes": ce_used, "total_scenes": acc.n + ce_used,
           "collisions": acc.k, "collision_seeds": acc.collision_seeds, "collision_probability": p,
           "rel_halfwidth": acc.rel_halfwidth(method), "stop_rule": {"rel_halfwidth": cfg["rel_halfwidth"],
                                                                   "scenes": cfg["scenes"]},
           "km_driven": acc.s["wkm"] if method == "naive" else None, "hours_driven": acc.s["wh"] if method == "naive"
           else None, "near_miss_definition": f"no collision and min TTC < {NEAR_MISS_TTC} s or min gap < "
           f"{NEAR_MISS_GAP} m", "unsafe_actions_vetoed": int(acc.c["vetoes_raw"]), "rates": rates,
           "distributions": acc.distributions(cfg["seed"]), "strata": acc.per_stratum(method),
           "collision_list": listed, "convergence": [list(t) for t in acc.trace],
           "histograms": {k: {"edges": HIST[k].tolist(), "weights": acc.hist[k].tolist()} for k in HIST
                          if acc.hist[k].sum() > 0},
           "wall_seconds": wall, "runner": cfg["runner"],
           "scene_seconds_per_wall_second": store.throughput(cfg["seconds"])}
    if method == "importance":
        var = p["per_scene_variance"]
        est = p["estimate"]
        r = 0.3
        naive_need = Z95**2 * (1 - est) / (est * r * r) if est > 0 else None
        is_need = Z95**2 * var / (est * est * r * r) if est > 0 else None
        ok = p["reliable"]  # no variance claims from an unreliable estimate
        diag = acc.diagnostics()
        res["importance"] = {
            "effective_sample_size": diag["effective_sample_size"],
            "effective_sample_size_collisions": diag["effective_sample_size_collisions"],
            "variance_reduction_vs_naive": est * (1 - est) / var if var > 0 and ok else None,
            "naive_scenes_for_30pct": naive_need, "importance_scenes_for_30pct": is_need if ok else None,
            "scenes_used": acc.n + ce_used,
            "speedup_vs_naive_at_30pct": naive_need / (is_need + ce_used) if naive_need and ok else None,
            "reliable": ok, "defensive": cfg["ce"]["defensive"], "spread_share": proposal.beta if isinstance(
                proposal, Mixture) else 0.0, "nominal_scenes": acc.nom["n"],
            "proposal": proposal.to_json()["parameters"], "nominal": dist.to_json()["parameters"],
            "ce_rounds": ce_log}
    return json_safe(res)
