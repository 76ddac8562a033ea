import numpy as np
import pytest

from lssm_cli.config import Normaliser
from lssm_cli.config import transforms


def _random_rotation_quats(rng, n):
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_round_trip_inside_range_is_exact(panda_config):
    rng = np.random.default_rng(0)
    norm = Normaliser(panda_config)
    for s in panda_config.streams:
        if s.transform:
            continue
        lo, hi = np.array(s.ranges).T
        raw = rng.uniform(lo, hi, size=(100, s.dim))
        x = norm.normalise(s.name, raw)
        assert np.all(np.abs(x) <= 1.0)
        np.testing.assert_allclose(norm.denormalise(s.name, x), raw, rtol=0, atol=1e-12)


def test_range_ends_map_to_plus_minus_one(panda_config):
    norm = Normaliser(panda_config)
    s = panda_config.stream("joint_angles")
    lo, hi = np.array(s.ranges).T
    np.testing.assert_allclose(norm.normalise(s.name, lo), -1.0)
    np.testing.assert_allclose(norm.normalise(s.name, hi), 1.0)
    np.testing.assert_allclose(norm.normalise(s.name, (lo + hi) / 2), 0.0, atol=1e-12)


def test_clipping_outside_range(panda_config):
    norm = Normaliser(panda_config)
    x = norm.normalise("ee_position", np.array([5.0, -5.0, -1.0]))
    np.testing.assert_array_equal(x, [1.0, -1.0, -1.0])


def test_no_clipping_when_disabled(panda_config):
    streams = [s.model_copy(update={"clip": False}) if s.name == "ee_position" else s for s in panda_config.streams]
    cfg = panda_config.model_copy(update={"streams": streams})
    x = Normaliser(cfg).normalise("ee_position", np.array([2.0, 0.0, 1.0]))
    np.testing.assert_allclose(x, [2.0, 0.0, 0.0])


def test_quaternion_transform_gives_rotation_matrix_columns(panda_config):
    rng = np.random.default_rng(1)
    q = _random_rotation_quats(rng, 50)
    r6 = transforms.quat_to_rot6d(q)
    m = transforms.rot6d_to_matrix(r6)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", m, m), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)
    np.testing.assert_allclose(transforms.matrix_to_rot6d(m), r6, atol=1e-12)
    # q and -q are one rotation: the 6D representation is continuous across the sign flip
    np.testing.assert_allclose(transforms.quat_to_rot6d(-q), r6, atol=1e-12)
    # wxyz order gives the same result for the reordered quaternion
    np.testing.assert_allclose(transforms.quat_to_rot6d(q[:, [3, 0, 1, 2]], "wxyz"), r6, atol=1e-12)
    norm = Normaliser(panda_config)
    np.testing.assert_allclose(norm.denormalise("ee_orientation", norm.normalise("ee_orientation", q)), r6, atol=1e-12)


def test_identity_quaternion_and_known_rotation():
    np.testing.assert_allclose(transforms.quat_to_rot6d(np.array([0, 0, 0, 1.0])), [1, 0, 0, 0, 1, 0])
    # 90 degrees about z: x axis -> y axis, y axis -> -x axis
    s = np.sqrt(0.5)
    np.testing.assert_allclose(transforms.quat_to_rot6d(np.array([0, 0, s, s])), [0, 1, 0, -1, 0, 0], atol=1e-12)


def test_actions_round_trip_and_flatten(panda_config):
    norm = Normaliser(panda_config)
    u = np.linspace(-0.6, 0.6, 7)
    np.testing.assert_allclose(norm.denormalise_action(norm.normalise_action(u)), u, atol=1e-12)
    np.testing.assert_allclose(norm.normalise_action(np.full(7, 2.0)), 1.0)
    obs = {
        "joint_angles": np.zeros((4, 7)),
        "ee_position": np.zeros((4, 3)),
        "ee_orientation": np.tile([0, 0, 0, 1.0], (4, 1)),
        "goal_position": np.zeros((4, 3)),
        "goal_orientation": np.tile([1.0, 0, 0, 0], (4, 1)),
    }
    assert norm.flatten(obs).shape == (4, 7 + 3 + 6 + 3 + 6)
    assert norm.flatten(obs, goal=False).shape == (4, 16)
    assert norm.flatten(obs, goal=True).shape == (4, 9)
    with pytest.raises(ValueError):
        norm.normalise("ee_position", np.zeros(4))
