"""The HV's policy table for the simulator: the exact optimal Q of the overtaking weights w1 (Table III,
jaxdrive.mdp.solve) and checks of a given Q table (shape (3, 320, 5): curvature mode x MDP state x action)."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from jaxdrive import cache, mdp
from jaxdrive.errors import ParameterError
from jaxdrive.kernels import traffic


@functools.lru_cache(maxsize=8)
def _overtaking_q_np(n_lanes: int):
    """mdp.solve("overtaking").q as float32, cached in the process and on disk (cache.cached_arrays)."""
    solve = lambda: {"q": np.asarray(mdp.solve("overtaking", n_lanes=n_lanes, check=False).q, np.float32)}
    inputs = (n_lanes, mdp.VI_TOL, mdp.VI_MAX_ITERS, tuple(mdp.style_weights("overtaking").tolist()))
    return cache.cached_arrays("overtaking_q", inputs, solve)["q"]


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
