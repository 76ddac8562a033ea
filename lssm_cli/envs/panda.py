"""Franka Panda reaching task in pybullet (thesis section 3.6, appendix A.2.1).

Seven joints under joint-velocity control at ``1 / control_period`` Hz (10 Hz for
``panda-sim``); the end effector has to reach a goal position and orientation sampled per
episode (3.6.1). Observations are raw physical values keyed by the robot config's stream
names; the config's normaliser maps them to [-1, 1] for the reward of eq. 3.16.

Readings of the thesis made here:

* Goal: horizontal distance ``r ~ U[0.3, 0.8]`` m, azimuth ``~ U[-pi/2, pi/2]`` (x >= 0),
  height ``z ~ U[0.2, 0.8]`` m; orientation = "gripper pointing down" (quaternion
  ``(1, 0, 0, 0)`` in x, y, z, w) rotated by angles ``~ U[-45, 45]`` degrees about the base
  frame's x, y and z axes (``R = Rz Ry Rx R_down``). Goals are resampled until inverse
  kinematics reaches them within 1 cm and 5 degrees, inside the joint limits and outside
  the safety margin.
* Start: joint 1 ``~ U[-1.5, 1.5]`` rad, the other joints within 0.2 rad of ``NEUTRAL``,
  zero velocities; resampled if it starts inside the safety margin.
* "Terminated just before a collision": after every physics substep, closest points
  between the arm and the floor and between non-adjacent arm links are checked with a
  ``SAFETY_MARGIN`` of 1.5 cm (collision meshes are pybullet's convex hulls); when it is
  violated the joints are stopped and the episode terminates, so the arm never
  penetrates. Each pair keeps a slack, its last measured distance beyond the margin less
  what a joint-speed bound (verified after every substep) lets it lose since; only pairs
  whose slack is used up are queried. That only saves time and does not change results.
* Joint limits are the real Panda's (Table 3.5), set on the simulated joints; the URDF's
  wider limits bound the observation space.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
import pybullet_data
from gymnasium import spaces

from lssm_cli.config import Normaliser, RobotConfig, builtin_robot_config
from lssm_cli.config.rotations import quat_from_euler, quat_mul, rotation_angle_deg
from lssm_cli.envs._quiet import import_pybullet
from lssm_cli.errors import ConfigError, LssmError, UsageError

p = import_pybullet()

PHYSICS_HZ = 240
"""Physics rate of pybullet's default time step."""

ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
EE_LINK = 11
"""``panda_grasptarget``: the point between the fingertips."""

JOINT_LOW = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_HIGH = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
"""Joint limits of the real Panda (rad), Table 3.5; enforced in simulation."""

NEUTRAL = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
"""Neutral pose: gripper pointing down in front of the robot."""

DOWN_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
"""End-effector orientation (x, y, z, w) pointing down, the neutral goal orientation."""

SAFETY_MARGIN = 0.015
"""Closest distance (m) at which the episode terminates "just before a collision"."""

GOAL_RADIUS = (0.3, 0.8)
GOAL_HEIGHT = (0.2, 0.8)
GOAL_MAX_ANGLE = math.radians(45.0)
START_J1 = 1.5
START_SPREAD = 0.2

GOAL_POS_TOL = 0.01
GOAL_ANGLE_TOL = 5.0
MAX_SAMPLES = 100

IK_ROUNDS = 20
IK_NULL_ROUNDS = 2
IK_ITERATIONS = 50

FINGER_OPENING = 0.04
FINGER_FORCE = 20.0

REQUIRED_STREAMS = {
    "joint_angles": 7,
    "ee_position": 3,
    "ee_orientation": 4,
    "goal_position": 3,
    "goal_orientation": 4,
}
QUAT_STREAMS = ("ee_orientation", "goal_orientation")

_STATIC_LINKS = (-1, 0)
"""``panda_link0`` (base) and ``panda_link1``: on the floor, or turning only about z."""

_RIGID_PAIRS = {(-1, 0), (0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6),
                (6, 8), (6, 9), (6, 10), (8, 9), (8, 10), (9, 10)}
"""Adjacent links and the hand/finger group, which cannot approach each other."""

_COLLISION_LINKS = (-1, 0, 1, 2, 3, 4, 5, 6, 8, 9, 10)
"""Links with a collision shape (``panda_link8`` and the grasp target have none)."""

_LOOKAHEAD = 1.0
"""Distance (m) beyond the safety margin up to which a checked pair's distance is read."""
_EXACT = 1e-3
"""Pairs read this close to the margin (m) are decided by the margin query itself."""
_LEVER_PAD = 0.01
"""Added to each lever arm (m): the fingers, held open, may slide a little."""
_FAR = 1 << 30
"""Substeps ahead beyond which a pair's next query is not scheduled within a step."""


def _check_config(config: RobotConfig) -> None:
    """Raise ``ConfigError`` unless ``config`` describes what this env records."""
    names = [s.name for s in config.streams]
    for name, dim in REQUIRED_STREAMS.items():
        if name not in names:
            raise ConfigError(f"robot config '{config.name}': panda env needs stream '{name}'")
        if config.stream(name).dim != dim:
            raise ConfigError(
                f"robot config '{config.name}': stream '{name}' has dim "
                f"{config.stream(name).dim}, panda env records {dim}"
            )
    extra = [n for n in names if n not in REQUIRED_STREAMS]
    if extra:
        raise ConfigError(
            f"robot config '{config.name}': panda env does not record stream(s) "
            f"{', '.join(extra)}"
        )
    for name in QUAT_STREAMS:
        if config.stream(name).transform != "quat_xyzw_to_rot6d":
            raise ConfigError(
                f"robot config '{config.name}': stream '{name}' is an (x, y, z, w) "
                f"quaternion and needs transform quat_xyzw_to_rot6d"
            )
    if config.action_dim != len(ARM_JOINTS):
        raise ConfigError(
            f"robot config '{config.name}': panda env needs 7 actions, got {config.action_dim}"
        )
    if round(config.control_period * PHYSICS_HZ) < 1:
        raise ConfigError(
            f"robot config '{config.name}': control_period {config.control_period} s is "
            f"shorter than one physics step (1/{PHYSICS_HZ} s)"
        )


class PandaReachEnv(gymnasium.Env):
    """Panda reaching a sampled goal pose under joint-velocity control (thesis 3.6).

    ``step`` clips the action to the config's limits, holds it for ``control_period``
    (``round(control_period * 240)`` physics substeps), and returns the raw observation,
    the reward of eq. 3.16 (``compute_reward``), ``terminated`` when the safety margin was
    violated and ``truncated`` after ``episode_steps`` steps. ``info`` holds
    ``position_error`` (m), ``orientation_error`` (degrees) and ``collision``, and after a
    step the normalised action and previous action the reward saw (``reward_action``,
    ``reward_prev_action``: ``GOAL_REWARD_INFO``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    safety_margin = SAFETY_MARGIN
    prune_safety_check = True  # False: every pair after every substep (the reference)
    render_size = (160, 120)

    def __init__(
        self,
        robot_config: RobotConfig | None = None,
        episode_steps: int = 50,
        render_mode: str | None = None,
    ):
        config = robot_config if robot_config is not None else builtin_robot_config("panda-sim")
        _check_config(config)
        if episode_steps < 1:
            raise UsageError(f"episode_steps must be >= 1, got {episode_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UsageError(
                f"unknown render_mode {render_mode!r}; known: "
                f"{', '.join(self.metadata['render_modes'])}"
            )
        self.robot_config = config
        self.normaliser = Normaliser(config)
        self.episode_steps = int(episode_steps)
        self.render_mode = render_mode
        self.substeps = int(round(config.control_period * PHYSICS_HZ))
        self.action_low = np.array(config.action_low, dtype=np.float64)
        self.action_high = np.array(config.action_high, dtype=np.float64)

        self.action_space = spaces.Box(
            low=self.action_low.astype(np.float32),
            high=self.action_high.astype(np.float32),
            dtype=np.float32,
        )
        self._cid = -1
        self._connect()
        lo, hi = self._urdf_limits
        pos_low = np.array([-2.0, -2.0, -1.0])
        pos_high = np.array([2.0, 2.0, 3.0])
        quat = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float64)
        self.observation_space = spaces.Dict({
            "joint_angles": spaces.Box(lo, hi, dtype=np.float64),
            "ee_position": spaces.Box(pos_low, pos_high, dtype=np.float64),
            "ee_orientation": quat,
            "goal_position": spaces.Box(pos_low, pos_high, dtype=np.float64),
            "goal_orientation": quat,
        })

        self.goal_position = np.array([0.5, 0.0, 0.5])
        self.goal_orientation = DOWN_QUAT.copy()
        self.goal_joint_angles: np.ndarray | None = None
        self._steps = 0
        self._prev_u_n: np.ndarray | None = None
        self._goal_n: tuple[bytes, tuple[np.ndarray, np.ndarray]] | None = None

    # ---------------------------------------------------------------- simulation set-up

    def _connect(self) -> None:
        """Own DIRECT client with floor, fixed-base Panda and gravity."""
        cid = p.connect(p.DIRECT)
        self._cid = cid
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=cid)
        self._plane = p.loadURDF("plane.urdf", physicsClientId=cid)
        self._robot = p.loadURDF(
            "franka_panda/panda.urdf", [0.0, 0.0, 0.0], useFixedBase=True,
            physicsClientId=cid,
        )
        info = [p.getJointInfo(self._robot, j, physicsClientId=cid) for j in ARM_JOINTS]
        self._urdf_limits = (
            np.array([i[8] for i in info], dtype=np.float64),
            np.array([i[9] for i in info], dtype=np.float64),
        )
        self._max_forces = [float(i[10]) for i in info]
        for j in ARM_JOINTS:
            p.changeDynamics(
                self._robot, j, jointLowerLimit=float(JOINT_LOW[j]),
                jointUpperLimit=float(JOINT_HIGH[j]), physicsClientId=cid,
            )
        # (link, other link) pairs to keep apart; other link None: the floor
        self._pairs = [(a, None) for a in _COLLISION_LINKS if a not in _STATIC_LINKS] + [
            (a, b)
            for i, a in enumerate(_COLLISION_LINKS)
            for b in _COLLISION_LINKS[i + 1:]
            if (a, b) not in _RIGID_PAIRS
        ]
        self._slack = np.zeros(len(self._pairs))  # distance beyond the margin each pair surely keeps
        self._state: tuple[np.ndarray, np.ndarray] | None = None  # joint state, when known
        self._marker = -1
        if self.render_mode == "rgb_array":
            shape = p.createVisualShape(
                p.GEOM_SPHERE, radius=0.03, rgbaColor=[1.0, 0.0, 0.0, 0.5],
                physicsClientId=cid,
            )
            self._marker = p.createMultiBody(
                baseMass=0.0, baseVisualShapeIndex=shape, basePosition=[0.5, 0.0, 0.5],
                physicsClientId=cid,
            )
        self._set_arm(NEUTRAL)
        self._levers = self._pair_levers()
        self._state_id = p.saveState(physicsClientId=cid)

    def _set_arm(self, q: np.ndarray) -> None:
        """Teleport the arm to joint angles ``q`` at rest (fingers open)."""
        cid = self._cid
        self._slack[:] = 0.0  # distances unknown: check every pair after the next substep
        self._state = None
        for j in ARM_JOINTS:
            p.resetJointState(self._robot, j, float(q[j]), 0.0, physicsClientId=cid)
        for j in FINGER_JOINTS:
            p.resetJointState(self._robot, j, FINGER_OPENING, 0.0, physicsClientId=cid)
        self._command(np.zeros(len(ARM_JOINTS)))

    def _command(self, u: np.ndarray) -> None:
        """Joint-velocity targets for the arm (URDF max forces); fingers held."""
        cid = self._cid
        p.setJointMotorControlArray(
            self._robot, list(ARM_JOINTS), p.VELOCITY_CONTROL,
            targetVelocities=[float(x) for x in u], forces=self._max_forces,
            physicsClientId=cid,
        )
        p.setJointMotorControlArray(
            self._robot, list(FINGER_JOINTS), p.VELOCITY_CONTROL,
            targetVelocities=[0.0, 0.0], forces=[FINGER_FORCE, FINGER_FORCE],
            physicsClientId=cid,
        )

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Arm joint angles and velocities: read, or as the last substep left them."""
        if self._state is None:
            states = p.getJointStates(self._robot, list(ARM_JOINTS), physicsClientId=self._cid)
            self._state = (
                np.array([s[0] for s in states], dtype=np.float64),
                np.array([s[1] for s in states], dtype=np.float64),
            )
        return self._state

    def _ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position (m) and quaternion (x, y, z, w) in the base frame."""
        s = p.getLinkState(
            self._robot, EE_LINK, computeForwardKinematics=True, physicsClientId=self._cid
        )
        return np.array(s[4], dtype=np.float64), np.array(s[5], dtype=np.float64)

    # ---------------------------------------------------------------- safety check

    def _distance_points(self, a: int, b: int | None, distance: float) -> list:
        """pybullet closest points of link ``a`` and link ``b`` (None: the floor)."""
        if b is None:
            return p.getClosestPoints(
                self._robot, self._plane, distance, linkIndexA=a, physicsClientId=self._cid
            )
        return p.getClosestPoints(
            self._robot, self._robot, distance, linkIndexA=a, linkIndexB=b,
            physicsClientId=self._cid,
        )

    def _too_close(self, pairs: list[tuple[int, int | None]] | None = None) -> bool:
        """Whether a checked pair (default: all) is within ``safety_margin``."""
        margin = self.safety_margin
        for a, b in self._pairs if pairs is None else pairs:
            if self._distance_points(a, b, margin):
                return True
        return False

    @staticmethod
    def _speed_bound(u: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """Assumed bound on the joint speeds during a step (rad/s), verified per substep:
        positive, and at least ``|qdot|``."""
        return np.maximum(np.abs(u), np.abs(qdot)) + 0.01

    def _pair_levers(self) -> np.ndarray:
        """(pairs, joints) bound (m) on the distance from joint j's axis of the points of the
        link a pair's distance moves with it: the pair's other link (its own first link for
        the floor). Only the joints between two links (or a link and the floor) change their
        distance: indices a+1 .. b for links a < b (hand and fingers move with index 6), 1 .. a
        for the floor (index 0 turns about the vertical and keeps heights). The bound: the
        length of the chain of joint origins from joint j to the link's own joint, plus the
        distance from that joint's origin to the farthest corner of the link's bounding box
        in the neutral pose (a bound on its points' distance from it in every pose), plus
        ``_LEVER_PAD``."""
        cid, last = self._cid, ARM_JOINTS[-1]
        origin = np.array([p.getLinkState(self._robot, j, computeForwardKinematics=True,
                                          physicsClientId=cid)[4] for j in ARM_JOINTS])
        chain = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(origin, axis=0), axis=1))])
        levers = np.zeros((len(self._pairs), len(ARM_JOINTS)))
        for i, (a, b) in enumerate(self._pairs):
            moving, first = (a, 1) if b is None else (b, a + 1)
            own = min(moving, last)
            lo, hi = p.getAABB(self._robot, moving, physicsClientId=cid)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            radius = np.linalg.norm(corners - origin[own], axis=1).max()
            for j in range(first, own + 1):
                levers[i, j] = chain[own] - chain[j] + radius + _LEVER_PAD
        return levers

    def _pair_rates(self, bound: np.ndarray) -> np.ndarray:
        """(pairs,) bound (m/s) on how fast each checked pair can approach while the joint
        speeds stay within ``bound``: ``sum_j bound_j * lever_j`` (``_pair_levers``)."""
        return self._levers @ bound

    def _measure_slack(self, i: int) -> float | None:
        """Pair ``i``'s distance beyond the margin (at most ``_LOOKAHEAD``), or None when it
        is within the margin. One query up to ``_LOOKAHEAD``; a pair found within ``_EXACT``
        of the margin gets ``_too_close``'s own query to decide."""
        a, b = self._pairs[i]
        pts = self._distance_points(a, b, self.safety_margin + _LOOKAHEAD)
        slack = min(pt[8] for pt in pts) - self.safety_margin if pts else _LOOKAHEAD
        if slack <= _EXACT and self._distance_points(a, b, self.safety_margin):
            return None
        return slack

    def _hold_checking_all(self) -> bool:
        """The substeps of one step, every pair checked after each (the reference); whether
        the safety margin was violated (the physics stopped there)."""
        for _ in range(self.substeps):
            p.stepSimulation(physicsClientId=self._cid)
            self._state = None
            if self._too_close():
                return True
        return False

    def _hold(self, u: np.ndarray, qdot: np.ndarray) -> bool:
        """``_hold_checking_all`` with pruned queries; the same result.

        Each pair's slack is known at some substep ``ref``; from there it shrinks by at most
        ``fall`` per substep while the joint speeds stay within ``bound``, so the pair is
        queried at substep ``due``, the first at which its slack may be used up. The speeds
        are read after each substep (they moved the joints in it); one above ``bound`` raises
        the bound, re-bases every pair's slack on the substep before at the new rate, and
        re-schedules them.
        """
        cid, robot, joints = self._cid, self._robot, list(ARM_JOINTS)
        bound = self._speed_bound(u, qdot)
        b0, b1, b2, b3, b4, b5, b6 = bounds = bound.tolist()
        fall = self._pair_rates(bound) / PHYSICS_HZ
        slack, ref = self._slack.copy(), np.zeros(len(self._pairs), dtype=np.int64)
        due = self._due(slack, fall, ref)
        next_due = int(due.min())
        states = None
        for k in range(1, self.substeps + 1):
            p.stepSimulation(physicsClientId=cid)
            states = s0, s1, s2, s3, s4, s5, s6 = p.getJointStates(robot, joints, physicsClientId=cid)
            if not (-b0 <= s0[1] <= b0 and -b1 <= s1[1] <= b1 and -b2 <= s2[1] <= b2
                    and -b3 <= s3[1] <= b3 and -b4 <= s4[1] <= b4 and -b5 <= s5[1] <= b5
                    and -b6 <= s6[1] <= b6):
                # e.g. a joint hit its limit: slacks known at k - 1, losing at least this speed
                speed = np.abs(np.array([st[1] for st in states], dtype=np.float64))
                bound = np.maximum(bound, self._speed_bound(u, speed))
                b0, b1, b2, b3, b4, b5, b6 = bound.tolist()
                slack -= (k - 1 - ref) * fall
                ref[:] = k - 1
                fall = self._pair_rates(bound) / PHYSICS_HZ
                due = self._due(slack, fall, ref)
                next_due = int(due.min())
            if k >= next_due:
                for i in (due <= k).nonzero()[0].tolist():
                    measured = self._measure_slack(i)
                    if measured is None:
                        self._state = None
                        return True
                    slack[i], ref[i] = measured, k
                    due[i] = k + min(max(1, math.ceil(measured / fall[i])), _FAR)
                next_due = int(due.min())
        self._slack = slack - (self.substeps - ref) * fall
        self._state = (np.array([st[0] for st in states], dtype=np.float64),
                       np.array([st[1] for st in states], dtype=np.float64))
        return False

    @staticmethod
    def _due(slack: np.ndarray, fall: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """First substep after ``ref`` at which ``slack - (k - ref) * fall`` may be <= 0
        (at most ``_FAR`` on; the next step re-schedules from the slack left)."""
        return ref + np.clip(np.ceil(slack / fall), 1, _FAR).astype(np.int64)

    # ---------------------------------------------------------------- task sampling

    def solve_ik(self, position: np.ndarray, orientation: np.ndarray) -> np.ndarray | None:
        """Joint angles reaching the pose, or None: within 1 cm and 5 degrees, inside the
        joint limits and outside the safety margin. The arm state is restored.

        pybullet's IK from the neutral pose with joint 1 turned towards the goal: first
        ``IK_NULL_ROUNDS`` rounds with joint limits and rest poses (null space), then plain
        rounds from there until converged; failing that, plain rounds from the rest pose.
        """
        position = np.asarray(position, dtype=np.float64)
        orientation = np.asarray(orientation, dtype=np.float64)
        q_saved, v_saved = self._joint_state()
        rest = NEUTRAL.copy()
        rest[0] = math.atan2(position[1], position[0])
        try:
            for null_rounds in (IK_NULL_ROUNDS, 0):
                q = self._ik(position, orientation, rest, null_rounds)
                if q is not None:
                    return q
            return None
        finally:
            for j in ARM_JOINTS:
                p.resetJointState(
                    self._robot, j, float(q_saved[j]), float(v_saved[j]),
                    physicsClientId=self._cid,
                )
            self._slack[:] = 0.0
            self._state = None

    def _ik(self, pos, orn, rest, null_rounds: int) -> np.ndarray | None:
        lo = list(JOINT_LOW) + [0.0, 0.0]
        hi = list(JOINT_HIGH) + [FINGER_OPENING, FINGER_OPENING]
        null_space = dict(
            lowerLimits=lo, upperLimits=hi,
            jointRanges=[h - l for l, h in zip(lo, hi)],
            restPoses=list(rest) + [FINGER_OPENING, FINGER_OPENING],
        )
        q, prev = rest, math.inf
        for i in range(IK_ROUNDS):
            self._set_arm(q)
            sol = p.calculateInverseKinematics(
                self._robot, EE_LINK, pos.tolist(), orn.tolist(),
                maxNumIterations=IK_ITERATIONS, residualThreshold=1e-6,
                physicsClientId=self._cid, **(null_space if i < null_rounds else {}),
            )
            q = np.array(sol[: len(ARM_JOINTS)], dtype=np.float64)
            self._set_arm(q)
            ee_pos, ee_orn = self._ee_pose()
            err_p = float(np.linalg.norm(ee_pos - pos))
            err_o = rotation_angle_deg(ee_orn, orn)
            if err_p < 1e-4 and err_o < 0.05:
                break
            err = err_p + 0.01 * err_o  # 1 cm ~ 1 degree
            if i >= null_rounds and err > 0.9 * prev:
                break  # converged or stuck
            prev = err
        inside = bool(np.all(q >= JOINT_LOW) and np.all(q <= JOINT_HIGH))
        if not (inside and err_p < GOAL_POS_TOL and err_o < GOAL_ANGLE_TOL):
            return None
        return None if self._too_close() else q

    def _sample_goal(self) -> None:
        """Goal pose in the front doughnut (3.6.1), resampled until reachable."""
        rng = self.np_random
        for _ in range(MAX_SAMPLES):
            r = rng.uniform(*GOAL_RADIUS)
            azimuth = rng.uniform(-math.pi / 2.0, math.pi / 2.0)
            z = rng.uniform(*GOAL_HEIGHT)
            angles = rng.uniform(-GOAL_MAX_ANGLE, GOAL_MAX_ANGLE, size=3)
            pos = np.array([r * math.cos(azimuth), r * math.sin(azimuth), z])
            orn = quat_mul(quat_from_euler(angles), DOWN_QUAT)
            q = self.solve_ik(pos, orn)
            if q is not None:
                self.goal_position, self.goal_orientation, self.goal_joint_angles = pos, orn, q
                return
        raise LssmError(
            f"no reachable goal found in {MAX_SAMPLES} samples; check the robot set-up"
        )

    def _sample_start(self) -> None:
        """Start pose (3.6.1): joint 1 in [-1.5, 1.5] rad, others near neutral, at rest."""
        rng = self.np_random
        for _ in range(MAX_SAMPLES):
            q = NEUTRAL + rng.uniform(-START_SPREAD, START_SPREAD, size=len(ARM_JOINTS))
            q[0] = rng.uniform(-START_J1, START_J1)
            q = np.clip(q, JOINT_LOW, JOINT_HIGH)
            self._set_arm(q)
            if not self._too_close():
                return
        raise LssmError(f"no collision-free start pose found in {MAX_SAMPLES} samples")

    # ---------------------------------------------------------------- gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """New goal and start pose; all randomness from ``self.np_random``."""
        super().reset(seed=seed)
        p.restoreState(self._state_id, physicsClientId=self._cid)
        self._state = None
        self._sample_goal()
        self._sample_start()
        if self._marker >= 0:
            p.resetBasePositionAndOrientation(
                self._marker, self.goal_position.tolist(), self.goal_orientation.tolist(),
                physicsClientId=self._cid,
            )
        self._steps = 0
        self._prev_u_n = None
        obs = self._observation()
        # the goal's IK joint angles: privileged, for scripted collection (``--policy reach``)
        return obs, {**self._info(obs, collision=False), "goal_joint_angles": self.goal_joint_angles.copy()}

    def step(self, action):
        """Hold the clipped joint velocities for one control period (24 substeps)."""
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        if u.shape != self.action_low.shape or not np.all(np.isfinite(u)):
            raise UsageError(
                f"action must be {self.action_low.size} finite joint velocities, got {action!r}"
            )
        u = np.clip(u, self.action_low, self.action_high)
        _, qdot = self._joint_state()
        self._command(u)
        collision = self._hold(u, qdot) if self.prune_safety_check else self._hold_checking_all()
        if collision:
            q, _ = self._joint_state()
            for j in ARM_JOINTS:
                p.resetJointState(self._robot, j, float(q[j]), 0.0, physicsClientId=self._cid)
            self._command(np.zeros(len(ARM_JOINTS)))
            self._slack[:] = 0.0
            self._state = None
        self._steps += 1
        obs = self._observation()
        u_n = self.normaliser.normalise_action(u)  # the previous step's is kept: the same values
        u_prev = np.zeros_like(u_n) if self._prev_u_n is None else self._prev_u_n
        reward = self._reward(obs["ee_position"], obs["ee_orientation"], obs["goal_position"], obs["goal_orientation"],
                              u_n, u_prev, goal_n=self._normalised_goal())
        self._prev_u_n = u_n
        truncated = self._steps >= self.episode_steps and not collision
        return obs, reward, collision, truncated, {**self._info(obs, collision), "reward_action": u_n, "reward_prev_action": u_prev}

    @staticmethod
    def achieved_goal(obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The goal pose recorded observations ``obs`` (raw, leading axes) already achieve:
        the end effector's (hindsight goal relabelling, ``lssm_cli.data.relabel``)."""
        return {"goal_position": np.array(obs["ee_position"], dtype=np.float64),
                "goal_orientation": np.array(obs["ee_orientation"], dtype=np.float64)}

    def compute_reward(self, obs: Mapping[str, np.ndarray], action, prev_action) -> float:
        """Reward of eq. 3.16 on normalised quantities (normaliser ranges, Table 3.5).

        ``r = -||p_n - g_n||^2 - mean((o_n - g_n)^2) - 0.25 ||u_n||^2 - ||u_n - u'_n||^2``
        with ``p``, ``g`` the end-effector and goal positions, ``o``, ``g`` their 6D
        orientations (mean over the 6 dimensions, as 3.6.2 says), ``u`` the action and
        ``u'`` the previous action in physical units (``None``: zero normalised action,
        the first step). ``obs`` is raw, the observation after the action (``step`` gives
        ``r(x_{t+1}, u_t, u_{t-1})``; relabelled goals go in ``goal_*``). Leading batch axes
        give an array of rewards. No extra penalty on safety termination.
        """
        return self._reward(obs["ee_position"], obs["ee_orientation"], obs["goal_position"], obs["goal_orientation"],
                            *self._reward_actions(action, prev_action))

    def _normalised_goal(self) -> tuple[np.ndarray, np.ndarray]:
        """The goal pose normalised, computed once per goal."""
        key = self.goal_position.tobytes() + self.goal_orientation.tobytes()
        if self._goal_n is None or self._goal_n[0] != key:
            n = self.normaliser
            self._goal_n = (key, (n.normalise("goal_position", self.goal_position),
                                  n.normalise("goal_orientation", self.goal_orientation)))
        return self._goal_n[1]

    def _reward_actions(self, action, prev_action) -> tuple[np.ndarray, np.ndarray]:
        """u_n and u'_n of eq. 3.16: the action and the previous one normalised (zeros for None)."""
        u_n = self.normaliser.normalise_action(action)
        return u_n, np.zeros_like(u_n) if prev_action is None else self.normaliser.normalise_action(prev_action)

    def _reward(self, ee_position, ee_orientation, goal_position, goal_orientation, u_n, u_prev, goal_n=None):
        """Eq. 3.16 from raw poses and normalised actions (``compute_reward``); ``goal_n``:
        the goal pose already normalised (``_normalised_goal``)."""
        n = self.normaliser
        gp, go = goal_n if goal_n is not None else (n.normalise("goal_position", goal_position),
                                                    n.normalise("goal_orientation", goal_orientation))
        r = self.feature_reward({"ee_position": n.normalise("ee_position", ee_position),
                                 "ee_orientation": n.normalise("ee_orientation", ee_orientation)},
                                {"goal_position": gp, "goal_orientation": go}, u_n, u_prev)
        return float(r) if np.ndim(r) == 0 else r

    @staticmethod
    def feature_reward(x: Mapping[str, Any], g: Mapping[str, Any], u_n, u_prev):
        """Eq. 3.16 on normalised features: ``x`` the state streams after the step, ``g`` the
        goal streams, u_n and u_prev the normalised actions; numpy arrays or torch tensors
        (MBAC's ``reward=decoded`` scores decoded imagined states with it)."""
        dp = x["ee_position"] - g["goal_position"]
        do = x["ee_orientation"] - g["goal_orientation"]
        return -((dp**2).sum(-1) + (do**2).mean(-1) + 0.25 * (u_n**2).sum(-1) + ((u_n - u_prev) ** 2).sum(-1))

    # ---------------------------------------------------------------- goal-env view (envs.goal)

    GOAL_REWARD_INFO = ("reward_action", "reward_prev_action")
    """What ``goal_reward`` reads from a step's ``info``: u_n and u'_n of eq. 3.16."""

    def goal_vectors(self, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(achieved_goal, desired_goal) of ``GoalObservation``: the raw end-effector and goal
        poses [x, y, z, qx, qy, qz, qw] of ``obs`` (the goal streams' layout)."""
        return (np.concatenate([obs["ee_position"], obs["ee_orientation"]]),
                np.concatenate([obs["goal_position"], obs["goal_orientation"]]))

    def goal_reward(self, achieved_goal, desired_goal, info: Mapping[str, np.ndarray]):
        """Eq. 3.16 of ``goal_vectors``-shaped poses (leading batch axes) and the actions in
        ``info`` (``GOAL_REWARD_INFO``): the step's reward for the goals it was given."""
        a, d = np.asarray(achieved_goal, dtype=np.float64), np.asarray(desired_goal, dtype=np.float64)
        return self._reward(a[..., :3], a[..., 3:], d[..., :3], d[..., 3:], info["reward_action"], info["reward_prev_action"])

    def _observation(self) -> dict[str, np.ndarray]:
        q, _ = self._joint_state()
        ee_pos, ee_orn = self._ee_pose()
        return {
            "joint_angles": q.copy(),
            "ee_position": ee_pos,
            "ee_orientation": ee_orn,
            "goal_position": self.goal_position.copy(),
            "goal_orientation": self.goal_orientation.copy(),
        }

    @staticmethod
    def _info(obs: Mapping[str, np.ndarray], collision: bool) -> dict[str, Any]:
        return {
            "position_error": float(np.linalg.norm(obs["ee_position"] - obs["goal_position"])),
            "orientation_error": rotation_angle_deg(
                obs["ee_orientation"], obs["goal_orientation"]
            ),
            "collision": bool(collision),
        }

    def set_joint_angles(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Teleport the arm to ``q`` at rest and return the observation (tests, demos)."""
        self._set_arm(np.asarray(q, dtype=np.float64))
        return self._observation()

    def render(self):
        """RGB image (height, width, 3) from a fixed camera, TinyRenderer."""
        if self.render_mode != "rgb_array":
            return None
        w, h = self.render_size
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[0.3, 0.0, 0.35], distance=1.3, yaw=60.0, pitch=-25.0,
            roll=0.0, upAxisIndex=2, physicsClientId=self._cid,
        )
        proj = p.computeProjectionMatrixFOV(
            fov=60.0, aspect=w / h, nearVal=0.05, farVal=5.0, physicsClientId=self._cid
        )
        img = p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=self._cid
        )
        rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (h, w, 4))
        return rgba[:, :, :3].copy()

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self._cid >= 0:
            try:
                p.disconnect(physicsClientId=self._cid)
            except p.error:
                pass
            self._cid = -1

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
