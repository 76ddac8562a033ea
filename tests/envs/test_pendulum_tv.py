"""dm_control's pendulum with time-varying physics (thesis 2.4.6): the changes act as physics says."""

import sys

import numpy as np
import pytest

pytest.importorskip("dm_control")

from lssm_cli.envs import make_env  # noqa: E402
from lssm_cli.envs.pendulum_tv import DEFAULTS, TimeVaryingPendulumEnv  # noqa: E402
from lssm_cli.errors import MissingExtraError  # noqa: E402


def _swing(mass: float, torque: float = 1.0, steps: int = 5) -> float:
    """Angle turned from rest at the bottom under a constant torque."""
    env = TimeVaryingPendulumEnv(change_prob=0.0)
    env.reset(seed=0)
    env.set_parameters(**{**DEFAULTS, "mass": mass})
    with env.physics.reset_context():
        env.physics.data.qpos[:] = np.pi
        env.physics.data.qvel[:] = 0.0
    for _ in range(steps):
        env.step(np.array([torque], np.float32))
    return float(env.physics.data.qpos[0] - np.pi)


def test_a_heavier_pendulum_swings_slower_under_the_same_torque():
    light, heavy = _swing(1.0), _swing(2.0)
    assert light > 0 and heavy > 0
    # near the bottom the torque's angular acceleration is u / (m L^2): twice the mass, half the swing
    assert light / heavy == pytest.approx(2.0, rel=0.1)


def test_a_change_rebuilds_the_derived_quantities_and_keeps_the_state():
    env = TimeVaryingPendulumEnv(change_prob=0.0)
    env.reset(seed=1)
    for _ in range(10):
        env.step(np.array([0.5], np.float32))
    qpos, qvel = env.physics.data.qpos.copy(), env.physics.data.qvel.copy()
    inertia = env.physics.model.body_inertia[1].copy()
    env.set_parameters(mass=2 * env.parameters["mass"], length=0.8, damping=0.2)
    assert env.physics.model.body_inertia[1] == pytest.approx(2 * inertia)  # inertia scales with the mass
    assert env.physics.model.dof_damping[0] == pytest.approx(0.2)
    pivot, bob = env.physics.named.data.xpos["pole"], env.physics.named.data.geom_xpos["mass"]
    assert np.linalg.norm(bob - pivot) == pytest.approx(0.8)
    assert env.physics.data.qpos == pytest.approx(qpos) and env.physics.data.qvel == pytest.approx(qvel)


def test_changes_show_in_infos_within_range_and_velocity_is_hidden():
    env = make_env("pendulum-tv", episode_steps=50, change_prob=0.2)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"orientation"} and obs["orientation"] @ obs["orientation"] == pytest.approx(1.0)
    seen = [info]
    for _ in range(50):
        obs, _, _, truncated, info = env.step(env.action_space.sample())
        seen.append(info)
    assert truncated
    for key, default in DEFAULTS.items():
        values = np.array([i[key] for i in seen])
        assert len(np.unique(values)) > 2  # it changed, and infos say so
        assert (values >= 0.5 * default).all() and (values <= 2 * default).all()
    assert any(abs(i["velocity"]) > 0.1 for i in seen)
    fixed = make_env("pendulum-tv", episode_steps=50, change_prob=0.0)
    fixed.reset(seed=0)
    assert len({fixed.step(fixed.action_space.sample())[4]["mass"] for _ in range(50)}) == 1


def test_missing_dm_control_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dm_control.suite", None)
    with pytest.raises(MissingExtraError, match=r"lssm\[dmc\]"):
        TimeVaryingPendulumEnv()


def test_the_evaluation_protocol_changes_the_physics_once():
    env = TimeVaryingPendulumEnv(episode_steps=90, change_prob=0.0, change_at=50)
    _, info = env.reset(seed=3)
    masses = [info["mass"]] + [env.step(np.zeros(1, np.float32))[4]["mass"] for _ in range(90)]
    # infos[t] holds the physics of the step after observation t: observations 0-50 are the old physics's
    assert len(set(masses[:50])) == 1 and len(set(masses[50:])) == 1 and masses[49] != masses[50]
