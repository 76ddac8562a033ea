"""dm_control's reacher and cheetah with time-varying physics (thesis 2.4.6): the changes act
as physics says, the hidden quantities are recorded, and the base shares the pendulum's."""

import numpy as np
import pytest

pytest.importorskip("dm_control")

from lssm_cli.envs import make_env  # noqa: E402
from lssm_cli.envs.cheetah_tv import TimeVaryingCheetahEnv  # noqa: E402
from lssm_cli.envs.reacher_tv import TimeVaryingReacherEnv  # noqa: E402
from lssm_cli.errors import ConfigError  # noqa: E402


def _fixed(cls, **parameters):
    env = cls(change_prob=0.0)
    env.reset(seed=0)
    env.set_parameters(**{**env.DEFAULTS, **parameters})
    return env


def _joint(env, name: str, field: str = "qpos") -> float:
    return float(np.asarray(getattr(env.physics.named.data, field)[name]).item())


def _reacher_swing(mass: float, steps: int = 2) -> float:
    """Shoulder angle turned from rest, stretched out, under a constant shoulder torque, undamped."""
    env = _fixed(TimeVaryingReacherEnv, mass_scale=mass)
    env.physics.model.dof_damping[:] = 0.0  # damping does not scale with the mass: leave it out
    with env.physics.reset_context():
        env.physics.data.qpos[:] = 0.0
    for _ in range(steps):
        env.step(np.array([1.0, 0.0], np.float32))
    return _joint(env, "shoulder")


def test_heavier_reacher_links_turn_slower_under_the_same_torque():
    light, heavy = _reacher_swing(1.0), _reacher_swing(2.0)
    assert light > 0 and heavy > 0
    # every mass and inertia doubled: M(q) doubles, the same torque gives half the acceleration
    # (masses alone, without the inertias about the links' centres, would give about 1.7);
    # two steps, before the light links' swing of the wrist makes the motion nonlinear
    assert light / heavy == pytest.approx(2.0, rel=0.03)


def _cheetah_in_the_air(env, **joints) -> None:
    with env.physics.reset_context():
        env.physics.data.qpos[:] = 0.0
        env.physics.named.data.qpos["rootz"] = 1.0  # no ground contact
        for name, (q, v) in joints.items():
            env.physics.named.data.qpos[name], env.physics.named.data.qvel[name] = q, v


def _cheetah_return(**parameters) -> float:
    """How far the front foot, bent 0.3 rad from its spring's rest, swings back in 3 steps."""
    env = _fixed(TimeVaryingCheetahEnv, **parameters)
    _cheetah_in_the_air(env, ffoot=(0.3, 0.0))
    for _ in range(3):
        env.step(np.zeros(6, np.float32))
    return 0.3 - _joint(env, "ffoot")


def test_stiffer_cheetah_joints_return_more_strongly():
    soft, default, stiff = (_cheetah_return(stiffness_scale=k) for k in (0.5, 1.0, 2.0))
    assert 0 < soft < default < stiff
    assert stiff / default == pytest.approx(2.0, rel=0.25)  # the spring's pull doubles (damping, coupling aside)


def test_more_damped_cheetah_joints_lose_their_velocity_faster():
    def velocity(damping):
        env = _fixed(TimeVaryingCheetahEnv, damping_scale=damping)
        _cheetah_in_the_air(env, ffoot=(0.0, 3.0))
        for _ in range(3):
            env.step(np.zeros(6, np.float32))
        return _joint(env, "ffoot", "qvel")

    low, high = velocity(0.5), velocity(2.0)
    assert 0 < high < low < 3.0


def test_a_heavier_cheetah_accelerates_less_under_the_same_torque():
    def turned(mass):  # the back thigh's extra angle under its full torque over 2 steps
        env = _fixed(TimeVaryingCheetahEnv, mass_scale=mass)
        angles = []
        for u in (1.0, 0.0):
            _cheetah_in_the_air(env)
            for _ in range(2):
                env.step(np.array([u, 0, 0, 0, 0, 0], np.float32))
            angles.append(_joint(env, "bthigh"))
        return angles[0] - angles[1]

    light, heavy = turned(1.0), turned(2.0)
    assert light > heavy > 0
    assert 1.3 < light / heavy < 2.0  # not 2: the joints' armature (0.1) does not scale with the mass


def test_scaled_masses_equal_the_compiled_model_of_the_heavier_xml():
    """Masses and inertias scaled and mj_setConst: what MuJoCo's compiler derives for the same
    cheetah at twice its total mass (the XML's settotalmass 28 instead of 14)."""
    env = _fixed(TimeVaryingCheetahEnv, mass_scale=2.0)
    xml, assets = env.suite.get_model_and_assets()
    xml = xml.decode() if isinstance(xml, bytes) else xml
    assert xml.count('settotalmass="14"') == 1
    ref = env.suite.Physics.from_xml_string(xml.replace('settotalmass="14"', 'settotalmass="28"'), assets).model
    for field in ("body_mass", "body_inertia", "body_subtreemass", "dof_M0", "dof_invweight0", "body_invweight0",
                  "actuator_acc0"):
        assert getattr(env.physics.model, field) == pytest.approx(getattr(ref, field), rel=1e-6), field
    for field in ("meaninertia", "meanmass"):  # the solver's tolerance scale, which mj_setConst leaves
        assert getattr(env.physics.model.stat, field) == pytest.approx(getattr(ref.stat, field), rel=1e-6), field
    env.set_parameters(mass_scale=1.0)  # scales apply to the suite's values, not compound
    assert env.physics.model.body_mass.sum() == pytest.approx(14.0)


def test_a_change_keeps_the_state():
    env = TimeVaryingCheetahEnv(change_prob=0.0)
    env.reset(seed=1)
    for _ in range(5):
        env.step(np.full(6, 0.5, np.float32))
    qpos, qvel = env.physics.data.qpos.copy(), env.physics.data.qvel.copy()
    env.set_parameters(mass_scale=1.7, damping_scale=0.6, stiffness_scale=1.9)
    assert env.physics.data.qpos == pytest.approx(qpos) and env.physics.data.qvel == pytest.approx(qvel)
    assert env.physics.model.jnt_stiffness[3] == pytest.approx(1.9 * 240)  # bthigh
    assert env.physics.model.dof_damping[3] == pytest.approx(0.6 * 6)


@pytest.mark.parametrize("name, stream, dim, velocities, lo, hi", [
    ("reacher-tv", "orientation", 4, 2, 0.25, 4.0), ("cheetah-tv", "position", 8, 9, 0.5, 2.0)])
def test_changes_show_in_infos_within_range_and_velocities_are_hidden(name, stream, dim, velocities, lo, hi):
    env = make_env(name, episode_steps=40, change_prob=0.25)
    obs, info = env.reset(seed=0)
    assert set(obs) == {stream} and obs[stream].shape == (dim,)
    seen = [info] + [env.step(env.action_space.sample())[4] for _ in range(40)]
    params = [k for k in info if k.endswith("_scale")]
    assert params and len([k for k in info if k.startswith("velocity_")]) == velocities
    for key in params:
        values = np.array([i[key] for i in seen])
        assert len(np.unique(values)) > 2 and (values >= lo).all() and (values <= hi).all()
    assert any(abs(i["velocity_" + ("shoulder" if name == "reacher-tv" else "bthigh")]) > 0.1 for i in seen)


def test_reacher_observes_the_joint_angles_as_cos_sin():
    env = TimeVaryingReacherEnv()
    obs, _ = env.reset(seed=2)
    q = env.physics.data.qpos
    assert obs["orientation"] == pytest.approx([np.cos(q[0]), np.sin(q[0]), np.cos(q[1]), np.sin(q[1])])


def test_the_evaluation_protocol_changes_the_physics_once():
    env = TimeVaryingReacherEnv(episode_steps=60, change_prob=0.0, change_at=50)
    _, info = env.reset(seed=3)
    masses = [info["mass_scale"]] + [env.step(np.zeros(2, np.float32))[4]["mass_scale"] for _ in range(60)]
    assert len(set(masses[:50])) == 1 and len(set(masses[50:])) == 1 and masses[49] != masses[50]


def test_reset_options_set_the_parameters_and_keep_the_start():
    plain, given = TimeVaryingReacherEnv(change_prob=0.0), TimeVaryingReacherEnv(change_prob=0.0)
    obs, info = plain.reset(seed=4)
    obs2, info2 = given.reset(seed=4, options={"parameters": {"mass_scale": 3.0}})
    assert info2["mass_scale"] == 3.0 != info["mass_scale"]
    assert given.physics.model.body_mass[1:].sum() != pytest.approx(plain.physics.model.body_mass[1:].sum())
    np.testing.assert_array_equal(obs["orientation"], obs2["orientation"])  # the same start state
    for _ in range(3):
        a, b = plain.step(np.ones(2, np.float32))[0], given.step(np.ones(2, np.float32))[0]
    assert not np.allclose(a["orientation"], b["orientation"])  # the heavier links move differently


def test_warmup_steps_randomise_the_start():
    still = TimeVaryingReacherEnv()
    assert still.reset(seed=0)[1]["velocity_shoulder"] == 0.0  # the suite's start is at rest
    moving = TimeVaryingReacherEnv(warmup_steps=20)
    _, info = moving.reset(seed=0)
    assert info["velocity_shoulder"] != 0.0 and moving.physics.data.time == 0.0 and moving.t == 0


def test_a_robot_config_with_other_streams_is_refused():
    from lssm_cli.config import builtin_robot_config

    with pytest.raises(ConfigError, match="reacher-tv records the streams 'orientation' \\(dim 4\\)"):
        TimeVaryingReacherEnv(robot_config=builtin_robot_config("pendulum-tv"))


@pytest.mark.parametrize("name, env_id, stream, dim, keys", [
    ("pendulum-tv", "lssm/PendulumTV-v0", "orientation", 2, {"velocity", "mass", "length", "damping"}),
    ("reacher-tv", "lssm/ReacherTV-v0", "orientation", 4,
     {"velocity_shoulder", "velocity_wrist", "target_x", "target_y", "mass_scale"}),
    ("cheetah-tv", "lssm/CheetahTV-v0", "position", 8,
     {"velocity_rootx", "velocity_ffoot", "position_x", "mass_scale", "damping_scale", "stiffness_scale"})])
def test_collect_records_the_hidden_quantities(tmp_path, name, env_id, stream, dim, keys):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app
    from lssm_cli.data import DatasetReader

    out = tmp_path / "d.h5"
    r = CliRunner().invoke(app, ["collect", "--env", name, "--policy", "ou", "--episodes", "1", "--seed", "0",
                                 "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    with DatasetReader(out) as d:
        ep = d.episode(0)
        assert d.header.env_id == env_id
    assert set(ep.infos) >= keys and ep.observations[stream].shape == (501, dim)


def test_the_models_leave_out_the_skybox():
    """MuJoCo spent most of a build (0.6 s, at every pendulum change) on the skybox texture."""
    from lssm_cli.envs.pendulum_tv import TimeVaryingPendulumEnv

    for env in (TimeVaryingPendulumEnv(), TimeVaryingReacherEnv()):
        names = [env.physics.model.id2name(i, "texture") for i in range(env.physics.model.ntex)]
        assert names == ["grid"]
