"""End-effector state and the two action spaces, from FK of the aligned joint stream."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

STAGE_VERSION = 1


def delta_ee_actions(ee_pose: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """7-D delta end-effector action ``[dx, dy, dz, droll, dpitch, dyaw, gripper]`` per step.

    Translation is ``p[t+1] - p[t]`` in the base frame; rotation is the rotation vector of
    ``R[t+1] · R[t]^T`` (also in the base frame). The last step has no successor: zero motion.

    Args:
        ee_pose: (T, 7) ``[x, y, z, qx, qy, qz, qw]``.
        gripper: (T,) gripper channel in [0, 1].

    Returns:
        (T, 7) float64.
    """
    T = ee_pose.shape[0]
    out = np.zeros((T, 7))  # (T, 7)
    if T >= 2:
        out[:-1, :3] = ee_pose[1:, :3] - ee_pose[:-1, :3]
        rot = Rotation.from_quat(ee_pose[:, 3:7])
        out[:-1, 3:6] = (rot[1:] * rot[:-1].inv()).as_rotvec()
    out[:, 6] = gripper
    return out


def gripper_closedness(width: np.ndarray, max_width: float) -> np.ndarray:
    """Gripper channel from measured width: 0 = fully open, 1 = closed (the contract's gripper_cmd sense)."""
    return np.clip(1.0 - width / max_width, 0.0, 1.0)  # (T,)
