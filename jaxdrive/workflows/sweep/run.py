"""Policy sweeps: many Q-learners trained in one compiled, vmapped call per chunk and each certified.

Python API::

    from jaxdrive.workflows import sweep
    spec = sweep.load_spec({"style": "overtaking", "steps": 1500, "envs": 1024,
                            "axes": {"alpha": [0.5, 0.75], "seed": [0, 1]}})
    summary = sweep.run_sweep(spec, "out/sweep")          # results.parquet/.csv, curves.*, policies.npy

Layout: ``load_spec`` validates a spec (JSON/TOML/dict) before any work; ``plan`` enumerates learners (the
Cartesian product of the axes, last axis fastest) and groups them by their static choices (n_lanes, envs,
bootstrap; one compile each); ``run_chunk`` is the pure per-chunk step (learner configs + keys → arrays);
``SweepWriter`` owns every file (atomic chunk checkpoints, tables, policies), so a multi-process run needs
only one writer.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from pathlib import Path

import numpy as np

from jaxdrive import distributed, files, mdp
from jaxdrive.errors import ParameterError, UsageError, check_int, check_range

HYPER = tuple(mdp.HYPER_RANGES)  # epsilon, alpha, gamma, episode_len, init_density, kappa_period
INT_AXES = ("episode_len", "kappa_period", "seed", "n_lanes", "envs")
STATIC_AXES = ("n_lanes", "envs", "bootstrap")
ACTIONS = ("maintain", "accelerate", "brake", "left", "right")
AXIS_NAMES = ("weights", "mix", "tv_probs", *HYPER, "bootstrap", "seed", "n_lanes", "envs",
              *(f"weights.{f}" for f in mdp.FEATURES), *(f"tv_probs.{a}" for a in ACTIONS))
TOP_KEYS = {"style", "steps", "envs", "n_lanes", "bootstrap", "weights", "tv_probs", "seed", "chunk",
            "curve_every", "eval_episodes", "eval_seed", "max_learners", "closed_loop", "axes", *HYPER}
MAX_LEARNERS = 1_000_000  # hard cap (a stated maximum of the spec may be lower)
MAX_AXIS_VALUES = 100_000
PREDICATES = ("O1", "O2", "O3", "O4", "O5", "O6", "O7", "T1", "T2", "T3", "T4", "T5", "T6", "T7")


# ------------------------------------------------------------------------------------------------ spec

@dataclasses.dataclass
class Axis:
    name: str
    values: list  # resolved values (numbers, strings, 9-/5-vectors or mix coefficient lists)
    styles: tuple = ()  # for "mix": the named styles mixed


@dataclasses.dataclass
class Spec:
    base: dict  # resolved base learner config (weights, tv_probs, hyper, seed, n_lanes, envs, bootstrap)
    style: str
    steps: int
    axes: list  # [Axis]
    chunk: int | None
    curve_every: int
    eval_episodes: int
    eval_seed: int
    max_learners: int
    closed_loop: dict | None
    raw: dict  # the spec as given (JSON-able), stored in DIR/spec.json

    @property
    def sizes(self) -> tuple:
        return tuple(len(a.values) for a in self.axes)

    @property
    def n_learners(self) -> int:
        return math.prod(self.sizes)


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _axis_numbers(name, form) -> list:
    """Expand a numeric axis form: list | {grid|log_grid|uniform|log_uniform: [lo, hi], num, seed} | {range}."""
    if isinstance(form, list):
        vals = form
    elif isinstance(form, dict):
        kinds = [k for k in ("grid", "log_grid", "uniform", "log_uniform", "range") if k in form]
        extra = set(form) - {"grid", "log_grid", "uniform", "log_uniform", "range", "num", "seed"}
        if len(kinds) != 1 or extra:
            raise UsageError(f"axes.{name}: give a list or one of grid/log_grid/uniform/log_uniform (with num) "
                             f"or range [start, stop) (got keys {sorted(form)})")
        kind = kinds[0]
        bounds = form[kind]
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(_is_num(b) for b in bounds)):
            raise ParameterError(f"axes.{name}.{kind}", "two numbers [lo, hi]", bounds)
        lo, hi = (check_range(f"axes.{name}.{kind}", b) for b in bounds)
        if kind == "range":
            lo, hi = check_int(f"axes.{name}.range", lo, 0, 2**31), check_int(f"axes.{name}.range", hi, 0, 2**31)
            if hi - lo > MAX_AXIS_VALUES:
                raise ParameterError(f"axes.{name}.range", f"at most {MAX_AXIS_VALUES} values", bounds)
            vals = list(range(lo, hi))
        else:
            num = check_int(f"axes.{name}.num", form.get("num"), 1, MAX_AXIS_VALUES)
            if lo > hi:
                raise ParameterError(f"axes.{name}.{kind}", "lo ≤ hi", bounds)
            if kind.startswith("log") and lo <= 0:
                raise ParameterError(f"axes.{name}.{kind}", "positive bounds (log scale)", bounds)
            if kind == "grid":
                vals = np.linspace(lo, hi, num).tolist()
            elif kind == "log_grid":
                vals = np.geomspace(lo, hi, num).tolist()
            else:
                rng = np.random.default_rng(check_int(f"axes.{name}.seed", form.get("seed", 0), 0, 2**63 - 1))
                u = rng.random(num)
                vals = (lo + (hi - lo) * u if kind == "uniform" else np.exp(np.log(lo) + np.log(hi / lo) * u)).tolist()
            if name in INT_AXES:
                vals = sorted(set(int(round(v)) for v in vals)) if kind.endswith("grid") else \
                    [int(round(v)) for v in vals]
    else:
        raise UsageError(f"axes.{name}: give a list of values or an object such as {{\"grid\": [lo, hi], \"num\": n}}")
    if not vals:
        raise ParameterError(f"axes.{name}", "a non-empty list of values", vals)
    if len(vals) > MAX_AXIS_VALUES:
        raise ParameterError(f"axes.{name}", f"at most {MAX_AXIS_VALUES} values", len(vals))
    return vals


def _mix_axis(form) -> Axis:
    """{"styles": [a, b, ...], "values": [λ | [c_a, c_b, ...], ...]} or {"styles": [a, b], "grid": [0, 1], "num": n}."""
    if not isinstance(form, dict) or "styles" not in form:
        raise UsageError('axes.mix: give {"styles": ["overtaking", "tailgating"], "values": [0, 0.5, 1]} '
                         '(λ = share of the second style) or coefficient lists, or grid/num instead of values')
    styles = form["styles"]
    if not (isinstance(styles, list) and len(styles) >= 2 and all(s in mdp.STYLES for s in styles)):
        raise ParameterError("axes.mix.styles", f"a list of at least two of {sorted(mdp.STYLES)}", styles)
    rest = {k: v for k, v in form.items() if k != "styles"}
    raw = rest.get("values") if "values" in rest else _axis_numbers("mix", rest)
    if not isinstance(raw, list) or not raw:
        raise ParameterError("axes.mix.values", "a non-empty list", raw)
    out = []
    for v in raw:
        if _is_num(v) and len(styles) == 2:
            c = [1.0 - float(v), float(v)]
        elif isinstance(v, list) and len(v) == len(styles) and all(_is_num(x) for x in v):
            c = [float(x) for x in v]
        else:
            raise ParameterError("axes.mix.values", f"numbers λ in [0, 1] (two styles) or lists of {len(styles)} "
                                 "coefficients", v)
        if any(not math.isfinite(x) or x < 0 for x in c) or abs(sum(c) - 1.0) > 1e-9:
            raise ParameterError("axes.mix.values", "convex coefficients (≥ 0, summing to 1)", v)
        out.append(c)
    return Axis("mix", out, tuple(styles))


def _weights_list(style, v, name):
    if isinstance(v, dict):
        unknown = set(v) - set(mdp.FEATURES)
        if unknown:
            raise ParameterError(name, f"keys among {list(mdp.FEATURES)}", sorted(unknown))
        base = dict(zip(mdp.FEATURES, mdp.STYLES[style]))
        base.update(v)
        return [base[f] for f in mdp.FEATURES]
    if not isinstance(v, list):
        raise ParameterError(name, f"{len(mdp.FEATURES)} numbers in order {list(mdp.FEATURES)}", v)
    return list(v)


def _check_value(name, v, base):
    """Validate one axis value by applying it to the base config (raises naming axes.<name>)."""
    cfg = _apply(dict(base), name, v, ())
    _check_config(cfg, prefix=f"axes.{name}")
    return v


def _apply(cfg: dict, name: str, v, styles) -> dict:
    if name == "weights":
        cfg["weights"] = list(v)
    elif name == "mix":
        w = sum(c * np.asarray(mdp.STYLES[s], np.float64) for c, s in zip(v, styles))
        cfg["weights"] = w.tolist()
    elif name.startswith("weights."):
        w = list(cfg["weights"])
        w[mdp.FEATURES.index(name.split(".", 1)[1])] = v
        cfg["weights"] = w
    elif name.startswith("tv_probs."):
        p = list(cfg["tv_probs"])
        p[ACTIONS.index(name.split(".", 1)[1])] = v
        cfg["tv_probs"] = p
    else:
        cfg[name] = list(v) if name == "tv_probs" else v
    return cfg


def _check_config(cfg: dict, prefix: str) -> dict:
    """The validation of `jaxdrive train` (mdp.check_*) on one learner config; parameter names get ``prefix``."""
    try:
        cfg["weights"] = mdp.check_weights(cfg["weights"]).tolist()
        h = mdp.check_hyper(**{k: cfg[k] for k in HYPER}, tv_probs=cfg["tv_probs"])
        cfg.update(h)
        cfg["tv_probs"] = list(h["tv_probs"])
        cfg["seed"] = check_int("seed", cfg["seed"], 0, mdp.MAX_SEED)
        cfg["n_lanes"] = mdp.check_n_lanes(cfg["n_lanes"])
        cfg["envs"] = check_int("envs", cfg["envs"], 1, mdp.MAX_ENVS)
        mdp.check_bootstrap(cfg["bootstrap"])
    except ParameterError as e:
        raise ParameterError(f"{prefix}: {e.name}" if prefix else e.name, e.requirement, e.value) from None
    return cfg


def load_spec(spec) -> Spec:
    """Parse and validate a sweep spec (path to .json/.toml, or a dict) before any work starts."""
    raw = files.read_spec_object(spec, "SPEC", "sweep spec") if isinstance(spec, str | Path) else spec
    if not isinstance(raw, dict):
        raise UsageError("sweep spec: the top level must be an object / table")
    unknown = set(raw) - TOP_KEYS
    if unknown:
        raise UsageError(f"sweep spec: unknown key(s) {sorted(unknown)}; valid keys: {sorted(TOP_KEYS)}")
    style = raw.get("style", "overtaking")
    if style not in mdp.STYLES:
        raise ParameterError("style", f"one of {sorted(mdp.STYLES)}", style)
    base = {"weights": _weights_list(style, raw.get("weights", list(mdp.STYLES[style])), "weights"),
            "tv_probs": raw.get("tv_probs", list(mdp.TV_PROBS)),
            "seed": raw.get("seed", 0), "n_lanes": raw.get("n_lanes", 5), "envs": raw.get("envs", 1024),
            "bootstrap": raw.get("bootstrap", "expected"), **{k: raw.get(k, mdp.DEFAULT_HYPER[k]) for k in HYPER}}
    base = _check_config(base, prefix="")
    steps = check_int("steps", raw.get("steps", 1500), 1, mdp.MAX_STEPS)
    axes_raw = raw.get("axes", {})
    if not isinstance(axes_raw, dict):
        raise UsageError("sweep spec: 'axes' must be an object {axis name: values}")
    axes = []
    for name, form in axes_raw.items():
        if name not in AXIS_NAMES:
            raise UsageError(f"sweep spec: unknown axis {name!r}; valid axes: {', '.join(AXIS_NAMES)}")
        if name == "mix":
            ax = _mix_axis(form)
            for v in ax.values:
                _check_config(_apply(dict(base), "mix", v, ax.styles), prefix="axes.mix")
        elif name in ("weights", "tv_probs", "bootstrap"):
            if not isinstance(form, list) or not form:
                raise ParameterError(f"axes.{name}", "a non-empty list of values", form)
            if name == "weights":  # {feature: value} entries override the style's weights
                form = [_weights_list(style, v, f"axes.weights[{i}]") for i, v in enumerate(form)]
            ax = Axis(name, [_check_value(name, v, base) for v in form])
        else:
            ax = Axis(name, [_check_value(name, v, base) for v in _axis_numbers(name, form)])
        axes.append(ax)
    if len({a.name for a in axes} & {"weights", "mix"}) > 1:
        raise UsageError("sweep spec: axes 'weights' and 'mix' both set the whole weight vector; give one")
    max_learners = check_int("max_learners", raw.get("max_learners", 100_000), 1, MAX_LEARNERS)
    n = math.prod(len(a.values) for a in axes)
    if n > max_learners:
        raise ParameterError("axes", f"at most max_learners = {max_learners} learners (the product of the axis "
                             "sizes)", n)
    envs_all = [base["envs"]] + [v for a in axes if a.name == "envs" for v in a.values]
    for e in envs_all:
        mdp.check_run_size(steps, e)
    chunk = raw.get("chunk")
    chunk = None if chunk is None else check_int("chunk", chunk, 1, 4096)
    curve_every = check_int("curve_every", raw.get("curve_every", max(1, steps // 10)), 1, steps)
    cl = raw.get("closed_loop")
    if cl is not None:
        if not isinstance(cl, dict) or set(cl) - {"scenes", "duration", "seed"}:
            raise UsageError('sweep spec: closed_loop must be {"scenes": M, "duration": seconds, "seed": s}')
        cl = {"scenes": check_int("closed_loop.scenes", cl.get("scenes", 8), 1, 4096),
              "duration": check_range("closed_loop.duration", cl.get("duration", 20.0), 1.0, 600.0),
              "seed": check_int("closed_loop.seed", cl.get("seed", 0), 0, mdp.MAX_SEED)}
    return Spec(base=base, style=style, steps=steps, axes=axes, chunk=chunk, curve_every=curve_every,
                eval_episodes=check_int("eval_episodes", raw.get("eval_episodes", 32), 1, 4096),
                eval_seed=check_int("eval_seed", raw.get("eval_seed", 12345), 0, mdp.MAX_SEED),
                max_learners=max_learners, closed_loop=cl, raw=raw)


# ------------------------------------------------------------------------------------------------ plan

def learner_configs(spec: Spec, index) -> dict:
    """Configs of learners ``index`` (rows of the product table) as arrays: weights (L, 9), tv_probs (L, 5) …"""
    index = np.asarray(index, np.int64)
    sizes = spec.sizes
    digits = np.unravel_index(index, sizes) if sizes else ()
    cols = {k: [] for k in ("weights", "tv_probs", *HYPER, "seed", "n_lanes", "envs", "bootstrap")}
    for j in range(len(index)):
        cfg = dict(spec.base)
        for ax, d in zip(spec.axes, digits):
            cfg = _apply(cfg, ax.name, ax.values[int(d[j])], ax.styles)
        for k in cols:
            cols[k].append(cfg[k])
    out = {k: np.asarray(v) for k, v in cols.items()}
    out["weights"] = out["weights"].astype(np.float64)
    out["tv_probs"] = out["tv_probs"].astype(np.float64)
    return out


def groups(spec: Spec) -> list:
    """[(static key (n_lanes, envs, bootstrap), learner indices)] in first-appearance order (one compile each)."""
    sizes = spec.sizes
    static = [i for i, a in enumerate(spec.axes) if a.name in STATIC_AXES]
    if not static:
        b = spec.base
        return [((b["n_lanes"], b["envs"], b["bootstrap"]), np.arange(spec.n_learners))]
    digits = np.stack(np.unravel_index(np.arange(spec.n_learners), sizes), 1)[:, static]
    out = []
    for combo in itertools.product(*(range(sizes[i]) for i in static)):
        idx = np.flatnonzero(np.all(digits == np.asarray(combo), axis=1))
        cfg = dict(spec.base)
        for i, d in zip(static, combo):
            cfg = _apply(cfg, spec.axes[i].name, spec.axes[i].values[d], ())
        out.append(((cfg["n_lanes"], cfg["envs"], cfg["bootstrap"]), idx))
    return out


def chunk_size(spec: Spec, envs: int, n_devices: int, n_group: int) -> int:
    """Learners per compiled call, a multiple of the device count: the spec's ``chunk`` as given (the last chunk
    is padded, so every sweep with that chunk shares one compile), else ~2^17 rollouts, at most the group."""
    c = spec.chunk or min(max(1, min(256, (1 << 17) // envs)), n_group)
    return int(math.ceil(c / n_devices) * n_devices)


def eval_steps(spec: Spec) -> int:
    """Static length of the evaluation episodes: the longest episode_len in the sweep."""
    lens = [spec.base["episode_len"]] + [v for a in spec.axes if a.name == "episode_len" for v in a.values]
    return int(max(lens))


# ------------------------------------------------------------------------------------- the chunk step

TRACES = {"train": 0}  # trace counter: a retrace means a recompile (tests assert it stays put)
_FNS = {}


def _train_fn(n_lanes, envs, bootstrap, segments, n_eval_steps, mesh):
    import jax

    from jaxdrive.kernels import qlearning as QL
    from jaxdrive.kernels import traffic as T

    key = (n_lanes, envs, bootstrap, segments, n_eval_steps, mesh)
    if key not in _FNS:
        def block(keys, params, optimal, reachable, eval_seeds):
            TRACES["train"] += 1
            st, counts, rets = QL.train_learners(keys, params, optimal, reachable, eval_seeds, envs, segments,
                                                 n_lanes, bootstrap, n_eval_steps)
            policy = QL.greedy_policy(st.q, st.visits)
            fails = jax.vmap(T.behaviour_failures)(policy)
            nfail = jax.numpy.stack([jax.numpy.sum(fails[k].astype(jax.numpy.int32), axis=(1, 2))
                                     for k in PREDICATES], 1)
            return {"q": st.q, "policy": policy, "fails": nfail, "episodes": st.episodes, "steps": st.step,
                    "counts": counts, "returns": rets}

        if mesh is not None:  # learners split over the devices; no communication (each block independent)
            from jax.sharding import PartitionSpec as P

            block = jax.shard_map(block, mesh=mesh, in_specs=(P("learners"), P("learners"), P("learners"), P(), P()),
                                  out_specs=P("learners"), check_vma=False)
            _FNS[key] = jax.jit(block)
        else:  # one device: the learners split over concurrent calls from host threads
            from jaxdrive.host_threads import SplitBatch

            _FNS[key] = SplitBatch(jax.jit(block), n_batched=3, min_slice=1)
    return _FNS[key]


def _segments(steps, every):
    return (every, steps // every, steps % every)


def run_chunk(spec: Spec, static: tuple, cfg: dict, mesh=None) -> dict:
    """Pure per-chunk step: learner configs (arrays of one static group) → per-learner result arrays.

    Trains every learner from ``jax.random.key(seed)`` exactly as ``mdp.train`` does, solves each learner's
    exact policy (one batched float64 value iteration), certifies it. With ``mesh`` (1-D, axis "learners")
    the learners are split over its devices. A learner's row depends only on its own config.
    """
    import jax
    import jax.numpy as jnp

    from jaxdrive.kernels import traffic as T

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
    fn = _train_fn(n_lanes, envs, bootstrap, _segments(spec.steps, spec.curve_every), eval_steps(spec), mesh)
    out = fn(keys, params, jnp.asarray(optimal), jnp.asarray(reachable), eval_seeds)
    out = {k: np.asarray(v) for k, v in jax.device_get(out).items()}
    out["policy"] = out["policy"].astype(np.int8)
    out["returns"] = out["returns"].astype(np.float64).mean(-1)  # (L, points) over the fixed episodes, on host
    return out


# ------------------------------------------------------------------------------------------------- I/O

RESULT_KEYS = ("index", "policy", "fails", "episodes", "steps", "counts", "returns")


class SweepWriter:
    """Every file of a sweep folder: spec.json, atomic per-chunk checkpoints, the final tables and policies."""

    def __init__(self, out_dir, spec: Spec, resume: bool):
        self.out = files.check_output_path("--out", out_dir, kind="dir")
        self.spec = spec
        self.chunks = self.out / "chunks"
        doc = {"spec": spec.raw, "n_learners": spec.n_learners}
        spec_file = self.out / "spec.json"
        if resume:
            if not spec_file.exists():
                raise UsageError(f"--resume: no spec.json in {str(self.out)!r} (nothing to resume)")
            old = files.read_json_object(spec_file, "--resume")
            if old != json.loads(json.dumps(doc)):
                raise UsageError(f"--resume: {str(spec_file)!r} holds a different sweep spec")
        elif spec_file.exists() or self.chunks.exists():
            raise UsageError(f"--out: {str(self.out)!r} already holds a sweep; pass --resume or choose a new folder")
        self._doc = doc

    def start(self):
        distributed.barrier("sweep-checked")  # every process checked --out before process 0 writes
        if distributed.is_writer():
            self.chunks.mkdir(parents=True, exist_ok=True)
            if not (self.out / "spec.json").exists():
                files.write_json(self.out / "spec.json", self._doc)
        distributed.barrier("sweep-started")

    def chunk_path(self, group: int, chunk: int) -> Path:
        return self.chunks / f"g{group:03d}_c{chunk:06d}.npz"

    def load_chunk(self, path: Path, index) -> dict | None:
        """A finished chunk's arrays, None if absent; a damaged file is a UsageError naming it."""
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as d:
                res = {k: np.asarray(d[k]) for k in RESULT_KEYS}
        except Exception as e:  # noqa: BLE001 - any damage is a clear error naming the file
            raise UsageError(f"--resume: chunk file {str(path)!r} is damaged ({type(e).__name__}: {e}); "
                             "delete it to recompute that chunk") from None
        if not np.array_equal(res["index"], index):
            raise UsageError(f"--resume: chunk file {str(path)!r} belongs to another learner set; delete it")
        return res

    def save_chunk(self, path: Path, res: dict):
        files.write_npz(path, **{k: res[k] for k in RESULT_KEYS})

    def write_tables(self, spec: Spec, res: dict, closed=None) -> dict:
        """results.parquet/.csv (one row per learner), curves.parquet/.csv (long), policies.npy → summary."""
        import pyarrow as pa
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        n = spec.n_learners
        idx = np.arange(n)
        cfg = learner_configs(spec, idx)
        cols = {"learner": idx}
        digits = np.unravel_index(idx, spec.sizes) if spec.sizes else ()
        for ax, d in zip(spec.axes, digits):
            if ax.name in ("weights", "tv_probs"):
                cols[f"{ax.name}_index"] = d.astype(np.int64)
            elif ax.name == "mix":
                coef = np.asarray(ax.values)[d]
                for j, s in enumerate(ax.styles):
                    cols[f"mix_{s}"] = coef[:, j]
        for j, f in enumerate(mdp.FEATURES):
            cols[f"w_{f}"] = cfg["weights"][:, j]
        for j, a in enumerate(ACTIONS):
            cols[f"tv_{a}"] = cfg["tv_probs"][:, j]
        for k in (*HYPER, "seed", "n_lanes", "envs", "bootstrap"):
            cols[k] = cfg[k]
        own = mdp.PREDICATE_PREFIX[spec.style]
        ag_v, ag_a = _agreements(res["counts"])  # (L, points)
        cols["agreement_with_exact"] = ag_v[:, -1]
        cols["agreement_all_states"] = ag_a[:, -1]
        cols["visited_states"] = res["counts"][:, -1, 1].astype(np.int64)
        cols["style_failures"] = res["fails"][:, [i for i, p in enumerate(PREDICATES) if p.startswith(own)]].sum(1)
        for j, p in enumerate(PREDICATES):
            cols[f"fail_{p}"] = res["fails"][:, j].astype(np.int64)
        mean_ret = res["returns"]  # (L, points), mean over the fixed evaluation episodes
        cols["mean_return"] = mean_ret[:, -1]
        cols["transitions"] = res["steps"].astype(np.int64) * cfg["envs"].astype(np.int64)
        cols["episodes"] = res["episodes"].astype(np.int64)
        for k, v in (closed or {}).items():
            cols[k] = v
        table = pa.table({k: np.asarray(v) for k, v in cols.items()})
        self._write_table(table, "results", pq, pacsv)
        k, n_full, rem = _segments(spec.steps, spec.curve_every)
        steps_at = np.asarray([k * (i + 1) for i in range(n_full)] + ([spec.steps] if rem else []), np.int64)
        n_pts = len(steps_at)
        curves = pa.table({
            "learner": np.repeat(idx, n_pts), "point": np.tile(np.arange(n_pts), n),
            "steps": np.tile(steps_at, n), "transitions": np.repeat(cfg["envs"].astype(np.int64), n_pts) *
            np.tile(steps_at, n),
            "agreement_with_exact": ag_v.reshape(-1), "agreement_all_states": ag_a.reshape(-1),
            "mean_return": mean_ret.reshape(-1)})
        self._write_table(curves, "curves", pq, pacsv)
        return {"n_learners": n, "style": spec.style, "axes": {a.name: len(a.values) for a in spec.axes},
                "agreement_with_exact": _stats(cols["agreement_with_exact"]),
                "agreement_all_states": _stats(cols["agreement_all_states"]),
                "style_failures": _stats(cols["style_failures"]), "mean_return": _stats(cols["mean_return"]),
                "learners_with_zero_style_failures": int(np.sum(cols["style_failures"] == 0)),
                "transitions": int(np.sum(cols["transitions"])),
                "files": ["results.parquet", "results.csv", "curves.parquet", "curves.csv", "policies.npy"]}

    def write_policies(self, n: int, chunk_files: list) -> Path:
        """DIR/policies.npy (n, 3, 320) int8 filled chunk by chunk from the checkpoints (bounded memory),
        written to a temporary file and renamed."""
        import os

        final = self.out / "policies.npy"
        tmp = self.out / "policies.npy.tmp"
        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.int8, shape=(n, 3, 320))
        for path in chunk_files:
            with np.load(path, allow_pickle=False) as d:
                mm[d["index"]] = d["policy"]
        mm.flush()
        del mm
        os.replace(tmp, final)
        return final

    def _write_table(self, table, name, pq, pacsv):
        import io as _io

        sink = _io.BytesIO()
        pq.write_table(table, sink)
        files.write_bytes(self.out / f"{name}.parquet", sink.getvalue())
        sink = _io.BytesIO()
        pacsv.write_csv(table, sink)
        files.write_bytes(self.out / f"{name}.csv", sink.getvalue())


def _agreements(counts):
    """(ok visited / visited, ok reachable / reachable) in float64 from ``policy_agreement`` counts (..., 4)."""
    c = counts.astype(np.int64)
    return np.where(c[..., 1] > 0, c[..., 0] / np.maximum(c[..., 1], 1), 0.0), c[..., 2] / c[..., 3]


def _stats(x) -> dict:
    x = np.asarray(x, np.float64)
    return {"mean": float(x.mean()), "min": float(x.min()), "max": float(x.max())}


# ------------------------------------------------------------------------------------------------ run

def local_mesh():
    """1-D mesh "learners" over the local devices when there are several, else None."""
    import jax

    devs = jax.local_devices()
    if len(devs) < 2:
        return None
    from jax.sharding import Mesh

    return Mesh(np.asarray(devs), ("learners",))


def run_sweep(spec, out_dir, resume: bool = False, progress: bool = True, max_chunks: int | None = None) -> dict:
    """Train and certify every learner of ``spec`` (see ``load_spec``); write DIR; return the summary dict.

    ``max_chunks`` stops after that many newly computed chunks without writing tables (testing hook for
    --resume). Row order = ``itertools.product`` of the axes in the order given. Under ``jax.distributed``
    (``distributed.initialize``) process i computes the chunks k of the plan with k % N == i, then process 0
    reads every chunk file and writes the tables; the others return {"complete": True, "writer": False}.
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    writer = SweepWriter(out_dir, spec, resume)
    if spec.closed_loop is not None:
        from jaxdrive.workflows.sweep import closed_loop as sweep_closed_loop

        sweep_closed_loop.check_available()
    mesh = local_mesh()
    n_dev = 1 if mesh is None else mesh.devices.size
    writer.start()
    plan = []
    for g, (static, idx) in enumerate(groups(spec)):
        c = chunk_size(spec, static[1], n_dev, len(idx))
        plan += [(g, static, ci, idx[s:s + c], c) for ci, s in enumerate(range(0, len(idx), c))]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spec.n_learners, unit="learner", desc="sweep", leave=False)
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
            res = {k: v[:len(idx)] for k, v in res.items()}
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
        distributed.barrier("sweep-chunks")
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
        from jaxdrive.workflows.sweep import closed_loop as sweep_closed_loop

        closed = sweep_closed_loop.closed_loop_columns(np.load(pol_file, mmap_mode="r"), learner_configs(
            spec, np.arange(spec.n_learners)), spec.closed_loop)
    summary = writer.write_tables(spec, res, closed)
    summary.update(complete=True, chunks=len(plan), groups=len({p[0] for p in plan}), devices=n_dev,
                   processes=distributed.process()[1],
                   chunk_seconds=[round(t, 3) for t in chunk_seconds],
                   wall_seconds=time.perf_counter() - t0, out=str(writer.out))
    files.write_json(writer.out / "summary.json", summary)
    return summary


def axis_column(ax: Axis) -> str:
    """The results-table column that carries an axis's value."""
    if ax.name in ("weights", "tv_probs"):
        return f"{ax.name}_index"
    if ax.name == "mix":
        return f"mix_{ax.styles[-1]}"
    if ax.name.startswith("weights."):
        return "w_" + ax.name.split(".", 1)[1]
    if ax.name.startswith("tv_probs."):
        return "tv_" + ax.name.split(".", 1)[1]
    return ax.name


def load_results(out_dir) -> tuple:
    """(spec, results table as dict of arrays, curves as dict of arrays) of a finished sweep folder."""
    import pyarrow.parquet as pq

    out = Path(out_dir)
    try:
        spec = load_spec(json.loads((out / "spec.json").read_text())["spec"])
        res = {k: np.asarray(v) for k, v in pq.read_table(out / "results.parquet").to_pydict().items()}
        cur = {k: np.asarray(v) for k, v in pq.read_table(out / "curves.parquet").to_pydict().items()}
    except (OSError, ValueError, KeyError) as e:
        raise UsageError(f"{str(out)!r} is not a finished sweep folder ({type(e).__name__}: {e})") from None
    return spec, res, cur
