"""The sweep loop: every learner of a spec trained, solved exactly and certified, in compiled chunks.

``run`` splits the learners into groups of equal static choices (``spec.groups``: n_lanes, envs, bootstrap;
one compile each) and each group into chunks of ``chunk_size`` learners; ``run_chunk`` is the pure per-chunk
step (learner configs → per-learner arrays): two vmapped compiled calls over the chunk's learners, training and
then its evaluation (docs/model.md §1).
Each finished chunk is checkpointed by the ``SweepWriter`` (store.py), so a killed sweep resumes.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from jaxdrive import distributed, files, mdp, xla_options
from jaxdrive.host_threads import SplitBatch
from jaxdrive.kernels import qlearning as QL
from jaxdrive.kernels import traffic as T
from jaxdrive.workflows.sweep import closed_loop
from jaxdrive.workflows.sweep.spec import PREDICATES, Spec, eval_steps, groups, learner_configs, load_spec
from jaxdrive.workflows.sweep.store import RESULT_KEYS, SweepWriter

SPLIT_KEYS = ("compile", "learning", "certification", "writing", "other")  # time_split of the summary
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
    """The compiled programs of one static group's chunks: training (with the learning-curve snapshots), then
    the curve points, greedy policy and predicate failure counts (``ChunkProgram``)."""
    key = (n_lanes, envs, bootstrap, segments, n_eval_steps, mesh)
    if key not in _FNS:
        def train(keys, params):  # keys: (L, 2) uint32 key data (host-sliceable, no eager gather to compile)
            TRACES["train"] += 1
            st, gmask, visited = QL.train_curve(jax.random.wrap_key_data(keys), params, envs, segments, n_lanes,
                                                bootstrap)
            return {"q": st.q, "episodes": st.episodes, "steps": st.step, "gmask": gmask, "visited": visited}

        def evaluate(gmask, visited, params, optimal, reachable, eval_seeds):
            TRACES["train"] += 1
            counts, rets = QL.curve_points(gmask, visited, params, optimal, reachable, eval_seeds, n_lanes,
                                           n_eval_steps)
            policy = jnp.where(visited[:, -1], QL.first_greedy(gmask[:, -1].astype(jnp.int32)), -1)
            policy = policy.reshape(-1, 3, T.N_STATES)
            fails = jax.vmap(T.behaviour_failures)(policy)
            nfail = jnp.stack([jnp.sum(fails[k].astype(jnp.int32), axis=(1, 2)) for k in PREDICATES], 1)
            return {"policy": policy, "fails": nfail, "counts": counts, "returns": rets}

        if mesh is not None:  # learners split over the devices; no communication (each block independent)
            lrn = P("learners")
            progs = (_Compiled(jax.jit(jax.shard_map(train, mesh=mesh, in_specs=(lrn, lrn), out_specs=lrn,
                                                     check_vma=False))),
                     _Compiled(jax.jit(jax.shard_map(evaluate, mesh=mesh, in_specs=(lrn, lrn, lrn, lrn, P(), P()),
                                                     out_specs=lrn, check_vma=False))))
        else:  # one device: the learners split over concurrent calls from host threads
            progs = SplitBatch(jax.jit(train), n_batched=2, min_slice=1), SplitBatch(jax.jit(evaluate), n_batched=4,
                                                                                     min_slice=1)
        _FNS[key] = ChunkProgram(*progs)
    return _FNS[key]


class ChunkProgram:
    """A chunk's two compiled programs: ``train`` (keys, params) and ``evaluate`` (its snapshots, params, exact
    solutions, eval seeds). The evaluation is traced and compiled on a second thread while XLA compiles the
    training (XLA releases the GIL), and a chunk's evaluation can run beside the next chunk's training."""

    def __init__(self, train, evaluate):
        self.train, self.evaluate = train, evaluate

    @staticmethod
    def eval_args(out, args) -> tuple:
        keys, params, optimal, reachable, eval_seeds = args
        return np.asarray(out["gmask"]), np.asarray(out["visited"]), params, optimal, reachable, eval_seeds

    def placeholder_eval_args(self, args, n_points: int) -> tuple:
        """``evaluate``'s arguments of the right shapes before any training ran (to compile it)."""
        n = len(args[0])
        out = {"gmask": np.zeros((n, n_points, 3 * T.N_STATES), np.int8),
               "visited": np.zeros((n, n_points, 3 * T.N_STATES), bool)}
        return self.eval_args(out, args)

    def compile_train(self, args, pool, n_points: int, after_lowering=None):
        """Compile ``train`` for these arguments (returns when it is compiled). Its trace and lowering (Python,
        holding the GIL) run first, alone; then ``after_lowering()`` is called and ``evaluate``'s compile is
        submitted to ``pool``, so their Python work overlaps XLA's compile of ``train`` → the future of the
        evaluation's compile."""
        one = self._call_args(self.train, args[:2])
        self.train.jitted.trace(*one).lower()  # cached by jit: ``precompile`` below reuses the trace and lowering
        if after_lowering is not None:
            after_lowering()
        ev = pool.submit(self.evaluate.precompile, *self.placeholder_eval_args(args, n_points))
        self.train.precompile(*args[:2])
        return ev

    @staticmethod
    def _call_args(prog, args) -> tuple:
        """The arguments of one compiled call of ``prog``: one host-thread slice (``SplitBatch.plan``)."""
        if not isinstance(prog, SplitBatch):
            return args
        n = int(np.shape(jax.tree.leaves(args[0])[0])[0])
        k, m = prog.plan(n)
        if k == 1:
            return args
        return tuple(jax.tree.map(lambda x: np.asarray(x)[np.minimum(np.arange(m), n - 1)], a) for a in args)

    def precompile(self, *args, n_points: int):
        """Compile both programs for these arguments; returns self."""
        with ThreadPoolExecutor(1) as pool:
            self.compile_train(args, pool, n_points).result()
        return self

    def cache_size(self) -> int:
        return self.train.cache_size() + self.evaluate.cache_size()

    def finish(self, out, args) -> dict:
        """The evaluation of a trained chunk, both programs' outputs on the host (``finish_chunk``)."""
        ev = self.evaluate(*self.eval_args(out, args))
        return finish_chunk({"q": out["q"], "episodes": out["episodes"], "steps": out["steps"], **ev})

    def __call__(self, *args) -> dict:
        return self.finish(self.train(*args[:2]), args)


class _Compiled:
    """The jitted program over a mesh, compiled ahead of time once per argument signature (shapes, dtypes, tree):
    ``precompile`` compiles, so the sweep's ``time_split`` books the compile as compile, not as learning."""

    def __init__(self, jitted):
        self.jitted = jitted
        self._exe: dict = {}

    @staticmethod
    def _signature(args) -> tuple:
        leaves, tree = jax.tree.flatten(args)
        return tree, tuple((np.shape(x), str(x.dtype)) for x in leaves)

    def precompile(self, *args):
        sig = self._signature(args)
        if sig not in self._exe:
            self._exe[sig] = self.jitted.lower(*args).compile()
        return self

    def cache_size(self) -> int:
        return len(self._exe)

    def __call__(self, *args):
        return self.precompile(*args)._exe[self._signature(args)](*args)


def prepare_chunk(spec: Spec, static: tuple, cfg: dict) -> tuple:
    """Inputs of a chunk's compiled program from its learner configs: the exact solutions of every learner
    (one batched float64 value iteration, docs/model.md §1) and the traced parameters."""
    _, optimal, reachable = mdp.solve_batch(cfg["weights"], cfg["gamma"], static[0])
    return _inputs(spec, cfg, optimal, reachable)


def _inputs(spec: Spec, cfg: dict, optimal, reachable) -> tuple:
    params = _params(cfg)
    keys, eval_seeds = xla_options.host_jit(_keys_and_seeds, (2,))(np.asarray(cfg["seed"], np.uint32),
                                                                 np.uint32(spec.eval_seed), spec.eval_episodes)
    return keys, params, jnp.asarray(optimal), jnp.asarray(reachable), eval_seeds


def _params(cfg: dict) -> T.MDPParams:
    p = cfg["tv_probs"] / cfg["tv_probs"].sum(1, keepdims=True)
    f32, i32 = np.float32, np.int32
    return T.MDPParams(*(jnp.asarray(np.asarray(x, d)) for x, d in (
        (p, f32), (cfg["weights"], f32), (cfg["epsilon"], f32), (cfg["alpha"], f32), (cfg["gamma"], f32),
        (cfg["episode_len"], i32), (cfg["init_density"], f32), (cfg["kappa_period"], i32))))


def _placeholder_inputs(spec: Spec, cfg: dict, c: int) -> tuple:
    """``_inputs``' types and shapes for a chunk of ``c`` learners without computing anything (compiles
    nothing on the critical path before the training program's trace)."""
    keys, optimal, reachable, seeds = (jnp.asarray(np.zeros(sh, d)) for sh, d in (
        ((c, 2), np.uint32), ((c, 3, T.N_STATES, T.N_ACTIONS), bool), ((T.N_STATES,), bool),
        ((spec.eval_episodes,), np.uint32)))
    return keys, _params(cfg), optimal, reachable, seeds


def _keys_and_seeds(seed, eval_seed, n_eval: int):
    """The learners' PRNG key data (L, 2) uint32 and the evaluation episodes' seeds in one compiled call (op by
    op, a dozen eager compiles ran on the main thread before the training program's compile: 0.6-0.7 CPU-s cold,
    0.26-0.30 so). Raw key data, not typed keys: host threads slice it in NumPy (typed keys: eager gathers)."""
    keys = jax.random.key_data(jax.vmap(jax.random.key)(seed.astype(jnp.int32)))
    return keys, T.hash32(eval_seed ^ T.hash32(jnp.arange(1, n_eval + 1, dtype=jnp.uint32)))


def chunk_program(spec: Spec, static: tuple, mesh=None) -> ChunkProgram:
    """The compiled programs of a chunk of ``static``'s group (``precompile(*prepare_chunk(...),
    n_points=len(spec.curve_steps))`` compiles them; calling it returns ``finish_chunk``'s dict)."""
    n_lanes, envs, bootstrap = static
    return _train_fn(n_lanes, envs, bootstrap, spec.segments, eval_steps(spec), mesh)


def finish_chunk(out) -> dict:
    """Host arrays of a chunk program's outputs (policy int8, returns averaged over the fixed episodes)."""
    out = {k: np.asarray(v) for k, v in jax.device_get(out).items()}
    out["policy"] = out["policy"].astype(np.int8)
    out["returns"] = out["returns"].astype(np.float64).mean(-1)  # (L, points) over the fixed episodes, on host
    return out


def run_chunk(spec: Spec, static: tuple, cfg: dict, mesh=None) -> dict:
    """Pure per-chunk step: learner configs (arrays of one static group) → per-learner result arrays.

    Trains every learner from ``jax.random.key(seed)`` exactly as ``mdp.train`` does, solves each learner's
    exact policy (one batched float64 value iteration), certifies it. With ``mesh`` (1-D, axis "learners")
    the learners are split over its devices. A learner's row depends only on its own config.
    """
    return chunk_program(spec, static, mesh)(*prepare_chunk(spec, static, cfg))


def _plan(spec: Spec, n_dev: int) -> list:
    """[(group, static key, chunk number, learner indices, padded chunk size)] in the order computed."""
    plan = []
    for g, (static, idx) in enumerate(groups(spec)):
        c = chunk_size(spec, static[1], n_dev, len(idx))
        plan += [(g, static, ci, idx[s:s + c], c) for ci, s in enumerate(range(0, len(idx), c))]
    return plan


def _keep(res: dict) -> dict:
    """A chunk's arrays kept for the tables (policies are streamed into policies.npy from the chunk files)."""
    return {k: v for k, v in res.items() if k not in ("policy", "q")}


def _compute(spec, writer, todo, mesh, parts, timer, bar, n_plan) -> list:
    """Compute the chunks ``todo`` in order, as a pipeline on the critical path of the training programs: the
    next chunk's inputs (configs, exact solves) are prepared, and each trained chunk's evaluation (curve points,
    policies, predicates) and checkpoint run, on worker threads while the following chunk trains; the
    evaluation program compiles on a worker thread too. ``timer`` gets the seconds the main thread spent
    compiling, in the training programs ("learning"), waiting for exact solves and evaluations
    ("certification") and for checkpoint writes ("writing"). Returns each training program's wall seconds."""
    def configs(job):
        _, _, _, idx, c = job
        return learner_configs(spec, np.concatenate([idx, np.repeat(idx[-1:], c - len(idx))]))  # fixed shape

    n_points = len(spec.curve_steps)

    def post(fn, out, args, job):  # on the post thread: evaluate, write the chunk file
        g, _, ci, idx, _ = job
        res = {name: v[:len(idx)] for name, v in fn.finish(out, args).items()}
        res["index"] = idx
        writer.save_chunk(writer.chunk_path(g, ci), res)
        return res

    chunk_seconds, compiled, posts = [], {}, []
    with ThreadPoolExecutor(1) as prep_pool, ThreadPoolExecutor(1) as post_pool:
        def prep(job):
            return prep_pool.submit(lambda: prepare_chunk(spec, job[1], configs(job)))

        nxt = None
        for j, job in enumerate(todo):
            g, static, ci, idx, c = job
            fn = chunk_program(spec, static, mesh)
            if static not in compiled:  # compiled from placeholder inputs; the prep thread solves meanwhile
                tc = time.perf_counter()

                def start_inputs(job=job):  # the first inputs start once the training is lowered
                    nonlocal nxt
                    nxt = nxt or prep(job)

                compiled[static] = fn.compile_train(_placeholder_inputs(spec, configs(job), c), post_pool, n_points,
                                                    after_lowering=start_inputs)
                timer["compile"] += time.perf_counter() - tc
            nxt = nxt or prep(job)
            tw = time.perf_counter()
            args = nxt.result()
            timer["certification"] += time.perf_counter() - tw
            nxt = prep(todo[j + 1]) if j + 1 < len(todo) else None
            tc = time.perf_counter()
            out = jax.block_until_ready(fn.train(*args[:2]))
            chunk_seconds.append(time.perf_counter() - tc)
            timer["learning"] += chunk_seconds[-1]
            posts.append((g, ci, post_pool.submit(post, fn, out, args, job)))
            if bar is not None:
                bar.update(len(idx))
                bar.set_postfix(chunk=f"{len(parts) + j + 1}/{n_plan}")
        tc = time.perf_counter()
        for f in compiled.values():
            f.result()
        timer["compile"] += time.perf_counter() - tc
        tw = time.perf_counter()
        for g, ci, f in posts:
            parts[(g, ci)] = _keep(f.result())  # a failed evaluation or write raises here
        timer["certification"] += time.perf_counter() - tw
    return chunk_seconds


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
    multi = distributed.process()[1] > 1
    mine = [(g, static, ci, idx, c) for k, (g, static, ci, idx, c) in enumerate(plan)
            if not multi or distributed.mine(k)]
    parts, todo = {}, []
    for g, static, ci, idx, c in mine:
        res = writer.load_chunk(writer.chunk_path(g, ci), idx) if resume else None
        if res is None:
            todo.append((g, static, ci, idx, c))
        else:
            parts[(g, ci)] = _keep(res)
            if bar is not None:
                bar.update(len(idx))
    if max_chunks is not None:
        todo = todo[:max_chunks]
    timer = dict.fromkeys(SPLIT_KEYS, 0.0)
    chunk_seconds = _compute(spec, writer, todo, mesh, parts, timer, bar, len(plan))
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
                    parts[(g, ci)] = _keep(res)
    if len(parts) < len(plan):
        return {"complete": False, "chunks_done": len(parts), "chunks": len(plan)}
    order = np.concatenate([parts[(g, ci)]["index"] for g, _, ci, _, _ in plan])
    res = {k: np.concatenate([parts[(g, ci)][k] for g, _, ci, _, _ in plan]) for k in RESULT_KEYS
           if k != "policy"}
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    res = {k: v[inv] for k, v in res.items()}
    tw = time.perf_counter()
    pol_file = writer.write_policies(spec.n_learners, [writer.chunk_path(g, ci) for g, _, ci, _, _ in plan])
    timer["writing"] += time.perf_counter() - tw
    closed = None
    if spec.closed_loop is not None:
        tc = time.perf_counter()
        closed = closed_loop.closed_loop_columns(np.load(pol_file, mmap_mode="r"), learner_configs(
            spec, np.arange(spec.n_learners)), spec.closed_loop)
        timer["certification"] += time.perf_counter() - tc
    tw = time.perf_counter()
    summary = writer.write_tables(spec, res, closed)
    timer["writing"] += time.perf_counter() - tw
    summary.update(complete=True, chunks=len(plan), groups=len({p[0] for p in plan}), devices=n_dev,
                   processes=distributed.process()[1],
                   chunk_seconds=[round(t, 3) for t in chunk_seconds], out=str(writer.out))
    wall = time.perf_counter() - t0
    timer["other"] = max(0.0, wall - sum(timer[k] for k in SPLIT_KEYS if k != "other"))
    summary.update(wall_seconds=wall, time_seconds={k: round(v, 3) for k, v in timer.items()},
                   time_split={k: round(v / wall, 4) for k, v in timer.items()})
    files.write_json(writer.out / "summary.json", summary)
    return summary
