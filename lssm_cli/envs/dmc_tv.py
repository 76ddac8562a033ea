"""dm_control suite tasks with time-varying physics (thesis 2.4.6, appendix A.1.2): the base.

A subclass names its suite task, its parameters (``DEFAULTS``) and the range their draws
span (``SCALE_RANGE``, times the default), its observation streams (positions only) and
how a change of the parameters is written into the model (``_apply``). The base draws the
parameters at every reset, redraws them all after every step with probability
``change_prob`` (thesis: 0.005) or, for Table 2.2's evaluation episodes, once after
``change_at`` steps (with ``change_prob=0``), and reports in ``infos`` every step what the
observations hide (``_hidden``: velocities, ...) and the parameters in force for the next
transition; ``reset(options={"parameters": ...})`` starts with given ones (an adaptation
protocol's control episodes). Episodes are truncated after ``episode_steps`` (thesis: 500); ``warmup_steps``
uniform random actions after a reset randomise the start before the first observation.

``scale_physics`` writes scaled masses, damping and stiffness into a compiled model: masses
and inertias are scaled together (a uniform change of density) and MuJoCo's ``mj_setConst``
recomputes what the compiler derives from them (subtree masses, ``dof_M0``, the inverse
weights, ``actuator_acc0``), which writing ``body_mass`` alone would leave stale.
"""

from __future__ import annotations

import importlib
import logging
import os
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from lssm_cli.config import RobotConfig, builtin_robot_config
from lssm_cli.errors import ConfigError, MissingExtraError


def suite_module(task: str, env_name: str):
    """dm_control's suite module ``task`` (the ``dmc`` extra), without an OpenGL renderer."""
    os.environ.setdefault("MUJOCO_GL", "disable")  # the envs never render; no display needed
    try:
        importlib.import_module("dm_control.suite")
        return importlib.import_module(f"dm_control.suite.{task}")
    except ImportError:
        raise MissingExtraError(f"the {env_name} env", "dmc") from None


SKYBOX = "./common/skybox.xml"
"""The suite's skybox asset, which the envs' models leave empty."""


class _NoDeprecationWarning(logging.Filter):
    """Drops MuJoCo's compiler deprecation warnings about the suite's own XML (the cheetah's
    ``settotalmass``), which dm_control logs through absl at every build."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "is deprecated" not in record.getMessage()


class PhysicsDefaults:
    """The suite model's masses, inertias, damping and stiffness, to scale from."""

    def __init__(self, physics):
        m = physics.model
        self.body_mass, self.body_inertia = m.body_mass.copy(), m.body_inertia.copy()
        self.dof_damping, self.jnt_stiffness = m.dof_damping.copy(), m.jnt_stiffness.copy()


def scale_physics(physics, defaults: PhysicsDefaults, bodies=slice(None), mass: float = 1.0, damping: float = 1.0,
                  stiffness: float = 1.0) -> None:
    """Set ``bodies``' masses and inertias to ``mass`` times the defaults, every joint's
    damping and stiffness to ``damping`` and ``stiffness`` times theirs, and recompute the
    model's constants (``mj_setConst``, on scratch data: the state is kept) and the mean
    inertia and mass of ``model.stat``, as compiling the scaled XML would."""
    import mujoco  # dm_control's dependency: present whenever a physics is

    m = physics.model
    m.body_mass[:] = defaults.body_mass
    m.body_inertia[:] = defaults.body_inertia
    m.body_mass[bodies] *= mass
    m.body_inertia[bodies] *= mass
    m.dof_damping[:] = defaults.dof_damping * damping
    m.jnt_stiffness[:] = defaults.jnt_stiffness * stiffness
    mujoco.mj_setConst(m.ptr, mujoco.MjData(m.ptr))
    # what the compiler also derives and mj_setConst leaves: the solver scales its tolerance by them
    m.stat.meaninertia = float(m.dof_M0.mean())
    m.stat.meanmass = float(m.body_mass[1:].mean())
    physics.forward()


class TimeVaryingSuiteEnv(gymnasium.Env):
    """A suite task whose physics parameters change abruptly (module doc)."""

    metadata = {"render_modes": []}
    env_name: ClassVar[str]
    """The env's alias and builtin robot config (``pendulum-tv``)."""
    task: ClassVar[str]
    """The dm_control suite module (``pendulum``)."""
    DEFAULTS: ClassVar[dict[str, float]]
    """The parameters and their suite values."""
    SCALE_RANGE: ClassVar[tuple[float, float]] = (0.5, 2.0)
    """The draws' range, times the default (A.1.2: 50-200%)."""
    STREAMS: ClassVar[dict[str, int]]
    """Observation streams and their dims."""

    def __init__(self, robot_config: RobotConfig | None = None, episode_steps: int = 500, change_prob: float = 0.005,
                 scale_range: tuple[float, float] | None = None, change_at: int | None = None, warmup_steps: int = 0):
        self.robot_config = robot_config or builtin_robot_config(self.env_name)
        streams = {s.name: s.dim for s in self.robot_config.streams}
        if streams != self.STREAMS:
            raise ConfigError(f"robot config '{self.robot_config.name}': {self.env_name} records the streams "
                              + ", ".join(f"'{k}' (dim {d})" for k, d in self.STREAMS.items()))
        scale_range = tuple(scale_range or self.SCALE_RANGE)
        if not 0 <= change_prob <= 1 or not 0 < scale_range[0] <= scale_range[1] or warmup_steps < 0:
            raise ConfigError(f"{self.env_name}: change_prob must lie in [0, 1], scale_range be 0 < low <= high "
                              "and warmup_steps >= 0")
        self.suite = suite_module(self.task, self.env_name)
        self.episode_steps, self.change_prob, self.scale_range = episode_steps, change_prob, scale_range
        self.change_at, self.warmup_steps = change_at, warmup_steps
        self.observation_space = spaces.Dict({k: spaces.Box(-np.inf, np.inf, (d,), np.float64)
                                              for k, d in self.STREAMS.items()})
        n = self.robot_config.action_dim
        self.action_space = spaces.Box(-1.0, 1.0, (n,), np.float32)
        self.physics = self._build()
        if self.physics.model.nu != n:
            raise ConfigError(f"robot config '{self.robot_config.name}': {self.env_name} takes "
                              f"{self.physics.model.nu} actions, not {n}")
        self.metadata = {**self.metadata, "render_fps": round(1 / self.physics.timestep())}
        self.parameters = dict(self.DEFAULTS)
        self.t = 0

    # -- what a task defines ------------------------------------------------------------
    def suite_model(self) -> tuple[str, dict]:
        """The suite task's XML and assets, without the skybox: the envs never render, and
        MuJoCo's compiler spends most of a build (0.6 s) generating its 800x800 texture."""
        xml, assets = self.suite.get_model_and_assets()
        return (xml.decode() if isinstance(xml, bytes) else xml), {**assets, SKYBOX: b"<mujoco><asset/></mujoco>"}

    def _build(self):
        """The suite task's physics with its default parameters."""
        xml, assets = self.suite_model()
        quiet, log = _NoDeprecationWarning(), logging.getLogger("absl")
        log.addFilter(quiet)
        try:
            return self.suite.Physics.from_xml_string(xml, assets)
        finally:
            log.removeFilter(quiet)

    def _apply(self, parameters: dict[str, float]) -> None:
        """Write ``parameters`` into ``self.physics``, keeping the state."""
        raise NotImplementedError

    def _reset_state(self) -> None:
        """The task's random start (inside ``physics.reset_context``)."""
        raise NotImplementedError

    def _observation(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _hidden(self) -> dict[str, float]:
        """What the observations leave out (scalars; velocities, ...)."""
        raise NotImplementedError

    def _reward(self) -> float:
        raise NotImplementedError

    # -- parameters ---------------------------------------------------------------------
    def set_parameters(self, **parameters: float) -> None:
        """Change some of the parameters (``DEFAULTS``' units) now, keeping the state."""
        unknown = set(parameters) - set(self.DEFAULTS)
        if unknown:
            raise ConfigError(f"{self.env_name} has no parameter {sorted(unknown)[0]!r}; "
                              f"it has {', '.join(self.DEFAULTS)}")
        new = {**self.parameters, **{k: float(v) for k, v in parameters.items()}}
        self._apply(new)
        self.parameters = new

    def draw_parameters(self) -> dict[str, float]:
        """New parameters, each uniform in ``scale_range`` times its default."""
        lo, hi = self.scale_range
        return {k: float(v * self.np_random.uniform(lo, hi)) for k, v in self.DEFAULTS.items()}

    # -- gymnasium ----------------------------------------------------------------------
    def _info(self) -> dict[str, Any]:
        return {**self._hidden(), **self.parameters}

    def _act(self, action) -> None:
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:self.physics.model.nu], -1.0, 1.0)
        self.physics.set_control(u)
        self.physics.step()

    def reset(self, *, seed=None, options=None):
        """``options={"parameters": {...}}`` sets those parameters after the draw (which still
        consumes the generator: the start state and later draws are those of the plain reset)."""
        super().reset(seed=seed)
        self.set_parameters(**{**self.draw_parameters(), **(options or {}).get("parameters", {})})
        with self.physics.reset_context():
            self.physics.data.qvel[:] = 0.0
            self._reset_state()
        for _ in range(self.warmup_steps):
            self._act(self.np_random.uniform(-1.0, 1.0, self.physics.model.nu))
        self.physics.data.time = 0.0
        self.t = 0
        return self._observation(), self._info()

    def step(self, action):
        self._act(action)
        self.t += 1
        reward = self._reward()
        if self.t == self.change_at or (self.change_prob and self.np_random.random() < self.change_prob):
            self.set_parameters(**self.draw_parameters())
        return self._observation(), reward, False, self.t >= self.episode_steps, self._info()


class ScaledSuiteEnv(TimeVaryingSuiteEnv):
    """A task whose parameters are factors of the suite model's masses (``mass_scale``),
    joint damping (``damping_scale``) and joint stiffness (``stiffness_scale``), written by
    ``scale_physics`` into one model (no rebuild: the state stays where it is)."""

    def _build(self):
        physics = super()._build()
        self._defaults = PhysicsDefaults(physics)
        return physics

    def _apply(self, parameters: dict[str, float]) -> None:
        scale_physics(self.physics, self._defaults, mass=parameters.get("mass_scale", 1.0),
                      damping=parameters.get("damping_scale", 1.0), stiffness=parameters.get("stiffness_scale", 1.0))

    def joint_velocities(self) -> dict[str, float]:
        """``velocity_<joint>`` of every joint (one dof each), rad/s or m/s."""
        m, qvel = self.physics.model, self.physics.data.qvel
        return {f"velocity_{m.id2name(j, 'joint')}": float(qvel[m.jnt_dofadr[j]]) for j in range(m.njnt)}
