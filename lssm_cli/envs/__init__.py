"""Simulated environments, registered with gymnasium on import.

``lssm/PandaReach-v0`` is the Panda reaching task of thesis section 3.6 (``panda-sim``).
``lssm/DroneSim-v0`` is the quadrotor flying to a goal marker of thesis 3.4-3.5 (``drone-sim``).
``lssm/PendulumTV-v0`` is dm_control's pendulum with time-varying physics of thesis 2.4.6
(``pendulum-tv``, the ``dmc`` extra); ``lssm/ReacherTV-v0`` and ``lssm/CheetahTV-v0`` its reacher
(mass) and cheetah (mass, damping, stiffness) (``reacher-tv``, ``cheetah-tv``).
``lssm/SwitchingBox-v0`` is a 2-D point mass in a box with friction and spring regions, a
small switching system (``switching-box``); ``lssm/Maze3Ball-v0`` three balls bouncing in a
walled maze, thesis 2.4.1 (``maze-3ball``); both ``envs.balls``'s physics.
pybullet and dm_control are imported only when an env is built, so importing ``lssm_cli`` stays fast.
"""

from __future__ import annotations

import importlib

import gymnasium

from lssm_cli.config import RobotConfig, builtin_robot_config
from lssm_cli.errors import UsageError

PANDA_REACH_ID = "lssm/PandaReach-v0"

POINT_MASS_ID = "lssm/PointMass-v0"

DRONE_SIM_ID = "lssm/DroneSim-v0"

PENDULUM_TV_ID = "lssm/PendulumTV-v0"

SWITCHING_BOX_ID = "lssm/SwitchingBox-v0"

REACHER_TV_ID, CHEETAH_TV_ID = "lssm/ReacherTV-v0", "lssm/CheetahTV-v0"

MAZE_3BALL_ID = "lssm/Maze3Ball-v0"

ENV_ALIASES = {"panda-sim": PANDA_REACH_ID, "point-mass": POINT_MASS_ID, "drone-sim": DRONE_SIM_ID,
               "pendulum-tv": PENDULUM_TV_ID, "switching-box": SWITCHING_BOX_ID,
               "reacher-tv": REACHER_TV_ID, "cheetah-tv": CHEETAH_TV_ID}
"""Short names accepted by ``make_env`` (the builtin robot config of the same name)."""
ENV_ALIASES["maze-3ball"] = MAZE_3BALL_ID

_ENTRY_POINTS = {
    PANDA_REACH_ID: "lssm_cli.envs.panda:PandaReachEnv",
    POINT_MASS_ID: "lssm_cli.envs.point_mass:PointMassEnv",
    DRONE_SIM_ID: "lssm_cli.envs.drone:DroneSimEnv",
    PENDULUM_TV_ID: "lssm_cli.envs.pendulum_tv:TimeVaryingPendulumEnv",
    SWITCHING_BOX_ID: "lssm_cli.envs.switching_box:SwitchingBoxEnv",
    REACHER_TV_ID: "lssm_cli.envs.reacher_tv:TimeVaryingReacherEnv",
    CHEETAH_TV_ID: "lssm_cli.envs.cheetah_tv:TimeVaryingCheetahEnv",
    MAZE_3BALL_ID: "lssm_cli.envs.maze:MazeEnv",
}
_ROBOT_CONFIGS = {PANDA_REACH_ID: "panda-sim", POINT_MASS_ID: "point-mass", DRONE_SIM_ID: "drone-sim",
                  PENDULUM_TV_ID: "pendulum-tv", SWITCHING_BOX_ID: "switching-box",
                  REACHER_TV_ID: "reacher-tv", CHEETAH_TV_ID: "cheetah-tv"}
_ROBOT_CONFIGS[MAZE_3BALL_ID] = "maze-3ball"

for _id, _entry in _ENTRY_POINTS.items():
    if _id not in gymnasium.registry:
        # no max_episode_steps: the env truncates itself after ``episode_steps``
        gymnasium.register(id=_id, entry_point=_entry)


def resolve_env_id(name: str) -> str:
    """Registered gymnasium id of an alias or lssm id, else ``UsageError``."""
    env_id = ENV_ALIASES.get(name, name)
    if env_id not in _ENTRY_POINTS:
        known = ", ".join([*ENV_ALIASES, *_ENTRY_POINTS])
        raise UsageError(f"unknown env {name!r}; known: {known}")
    return env_id


def make_env(name: str, robot_config=None, **kwargs) -> gymnasium.Env:
    """``gymnasium.make`` of an alias (``panda-sim``) or lssm id, kwargs passed through.

    ``robot_config`` (a ``RobotConfig``) replaces the env's builtin config when given.
    """
    env_id = resolve_env_id(name)
    if robot_config is not None:
        kwargs["robot_config"] = robot_config
    return gymnasium.make(env_id, **kwargs)


def env_class(name: str) -> type:
    """The class of an env alias or lssm id (its module imported)."""
    module, cls = _ENTRY_POINTS[resolve_env_id(name)].split(":")
    return getattr(importlib.import_module(module), cls)


def default_robot_config(name: str) -> RobotConfig:
    """The builtin ``RobotConfig`` an env alias or id uses by default."""
    return builtin_robot_config(_ROBOT_CONFIGS[resolve_env_id(name)])


__all__ = ["ENV_ALIASES", "PANDA_REACH_ID", "make_env", "default_robot_config", "resolve_env_id"]
