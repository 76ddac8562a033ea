"""Rotations: quaternions in (x, y, z, w) order, rotation matrices, the 6D representation
of Zhou et al. (2019, thesis 3.5.1 and 3.6.2) and ZYX Euler angles (roll, pitch, yaw)."""

from __future__ import annotations

import math

import numpy as np


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order.

    The quaternion is normalised first, so unnormalised sensor readings are accepted.
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))  # np.linalg.norm's sum
    if q.ndim == 1:  # one quaternion: the same arithmetic on scalars, without moveaxis/stack
        return np.array(_matrix_entries(*q)).reshape(3, 3)
    m = np.stack(_matrix_entries(*np.moveaxis(q, -1, 0)), axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def _matrix_entries(x, y, z, w) -> list:
    """The rotation matrix of a unit quaternion, row by row."""
    return [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]


def matrix_to_rot6d(m: np.ndarray) -> np.ndarray:
    """6D representation (..., 6): first column then second column of ``m`` (..., 3, 3)."""
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from 6D vectors by Gram-Schmidt (Zhou et al., eq. 15)."""
    r6 = np.asarray(r6, dtype=np.float64)
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def quat_from_rpy(roll, pitch, yaw) -> np.ndarray:
    """Quaternions (..., 4) in (x, y, z, w) order of ZYX Euler angles, w >= 0."""
    cr, sr = np.cos(np.multiply(roll, 0.5)), np.sin(np.multiply(roll, 0.5))
    cp, sp = np.cos(np.multiply(pitch, 0.5)), np.sin(np.multiply(pitch, 0.5))
    cy, sy = np.cos(np.multiply(yaw, 0.5)), np.sin(np.multiply(yaw, 0.5))
    q = np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)
    return np.where(q[..., 3:] < 0.0, -q, q)


def yaw_of_quaternion(q) -> np.ndarray:
    """Yaw (rad) of quaternions (..., 4) in (x, y, z, w) order (ZYX Euler angles)."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions in (x, y, z, w) order."""
    x1, y1, z1, w1 = a
    x2, y2, z2, w2 = b
    return np.array([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ])


def quat_from_euler(angles: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of rotations about fixed x, then y, then z (``Rz Ry Rx``)."""
    out = np.array([0.0, 0.0, 0.0, 1.0])
    for axis, angle in enumerate(angles):
        q = np.zeros(4)
        q[axis] = math.sin(angle / 2.0)
        q[3] = math.cos(angle / 2.0)
        out = quat_mul(q, out)
    return out


def rotation_angle_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    """Geodesic angle (degrees) between the rotations of two (x, y, z, w) quaternions."""
    m = quat_to_matrix(q1).T @ quat_to_matrix(q2)
    c = (m.trace() - 1.0) / 2.0
    c = -1.0 if c < -1.0 else 1.0 if c > 1.0 else c  # np.clip's values (NaN kept)
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    s = math.sqrt(v.dot(v)) / 2.0  # np.linalg.norm of a vector
    return math.degrees(math.atan2(s, c))
