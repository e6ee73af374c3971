"""The derivative-free baseline of ``jaxdrive tune``: CMA-ES (evosax) on the same cost, batch and wall-clock budget
as the gradient run, so the two are compared at equal time."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .spec import TuneSpec


def run_cma(spec: TuneSpec, fn, batch, theta0, seconds, key=0, log=None):
    """CMA-ES (evosax) on the same cost and batch for ``seconds`` of wall time (compile excluded);
    returns {"wall": [...], "best": [...], "theta": best parameters, "generations": n}."""
    from evosax.algorithms import CMA_ES  # evosax: slow to import, needed only by this baseline

    flat0, unravel = ravel_pytree(theta0)
    es = CMA_ES(population_size=spec.cma_popsize, solution=flat0)
    params = es.default_params.replace(std_init=spec.cma_std)
    k = jax.random.PRNGKey(key)
    state = es.init(jax.random.fold_in(k, 0), flat0, params)
    fitness = lambda x: float(np.nan_to_num(np.asarray(fn.value(unravel(x), batch)[0]), nan=1e6, posinf=1e6))
    ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    warm = state  # compile ask/tell (they retrace once after the first tell) outside the budget
    for _ in range(2):
        pop, warm = ask(jax.random.fold_in(k, 1), warm, params)
        warm, _ = tell(jax.random.fold_in(k, 1), pop, jnp.zeros(pop.shape[0]), warm, params)
    jax.block_until_ready(warm)
    best, best_x, walls, bests = fitness(flat0), flat0, [0.0], []
    bests.append(best)
    t0, gen = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        gen += 1
        pop, state = ask(jax.random.fold_in(k, 2 * gen), state, params)
        f = jnp.asarray([fitness(x) for x in pop])
        state, _ = tell(jax.random.fold_in(k, 2 * gen + 1), pop, f, state, params)
        i = int(jnp.argmin(f))
        if float(f[i]) < best:
            best, best_x = float(f[i]), pop[i]
        walls.append(time.perf_counter() - t0)
        bests.append(best)
        if log:
            log(f"cma-es generation {gen}: best {best:.6g}")
    return {"wall": walls, "best": bests, "theta": unravel(best_x), "generations": gen}
