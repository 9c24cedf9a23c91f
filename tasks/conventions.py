"""The machine-readable conventions manifest shipped with every export (``conventions.json``).

Peers leave quaternion order, rotation-delta definition and gripper polarity implicit, and
mixed datasets pay for it; this states them, generated from the same config the build used.
"""

from __future__ import annotations

from typing import Any

from tasks.config import PipelineConfig
from tasks.vocab import ActionSource, GripperPolarity

VERSION = 1
POSE_LAYOUT = ("x", "y", "z", "qx", "qy", "qz", "qw")
ACTION_LAYOUT = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def conventions(cfg: PipelineConfig) -> dict[str, Any]:
    """The manifest for a build with this configuration."""
    kin = cfg.kinematics
    polarity = "1 = open, 0 = closed" if kin.gripper_polarity == GripperPolarity.OPEN_IS_1 else "1 = closed, 0 = open"
    source = (
        "FK of the measured joint positions at consecutive control steps"
        if kin.action_source == ActionSource.MEASURED
        else "FK of the commanded joint target (joint_positions_cmd) at each step relative to the measured pose; "
        "episodes without a command use consecutive measured steps (the episode metadata says which)"
    )
    return {
        "conventions_version": VERSION,
        "units": {"length": "m", "angle": "rad", "force": "N", "torque": "N*m", "time": "s", "timestamps": "int64 ns"},
        "control_hz": cfg.alignment.control_hz,
        "quaternion_order": "xyzw",
        "frames": {
            "base": "robot base frame (the URDF root link)",
            "camera": "OpenCV: x right, y down, z forward",
            "force_torque": "sensor frame, zero-offset compensated",
            "transform_naming": "T_a_b is the pose of frame b expressed in frame a",
        },
        "state": {
            "key": "observation/state",
            "layout": list(POSE_LAYOUT),
            "meaning": "end-effector pose by forward kinematics (Pinocchio, the calibration's URDF and ee_frame) "
            "in the base frame; quaternion signs continuous along the episode",
        },
        "actions": {
            "action": {
                "kind": "delta",
                "space": "end_effector",
                "layout": list(ACTION_LAYOUT),
                "translation": "p[t+1] - p[t], base frame, m",
                "rotation": "rotation vector (axis * angle, rad) of R[t+1] · R[t]^T, base frame",
                "source": source,
                "last_step": "zero motion (no successor)",
                "gripper": {"index": 6, "kind": "absolute", "range": [0.0, 1.0], "polarity": polarity},
            },
            "action_joint": {
                "kind": "absolute",
                "space": "joint",
                "units": "rad",
                "source": "joint_positions_cmd when it covers the episode, else the next measured joint position",
            },
        },
        "images": {"channel_order": "RGB", "dtype": "uint8"},
        "depth": {"units": "m", "dtype": "float32", "hole": 0.0},
    }
