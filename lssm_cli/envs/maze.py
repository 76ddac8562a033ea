"""Three balls in a walled maze (thesis 2.4.1, Tables A.1, A.2: x in R^6, u in R^6, state in
R^12), simulated by ``envs.balls`` (deterministic numpy; the thesis used Box2D).

Balls of radius 0.08 in the box [-1, 1]^2 with four inner walls 0.06 thick (``WALLS``):
horizontal ones at y = 0.4 (from the left side to x = 0.3) and y = -0.4 (from x = -0.3 to
the right side), which make an S-shaped corridor, and vertical ones at x = 0.5 (from the top
down to y = 0.65) and x = -0.5 (from the bottom up to y = -0.65), two pockets. (The thesis
shows its maze only in figure 2.4a; the text says only that it has vertical and horizontal
walls.) Each ball accelerates under its own force u_i in [-1, 1]^2, ``force`` (10) m/s^2
per unit, against viscous friction ``damping`` (0.5 /s): a_i = force u_i - damping v_i,
speed at most ``max_speed`` (3 m/s), ``substeps`` (4) steps per control step of ``dt``
(0.05 s); collisions with the walls and between the balls with restitution ``restitution``
(1: elastic). Under uniform random forces a ball touches a wall in about 9% of its steps
and another ball in about 2.5%.

Start (A.1.2): positions uniform over the free space (no ball touching a wall or another),
velocities uniform in [-1, 1]^2 m/s; then ``warmup_steps`` uniform random actions before
the first observation (default none). Observations: the six positions. ``infos`` of every
step hold what they hide: ``velocity_x{i}``, ``velocity_y{i}`` (m/s) of ball i = 0, 1, 2,
``wall{i}`` (ball i touched a wall in the step that led here), ``collision{i}`` (it touched
another ball), and ``wall``, ``collision`` (any ball did). Reward 0 (a system to model, no
task). Truncated after ``episode_steps`` (thesis: 20).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lssm_cli.config import RobotConfig
from lssm_cli.envs.balls import BallsEnv, wall_normals
from lssm_cli.errors import ConfigError

WALLS = np.array([
    [-1.0, 0.37, 0.3, 0.43],    # horizontal, from the left side
    [-0.3, -0.43, 1.0, -0.37],  # horizontal, from the right side
    [0.47, 0.65, 0.53, 1.0],    # vertical, down from the top
    [-0.53, -1.0, -0.47, -0.65],  # vertical, up from the bottom
])
"""The inner walls, (x_min, y_min, x_max, y_max) each."""


class MazeEnv(BallsEnv):
    """Three balls in a walled maze (module doc)."""

    ROBOT = "maze-3ball"
    N_BALLS, RADIUS = 3, 0.08
    WALLS = WALLS

    def __init__(self, robot_config: RobotConfig | None = None, episode_steps: int = 20, dt: float = 0.05,
                 force: float = 10.0, damping: float = 0.5, restitution: float = 1.0, max_speed: float = 3.0,
                 substeps: int = 4, warmup_steps: int = 0):
        super().__init__(robot_config, episode_steps, dt, substeps=substeps, restitution=restitution, max_speed=max_speed)
        if force < 0 or damping < 0 or warmup_steps < 0:
            raise ConfigError("maze-3ball: force, damping and warmup_steps must be non-negative")
        self.force, self.damping, self.warmup_steps = force, damping, warmup_steps

    def acceleration(self, p, v, u):
        return self.force * u - self.damping * v

    def free(self, p: np.ndarray) -> bool:
        """Whether a ball at ``p`` (2,) touches no inner wall (it is inside the box)."""
        return all(wall_normals(p[None], w)[0][0] >= self.RADIUS for w in self.WALLS)

    def reset_state(self) -> None:
        hi, placed = 1.0 - self.RADIUS, []
        while len(placed) < self.N_BALLS:
            p = self.np_random.uniform(-hi, hi, 2)
            if self.free(p) and all(np.hypot(*(p - q)) >= 2 * self.RADIUS for q in placed):
                placed.append(p)
        self.p = np.concatenate(placed)
        self.v = self.np_random.uniform(-1.0, 1.0, 2 * self.N_BALLS)
        for _ in range(self.warmup_steps):
            self.advance(self.np_random.uniform(-1.0, 1.0, 2 * self.N_BALLS))

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {}
        for i in range(self.N_BALLS):
            info[f"velocity_x{i}"], info[f"velocity_y{i}"] = float(self.v[2 * i]), float(self.v[2 * i + 1])
        for i in range(self.N_BALLS):
            info[f"wall{i}"], info[f"collision{i}"] = bool(self.wall_hits[i]), bool(self.ball_hits[i])
        info["wall"], info["collision"] = bool(self.wall_hits.any()), bool(self.ball_hits.any())
        return info
