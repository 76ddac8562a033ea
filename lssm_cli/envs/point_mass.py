"""A 1D point mass reaching a goal: p_{t+1} = clip(p_t + d u_t, -1, 1), u in [-1, 1], with
the step length d = 0.2 (so crossing the range takes 10 steps).

Reward -(p_{t+1} - g)^2 - c u_t^2 on normalised quantities (the ranges are [-1, 1], so the
normalised and physical values coincide). Start and goal are uniform in [-0.8, 0.8]; 20
steps, truncated. ``optimal_action`` is the exact optimum: the dynamics are deterministic
and each step's reward depends only on where that step lands, so minimising every step's
cost on its own is optimal for the sum.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import RobotConfig, builtin_robot_config
from lssm_cli.errors import ConfigError


class PointMassEnv(gymnasium.Env):
    """Velocity-controlled 1D point mass with a goal."""

    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, robot_config: RobotConfig | None = None, episode_steps: int = 20, action_cost: float = 0.01, step_size: float = 0.2):
        self.robot_config = robot_config or builtin_robot_config("point-mass")
        names = [s.name for s in self.robot_config.streams]
        if names != ["position", "goal_position"] or self.robot_config.action_dim != 1:
            raise ConfigError("point-mass needs streams position and goal_position and one action")
        self.dt = step_size
        self.episode_steps, self.action_cost = episode_steps, action_cost
        box = spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.observation_space = spaces.Dict({"position": box, "goal_position": box})
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self):
        return {"position": np.array([self.p]), "goal_position": np.array([self.g])}

    def _info(self):
        return {"position_error": abs(self.p - self.g)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.g = self.np_random.uniform(-0.8, 0.8, size=2)
        self.t = 0
        return self._obs(), self._info()

    def step(self, action):
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        self.p = float(np.clip(self.p + self.dt * u, -1.0, 1.0))
        self.t += 1
        reward = float(self.feature_reward({"position": self.p}, {"goal_position": self.g}, u, 0.0, self.action_cost))
        return self._obs(), reward, False, self.t >= self.episode_steps, self._info()

    @staticmethod
    def feature_reward(x, g, u, u_prev, action_cost: float = 0.01):
        """The reward on normalised features (here the physical values): ``x`` the position
        after the step, ``g`` the goal; numpy or torch (MBAC's ``reward=decoded``; ``u_prev``
        unused). Features of shape (..., 1) give (...,); scalars a scalar."""
        cost = (x["position"] - g["goal_position"]) ** 2 + action_cost * u**2
        return cost.sum(-1) * -1 if getattr(cost, "ndim", 0) else -cost

    def optimal_action(self) -> float:
        """argmin_u (p + dt u - g)^2 + c u^2 within the limits."""
        u = self.dt * (self.g - self.p) / (self.dt**2 + self.action_cost)
        return float(np.clip(u, -1.0, 1.0))
