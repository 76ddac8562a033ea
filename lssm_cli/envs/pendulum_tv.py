"""dm_control's pendulum swing-up with time-varying physics (thesis 2.4.6, appendix A.1.2).

The pendulum of the DeepMind Control Suite (a 1 kg point-like sphere on a massless pole of
0.5 m, hinge damping 0.1, torque in [-1, 1] Nm, 20 ms steps) observed by its orientation
(cos theta, sin theta) only: the angular velocity is left out of the observations. Its
mass, pole length and hinge damping are drawn at every reset, and after every step they are
redrawn together with probability ``change_prob`` (thesis: 0.005), each uniformly in
``scale_range`` times its default (50-200%). Table 2.2's evaluation episodes instead change
them once, after ``change_at`` steps (50), with ``change_prob=0``.

The base (``dmc_tv.TimeVaryingSuiteEnv``) draws and redraws the parameters and fills
``infos``. A change rebuilds the model from the suite's XML with the new values and carries
the state (``qpos``, ``qvel``, time) over: MuJoCo's compiler then derives everything that
depends on them (the body's mass and inertia from the sphere's, its position from the length, and the
model's constants), which writing ``body_mass`` alone would leave stale.

``infos`` of every step hold what the observations hide: ``velocity`` (rad/s) and the
parameters in force for the next transition, ``mass`` (kg), ``length`` (m), ``damping``
(N m s/rad). Reward: the suite's swing-up reward (1 within 8 degrees of upright). The
episode is truncated after ``episode_steps`` (thesis: 500).
"""

from __future__ import annotations

import numpy as np

from lssm_cli.envs.dmc_tv import TimeVaryingSuiteEnv
from lssm_cli.errors import LssmError

DEFAULTS = {"mass": 1.0, "length": 0.5, "damping": 0.1}
"""The suite's values: the sphere's mass (kg), the pole's length (m), the hinge damping."""

UPRIGHT_COSINE = float(np.cos(np.deg2rad(8.0)))
"""The suite's swing-up reward is 1 while the pole is within 8 degrees of upright."""

_XML_FIELDS = {
    "mass": ('type="sphere" pos="0 0 0.5" size="0.05" mass="1"', 'type="sphere" pos="0 0 {length}" size="0.05" mass="{mass}"'),
    "length": ('fromto="0 0 0 0 0 0.5"', 'fromto="0 0 0 0 0 {length}"'),
    "damping": ('damping="0.1"', 'damping="{damping}"'),
}
"""The attributes of the suite's pendulum XML that the parameters set, and their templates."""


class TimeVaryingPendulumEnv(TimeVaryingSuiteEnv):
    """Swing-up pendulum whose mass, length and damping change abruptly (module doc)."""

    env_name, task, DEFAULTS, STREAMS = "pendulum-tv", "pendulum", DEFAULTS, {"orientation": 2}

    # -- physics -------------------------------------------------------------------------
    def _build(self):
        self._xml, self._assets = self.suite_model()
        for old, _ in _XML_FIELDS.values():
            if self._xml.count(old) != 1:
                raise LssmError(f"pendulum-tv: this dm_control's pendulum XML has no unique {old!r}; the env needs updating")
        return self._from_xml(DEFAULTS)

    def model_xml(self, parameters: dict[str, float]) -> str:
        """The suite's XML with ``parameters`` (mass, length, damping) written in."""
        xml = self._xml
        for old, new in _XML_FIELDS.values():
            xml = xml.replace(old, new.format(**{k: repr(float(v)) for k, v in parameters.items()}))
        return xml

    def _from_xml(self, parameters: dict[str, float]):
        return self.suite.Physics.from_xml_string(self.model_xml(parameters), self._assets)

    def _apply(self, parameters: dict[str, float]) -> None:
        old, physics = self.physics, self._from_xml(parameters)
        with physics.reset_context():
            physics.data.qpos[:] = old.data.qpos
            physics.data.qvel[:] = old.data.qvel
            physics.data.time = old.data.time
        self.physics = physics

    # -- the task ------------------------------------------------------------------------
    def _reset_state(self) -> None:  # the suite's swing-up start: any angle, at rest
        self.physics.named.data.qpos["hinge"] = self.np_random.uniform(-np.pi, np.pi)

    def _observation(self) -> dict[str, np.ndarray]:
        return {"orientation": np.array(self.physics.pole_orientation(), dtype=np.float64)}

    def _hidden(self) -> dict[str, float]:
        return {"velocity": float(self.physics.angular_velocity()[0])}

    def _reward(self) -> float:
        return float(self.suite.rewards.tolerance(self.physics.pole_vertical(), (UPRIGHT_COSINE, 1)))
