"""The simulated rigs: cameras, clocks, sensors, and the calibration file each one ships.

Rigs are fixed (not seeded) so a calibration file is the same whatever the seed: only
episodes vary. Each rig differs the way real rigs do: camera pose and intrinsics, image
encoding and channel order, clock offsets of the camera's own clock, sensor latency,
force-torque zero offset, table surface, operators.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tasks.atomic import write_bytes_atomic
from tasks.calibration import CalibrationFile, load_calibration
from tasks.vocab import ColorOrder, Encoding, Mount

URDF = "robots/panda/panda.urdf"  # relative to conf/ (contract 1.2 fallback)
EE_FRAME = "panda_hand_tcp"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
CALIBRATION_ID = "2026-12-01"
VALID_FROM = datetime(2026, 12, 1, tzinfo=UTC)
FIRST_DAY = datetime(2026, 12, 1, tzinfo=UTC)

# Magenta paint on the hand, OpenCV 8-bit HSV: H 0-179, S and V 0-255.
MARKER_RGB = (235.0, 20.0, 190.0)  # R > B: a channel swap would be visible, yet both orders stay in range
MARKER_HSV_LOW = (140, 120, 40)
MARKER_HSV_HIGH = (160, 255, 255)
MARKER_CENTER_IN_EE = (0.0, 0.0, -0.07)  # the painted ball sits on the hand, 7 cm above the TCP
MARKER_RADIUS = 0.035

FT_RANGE = (150.0, 150.0, 250.0, 10.0, 10.0, 10.0)
DEPTH_SCALE = 0.001
DEPTH_MAX_RANGE_M = 4.5


@dataclass(frozen=True)
class CameraSpec:
    """One color camera of a rig (size is relative to the simulation's image_size)."""

    name: str
    scale: float  # image side = round(image_size * scale)
    fov_deg: float  # horizontal field of view of the pinhole model
    principal_offset: tuple[float, float]  # (du, dv) pixels at 96 px, scaled with size
    mount: Mount
    eye: tuple[float, float, float]  # static: camera centre in base; wrist: in ee frame
    target: tuple[float, float, float]  # point the optical axis goes through (same frame)
    clock_offset_ns: int  # host = device + offset; 0 and no device stamps = host-stamped
    device_clock: bool
    latency_ms: tuple[float, float]  # host receive minus capture, per-episode base range
    # Host-stamped cameras are timed by their receive time, so their latency must stay small
    # and steady or they drift out of step with the other streams.
    encoding: Encoding
    color_order: ColorOrder


@dataclass(frozen=True)
class RigSpec:
    """A recording station: robot, cameras, force-torque sensor and its surroundings."""

    rig_id: str
    letter: str
    primary: CameraSpec
    wrist: CameraSpec | None
    wrist_day_parity: int  # wrist camera plugged in on days whose index has this parity
    has_depth: bool
    depth_hole_fraction: float
    ft_zero_offset: tuple[float, float, float, float, float, float]
    operators: tuple[str, ...]
    table_colors: tuple[tuple[float, float, float], tuple[float, float, float]]
    checker_m: float
    tint: tuple[float, float, float]  # white balance of the primary camera
    start_hour: int


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """OpenCV camera pose (x right, y down, z forward) at ``eye`` looking at ``target``.

    Returns:
        (4, 4) float64 ``T_frame_camera`` in the frame ``eye``/``target``/``up`` are given in.
    """
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)  # (4, 4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def camera_pose(cam: CameraSpec) -> np.ndarray:
    """``T_base_camera`` (static) or ``T_ee_camera`` (wrist) of a camera spec, (4, 4)."""
    # A wrist camera looks along the ee's +z (out of the gripper): its "up" is the hand's -x.
    up = np.array([0.0, 0.0, 1.0]) if cam.mount == Mount.STATIC else np.array([-1.0, 0.0, 0.0])
    return look_at(np.array(cam.eye), np.array(cam.target), up)


def intrinsics(cam: CameraSpec, image_size: int) -> tuple[np.ndarray, int]:
    """Pinhole K for this camera at the simulation's image size, and the image side.

    Returns:
        (K (3, 3) float64, side in pixels).
    """
    side = max(8, int(round(image_size * cam.scale)))
    f = (side / 2.0) / np.tan(np.radians(cam.fov_deg) / 2.0)
    s = side / 96.0
    cx = (side - 1) / 2.0 + cam.principal_offset[0] * s
    cy = (side - 1) / 2.0 + cam.principal_offset[1] * s
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])  # (3, 3)
    return np.round(K, 6), side


def _primary(
    eye: tuple[float, float, float],
    offset_ns: int,
    enc: Encoding,
    order: ColorOrder,
    pp: tuple[float, float],
    fov: float,
    device_clock: bool = True,
) -> CameraSpec:
    return CameraSpec(
        name="rgb_primary",
        scale=1.0,
        fov_deg=fov,
        principal_offset=pp,
        mount=Mount.STATIC,
        eye=eye,
        target=(0.48, 0.0, 0.12),
        clock_offset_ns=offset_ns,
        device_clock=device_clock,
        latency_ms=(8.0, 28.0),
        encoding=enc,
        color_order=order,
    )


def _wrist(offset_ns: int, device_clock: bool) -> CameraSpec:
    # Behind the hand (ee +x), above the fingertips, looking down past the fingers.
    return CameraSpec(
        name="rgb_wrist",
        scale=0.5,
        fov_deg=80.0,
        principal_offset=(0.3, -0.4),
        mount=Mount.WRIST,
        eye=(0.085, 0.0, -0.06),
        target=(0.0, 0.0, 0.05),
        clock_offset_ns=offset_ns,
        device_clock=device_clock,
        latency_ms=(3.0, 6.0),
        encoding=Encoding.JPEG,
        color_order=ColorOrder.RGB,
    )


RIGS: tuple[RigSpec, ...] = (
    RigSpec(
        rig_id="rig-a",
        letter="a",
        # OpenCV rig: raw BGR; the RGB-D camera's PTP clock runs on TAI (37 s ahead of UTC).
        primary=_primary((1.32, 0.46, 0.80), -37_000_412_000, Encoding.RAW, ColorOrder.BGR, (0.6, -0.9), 58.0),
        wrist=_wrist(1_795_650_000_000_000_000, True),  # wrist camera stamps with its boot clock
        wrist_day_parity=0,
        has_depth=True,
        depth_hole_fraction=0.025,
        ft_zero_offset=(2.12, -1.37, -11.84, 0.118, -0.031, 0.024),
        operators=("op-1", "op-2"),
        table_colors=((206.0, 208.0, 212.0), (150.0, 168.0, 196.0)),
        checker_m=0.10,
        tint=(1.02, 1.0, 0.97),
        start_hour=9,
    ),
    RigSpec(
        rig_id="rig-b",
        letter="b",
        primary=_primary((1.18, -0.58, 0.86), 2_718_281_828, Encoding.PNG, ColorOrder.RGB, (-0.8, 0.5), 62.0),
        wrist=_wrist(0, False),  # host-stamped USB wrist camera
        wrist_day_parity=1,
        has_depth=True,
        depth_hole_fraction=0.035,
        ft_zero_offset=(-0.84, 2.41, -9.63, -0.052, 0.087, -0.011),
        operators=("op-3", "op-4"),
        table_colors=((168.0, 132.0, 92.0), (146.0, 112.0, 76.0)),
        checker_m=0.15,
        tint=(0.98, 1.0, 1.04),
        start_hour=10,
    ),
    RigSpec(
        rig_id="rig-c",
        letter="c",
        # A plain webcam: host timestamps only, no depth, no wrist camera.
        primary=_primary((1.42, 0.04, 0.80), 0, Encoding.RAW, ColorOrder.RGB, (0.2, 0.3), 60.0, False),
        wrist=None,
        wrist_day_parity=0,
        has_depth=False,
        depth_hole_fraction=0.0,
        ft_zero_offset=(0.47, 0.36, -14.02, 0.009, 0.142, 0.037),
        operators=("op-5",),
        table_colors=((92.0, 96.0, 100.0), (78.0, 82.0, 86.0)),
        checker_m=0.05,
        tint=(1.0, 1.0, 1.0),
        start_hour=13,
    ),
)


def _mat(T: np.ndarray) -> list[list[float]]:
    return [[round(float(v), 10) for v in row] for row in T]


def calibration_dict(rig: RigSpec, image_size: int) -> dict[str, Any]:
    """The contract 1.2 calibration of a rig, as the YAML mapping written to disk."""
    cameras: dict[str, Any] = {}
    for cam in (rig.primary, rig.wrist):
        if cam is None:
            continue
        K, side = intrinsics(cam, image_size)
        pose_key = "T_base_camera" if cam.mount == Mount.STATIC else "T_ee_camera"
        cameras[cam.name] = {
            "width": side,
            "height": side,
            "K": _mat(K),
            "dist": [0.0] * 5,
            "mount": cam.mount.value,
            pose_key: _mat(camera_pose(cam)),
            "clock_offset_ns": int(cam.clock_offset_ns),
        }
    if rig.has_depth:
        cameras["depth_primary"] = {
            "aligned_to": "rgb_primary",
            "depth_scale": DEPTH_SCALE,
            "clock_offset_ns": int(rig.primary.clock_offset_ns),
        }
    return {
        "rig_id": rig.rig_id,
        "calibration_id": CALIBRATION_ID,
        "valid_from": VALID_FROM.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "revision": 1,
        "robot": {"urdf": URDF, "ee_frame": EE_FRAME},
        "cameras": cameras,
        "force_torque": {
            "zero_offset": list(rig.ft_zero_offset),
            "range": list(FT_RANGE),
            "T_flange_sensor": _mat(np.eye(4)),
            "clock_offset_ns": 0,
        },
        "gripper_marker": {
            "type": "color",
            "hsv_low": list(MARKER_HSV_LOW),
            "hsv_high": list(MARKER_HSV_HIGH),
            "hsv_scale": "opencv_uint8 (H 0-179, S 0-255, V 0-255)",
            "shape": {"sphere_radius_m": MARKER_RADIUS},
            "center_in_ee_frame": list(MARKER_CENTER_IN_EE),
        },
    }


def write_calibration(calib_root: Path, rig: RigSpec, image_size: int) -> CalibrationFile:
    """Write ``<calib_root>/<rig_id>/<calibration_id>.yaml`` and load it back through the model."""
    path = calib_root / rig.rig_id / f"{CALIBRATION_ID}.yaml"
    text = "# Simulated rig calibration (databuild tasks.simulate), contract 1.2\n"
    text += yaml.safe_dump(calibration_dict(rig, image_size), sort_keys=False, default_flow_style=None, width=110)
    write_bytes_atomic(path, text.encode("utf-8"))
    return load_calibration(path)  # raises CalibrationError if the contract model rejects it
