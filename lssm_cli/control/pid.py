"""PID exploration policy for the drone (thesis 3.5.1, "Data Collection").

"A high-level PID controller based on the motion capture system flies to randomly chosen
targets": each target component x, y, z and yaw is resampled on its own after an
exponentially distributed interval (mean ``mean_interval``, about 1 s in the thesis), so
the control dimensions are actuated in a decorrelated way. Targets are uniform in
x, y in [-1.2, 1.2] m, z in [0.3, 1.1] m and yaw in [-pi, pi). The controller need not
reach them; it only has to give varied and stable flight.

Control law (once per 72 ms step, from the latest ``mocap_pose`` and ``mocap_velocity``):

* horizontal: desired velocity ``K_POS (target - p)`` limited to ``max_speed``, desired
  acceleration ``K_VEL (v_des - v)`` limited to ``g tan(max_tilt)``, turned into the
  heading frame and converted to pitch ``atan(a_x / g)`` and roll ``-atan(a_y / g)`` (the
  drone env's conventions, ``lssm_cli.envs.drone``);
* vertical: throttle ``K_Z e_z - K_VZ v_z + K_IZ int(e_z)``, the integral (run only when
  airborne and near the target) absorbs the hover throttle drifting with the battery;
* yaw (when the action has a yaw command): rate ``K_YAW`` times the wrapped yaw error.

The step's 8 tick commands are this command plus Ornstein-Uhlenbeck noise per tick
(stationary std ``noise``, correlation time ``NOISE_TIME``), normalised and clipped to
[-1, 1].

``pid-goal`` is the same controller flying to the observed goal marker (``goal_pose``)
without noise: a hand-tuned reference for the fly-to-marker protocol (thesis 3.5.2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from lssm_cli.config.rotations import wrap_angle, yaw_of_quaternion
from lssm_cli.control.scripted import policy_params
from lssm_cli.envs.drone import (
    G, GOAL_XY, GOAL_Z, PITCH_LIMIT, ROLL_LIMIT, STEP, TICK_MS, TICKS_PER_STEP,
    YAW_RATE_LIMIT, Z_LIMIT,
)
from lssm_cli.errors import UsageError

K_POS = 1.2
"""Desired velocity per position error (1/s)."""
K_VEL = 2.0
"""Desired acceleration per velocity error (1/s)."""
K_Z, K_VZ, K_IZ = 0.5, 0.35, 0.3
"""Throttle per height error (1/m), per climb rate (s/m) and per integrated error (1/(m s))."""
I_Z_LIMIT = 1.0
AIRBORNE = 0.06
I_Z_ZONE = 0.2
"""The height integrator runs when airborne (above ``AIRBORNE`` m) and within ``I_Z_ZONE`` m
of the target, so it learns the hover throttle without winding up on target jumps."""
K_YAW = 1.0
"""Yaw rate per yaw error (1/s)."""
CEILING_Z = Z_LIMIT + 0.3
"""Height target of a climb to the limit (``ceiling_prob``): above what the throttle limiter
allows (``Z_LIMIT``), so the flights show the craft held at its height limit."""
LAND_Z = -0.3
"""Height target of a landing (``land_prob``): below the floor, so the PID descends firmly and
keeps the craft pressed onto it with a low throttle until the next height target."""
NOISE_TIME = 0.2
"""Correlation time (s) of the command noise."""


class PIDParams(BaseModel):
    """Parameters of the exploration PID (thesis 3.5.1)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mean_interval: float = Field(1.0, gt=0, description="Mean time (s) before a target component is redrawn (thesis: about 1 s).")
    max_speed: float = Field(1.5, gt=0, description="Largest horizontal speed the controller asks for (m/s).")
    max_tilt: float = Field(0.25, gt=0, le=ROLL_LIMIT, description="Largest roll or pitch the controller asks for (rad).")
    noise: float = Field(0.05, ge=0, description="Stationary std of the Ornstein-Uhlenbeck noise on each tick's command (normalised).")
    land_prob: float = Field(0.2, ge=0, le=1, description="Share of height targets that land the craft (below the floor) until the next height target.")
    ceiling_prob: float = Field(0.1, ge=0, le=1, description="Share of height targets above the height limit, so the data show the craft held there (at most 1 - land_prob).")

    @model_validator(mode="after")
    def _shares(self) -> "PIDParams":
        if self.ceiling_prob > 1 - self.land_prob:
            raise ValueError(f"ceiling_prob {self.ceiling_prob} exceeds 1 - land_prob ({1 - self.land_prob:g})")
        return self


class PIDGoalParams(PIDParams):
    """Parameters of ``pid-goal``, the PID flying to the observed marker: no noise unless given."""

    noise: float = Field(0.0, ge=0, description="Stationary std of the Ornstein-Uhlenbeck noise on each tick's command (normalised); none by default.")


class PIDExplorer:
    """Position PID flying to independently resampled random targets (thesis 3.5.1)."""

    name = "pid"

    def __init__(self, action_dim: int = 24, params: PIDParams | None = None, goal: bool = False):
        if action_dim not in (3 * TICKS_PER_STEP, 4 * TICKS_PER_STEP):
            raise UsageError(f"pid policy: drone actions are 24 or 32 commands, got {action_dim}")
        p = params or (PIDGoalParams() if goal else PIDParams())
        self.commands = action_dim // TICKS_PER_STEP
        self.mean_interval, self.max_speed = float(p.mean_interval), float(p.max_speed)
        self.max_tilt, self.noise = float(p.max_tilt), float(p.noise)
        self.land_prob, self.ceiling_prob = float(p.land_prob), float(p.ceiling_prob)
        self.goal = bool(goal)
        if self.goal:
            self.name = "pid-goal"
        self._rng = np.random.default_rng(0)
        self._reset_state()

    def params(self) -> dict[str, Any]:
        return {"mean_interval": self.mean_interval, "max_speed": self.max_speed,
                "max_tilt": self.max_tilt, "noise": self.noise, "goal": self.goal, "land_prob": self.land_prob,
                "ceiling_prob": self.ceiling_prob}

    def _reset_state(self) -> None:
        self._t = 0.0
        self._iz = 0.0
        self._noise = np.zeros(self.commands)
        self.target = np.zeros(4)
        self._due = np.zeros(4)

    def reset(self, rng: np.random.Generator, observation: Mapping[str, np.ndarray]) -> None:
        """New episode: all targets drawn now; all randomness from ``rng``."""
        self._rng = rng
        self._reset_state()
        self._resample()

    def _resample(self) -> None:
        """Redraw every target component whose interval has run out."""
        low = np.array([-GOAL_XY, -GOAL_XY, GOAL_Z[0], -math.pi])
        high = np.array([GOAL_XY, GOAL_XY, GOAL_Z[1], math.pi])
        for i in np.flatnonzero(self._due <= self._t):
            self.target[i] = self._rng.uniform(low[i], high[i])
            if i == 2 and (self.land_prob or self.ceiling_prob):
                draw = self._rng.random()
                if draw < self.land_prob:
                    self.target[i] = LAND_Z  # land, sit on the floor until the next height target
                elif draw < self.land_prob + self.ceiling_prob:
                    self.target[i] = CEILING_Z  # climb into the throttle limit and stay held there
            while self._due[i] <= self._t:
                self._due[i] += self._rng.exponential(self.mean_interval)

    def act(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The next 8 tick commands (tick-major, normalised) towards the current target."""
        if self.goal:
            marker = np.atleast_2d(observation["goal_pose"])[-1]
            self.target = np.array([*marker[:3], float(yaw_of_quaternion(marker[3:]))])
        else:
            self._resample()
        pose = np.atleast_2d(observation["mocap_pose"])[-1]
        v = np.atleast_2d(observation["mocap_velocity"])[-1]
        p, yaw = pose[:3], float(yaw_of_quaternion(pose[3:]))

        v_des = _limit(K_POS * (self.target[:2] - p[:2]), self.max_speed)
        a = _limit(K_VEL * (v_des - v[:2]), G * math.tan(self.max_tilt))
        c, s = math.cos(yaw), math.sin(yaw)
        ax, ay = c * a[0] + s * a[1], -s * a[0] + c * a[1]
        ez = self.target[2] - p[2]
        if p[2] > AIRBORNE and abs(ez) < I_Z_ZONE:
            self._iz = float(np.clip(self._iz + ez * STEP, -I_Z_LIMIT, I_Z_LIMIT))
        cmd = [K_Z * ez - K_VZ * v[2] + K_IZ * self._iz, -math.atan(ay / G) / ROLL_LIMIT,
               math.atan(ax / G) / PITCH_LIMIT]
        if self.commands == 4:
            cmd.append(K_YAW * float(wrap_angle(self.target[3] - yaw)) / YAW_RATE_LIMIT)

        decay = math.exp(-TICK_MS / 1000.0 / NOISE_TIME)
        ticks = np.empty((TICKS_PER_STEP, self.commands))
        for k in range(TICKS_PER_STEP):
            eps = self._rng.standard_normal(self.commands)
            self._noise = decay * self._noise + self.noise * math.sqrt(1.0 - decay**2) * eps
            ticks[k] = np.asarray(cmd) + self._noise
        self._t += STEP
        return np.clip(ticks, -1.0, 1.0).reshape(-1)


def _limit(x: np.ndarray, bound: float) -> np.ndarray:
    """``x`` scaled down to norm ``bound`` if longer."""
    n = float(np.linalg.norm(x))
    return x * (bound / n) if n > bound else x


def make_pid_explorer(robot, params: Mapping[str, Any] | None = None, goal: bool = False) -> PIDExplorer:
    """``PIDExplorer`` for ``robot`` (a drone ``RobotConfig``) with ``params``
    (``PIDParams``; ``goal``: the ``pid-goal`` reference, ``PIDGoalParams``)."""
    name = "pid-goal" if goal else "pid"
    return PIDExplorer(robot.action_dim, policy_params(name, PIDGoalParams if goal else PIDParams, params), goal=goal)
