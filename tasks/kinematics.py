"""Forward kinematics with Pinocchio from a rig's URDF (loaded once per URDF content hash)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

STAGE_VERSION = 1


class KinematicsError(ValueError):
    """A URDF / frame / joint mismatch; the message names both sides."""


@dataclass(frozen=True)
class RobotModel:
    """A Pinocchio model plus which configuration entries the joint stream drives."""

    model: pin.Model
    ee_frame: str
    ee_frame_id: int
    arm_joints: tuple[str, ...]  # joints the (n,) joint stream drives, in stream order
    arm_q_index: tuple[int, ...]  # their indices into q
    finger_q_index: tuple[int, ...]  # prismatic finger joints, set from gripper width / 2
    urdf_sha256: str

    def q_full(self, q_arm: np.ndarray, gripper_width: float = 0.0) -> np.ndarray:
        """Full configuration vector from arm joints and gripper width."""
        q = pin.neutral(self.model)  # (nq,)
        q[list(self.arm_q_index)] = q_arm
        if self.finger_q_index:
            q[list(self.finger_q_index)] = gripper_width / 2.0
        return q

    def frame_poses(
        self, q_arm: np.ndarray, frame: str | None = None, gripper_width: np.ndarray | None = None
    ) -> np.ndarray:
        """Pose of ``frame`` (default: the ee frame) in the base frame per row of ``q_arm``.

        Args:
            q_arm: (T, n) joint positions in stream order.
            frame: frame name; default the end-effector frame.
            gripper_width: (T,) finger opening, optional.

        Returns:
            (T, 4, 4) homogeneous transforms ``T_base_frame``.
        """
        fid = self.ee_frame_id if frame is None else self.frame_id(frame)
        data = self.model.createData()
        q_arm = np.atleast_2d(q_arm)
        out = np.empty((q_arm.shape[0], 4, 4))  # (T, 4, 4)
        for t, qa in enumerate(q_arm):
            w = 0.0 if gripper_width is None else float(gripper_width[t])
            pin.framesForwardKinematics(self.model, data, self.q_full(qa, w))
            out[t] = data.oMf[fid].homogeneous
        return out

    def fk(self, q_arm: np.ndarray) -> np.ndarray:
        """End-effector pose ``[x, y, z, qx, qy, qz, qw]`` per step, quaternion sign-continuous.

        Returns:
            (T, 7) float64, base frame, xyzw.
        """
        T = self.frame_poses(q_arm)  # (T, 4, 4)
        quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # (T, 4) xyzw
        return np.concatenate([T[:, :3, 3], continuous_quaternions(quat)], axis=1)

    def frame_id(self, frame: str) -> int:
        """Frame index by name, or a KinematicsError naming the URDF's frames."""
        if not self.model.existFrame(frame):
            names = sorted({f.name for f in self.model.frames})
            raise KinematicsError(f"frame '{frame}' is not in the URDF (frames: {', '.join(names)})")
        return int(self.model.getFrameId(frame))


def continuous_quaternions(quat: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions have a non-negative dot product (no jumps)."""
    # flipping step t-1 flips the sign of its dot with step t, so the signs needed are a running product
    flip = np.where(np.einsum("ij,ij->i", quat[1:], quat[:-1]) < 0, -1.0, 1.0)  # (T-1,)
    return quat * np.concatenate([[1.0], np.cumprod(flip)])[:, None]  # (T, 4)


@lru_cache(maxsize=16)
def _load(urdf_sha256: str, urdf_text: str, ee_frame: str, joint_names: tuple[str, ...] | None) -> RobotModel:
    model = pin.buildModelFromXML(urdf_text)
    revolute = [
        name
        for jid, name in enumerate(model.names)
        if jid > 0 and model.joints[jid].shortname() != "JointModelPZ" and "finger" not in name
    ]
    arm = tuple(joint_names) if joint_names else tuple(revolute)
    unknown = [j for j in arm if not model.existJointName(j)]
    if unknown:
        raise KinematicsError(f"joint names {unknown} are not in the URDF (its joints: {list(model.names)[1:]})")
    arm_idx = tuple(int(model.joints[model.getJointId(j)].idx_q) for j in arm)
    fingers = tuple(
        int(model.joints[jid].idx_q) for jid, name in enumerate(model.names) if jid > 0 and "finger" in name
    )
    if not model.existFrame(ee_frame):
        names = sorted({f.name for f in model.frames})
        raise KinematicsError(f"ee_frame '{ee_frame}' is not in the URDF (frames: {', '.join(names)})")
    return RobotModel(
        model=model,
        ee_frame=ee_frame,
        ee_frame_id=int(model.getFrameId(ee_frame)),
        arm_joints=arm,
        arm_q_index=arm_idx,
        finger_q_index=fingers,
        urdf_sha256=urdf_sha256,
    )


def load_robot(urdf: Path, ee_frame: str, joint_names: tuple[str, ...] | None = None) -> RobotModel:
    """Load a URDF (kinematics only, no meshes), cached by content hash."""
    text = urdf.read_bytes()
    return _load(hashlib.sha256(text).hexdigest(), text.decode("utf-8"), ee_frame, joint_names)


def pose_disagreement(fk_pose: np.ndarray, recorded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation angle (rad) between FK and a rig's own ee_pose stream, per step.

    A URDF or FK bug (wrong link, wrong tool frame, encoder offset) shows up here first.

    Returns:
        (T,) position error and (T,) angle in [0, pi].
    """
    pos = np.linalg.norm(fk_pose[:, :3] - recorded[:, :3], axis=1)  # (T,)
    rel = Rotation.from_quat(recorded[:, 3:7]) * Rotation.from_quat(fk_pose[:, 3:7]).inv()
    return pos, rel.magnitude()  # (T,), (T,)
