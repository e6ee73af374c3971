"""The sweep loop: every learner of a spec trained, solved exactly and certified, in compiled chunks.

``run`` splits the learners into groups of equal static choices (``spec.groups``: n_lanes, envs, bootstrap;
one compile each) and each group into chunks of ``chunk_size`` learners; ``run_chunk`` is the pure per-chunk
step (learner configs → per-learner arrays), one vmapped call over the chunk's learners (docs/model.md §1).
Each finished chunk is checkpointed by the ``SweepWriter`` (store.py), so a killed sweep resumes.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from jaxdrive import distributed, files, mdp
from jaxdrive.host_threads import SplitBatch
from jaxdrive.kernels import qlearning as QL
from jaxdrive.kernels import traffic as T
from jaxdrive.workflows.sweep import closed_loop
from jaxdrive.workflows.sweep.spec import PREDICATES, Spec, eval_steps, groups, learner_configs, load_spec
from jaxdrive.workflows.sweep.store import RESULT_KEYS, SweepWriter

TRACES = {"train": 0}  # trace counter: a retrace means a recompile (tests assert it stays put)
_FNS = {}


def chunk_size(spec: Spec, envs: int, n_devices: int, n_group: int) -> int:
    """Learners per compiled call, a multiple of the device count: the spec's ``chunk`` as given (the last chunk
    is padded, so every sweep with that chunk shares one compile), else ~2^17 rollouts, at most the group."""
    c = spec.chunk or min(max(1, min(256, (1 << 17) // envs)), n_group)
    return int(math.ceil(c / n_devices) * n_devices)


def local_mesh():
    """1-D mesh "learners" over the local devices when there are several, else None."""
    devs = jax.local_devices()
    return None if len(devs) < 2 else Mesh(np.asarray(devs), ("learners",))


def _train_fn(n_lanes, envs, bootstrap, segments, n_eval_steps, mesh):
    """The compiled chunk program of one static group: train, greedy policy, predicate failure counts."""
    key = (n_lanes, envs, bootstrap, segments, n_eval_steps, mesh)
    if key not in _FNS:
        def block(keys, params, optimal, reachable, eval_seeds):
            TRACES["train"] += 1
            st, counts, rets = QL.train_learners(keys, params, optimal, reachable, eval_seeds, envs, segments,
                                                 n_lanes, bootstrap, n_eval_steps)
            policy = QL.greedy_policy(st.q, st.visits)
            fails = jax.vmap(T.behaviour_failures)(policy)
            nfail = jnp.stack([jnp.sum(fails[k].astype(jnp.int32), axis=(1, 2)) for k in PREDICATES], 1)
            return {"q": st.q, "policy": policy, "fails": nfail, "episodes": st.episodes, "steps": st.step,
                    "counts": counts, "returns": rets}

        if mesh is not None:  # learners split over the devices; no communication (each block independent)
            block = jax.shard_map(block, mesh=mesh, in_specs=(P("learners"), P("learners"), P("learners"), P(), P()),
                                  out_specs=P("learners"), check_vma=False)
            _FNS[key] = jax.jit(block)
        else:  # one device: the learners split over concurrent calls from host threads
            _FNS[key] = SplitBatch(jax.jit(block), n_batched=3, min_slice=1)
    return _FNS[key]


def run_chunk(spec: Spec, static: tuple, cfg: dict, mesh=None) -> dict:
    """Pure per-chunk step: learner configs (arrays of one static group) → per-learner result arrays.

    Trains every learner from ``jax.random.key(seed)`` exactly as ``mdp.train`` does, solves each learner's
    exact policy (one batched float64 value iteration), certifies it. With ``mesh`` (1-D, axis "learners")
    the learners are split over its devices. A learner's row depends only on its own config.
    """
    n_lanes, envs, bootstrap = static
    _, optimal, reachable = mdp.solve_batch(cfg["weights"], cfg["gamma"], n_lanes)
    p = cfg["tv_probs"] / cfg["tv_probs"].sum(1, keepdims=True)
    f32, i32 = jnp.float32, jnp.int32
    params = T.MDPParams(jnp.asarray(p, f32), jnp.asarray(cfg["weights"], f32), jnp.asarray(cfg["epsilon"], f32),
                         jnp.asarray(cfg["alpha"], f32), jnp.asarray(cfg["gamma"], f32),
                         jnp.asarray(cfg["episode_len"], i32), jnp.asarray(cfg["init_density"], f32),
                         jnp.asarray(cfg["kappa_period"], i32))
    keys = jax.vmap(jax.random.key)(jnp.asarray(cfg["seed"], jnp.uint32).astype(jnp.int32))
    eval_seeds = T.hash32(jnp.uint32(spec.eval_seed) ^ T.hash32(jnp.arange(1, spec.eval_episodes + 1,
                                                                            dtype=jnp.uint32)))
    fn = _train_fn(n_lanes, envs, bootstrap, spec.segments, eval_steps(spec), mesh)
    out = fn(keys, params, jnp.asarray(optimal), jnp.asarray(reachable), eval_seeds)
    out = {k: np.asarray(v) for k, v in jax.device_get(out).items()}
    out["policy"] = out["policy"].astype(np.int8)
    out["returns"] = out["returns"].astype(np.float64).mean(-1)  # (L, points) over the fixed episodes, on host
    return out


def _plan(spec: Spec, n_dev: int) -> list:
    """[(group, static key, chunk number, learner indices, padded chunk size)] in the order computed."""
    plan = []
    for g, (static, idx) in enumerate(groups(spec)):
        c = chunk_size(spec, static[1], n_dev, len(idx))
        plan += [(g, static, ci, idx[s:s + c], c) for ci, s in enumerate(range(0, len(idx), c))]
    return plan


def run(spec, out_dir, resume: bool = False, progress: bool = True, max_chunks: int | None = None) -> dict:
    """Train and certify every learner of ``spec`` (a ``Spec``, or what ``load_spec`` reads); write DIR; return
    the summary dict.

    ``max_chunks`` stops after that many newly computed chunks without writing tables (testing hook for
    --resume). Row order = ``itertools.product`` of the axes in the order given. Under ``jax.distributed``
    (``distributed.initialize``) process i computes the chunks k of the plan with k % N == i, then process 0
    reads every chunk file and writes the tables; the others return {"complete": True, "writer": False}.
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    writer = SweepWriter(out_dir, spec, resume)
    mesh = local_mesh()
    n_dev = 1 if mesh is None else mesh.devices.size
    writer.start()
    plan = _plan(spec, n_dev)
    bar = tqdm(total=spec.n_learners, unit="learner", desc="sweep", leave=False) if progress else None
    parts, computed, chunk_seconds = {}, 0, []
    multi = distributed.process()[1] > 1
    for k, (g, static, ci, idx, c) in enumerate(plan):
        if multi and not distributed.mine(k):
            continue
        path = writer.chunk_path(g, ci)
        res = writer.load_chunk(path, idx) if resume else None
        if res is None:
            if max_chunks is not None and computed >= max_chunks:
                break
            pad = np.concatenate([idx, np.repeat(idx[-1:], c - len(idx))])  # fixed shape: no recompile
            tc = time.perf_counter()
            res = run_chunk(spec, static, learner_configs(spec, pad), mesh)
            chunk_seconds.append(time.perf_counter() - tc)
            res = {name: v[:len(idx)] for name, v in res.items()}
            res["index"] = idx
            writer.save_chunk(path, res)
            computed += 1
        res.pop("policy")  # streamed into policies.npy from the chunk files at the end
        res.pop("q", None)
        parts[(g, ci)] = res
        if bar is not None:
            bar.update(len(idx))
            bar.set_postfix(chunk=f"{len(parts)}/{len(plan)}")
    if bar is not None:
        bar.close()
    if multi:  # every chunk file written: process 0 reads them all, the others are done
        distributed.sync_processes("sweep-chunks")
        if not distributed.is_writer():
            return {"complete": True, "writer": False, "chunks_done": len(parts), "chunks": len(plan)}
        if max_chunks is None:
            for g, _, ci, idx, _ in plan:
                if (g, ci) not in parts:
                    res = writer.load_chunk(writer.chunk_path(g, ci), idx)
                    if res is None:
                        break
                    res.pop("policy")
                    parts[(g, ci)] = res
    if len(parts) < len(plan):
        return {"complete": False, "chunks_done": len(parts), "chunks": len(plan)}
    order = np.concatenate([parts[(g, ci)]["index"] for g, _, ci, _, _ in plan])
    res = {k: np.concatenate([parts[(g, ci)][k] for g, _, ci, _, _ in plan]) for k in RESULT_KEYS
           if k != "policy"}
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    res = {k: v[inv] for k, v in res.items()}
    pol_file = writer.write_policies(spec.n_learners, [writer.chunk_path(g, ci) for g, _, ci, _, _ in plan])
    closed = None
    if spec.closed_loop is not None:
        closed = closed_loop.closed_loop_columns(np.load(pol_file, mmap_mode="r"), learner_configs(
            spec, np.arange(spec.n_learners)), spec.closed_loop)
    summary = writer.write_tables(spec, res, closed)
    summary.update(complete=True, chunks=len(plan), groups=len({p[0] for p in plan}), devices=n_dev,
                   processes=distributed.process()[1],
                   chunk_seconds=[round(t, 3) for t in chunk_seconds],
                   wall_seconds=time.perf_counter() - t0, out=str(writer.out))
    files.write_json(writer.out / "summary.json", summary)
    return summary
