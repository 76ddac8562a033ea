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

from lssm_cli.config.rotations import matrix_to_rot6d, quat_to_matrix, rot6d_to_matrix  # noqa: F401  (re-exported)

TRANSFORMS = ("quat_xyzw_to_rot6d", "quat_wxyz_to_rot6d", "pose_xyzw_to_pos_rot6d", "pose_xyzw_to_body_pos_rot6d",
              "lidar24_wma_velocity")
"""Names accepted by ``SensorStream.transform``."""

WINDOW_TRANSFORMS = ("lidar24_wma_velocity",)
"""Transforms of a stream's whole window of measurements (..., n, dim) -> (..., features),
rather than of each measurement."""


def _lidar24_directions() -> np.ndarray:
    """(24, 3) body-frame rays of drone-sim's rangefinders: azimuths 0, 45, ..., 315 degrees
    from the nose in three rings at elevation 0, +45 and -45 degrees."""
    az = np.radians(np.arange(8) * 45.0)
    return np.concatenate([np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(8, np.sin(el))], 1)
                           for el in np.radians([0.0, 45.0, -45.0])])


LIDAR24_DIRECTIONS = _lidar24_directions()


def lidar_wma_velocity(window: np.ndarray, period: float, directions: np.ndarray = LIDAR24_DIRECTIONS) -> np.ndarray:
    """LiDARVel preprocessing (thesis 3.5.1) of the last n range readings (..., n, k), oldest
    first: the weighted moving average (weights 1..n, newest heaviest) of each range, then
    the body-frame Cartesian velocity (3) from their rates of change. A rate is the slope of
    the weighted least-squares line through the window (a backward difference over it);
    the velocity solves r_dot_j = -d_j . v over all rays in least squares, which averages
    rays pointing in the same or opposite directions. Returns (..., k + 3)."""
    r = np.asarray(window, dtype=np.float64)
    n = r.shape[-2]
    w = np.arange(1, n + 1, dtype=np.float64)
    wma = np.einsum("i,...ik->...k", w, r) / w.sum()
    if n < 2:
        return np.concatenate([wma, np.zeros(wma.shape[:-1] + (3,))], -1)
    t = (np.arange(n) - (n - 1)) * period
    tc = t - (w * t).sum() / w.sum()
    rates = np.einsum("i,...ik->...k", w * tc, r) / (w * tc * tc).sum()
    v = -rates @ np.linalg.pinv(directions).T
    return np.concatenate([wma, v], -1)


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
    if transform == "lidar24_wma_velocity":
        return 24 + 3
    return 9 if transform.startswith("pose_") else 6


def input_dim(transform: str) -> int:
    """Raw dimension a transform expects."""
    if transform == "lidar24_wma_velocity":
        return 24
    return 7 if transform.startswith("pose_") else 4


def apply(transform: str | None, values: np.ndarray, period: float = 0.0) -> np.ndarray:
    """Apply the named transform to raw stream values (..., dim), or to a window
    (..., n, dim) for the ``WINDOW_TRANSFORMS`` (``period``: seconds between its readings)."""
    if transform == "lidar24_wma_velocity":
        return lidar_wma_velocity(values, period)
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
