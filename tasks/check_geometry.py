"""Geometric consistency checks: joint velocities against ee motion, depth against forward kinematics.

Both checks compare the robot model (URDF + joint encoders) with an independent sensor, so
they catch what a per-stream check cannot: a wrong URDF or tool frame, a joint-encoder
offset, a wrong ``T_base_camera`` or depth scale. Both only FLAG: the review queue decides.

Conventions (contract): SI units, base frame unless named, camera frames OpenCV (x right,
y down, z forward), ``T_a_b`` is the pose of frame b in frame a, depth in metres with 0 a hole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from tasks.kinematics import RobotModel
from tasks.validate_timing import CheckResult, fmt
from tasks.vocab import Check, Severity

STAGE_VERSION = 1

#: Fewest usable steps the velocity check needs before it says anything.
MIN_VELOCITY_STEPS = 5
#: Surface points farther than this (beyond ``surface_offset_m``) from the FK point may be missed by the
#: cropped cloud; any distance this large fails the check anyway.
DEPTH_SEARCH_M = 0.1
#: Depth values beyond this are treated as no return by Open3D (``depth_trunc``).
DEPTH_TRUNC_M = 1.0e6


@dataclass(frozen=True)
class GeometryParams:
    """Limits of the geometry checks.

    Attributes:
        max_velocity_rel_error: Largest ``|gain - 1|``, the gain being the least-squares fit of the observed
            velocity as ``gain * J qd`` over the moving steps (noise averages out of it; a scale, units
            or link-length error does not).
        min_speed_mps: Steps where ``J qd`` is slower than this are left out.
        max_depth_error_m: Median distance allowed between the FK point and the depth surface.
        depth_radius_px: Half-size of the pixel neighbourhood that must mostly hold depth for a frame to count.
        min_depth_frames: Fewest usable frames the depth check needs before it says anything.
    """

    max_velocity_rel_error: float = 0.25
    min_speed_mps: float = 0.05
    max_depth_error_m: float = 0.02
    depth_radius_px: int = 2
    min_depth_frames: int = 5


def ee_velocity_from_joints(robot: RobotModel, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """End-effector spatial velocity from joint positions and velocities (fingers held still).

    Args:
        robot: The loaded model.
        q: (T, n) joint positions in stream order, rad.
        qd: (T, n) joint velocities in stream order, rad/s.

    Returns:
        (T, 6) ``[v, w]``: linear velocity of the ee frame origin and angular velocity, both in base axes.
    """
    model = robot.model
    data = model.createData()
    q = np.atleast_2d(np.asarray(q, dtype=float))  # (T, n)
    qd = np.atleast_2d(np.asarray(qd, dtype=float))  # (T, n)
    if q.shape != qd.shape or q.shape[1] != len(robot.arm_joints):
        raise ValueError(f"q {q.shape} and qd {qd.shape} must both be (T, {len(robot.arm_joints)})")
    v_index = [int(model.joints[model.getJointId(j)].idx_v) for j in robot.arm_joints]
    out = np.empty((q.shape[0], 6))  # (T, 6)
    qd_full = np.zeros(model.nv)  # (nv,)
    for t in range(q.shape[0]):
        J = pin.computeFrameJacobian(
            model, data, robot.q_full(q[t], 0.0), robot.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )  # (6, nv)
        qd_full[v_index] = qd[t]
        out[t] = J @ qd_full
    return out


def joint_ee_velocity_check(
    robot: RobotModel,
    q: np.ndarray,
    qd: np.ndarray,
    observed_linear_velocity: np.ndarray,
    params: GeometryParams,
    *,
    point_in_ee: np.ndarray | None = None,
    source: str = "observed",
) -> tuple[CheckResult, dict[str, Any]]:
    """Compare ``J(q) qd`` with an independently observed ee linear velocity.

    Args:
        robot: The loaded model.
        q: (T, n) joint positions, rad.
        qd: (T, n) joint velocities, rad/s.
        observed_linear_velocity: (T, 3) ee linear velocity in the base frame, m/s (e.g. the rig's own
            ee stream, or a tracked marker differentiated); NaN rows are skipped.
        params: Limits.
        point_in_ee: (3,) compare the velocity of this point fixed to the ee (e.g. the marker centre),
            ``v + w x (R p)``, instead of the ee frame origin's.
        source: What observed the velocity, for the detail.

    Returns:
        The check result (value: ``|gain - 1|``) and JSON-able metrics: ``gain``, ``cosine`` (of the
        stacked velocities), per-step relative error median and p90, steps used.
    """
    v_obs = np.asarray(observed_linear_velocity, dtype=float)  # (T, 3)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if v_obs.shape != (q.shape[0], 3):
        raise ValueError(f"observed_linear_velocity {v_obs.shape} must be ({q.shape[0]}, 3)")
    twist = ee_velocity_from_joints(robot, q, qd)  # (T, 6)
    v_j = twist[:, :3]  # (T, 3)
    if point_in_ee is not None:
        R = robot.frame_poses(q)[:, :3, :3]  # (T, 3, 3)
        v_j = v_j + np.cross(twist[:, 3:], R @ np.asarray(point_in_ee, dtype=float))  # (T, 3)
    model_speed = np.linalg.norm(v_j, axis=1)  # (T,) selecting on it keeps observation noise out of the choice
    finite = np.isfinite(v_j).all(axis=1) & np.isfinite(v_obs).all(axis=1)
    usable = finite & (model_speed >= params.min_speed_mps)
    n = int(usable.sum())
    metrics: dict[str, Any] = {
        "source": source,
        "steps_total": int(q.shape[0]),
        "steps_used": n,
        "gain": None,
        "cosine": None,
        "median_step_rel_error": None,
        "p90_step_rel_error": None,
    }
    name, sev, thr = Check.JOINT_EE_VELOCITY, Severity.FLAG, params.max_velocity_rel_error
    if n < MIN_VELOCITY_STEPS:
        detail = (
            f"{source}: not run: {n} steps with J(q) qd speed >= {fmt(params.min_speed_mps)} m/s "
            f"(needs {MIN_VELOCITY_STEPS})"
        )
        return CheckResult(name, True, None, thr, sev, detail), metrics
    vj, vo = v_j[usable], v_obs[usable]  # (n, 3) each
    gain = float(np.sum(vj * vo) / np.sum(vj * vj))  # least-squares v_obs ~ gain * J qd
    cosine = float(np.sum(vj * vo) / np.sqrt(np.sum(vj * vj) * np.sum(vo * vo)))
    rel = np.linalg.norm(vj - vo, axis=1) / np.maximum(np.linalg.norm(vo, axis=1), 1e-12)  # (n,)
    value = abs(gain - 1.0)
    metrics.update(
        gain=gain,
        cosine=cosine,
        median_step_rel_error=float(np.median(rel)),
        p90_step_rel_error=float(np.percentile(rel, 90)),
    )
    passed = value <= thr
    detail = (
        f"{source}: the observed motion is {fmt(gain)} x J(q) qd (least squares over {n}/{q.shape[0]} moving "
        f"steps; relative error {fmt(value)}, direction cosine {fmt(cosine)}, per-step median error "
        f"{fmt(metrics['median_step_rel_error'])})"
    )
    if not passed:
        detail += (
            "; J(q) qd disagrees with the observed ee velocity: check the URDF / ee frame (FK bug), "
            "joint-encoder offsets or the joint-velocity units"
        )
    return CheckResult(name, passed, value, thr, sev, detail), metrics


def project_point(K: np.ndarray, p_cam: np.ndarray) -> tuple[float, float] | None:
    """Pixel ``(u, v)`` of a camera-frame point (OpenCV pinhole, no distortion), None when behind the camera."""
    if not np.isfinite(p_cam).all() or p_cam[2] <= 0:
        return None
    return (K[0, 0] * p_cam[0] / p_cam[2] + K[0, 2], K[1, 1] * p_cam[1] / p_cam[2] + K[1, 2])


def depth_at_projection(
    depth: np.ndarray,
    K: np.ndarray,
    p_cam: np.ndarray,
    params: GeometryParams,
    surface_offset_m: float = 0.0,
) -> tuple[float | None, str]:
    """Distance from a camera-frame point to the nearest depth-surface point, minus the surface offset.

    The depth image is cropped to the pixels where a surface point within ``DEPTH_SEARCH_M`` (plus the
    offset) of the point could appear, back-projected with Open3D, and queried with a KD-tree. The
    nearest-neighbour distance is robust to a pixel or two of depth/rgb misalignment; it is quantised
    by the pixel footprint (at most half a pixel diagonal, ``0.71 z / f``).

    Args:
        depth: (H, W) float32 depth in metres, 0 (or non-finite) = hole.
        K: (3, 3) intrinsics.
        p_cam: (3,) the point in the camera frame.
        params: ``depth_radius_px`` sets the neighbourhood that must be at least half valid.
        surface_offset_m: How far in front of the point the seen surface is (e.g. a marker sphere's radius).

    Returns:
        ``(|distance - offset|, "ok")``, or ``(None, reason)`` with reason ``"outside"`` or ``"hole"``.
    """
    H, W = depth.shape
    uv = project_point(K, p_cam)
    if uv is None:
        return None, "outside"
    u, v = round(uv[0]), round(uv[1])
    if not (0 <= u < W and 0 <= v < H):
        return None, "outside"
    r = params.depth_radius_px
    patch = depth[max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1]  # (<=2r+1, <=2r+1)
    if np.count_nonzero(np.isfinite(patch) & (patch > 0)) * 2 < patch.size:
        return None, "hole"
    reach = surface_offset_m + DEPTH_SEARCH_M
    z = float(p_cam[2])
    f = max(K[0, 0], K[1, 1])
    half = max(H, W) if z - reach <= 0.05 else max(r, math.ceil(f * reach / (z - reach)))
    u0, v0 = max(u - half, 0), max(v - half, 0)
    crop = np.ascontiguousarray(depth[v0 : v + half + 1, u0 : u + half + 1], dtype=np.float32)  # (h, w)
    crop[~np.isfinite(crop) | (crop < 0)] = 0.0
    h, w = crop.shape
    import open3d as o3d  # here, not at the top: 160 MB the build process (which never runs this) does not need

    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2] - u0, K[1, 2] - v0)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(crop), intrinsic, depth_scale=1.0, depth_trunc=DEPTH_TRUNC_M
    )
    _, _, d2 = o3d.geometry.KDTreeFlann(cloud).search_knn_vector_3d(np.asarray(p_cam, dtype=float), 1)
    return abs(math.sqrt(d2[0]) - surface_offset_m), "ok"


def marker_track_from_depth(
    seen_uv: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    T_base_camera: np.ndarray,
    params: GeometryParams,
    *,
    surface_offset_m: float = 0.0,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """The seen marker's centre in the base frame, from its pixel and the depth there (no FK involved).

    The depth at the marker is the median of the valid pixels within ``depth_radius_px`` (at least
    half of them must be valid); the seen surface is ``surface_offset_m`` in front of the centre
    along the ray (a marker sphere's radius). Pinhole back-projection with ``K``.

    Args:
        seen_uv: (F, 2) marker centroids in pixels, NaN where not seen.
        depth: (N, H, W) depth aligned to that camera, m, 0 = hole.
        K: (3, 3) intrinsics.
        T_base_camera: (4, 4) camera pose.
        params: ``depth_radius_px``.
        surface_offset_m: Marker radius.
        rows: (F,) the depth frame of each centroid (default: frame t for centroid t; no copy of
            the frames is made either way).

    Returns:
        (F, 3) base-frame points, NaN rows where the marker or its depth is missing.
    """
    seen = np.asarray(seen_uv, dtype=float)  # (F, 2)
    K = np.asarray(K, dtype=float)
    out = np.full((seen.shape[0], 3), np.nan)  # (F, 3)
    H, W = depth.shape[1:3]
    r = params.depth_radius_px
    Kinv = np.linalg.inv(K)
    for t in range(seen.shape[0]):
        if not np.isfinite(seen[t]).all():
            continue
        u, v = round(seen[t, 0]), round(seen[t, 1])
        if not (0 <= u < W and 0 <= v < H):
            continue
        patch = depth[t if rows is None else rows[t], max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1]
        good = patch[np.isfinite(patch) & (patch > 0)]
        if good.size * 2 < patch.size:
            continue
        ray = Kinv @ np.array([seen[t, 0], seen[t, 1], 1.0])  # (3,) z = 1
        p_surface = float(np.median(good)) * ray
        out[t] = p_surface + surface_offset_m * ray / np.linalg.norm(ray)
    T = np.asarray(T_base_camera, dtype=float)
    return out @ T[:3, :3].T + T[:3, 3]  # (F, 3) NaN rows stay NaN


def depth_fk_check(
    depth: np.ndarray,
    K: np.ndarray,
    T_base_camera: np.ndarray,
    gripper_points_base: np.ndarray,
    params: GeometryParams,
    *,
    surface_offset_m: float = 0.0,
    rows: np.ndarray | None = None,
) -> tuple[CheckResult, dict[str, Any]]:
    """Check that the depth camera sees a surface where forward kinematics puts the gripper.

    Args:
        depth: (T, H, W) float32 depth aligned to the camera, metres, 0 = hole.
        K: (3, 3) intrinsics of that camera.
        T_base_camera: (4, 4) pose of the camera in the base frame.
        gripper_points_base: (T, 3) FK gripper (marker) point per frame, base frame; NaN rows are skipped.
        params: Limits.
        surface_offset_m: The seen surface is this far in front of the FK point (a marker sphere's radius).
        rows: (T,) the frames of ``depth`` the points are for (default: all of them, in order; no
            copy of the frames is made either way).

    Returns:
        The check result (value: median distance in m over usable frames) and JSON-able metrics.
    """
    depth = np.asarray(depth)
    rows = np.arange(depth.shape[0] if depth.ndim else 0) if rows is None else np.asarray(rows)  # (T,)
    pts = np.asarray(gripper_points_base, dtype=float)  # (T, 3)
    K = np.asarray(K, dtype=float)
    if depth.ndim != 3 or pts.shape != (rows.shape[0], 3):
        raise ValueError(f"depth {depth.shape} must be (T, H, W) and gripper points {pts.shape} (T, 3)")
    T_cam_base = np.linalg.inv(np.asarray(T_base_camera, dtype=float))  # (4, 4)
    p_cam = pts @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]  # (T, 3)
    errors: list[float] = []
    skipped = {"outside": 0, "hole": 0}
    for t in range(rows.shape[0]):
        err, why = depth_at_projection(depth[rows[t]], K, p_cam[t], params, surface_offset_m)
        if err is None:
            skipped[why] += 1
        else:
            errors.append(err)
    n = len(errors)
    metrics: dict[str, Any] = {
        "frames_total": int(rows.shape[0]),
        "frames_used": n,
        "frames_skipped_outside": skipped["outside"],
        "frames_skipped_hole": skipped["hole"],
        "median_m": None,
        "p90_m": None,
    }
    name, sev, thr = Check.DEPTH_FK, Severity.FLAG, params.max_depth_error_m
    if n < params.min_depth_frames:
        detail = (
            f"not run: {n} frames where the FK gripper point projects onto valid depth "
            f"(needs {params.min_depth_frames}; {skipped['outside']} outside the image, {skipped['hole']} on holes)"
        )
        return CheckResult(name, True, None, thr, sev, detail), metrics
    median, p90 = float(np.median(errors)), float(np.percentile(errors, 90))
    metrics.update(median_m=median, p90_m=p90)
    passed = median <= thr
    detail = f"median FK-to-depth distance {fmt(median)} m (p90 {fmt(p90)} m) over {n}/{rows.shape[0]} frames"
    if not passed:
        detail += (
            "; the depth surface is not where FK puts the gripper: check T_base_camera, the intrinsics, "
            "the depth scale, the marker offset or the URDF"
        )
    return CheckResult(name, passed, median, thr, sev, detail), metrics
