"""Functional environments with one contract (gymnax style; see :mod:`jaxdrive.env.base`).

- :class:`GridEnv` (grid.py): the traffic MDP of Section II, one step = one MDP transition.
- :class:`SimEnv` (highway.py): the continuous simulator, one step = one decision period of the HV.

Both share the observation layout and the episode rules documented in :mod:`jaxdrive.env.grid`; the
gymnasium adapters are in :mod:`jaxdrive.gym`.
"""

from jaxdrive.env.base import Box, Discrete, Environment
from jaxdrive.env.grid import OBS_SIZE, GridEnv
from jaxdrive.env.highway import SimEnv, SimEnvParams, SimEnvState

__all__ = ["Box", "Discrete", "Environment", "GridEnv", "OBS_SIZE", "SimEnv", "SimEnvParams", "SimEnvState"]
