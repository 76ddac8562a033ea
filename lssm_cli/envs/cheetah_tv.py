"""dm_control's cheetah with time-varying mass, damping and stiffness (thesis 2.4.6, A.1.2).

The suite's planar half-cheetah (14 kg, six actuated hinges with damping 1.5-6 and
stiffness 60-240, 10 ms steps) observed by its positions as the suite gives them without
the horizontal one: the torso's height and pitch and the six joint angles (Table A.1: 8
observed dimensions of a 17-dimensional state). All masses and inertias, every joint's
damping and every joint's stiffness are scaled by ``mass_scale``, ``damping_scale`` and
``stiffness_scale``, drawn at every reset and redrawn together after every step with
probability ``change_prob`` (thesis: 0.005) uniformly in ``scale_range`` (A.1.2: 50-200%);
Table 2.2's evaluation changes them once after ``change_at`` steps (``dmc_tv``).

Start: the suite's, the joints uniform in their ranges, then 200 steps without control to
settle. ``infos`` of every step: ``velocity_<joint>`` of the nine joints (rootx, rootz: m/s;
the others rad/s), ``position_x`` (m, the torso's horizontal position) and the three scales
in force for the next transition. Reward: the suite's run reward (speed / 10, at most 1).
"""

from __future__ import annotations

import numpy as np

from lssm_cli.envs.dmc_tv import ScaledSuiteEnv

SETTLE_STEPS = 200
"""The suite's steps without control after placing the joints, before the first observation."""


class TimeVaryingCheetahEnv(ScaledSuiteEnv):
    """Half-cheetah whose mass, damping and stiffness change abruptly (module doc)."""

    env_name, task, STREAMS = "cheetah-tv", "cheetah", {"position": 8}
    DEFAULTS = {"mass_scale": 1.0, "damping_scale": 1.0, "stiffness_scale": 1.0}

    def _reset_state(self) -> None:
        m, d = self.physics.model, self.physics.data
        limited = m.jnt_limited == 1
        d.qpos[limited] = self.np_random.uniform(*m.jnt_range[limited].T)
        self.physics.step(nstep=SETTLE_STEPS)

    def _observation(self) -> dict[str, np.ndarray]:
        return {"position": self.physics.data.qpos[1:].astype(np.float64)}

    def _hidden(self) -> dict[str, float]:
        return {**self.joint_velocities(), "position_x": float(self.physics.data.qpos[0])}

    def _reward(self) -> float:
        speed = self.physics.speed()
        return float(self.suite.rewards.tolerance(speed, bounds=(self.suite._RUN_SPEED, float("inf")),
                                                  margin=self.suite._RUN_SPEED, value_at_margin=0, sigmoid="linear"))
