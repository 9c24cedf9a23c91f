"""EE projection check: projection, marker detection, the full check, and one simulated episode."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tasks.calibration import MarkerCalib
from tasks.check_projection import (
    ProjectionParams,
    camera_poses,
    detect_aruco,
    detect_gripper_markers,
    detect_marker,
    ee_projection_check,
    marker_points_in_camera,
    project_points,
)
from tasks.vocab import Check, Mount, Severity

MAGENTA = (235, 20, 190)  # RGB; OpenCV hue 156, and 144 with R and B swapped
SWAPPED = (190, 20, 235)
LOW, HIGH = (150, 120, 40), (165, 255, 255)  # takes 156, not 144
MARKER = MarkerCalib(type="color", hsv_low=LOW, hsv_high=HIGH)
W, H = 160, 120
K = np.array([[180.0, 0.0, 79.5], [0.0, 180.0, 59.5], [0.0, 0.0, 1.0]])  # (3, 3)
NO_DIST = np.zeros(5)


def disc(img: np.ndarray, uv, r: float, color) -> None:
    """Paint the pixels whose centres lie within r of uv (pixel centres at integers)."""
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]  # (H, W)
    img[(xx - uv[0]) ** 2 + (yy - uv[1]) ** 2 <= r * r] = color


def rig_pose() -> np.ndarray:
    """A camera somewhere off the base origin, rotated about all axes: T_base_camera (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0]
    T[:3, 3] = [1.2, 0.4, 0.8]
    return T


def trajectory(n: int = 12) -> np.ndarray:
    """Marker positions in the camera frame, all in view, 0.5-0.8 m away: (n, 3)."""
    s = np.linspace(0.0, 1.0, n)
    return np.stack([0.12 * np.sin(3 * s), 0.08 * np.cos(2 * s) - 0.04, 0.5 + 0.3 * s], axis=1)


def to_base(p_cam: np.ndarray, T: np.ndarray) -> np.ndarray:
    return p_cam @ T[:3, :3].T + T[:3, 3]  # (n, 3)


def render(uv: np.ndarray, r: float = 4.0) -> np.ndarray:
    """Gray frames with a magenta disc at each uv (and a distractor): (n, H, W, 3) uint8 RGB."""
    frames = np.full((uv.shape[0], H, W, 3), 90, np.uint8)
    for f, c in zip(frames, uv, strict=True):
        disc(f, (8, 8), 5, (30, 200, 40))  # green distractor
        disc(f, c, r, MAGENTA)
    return frames


def test_project_points_pinhole_exact():
    pts = np.array([[0.2, -0.1, 2.0], [0.0, 0.0, 1.0], [0.1, 0.1, 0.0], [0.0, 0.0, -1.0]])  # (4, 3)
    uv = project_points(pts, K, NO_DIST)  # (4, 2)
    np.testing.assert_allclose(uv[0], [180 * 0.1 + 79.5, 180 * -0.05 + 59.5], atol=1e-9)
    np.testing.assert_allclose(uv[1], [79.5, 59.5], atol=1e-9)
    assert np.isnan(uv[2:]).all()  # z <= 0 never projects
    assert project_points(np.empty((0, 3)), K, []).shape == (0, 2)


def test_project_points_distortion_matches_cv2_and_hand_value():
    Kd = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    dist = np.array([0.1, -0.05, 0.001, 0.002, 0.01])
    # x' = 0.1, y' = -0.05, r2 = 0.0125; radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3 = 1.00124220703125
    # x'' = x' radial + 2 p1 x'y' + p2 (r2 + 2x'^2) = 0.100124220703125 - 0.00001 + 0.000065
    # y'' = y' radial + p1 (r2 + 2y'^2) + 2 p2 x'y' = -0.0500621103515625 + 0.0000175 - 0.00002
    uv = project_points(np.array([[0.1, -0.05, 1.0]]), Kd, dist)[0]
    np.testing.assert_allclose(uv, [500 * 0.100179220703125 + 320, 400 * -0.0500646103515625 + 240], atol=1e-9)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.4, 0.4, (20, 2)), rng.uniform(0.5, 2.0, 20)])  # (20, 3)
    ref = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), Kd, dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(project_points(pts, Kd, dist), ref, atol=1e-9)


def test_project_points_folded_distortion_is_nan():
    # k1 < 0: r_d = r (1 + k1 r^2) turns back at r^2 = -1 / (3 k1) = 1/3; beyond it the model lies
    uv = project_points(np.array([[0.5, 0.0, 1.0], [0.7, 0.0, 1.0]]), K, [-1.0, 0, 0, 0, 0])
    assert np.isfinite(uv[0]).all() and np.isnan(uv[1]).all()


def test_marker_points_in_camera_inverts_the_pose():
    T = rig_pose()
    p_cam = trajectory(5)
    np.testing.assert_allclose(marker_points_in_camera(to_base(p_cam, T), T), p_cam, atol=1e-12)
    per_frame = np.broadcast_to(T, (5, 4, 4))
    np.testing.assert_allclose(marker_points_in_camera(to_base(p_cam, T), per_frame), p_cam, atol=1e-12)


def test_camera_poses_static_and_wrist():
    T_ee = np.stack([rig_pose(), np.eye(4)])  # (2, 4, 4)
    fixed = np.eye(4)
    fixed[:3, 3] = [0.05, 0.0, -0.06]
    np.testing.assert_allclose(camera_poses(Mount.STATIC, T_ee, fixed), np.stack([fixed, fixed]))
    wrist = camera_poses("wrist", T_ee, fixed)
    np.testing.assert_allclose(wrist[0], rig_pose() @ fixed)
    np.testing.assert_allclose(wrist[1], fixed)


def test_detect_marker_centre_ignores_other_colors():
    img = np.full((H, W, 3), 90, np.uint8)
    disc(img, (30, 30), 12, (30, 200, 40))  # larger green and blue blobs
    disc(img, (120, 90), 12, (30, 40, 220))
    disc(img, (70.3, 41.6), 5, MAGENTA)
    c, n = detect_marker(img, LOW, HIGH, min_pixels=6)
    np.testing.assert_allclose(c, [70.3, 41.6], atol=0.5)
    assert n == int((np.all(img == MAGENTA, axis=2)).sum())


def test_detect_marker_reads_rgb_not_bgr():
    # the swapped color sits in range only if the image were read as BGR: then the wrong disc wins
    img = np.full((H, W, 3), 90, np.uint8)
    disc(img, (40, 60), 5, MAGENTA)
    disc(img, (120, 60), 8, SWAPPED)
    c, _ = detect_marker(img, LOW, HIGH, min_pixels=6)
    np.testing.assert_allclose(c, [40, 60], atol=0.5)


def test_detect_marker_largest_blob_small_blob_and_hue_wrap():
    img = np.full((H, W, 3), 90, np.uint8)
    disc(img, (30, 30), 3, MAGENTA)
    disc(img, (100, 80), 6, MAGENTA)
    c, _ = detect_marker(img, LOW, HIGH, min_pixels=6)
    np.testing.assert_allclose(c, [100, 80], atol=0.5)
    tiny = np.full((H, W, 3), 90, np.uint8)
    disc(tiny, (50, 50), 1, MAGENTA)  # 5 pixels
    assert detect_marker(tiny, LOW, HIGH, min_pixels=6) == (None, 5)
    assert detect_marker(np.zeros((H, W, 3), np.uint8), LOW, HIGH, min_pixels=6) == (None, 0)
    red = np.full((H, W, 3), 90, np.uint8)
    disc(red, (20, 20), 4, (230, 20, 40))  # hue 177: inside a range that wraps through 0
    disc(red, (90, 60), 4, (230, 40, 20))  # hue 3
    c, n = detect_marker(red, (170, 120, 40), (10, 255, 255), min_pixels=6)
    assert n == 49 and min(np.hypot(*(c - (20, 20))), np.hypot(*(c - (90, 60)))) < 0.5


def test_check_passes_when_discs_are_where_projection_says():
    T = rig_pose()
    p_cam = trajectory()
    uv = project_points(p_cam, K, NO_DIST)  # (12, 2)
    res, metrics = ee_projection_check(
        render(uv), to_base(p_cam, T), T, K, NO_DIST, MARKER, ProjectionParams(), camera="rgb_primary"
    )
    assert res.name == Check.EE_PROJECTION and res.severity == Severity.FLAG
    assert res.passed and res.value < 0.25  # disc rasterization only
    assert res.threshold == pytest.approx(0.03 * 200.0)
    assert metrics["visible_frames"] == 12 and metrics["fraction_within_tol"] == 1.0
    assert "rgb_primary" in res.detail
    json.dumps(metrics), json.dumps(res.to_json())


def test_check_flags_a_camera_shifted_3cm_with_the_expected_error():
    T = rig_pose()
    p_cam = trajectory()
    frames = render(project_points(p_cam, K, NO_DIST))  # rendered at the truth
    shift = np.eye(4)
    shift[0, 3] = 0.03  # the calibration has the camera 3 cm off along its own x
    T_bad = T @ shift
    # in the wrong frame every point is 3 cm further left: u moves by fx * 0.03 / z, v does not
    expected = 180.0 * 0.03 / p_cam[:, 2]  # (12,) 10.8 px near, 6.75 px far
    res, metrics = ee_projection_check(
        frames, to_base(p_cam, T), T_bad, K, NO_DIST, MARKER, ProjectionParams(), camera="rgb_wrist", mount="wrist"
    )
    assert not res.passed
    assert res.value == pytest.approx(float(np.median(expected)), abs=0.2)
    assert res.value > res.threshold
    assert metrics["worst_frame"] == 0 and metrics["worst_error_px"] == pytest.approx(expected[0], abs=0.2)
    assert metrics["fraction_within_tol"] == 0.0  # tolerance 4 px, every error is over 6.75 px
    assert "rgb_wrist" in res.detail and "T_ee_camera" in res.detail and "calibration" in res.detail


def test_check_does_not_run_with_too_few_visible_frames():
    T = rig_pose()
    p_cam = trajectory()
    uv = project_points(p_cam, K, NO_DIST)
    frames = render(uv)
    frames[4:] = 90  # the marker vanishes after frame 3 (occluded)
    p_cam[:2, 2] = -0.5  # and is behind the camera in frames 0-1
    res, metrics = ee_projection_check(
        frames, to_base(p_cam, T), T, K, NO_DIST, MARKER, ProjectionParams(), camera="rgb_primary"
    )
    assert res.passed and res.value is None
    assert metrics["visible_frames"] == 2 and metrics["projected_in_image"] == 10 and metrics["detected"] == 4
    assert "could not run" in res.detail and "need 5" in res.detail
    assert res.to_json()["value"] is None


def test_simulated_clean_episode_static_camera_within_2px(tmp_path):
    from tasks.calibration import load_calibration
    from tasks.kinematics import load_robot
    from tasks.paths import CONF_ROOT
    from tasks.raw_format import read_raw_episode
    from tasks.simulate import simulate
    from tasks.timebase import clean_order, host_time_ns

    labels = simulate(tmp_path, episodes=2, seed=0, image_size=64)
    robot = load_robot(CONF_ROOT / "robots" / "panda" / "panda.urdf", "panda_hand_tcp")
    for label in labels["episodes"].values():
        raw = read_raw_episode(tmp_path / label["files"][0])
        calib = load_calibration(tmp_path / labels["rigs"][label["rig_id"]]["calibration"]).calib
        cam, stream = calib.cameras["rgb_primary"], raw.observations["rgb_primary"]
        joints = raw.observations["joint_positions"]
        order = clean_order(joints.timestamps_ns)
        t_frames = host_time_ns(stream, cam.clock_offset_ns)  # (F,) capture times, host clock
        q = np.stack(
            [np.interp(t_frames, joints.timestamps_ns[order], joints.data[order, k]) for k in range(7)], axis=1
        )  # (F, 7)
        T_ee = robot.frame_poses(q)  # (F, 4, 4)
        marker = T_ee[:, :3, :3] @ np.asarray(calib.gripper_marker.center_in_ee_frame) + T_ee[:, :3, 3]  # (F, 3)
        poses = camera_poses(cam.mount, T_ee, np.asarray(cam.T_base_camera))
        gm = calib.gripper_marker
        res, metrics = ee_projection_check(
            stream.data,
            marker,
            poses,
            cam.K,
            cam.dist,
            gm,
            ProjectionParams(),
            camera="rgb_primary",
        )
        assert res.passed and res.value < 2.0, res.detail
        assert metrics["visible_frames"] >= 0.9 * metrics["frames"]


# ---------------------------------------------------------------- ArUco marker


def _tag_image(corners_uv: np.ndarray, tag_id: int = 7, size: int = 160) -> np.ndarray:
    """A grey image with an ArUco tag (DICT_4X4_50) warped so its outer corners land on ``corners_uv``."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    tag = cv2.aruco.generateImageMarker(d, tag_id, 60)  # (60, 60) with no quiet zone
    # outer corners of the 60 px tag in pixel-centre coordinates (OpenCV's convention for corners too)
    src = np.array([[-0.5, -0.5], [59.5, -0.5], [59.5, 59.5], [-0.5, 59.5]], dtype=np.float32)
    H = cv2.getPerspectiveTransform(src, corners_uv.astype(np.float32))
    warped = cv2.warpPerspective(tag, H, (size, size), borderValue=255, flags=cv2.INTER_LINEAR)
    return np.repeat(warped[:, :, None], 3, axis=2)  # (size, size, 3)


def test_aruco_centre_is_the_diagonals_crossing_under_perspective():
    corners = np.array([[40.0, 30.0], [120.0, 42.0], [112.0, 118.0], [36.0, 104.0]])  # a tilted, foreshortened tag
    img = _tag_image(corners)
    got = detect_aruco(img, "DICT_4X4_50", 7)
    # the image of the square's centre: where the diagonals cross (solved by hand: corners 0-2 and 1-3)
    p0, p1, p2, p3 = corners
    a = np.linalg.solve(np.stack([p2 - p0, -(p3 - p1)], axis=1), p1 - p0)[0]
    centre = p0 + a * (p2 - p0)
    assert got is not None and np.linalg.norm(got - centre) < 0.5
    assert np.linalg.norm(corners.mean(axis=0) - centre) > 1.0  # the corner mean would be off
    assert detect_aruco(img, "DICT_4X4_50", 8) is None  # another id is not this tag


def test_gripper_marker_dispatch_and_bad_dictionary():
    img = _tag_image(np.array([[40.0, 40.0], [100.0, 40.0], [100.0, 100.0], [40.0, 100.0]]))
    frames = np.stack([img, np.full_like(img, 255)])
    seen = detect_gripper_markers(frames, MarkerCalib(type="aruco", dictionary="DICT_4X4_50", id=7), min_pixels=6)
    np.testing.assert_allclose(seen[0], [70.0, 70.0], atol=0.5)
    assert np.isnan(seen[1]).all()
    with pytest.raises(ValueError, match="unknown ArUco dictionary 'DICT_5X5_9'; OpenCV knows .*DICT_4X4_50"):
        detect_gripper_markers(frames, MarkerCalib(type="aruco", dictionary="DICT_5X5_9", id=7), min_pixels=6)
