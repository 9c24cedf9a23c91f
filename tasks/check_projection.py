"""End-effector projection check: does the FK gripper marker land where the camera sees it?

The calibration says where each camera is (``T_base_camera`` for a static camera,
``T_base_ee(t) @ T_ee_camera`` for a wrist camera) and where the painted gripper marker sits
on the hand (``gripper_marker.center_in_ee_frame``, contract 1.2). Projecting the marker's FK
position through that pose and the intrinsics must land on the marker's blob in the image; a
median miss of a few percent of the image diagonal means the camera pose (or the time
alignment) is wrong, and the episode is flagged for review. Pure functions: numpy in, numbers
out; the caller resolves calibration, FK and frame times.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from tasks.calibration import MarkerCalib
from tasks.validate_timing import CheckOutcome, CheckResult, fmt
from tasks.vocab import Check, Mount, Severity

STAGE_VERSION = 1


@dataclass(frozen=True)
class ProjectionParams:
    """Limits of the EE projection check.

    Attributes:
        max_median_error_frac: Largest median pixel error, as a fraction of the image diagonal.
        within_tol_frac: A frame is "within tolerance" when its error is under this fraction of the diagonal.
        min_visible_frames: Fewer usable frames (projected inside the image and detected) and the check does not run.
        min_marker_pixels: A detected blob smaller than this is not the marker.
    """

    max_median_error_frac: float = 0.03
    within_tol_frac: float = 0.02
    min_visible_frames: int = 5
    min_marker_pixels: int = 6


def project_points(points_cam: np.ndarray, K: np.ndarray, dist: Sequence[float] | np.ndarray) -> np.ndarray:
    """Project camera-frame points to pixels with OpenCV's pinhole + Brown-Conrady model.

    A point gets NaN when it is not finite, not in front of the camera (z <= 0), or so far
    off-axis that the radial polynomial has folded over (d r_d / d r <= 0), where a
    distortion model would put it back inside the image by mistake.

    Args:
        points_cam: (N, 3) points in the OpenCV camera frame (x right, y down, z forward), metres.
        K: (3, 3) intrinsics.
        dist: [k1, k2, p1, p2, k3] (fewer entries are zero-padded; empty means none).

    Returns:
        (N, 2) float64 pixel coordinates (u, v), pixel centres at integers.
    """
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)  # (N, 3)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)  # (3, 3)
    d = np.zeros(5)  # (5,)
    given = np.asarray(dist, dtype=np.float64).ravel()[:5]
    d[: given.shape[0]] = given
    out = np.full((pts.shape[0], 2), np.nan)  # (N, 2)
    ok = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)  # (N,)
    r2 = (pts[ok, 0] ** 2 + pts[ok, 1] ** 2) / pts[ok, 2] ** 2  # (M,) squared normalized radius
    k1, k2, _, _, k3 = d
    ok[ok] = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2**2 + 7.0 * k3 * r2**3 > 0  # radial map still increasing
    if ok.any():
        img, _ = cv2.projectPoints(pts[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)  # (M, 1, 2)
        out[ok] = img.reshape(-1, 2)
    return out


def marker_points_in_camera(marker_base: np.ndarray, T_base_camera: np.ndarray) -> np.ndarray:
    """Express base-frame marker positions in the camera frame.

    Args:
        marker_base: (T, 3) marker centres in the robot base frame.
        T_base_camera: (T, 4, 4) per-frame camera poses, or one (4, 4) pose for every frame.

    Returns:
        (T, 3) points in the camera frame: ``R^T (p - t)``.
    """
    p = np.asarray(marker_base, dtype=np.float64).reshape(-1, 3)  # (T, 3)
    T = np.asarray(T_base_camera, dtype=np.float64)
    T = np.broadcast_to(T, (p.shape[0], 4, 4)) if T.ndim == 2 else T  # (T, 4, 4)
    R, t = T[:, :3, :3], T[:, :3, 3]  # (T, 3, 3), (T, 3)
    return np.einsum("tji,tj->ti", R, p - t)  # (T, 3)


def camera_poses(mount: Mount | str, T_base_ee: np.ndarray, T_fixed: np.ndarray) -> np.ndarray:
    """Per-frame ``T_base_camera`` of a camera from its calibrated mounting.

    Args:
        mount: ``static`` (``T_fixed`` is ``T_base_camera``) or ``wrist`` (``T_fixed`` is ``T_ee_camera``).
        T_base_ee: (T, 4, 4) end-effector poses at the frame times (only its length is used when static).
        T_fixed: (4, 4) the calibrated pose.

    Returns:
        (T, 4, 4) camera poses in the base frame.
    """
    T_base_ee = np.asarray(T_base_ee, dtype=np.float64).reshape(-1, 4, 4)  # (T, 4, 4)
    T_fixed = np.asarray(T_fixed, dtype=np.float64).reshape(4, 4)  # (4, 4)
    if Mount(mount) == Mount.WRIST:
        return T_base_ee @ T_fixed  # (T, 4, 4)
    return np.broadcast_to(T_fixed, T_base_ee.shape).copy()  # (T, 4, 4)


def _hsv_mask(hsv: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    if low[0] <= high[0]:
        return cv2.inRange(hsv, low, high)
    # a range across hue 0 (reds): [low_h, 179] or [0, high_h]
    a = cv2.inRange(hsv, low, np.array([179, high[1], high[2]], np.uint8))
    b = cv2.inRange(hsv, np.array([0, low[1], low[2]], np.uint8), high)
    return cv2.bitwise_or(a, b)


def detect_marker(
    rgb: np.ndarray, hsv_low: Sequence[int], hsv_high: Sequence[int], *, min_pixels: int
) -> tuple[np.ndarray | None, int]:
    """Find the color marker: centroid of the largest connected blob inside the HSV range.

    Args:
        rgb: (H, W, 3) uint8 image in RGB order.
        hsv_low: [h, s, v] OpenCV 8-bit HSV (H 0-179); ``h_low > h_high`` wraps through red.
        hsv_high: [h, s, v] upper bound, inclusive.
        min_pixels: blobs smaller than this are noise.

    Returns:
        ((2,) float64 centroid (u, v) or None when the largest blob has fewer than ``min_pixels``,
        pixel count of the largest blob).
    """
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2HSV)  # (H, W, 3)
    low, high = np.asarray(hsv_low, np.uint8), np.asarray(hsv_high, np.uint8)
    mask = _hsv_mask(hsv, low, high)  # (H, W) 0/255
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return None, 0
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    count = int(stats[best, cv2.CC_STAT_AREA])
    if count < min_pixels:
        return None, count
    return np.asarray(centroids[best], dtype=np.float64), count  # (2,)


def detect_markers(
    frames: np.ndarray, hsv_low: Sequence[int], hsv_high: Sequence[int], *, min_pixels: int
) -> np.ndarray:
    """``detect_marker`` over a stack of frames.

    Args:
        frames: (T, H, W, 3) uint8 RGB.
        hsv_low: marker HSV lower bound (OpenCV 8-bit).
        hsv_high: marker HSV upper bound.
        min_pixels: blobs smaller than this are noise.

    Returns:
        (T, 2) float64 centroids, NaN rows where no marker was found.
    """
    seen = np.full((frames.shape[0], 2), np.nan)  # (T, 2)
    for t in range(frames.shape[0]):
        c, _ = detect_marker(frames[t], hsv_low, hsv_high, min_pixels=min_pixels)
        if c is not None:
            seen[t] = c
    return seen


def detect_aruco(rgb: np.ndarray, dictionary: str, marker_id: int) -> np.ndarray | None:
    """Find one ArUco tag: the image of its centre, where the diagonals of its four corners cross.

    The diagonals' intersection is the exact perspective image of the square's centre (the mean of
    the corners is not, under perspective).

    Args:
        rgb: (H, W, 3) uint8 image in RGB order.
        dictionary: OpenCV predefined dictionary name, e.g. ``DICT_4X4_50``.
        marker_id: The tag's id in that dictionary.

    Returns:
        (2,) float64 pixel (u, v), or None when the tag is not found.
    """
    grey = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)  # (H, W)
    detector = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return None
    for c, i in zip(corners, ids.ravel(), strict=True):
        if int(i) == int(marker_id):
            p0, p1, p2, p3 = c.reshape(4, 2).astype(np.float64)  # (2,) each, clockwise from top-left
            d1, d2 = p2 - p0, p3 - p1
            A = np.stack([d1, -d2], axis=1)  # (2, 2): p0 + a d1 = p1 + b d2
            if abs(np.linalg.det(A)) < 1e-9:
                return (p0 + p1 + p2 + p3) / 4.0
            a, _ = np.linalg.solve(A, p1 - p0)
            return p0 + a * d1
    return None


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """OpenCV's predefined ArUco dictionary by name; a ValueError lists the valid names."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ValueError(f"unknown ArUco dictionary '{name}'; OpenCV knows {', '.join(names)}")
    return cv2.aruco.getPredefinedDictionary(code)


def detect_gripper_markers(frames: np.ndarray, marker: MarkerCalib, *, min_pixels: int) -> np.ndarray:
    """The calibration's gripper marker in every frame: a colour blob (HSV range) or an ArUco tag.

    Args:
        frames: (T, H, W, 3) uint8 RGB.
        marker: The calibration's ``gripper_marker``.
        min_pixels: Smallest colour blob that counts (colour markers only).

    Returns:
        (T, 2) float64 pixels, NaN rows where the marker was not found.
    """
    if marker.type == "color":
        return detect_markers(frames, marker.hsv_low, marker.hsv_high, min_pixels=min_pixels)
    aruco_dictionary(str(marker.dictionary))  # fail once, with the names, on a bad dictionary
    seen = np.full((frames.shape[0], 2), np.nan)  # (T, 2)
    for t in range(frames.shape[0]):
        c = detect_aruco(frames[t], str(marker.dictionary), int(marker.id))
        if c is not None:
            seen[t] = c
    return seen


def marker_description(marker: MarkerCalib, min_pixels: int) -> tuple[str, str]:
    """How the marker is looked for, and which calibration keys to check when it is not found."""
    if marker.type == "color":
        looked = f"a marker blob of >= {min_pixels} px in HSV {list(marker.hsv_low)}-{list(marker.hsv_high)}"
        return looked, "gripper_marker hsv_low/hsv_high"
    return f"ArUco tag {marker.id} of {marker.dictionary}", "gripper_marker dictionary/id"


def _pose_hint(camera: str, mount: Mount | str | None) -> str:
    if mount is None:
        return f"check {camera}'s T_base_camera / T_ee_camera in the calibration"
    key = "T_ee_camera" if Mount(mount) == Mount.WRIST else "T_base_camera"
    return f"check {camera}'s {key} ({Mount(mount).value} mount) in the calibration"


def ee_projection_check(
    frames: np.ndarray,
    marker_base: np.ndarray,
    T_base_camera: np.ndarray,
    K: np.ndarray,
    dist: Sequence[float] | np.ndarray,
    marker: MarkerCalib,
    params: ProjectionParams,
    *,
    camera: str,
    mount: Mount | str | None = None,
    seen: np.ndarray | None = None,
) -> CheckOutcome:
    """Compare the projected FK marker with the detected marker in every frame of one camera.

    Args:
        frames: (T, H, W, 3) uint8 RGB images.
        marker_base: (T, 3) FK marker centre (``T_base_ee @ center_in_ee_frame``) at each frame's time.
        T_base_camera: (T, 4, 4) camera pose per frame (see ``camera_poses``) or one (4, 4).
        K: (3, 3) intrinsics.
        dist: [k1, k2, p1, p2, k3].
        marker: the calibration's gripper marker (colour range or ArUco tag).
        params: limits.
        camera: stream name, for the detail.
        mount: the camera's mount, to name the right calibration key (None names both).
        seen: (T, 2) detections already made (``detect_markers``); None detects here.

    Returns:
        ``(CheckResult, metrics)``: value = median error in px (None when too few frames were
        usable), threshold = ``max_median_error_frac`` x diagonal; metrics are JSON-able.
    """
    frames = np.asarray(frames)  # (T, H, W, 3)
    n_frames, h, w = int(frames.shape[0]), int(frames.shape[1]), int(frames.shape[2])
    diag = float(np.hypot(w, h))
    threshold, tol = params.max_median_error_frac * diag, params.within_tol_frac * diag
    uv = project_points(marker_points_in_camera(marker_base, T_base_camera), K, dist)  # (T, 2)
    inside = np.isfinite(uv).all(axis=1)  # (T,)
    inside[inside] = (uv[inside] >= -0.5).all(axis=1) & (uv[inside, 0] < w - 0.5) & (uv[inside, 1] < h - 0.5)
    if seen is None:
        seen = detect_gripper_markers(frames, marker, min_pixels=params.min_marker_pixels)  # (T, 2)
    detected = np.isfinite(seen).all(axis=1)  # (T,)
    usable = inside & detected  # (T,)
    err = np.full(n_frames, np.nan)  # (T,)
    err[usable] = np.linalg.norm(uv[usable] - seen[usable], axis=1)
    n_use = int(usable.sum())
    metrics: dict[str, Any] = {
        "camera": camera,
        "frames": n_frames,
        "projected_in_image": int(inside.sum()),
        "detected": int(detected.sum()),
        "visible_frames": n_use,
        "diagonal_px": diag,
        "threshold_px": threshold,
        "tolerance_px": tol,
        "median_error_px": None,
        "mean_error_px": None,
        "fraction_within_tol": None,
        "worst_frame": None,
        "worst_error_px": None,
    }
    if n_use < params.min_visible_frames:
        looked, keys = marker_description(marker, params.min_marker_pixels)
        why = (
            f"{camera}: could not run: only {n_use} usable frame(s), need {params.min_visible_frames} "
            f"({int(inside.sum())} of {n_frames} frames project the marker inside the image, "
            f"{int(detected.sum())} detect {looked}); if the gripper is in view, check {keys} "
            f"and center_in_ee_frame, and {_pose_hint(camera, mount)}"
        )
        return CheckOutcome(CheckResult(Check.EE_PROJECTION, True, None, threshold, Severity.FLAG, why), metrics)
    good = err[usable]  # (n_use,)
    median = float(np.median(good))
    worst = int(np.nanargmax(err))
    metrics.update(
        median_error_px=median,
        mean_error_px=float(good.mean()),
        fraction_within_tol=float((good <= tol).mean()),
        worst_frame=worst,
        worst_error_px=float(err[worst]),
    )
    summary = (
        f"median marker reprojection error {fmt(median)} px over {n_use} of {n_frames} frames "
        f"({fmt(100 * metrics['fraction_within_tol'])}% within {fmt(tol)} px; worst frame {worst}: "
        f"{fmt(err[worst])} px; limit {fmt(threshold)} px = {fmt(100 * params.max_median_error_frac)}% "
        f"of the {fmt(diag)} px diagonal)"
    )
    passed = median <= threshold
    if passed:
        detail = f"{camera}: {summary}"
    else:
        detail = (
            f"{camera}: the FK gripper marker lands away from where the camera sees it: {summary}; "
            f"{_pose_hint(camera, mount)} (and K/dist, and the camera's clock offset)"
        )
    result = CheckResult(Check.EE_PROJECTION, passed, median, threshold, Severity.FLAG, detail)
    return CheckOutcome(result, metrics)
