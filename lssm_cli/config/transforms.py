"""Stream transforms applied before normalisation.

The 6D rotation representation of Zhou et al. (2019), used for orientations in thesis
sections 3.5.1 and 3.6.2, is the first two columns of the rotation matrix: it is continuous,
unlike Euler angles or quaternions (where q and -q are the same rotation).

Poses (x, y, z, qx, qy, qz, qw), as a motion-capture system reports them, become the
position followed by the 6D rotation; ``pose_xyzw_to_body_pos_rot6d`` expresses the position
in the body's own frame, R^T p, as the thesis does for the drone's motion-capture position
(section 3.5.1: "mapped the drone's position from the tracking frame to the drone's frame",
so actions and positions share a frame of reference).
"""

from __future__ import annotations

import numpy as np

TRANSFORMS = ("quat_xyzw_to_rot6d", "quat_wxyz_to_rot6d", "pose_xyzw_to_pos_rot6d", "pose_xyzw_to_body_pos_rot6d")
"""Names accepted by ``SensorStream.transform``."""


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order.

    The quaternion is normalised first, so unnormalised sensor readings are accepted.
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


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


def quat_to_rot6d(q: np.ndarray, order: str = "xyzw") -> np.ndarray:
    """6D representation (..., 6) of quaternions (..., 4) given in ``order``."""
    q = np.asarray(q, dtype=np.float64)
    if order == "wxyz":
        q = q[..., [1, 2, 3, 0]]
    return matrix_to_rot6d(quat_to_matrix(q))


def pose_to_pos_rot6d(pose: np.ndarray, body_frame: bool = False) -> np.ndarray:
    """(..., 7) poses (position, quaternion xyzw) to (..., 9): position (R^T p with
    ``body_frame``) then the 6D rotation."""
    pose = np.asarray(pose, dtype=np.float64)
    m = quat_to_matrix(pose[..., 3:])
    p = pose[..., :3]
    if body_frame:
        p = np.einsum("...ji,...j->...i", m, p)
    return np.concatenate([p, matrix_to_rot6d(m)], axis=-1)


def output_dim(transform: str | None, dim: int) -> int:
    """Dimension of a stream of raw dimension ``dim`` after ``transform``."""
    if transform is None:
        return dim
    return 9 if transform.startswith("pose_") else 6


def input_dim(transform: str) -> int:
    """Raw dimension a transform expects."""
    return 7 if transform.startswith("pose_") else 4


def apply(transform: str | None, values: np.ndarray) -> np.ndarray:
    """Apply the named transform to raw stream values (..., dim)."""
    if transform is None:
        return np.asarray(values, dtype=np.float64)
    if transform == "quat_xyzw_to_rot6d":
        return quat_to_rot6d(values, "xyzw")
    if transform == "quat_wxyz_to_rot6d":
        return quat_to_rot6d(values, "wxyz")
    if transform == "pose_xyzw_to_pos_rot6d":
        return pose_to_pos_rot6d(values)
    if transform == "pose_xyzw_to_body_pos_rot6d":
        return pose_to_pos_rot6d(values, body_frame=True)
    raise ValueError(f"unknown transform {transform!r}; known: {', '.join(TRANSFORMS)}")
