"""Camera and end-effector poses as 4 x 4 matrices, for the kinematic gaze (gaze_prep) and the
simulator's camera calibration (gaze_train.sim.calibrate), which must agree to the last bit."""

from __future__ import annotations

import numpy as np


def pose_matrix(position: np.ndarray, axis_angle: np.ndarray) -> np.ndarray:
    """`[n, 4, 4]` poses from positions and axis-angle rotations (Rodrigues)."""
    n = len(position)
    angle = np.linalg.norm(axis_angle, axis=1)
    axis = np.divide(axis_angle, angle[:, None], out=np.zeros_like(axis_angle), where=angle[:, None] > 1e-12)
    x, y, z = axis.T
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -z, y, -x
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = z, -y, x
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    pose = np.tile(np.eye(4), (n, 1, 1))
    pose[:, :3, :3] = np.eye(3) + s * skew + (1 - c) * skew @ skew
    pose[:, :3, 3] = position
    return pose
