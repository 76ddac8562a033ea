"""A 2-D point mass in a box with three dynamics regions and elastic walls: a small
switching system whose switches are known (thesis 2.4.1's maze, reduced to one ball).

The box is [-1, 1]^2. Under a force u in [-1, 1]^2 (``force`` per unit, in m/s^2) the
point moves with semi-implicit Euler steps of ``dt`` (0.05 s):

    a = force u - c(region) v - k(region) (p - p_0),    v <- v + dt a,    p <- p + dt v

with the region chosen by the x coordinate before the step: x < -1/3 high friction
(c = 4 /s, so a coasting velocity loses 20% per step: v <- (1 - dt c) v), -1/3 <= x < 1/3 low friction
(c = 0.2 /s), x >= 1/3 a spring field towards p_0 = (2/3, 0) (k = 20 /s^2, a period of
1.4 s, and c = 0.2 /s). A step that leaves the box is reflected back in, its velocity
component reversed (restitution 1; ``envs.balls``, the maze's physics with one ball of
radius 0). Start: position and velocity uniform in [-1, 1]^2.

Observations: the position only. ``infos`` of every step hold what they hide:
``velocity_x``, ``velocity_y`` (m/s), ``region`` (0 high friction, 1 low friction, 2
spring) of the next transition, and ``wall`` (whether the step that led here bounced).
Reward: minus the squared distance to the centre. Truncated after ``episode_steps``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lssm_cli.config import RobotConfig
from lssm_cli.envs.balls import BallsEnv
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


class SwitchingBoxEnv(BallsEnv):
    """Point mass in a box with friction and spring regions (module doc): one ball of radius
    0 in ``envs.balls``'s box, no inner walls, elastic."""

    ROBOT = "switching-box"

    def __init__(self, robot_config: RobotConfig | None = None, episode_steps: int = 100, dt: float = 0.05,
                 force: float = 4.0):
        super().__init__(robot_config, episode_steps, dt)
        if force < 0:
            raise ConfigError("switching-box: force must be non-negative")
        self.force = force

    @property
    def bounced(self) -> bool:
        """Whether the last step bounced off a wall."""
        return bool(self.wall_hits.any())

    def acceleration(self, p, v, u):
        r = region(p[0, 0])
        return self.force * u - DAMPING[r] * v - STIFFNESS[r] * (p - SPRING_CENTRE)

    def _info(self) -> dict[str, Any]:
        return {"velocity_x": float(self.v[0]), "velocity_y": float(self.v[1]), "region": region(self.p[0]),
                "wall": self.bounced}

    def _reward(self) -> float:
        return -float(self.p @ self.p)
