"""The goal-conditioned view of an env (gymnasium-robotics' GoalEnv convention), for SB3's
``check_env`` and ``HerReplayBuffer``.

SB3 takes an env with ``compute_reward`` for a goal env and wants dict observations with
``observation``, ``achieved_goal`` and ``desired_goal``, and ``compute_reward(achieved_goal,
desired_goal, info)``, vectorised over leading axes, equal to the step's reward. The lssm
envs keep their own observations (the robot config's streams) and ``compute_reward(obs,
action, prev_action)`` for lssm's relabelling; ``GoalObservation`` gives the GoalEnv view.

An env offers it with three members:
    ``goal_vectors(obs) -> (achieved_goal, desired_goal)``: float64 vectors in the layout of
        its goal streams (panda-sim: raw [x, y, z, qx, qy, qz, qw] of end effector and goal;
        drone-sim: the true poses of craft and goal, which its reward uses).
    ``GOAL_REWARD_INFO``: the ``info`` entries the reward needs besides the goals. A reward
        is not always a function of the goals alone: eq. 3.16 has action and smoothness
        terms (panda-sim puts the normalised u_t and u_{t-1} into every step's ``info``),
        eq. 3.15 velocity and action terms (drone-sim: true velocity, heading, action).
    ``goal_reward(achieved_goal, desired_goal, info)``: that reward, vectorised; ``info``
        holds the ``GOAL_REWARD_INFO`` arrays with the goals' leading axes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import Normaliser, RobotConfig
from lssm_cli.errors import UsageError


class FrameStack:
    """The last ``k`` feature vectors, concatenated oldest first."""

    def __init__(self, k: int):
        if k < 1:
            raise UsageError(f"frame_stack must be >= 1, got {k}")
        self.k = int(k)
        self._frames: deque[np.ndarray] = deque(maxlen=self.k)

    def reset(self, x: np.ndarray) -> np.ndarray:
        self._frames.clear()
        for _ in range(self.k):
            self._frames.append(np.array(x, copy=True))
        return self.get()

    def push(self, x: np.ndarray) -> np.ndarray:
        if len(self._frames) < self.k:
            return self.reset(x)
        self._frames.append(np.array(x, copy=True))
        return self.get()

    def get(self) -> np.ndarray:
        return np.concatenate(list(self._frames), axis=-1)


def goal_box(env: gymnasium.Env, robot: RobotConfig) -> spaces.Box:
    """The space of ``goal_vectors``: the env's observation bounds of its goal streams,
    concatenated in config order."""
    parts = [env.observation_space[s.name] for s in robot.streams if s.goal]
    if not parts:
        raise UsageError(f"robot config '{robot.name}' has no goal stream")
    low = np.concatenate([np.asarray(b.low, dtype=np.float64).reshape(-1) for b in parts])
    high = np.concatenate([np.asarray(b.high, dtype=np.float64).reshape(-1) for b in parts])
    return spaces.Box(low, high, dtype=np.float64)


def observed_goal_vectors(achieved_goal, robot: RobotConfig, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``goal_vectors`` from an observation alone (a policy at run time): the env's
    ``achieved_goal(obs)`` and the observed goal streams, concatenated in config order. For
    panda-sim the same vectors; for drone-sim the measured poses instead of the true ones."""
    names = [s.name for s in robot.streams if s.goal]
    achieved = achieved_goal(obs)
    return (np.concatenate([np.asarray(achieved[n], dtype=np.float64).reshape(-1) for n in names]),
            np.concatenate([np.asarray(obs[n], dtype=np.float64).reshape(-1) for n in names]))


def stack_infos(info: Mapping[str, Any] | Sequence[Mapping[str, Any]] | np.ndarray, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The ``keys`` of one info dict, or of a sequence (SB3 passes an object array) of them
    stacked along a leading axis."""
    if isinstance(info, Mapping):
        return {k: np.asarray(info[k]) for k in keys}
    infos = list(np.asarray(info, dtype=object).reshape(-1))
    missing = [k for k in keys if infos and k not in infos[0]]
    if missing:
        raise UsageError(f"compute_reward needs info[{missing[0]!r}] (store infos with the transitions: "
                         "HerReplayBuffer(copy_info_dict=True))")
    return {k: np.stack([np.asarray(i[k]) for i in infos]) for k in keys}


class GoalObservation(gymnasium.Wrapper):
    """An lssm env seen as a GoalEnv: dict observations with ``observation`` (normalised
    state streams of the robot config, goal streams left out, the last ``frame_stack``
    concatenated oldest first, float32), ``achieved_goal`` and ``desired_goal`` (the env's
    ``goal_vectors``), and ``compute_reward(achieved_goal, desired_goal, info)`` equal to the
    step's reward bitwise. Actions, rewards, terminations and infos are the env's."""

    def __init__(self, env: gymnasium.Env, frame_stack: int = 1, robot_config: RobotConfig | None = None):
        super().__init__(env)
        base = env.unwrapped
        if not all(hasattr(base, name) for name in ("goal_vectors", "goal_reward", "GOAL_REWARD_INFO")):
            raise UsageError(f"{type(base).__name__} offers no goal-env view (goal_vectors, goal_reward)")
        robot = robot_config if robot_config is not None else base.robot_config
        self.robot_config = robot
        self.normaliser = Normaliser(robot)
        self.stack = FrameStack(frame_stack)
        self.feature_dim = sum(robot.step_feature_dim(s) for s in robot.streams if not s.goal)
        goals = goal_box(env, robot)
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (self.feature_dim * self.stack.k,), np.float32),
            "achieved_goal": goals,
            "desired_goal": goals,
        })

    def _observe(self, obs, fresh: bool) -> dict[str, np.ndarray]:
        x = self.normaliser.flatten(obs, goal=False).astype(np.float32)
        achieved, desired = self.env.unwrapped.goal_vectors(obs)
        return {"observation": self.stack.reset(x) if fresh else self.stack.push(x),
                "achieved_goal": achieved, "desired_goal": desired}

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs, fresh=True), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(obs, fresh=False), reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The reward of a step with these goals: a float for one, an array for a batch
        (``info`` then a sequence of info dicts, one per row)."""
        base = self.env.unwrapped
        return base.goal_reward(achieved_goal, desired_goal, stack_infos(info, base.GOAL_REWARD_INFO))
