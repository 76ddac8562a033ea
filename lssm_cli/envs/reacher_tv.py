"""dm_control's reacher with a time-varying mass (thesis 2.4.6, appendix A.1.2).

The suite's two-link planar reacher (links of 0.12 and 0.1 m, hinge damping 0.01, motor
gear 0.05, torques in [-1, 1], 20 ms steps, no contacts) observed by its joint angles only,
as (cos, sin) of the shoulder and of the wrist: the joint velocities and the target are
left out of the observations (Table A.1: 4 observed dimensions of a 6-dimensional state).
The masses (and inertias) of all links are scaled by ``mass_scale``, drawn at every reset
and redrawn after every step with probability ``change_prob`` (thesis: 0.005) uniformly in
``scale_range`` (A.1.2: 25-400%); Table 2.2's evaluation changes it once after ``change_at``
steps (``dmc_tv``).

Start: the suite's, both joints uniform in their range (shoulder any angle, wrist within
160 degrees), at rest, the target at a random angle 5-20 cm from the base. ``infos`` of
every step: ``velocity_shoulder``, ``velocity_wrist`` (rad/s), ``target_x``, ``target_y``
(m) and ``mass_scale`` in force for the next transition. Reward: the suite's (1 while the
finger touches the big target, 5 cm).
"""

from __future__ import annotations

import numpy as np

from lssm_cli.envs.dmc_tv import ScaledSuiteEnv

JOINTS = ("shoulder", "wrist")


class TimeVaryingReacherEnv(ScaledSuiteEnv):
    """Two-link reacher whose link masses change abruptly (module doc)."""

    env_name, task, STREAMS = "reacher-tv", "reacher", {"orientation": 4}
    DEFAULTS, SCALE_RANGE = {"mass_scale": 1.0}, (0.25, 4.0)

    def _reset_state(self) -> None:
        p = self.physics.named
        p.data.qpos["shoulder"] = self.np_random.uniform(-np.pi, np.pi)
        p.data.qpos["wrist"] = self.np_random.uniform(*p.model.jnt_range["wrist"])
        p.model.geom_size["target", 0] = self.suite._BIG_TARGET
        angle, radius = self.np_random.uniform(0, 2 * np.pi), self.np_random.uniform(0.05, 0.20)
        p.model.geom_pos["target", "x"], p.model.geom_pos["target", "y"] = radius * np.sin(angle), radius * np.cos(angle)

    def _observation(self) -> dict[str, np.ndarray]:
        q = self.physics.named.data.qpos[list(JOINTS)]
        return {"orientation": np.stack([np.cos(q), np.sin(q)], axis=1).reshape(-1)}

    def _hidden(self) -> dict[str, float]:
        target = self.physics.named.model.geom_pos["target"]
        return {**self.joint_velocities(), "target_x": float(target[0]), "target_y": float(target[1])}

    def _reward(self) -> float:
        radii = self.physics.named.model.geom_size[["target", "finger"], 0].sum()
        return float(self.suite.rewards.tolerance(self.physics.finger_to_target_dist(), (0, radii)))
