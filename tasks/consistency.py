"""Cross-modal consistency of one aligned episode: the checks composed over its cameras.

Each camera frame was captured at ``step time - staleness``; the FK gripper marker is placed
at that instant (joints interpolated from the native stream), so a camera that is simply
stale is not mistaken for a bad extrinsic. Results are named ``<check>.<camera>``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from tasks.calibration import Calibration, CameraCalib, DepthCalib
from tasks.check_geometry import GeometryParams, depth_fk_check
from tasks.check_projection import (
    ProjectionParams,
    camera_poses,
    detect_marker,
    ee_projection_check,
    marker_points_in_camera,
    project_points,
)
from tasks.config import ConsistencyConfig
from tasks.episode import AlignedEpisode
from tasks.kinematics import RobotModel
from tasks.validate_timing import CheckResult
from tasks.vocab import Check

STAGE_VERSION = 1


@dataclass(frozen=True)
class ConsistencyResult:
    """Every consistency check of an episode, keyed ``<check>.<camera>``, and their metrics."""

    checks: dict[str, CheckResult]
    metrics: dict[str, Any]
    previews: dict[str, np.ndarray] = field(default_factory=dict)  # failed check -> (H, W, 3) RGB worst frame


def params(cfg: ConsistencyConfig) -> tuple[ProjectionParams, GeometryParams]:
    """The check functions' parameters from the ``consistency`` config."""
    return (
        ProjectionParams(
            max_median_error_frac=cfg.projection_max_median_frac,
            within_tol_frac=cfg.projection_within_tol_frac,
            min_visible_frames=cfg.projection_min_visible_frames,
            min_marker_pixels=cfg.marker_min_pixels,
        ),
        GeometryParams(
            max_depth_error_m=cfg.depth_max_error_m,
            depth_radius_px=cfg.depth_radius_px,
            min_depth_frames=cfg.depth_min_frames,
        ),
    )


def draw_preview(frame: np.ndarray, projected: np.ndarray, detected: np.ndarray | None) -> np.ndarray:
    """The frame with the FK marker projection (red ring) and the detected marker (green cross)."""
    img = np.ascontiguousarray(frame.copy())  # (H, W, 3) RGB
    r = max(2, frame.shape[0] // 32)
    if np.all(np.isfinite(projected)):
        cv2.circle(img, (int(round(projected[0])), int(round(projected[1]))), r, (255, 0, 0), 1, cv2.LINE_AA)
    if detected is not None:
        u, v = int(round(detected[0])), int(round(detected[1]))
        cv2.drawMarker(img, (u, v), (0, 255, 0), cv2.MARKER_CROSS, 2 * r, 1)
    return img


def frame_times_ns(aligned: AlignedEpisode, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Capture time of the frame chosen at each step, and which steps have a valid frame."""
    s = aligned.observations[name]
    return aligned.timestamps_ns - s.staleness_ns, s.valid  # (T,), (T,)


def joints_at(aligned: AlignedEpisode, t_ns: np.ndarray) -> np.ndarray:
    """Joint positions linearly interpolated from the native stream at arbitrary host times."""
    nat = aligned.native["joint_positions"]
    rel = (nat.timestamps_ns - nat.timestamps_ns[0]).astype(np.float64)  # (N,) keeps ns precision
    x = (t_ns - nat.timestamps_ns[0]).astype(np.float64)  # (F,)
    return np.stack([np.interp(x, rel, nat.data[:, j]) for j in range(nat.data.shape[1])], axis=1)  # (F, n)


def _marker(robot: RobotModel, q: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T_base_ee = robot.frame_poses(q)  # (F, 4, 4)
    return T_base_ee, T_base_ee[:, :3, :3] @ center + T_base_ee[:, :3, 3]  # (F, 4, 4), (F, 3)


def consistency_checks(
    aligned: AlignedEpisode,
    robot: RobotModel,
    calib: Calibration,
    *,
    projection: ProjectionParams,
    geometry: GeometryParams,
) -> ConsistencyResult:
    """Run the marker-projection and depth-vs-FK checks on every calibrated camera the episode has."""
    checks: dict[str, CheckResult] = {}
    metrics: dict[str, Any] = {}
    previews: dict[str, np.ndarray] = {}
    marker = calib.gripper_marker
    if marker is None or marker.type != "color":
        return ConsistencyResult(checks, {"skipped": "no color gripper_marker in the calibration"})
    center = np.asarray(marker.center_in_ee_frame, dtype=np.float64)
    radius = float((getattr(marker, "shape", None) or {}).get("sphere_radius_m", 0.0))
    for name, cam in calib.cameras.items():
        if not isinstance(cam, CameraCalib) or name not in aligned.observations:
            continue
        t_ns, valid = frame_times_ns(aligned, name)
        T_base_ee, marker_base = _marker(robot, joints_at(aligned, t_ns[valid]), center)
        fixed = cam.T_base_camera if cam.mount.value == "static" else cam.T_ee_camera
        T_base_cam = camera_poses(cam.mount, T_base_ee, np.asarray(fixed, dtype=np.float64))  # (F, 4, 4)
        result, m = ee_projection_check(
            aligned.observations[name].data[valid],
            marker_base,
            T_base_cam,
            np.asarray(cam.K),
            np.asarray(cam.dist),
            marker.hsv_low,
            marker.hsv_high,
            projection,
            camera=name,
            mount=cam.mount,
        )
        key = f"{Check.EE_PROJECTION.value}.{name}"
        checks[key], metrics[key] = result, m
        if not result.passed and m.get("worst_frame") is not None:
            w = int(m["worst_frame"])
            frame = aligned.observations[name].data[valid][w]
            uv = project_points(marker_points_in_camera(marker_base[w : w + 1], T_base_cam[w]), cam.K, cam.dist)[0]
            seen, _ = detect_marker(frame, marker.hsv_low, marker.hsv_high, min_pixels=projection.min_marker_pixels)
            previews[key] = draw_preview(frame, uv, seen)
    for name, dcal in calib.cameras.items():
        if not isinstance(dcal, DepthCalib) or name not in aligned.observations:
            continue
        cam = calib.cameras.get(dcal.aligned_to)
        if not isinstance(cam, CameraCalib) or cam.mount.value != "static":
            continue
        t_ns, valid = frame_times_ns(aligned, name)
        _, marker_base = _marker(robot, joints_at(aligned, t_ns[valid]), center)
        result, m = depth_fk_check(
            aligned.observations[name].data[valid],
            np.asarray(cam.K),
            np.asarray(cam.T_base_camera, dtype=np.float64),
            marker_base,
            geometry,
            surface_offset_m=radius,
        )
        checks[f"{Check.DEPTH_FK.value}.{name}"] = result
        metrics[f"{Check.DEPTH_FK.value}.{name}"] = m
    return ConsistencyResult(checks, metrics, previews)
