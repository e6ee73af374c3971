"""The HV's policy table for the simulator: the exact optimal Q of the overtaking weights w1 (Table III,
jaxdrive.mdp.solve) and checks of a given Q table (shape (3, 320, 5): curvature mode x MDP state x action)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxdrive import cache, mdp, xla_options
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import qlearning, traffic

GAMMA = 0.5  # mdp.solve's default discount (Table III)
# The exact Q's jit: XLA:CPU's classic emitters at LLVM -O1 compile it in 0.7 CPU-s instead of 1.6 (float64 while
# loop of ~40 sweeps; its run takes ~15 ms either way) with the same bits.
SOLVE_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1}


@functools.lru_cache(maxsize=8)
def _solve_fn(n_lanes: int):
    """jit of mdp.solve's value iteration and projection for one learner: (weights, gamma) -> Q (3, 320, 5)."""
    def q(w, g):
        ql = qlearning.value_iteration(w, g, n_lanes, mdp.VI_MAX_ITERS, tol=mdp.VI_TOL)
        return qlearning.project_exact(ql, n_lanes, rtol=1e-9)[0]

    return jax.jit(q, **xla_options.jit_kwargs(SOLVE_OPTIONS))


def _solve_q(n_lanes: int) -> dict:
    with jax.enable_x64(True):
        w = jnp.asarray(mdp.style_weights("overtaking"), jnp.float64)
        return {"q": np.asarray(_solve_fn(n_lanes)(w, jnp.float64(GAMMA)), np.float32)}


@functools.lru_cache(maxsize=8)
def _overtaking_q_np(n_lanes: int):
    """mdp.solve("overtaking").q as float32 (same bits), cached in the process and on disk (cache.cached_arrays)."""
    inputs = (n_lanes, GAMMA, mdp.VI_TOL, mdp.VI_MAX_ITERS, tuple(mdp.style_weights("overtaking").tolist()))
    return cache.cached_arrays("overtaking_q", inputs, lambda: _solve_q(n_lanes))["q"]


def overtaking_q(n_lanes: int = 5):
    """Exact optimal Q (3, 320, 5) of the overtaking weights w1 (jaxdrive.mdp.solve), float32."""
    if isinstance(n_lanes, bool) or int(n_lanes) != n_lanes or not 2 <= int(n_lanes) <= 6:
        raise ParameterError("n_lanes", "an integer in [2, 6] (MDP window)", n_lanes)
    return jnp.asarray(_overtaking_q_np(int(n_lanes)))


def check_q(q):
    """Validate a Q table: shape (3, 320, 5), finite; returned as float32."""
    a = np.asarray(q)
    if a.shape != (3, traffic.N_STATES, traffic.N_ACTIONS):
        raise ParameterError("policy Q", f"an array of shape (3, {traffic.N_STATES}, 5)", a.shape)
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ParameterError("policy Q", "finite numbers", "non-finite entries")
    return jnp.asarray(a, jnp.float32)


def load_q(path):
    """Validated Q table from a policy folder or file (jaxdrive.mdp.load_policy); errors name the file."""
    try:
        return check_q(mdp.load_policy(path))
    except ParameterError as e:  # name the policy and its file, not check_q's argument
        raise ParameterError("policy", f"a file holding a Q table {e.requirement} ({str(path)!r})", e.value) from None
