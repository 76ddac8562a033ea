"""Balls in a walled box: the physics ``switching-box`` (one point mass) and ``maze-3ball``
(three balls in a maze, thesis 2.4.1) share, deterministic numpy.

N balls of radius r (equal masses) move in the box [-1, 1]^2 past inner walls, axis-aligned
rectangles ``(x_min, y_min, x_max, y_max)``. A step of ``dt`` is ``substeps`` semi-implicit
Euler steps of h = dt / substeps, each followed by the collisions, in this order:

    v <- clip_speed(v + h a(p, v, u)),    p <- p + h v,    ball-ball, inner walls, box

- ball-ball (restitution e): two balls closer than 2r are moved apart along the line of
  centres n, half the overlap each, and if they approach along n they exchange the impulse
  (1 + e)/2 (v_rel . n): an elastic (e = 1) head-on collision swaps their velocities, and
  momentum is conserved for every e;
- a wall (inner or the box's side): a ball that overlaps it by depth d along the outward
  normal n (from the wall's closest point to the centre) is moved by (1 + e) d n (its mirror
  image for e = 1: the path beyond the contact is reflected and scaled by e), and a velocity
  into the wall loses its normal component times (1 + e): v <- v - (1 + e) (v . n) n.

No ball moves more than ``max_speed`` h per substep, and a ball pushed by another moves at
most as far again, so with 2 ``max_speed`` h < r (``BallsEnv`` checks it where there are
inner walls or several balls) a ball is caught by the wall it reaches before its centre can
cross it.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import RobotConfig, builtin_robot_config
from lssm_cli.errors import ConfigError


def clip_speed(v: np.ndarray, max_speed: float) -> np.ndarray:
    """Velocities (N, 2) scaled down to at most ``max_speed`` each."""
    if not np.isfinite(max_speed):
        return v
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(speed > max_speed, v * (max_speed / np.maximum(speed, 1e-12)), v)


def bounce_in_box(p: np.ndarray, v: np.ndarray, radius: float, restitution: float) -> np.ndarray:
    """Reflect balls (N, 2) that cross a side of [-1 + r, 1 - r]^2 back in (module doc), in
    place; which balls touched a side (N,)."""
    hi = 1.0 - radius
    over, under = p > hi, p < -hi
    p[:] = np.where(over, hi - restitution * (p - hi), np.where(under, -hi + restitution * (-hi - p), p))
    v[:] = np.where((over & (v > 0)) | (under & (v < 0)), -restitution * v, v)
    np.clip(p, -hi, hi, out=p)  # a path longer than the box (never at the envs' speeds)
    return (over | under).any(axis=1)


def wall_normals(p: np.ndarray, wall: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) of each centre from the rectangle ``wall`` and the outward unit normal
    (N, 2) at its closest point (a centre inside: along the nearest side)."""
    closest = np.clip(p, wall[:2], wall[2:])
    delta = p - closest
    dist = np.linalg.norm(delta, axis=1)
    normal = delta / np.maximum(dist, 1e-12)[:, None]
    inside = dist == 0.0
    if inside.any():
        gaps = np.stack([p[:, 0] - wall[0], wall[2] - p[:, 0], p[:, 1] - wall[1], wall[3] - p[:, 1]], 1)
        sides = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
        side = np.argmin(gaps, axis=1)
        normal[inside] = sides[side[inside]]
        dist[inside] = -gaps[inside, side[inside]]
    return dist, normal


def bounce_off_walls(p: np.ndarray, v: np.ndarray, radius: float, walls: np.ndarray, restitution: float) -> np.ndarray:
    """Reflect balls (N, 2) off the rectangles ``walls`` (W, 4) they overlap (module doc), one
    wall after another, in place; which balls touched a wall (N,)."""
    touched = np.zeros(len(p), bool)
    for wall in walls:
        dist, n = wall_normals(p, wall)
        hit = dist < radius
        if not hit.any():
            continue
        depth = np.where(hit, radius - dist, 0.0)
        p += (1.0 + restitution) * depth[:, None] * n
        vn = np.einsum("ij,ij->i", v, n)
        into = hit & (vn < 0)
        v -= np.where(into, (1.0 + restitution) * vn, 0.0)[:, None] * n
        touched |= hit
    return touched


def collide_balls(p: np.ndarray, v: np.ndarray, radius: float, restitution: float) -> np.ndarray:
    """Separate overlapping pairs of equal balls (N, 2) and exchange their impulse (module
    doc), pair after pair, in place; which balls touched another (N,)."""
    touched = np.zeros(len(p), bool)
    for i in range(len(p)):
        for j in range(i + 1, len(p)):
            delta = p[j] - p[i]
            dist = float(np.hypot(*delta))
            if dist >= 2 * radius:
                continue
            n = delta / dist if dist > 0 else np.array([1.0, 0.0])
            shift = 0.5 * (2 * radius - dist) * n
            p[i] -= shift
            p[j] += shift
            vn = float((v[j] - v[i]) @ n)
            if vn < 0:
                impulse = 0.5 * (1.0 + restitution) * vn * n
                v[i] += impulse
                v[j] -= impulse
            touched[i] = touched[j] = True
    return touched


class BallsEnv(gymnasium.Env):
    """Balls under force control in a walled box (module doc); observed by their positions.

    A subclass names its robot config (``ROBOT``: one stream ``position`` of 2N values, x
    and y of each ball, and 2N actions), its balls (``N_BALLS``, ``RADIUS``), its inner walls
    (``WALLS``), and the acceleration ``acceleration(p, v, u)``. ``p`` and ``v`` are the
    flat (2N,) position and velocity, x and y of each ball in turn; ``wall_hits`` and
    ``ball_hits`` (N,) say which balls touched a wall or another ball in the last step.
    """

    metadata = {"render_modes": [], "render_fps": 20}
    ROBOT = ""
    N_BALLS, RADIUS = 1, 0.0
    WALLS = np.zeros((0, 4))

    def __init__(self, robot_config: RobotConfig | None, episode_steps: int, dt: float, substeps: int = 1,
                 restitution: float = 1.0, max_speed: float = np.inf):
        self.robot_config = robot_config or builtin_robot_config(self.ROBOT)
        n2 = 2 * self.N_BALLS
        names = [s.name for s in self.robot_config.streams]
        if names != ["position"] or self.robot_config.stream("position").dim != n2 or self.robot_config.action_dim != n2:
            raise ConfigError(f"robot config '{self.robot_config.name}': {self.ROBOT} records one stream 'position' "
                              f"(x, y of each ball; dim {n2}) and takes {n2} forces")
        if dt <= 0 or episode_steps < 1 or substeps < 1 or not 0 <= restitution <= 1 or max_speed <= 0:
            raise ConfigError(f"{self.ROBOT}: dt and max_speed must be positive, episode_steps and substeps at least 1, "
                              "restitution in [0, 1]")
        if (len(self.WALLS) or self.N_BALLS > 1) and not 2 * max_speed * dt / substeps < self.RADIUS:
            raise ConfigError(f"{self.ROBOT}: max_speed * dt / substeps must stay below half the radius {self.RADIUS} "
                              "(else a ball may pass through a wall); take more substeps")
        self.episode_steps, self.dt, self.substeps = episode_steps, dt, substeps
        self.restitution, self.max_speed = restitution, max_speed
        self.observation_space = spaces.Dict({"position": spaces.Box(-1.0, 1.0, (n2,), np.float64)})
        self.action_space = spaces.Box(-1.0, 1.0, (n2,), np.float32)
        self.p, self.v, self.t = np.zeros(n2), np.zeros(n2), 0
        self.wall_hits, self.ball_hits = np.zeros(self.N_BALLS, bool), np.zeros(self.N_BALLS, bool)

    def acceleration(self, p: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Acceleration (N, 2) at positions and velocities (N, 2) under forces u in [-1, 1] (N, 2)."""
        raise NotImplementedError

    def _obs(self) -> dict[str, np.ndarray]:
        return {"position": self.p.copy()}

    def _info(self) -> dict[str, Any]:
        raise NotImplementedError

    def _reward(self) -> float:
        return 0.0

    def advance(self, action) -> None:
        """One step of ``dt`` under ``action`` (module doc); sets ``wall_hits``, ``ball_hits``."""
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:2 * self.N_BALLS], -1.0, 1.0).reshape(-1, 2)
        p, v = self.p.reshape(-1, 2).copy(), self.v.reshape(-1, 2).copy()
        h = self.dt / self.substeps
        walls, balls = np.zeros(len(p), bool), np.zeros(len(p), bool)
        for _ in range(self.substeps):
            v = clip_speed(v + h * self.acceleration(p, v, u), self.max_speed)
            p += h * v
            if len(p) > 1:
                balls |= collide_balls(p, v, self.RADIUS, self.restitution)
            walls |= bounce_off_walls(p, v, self.RADIUS, self.WALLS, self.restitution)
            walls |= bounce_in_box(p, v, self.RADIUS, self.restitution)
        self.p, self.v, self.wall_hits, self.ball_hits = p.reshape(-1), v.reshape(-1), walls, balls

    def reset_state(self) -> None:
        """Draw the start: positions and velocities uniform in [-1, 1]^2 (override for walls or balls)."""
        self.p = self.np_random.uniform(-1.0, 1.0, 2 * self.N_BALLS)
        self.v = self.np_random.uniform(-1.0, 1.0, 2 * self.N_BALLS)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.reset_state()
        self.t = 0
        self.wall_hits, self.ball_hits = np.zeros(self.N_BALLS, bool), np.zeros(self.N_BALLS, bool)
        return self._obs(), self._info()

    def step(self, action):
        self.advance(action)
        self.t += 1
        return self._obs(), self._reward(), False, self.t >= self.episode_steps, self._info()
