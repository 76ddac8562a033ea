"""Simulated quadrotor flying to a goal marker in its cage (thesis 3.4, 3.5, Table 3.2).

A rigid-body X quadrotor of 0.821 kg (frame 0.640 + battery 0.181) in a 3.0 x 3.0 x 2.4 m
cage, integrated in plain Python floats at 1 kHz (one 72 ms step costs about 1 ms).

Frames and conventions: cage frame x, y horizontal in [-1.5, 1.5], z up in [0, 2.4]; body
frame x forward, y left, z up; attitude as ZYX Euler angles (roll, pitch, yaw), quaternions
in (x, y, z, w) order. Positive pitch tilts the nose down and accelerates towards body +x,
positive roll accelerates towards body -y.

Readings of the thesis made here:

* Control timing (figure 3.4, 3.4.2): the action holds the next 8 high-level commands of
  9 ms, tick-major ``[tick0: c0..c(C-1), tick1: ...]`` with C = 3 (throttle, roll, pitch) or
  C = 4 (+ yaw rate) when yaw actuation is enabled. Each tick's command is clipped to
  [-1, 1], averaged with the 5 before it (54 ms) and scaled: roll and pitch to desired
  angles of +-0.35 rad, yaw to a desired rate of +-1.5 rad/s; throttle -1 / 0 / 1 to
  motor outputs 0.05 / ``M_HOVER`` / 0.6 of full (piecewise linear), so 0 hovers at a full
  battery and the throttle is limited to a thrust-to-weight ratio of about 1.7 under load.
* Low-level controller (3.4.1, Betaflight angle mode) at 1 kHz: angle error times ``KA``
  gives desired body rates, a rate PI loop gives torques, a mixer gives the four motor
  outputs (clipped to [0, 1]); motors follow with a first-order lag of 30 ms. Zero attitude
  commands level the craft. Yaw is rate-controlled only (with yaw disabled the rate is 0).
* Height limit (3.4): "we artificially limited the drone's throttle such that it cannot fly
  higher than ... 1.2 m". The collective thrust is capped so that the vertical acceleration
  stays below ``25 (1.2 - z) - 8 v_z`` m/s^2: the available thrust fades to hover thrust as
  the craft nears 1.2 m at rest, and it is braked when climbing towards it. The cage ceiling
  at 2.4 m remains a wall.
* Battery (3.4.1: hover throttle varies with charge): a 4S pack whose open-circuit voltage
  falls linearly from 16.8 V by 2 V over 4032 As drawn (80% of 1400 mAh, about 5.6 min of
  hover), minus a load sag of 0.04 Ohm times the current; the current grows with motor
  thrust as ``f^1.5`` (about 12 A at hover, 25 A at full throttle). Thrust scales with
  ``(V / 16.8)^2``, so the throttle needed to hover rises over a flight.
* Walls and floor (3.4: the frame survives bumps): the centre is clamped 0.15 m from walls
  and 0.04 m above the floor, the velocity into a surface is reversed with restitution 0.3
  (0 below 0.3 m/s), with Coulomb friction (0.3) on the tangential velocity. On the floor
  with less thrust than weight the craft rests level. ``info["collision"]`` is set when a
  wall or the ceiling was touched or the floor was hit faster than 0.3 m/s during the step.
* Rangefinders (3.4, 24 VL53L1X): 8 azimuths 0, 45, ..., 315 deg counter-clockwise from the
  nose in three rings, elevation 0 (readings 0-7), +45 deg (8-15) and -45 deg (16-23),
  ray-box distances from the centre to the cage, noise sigma 1 cm + 1% of the distance,
  clipped to [0.05, 3.5] m. A scan is taken every 72 ms at the step boundary and arrives
  up to 50 ms later; each reading keeps its previous value with probability 2% (dropout).
* Sensor streams (Table 3.2; battery every 0.4 s as 3.5.1 says): see ``STREAMS``. IMU yaw is
  relative to the heading at reset (a gyro-integrated yaw); the compass gives the world yaw.
  Mocap velocity is the backward difference of exponentially filtered (0.3) mocap positions
  (3.5.1). All 9 ms streams are sampled at the ticks, without latency.
* Observations: for each stream, the stack of ``per_step(0.072, period)`` measurements of
  ``StreamBuffer.at`` at the step time (``lssm_cli.data.multirate``): (n, dim) when n > 1,
  else (dim,). ``info["measurements"]`` holds everything that arrived during the step.
* Reward eq. 3.15 in physical units at the end of each step (``reward_fn``); the yaw term is
  omitted with yaw disabled. Episodes are truncated after ``episode_seconds``, never
  terminated.
* Start (3.5.2, "from a standstill"): at rest on the floor at a random (x, y) 0.3 m from the
  walls, yaw a multiple of 90 deg with yaw disabled (axis-aligned), else uniform. Goal:
  x, y ~ U[-1.2, 1.2], z ~ U[0.3, 1.1], yaw uniform with yaw enabled, else 0.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import ActionDim, RobotConfig, builtin_robot_config
from lssm_cli.config.rotations import quat_from_rpy, quat_to_matrix, wrap_angle, yaw_of_quaternion
from lssm_cli.config.transforms import LIDAR24_DIRECTIONS
from lssm_cli.data.multirate import StreamBuffer, per_step
from lssm_cli.errors import ConfigError, UsageError

# ---------------------------------------------------------------- timing (figure 3.4)
TICK_MS = 9
TICKS_PER_STEP = 8
STEP = TICK_MS * TICKS_PER_STEP / 1000.0
"""Model step (s): 72 ms."""
SUBSTEPS = 9
"""1 ms physics and low-level control substeps per 9 ms tick."""
DT = 0.001
MOVING_AVERAGE = 6
"""Commands averaged (54 ms), thesis 3.4.2."""

# ---------------------------------------------------------------- cage
CAGE_LOW = np.array([-1.5, -1.5, 0.0])
CAGE_HIGH = np.array([1.5, 1.5, 2.4])
RADIUS = 0.15
"""Distance (m) of the centre from a wall when the frame touches it."""
Z_FLOOR = 0.04
"""Height (m) of the centre when resting on the floor."""
X_MAX = 1.5 - RADIUS
Z_MAX = 2.4 - Z_FLOOR
Z_LIMIT = 1.2
"""Height (m) the throttle limiter keeps the craft under (3.4)."""
K_CEIL_P, K_CEIL_D = 25.0, 8.0
RESTITUTION, BOUNCE_SPEED, FRICTION = 0.3, 0.3, 0.3

# ---------------------------------------------------------------- airframe
G = 9.81
MASS = 0.821
JX, JY, JZ = 0.0035, 0.0035, 0.006
"""Moments of inertia (kg m^2)."""
ARM = 0.0707
"""Motor offset (m) along body x and y (motors 0.1 m from the centre)."""
K_YAW = 0.016
"""Reaction torque per thrust (m)."""
TAU_MOTOR = 0.03
C_DRAG = 0.4
"""Quadratic drag coefficient (N s^2 / m^2): 2.7 m/s terminal speed at full tilt."""
C_ROT = 0.0005

# ---------------------------------------------------------------- battery
V_FULL = 16.8
V_SPAN = 2.0
Q_SPAN = 4032.0
"""Charge (As) over which the open-circuit voltage falls by ``V_SPAN``."""
V_MIN = 13.6
R_INT = 0.04
I_IDLE = 0.5
K_CURRENT = 1.0
"""Current (A) per motor thrust^1.5 (N^1.5)."""

# ---------------------------------------------------------------- throttle and controller
M_IDLE, M_HOVER, M_MAX = 0.05, 1.0 / 3.0, 0.6
"""Motor outputs at throttle -1, 0 and 1."""
_I_HOVER = I_IDLE + K_CURRENT * 4.0 * (MASS * G / 4.0) ** 1.5
F_MAX = MASS * G / (4.0 * M_HOVER * ((V_FULL - R_INT * _I_HOVER) / V_FULL) ** 2)
"""Thrust (N) of one motor at full output and 16.8 V, calibrated so that throttle 0
hovers at a full battery under the hover load."""
ROLL_LIMIT = PITCH_LIMIT = 0.35
YAW_RATE_LIMIT = 1.5
KA = 8.0
"""Angle loop gain (1/s)."""
KR, KI = 25.0, 10.0
KR_YAW, KI_YAW = 12.0, 5.0
I_LIMIT = 0.5
"""Bound on the rate integrators (rad)."""

# ---------------------------------------------------------------- sensors
STREAMS = {
    "lidar": (24, 0.072),
    "imu_orientation": (3, 0.009),
    "imu_acceleration": (3, 0.009),
    "battery": (1, 0.4),
    "compass": (1, 0.009),
    "mocap_pose": (7, 0.009),
    "mocap_velocity": (3, 0.009),
    "goal_pose": (7, 0.072),
}
"""Stream name -> (dimension, period in s), thesis Table 3.2."""
LIDAR_RANGE = (0.05, 3.5)
_POSE_BOUNDS = (
    np.array([-2.0, -2.0, -0.5, -1.0, -1.0, -1.0, -1.0]),
    np.array([2.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0]),
)
OBS_BOUNDS = {
    "lidar": LIDAR_RANGE,
    "imu_orientation": (-4.0, 4.0),
    "imu_acceleration": (-1000.0, 1000.0),
    "battery": (0.0, 20.0),
    "compass": (-4.0, 4.0),
    "mocap_pose": _POSE_BOUNDS,
    "mocap_velocity": (-50.0, 50.0),
    "goal_pose": _POSE_BOUNDS,
}
"""Observation space bounds per stream: physical limits with room for noise and bumps."""
LIDAR_STD, LIDAR_REL_STD = 0.01, 0.01
LIDAR_LATENCY = 0.05
LIDAR_DROPOUT = 0.02
IMU_ANGLE_STD = 0.005
IMU_ACC_STD = 0.1
COMPASS_STD = 0.01
MOCAP_POS_STD = 0.0005
MOCAP_ANGLE_STD = 0.003
MOCAP_FILTER = 0.3
BATTERY_STD = 0.01
BATTERY_PERIOD_MS = 400

START_MARGIN = 0.3
GOAL_XY = 1.2
GOAL_Z = (0.3, 1.1)
RESET_OPTIONS = ("start", "goal", "start_height", "start_tilt", "charge")
_KEEP = 0.15
"""Seconds of measurements kept in the buffers before the step time (enough for a stack)."""


LIDAR_DIRECTIONS = LIDAR24_DIRECTIONS
"""(24, 3) unit ray directions in the body frame, see the module doc."""


def lidar_distances(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """True distances (24,) from ``position`` inside the cage to its walls, floor and
    ceiling along ``LIDAR_DIRECTIONS`` turned by the body-to-cage ``rotation`` (3, 3)."""
    d = LIDAR_DIRECTIONS @ rotation.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (CAGE_HIGH - position) / d, np.where(d < 0, (CAGE_LOW - position) / d, np.inf))
    return t.min(axis=1)


def drone_actions(yaw: bool) -> list[ActionDim]:
    """The 8 x C normalised commands, tick-major: ``throttle_0, roll_0, pitch_0[, yaw_0], ...``."""
    names = ["throttle", "roll", "pitch"] + (["yaw"] if yaw else [])
    return [
        ActionDim(name=f"{n}_{k}", unit="", low=-1.0, high=1.0)
        for k in range(TICKS_PER_STEP)
        for n in names
    ]


def drone_robot_config(yaw: bool = False) -> RobotConfig:
    """The builtin ``drone-sim`` config, with 32 actions when ``yaw`` is enabled."""
    config = builtin_robot_config("drone-sim")
    if not yaw:
        return config
    data = config.model_dump(mode="json")
    data.update(name="drone-sim-yaw", actions=[a.model_dump() for a in drone_actions(True)])
    return RobotConfig.model_validate(data)


def _check_config(config: RobotConfig, yaw: bool | None) -> bool:
    """Whether yaw is enabled; ``ConfigError`` unless the config fits this env."""
    where = f"robot config '{config.name}'"
    if abs(config.control_period - STEP) > 1e-9:
        raise ConfigError(f"{where}: drone-sim needs control_period {STEP}, got {config.control_period}")
    for s in config.streams:
        if s.name not in STREAMS:
            raise ConfigError(
                f"{where}: drone-sim does not record stream '{s.name}' (streams: {', '.join(STREAMS)})"
            )
        dim, period = STREAMS[s.name]
        if s.dim != dim or abs(s.period - period) > 1e-9:
            raise ConfigError(
                f"{where}: stream '{s.name}' has dim {s.dim} and period {s.period}, "
                f"drone-sim records dim {dim} every {period} s"
            )
    yaw_of_dim = {3 * TICKS_PER_STEP: False, 4 * TICKS_PER_STEP: True}
    if config.action_dim not in yaw_of_dim:
        raise ConfigError(
            f"{where}: drone-sim needs 24 actions (yaw disabled) or 32 (yaw enabled), got {config.action_dim}"
        )
    if yaw is not None and yaw != yaw_of_dim[config.action_dim]:
        raise ConfigError(f"{where}: {config.action_dim} actions, but yaw={yaw} needs {32 if yaw else 24}")
    return yaw_of_dim[config.action_dim]


def moving_average(history: np.ndarray, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each tick's command averaged with the ones before it (thesis 3.4.2, 6 ticks = 54 ms).

    ``history`` (5, C) holds the last commands before ``commands`` (k, C); returns the (k, C)
    averages and the new history.
    """
    window = np.concatenate([history, commands])
    csum = np.cumsum(np.concatenate([np.zeros((1, window.shape[1])), window]), axis=0)
    return (csum[MOVING_AVERAGE:] - csum[:-MOVING_AVERAGE]) / MOVING_AVERAGE, window[1 - MOVING_AVERAGE:]


def _wall(vn: float, vt1: float, vt2: float) -> tuple[float, float, float]:
    """Velocities after contact with a surface, ``vn`` the normal velocity into it."""
    if vn <= 0.0:
        return vn, vt1, vt2
    out = -RESTITUTION * vn if vn > BOUNCE_SPEED else 0.0
    vt = math.hypot(vt1, vt2)
    scale = max(0.0, vt - FRICTION * (vn - out)) / vt if vt > 0.0 else 0.0
    return out, vt1 * scale, vt2 * scale


class DroneSimEnv(gymnasium.Env):
    """Quadrotor flying to a goal marker (thesis 3.4, 3.5); see the module doc.

    ``reset(options=...)`` accepts ``start`` ([x, y, yaw]), ``goal`` ([x, y, z, yaw]),
    ``start_height`` (m, airborne hover start instead of the floor), ``start_tilt``
    ([roll, pitch] rad, airborne starts only) and ``charge`` (battery charge in [0, 1],
    default ``initial_charge``). ``info`` holds ``position_error`` (m), ``yaw_error``
    (degrees, also with yaw disabled), ``collision``, ``on_floor``, ``time`` (s since
    reset, the observation's time) and ``measurements`` ({stream: (times, values)}); after a
    step also the true ``velocity``, ``yaw`` and the clipped ``action`` the reward saw.
    """

    metadata = {"render_modes": [], "render_fps": round(1.0 / STEP)}

    def __init__(
        self,
        robot_config: RobotConfig | None = None,
        yaw: bool | None = None,
        episode_seconds: float = 60.0,
        initial_charge: float = 1.0,
    ):
        config = robot_config if robot_config is not None else drone_robot_config(bool(yaw))
        self.yaw_enabled = _check_config(config, yaw)
        if episode_seconds <= 0:
            raise UsageError(f"episode_seconds must be > 0, got {episode_seconds}")
        if not 0.0 <= initial_charge <= 1.0:
            raise UsageError(f"initial_charge must be in [0, 1], got {initial_charge}")
        self.robot_config = config
        self.episode_steps = max(1, int(round(episode_seconds / STEP)))
        self.initial_charge = float(initial_charge)
        self.commands = 4 if self.yaw_enabled else 3
        self.action_space = spaces.Box(-1.0, 1.0, (TICKS_PER_STEP * self.commands,), np.float32)
        self.stack = {name: per_step(STEP, period) for name, (_, period) in STREAMS.items()}
        self.observation_space = spaces.Dict({
            name: spaces.Box(*self._bounds(name, dim), shape=self._shape(name), dtype=np.float64)
            for name, (dim, _) in STREAMS.items()
        })

    def _shape(self, name: str) -> tuple[int, ...]:
        dim, _ = STREAMS[name]
        n = self.stack[name]
        return (n, dim) if n > 1 else (dim,)

    def _bounds(self, name: str, dim: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = (np.broadcast_to(b, dim) for b in OBS_BOUNDS[name])
        shape = self._shape(name)
        return np.broadcast_to(lo, shape).copy(), np.broadcast_to(hi, shape).copy()

    # ---------------------------------------------------------------- gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start at rest (floor, or ``start_height``) with a new goal; see the class doc."""
        super().reset(seed=seed)
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(RESET_OPTIONS))
        if unknown:
            raise UsageError(f"unknown reset option {unknown[0]!r}; known: {', '.join(RESET_OPTIONS)}")
        rng = self.np_random
        if "start" in opts:
            x, y, yaw0 = self._option(opts["start"], 3, "start")
            if max(abs(x), abs(y)) > X_MAX:
                raise UsageError(f"start ({x}, {y}) is outside the cage (|x|, |y| <= {X_MAX})")
        else:
            x, y = rng.uniform(-1.5 + START_MARGIN, 1.5 - START_MARGIN, size=2)
            yaw0 = rng.uniform(-np.pi, np.pi) if self.yaw_enabled else rng.integers(4) * np.pi / 2.0
        yaw0 = float(wrap_angle(yaw0))
        if "goal" in opts:
            self.goal = np.asarray(self._option(opts["goal"], 4, "goal"))
            if np.any(self.goal[:3] < CAGE_LOW) or np.any(self.goal[:3] > CAGE_HIGH):
                raise UsageError(f"goal {self.goal[:3].tolist()} is outside the cage")
        else:
            gx, gy = rng.uniform(-GOAL_XY, GOAL_XY, size=2)
            gz = rng.uniform(*GOAL_Z)
            self.goal = np.array([gx, gy, gz, rng.uniform(-np.pi, np.pi) if self.yaw_enabled else 0.0])
        self.goal[3] = wrap_angle(self.goal[3])
        self.goal_pose = np.concatenate([self.goal[:3], quat_from_rpy(0.0, 0.0, self.goal[3])])
        z = float(opts.get("start_height", Z_FLOOR))
        if not Z_FLOOR <= z <= Z_LIMIT:
            raise UsageError(f"start_height must be in [{Z_FLOOR}, {Z_LIMIT}], got {z}")
        airborne = z > Z_FLOOR
        roll0, pitch0 = self._option(opts.get("start_tilt", (0.0, 0.0)), 2, "start_tilt")
        if not airborne and (roll0 or pitch0):
            raise UsageError("start_tilt needs an airborne start (start_height)")
        charge = float(opts.get("charge", self.initial_charge))
        if not 0.0 <= charge <= 1.0:
            raise UsageError(f"charge must be in [0, 1], got {charge}")

        qx, qy, qz, qw = quat_from_rpy(roll0, pitch0, yaw0)
        f = MASS * G / 4.0 if airborne else M_IDLE * F_MAX
        self._x = [float(v) for v in (x, y, z, 0, 0, 0, qx, qy, qz, qw, 0, 0, 0, f, f, f, f, 0, 0, 0)]
        self._charge_used = (1.0 - charge) * Q_SPAN
        self._update_battery(0.0)
        self._yaw0 = yaw0
        self._history = np.zeros((MOVING_AVERAGE - 1, self.commands))
        if not airborne:
            self._history[:, 0] = -1.0  # motors idle on the floor
        self._tick_count = 0
        self._steps = 0
        self._on_floor = not airborne
        self.buffers = {name: StreamBuffer(dim) for name, (dim, _) in STREAMS.items()}
        state = self._snapshot()
        state["force"] = quat_to_matrix(state["q"]).T @ np.array([0.0, 0.0, G])
        self._filtered = state["p"].copy()
        self._record_ticks({k: v[None] for k, v in state.items()}, [0.0], battery=True)
        self._lidar_last = self._noisy_lidar(self._lidar_true())
        self.buffers["lidar"].add(0.0, self._lidar_last)
        self._lidar_pending = None  # the next scan is taken at the end of the first step
        self.buffers["goal_pose"].add(0.0, self._noisy_goal())
        self._next_battery_ms = BATTERY_PERIOD_MS
        return self._observation(0.0), self._info(0.0, -1.0, collision=False)

    def step(self, action):
        """Fly the step's 8 commands of 9 ms (72 ms) and observe at the step's end."""
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        if u.shape != self.action_space.shape or not np.all(np.isfinite(u)):
            raise UsageError(
                f"action must be {self.action_space.shape[0]} finite numbers, got shape {u.shape}"
            )
        u = np.clip(u, -1.0, 1.0)
        smooth, self._history = moving_average(self._history, u.reshape(TICKS_PER_STEP, self.commands))
        gain = np.where(smooth[:, 0] < 0.0, M_HOVER - M_IDLE, M_MAX - M_HOVER)
        throttle = M_HOVER + smooth[:, 0] * gain
        roll, pitch = smooth[:, 1] * ROLL_LIMIT, smooth[:, 2] * PITCH_LIMIT
        rate = smooth[:, 3] * YAW_RATE_LIMIT if self.yaw_enabled else np.zeros(TICKS_PER_STEP)

        t_prev = self._time(self._tick_count)
        collision = False
        v_prev = np.array(self._x[3:6])
        snaps, times, battery_due = [], [], []
        for k in range(TICKS_PER_STEP):
            self._update_battery(TICK_MS / 1000.0)
            collision |= self._tick(float(throttle[k]), float(roll[k]), float(pitch[k]), float(rate[k]))
            self._tick_count += 1
            snaps.append(self._snapshot())
            times.append(self._time(self._tick_count))
            due = self._tick_count * TICK_MS >= self._next_battery_ms
            if due:
                self._next_battery_ms += BATTERY_PERIOD_MS
            battery_due.append(due)
        states = {key: np.stack([s[key] for s in snaps]) for key in snaps[0]}
        accel = np.diff(np.concatenate([v_prev[None], states["v"]]), axis=0) / (TICK_MS / 1000.0)
        rotations = quat_to_matrix(states["q"])
        states["force"] = np.einsum("kji,kj->ki", rotations, accel + np.array([0.0, 0.0, G]))
        t = times[-1]
        self._record_ticks(states, times, battery=battery_due)
        if self._lidar_pending is not None:
            self.buffers["lidar"].add(*self._lidar_pending)
        self._lidar_pending = self._lidar_measure(t)
        self.buffers["goal_pose"].add(t, self._noisy_goal())

        self._steps += 1
        p, v = np.array(self._x[0:3]), np.array(self._x[3:6])
        yaw = float(states["rpy"][-1, 2])
        reward = float(self.reward_fn(p, v, yaw, u, self.goal_pose))
        obs = self._observation(t)
        info = {**self._info(t, t_prev, collision), "velocity": v, "yaw": yaw, "action": u}
        for buf in self.buffers.values():
            _trim(buf, t - _KEEP)
        return obs, reward, False, self._steps >= self.episode_steps, info

    def reward_fn(self, p, v, yaw, u, goal_pose):
        """Reward of eq. 3.15 in physical units, vectorised over leading axes.

        ``-||p - p_goal||^2 - 0.1 d(yaw, yaw_goal)^2 - 0.1 ||v||^2 - 0.001 ||u||^2`` with
        ``p`` (..., 3) position (m), ``v`` (..., 3) velocity (m/s), ``yaw`` (...) heading
        (rad), ``u`` (..., 8 C) the normalised action of the step, ``goal_pose`` (..., 7)
        goal position and quaternion (x, y, z, w) whose yaw is the goal heading; ``d`` is
        the wrapped angle difference, and the yaw term is left out with yaw disabled.
        Relabelled goals (3.5.1) go in ``goal_pose``.
        """
        goal_pose = np.asarray(goal_pose, dtype=np.float64)
        r = -np.sum((np.asarray(p) - goal_pose[..., :3]) ** 2, axis=-1)
        r = r - 0.1 * np.sum(np.asarray(v) ** 2, axis=-1) - 0.001 * np.sum(np.asarray(u) ** 2, axis=-1)
        if self.yaw_enabled:
            r = r - 0.1 * wrap_angle(np.asarray(yaw) - yaw_of_quaternion(goal_pose[..., 3:])) ** 2
        return r

    def compute_reward(self, obs, action, prev_action=None):
        """Eq. 3.15 from recorded observations (goal relabelling, ``lssm_cli.data.relabel``):
        ``reward_fn`` with the latest motion-capture position, velocity and heading of each
        step's stacks in ``obs`` (raw, the observation after the action; leading batch axes)
        and the step's normalised ``action``. ``prev_action`` is not used (eq. 3.15 has no
        smoothness term). The env's own reward uses the true state; this one the measured."""
        pose = np.asarray(obs["mocap_pose"], dtype=np.float64)[..., -1, :]
        vel = np.asarray(obs["mocap_velocity"], dtype=np.float64)[..., -1, :]
        return self.reward_fn(pose[..., :3], vel, yaw_of_quaternion(pose[..., 3:]), action, obs["goal_pose"])

    GOAL_REWARD_INFO = ("velocity", "yaw", "action")
    """What ``goal_reward`` reads from a step's ``info``: the true velocity and heading and the
    clipped action of eq. 3.15 (the position comes from the achieved goal)."""

    def goal_vectors(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(achieved_goal, desired_goal) of ``GoalObservation``: the craft's true pose and the
        true goal pose, [x, y, z, qx, qy, qz, qw] (the layout of the ``goal_pose`` stream,
        which is this goal plus motion-capture noise); those the env's reward uses."""
        s = self._snapshot()
        return np.concatenate([s["p"], s["q"]]), self.goal_pose.copy()

    def goal_reward(self, achieved_goal, desired_goal, info):
        """Eq. 3.15 (``reward_fn``) of ``goal_vectors``-shaped poses (leading batch axes) and
        the true velocity, heading and action in ``info`` (``GOAL_REWARD_INFO``); the goal's
        heading is the yaw of its quaternion, as in the env's reward."""
        p = np.asarray(achieved_goal, dtype=np.float64)[..., :3]
        r = self.reward_fn(p, info["velocity"], info["yaw"], info["action"], desired_goal)
        return float(r) if np.ndim(r) == 0 else r

    @staticmethod
    def achieved_goal(obs) -> dict[str, np.ndarray]:
        """The goal marker pose that recorded observations ``obs`` (raw, the step's stacks,
        leading axes) already achieve: the craft's latest motion-capture pose (hindsight goal
        relabelling, ``lssm_cli.data.relabel``)."""
        return {"goal_pose": np.array(np.asarray(obs["mocap_pose"])[..., -1, :], dtype=np.float64)}

    @staticmethod
    def robot_feature_reward(robot: RobotConfig):
        """Eq. 3.15 (``reward_fn``) on the normalised features of ``robot``'s streams, for
        MBAC's ``reward=decoded``: r(x, g, u_n, u_prev) of the state streams ``x`` after the
        step and the goal streams ``g`` ({name: (..., per-step features)}), numpy or torch.

        The latest measurement of each step's stack counts, as in ``compute_reward``: the
        position and heading from ``mocap_pose`` (raw, or either pose transform; the
        drone-frame position R^T p turns back into the cage frame with the decoded
        rotation), the velocity from ``mocap_velocity`` or, without it (Mocap), from the
        stack's first and last positions; the goal's from ``goal_pose``. A config without
        ``mocap_pose`` (LiDARVel) makes it raise ``KeyError``."""
        specs = {s.name: s for s in robot.streams}
        yaw = robot.action_dim == 4 * TICKS_PER_STEP
        a_lo, a_span = np.array(robot.action_low), np.array(robot.action_high) - np.array(robot.action_low)

        def latest(x, name: str, k: int = 1) -> list:
            """Physical features of the k-th latest measurement of stream ``name``, one array each."""
            s = specs[name]
            end = x.shape[-1] - (k - 1) * s.feature_dim
            return [lo + (x[..., end - s.feature_dim + i] + 1.0) * 0.5 * (hi - lo) for i, (lo, hi) in enumerate(s.ranges)]

        def pose(x, name: str, k: int = 1):
            """(cage-frame position [x, y, z], heading (cos, sin) unnormalised) of a pose stream."""
            f, transform = latest(x, name, k), specs[name].transform
            if transform is None:  # position, quaternion (x, y, z, w)
                qx, qy, qz, qw = f[3:7]
                return f[:3], (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qw * qz + qx * qy))
            c1, c2 = _gram_schmidt(f[3:6], f[6:9])
            p = f[:3]
            if transform == "pose_xyzw_to_body_pos_rot6d":
                c3 = (c1[1] * c2[2] - c1[2] * c2[1], c1[2] * c2[0] - c1[0] * c2[2], c1[0] * c2[1] - c1[1] * c2[0])
                p = [p[0] * c1[i] + p[1] * c2[i] + p[2] * c3[i] for i in range(3)]
            return p, (c1[0], c1[1])

        def reward(x, g, u_n, u_prev):
            p, (cos, sin) = pose(x["mocap_pose"], "mocap_pose")
            gp, (gcos, gsin) = pose(g["goal_pose"], "goal_pose")
            if "mocap_velocity" in x:
                v = latest(x["mocap_velocity"], "mocap_velocity")
            else:
                n = robot.per_step(specs["mocap_pose"])
                dt = max(n - 1, 1) * specs["mocap_pose"].period
                v = [(a - b) / dt for a, b in zip(p, pose(x["mocap_pose"], "mocap_pose", n)[0])]
            like = u_n.new_tensor if hasattr(u_n, "new_tensor") else np.asarray  # torch or numpy
            u = like(a_lo.tolist()) + (u_n + 1.0) * 0.5 * like(a_span.tolist())
            r = -sum((a - b) ** 2 for a, b in zip(p, gp)) - 0.1 * sum(c**2 for c in v) - 0.001 * (u**2).sum(-1)
            if yaw:  # the wrapped heading difference atan2(sin(a - b), cos(a - b))
                dy, dx = sin * gcos - cos * gsin, cos * gcos + sin * gsin
                r = r - 0.1 * (dy.atan2(dx) if hasattr(dy, "atan2") else np.arctan2(dy, dx)) ** 2
            return r

        return reward

    # ---------------------------------------------------------------- simulation

    @staticmethod
    def _time(ticks: int) -> float:
        """Seconds of ``ticks`` ticks, exact multiples of 9 ms (so steps and ticks agree)."""
        return ticks * TICK_MS / 1000.0

    @staticmethod
    def _option(value, n: int, name: str) -> list[float]:
        vals = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1)]
        if len(vals) != n or not all(map(math.isfinite, vals)):
            raise UsageError(f"reset option {name!r} needs {n} finite numbers, got {value!r}")
        return vals

    def _update_battery(self, seconds: float) -> None:
        """Draw the motors' current for ``seconds``; set the voltage under load and the
        thrust scale ``(V / 16.8)^2``."""
        current = I_IDLE + K_CURRENT * sum(f**1.5 for f in self._x[13:17])
        self._charge_used += current * seconds
        self.voltage = max(V_FULL - V_SPAN * self._charge_used / Q_SPAN, V_MIN) - R_INT * current
        self._thrust_scale = (self.voltage / V_FULL) ** 2

    def _tick(self, m0: float, roll_d: float, pitch_d: float, rate_d: float) -> bool:
        """9 substeps of 1 ms: angle-mode controller, mixer, motors, rigid body, contacts.

        ``m0`` is the collective motor output, ``roll_d``, ``pitch_d`` desired angles and
        ``rate_d`` the desired yaw rate. Returns whether a wall or the ceiling was touched
        or the floor hit faster than ``BOUNCE_SPEED``.
        """
        px, py, pz, vx, vy, vz, qx, qy, qz, qw, wx, wy, wz, f1, f2, f3, f4, ix, iy, iz = self._x
        fmax = F_MAX * self._thrust_scale
        lag = DT / TAU_MOTOR
        kx, ky, kz = 1.0 / (4.0 * ARM * F_MAX), 1.0 / (4.0 * ARM * F_MAX), 1.0 / (4.0 * K_YAW * F_MAX)
        hit = False
        for _ in range(SUBSTEPS):
            roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
            pitch = math.asin(max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx))))
            zbx, zby = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx)  # body z axis
            zbz = 1.0 - 2.0 * (qx * qx + qy * qy)
            # height limit: cap the collective so that a_z <= K_CEIL_P (1.2 - z) - K_CEIL_D v_z
            cap = MASS * (G + K_CEIL_P * (Z_LIMIT - pz) - K_CEIL_D * vz) / (4.0 * fmax * max(zbz, 0.5))
            m = m0 if m0 <= cap else max(cap, M_IDLE)
            # angle mode: angle P -> body-rate PI -> torques -> mixer
            ex, ey, ez = KA * (roll_d - roll) - wx, KA * (pitch_d - pitch) - wy, rate_d - wz
            ix = max(-I_LIMIT, min(I_LIMIT, ix + ex * DT))
            iy = max(-I_LIMIT, min(I_LIMIT, iy + ey * DT))
            iz = max(-I_LIMIT, min(I_LIMIT, iz + ez * DT))
            dx = JX * (KR * ex + KI * ix) * kx
            dy = JY * (KR * ey + KI * iy) * ky
            dz = JZ * (KR_YAW * ez + KI_YAW * iz) * kz
            # motors: front-left, front-right, rear-right, rear-left; first-order lag
            f1 += (min(max(m + dx - dy + dz, 0.0), 1.0) * fmax - f1) * lag
            f2 += (min(max(m - dx - dy - dz, 0.0), 1.0) * fmax - f2) * lag
            f3 += (min(max(m - dx + dy + dz, 0.0), 1.0) * fmax - f3) * lag
            f4 += (min(max(m + dx + dy - dz, 0.0), 1.0) * fmax - f4) * lag
            thrust = f1 + f2 + f3 + f4
            tx, ty, tz = ARM * (f1 - f2 - f3 + f4), ARM * (f3 + f4 - f1 - f2), K_YAW * (f1 - f2 + f3 - f4)
            wx, wy, wz = (
                wx + DT * (tx - (JZ - JY) * wy * wz - C_ROT * wx) / JX,
                wy + DT * (ty - (JX - JZ) * wz * wx - C_ROT * wy) / JY,
                wz + DT * (tz - (JY - JX) * wx * wy - C_ROT * wz) / JZ,
            )
            h = 0.5 * DT
            qx, qy, qz, qw = (
                qx + h * (qw * wx + qy * wz - qz * wy),
                qy + h * (qw * wy + qz * wx - qx * wz),
                qz + h * (qw * wz + qx * wy - qy * wx),
                qw - h * (qx * wx + qy * wy + qz * wz),
            )
            n = 1.0 / math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            qx, qy, qz, qw = qx * n, qy * n, qz * n, qw * n
            drag = C_DRAG * math.sqrt(vx * vx + vy * vy + vz * vz) / MASS
            a = thrust / MASS
            vx += (a * zbx - drag * vx) * DT
            vy += (a * zby - drag * vy) * DT
            vz += (a * zbz - drag * vz - G) * DT
            px += vx * DT
            py += vy * DT
            pz += vz * DT
            # contacts: walls, ceiling, floor
            if px > X_MAX:
                px, hit = X_MAX, True
                vx, vy, vz = _wall(vx, vy, vz)
            elif px < -X_MAX:
                px, hit = -X_MAX, True
                vx, vy, vz = _wall(-vx, vy, vz)
                vx = -vx
            if py > X_MAX:
                py, hit = X_MAX, True
                vy, vx, vz = _wall(vy, vx, vz)
            elif py < -X_MAX:
                py, hit = -X_MAX, True
                vy, vx, vz = _wall(-vy, vx, vz)
                vy = -vy
            if pz > Z_MAX:
                pz, hit = Z_MAX, True
                vz, vx, vy = _wall(vz, vx, vy)
            resting = False
            if pz < Z_FLOOR:
                pz = Z_FLOOR
                hit |= vz < -BOUNCE_SPEED
                vz, vx, vy = _wall(-vz, vx, vy)
                vz = -vz
                if thrust * zbz < MASS * G:  # at rest on the landing gear: level, no rotation
                    resting = True
                    n = 1.0 / math.sqrt(qz * qz + qw * qw)
                    qx, qy, qz, qw = 0.0, 0.0, qz * n, qw * n
                    wx = wy = wz = ix = iy = iz = 0.0
        self._x = [px, py, pz, vx, vy, vz, qx, qy, qz, qw, wx, wy, wz, f1, f2, f3, f4, ix, iy, iz]
        self._on_floor = resting
        return hit

    def _snapshot(self) -> dict[str, np.ndarray]:
        """True position, velocity, quaternion (x, y, z, w), ZYX angles and voltage now."""
        x = self._x
        qx, qy, qz, qw = x[6:10]
        rpy = (
            math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)),
            math.asin(max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx)))),
            math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)),
        )
        return {
            "p": np.array(x[0:3]), "v": np.array(x[3:6]), "q": np.array(x[6:10]), "rpy": np.array(rpy),
            "voltage": np.array([self.voltage]),
        }

    # ---------------------------------------------------------------- sensors

    def _record_ticks(self, states: dict[str, np.ndarray], times: list[float], battery) -> None:
        """Add the noisy 9 ms measurements of the ticks (and the battery where due)."""
        rng = self.np_random
        k = len(times)
        rpy = states["rpy"]
        imu = rpy + rng.normal(0.0, IMU_ANGLE_STD, (k, 3))
        imu[:, 2] = wrap_angle(imu[:, 2] - self._yaw0)
        force = states["force"] + rng.normal(0.0, IMU_ACC_STD, (k, 3))
        compass = wrap_angle(rpy[:, 2] + rng.normal(0.0, COMPASS_STD, k))
        pos = states["p"] + rng.normal(0.0, MOCAP_POS_STD, (k, 3))
        ang = rpy + rng.normal(0.0, MOCAP_ANGLE_STD, (k, 3))
        pose = np.concatenate([pos, quat_from_rpy(ang[:, 0], ang[:, 1], ang[:, 2])], axis=1)
        vel = np.empty((k, 3))
        for i in range(k):
            f = self._filtered + MOCAP_FILTER * (pos[i] - self._filtered)
            vel[i] = (f - self._filtered) / (TICK_MS / 1000.0)
            self._filtered = f
        due = np.broadcast_to(battery, k)
        volts = states["voltage"] + rng.normal(0.0, BATTERY_STD, (k, 1))
        b = self.buffers
        for i, ti in enumerate(times):
            b["imu_orientation"].add(ti, imu[i])
            b["imu_acceleration"].add(ti, force[i])
            b["compass"].add(ti, compass[i])
            b["mocap_pose"].add(ti, pose[i])
            b["mocap_velocity"].add(ti, vel[i])
            if due[i]:
                b["battery"].add(ti, volts[i])

    def _lidar_true(self) -> np.ndarray:
        x = self._x
        return lidar_distances(np.array(x[0:3]), quat_to_matrix(np.array(x[6:10])))

    def _noisy_lidar(self, d: np.ndarray) -> np.ndarray:
        noise = self.np_random.normal(0.0, 1.0, d.shape) * (LIDAR_STD + LIDAR_REL_STD * d)
        return np.clip(d + noise, *LIDAR_RANGE)

    def _lidar_measure(self, t: float) -> tuple[float, np.ndarray]:
        """A scan taken at ``t``: (arrival time, readings), dropped readings held."""
        rng = self.np_random
        scan = self._noisy_lidar(self._lidar_true())
        held = rng.random(scan.shape) < LIDAR_DROPOUT
        scan = np.where(held, self._lidar_last, scan)
        self._lidar_last = scan
        return t + LIDAR_LATENCY * (1.0 - rng.random()), scan

    def _noisy_goal(self) -> np.ndarray:
        rng = self.np_random
        pos = self.goal[:3] + rng.normal(0.0, MOCAP_POS_STD, 3)
        ang = rng.normal(0.0, MOCAP_ANGLE_STD, 3)
        return np.concatenate([pos, quat_from_rpy(ang[0], ang[1], self.goal[3] + ang[2])])

    def _observation(self, t: float) -> dict[str, np.ndarray]:
        obs = {}
        for name, (_, period) in STREAMS.items():
            stack = self.buffers[name].at(t, self.stack[name], period, step=STEP)
            obs[name] = stack if self.stack[name] > 1 else stack[0]
        return obs

    def _info(self, t: float, t_prev: float, collision: bool) -> dict[str, Any]:
        p = np.array(self._x[0:3])
        yaw = self._snapshot()["rpy"][2]
        return {
            "position_error": float(np.linalg.norm(p - self.goal[:3])),
            "yaw_error": float(np.degrees(abs(wrap_angle(yaw - self.goal[3])))),
            "collision": bool(collision),
            "on_floor": bool(self._on_floor),
            "position": p,
            "time": t,
            "measurements": {name: buf.since(t_prev) for name, buf in self.buffers.items()},
        }

    # ---------------------------------------------------------------- tests, demos

    @property
    def state(self) -> dict[str, Any]:
        """True state: position, velocity, quaternion (x, y, z, w), roll-pitch-yaw, body
        rates, motor thrusts (N), battery voltage (V) and the goal [x, y, z, yaw]."""
        x = self._x
        s = self._snapshot()
        return {
            "position": s["p"], "velocity": s["v"], "quaternion": s["q"], "rpy": s["rpy"],
            "rates": np.array(x[10:13]), "motors": np.array(x[13:17]),
            "voltage": self.voltage, "goal": self.goal.copy(),
        }


def _gram_schmidt(a, b) -> tuple[list, list]:
    """The first two columns of the rotation of a 6D vector (``rot6d_to_matrix``), given as
    component lists of numpy or torch arrays (1e-12 keeps a decoded zero vector finite)."""
    na = (sum(c * c for c in a) + 1e-12) ** 0.5
    c1 = [c / na for c in a]
    d = sum(x * y for x, y in zip(c1, b))
    b = [y - d * x for x, y in zip(c1, b)]
    nb = (sum(c * c for c in b) + 1e-12) ** 0.5
    return c1, [c / nb for c in b]


def _trim(buf: StreamBuffer, before: float) -> None:
    """Drop measurements that arrived before ``before``, except the latest of them: the
    stacks of later steps never reach back further (keeps ``StreamBuffer.at`` cheap)."""
    i = int(np.searchsorted(np.asarray(buf.times), before, side="left")) - 1
    if i > 0:
        del buf.times[:i]
        del buf.values[:i]
