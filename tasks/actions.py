"""End-effector state and the two action spaces, from FK of the aligned joint stream."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tasks.episode import AlignedEpisode
from tasks.kinematics import KinematicsError, RobotModel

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


def state_and_actions(aligned: AlignedEpisode, robot: RobotModel, *, max_gripper_width: float) -> dict[str, np.ndarray]:
    """EE state by FK, the 7-D delta EE action and absolute joint targets, per control step.

    The gripper channel comes from ``gripper_cmd`` when it covers every step, else from the
    measured width; joint targets from ``joint_positions_cmd`` likewise, else the next
    measured position.

    Raises:
        KinematicsError: the joint stream's width does not match the URDF's arm.
    """
    q = aligned.observations["joint_positions"].data  # (T, n)
    if q.shape[1] != len(robot.arm_joints):
        raise KinematicsError(
            f"joint_positions has {q.shape[1]} columns but the URDF's arm has {len(robot.arm_joints)} joints "
            f"({', '.join(robot.arm_joints)}); add a 'names' attribute to the stream"
        )
    ee = robot.fk(q)  # (T, 7) xyzw
    cmd = aligned.actions.get("gripper_cmd")
    if cmd is not None and cmd.valid.all():
        grip = np.clip(cmd.data[:, 0], 0.0, 1.0)  # (T,) 0 open, 1 closed
    else:
        grip = gripper_closedness(aligned.observations["gripper_width"].data[:, 0], max_gripper_width)
    jcmd = aligned.actions.get("joint_positions_cmd")
    if jcmd is not None and jcmd.valid.all() and jcmd.data.shape[1] == q.shape[1]:
        action_joint = jcmd.data.astype(np.float64)  # (T, n) commanded targets
    else:
        action_joint = np.concatenate([q[1:], q[-1:]], axis=0)  # (T, n) next measured position
    return {"ee_pose": ee, "action": delta_ee_actions(ee, grip), "action_joint": action_joint}
