"""Rotations: the single-quaternion fast paths give the batched/numpy results bit for bit."""

from __future__ import annotations

import math

import numpy as np

from lssm_cli.config.rotations import quat_to_matrix, rotation_angle_deg


def _quats(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 4)) * rng.uniform(0.1, 3.0, size=(n, 1))


def test_one_quaternion_equals_the_batched_matrix():
    q = _quats(500)
    batched = quat_to_matrix(q)
    for i in range(len(q)):
        assert np.array_equal(quat_to_matrix(q[i]), batched[i])
    r = quat_to_matrix(q[0])
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)


def _angle_reference(q1, q2):
    m = quat_to_matrix(q1).T @ quat_to_matrix(q2)
    c = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    s = np.linalg.norm([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / 2.0
    return math.degrees(math.atan2(s, c))


def test_rotation_angle_equals_the_numpy_formula():
    rng = np.random.default_rng(1)
    q = _quats(500, seed=2)
    near = q + rng.normal(size=q.shape) * 10.0 ** rng.uniform(-9, 0, size=(len(q), 1))
    for a, b in zip(q, near):
        assert rotation_angle_deg(a, b) == _angle_reference(a, b)
    assert rotation_angle_deg(q[0], q[0]) == 0.0
    assert math.isclose(rotation_angle_deg([0, 0, 0, 1], [1, 0, 0, 0]), 180.0)
    assert math.isnan(rotation_angle_deg([0, 0, 0, np.nan], [0, 0, 0, 1]))
