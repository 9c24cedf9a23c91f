"""Joint-encoder offset check: does one joint's reading explain where the camera sees the gripper?

A static camera watches the gripper marker move through many arm configurations. If the joint
encoders read true, the FK marker projects onto the seen marker up to noise and a constant
image offset (a marker painted slightly off its calibrated centre, a sub-pixel convention, a
small camera bump: ``ee_projection`` judges those). An encoder that reads ``delta`` off on joint
j moves the FK marker by ``J_j(q) delta`` instead, which changes with the configuration; to first
order the image residual is ``r(t) = c + A_j(t) delta`` with ``A_j = d uv / d q_j`` (the image
Jacobian of the marker through the Pinocchio model and the camera). Fitting ``c`` and ``delta``
(and a constant camera latency ``tau``, the image velocity's coefficient: a host-stamped camera
shows the marker where it was a little earlier) for each joint by least squares, the joint whose
offset explains the residual best is reported,
with the image motion its offset explains (the varying part of ``A_j delta``, RMS over frames):
that is the evidence, and what the check thresholds (as a share of the image diagonal), so a
wrist joint the camera can barely observe never raises a flag from noise through a large
``delta``. This is calibration of joint offsets from a camera, done per episode as a test.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tasks.check_projection import marker_points_in_camera, project_points
from tasks.kinematics import RobotModel
from tasks.validate_timing import CheckOutcome, CheckResult, fmt
from tasks.vocab import Check, Severity

STAGE_VERSION = 1


@dataclass(frozen=True)
class JointOffsetParams:
    """Limits of the joint-offset check.

    Attributes:
        max_explained_frac: Largest image motion (RMS, share of the diagonal) one joint's offset may
            explain before the episode is flagged.
        min_frames: Fewer frames with a seen and projected marker and the check does not run.
        fd_step_rad: Finite-difference step of the image Jacobian.
    """

    max_explained_frac: float = 0.0014
    min_frames: int = 10
    fd_step_rad: float = 1.0e-4


def marker_image_jacobian(
    robot: RobotModel,
    q: np.ndarray,
    center_in_ee: np.ndarray,
    T_base_camera: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    step: float = 1.0e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Projected FK marker per frame and its derivative with respect to each arm joint.

    Args:
        robot: The loaded model.
        q: (F, n) joint positions at the frame times, rad.
        center_in_ee: (3,) marker centre in the ee frame.
        T_base_camera: (4, 4) static camera pose.
        K: (3, 3) intrinsics.
        dist: distortion coefficients.
        step: Central-difference step, rad.

    Returns:
        ``uv`` (F, 2) pixels (NaN where not projectable) and ``A`` (F, 2, n) pixels per rad.
    """
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))  # (F, n)
    c = np.asarray(center_in_ee, dtype=np.float64)  # (3,)

    def project(qq: np.ndarray) -> np.ndarray:
        T = robot.frame_poses(qq)  # (F, 4, 4)
        return project_points(marker_points_in_camera(T[:, :3, :3] @ c + T[:, :3, 3], T_base_camera), K, dist)

    uv = project(q)  # (F, 2)
    A = np.empty((q.shape[0], 2, q.shape[1]))  # (F, 2, n)
    for j in range(q.shape[1]):
        e = np.zeros(q.shape[1])
        e[j] = step
        A[:, :, j] = (project(q + e) - project(q - e)) / (2.0 * step)
    return uv, A


@dataclass(frozen=True)
class OffsetFit:
    """One joint's least-squares fit ``residual(t) = c + A_j(t) delta + tau uv_dot(t)``."""

    delta_rad: float  # correction to add to the recorded reading
    offset_px: np.ndarray  # (2,) constant image offset c
    latency_s: float  # tau: the frames are this much older than their timestamps say
    rms_after_px: float  # per-frame residual RMS after the fit
    explained_px: float  # RMS of the varying part of A_j delta (what c cannot absorb)


def fit_joint_offset(residual: np.ndarray, A_j: np.ndarray, uv_dot: np.ndarray) -> OffsetFit:
    """Least-squares ``residual(t) = c + A_j(t) delta - tau uv_dot(t)`` for one joint.

    ``tau`` absorbs a constant camera latency (a frame shows the marker where it was ``tau`` before
    its timestamp), which would otherwise look like a configuration-dependent error.

    Args:
        residual: (F, 2) seen minus projected marker, px.
        A_j: (F, 2) image Jacobian column of the joint, px/rad.
        uv_dot: (F, 2) image velocity of the projected marker, px/s.
    """
    F = residual.shape[0]
    cols = [A_j.reshape(-1, 1), np.tile(np.eye(2), (F, 1)), -uv_dot.reshape(-1, 1)]
    M = np.concatenate(cols, axis=1)  # (2F, 4)
    sol, *_ = np.linalg.lstsq(M, residual.reshape(-1), rcond=None)  # (4,)
    rest = residual.reshape(-1) - M @ sol  # (2F,)
    motion = A_j * sol[0]  # (F, 2)
    varying = motion - motion.mean(axis=0)  # (F, 2)
    explained = float(np.sqrt(np.mean(np.sum(varying**2, axis=1))))
    return OffsetFit(float(sol[0]), sol[1:3], float(sol[3]), float(np.sqrt(np.mean(rest**2) * 2.0)), explained)


def joint_offset_check(
    seen_uv: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    robot: RobotModel,
    center_in_ee: np.ndarray,
    T_base_camera: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    image_size: tuple[int, int],
    params: JointOffsetParams,
    *,
    camera: str,
) -> CheckOutcome:
    """Estimate the one joint offset that best explains a static camera's view of the gripper marker.

    Args:
        seen_uv: (F, 2) detected marker centroids, NaN where not detected.
        q: (F, n) joint positions at those frames' capture times.
        qd: (F, n) joint velocities there (for the latency term).
        robot: The loaded model.
        center_in_ee: (3,) marker centre in the ee frame.
        T_base_camera: (4, 4) the camera's calibrated pose.
        K: (3, 3) intrinsics.
        dist: distortion coefficients.
        image_size: (H, W) pixels.
        params: Limits.
        camera: Stream name, for the detail.

    Returns:
        The result (value: the image motion the best joint's offset explains, as a share of the
        diagonal; None when too few frames) and JSON-able metrics: ``joint``, ``offset_rad`` (how
        far the recorded reading is off: recorded minus true), ``explained_px``, ``residual_rms_px``
        before and after, ``offsets_rad`` per joint, ``frames_used``.
    """
    seen = np.asarray(seen_uv, dtype=np.float64)  # (F, 2)
    uv, A = marker_image_jacobian(robot, q, center_in_ee, T_base_camera, K, dist, params.fd_step_rad)
    h, w = image_size
    diag = float(np.hypot(w, h))
    thr = params.max_explained_frac
    ok = np.isfinite(seen).all(axis=1) & np.isfinite(uv).all(axis=1) & np.isfinite(A).all(axis=(1, 2))  # (F,)
    n = int(ok.sum())
    metrics: dict[str, Any] = {
        "camera": camera,
        "frames_used": n,
        "diagonal_px": diag,
        "joint": None,
        "offset_rad": None,
        "explained_px": None,
        "residual_rms_px": None,
        "residual_rms_after_px": None,
        "image_offset_px": None,
        "camera_latency_s": None,
        "offsets_rad": None,
    }
    name, sev = Check.JOINT_OFFSET, Severity.FLAG
    if n < params.min_frames:
        detail = f"{camera}: not run: {n} frames with the marker seen and projected (needs {params.min_frames})"
        return CheckOutcome(CheckResult(name, True, None, thr, sev, detail), metrics)
    r = seen[ok] - uv[ok]  # (n, 2)
    before = float(np.sqrt(np.mean(np.sum((r - r.mean(axis=0)) ** 2, axis=1))))
    uv_dot = np.einsum("fij,fj->fi", A[ok], np.asarray(qd, dtype=np.float64)[ok])  # (n, 2) px/s
    fits = [fit_joint_offset(r, A[ok, :, j], uv_dot) for j in range(A.shape[2])]
    best = int(np.argmin([f.rms_after_px for f in fits]))
    fit = fits[best]
    delta, after, explained = fit.delta_rad, fit.rms_after_px, fit.explained_px
    joint = robot.arm_joints[best]
    value = explained / diag
    metrics.update(
        joint=joint,
        offset_rad=-delta,
        explained_px=explained,
        residual_rms_px=before,
        residual_rms_after_px=after,
        image_offset_px=[float(v) for v in fit.offset_px],
        camera_latency_s=fit.latency_s,
        offsets_rad={robot.arm_joints[j]: -f.delta_rad for j, f in enumerate(fits)},
    )
    passed = value <= thr
    summary = (
        f"{camera}: the best single-joint explanation of the marker residual is {joint} reading "
        f"{fmt(-delta)} rad off, which explains {fmt(explained)} px of image motion "
        f"({fmt(100 * value)}% of the {fmt(diag)} px diagonal; residual {fmt(before)} -> {fmt(after)} px RMS "
        f"over {n} frames; limit {fmt(100 * thr)}%)"
    )
    detail = summary
    if not passed:
        detail += (
            f"; check {joint}'s encoder offset / zero position, or the URDF's joint origins "
            f"(when ee_projection.{camera} fails too, a moved camera explains it better: check its T_base_camera)"
        )
    return CheckOutcome(CheckResult(name, passed, value, thr, sev, detail), metrics)
