"""Import point of the gymnasium adapters: ``import jaxdrive.gym`` registers ``jaxdrive/Grid-v0`` and
``jaxdrive/Highway-v0`` for ``gymnasium.make`` / ``gymnasium.make_vec``.

    import gymnasium, jaxdrive.gym
    env = gymnasium.make("jaxdrive/Grid-v0", config={"n_lanes": 4, "style": "tailgating"})
    envs = gymnasium.make_vec("jaxdrive/Highway-v0", num_envs=64, scenario="sparse")

Implementation: :mod:`jaxdrive.env.gym`.
"""

from jaxdrive.env.gym import (
                              JaxdriveEnv,
                              JaxdriveVectorEnv,
                              StagedStep,
                              check_action,
                              compiled,
                              grid_env,
                              highway_env,
                              make_grid,
                              make_grid_vec,
                              make_highway,
                              make_highway_vec,
                              register,
)

JaxdriveGymEnv = JaxdriveEnv  # earlier name

register()

__all__ = ["JaxdriveEnv", "JaxdriveGymEnv", "JaxdriveVectorEnv", "StagedStep", "check_action", "compiled", "grid_env",
           "highway_env", "make_grid", "make_grid_vec", "make_highway", "make_highway_vec", "register"]
