"""dm_control's pendulum swing-up with time-varying physics (thesis 2.4.6, appendix A.1.2).

The pendulum of the DeepMind Control Suite (a 1 kg point-like sphere on a massless pole of
0.5 m, hinge damping 0.1, torque in [-1, 1] Nm, 20 ms steps) observed by its orientation
(cos theta, sin theta) only: the angular velocity is left out of the observations. Its
mass, pole length and hinge damping are drawn at every reset, and after every step they are
redrawn together with probability ``change_prob`` (thesis: 0.005), each uniformly in
``scale_range`` times its default (50-200%). Table 2.2's evaluation episodes instead change
them once, after ``change_at`` steps (50), with ``change_prob=0``.

A change rebuilds the model from the suite's XML with the new values and carries the state
(``qpos``, ``qvel``, time) over: MuJoCo's compiler then derives everything that depends on
them (the body's mass and inertia from the sphere's, its position from the length, and the
model's constants), which writing ``body_mass`` alone would leave stale.

``infos`` of every step hold what the observations hide: ``velocity`` (rad/s) and the
parameters in force for the next transition, ``mass`` (kg), ``length`` (m), ``damping``
(N m s/rad). Reward: the suite's swing-up reward (1 within 8 degrees of upright). The
episode is truncated after ``episode_steps`` (thesis: 500).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import RobotConfig, builtin_robot_config
from lssm_cli.errors import ConfigError, LssmError, MissingExtraError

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


def _suite():
    """dm_control's pendulum module (the ``dmc`` extra), without an OpenGL renderer."""
    os.environ.setdefault("MUJOCO_GL", "disable")  # the env never renders; no display needed
    try:
        from dm_control.suite import pendulum
    except ImportError:
        raise MissingExtraError("the pendulum-tv env", "dmc") from None
    return pendulum


class TimeVaryingPendulumEnv(gymnasium.Env):
    """Swing-up pendulum whose mass, length and damping change abruptly (module doc)."""

    metadata = {"render_modes": [], "render_fps": 50}

    def __init__(self, robot_config: RobotConfig | None = None, episode_steps: int = 500, change_prob: float = 0.005,
                 scale_range: tuple[float, float] = (0.5, 2.0), change_at: int | None = None):
        self.robot_config = robot_config or builtin_robot_config("pendulum-tv")
        names = [s.name for s in self.robot_config.streams]
        if names != ["orientation"] or self.robot_config.stream("orientation").dim != 2 or self.robot_config.action_dim != 1:
            raise ConfigError(f"robot config '{self.robot_config.name}': pendulum-tv records one stream 'orientation' "
                              "(cos, sin; dim 2) and takes one torque")
        if not 0 <= change_prob <= 1 or not 0 < scale_range[0] <= scale_range[1]:
            raise ConfigError("pendulum-tv: change_prob must lie in [0, 1] and scale_range be 0 < low <= high")
        self._suite = _suite()
        self._xml, self._assets = self._suite.get_model_and_assets()
        self._xml = self._xml.decode() if isinstance(self._xml, bytes) else self._xml
        for old, _ in _XML_FIELDS.values():
            if self._xml.count(old) != 1:
                raise LssmError(f"pendulum-tv: this dm_control's pendulum XML has no unique {old!r}; the env needs updating")
        self.episode_steps, self.change_prob, self.scale_range = episode_steps, change_prob, tuple(scale_range)
        self.change_at = change_at
        self.observation_space = spaces.Dict({"orientation": spaces.Box(-1.0, 1.0, (2,), np.float64)})
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.parameters = dict(DEFAULTS)
        self.physics = self._build(self.parameters)
        self.t = 0

    # -- physics -------------------------------------------------------------------------
    def model_xml(self, parameters: dict[str, float]) -> str:
        """The suite's XML with ``parameters`` (mass, length, damping) written in."""
        xml = self._xml
        for old, new in _XML_FIELDS.values():
            xml = xml.replace(old, new.format(**{k: repr(float(v)) for k, v in parameters.items()}))
        return xml

    def _build(self, parameters: dict[str, float]):
        return self._suite.Physics.from_xml_string(self.model_xml(parameters), self._assets)

    def set_parameters(self, **parameters: float) -> None:
        """Change some of mass, length, damping (physical units) now, keeping the state."""
        unknown = set(parameters) - set(DEFAULTS)
        if unknown:
            raise ConfigError(f"pendulum-tv has no parameter {sorted(unknown)[0]!r}; it has {', '.join(DEFAULTS)}")
        new = {**self.parameters, **{k: float(v) for k, v in parameters.items()}}
        old = self.physics
        physics = self._build(new)
        with physics.reset_context():
            physics.data.qpos[:] = old.data.qpos
            physics.data.qvel[:] = old.data.qvel
            physics.data.time = old.data.time
        self.physics, self.parameters = physics, new

    def draw_parameters(self) -> dict[str, float]:
        """New mass, length and damping, each uniform in ``scale_range`` times its default."""
        lo, hi = self.scale_range
        return {k: float(v * self.np_random.uniform(lo, hi)) for k, v in DEFAULTS.items()}

    # -- gymnasium -----------------------------------------------------------------------
    def _obs(self) -> dict[str, np.ndarray]:
        return {"orientation": np.array(self.physics.pole_orientation(), dtype=np.float64)}

    def _info(self) -> dict[str, Any]:
        return {"velocity": float(self.physics.angular_velocity()[0]), **self.parameters}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.set_parameters(**self.draw_parameters())
        with self.physics.reset_context():  # the suite's swing-up start: any angle, at rest
            self.physics.named.data.qpos["hinge"] = self.np_random.uniform(-np.pi, np.pi)
            self.physics.data.qvel[:] = 0.0
            self.physics.data.time = 0.0
        self.t = 0
        return self._obs(), self._info()

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:1], -1.0, 1.0)
        self.physics.set_control(u)
        self.physics.step()
        self.t += 1
        reward = float(self._suite.rewards.tolerance(self.physics.pole_vertical(), (UPRIGHT_COSINE, 1)))
        if self.t == self.change_at or (self.change_prob and self.np_random.random() < self.change_prob):
            self.set_parameters(**self.draw_parameters())
        return self._obs(), reward, False, self.t >= self.episode_steps, self._info()
