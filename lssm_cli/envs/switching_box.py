"""A 2-D point mass in a box with three dynamics regions and elastic walls: a small
switching system whose switches are known (thesis 2.4.1's maze, reduced to one ball).

The box is [-1, 1]^2. Under a force u in [-1, 1]^2 (``force`` per unit, in m/s^2) the
point moves with semi-implicit Euler steps of ``dt`` (0.05 s):

    a = force u - c(region) v - k(region) (p - p_0),    v <- v + dt a,    p <- p + dt v

with the region chosen by the x coordinate before the step: x < -1/3 high friction
(c = 4 /s, so a coasting velocity loses 20% per step: v <- (1 - dt c) v), -1/3 <= x < 1/3 low friction
(c = 0.2 /s), x >= 1/3 a spring field towards p_0 = (2/3, 0) (k = 20 /s^2, a period of
1.4 s, and c = 0.2 /s). A step that leaves the box is reflected back in, its velocity
component reversed (restitution 1). Start: position and velocity uniform in [-1, 1]^2.

Observations: the position only. ``infos`` of every step hold what they hide:
``velocity_x``, ``velocity_y`` (m/s), ``region`` (0 high friction, 1 low friction, 2
spring) of the next transition, and ``wall`` (whether the step that led here bounced).
Reward: minus the squared distance to the centre. Truncated after ``episode_steps``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import RobotConfig, builtin_robot_config
from lssm_cli.errors import ConfigError

HIGH_FRICTION, LOW_FRICTION, SPRING = 0, 1, 2
"""The region codes in ``infos['region']``."""

DAMPING = (4.0, 0.2, 0.2)
"""Viscous friction c per region (1/s)."""

STIFFNESS = (0.0, 0.0, 20.0)
"""Spring stiffness k per region (1/s^2), towards ``SPRING_CENTRE``."""

SPRING_CENTRE = np.array([2.0 / 3.0, 0.0])
BORDERS = (-1.0 / 3.0, 1.0 / 3.0)
"""The x coordinates where the regions meet."""


def region(x: float) -> int:
    """The region of a point with x coordinate ``x``."""
    return HIGH_FRICTION if x < BORDERS[0] else LOW_FRICTION if x < BORDERS[1] else SPRING


class SwitchingBoxEnv(gymnasium.Env):
    """Point mass in a box with friction and spring regions (module doc)."""

    metadata = {"render_modes": [], "render_fps": 20}

    def __init__(self, robot_config: RobotConfig | None = None, episode_steps: int = 100, dt: float = 0.05,
                 force: float = 4.0):
        self.robot_config = robot_config or builtin_robot_config("switching-box")
        names = [s.name for s in self.robot_config.streams]
        if names != ["position"] or self.robot_config.stream("position").dim != 2 or self.robot_config.action_dim != 2:
            raise ConfigError(f"robot config '{self.robot_config.name}': switching-box records one stream 'position' "
                              "(x, y; dim 2) and takes a 2-D force")
        if dt <= 0 or force < 0 or episode_steps < 1:
            raise ConfigError("switching-box: dt must be positive, force non-negative and episode_steps at least 1")
        self.episode_steps, self.dt, self.force = episode_steps, dt, force
        self.observation_space = spaces.Dict({"position": spaces.Box(-1.0, 1.0, (2,), np.float64)})
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.p, self.v, self.t, self.bounced = np.zeros(2), np.zeros(2), 0, False

    def _obs(self) -> dict[str, np.ndarray]:
        return {"position": self.p.copy()}

    def _info(self) -> dict[str, Any]:
        return {"velocity_x": float(self.v[0]), "velocity_y": float(self.v[1]), "region": region(self.p[0]),
                "wall": bool(self.bounced)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = self.np_random.uniform(-1.0, 1.0, 2)
        self.v = self.np_random.uniform(-1.0, 1.0, 2)
        self.t, self.bounced = 0, False
        return self._obs(), self._info()

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:2], -1.0, 1.0)
        r = region(self.p[0])
        acc = self.force * u - DAMPING[r] * self.v - STIFFNESS[r] * (self.p - SPRING_CENTRE)
        self.v = self.v + self.dt * acc
        p = self.p + self.dt * self.v
        out_high, out_low = p > 1.0, p < -1.0
        p = np.where(out_high, 2.0 - p, np.where(out_low, -2.0 - p, p))
        self.bounced = bool((out_high | out_low).any())
        self.v = np.where(out_high | out_low, -self.v, self.v)
        self.p = np.clip(p, -1.0, 1.0)
        self.t += 1
        return self._obs(), -float(self.p @ self.p), False, self.t >= self.episode_steps, self._info()
