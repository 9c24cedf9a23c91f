"""End-effector state and the two action spaces, from FK of the aligned joint stream."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tasks.episode import AlignedEpisode
from tasks.kinematics import KinematicsError, RobotModel
from tasks.vocab import ActionSource, GripperPolarity

STAGE_VERSION = 2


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


def delta_to_target(ee_pose: np.ndarray, target_pose: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """7-D delta from each step's pose to a target pose (e.g. FK of the commanded joints).

    Same conventions as ``delta_ee_actions``: ``p_target - p`` and the rotation vector of
    ``R_target · R^T``, both in the base frame.

    Returns:
        (T, 7) float64.
    """
    out = np.empty((ee_pose.shape[0], 7))  # (T, 7)
    out[:, :3] = target_pose[:, :3] - ee_pose[:, :3]
    out[:, 3:6] = (Rotation.from_quat(target_pose[:, 3:7]) * Rotation.from_quat(ee_pose[:, 3:7]).inv()).as_rotvec()
    out[:, 6] = gripper
    return out


def integrate_delta_actions(first_pose: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Replay delta EE actions from a first pose: the inverse of ``delta_ee_actions``.

    Returns:
        (T, 7) poses ``[x, y, z, qx, qy, qz, qw]``; row t+1 = row t moved by action t.
    """
    T = actions.shape[0]
    pos = first_pose[:3] + np.concatenate([np.zeros((1, 3)), np.cumsum(actions[:-1, :3], axis=0)])  # (T, 3)
    rots = [Rotation.from_quat(first_pose[3:7])]
    for t in range(T - 1):
        rots.append(Rotation.from_rotvec(actions[t, 3:6]) * rots[-1])
    quat = np.stack([r.as_quat() for r in rots])  # (T, 4)
    return np.concatenate([pos, quat], axis=1)


def gripper_channel(closedness: np.ndarray, polarity: GripperPolarity) -> np.ndarray:
    """The action's gripper value in [0, 1] from closedness (0 open, 1 closed) and the declared polarity."""
    c = np.clip(closedness, 0.0, 1.0)  # (T,)
    return 1.0 - c if polarity == GripperPolarity.OPEN_IS_1 else c


def state_and_actions(
    aligned: AlignedEpisode,
    robot: RobotModel,
    *,
    max_gripper_width: float,
    source: ActionSource,
    polarity: GripperPolarity,
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """EE state by FK, the 7-D delta EE action and absolute joint targets, per control step.

    The gripper closedness comes from ``gripper_cmd`` when it covers every step, else from
    the measured width; joint targets from ``joint_positions_cmd`` likewise, else the next
    measured position. ``source=commanded`` takes the delta to FK of the commanded joints.

    Returns:
        Arrays (``ee_pose``, ``action``, ``action_joint``) and which sources were used.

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
    used: dict[str, str] = {}
    cmd = aligned.actions.get("gripper_cmd")
    if cmd is not None and cmd.valid.all():
        closed = cmd.data[:, 0]  # (T,) 0 open, 1 closed (contract)
        used["gripper"] = "gripper_cmd"
    else:
        closed = gripper_closedness(aligned.observations["gripper_width"].data[:, 0], max_gripper_width)
        used["gripper"] = "gripper_width"
    grip = gripper_channel(closed, polarity)  # (T,)
    jcmd = aligned.actions.get("joint_positions_cmd")
    has_cmd = jcmd is not None and bool(jcmd.valid.all()) and jcmd.data.shape[1] == q.shape[1]
    if has_cmd:
        action_joint = jcmd.data.astype(np.float64)  # (T, n) commanded targets
        used["action_joint"] = "joint_positions_cmd"
    else:
        action_joint = np.concatenate([q[1:], q[-1:]], axis=0)  # (T, n) next measured position
        used["action_joint"] = "next joint_positions"
    if source == ActionSource.COMMANDED and has_cmd:
        action = delta_to_target(ee, robot.fk(action_joint), grip)
        used["action"] = ActionSource.COMMANDED.value
    else:
        action = delta_ee_actions(ee, grip)
        used["action"] = ActionSource.MEASURED.value
    return {"ee_pose": ee, "action": action, "action_joint": action_joint}, used
