"""Host layer of the traffic MDP (SPEC §1): validated params, Table III styles, training with progress,
checkpoint/resume, the exact solution, behaviour predicates and policy I/O.

Python API::

    from jaxdrive import mdp
    res = mdp.train("overtaking", steps=1500, envs=1024, seed=0, out="out/train")   # -> TrainResult
    q = mdp.load_policy("out/train")            # (3, 320, 5) float32 Q table
    sol = mdp.solve("tailgating")               # exact optimal Q by value iteration (float64)
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from jaxdrive import io
from jaxdrive.errors import ParameterError, check_range

FEATURES = ("accelerate", "brake", "maintain", "left_turn", "right_turn", "hv_position", "overtake",
            "tailgate", "accident")
TV_PROBS = (0.2522, 0.2126, 0.1494, 0.1936, 0.1922)
STYLES = {
    "overtaking": (0.075, -0.625, 0.0, -0.05, -0.05, 0.0, 0.05, 0.0, -0.15),  # Table III w1
    "tailgating": (0.05, -0.5, 0.0, -0.025, -0.025, 0.0, 0.025, 0.225, -0.15),  # Table III w2
}
PREDICATE_PREFIX = {"overtaking": "O", "tailgating": "T"}
CHECKPOINT = "checkpoint.npz"


def style_weights(style: str, weights=None) -> np.ndarray:
    """Reward weights for ``style`` (Table III), or ``weights`` (9 numbers / {feature: value} / JSON path)."""
    if weights is None:
        if style not in STYLES:
            raise ParameterError("style", f"one of {sorted(STYLES)}", style)
        return np.asarray(STYLES[style], np.float64)
    if isinstance(weights, str | Path):
        from jaxdrive.errors import UsageError

        try:
            weights = json.loads(Path(weights).read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"cannot read weights file {weights}: {e}") from e
    if isinstance(weights, dict):
        unknown = set(weights) - set(FEATURES)
        if unknown:
            raise ParameterError("weights", f"keys among {list(FEATURES)}", sorted(unknown))
        base = dict(zip(FEATURES, STYLES.get(style, STYLES["overtaking"])))
        base.update(weights)
        weights = [base[f] for f in FEATURES]
    w = np.asarray(weights, dtype=float)
    if w.shape != (len(FEATURES),):
        raise ParameterError("weights", f"{len(FEATURES)} numbers in order {list(FEATURES)}", w.tolist())
    for f, v in zip(FEATURES, w):
        check_range(f"weights.{f}", v)
    return w


def make_params(weights, epsilon=0.08, alpha=0.75, gamma=0.5, episode_len=200, init_density=0.3,
                kappa_period=5, tv_probs=TV_PROBS):
    """Validated ``kernels.traffic.MDPParams`` (every field traced)."""
    import jax.numpy as jnp

    from jaxdrive.kernels.traffic import MDPParams

    check_range("epsilon", epsilon, 0, 1)
    check_range("alpha", alpha, 0, 1, lo_open=True)
    check_range("gamma", gamma, 0, 1, hi_open=True)
    check_range("init_density", init_density, 0, 1)
    if int(episode_len) != episode_len or episode_len < 1:
        raise ParameterError("episode_len", "a positive integer", episode_len)
    if int(kappa_period) != kappa_period or kappa_period < 1:
        raise ParameterError("kappa_period", "a positive integer", kappa_period)
    p = np.asarray(tv_probs, float)
    if p.shape != (5,) or np.any(~np.isfinite(p)) or np.any(p < 0) or p[0] <= 0:
        raise ParameterError("tv_probs", "5 non-negative numbers with maintain > 0", p.tolist())
    p = p / p.sum()
    w = style_weights("", weights) if not isinstance(weights, np.ndarray) else weights
    return MDPParams(jnp.asarray(p, jnp.float32), jnp.asarray(w, jnp.float32), jnp.float32(epsilon),
                     jnp.float32(alpha), jnp.float32(gamma), jnp.int32(episode_len), jnp.float32(init_density),
                     jnp.int32(kappa_period))


def check_n_lanes(n_lanes):
    if int(n_lanes) != n_lanes or not 2 <= n_lanes <= 6:
        raise ParameterError("n_lanes", "an integer in [2, 6] (the 5 × n window is a 32-bit mask)", n_lanes)
    return int(n_lanes)


# ------------------------------------------------------------------------------------------ exact

@dataclasses.dataclass
class SolveResult:
    q: np.ndarray  # (3, 320, 5) float64, representative lane per state index
    optimal: np.ndarray  # (3, 320, 5) bool, optimal actions (ties included)
    q_lane: np.ndarray  # (3, n_lanes, 256, 5) float64
    policy: np.ndarray  # (3, 320) greedy actions (first argmax)
    failures: dict  # predicate -> list of (kappa, s)


def solve(style="overtaking", weights=None, n_lanes=5, gamma=0.5, iters=200) -> SolveResult:
    """Exact optimal Q of the expected-state model by value iteration in float64 (SPEC §1)."""
    import jax
    import jax.numpy as jnp

    from jaxdrive.kernels import qlearning as QL

    w = style_weights(style, weights)
    n_lanes = check_n_lanes(n_lanes)
    check_range("gamma", gamma, 0, 1, hi_open=True)
    with jax.enable_x64(True):
        ql = QL.value_iteration(jnp.asarray(w, jnp.float64), jnp.float64(gamma), n_lanes, iters)
        q, opt, _ = QL.project_exact(ql, n_lanes, rtol=1e-9)
        q, opt, ql = jax.device_get((q, opt, ql))
    policy = np.argmax(q, axis=-1).astype(np.int32)
    return SolveResult(np.asarray(q), np.asarray(opt), np.asarray(ql), policy, failing_states(policy))


def failing_states(policy) -> dict:
    """Predicate name → list of failing (kappa, s) for a (3, 320) policy (-1 = unvisited, skipped)."""
    from jaxdrive.kernels import traffic as T

    fails = T.behaviour_failures(np.asarray(policy, np.int32))
    return {k: [tuple(map(int, ix)) for ix in np.argwhere(np.asarray(v))] for k, v in fails.items()}


def evaluate(q, visits, style="overtaking", weights=None, n_lanes=5, gamma=0.5, exact=None) -> dict:
    """Behaviour failure counts and agreement of the greedy policy with the exact solution."""
    exact = exact or solve(style, weights, n_lanes, gamma)
    visited = np.asarray(visits).sum(-1) > 0
    greedy = np.argmax(np.asarray(q), -1)
    policy = np.where(visited, greedy, -1).astype(np.int32)
    fails = failing_states(policy)
    ok = np.take_along_axis(exact.optimal, greedy[..., None], -1)[..., 0]
    n_vis = int(visited.sum())
    own = PREDICATE_PREFIX.get(style)
    return {
        "style_failures": sum(len(v) for k, v in fails.items() if own and k.startswith(own)),
        "policy": policy,
        "behaviour_failures": {k: len(v) for k, v in fails.items()},
        "failing_states": fails,
        "visited_states": n_vis,
        "agreement_with_exact": float(ok[visited].mean()) if n_vis else 0.0,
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


def _state_to_arrays(state) -> dict:
    import jax

    st = jax.device_get(state)
    return {"q": st.q, "visits": st.visits, "occ": st.env.occ, "lane": st.env.lane, "t": st.env.t,
            "phase": st.env.phase, "seeds": st.seeds, "step": st.step, "episodes": st.episodes}


def _arrays_to_state(d):
    import jax.numpy as jnp

    from jaxdrive.kernels.qlearning import EnvState, LearnerState

    env = EnvState(jnp.asarray(d["occ"]), jnp.asarray(d["lane"]), jnp.asarray(d["t"]), jnp.asarray(d["phase"]))
    return LearnerState(jnp.asarray(d["q"]), jnp.asarray(d["visits"]), env, jnp.asarray(d["seeds"]),
                        jnp.asarray(d["step"]), jnp.asarray(d["episodes"]))


_COMPILED = {}


def _stepper(n_steps, n_lanes, bootstrap):
    import jax

    from jaxdrive.kernels import qlearning as QL

    key = (n_steps, n_lanes, bootstrap)
    if key not in _COMPILED:
        _COMPILED[key] = jax.jit(lambda st, p: QL.train_steps(st, p, n_steps, n_lanes, bootstrap))
    return _COMPILED[key]


def train(style="overtaking", steps=1500, envs=1024, seed=0, bootstrap="expected", weights=None, n_lanes=5,
          out=None, resume=False, chunk=250, progress=True, max_chunks=None, evaluate_policy=True,
          **hyper) -> TrainResult:
    """Batched Q-learning: ``envs`` rollouts × ``steps`` synchronous steps, in lax.scan chunks of ``chunk``.

    With ``out`` a checkpoint (full learner state) is written atomically after every chunk and ``resume``
    continues from it; the result equals an uninterrupted run. ``max_chunks`` stops early (testing hook).
    ``hyper``: epsilon, alpha, gamma, episode_len, init_density, kappa_period, tv_probs.
    """
    import jax

    from jaxdrive.kernels import qlearning as QL

    t0 = time.perf_counter()
    w = style_weights(style, weights)
    n_lanes = check_n_lanes(n_lanes)
    for name, v in (("steps", steps), ("envs", envs), ("chunk", chunk)):
        if int(v) != v or v < 1:
            raise ParameterError(name, "a positive integer", v)
    if bootstrap not in ("expected", "sampled"):
        raise ParameterError("bootstrap", "'expected' or 'sampled'", bootstrap)
    params = make_params(w, **hyper)
    config = {"style": style, "weights": w.tolist(), "steps": int(steps), "envs": int(envs), "seed": int(seed),
              "bootstrap": bootstrap, "n_lanes": n_lanes, "hyper": {k: np.asarray(v).tolist()
                                                                    for k, v in hyper.items()}}
    state = None
    out = Path(out) if out is not None else None
    if resume:
        if out is None or not (out / CHECKPOINT).exists():
            from jaxdrive.errors import UsageError

            raise UsageError(f"--resume: no {CHECKPOINT} in {out}")
        old = json.loads((out / "config.json").read_text())
        same = {k: v for k, v in old.items() if k != "steps"} == {k: v for k, v in config.items() if k != "steps"}
        if not same:
            from jaxdrive.errors import UsageError

            raise UsageError("--resume: the run in --out has a different configuration (only --steps may differ)")
        with np.load(out / CHECKPOINT) as d:
            state = _arrays_to_state({k: d[k] for k in d.files})
    if state is None:
        state = QL.init_learner(jax.random.key(int(seed)), int(envs), params, n_lanes)
    if out is not None:
        io.write_json(out / "config.json", config)
    done_steps = int(state.step)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(steps) * int(envs), initial=min(done_steps, steps) * int(envs), unit="tr",
                   unit_scale=True, desc=f"train {style}", leave=False)
    n_chunks = 0
    while done_steps < steps and (max_chunks is None or n_chunks < max_chunks):
        k = min(chunk, steps - done_steps)
        state = _stepper(k, n_lanes, bootstrap)(state, params)
        jax.block_until_ready(state)
        done_steps += k
        n_chunks += 1
        if bar is not None:
            bar.update(k * int(envs))
        if out is not None:
            io.write_npz(out / CHECKPOINT, **_state_to_arrays(state))
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    q, visits = np.asarray(state.q), np.asarray(state.visits)
    metrics = {"transitions": int(state.step) * int(envs), "episodes": int(state.episodes),
               "wall_seconds": wall, "steps_done": int(state.step)}
    if evaluate_policy:
        ev = evaluate(q, visits, style, weights=w, n_lanes=n_lanes, gamma=float(params.gamma))
        metrics.update(ev)
        metrics["policy"] = ev["policy"].tolist()
    if out is not None:
        io.write_npz(out / "q.npz", q=q, visits=visits)
        io.write_json(out / "metrics.json", io.to_jsonable(metrics))
    return TrainResult(q, visits, metrics["transitions"], metrics["episodes"], wall, config, metrics)


def load_policy(path) -> np.ndarray:
    """Q table (3, 320, 5) from a train --out directory (its q.npz), a .npz (key "q") or a .npy file."""
    from jaxdrive.errors import UsageError

    p = Path(path)
    p = p / "q.npz" if p.is_dir() else p
    if not p.exists():
        raise UsageError(f"policy {str(p)!r} not found")
    try:
        if p.suffix == ".npz":
            with np.load(p) as d:
                q = np.asarray(d["q"] if "q" in d.files else d[d.files[0]])
        else:
            q = np.asarray(np.load(p, allow_pickle=False))
    except Exception as e:  # noqa: BLE001 - any unreadable file is a usage error, not a traceback
        raise UsageError(f"cannot read policy {str(p)!r}: {e}") from None
    if q.shape != (3, 320, 5):
        raise ParameterError("q", "shape (3, 320, 5)", q.shape)
    return q
