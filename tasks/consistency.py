"""Cross-modal consistency of one aligned episode: the checks composed over its cameras and sensors.

Each camera frame was captured at ``step time - staleness``; the FK gripper marker is placed
at that instant (joints interpolated from the native stream), so a camera that is simply
stale is not mistaken for a bad extrinsic. Results are named ``<check>.<camera>`` (or
``<check>`` for the force-torque check):

- ``ee_projection.<camera>``: FK marker projected vs the marker seen (every calibrated camera);
- ``joint_offset.<camera>``: the one joint offset that best explains the seen marker (static cameras);
- ``depth_fk.<depth>``: the depth surface where FK puts the marker;
- ``joint_ee_velocity.<depth>``: ``J(q) qd`` vs the seen marker's motion, back-projected with depth;
- ``force_contact_lag``: force onset vs the fingers' contact with the object (raw-rate force);
- ``camera_action_lag.<camera>``: the camera's motion vs the commanded motion, in s and whole steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from tasks.calibration import Calibration, CameraCalib, DepthCalib, MarkerCalib
from tasks.check_geometry import GeometryParams, depth_fk_check, joint_ee_velocity_check, marker_track_from_depth
from tasks.check_joint_offset import JointOffsetParams, joint_offset_check
from tasks.check_lag import (
    LagParams,
    camera_action_lag_check,
    estimate_lag,
    finger_contact_times,
    force_contact_lag_at_contacts,
    resample,
)
from tasks.check_projection import (
    ProjectionParams,
    camera_poses,
    detect_gripper_markers,
    ee_projection_check,
    marker_points_in_camera,
    project_points,
)
from tasks.config import ConsistencyConfig
from tasks.episode import AlignedEpisode
from tasks.kinematics import RobotModel
from tasks.validate_timing import CheckResult
from tasks.vocab import NS_PER_S, Check

STAGE_VERSION = 2

#: Consecutive distinct frames farther apart than this are not differenced into a velocity.
MAX_TRACK_GAP_S = 0.25


@dataclass(frozen=True)
class ConsistencyResult:
    """Every consistency check of an episode, keyed ``<check>.<camera>``, and their metrics."""

    checks: dict[str, CheckResult]
    metrics: dict[str, Any]
    previews: dict[str, np.ndarray] = field(default_factory=dict)  # failed check -> (H, W, 3) RGB worst frame


@dataclass(frozen=True)
class ConsistencyParams:
    """Every check's parameters."""

    projection: ProjectionParams
    geometry: GeometryParams
    lag: LagParams
    joint_offset: JointOffsetParams


def params(cfg: ConsistencyConfig) -> ConsistencyParams:
    """The check functions' parameters from the ``consistency`` config."""
    return ConsistencyParams(
        projection=ProjectionParams(
            max_median_error_frac=cfg.projection_max_median_frac,
            within_tol_frac=cfg.projection_within_tol_frac,
            min_visible_frames=cfg.projection_min_visible_frames,
            min_marker_pixels=cfg.marker_min_pixels,
        ),
        geometry=GeometryParams(
            max_velocity_rel_error=cfg.velocity_max_rel_error,
            min_speed_mps=cfg.velocity_min_speed_mps,
            max_depth_error_m=cfg.depth_max_error_m,
            depth_radius_px=cfg.depth_radius_px,
            min_depth_frames=cfg.depth_min_frames,
        ),
        lag=LagParams(
            force_lag_threshold_s=cfg.force_lag_max_s,
            camera_lag_threshold_s=cfg.camera_delay_max_s,
        ),
        joint_offset=JointOffsetParams(max_explained_frac=cfg.joint_offset_max_explained_frac),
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


def _interp(ts_ns: np.ndarray, data: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """(N, n) samples linearly interpolated at host times (``check_lag.resample`` per column), (F, n)."""
    return np.stack([resample(ts_ns, data[:, j], t_ns) for j in range(data.shape[1])], axis=1)


def joints_at(aligned: AlignedEpisode, t_ns: np.ndarray) -> np.ndarray:
    """Joint positions linearly interpolated from the native stream at arbitrary host times."""
    nat = aligned.native["joint_positions"]
    return _interp(nat.timestamps_ns, nat.data, t_ns)  # (F, n)


def _marker(robot: RobotModel, q: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T_base_ee = robot.frame_poses(q)  # (F, 4, 4)
    return T_base_ee, T_base_ee[:, :3, :3] @ center + T_base_ee[:, :3, 3]  # (F, 4, 4), (F, 3)


def distinct_frames(aligned: AlignedEpisode, name: str) -> np.ndarray:
    """Steps holding each camera frame once (the first step that chose it), for motion and tracks."""
    s = aligned.observations[name]
    steps = np.flatnonzero(s.valid)  # (V,)
    _, first = np.unique(s.source_index[steps], return_index=True)
    return steps[np.sort(first)]  # (F,)


def joint_velocities_at(aligned: AlignedEpisode, t_ns: np.ndarray) -> np.ndarray:
    """Joint velocities at arbitrary host times: the recorded stream, else differentiated positions."""
    nat = aligned.native.get("joint_velocities")
    if nat is None:
        pos = aligned.native["joint_positions"]
        rel = (pos.timestamps_ns - pos.timestamps_ns[0]).astype(np.float64) / NS_PER_S  # (N,)
        nat_data, nat_ns = np.gradient(pos.data, rel, axis=0), pos.timestamps_ns
    else:
        nat_data, nat_ns = nat.data, nat.timestamps_ns
    return _interp(nat_ns, nat_data, t_ns)  # (F, n)


def ee_speed(robot: RobotModel, q: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Speed of the ee frame origin along a joint trajectory, by central differences of FK, m/s (F,)."""
    p = robot.frame_poses(q)[:, :3, 3]  # (F, 3)
    t = (np.asarray(t_ns) - t_ns[0]).astype(np.float64) / NS_PER_S  # (F,)
    return np.linalg.norm(np.gradient(p, t, axis=0), axis=1) if len(t) > 1 else np.zeros(len(t))


#: Frames turned grey at a time by :func:`image_motion`: the float32 copy of a minute's 256 px
#: frames was 0.5 GB, the stage's peak.
MOTION_FRAMES = 32


def image_motion(frames: np.ndarray, t_ns: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean absolute grey-level change between consecutive frames, at the midpoint of their times.

    Made :data:`MOTION_FRAMES` frames at a time (each pair's value is its own: the same as over
    the whole stack at once).

    Args:
        frames: (N, H, W, 3) uint8 RGB.
        t_ns: (F,) int64 capture times of the frames compared.
        rows: (F,) the frames compared, in time order (default: all N in order).

    Returns:
        ``(mid_ns (F-1,), motion (F-1,))`` in grey levels per second (the change over each pair's time).
    """
    rows = np.arange(frames.shape[0]) if rows is None else np.asarray(rows)
    diffs = np.zeros(max(rows.shape[0] - 1, 0), np.float32)  # (F-1,) mean |grey change| per pair
    for s in range(0, diffs.shape[0], MOTION_FRAMES):
        grey = frames[rows[s : s + MOTION_FRAMES + 1]].astype(np.float32).mean(axis=3)  # (<=B+1, H, W)
        diffs[s : s + MOTION_FRAMES] = np.abs(np.diff(grey, axis=0)).mean(axis=(1, 2))
    dt = np.maximum(np.diff(t_ns).astype(np.float64), 1.0) / NS_PER_S  # (F-1,) frames are not evenly spaced
    motion = diffs / dt  # (F-1,) grey levels per second
    mid = t_ns[:-1] + (t_ns[1:] - t_ns[:-1]) // 2  # (F-1,)
    return mid, motion.astype(np.float64)


def _force_lag(
    aligned: AlignedEpisode, p: ConsistencyParams, grasp_close_ns: np.ndarray
) -> tuple[CheckResult, dict[str, Any]] | None:
    ft, width = aligned.native.get("force_torque"), aligned.native.get("gripper_width")
    if ft is None or width is None:
        return None
    contacts = finger_contact_times(width.timestamps_ns, width.data[:, 0], grasp_close_ns)  # (K,)
    return force_contact_lag_at_contacts(ft.timestamps_ns, ft.data[:, :3], contacts, p.lag)


def consistency_checks(
    aligned: AlignedEpisode,
    robot: RobotModel,
    calib: Calibration,
    p: ConsistencyParams,
    *,
    grasp_close_ns: np.ndarray,
) -> ConsistencyResult:
    """Run every consistency check the episode's streams and calibration allow.

    ``grasp_close_ns`` (K,) are the grasp events the kinematics stage found (``features/grasp_close_ns``).
    """
    checks: dict[str, CheckResult] = {}
    metrics: dict[str, Any] = {}
    previews: dict[str, np.ndarray] = {}

    force = _force_lag(aligned, p, np.asarray(grasp_close_ns, dtype=np.int64))
    if force is not None:
        checks[Check.FORCE_CONTACT_LAG.value], metrics[Check.FORCE_CONTACT_LAG.value] = force

    seen_by: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # static camera -> steps, seen, times
    views: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # camera -> frames, projected, seen
    marker = calib.gripper_marker
    if marker is None:
        metrics["skipped"] = "no gripper_marker in the calibration: marker checks not run"
        _camera_lags(aligned, robot, calib, None, seen_by, p, checks, metrics)
        return ConsistencyResult(checks, metrics, previews)
    center = np.asarray(marker.center_in_ee_frame, dtype=np.float64)
    radius = float((getattr(marker, "shape", None) or {}).get("sphere_radius_m", 0.0))
    for name, cam in calib.cameras.items():
        if isinstance(cam, CameraCalib) and name in aligned.observations:
            _marker_checks(aligned, robot, name, cam, marker, center, p, checks, metrics, views, seen_by)
    _camera_lags(aligned, robot, calib, center, seen_by, p, checks, metrics)
    for name, dcal in calib.cameras.items():
        cam = calib.cameras.get(dcal.aligned_to) if isinstance(dcal, DepthCalib) else None
        if isinstance(cam, CameraCalib) and cam.mount.value == "static" and name in aligned.observations:
            _depth_checks(aligned, robot, name, dcal.aligned_to, cam, center, radius, p, checks, metrics, seen_by)
    for key, result in checks.items():  # every failed check gets its camera's worst frame, FK marker drawn
        if result.passed:
            continue
        camera = _preview_camera(key, calib, views)
        if camera is not None:
            previews[key] = worst_frame_preview(*views[camera])
    return ConsistencyResult(checks, metrics, previews)


def _marker_checks(
    aligned: AlignedEpisode,
    robot: RobotModel,
    name: str,
    cam: CameraCalib,
    marker: MarkerCalib,
    center: np.ndarray,
    p: ConsistencyParams,
    checks: dict[str, CheckResult],
    metrics: dict[str, Any],
    views: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    seen_by: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> None:
    """``ee_projection.<camera>``, and for a static camera ``joint_offset.<camera>``; keeps what later checks reuse."""
    t_ns, valid = frame_times_ns(aligned, name)
    data = aligned.observations[name].data
    frames = data if valid.all() else data[valid]  # (F, H, W, 3); every step's frame valid: no copy of them
    q = joints_at(aligned, t_ns[valid])  # (F, n)
    T_base_ee, marker_base = _marker(robot, q, center)
    fixed = cam.T_base_camera if cam.mount.value == "static" else cam.T_ee_camera
    T_base_cam = camera_poses(cam.mount, T_base_ee, np.asarray(fixed, dtype=np.float64))  # (F, 4, 4)
    K, dist = np.asarray(cam.K), np.asarray(cam.dist)
    seen = detect_gripper_markers(frames, marker, min_pixels=p.projection.min_marker_pixels)
    key = f"{Check.EE_PROJECTION.value}.{name}"
    checks[key], metrics[key] = ee_projection_check(
        frames,
        marker_base,
        T_base_cam,
        K,
        dist,
        marker,
        p.projection,
        camera=name,
        mount=cam.mount,
        seen=seen,
    )
    views[name] = (frames, project_points(marker_points_in_camera(marker_base, T_base_cam), K, dist), seen)
    if cam.mount.value != "static":
        return
    steps = np.flatnonzero(valid)  # (F,) steps of the rows above
    once = np.isin(steps, distinct_frames(aligned, name))  # (F,) each frame once
    seen_by[name] = (steps[once], seen[once], t_ns[steps[once]])
    key = f"{Check.JOINT_OFFSET.value}.{name}"
    checks[key], metrics[key] = joint_offset_check(
        seen[once],
        q[once],
        joint_velocities_at(aligned, t_ns[steps[once]]),
        robot,
        center,
        np.asarray(cam.T_base_camera, dtype=np.float64),
        K,
        dist,
        frames.shape[1:3],
        p.joint_offset,
        camera=name,
    )


def _depth_checks(
    aligned: AlignedEpisode,
    robot: RobotModel,
    name: str,
    color: str,
    cam: CameraCalib,
    center: np.ndarray,
    radius: float,
    p: ConsistencyParams,
    checks: dict[str, CheckResult],
    metrics: dict[str, Any],
    seen_by: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> None:
    """``depth_fk.<depth>``, and ``joint_ee_velocity.<depth>`` when its colour camera tracked the marker."""
    t_ns, valid = frame_times_ns(aligned, name)
    _, marker_base = _marker(robot, joints_at(aligned, t_ns[valid]), center)
    K, T_cam = np.asarray(cam.K), np.asarray(cam.T_base_camera, dtype=np.float64)
    depth = aligned.observations[name].data
    key = f"{Check.DEPTH_FK.value}.{name}"
    checks[key], metrics[key] = depth_fk_check(
        depth, K, T_cam, marker_base, p.geometry, surface_offset_m=radius, rows=np.flatnonzero(valid)
    )
    if color in seen_by:
        source = f"{color} marker back-projected with {name}"
        key = f"{Check.JOINT_EE_VELOCITY.value}.{name}"
        checks[key], metrics[key] = _velocity_check(
            aligned, robot, seen_by[color], depth, K, T_cam, center, radius, p, source
        )


def _camera_lags(
    aligned: AlignedEpisode,
    robot: RobotModel,
    calib: Calibration,
    center: np.ndarray | None,
    seen_by: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    p: ConsistencyParams,
    checks: dict[str, CheckResult],
    metrics: dict[str, Any],
) -> None:
    """``camera_action_lag.<camera>`` for every colour camera, when the episode has joint commands.

    A static camera that sees the gripper marker is judged on the marker itself: its image speed
    against the image speed of the marker placed by FK of the *commanded* joints, the same quantity
    on both sides. Other cameras (the wrist camera, no marker) use their frame-difference motion
    against the commanded ee speed.
    """
    cmd = aligned.actions.get("joint_positions_cmd")
    if cmd is None:
        return
    steps = np.flatnonzero(cmd.valid)  # (T',)
    _, first = np.unique(cmd.source_index[steps], return_index=True)
    steps = steps[np.sort(first)]  # each command once
    cmd_ns = aligned.timestamps_ns[steps] - cmd.staleness_ns[steps]  # when each command was sent
    q_cmd = cmd.data[steps]  # (C, n)
    nat = aligned.native["joint_positions"]
    robot_lag = estimate_lag(
        cmd_ns, ee_speed(robot, q_cmd, cmd_ns), nat.timestamps_ns, ee_speed(robot, nat.data, nat.timestamps_ns), p.lag
    ).lag_s
    for name, cam in calib.cameras.items():
        if not isinstance(cam, CameraCalib) or name not in aligned.observations:
            continue
        if name in seen_by and center is not None:
            _, seen, t_ns = seen_by[name]
            T_ee = robot.frame_poses(q_cmd)  # (C, 4, 4)
            pts = marker_points_in_camera(T_ee[:, :3, :3] @ center + T_ee[:, :3, 3], np.asarray(cam.T_base_camera))
            cam_ns, cam_motion = image_speed(seen, t_ns)
            act_ns, act_motion = image_speed(project_points(pts, cam.K, cam.dist), cmd_ns)
        else:
            frame_steps = distinct_frames(aligned, name)
            if frame_steps.size < 3:
                continue
            t_ns, _ = frame_times_ns(aligned, name)
            cam_ns, cam_motion = image_motion(aligned.observations[name].data, t_ns[frame_steps], frame_steps)
            act_ns, act_motion = cmd_ns, ee_speed(robot, q_cmd, cmd_ns)
        key = f"{Check.CAMERA_ACTION_LAG.value}.{name}"
        checks[key], metrics[key] = camera_action_lag_check(
            cam_ns,
            cam_motion,
            act_ns,
            act_motion,
            p.lag,
            control_hz=aligned.control_hz,
            camera=name,
            robot_lag_s=robot_lag,
        )
        metrics[key]["signal"] = "marker image speed" if name in seen_by and center is not None else "frame difference"


def image_speed(uv: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed of a pixel track between consecutive samples, at their midpoints (NaN where a side is missing).

    Args:
        uv: (F, 2) pixel positions, NaN rows where not seen.
        t_ns: (F,) int64 times.

    Returns:
        ``(mid_ns (F-1,), speed (F-1,))`` in px/s.
    """
    dt = np.maximum(np.diff(t_ns).astype(np.float64), 1.0) / NS_PER_S  # (F-1,)
    speed = np.linalg.norm(np.diff(uv, axis=0), axis=1) / dt  # (F-1,)
    return t_ns[:-1] + (t_ns[1:] - t_ns[:-1]) // 2, speed


def _preview_camera(key: str, calib: Calibration, views: dict[str, Any]) -> str | None:
    """The colour camera a failed check is best shown on: its own, a depth camera's colour one, else any."""
    suffix = key.split(".", 1)[1] if "." in key else None
    if suffix in views:
        return suffix
    cam = calib.cameras.get(suffix) if suffix else None
    if isinstance(cam, DepthCalib) and cam.aligned_to in views:
        return cam.aligned_to
    ranked = sorted(views, key=lambda n: calib.cameras[n].mount.value != "static")  # static cameras first
    return ranked[0] if ranked else None


def worst_frame_preview(frames: np.ndarray, uv: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """The frame where the projected FK marker and the seen one are farthest apart, both drawn on it.

    Args:
        frames: (F, H, W, 3) uint8 RGB.
        uv: (F, 2) projected FK marker, NaN where not projectable.
        seen: (F, 2) detected marker, NaN where not seen.
    """
    err = np.linalg.norm(uv - seen, axis=1)  # (F,) NaN where either is missing
    if np.isfinite(err).any():
        w = int(np.nanargmax(err))
    else:
        w = frames.shape[0] // 2
    detected = seen[w] if np.isfinite(seen[w]).all() else None
    return draw_preview(frames[w], uv[w], detected)


def _velocity_check(
    aligned: AlignedEpisode,
    robot: RobotModel,
    frames: tuple[np.ndarray, np.ndarray, np.ndarray],
    depth: np.ndarray,
    K: np.ndarray,
    T_cam: np.ndarray,
    center: np.ndarray,
    radius: float,
    p: ConsistencyParams,
    source: str,
) -> tuple[CheckResult, dict[str, Any]]:
    """``J(q) qd`` at the marker vs the seen marker's motion between consecutive frames (depth back-projected)."""
    steps, seen, t_ns = frames  # (F,), (F, 2), (F,) distinct frames of the colour camera
    track = marker_track_from_depth(seen, depth, K, T_cam, p.geometry, surface_offset_m=radius, rows=steps)  # (F, 3)
    dt = np.diff(t_ns).astype(np.float64) / NS_PER_S  # (F-1,)
    v_obs = np.diff(track, axis=0) / np.where(dt > 0, dt, np.nan)[:, None]  # (F-1, 3) NaN where a side is missing
    v_obs[dt > MAX_TRACK_GAP_S] = np.nan
    mid = t_ns[:-1] + (t_ns[1:] - t_ns[:-1]) // 2  # (F-1,)
    q, qd = joints_at(aligned, mid), joint_velocities_at(aligned, mid)  # (F-1, n) each
    return joint_ee_velocity_check(robot, q, qd, v_obs, p.geometry, point_in_ee=center, source=source)
