"""Host layer of the traffic MDP (docs/model.md §1): validated params, Table III styles, training with progress
and resume (the checkpoint file: ``mdp_checkpoint``), the exact solution, behaviour predicates and policy I/O.

Python API::

    from jaxdrive import mdp
    res = mdp.train("overtaking", steps=1500, envs=1024, seed=0, out="out/train")   # -> TrainResult
    q = mdp.load_policy("out/train")            # (3, 320, 5) float32 Q table
    sol = mdp.solve("tailgating")               # exact optimal Q by value iteration (float64)
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from jaxdrive import files, xla_options
from jaxdrive import mdp_checkpoint as ckpt
from jaxdrive.errors import ParameterError, UsageError, check_int, check_range
from jaxdrive.kernels import qlearning as QL
from jaxdrive.kernels import traffic as T

# One source of truth is kernels/traffic; these are re-exports.
FEATURES = T.FEATURE_NAMES
TV_PROBS = T.TV_PROBS
STYLES = T.STYLES
PREDICATE_PREFIX = T.STYLE_PREDICATE_PREFIX
DEFAULT_HYPER = T.DEFAULT_HYPER
CHECKPOINT = ckpt.CHECKPOINT

# Valid ranges, one table for `jaxdrive train` and `jaxdrive sweep`: (lo, hi, lo_open, hi_open, integer).
# γ ≤ 0.999: a horizon 1/(1-γ) of at most 1000 steps (value iteration converges in ~3·10^4 sweeps);
# |w| ≤ 1e6: Q ≤ 9·1e6/(1-γ) ≈ 1e10 stays exact-ish in float32; episode_len ≤ 10^5 steps
# (kappa_mode is exact below 2^20); kappa_period ≤ 10^4 steps per curvature mode.
HYPER_RANGES = {
    "epsilon": (0.0, 1.0, False, False, False),
    "alpha": (0.0, 1.0, True, False, False),
    "gamma": (0.0, 0.999, False, False, False),
    "episode_len": (1, 100_000, False, False, True),
    "init_density": (0.0, 1.0, False, False, False),
    "kappa_period": (1, 10_000, False, False, True),
}
WEIGHT_LIMIT = 1e6
TV_PROB_LIMIT = 1e6
MAX_STEPS = 1_000_000  # synchronous steps per run
MAX_ENVS = 1 << 20  # rollouts per learner (~40 MB of rollout state)
MAX_TRANSITIONS = 10**10  # steps × envs: about 10 min at 1.7e7 transitions/s on a 2-core CPU
MAX_SEED = 2**31 - 1


def is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def check_hyper(**hyper) -> dict:
    """Validate hyper-parameters against ``HYPER_RANGES`` (+ ``tv_probs``); returns {name: float/int/tuple}."""
    out = {}
    for name, v in hyper.items():
        if name == "tv_probs":
            out[name] = check_tv_probs(v)
            continue
        if name not in HYPER_RANGES:
            raise ParameterError(name, f"one of {sorted(HYPER_RANGES) + ['tv_probs']}", name)
        lo, hi, lo_open, hi_open, integer = HYPER_RANGES[name]
        if isinstance(v, np.ndarray) and v.ndim == 0:
            v = v.item()
        if not is_number(v):
            raise ParameterError(name, "a number", v)
        out[name] = check_int(name, v, lo, hi) if integer else check_range(name, v, lo, hi, lo_open, hi_open)
    return out


def check_tv_probs(p) -> tuple:
    """5 finite non-negative TV move weights (maintain, accelerate, brake, left, right), maintain > 0."""
    vals = list(p) if isinstance(p, list | tuple | np.ndarray) else None
    if vals is None or len(vals) != 5 or not all(is_number(x) for x in vals):
        raise ParameterError("tv_probs", "5 numbers (maintain, accelerate, brake, left, right)", p)
    for name, x in zip(T.ACTION_NAMES, vals):
        check_range(f"tv_probs.{name}", x, 0, TV_PROB_LIMIT)
    if vals[0] <= 0:
        raise ParameterError("tv_probs.maintain", "> 0 (a TV must be able to stay)", vals[0])
    return tuple(float(x) for x in vals)


def check_weights(weights, name="weights") -> np.ndarray:
    """9 finite numbers with |w| ≤ WEIGHT_LIMIT (strings, bools, NaN, inf refused) → float64 array."""
    vals = list(weights) if isinstance(weights, list | tuple | np.ndarray) else None
    if vals is None or len(vals) != len(FEATURES):
        raise ParameterError(name, f"{len(FEATURES)} numbers in order {list(FEATURES)}", weights)
    for f, v in zip(FEATURES, vals):
        if not is_number(v):
            raise ParameterError(f"{name}.{f}", "a number", v)
        check_range(f"{name}.{f}", v, -WEIGHT_LIMIT, WEIGHT_LIMIT)
    return np.asarray(vals, np.float64)


def style_weights(style: str, weights=None) -> np.ndarray:
    """Reward weights for ``style`` (Table III), or ``weights`` (9 numbers / {feature: value} / JSON path)."""
    if weights is None:
        if style not in STYLES:
            raise ParameterError("style", f"one of {sorted(STYLES)}", style)
        return np.asarray(STYLES[style], np.float64)
    if isinstance(weights, str | Path):
        if str(weights).strip() == "":
            raise UsageError("--weights: an empty path is not a weights file")
        try:
            weights = json.loads(Path(weights).read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"cannot read weights file {weights}: {e}") from e
    if isinstance(weights, dict):
        weights = override_weights(style, weights)
    return check_weights(weights)


def override_weights(style: str, table: dict, name: str = "weights") -> list:
    """The Table III weights of ``style`` (overtaking for an unnamed style) with the features that ``table``
    names replaced by its values, in ``FEATURES`` order (values not yet checked; unknown features refused)."""
    unknown = set(table) - set(FEATURES)
    if unknown:
        raise ParameterError(name, f"keys among {list(FEATURES)}", sorted(unknown))
    base = dict(zip(FEATURES, STYLES.get(style, STYLES["overtaking"])))
    base.update(table)
    return [base[f] for f in FEATURES]


def make_params(weights, tv_probs=TV_PROBS, **hyper):
    """Validated ``kernels.traffic.MDPParams`` (every field traced); ``hyper`` as in ``DEFAULT_HYPER``."""
    h = check_hyper(**{**DEFAULT_HYPER, **hyper, "tv_probs": tv_probs})
    p = np.asarray(h["tv_probs"], float)
    p = p / p.sum()
    w = style_weights("", weights) if not isinstance(weights, np.ndarray) else check_weights(weights)
    return T.MDPParams(jnp.asarray(p, jnp.float32), jnp.asarray(w, jnp.float32), jnp.float32(h["epsilon"]),
                       jnp.float32(h["alpha"]), jnp.float32(h["gamma"]), jnp.int32(h["episode_len"]),
                       jnp.float32(h["init_density"]), jnp.int32(h["kappa_period"]))


def check_n_lanes(n_lanes):
    return check_int("n_lanes", n_lanes, 2, 6)  # the 5 × n window is a 32-bit mask


def check_run_size(steps, envs):
    """Steps and rollouts of one learner, bounded by ``MAX_STEPS``, ``MAX_ENVS`` and ``MAX_TRANSITIONS``."""
    steps = check_int("steps", steps, 1, MAX_STEPS)
    envs = check_int("envs", envs, 1, MAX_ENVS)
    if steps * envs > MAX_TRANSITIONS:
        raise ParameterError("steps", f"such that steps × envs ≤ {MAX_TRANSITIONS:.0e} transitions (~10 min)",
                             steps)
    return steps, envs


# ------------------------------------------------------------------------------------------ exact

@dataclasses.dataclass
class SolveResult:
    q: np.ndarray  # (3, 320, 5) float64, representative lane per state index
    optimal: np.ndarray  # (3, 320, 5) bool, optimal actions (ties included)
    q_lane: np.ndarray  # (3, n_lanes, 256, 5) float64
    policy: np.ndarray  # (3, 320) greedy actions (first argmax)
    failures: dict | None  # predicate -> list of (kappa, s); None from solve(check=False)
    reachable: np.ndarray | None = None  # (320,) bool, state indices that exist for this lane count


VI_TOL = 1e-12  # value iteration stops when its error bound is below VI_TOL·max(1, max|Q|)
VI_MAX_ITERS = 100_000
SOLVE_MIN_ROWS = 8  # a padded row costs ~7 ms CPU per chunk; a solver compile 0.9-1.7 CPU-s
# The exact solve's jit: XLA:CPU's classic emitters at LLVM -O1 compile it in 0.90-0.94 CPU-s instead of 1.57-1.69,
# its run as fast (64 random rows 3.0-3.4 against 3.6-4.1 CPU-s), same bits.
SOLVE_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1}


def solve_batch(weights, gamma, n_lanes: int):
    """Exact solutions of L learners in one float64 call → (q (L,3,320,5), optimal (L,3,320,5), reachable (320,)).

    ``weights`` (L, 9), ``gamma`` (L,) already validated; equals ``solve`` for each row bit for bit. Rows with
    the same bytes of (weights, γ) are solved once (a row's solve does not depend on its batch mates); the
    distinct rows are padded to a power of two, at least SOLVE_MIN_ROWS, below L, else to L (one compile per
    size: sweeps of 2 to 8 distinct rows per chunk share one program).
    """
    key = np.ascontiguousarray(np.concatenate([np.asarray(weights, np.float64).reshape(len(gamma), -1),
                                               np.asarray(gamma, np.float64).reshape(-1, 1)], 1))
    _, first, inv = np.unique(key.view(f"V{key.shape[1] * 8}").ravel(), return_index=True, return_inverse=True)
    m = max(SOLVE_MIN_ROWS, 1 << max(len(first) - 1, 0).bit_length())
    rows = np.concatenate([first, np.repeat(first[-1:], (m if m < len(key) else len(key)) - len(first))])
    with jax.enable_x64(True):
        _, q, opt, reach = _solve_batched(n_lanes)(jnp.asarray(key[rows, :-1]), jnp.asarray(key[rows, -1]))
        q, opt, reach = jax.device_get((q, opt, reach))
    return np.asarray(q)[inv], np.asarray(opt)[inv], np.asarray(reach)[0]


_SOLVERS = {}


def _solve_batched(n_lanes):
    if n_lanes not in _SOLVERS:
        def one(w, g):
            ql = QL.value_iteration(w, g, n_lanes, VI_MAX_ITERS, tol=VI_TOL)
            return (ql, *QL.project_exact(ql, n_lanes, rtol=1e-9))

        _SOLVERS[n_lanes] = jax.jit(jax.vmap(one), **xla_options.jit_kwargs(SOLVE_OPTIONS))
    return _SOLVERS[n_lanes]


def solve(style="overtaking", weights=None, n_lanes=5, gamma=0.5, check=True) -> SolveResult:
    """Exact optimal Q of the expected-state model by value iteration in float64 to ``VI_TOL`` (docs/model.md §1);
    ``check=False`` skips the behaviour predicates of the greedy policy (``failures`` None)."""
    w = style_weights(style, weights)
    n_lanes = check_n_lanes(n_lanes)
    gamma = check_hyper(gamma=gamma)["gamma"]
    with jax.enable_x64(True):
        ql, q, opt, reach = _solve_batched(n_lanes)(jnp.asarray(w[None], jnp.float64),
                                                    jnp.asarray([gamma], jnp.float64))
        ql, q, opt, reach = (np.asarray(x)[0] for x in jax.device_get((ql, q, opt, reach)))
    policy = np.argmax(q, axis=-1).astype(np.int32)
    return SolveResult(q, opt, ql, policy, failing_states(policy) if check else None, reach)


def failing_states(policy) -> dict:
    """Predicate name → list of failing (kappa, s) for a (3, 320) policy (-1 = unvisited, skipped)."""
    fails = xla_options.host_jit(T.behaviour_failures)(np.asarray(policy, np.int32))
    return {k: [tuple(map(int, ix)) for ix in np.argwhere(np.asarray(v))] for k, v in fails.items()}


def agreement_counts(q, visits, optimal, reachable=None) -> tuple:
    """(ok visited, visited, ok reachable, reachable) of ``kernels.qlearning.policy_agreement`` as ints."""
    reachable = np.ones(320, bool) if reachable is None else np.asarray(reachable)
    agree = xla_options.host_jit(QL.policy_agreement)
    counts = agree(np.asarray(q), np.asarray(visits), np.asarray(optimal), reachable)
    return tuple(int(x) for x in counts)


def evaluate(q, visits, style="overtaking", weights=None, n_lanes=5, gamma=0.5, exact=None) -> dict:
    """Behaviour failure counts and agreement of the greedy policy with the exact solution."""
    exact = exact or solve(style, weights, n_lanes, gamma)
    visited = np.asarray(visits).sum(-1) > 0
    greedy = np.argmax(np.asarray(q), -1)
    policy = np.where(visited, greedy, -1).astype(np.int32)
    fails = failing_states(policy)
    ok = np.take_along_axis(exact.optimal, greedy[..., None], -1)[..., 0]
    okv, n_vis, _, _ = agreement_counts(q, visits, exact.optimal, exact.reachable)
    own = PREDICATE_PREFIX.get(style)
    return {
        "style_failures": sum(len(v) for k, v in fails.items() if own and k.startswith(own)),
        "policy": policy,
        "behaviour_failures": {k: len(v) for k, v in fails.items()},
        "failing_states": fails,
        "visited_states": n_vis,
        "agreement_with_exact": okv / n_vis if n_vis else 0.0,
        "disagreeing_states": [tuple(map(int, ix)) for ix in np.argwhere(visited & ~ok)],
    }


# ------------------------------------------------------------------------------------------ training

@dataclasses.dataclass
class TrainResult:
    q: np.ndarray  # (3, 320, 5)
    visits: np.ndarray  # (3, 320, 5)
    transitions: int
    episodes: int
    wall_seconds: float
    config: dict
    metrics: dict  # evaluate(...) output plus counters


_COMPILED = {}


def _stepper(n_steps, n_lanes, bootstrap, mesh=None):
    """Compiled ``n_steps`` synchronous steps of one learner (over ``mesh``: rollouts split over its devices)."""
    key = (n_steps, n_lanes, bootstrap, mesh)
    if key not in _COMPILED:
        _COMPILED[key] = jax.jit(lambda st, p: QL.train_steps(st, p, n_steps, n_lanes, bootstrap)) if mesh is None \
            else QL.sharded_train_steps(mesh, n_steps, n_lanes, bootstrap)
    return _COMPILED[key]


def check_bootstrap(bootstrap):
    if bootstrap not in ("expected", "sampled"):
        raise ParameterError("bootstrap", "'expected' or 'sampled'", bootstrap)
    return bootstrap


def train(style="overtaking", steps=1500, envs=1024, seed=0, bootstrap="expected", weights=None, n_lanes=5,
          out=None, resume=False, chunk=250, progress=True, max_chunks=None, evaluate_policy=True,
          **hyper) -> TrainResult:
    """Batched Q-learning: ``envs`` rollouts × ``steps`` synchronous steps, in lax.scan chunks of ``chunk``.

    With ``out`` a checkpoint (full learner state) is written atomically after every chunk and ``resume``
    continues from it (a folder without one, a run killed before its first chunk, starts afresh); the result
    equals an uninterrupted run. ``max_chunks`` stops early (testing hook).
    Under jax.distributed the rollouts are split over every process's devices, bit-identical to one process
    (``mdp_checkpoint``); process 0 writes the files.
    ``hyper``: epsilon, alpha, gamma, episode_len, init_density, kappa_period, tv_probs (``HYPER_RANGES``).
    """
    t0 = time.perf_counter()
    w = style_weights(style, weights)
    n_lanes = check_n_lanes(n_lanes)
    steps, envs = check_run_size(steps, envs)
    seed = check_int("seed", seed, 0, MAX_SEED)
    chunk = check_int("chunk", chunk, 1, MAX_STEPS)
    check_bootstrap(bootstrap)
    params = make_params(w, **hyper)
    config = {"style": style, "weights": w.tolist(), "steps": steps, "envs": envs, "seed": seed,
              "bootstrap": bootstrap, "n_lanes": n_lanes, "hyper": {k: np.asarray(v).tolist()
                                                                    for k, v in hyper.items()}}
    state = None
    out = files.check_output_path("--out", out, kind="dir") if out is not None else None
    if resume and out is None:
        raise UsageError("--resume: needs --out, the folder of the run to continue")
    if resume and not (out / CHECKPOINT).exists():  # killed before its first checkpoint: nothing to continue
        if progress:
            print(f"--resume: no {CHECKPOINT} in {str(out)!r} yet: starting the run afresh", file=sys.stderr)
        resume = False
    if resume:
        old = ckpt.read_run_config(out / "config.json")
        missing, extra = sorted(set(config) - set(old)), sorted(set(old) - set(config))
        if missing or extra:
            raise UsageError(f"--resume: {str(out / 'config.json')!r} is damaged: "
                             + (f"missing key(s) {missing}" if missing else f"unknown key(s) {extra}"))
        ckpt.check_resume_config(old, config, out)
        state = ckpt.arrays_to_state(ckpt.read_checkpoint(out / CHECKPOINT, envs))
    mesh = ckpt.global_mesh(envs) if jax.process_count() > 1 else None
    writer = jax.process_index() == 0
    if state is None:
        state = xla_options.host_jit(QL.init_learner, (1, 3))(jax.random.key(seed), envs, params, n_lanes)
    if mesh is not None:
        state = ckpt.to_global(state, ckpt.state_specs(), mesh)
        step_params = ckpt.to_global(params, jax.tree.map(lambda _: P(), params), mesh)
    else:
        step_params = params
    if out is not None and writer:  # only now, with the run known to be possible
        files.write_json(out / "config.json", config)
    done_steps = int(state.step)
    bar = None
    if progress and writer:
        bar = tqdm(total=steps * envs, initial=min(done_steps, steps) * envs, unit="tr",
                   unit_scale=True, desc=f"train {style}", leave=False)
    n_chunks = 0
    while done_steps < steps and (max_chunks is None or n_chunks < max_chunks):
        k = min(chunk, steps - done_steps)
        state = _stepper(k, n_lanes, bootstrap, mesh)(state, step_params)
        jax.block_until_ready(state)
        done_steps += k
        n_chunks += 1
        if bar is not None:
            bar.update(k * envs)
        if out is not None:
            arrays = ckpt.state_to_arrays(state)  # a collective with several processes: every process calls it
            if writer:
                files.write_npz(out / CHECKPOINT, **arrays)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    if mesh is not None:
        state = jax.tree.map(jnp.asarray, ckpt.gather_state(state))
    q, visits = np.asarray(state.q), np.asarray(state.visits)
    metrics = {"transitions": int(state.step) * envs, "episodes": int(state.episodes),
               "wall_seconds": wall, "steps_done": int(state.step), "processes": jax.process_count(),
               "devices": 1 if mesh is None else int(mesh.devices.size)}
    if evaluate_policy:
        ev = evaluate(q, visits, style, weights=w, n_lanes=n_lanes, gamma=float(params.gamma))
        metrics.update(ev)
        metrics["policy"] = ev["policy"].tolist()
    if out is not None and writer:
        files.write_npz(out / "q.npz", q=q, visits=visits)
        files.write_json(out / "metrics.json", files.to_jsonable(metrics))
    return TrainResult(q, visits, metrics["transitions"], metrics["episodes"], wall, config, metrics)


def load_policy(path) -> np.ndarray:
    """Q table (3, 320, 5) from a train --out directory (its q.npz), a .npz (key "q") or a .npy file.

    Refuses empty paths, non-numeric arrays (strings, objects), wrong shapes and non-finite entries.
    """
    if path is None or str(path).strip() == "":
        raise UsageError("policy: an empty path is not a policy file")
    p = Path(path)
    p = p / "q.npz" if p.is_dir() else p
    if not p.exists():
        raise UsageError(f"policy {str(p)!r} not found")
    try:
        if p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as d:
                q = np.asarray(d["q"] if "q" in d.files else d[d.files[0]])
        else:
            q = np.asarray(np.load(p, allow_pickle=False))
    except Exception as e:  # noqa: BLE001 - any unreadable file is a usage error, not a traceback
        raise UsageError(f"cannot read policy {str(p)!r}: {e}") from None
    if q.dtype.kind not in "fiu":
        raise UsageError(f"policy {str(p)!r}: the Q table must be numeric, got dtype {q.dtype}")
    if q.shape != (3, 320, 5):
        raise ParameterError("q", "shape (3, 320, 5)", q.shape)
    if not np.all(np.isfinite(q)):
        raise UsageError(f"policy {str(p)!r}: the Q table holds {int(np.sum(~np.isfinite(q)))} non-finite entries")
    return q
