"""``jaxdrive tune``'s entry point ``run``: the optax loop on spec.train with the stability margin kept (a step that
would break it is halved), checkpoints and exact resume, the held-out evaluation, the CMA-ES baseline, the
controller file and the figures."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from jaxdrive import files
from jaxdrive.controller import write_controller
from jaxdrive.errors import UsageError, check_int

from .cma import run_cma
from .figures import make_figures
from .problem import (
    check_start,
    compiled,
    ctrl_of,
    gain_table,
    graph_key,
    initial_theta,
    make_batch,
    nominal_params,
    stability_margins,
)
from .spec import TuneSpec, make_optimiser, resume_changes, spec_json

HISTORY_KEYS = ("step", "train", "loss", "wall", "heldout_step", "heldout", "backtracks")


def run(spec: TuneSpec | None = None, out=None, *, resume=False, steps=None, progress=True, figures=True,
        log=None) -> dict:
    """Tune the controller gains by gradient descent (optax) on spec.train; evaluate on spec.heldout.

    Writes into ``out``: config.json, checkpoint.npz (every spec.checkpoint_every steps), controller.json
    (the params file for ``--controller``), result.json, history.json and the figures. Returns result.json's
    dict (train/held-out costs before and after, stability margins, CMA-ES baseline, timings).
    """
    spec = spec or TuneSpec()
    if steps is not None:
        spec = dataclasses.replace(spec, steps=check_int("steps", steps, 0, 100_000))
    out = files.check_output_path("--out", out, kind="dir")
    say = log or (lambda m: print(m, file=sys.stderr))
    cfg_path, ck_path = out / "config.json", out / "checkpoint.npz"
    spec_d = spec_json(spec)
    if resume and cfg_path.is_file():  # a run killed before config.json was written resumes as a fresh one
        changed = resume_changes(files.read_json_object(cfg_path, "--resume"), spec)
        if changed:
            raise UsageError(f"--resume: the spec differs from the one stored in {str(cfg_path)!r}: "
                             + "; ".join(changed))
    elif not resume and ck_path.exists():
        raise UsageError(f"--out: {str(out)!r} already holds a tuning run; pass --resume to continue it")

    fn = compiled(spec)
    theta0 = initial_theta(spec)
    check_start(theta0, spec, fn)
    train, _ = make_batch(spec.train, spec)
    held, held_cases = make_batch(spec.heldout, spec)
    opt = make_optimiser(spec)
    opt_state = opt.init(theta0)
    theta, start, history, wall = theta0, 0, {k: [] for k in HISTORY_KEYS}, 0.0
    if resume and ck_path.exists():
        start, theta, opt_state, history, wall = _load_checkpoint(ck_path, theta0, opt_state)
        say(f"resuming at step {start} from {ck_path}")
    files.write_json(cfg_path, spec_d)

    need = spec.sigma if spec.parametrisation != "lqr" else 0.0
    update, scaled = _step_fns(graph_key(spec), spec.optimiser)
    t_first = None
    bar = tqdm(total=spec.steps, initial=start, disable=not progress, file=sys.stderr, desc="tune", unit="step")
    for step in range(start, spec.steps):
        if step % spec.eval_every == 0:  # held-out cost at theta_k (not timed)
            history["heldout_step"].append(step)
            history["heldout"].append(_mean_cost(fn.value(theta, held)[1]))
        t0 = time.perf_counter()
        loss, g = fn.value_and_grad(theta, train)
        loss = float(loss)
        if not (math.isfinite(loss) and _finite_tree(g)):
            raise UsageError(f"tune: non-finite loss or gradient at step {step} (loss {loss}); lower the learning "
                             "rate or the barrier weight")
        updates, new_opt, cand = update(theta, opt_state, g)
        alpha = fn.alpha(cand)  # the check's own program (check_start compiled it): update's compile stays small
        backtracks = 0
        while not (np.all(-np.asarray(alpha) > need) and _finite_tree(cand)):  # keep the margin: halve the step
            backtracks += 1
            if backtracks > 10:
                cand = theta
                say(f"step {step}: update rejected (it would put the spectral abscissa above -sigma)")
                break
            cand = scaled(theta, updates, 0.5**backtracks)
            alpha = fn.alpha(cand)
        jax.block_until_ready(cand)
        dt_step = time.perf_counter() - t0
        if t_first is None:
            t_first = dt_step
        else:
            wall += dt_step
        history["step"].append(step)
        history["loss"].append(loss)
        history["wall"].append(wall)
        history["backtracks"].append(backtracks)
        theta, opt_state = cand, new_opt
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4g}")
        if (step + 1) % spec.checkpoint_every == 0 or step + 1 == spec.steps:
            _save_checkpoint(ck_path, step + 1, theta, opt_state, history, wall)
    bar.close()
    if fn.traces["grad"] > 1:
        raise RuntimeError(f"value_and_grad was traced {fn.traces['grad']} times: recompilation between steps")
    return _finish(spec, out, fn, theta0, theta, train, held, held_cases, history, wall, t_first, figures, say)


def _mean_cost(info):
    return float(np.mean(np.asarray(info["costs"])))


def write_tuned_controller(path, theta, spec: TuneSpec, margins=None, nominal=None):
    """The controller file of tuned parameters: G, H on spec.grid (float32, as the rollout uses them), the speed
    gain, the LQR weights for "lqr" and the stability margins (speeds, margin) of the nominal vehicle."""
    vehicle, tyre, ctrl = nominal or nominal_params()
    with jax.enable_x64(False):
        g = gain_table(theta, spec, vehicle, tyre)
    lqr = {}
    if spec.parametrisation == "lqr":
        lqr = {"lqr_q": jax.nn.softplus(theta["q"]), "lqr_r": jax.nn.softplus(theta["r"])}
    return write_controller(path, g.v, g.G, g.H, ctrl_of(theta, ctrl).speed_gain,
                            parametrisation=spec.parametrisation, **lqr, stability_margin=margins)


def _baseline(spec, out, fn, train, held, theta0, wall, say):
    """The CMA-ES baseline's record (cma.json, reused when present), or None when not asked for."""
    if not (spec.cma and spec.steps > 0):
        return None
    cma_path = out / "cma.json"
    if cma_path.is_file():
        try:
            return json.loads(cma_path.read_text())
        except (ValueError, UnicodeDecodeError):
            pass
    budget = spec.baseline_seconds if spec.baseline_seconds is not None else max(wall, 1.0)
    say(f"CMA-ES baseline for {budget:.1f} s")
    r = run_cma(spec, fn, train, theta0, budget, key=spec.train.seed)
    cma = {"wall": r["wall"], "best": r["best"], "generations": r["generations"], "budget_s": budget,
           "lane_changes": r["generations"] * spec.cma_popsize * spec.train.n,
           "popsize": spec.cma_popsize, "heldout_cost": _mean_cost(fn.value(r["theta"], held)[1])}
    files.write_json(cma_path, cma)
    return cma


def _finish(spec, out, fn, theta0, theta, train, held, held_cases, history, wall, t_first, figures, say):
    res_before_tr = fn.value(theta0, train)[1]
    res_after_tr = fn.value(theta, train)[1]
    res_before_ho = fn.value(theta0, held)[1]
    res_after_ho = fn.value(theta, held)[1]
    mean = _mean_cost
    speeds, margin = stability_margins(theta, spec, fn)
    _, margin0 = stability_margins(theta0, spec, fn)
    ctrl_path = write_tuned_controller(out / "controller.json", theta, spec, (speeds, margin))
    cma = _baseline(spec, out, fn, train, held, theta0, wall, say)
    # gradient wall time to reach the CMA-ES final cost (None: never within the run)
    t_reach = None
    if cma is not None:
        for w, lval in zip(history["wall"], history["loss"]):
            if lval <= cma["best"][-1]:
                t_reach = w
                break
    result = {
        "train_cost_before": mean(res_before_tr), "train_cost_after": mean(res_after_tr),
        "heldout_cost_before": mean(res_before_ho), "heldout_cost_after": mean(res_after_ho),
        "min_stability_margin": float(np.min(margin)), "min_stability_margin_before": float(np.min(margin0)),
        "stability_margin": {"speeds": speeds.tolist(), "margin": margin.tolist()},
        "controller_file": str(ctrl_path), "parametrisation": spec.parametrisation, "steps": spec.steps,
        "train_completed_after": float(np.mean(np.asarray(res_after_tr["completed"]))),
        "heldout_completed_before": float(np.mean(np.asarray(res_before_ho["completed"]))),
        "heldout_completed_after": float(np.mean(np.asarray(res_after_ho["completed"]))),
        "heldout_max_lateral_error_before": float(np.max(np.asarray(res_before_ho["max_lateral_error"]))),
        "heldout_max_lateral_error_after": float(np.max(np.asarray(res_after_ho["max_lateral_error"]))),
        "baseline_default_lqr_train_cost": mean(res_before_tr) if spec.init_G is None and
        spec.parametrisation != "gain" else None,
        "gradient_wall_s": wall, "first_step_s": t_first,
        "cma_final_cost": None if cma is None else cma["best"][-1],
        "cma_wall_s": None if cma is None else cma["wall"][-1],
        "cma_heldout_cost": None if cma is None else cma["heldout_cost"],
        "gradient_time_to_cma_final_s": t_reach,
        "gradient_time_fraction_of_cma": None if (t_reach is None or not cma or not cma["wall"][-1]) else
        t_reach / cma["wall"][-1],
        "grad_traces": fn.traces["grad"],
    }
    files.write_json(out / "history.json", history)
    if figures:
        result["figures"] = make_figures(out, spec, theta0, theta, history, cma, res_before_ho, res_after_ho,
                                         held_cases)
    files.write_json(out / "result.json", result)
    return result


# ------------------------------------------------------------------------------------------ checkpoints


def _save_checkpoint(path, step, theta, opt_state, history, wall):
    th = {f"theta_{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(theta))}
    op = {f"opt_{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(opt_state))}
    files.write_npz(path, step=np.int64(step), wall=np.float64(wall), history=np.asarray(json.dumps(history)),
                    **th, **op)


def _load_checkpoint(path, theta0, opt0):
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        tl, td = jax.tree.flatten(theta0)
        ol, od = jax.tree.flatten(opt0)
        theta = jax.tree.unflatten(td, [jnp.asarray(d[f"theta_{i}"], a.dtype).reshape(np.shape(a))
                                        for i, a in enumerate(tl)])
        opt = jax.tree.unflatten(od, [jnp.asarray(d[f"opt_{i}"], jnp.asarray(a).dtype).reshape(np.shape(a))
                                      for i, a in enumerate(ol)])
        hist = json.loads(str(d["history"]))
        return int(d["step"]), theta, opt, hist, float(d["wall"])
    except Exception as e:  # damaged file: name it
        raise UsageError(f"--resume: checkpoint {str(path)!r} is damaged or from another spec ({type(e).__name__}: "
                         f"{e})") from None


def _finite_tree(t):
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree.leaves(t))


@functools.lru_cache(maxsize=8)
def _step_fns(key: TuneSpec, optimiser):
    """Jitted (optimiser step, scaled step) shared by runs of the same graph/optimiser."""
    opt = make_optimiser(dataclasses.replace(key, optimiser=optimiser))

    @jax.jit
    def update(theta, opt_state, g):
        updates, new_opt = opt.update(g, opt_state, theta)
        return updates, new_opt, optax.apply_updates(theta, updates)

    scaled = jax.jit(lambda th, u, c: optax.apply_updates(th, jax.tree.map(lambda a: a * c, u)))
    return update, scaled
