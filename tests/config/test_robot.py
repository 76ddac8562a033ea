import json

import pytest
import yaml
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

from lssm_cli.config import RobotConfig, builtin_robot_config, load_robot_config
from lssm_cli.errors import ConfigError




def test_example_panda_config_is_the_builtin_one():
    assert load_robot_config(EXAMPLES / "robots" / "panda-sim.yaml") == builtin_robot_config("panda-sim")


def test_panda_config_has_table_3_5_ranges(panda_config):
    joints = panda_config.stream("joint_angles")
    assert joints.ranges[3] == (-3.0718, -0.0698)
    assert joints.ranges[5] == (-0.0175, 3.7525)
    assert joints.ranges[6] == (-2.8973, 2.8973)  # the printed [2.8973; 2.8973] is a typo
    assert panda_config.stream("ee_position").ranges == [(-1, 1), (-1, 1), (0, 2)]
    assert panda_config.stream("ee_orientation").feature_dim == 6
    assert panda_config.action_low == [-0.6] * 7 and panda_config.action_high == [0.6] * 7
    assert [s.name for s in panda_config.streams if s.goal] == ["goal_position", "goal_orientation"]


def _dump(tmp_path, data, suffix):
    p = tmp_path / f"robot{suffix}"
    if suffix == ".json":
        p.write_text(json.dumps(data))
    else:
        p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
def test_round_trip_through_yaml_and_json(tmp_path, panda_config, suffix):
    p = _dump(tmp_path, panda_config.model_dump(mode="json"), suffix)
    assert load_robot_config(p) == panda_config


def test_toml_config(tmp_path):
    p = tmp_path / "arm.toml"
    p.write_text(
        """
name = "arm"
control_period = 0.05
[[actions]]
name = "u"
unit = "N"
low = -1.0
high = 1.0
[[streams]]
name = "angle"
dim = 2
period = 0.05
ranges = [[-3.2, 3.2], [0.0, 1.0]]
clip = false
"""
    )
    cfg = load_robot_config(p)
    assert cfg.stream("angle").ranges == [(-3.2, 3.2), (0.0, 1.0)] and not cfg.stream("angle").clip


def test_typo_range_is_rejected_naming_file_stream_and_dimension(tmp_path, panda_config):
    data = panda_config.model_dump(mode="json")
    data["streams"][0]["ranges"][6] = [2.8973, 2.8973]
    p = _dump(tmp_path, data, ".yaml")
    with pytest.raises(ConfigError) as e:
        load_robot_config(p)
    msg = str(e.value)
    assert str(p) in msg and "joint_angles" in msg and "dimension 6 (j7)" in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    "mutate, expected",
    [
        (lambda d: d["streams"][1].update(ranges=[[0, 1]]), "1 ranges given, 3 feature dimensions"),
        (lambda d: d["streams"][2].update(dim=3), "needs dim 4"),
        (lambda d: d["streams"][1].update(period=0), "period"),
        (lambda d: d["streams"][1].update(name="ee position"), "name"),
        (lambda d: d["streams"].append(dict(d["streams"][0])), "duplicate stream names: joint_angles"),
        (lambda d: d["actions"][0].update(low=1.0), "action 'j1'"),
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d["streams"][0].update(transform="euler"), "transform"),
        (lambda d: d.update(streams=[]), "streams"),
    ],
)
def test_invalid_configs(tmp_path, panda_config, mutate, expected):
    data = panda_config.model_dump(mode="json")
    mutate(data)
    p = _dump(tmp_path, data, ".yaml")
    with pytest.raises(ConfigError, match=expected):
        load_robot_config(p)


@pytest.mark.parametrize(
    "name, text, expected",
    [
        ("bad.yaml", "name: [unclosed", "not valid YAML"),
        ("bad.json", "{", "not valid JSON"),
        ("bad.toml", "name = ", "not valid TOML"),
        ("list.yaml", "- 1\n- 2\n", "mapping"),
        ("robot.ini", "", "unknown config format"),
    ],
)
def test_unreadable_files(tmp_path, name, text, expected):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(ConfigError, match=expected):
        load_robot_config(p)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_robot_config(tmp_path / "nope.yaml")


def test_every_field_has_a_description():
    from lssm_cli.config.robot import ActionDim, SensorStream

    for model in (RobotConfig, SensorStream, ActionDim):
        for name, field in model.model_fields.items():
            assert field.description, f"{model.__name__}.{name} has no description"


def test_json_round_trip(panda_config):
    assert RobotConfig.from_json(panda_config.to_json()) == panda_config


def test_pose_transforms_give_position_and_6d_rotation_in_world_or_body_frame():
    import numpy as np

    from lssm_cli.config import transforms

    yaw = np.pi / 2  # body x axis along world y
    pose = np.array([1.0, 2.0, 0.5, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    world = transforms.apply("pose_xyzw_to_pos_rot6d", pose)
    body = transforms.apply("pose_xyzw_to_body_pos_rot6d", pose)
    assert world.shape == body.shape == (9,)
    np.testing.assert_allclose(world[:3], [1.0, 2.0, 0.5])
    np.testing.assert_allclose(body[:3], [2.0, -1.0, 0.5], atol=1e-12)  # R^T p
    np.testing.assert_allclose(world[3:], [0, 1, 0, -1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(world[3:], body[3:])
    # stacked measurements (steps, 8, 7) transform measurement by measurement
    stacked = np.broadcast_to(pose, (5, 8, 7))
    np.testing.assert_allclose(transforms.apply("pose_xyzw_to_body_pos_rot6d", stacked)[2, 3], body)


def test_lidar_window_transform_recovers_average_and_velocity():
    import numpy as np

    from lssm_cli.config.transforms import LIDAR24_DIRECTIONS, apply

    v = np.array([0.4, -0.3, 0.2])  # body-frame velocity
    r0 = np.linspace(0.5, 3.0, 24)
    t = (np.arange(5) - 4) * 0.072
    window = r0 - t[:, None] * (LIDAR24_DIRECTIONS @ v)  # each range shrinks along its ray
    out = apply("lidar24_wma_velocity", window, 0.072)
    assert out.shape == (27,)
    np.testing.assert_allclose(out[24:], v, atol=1e-9)
    w = np.arange(1, 6)
    np.testing.assert_allclose(out[:24], (w[:, None] * window).sum(0) / w.sum())
    # steady ranges: no velocity; stacked over steps
    still = apply("lidar24_wma_velocity", np.broadcast_to(r0, (3, 5, 24)), 0.072)
    np.testing.assert_allclose(still[..., 24:], 0.0, atol=1e-12)
    np.testing.assert_allclose(still[..., :24], np.broadcast_to(r0, (3, 24)))
