"""Joint-offset check on a hand-built static camera watching a known Panda trajectory."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tasks.check_joint_offset import JointOffsetParams, fit_joint_offset, joint_offset_check, marker_image_jacobian
from tasks.check_projection import marker_points_in_camera, project_points
from tasks.kinematics import load_robot
from tasks.paths import CONF_ROOT
from tasks.vocab import Check, Severity

URDF = CONF_ROOT / "robots" / "panda" / "panda.urdf"
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
CENTER = np.array([0.0, 0.0, -0.05])  # marker 5 cm up the hand from the TCP
H = W = 256
K = np.array([[220.0, 0.0, 127.5], [0.0, 220.0, 127.5], [0.0, 0.0, 1.0]])
DIST = np.zeros(5)
P = JointOffsetParams()


@pytest.fixture(scope="module")
def robot():
    return load_robot(URDF, "panda_hand_tcp")


def _camera() -> np.ndarray:
    """A static camera 1.6 m in front of the robot, looking back at the workspace."""
    eye, target = np.array([1.6, 0.3, 0.7]), np.array([0.45, 0.0, 0.25])
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.stack([x, np.cross(z, x), z], axis=1), eye
    return T


def _trajectory(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A smooth sweep through the workspace (every joint moves) and its velocity."""
    s = np.linspace(0.0, 1.0, n)[:, None]  # (n, 1)
    amp = np.array([0.6, 0.35, 0.4, 0.5, 0.5, 0.4, 0.3])
    q = READY + amp * np.sin(2 * np.pi * s * np.array([1.0, 0.7, 0.5, 0.9, 0.6, 0.8, 0.4]))  # (n, 7)
    qd = np.gradient(q, 0.1, axis=0)  # 10 Hz frames
    return q, qd


def _seen(robot, q: np.ndarray, T: np.ndarray, shift=(0.0, 0.0)) -> np.ndarray:
    """Where a perfect detector sees the marker when the arm is at ``q`` (plus a constant image shift)."""
    Tee = robot.frame_poses(q)
    pts = Tee[:, :3, :3] @ CENTER + Tee[:, :3, 3]
    return project_points(marker_points_in_camera(pts, T), K, DIST) + np.asarray(shift)


def test_image_jacobian_matches_a_one_sided_difference(robot):
    q, _ = _trajectory(5)
    T = _camera()
    uv, A = marker_image_jacobian(robot, q, CENTER, T, K, DIST)
    assert uv.shape == (5, 2) and A.shape == (5, 2, 7)
    h = 1e-6
    for j in (0, 3):
        bumped = q.copy()
        bumped[:, j] += h
        np.testing.assert_allclose((_seen(robot, bumped, T) - uv) / h, A[:, :, j], rtol=1e-4, atol=1e-3)


def test_fit_recovers_offset_shift_and_latency_exactly():
    rng = np.random.default_rng(0)
    A_j = rng.normal(0.0, 300.0, (40, 2))  # px/rad
    uv_dot = rng.normal(0.0, 50.0, (40, 2))  # px/s
    residual = np.array([1.5, -0.7]) + A_j * 0.05 - 0.02 * uv_dot  # (40, 2)
    fit = fit_joint_offset(residual, A_j, uv_dot)
    assert fit.delta_rad == pytest.approx(0.05, abs=1e-12)
    np.testing.assert_allclose(fit.offset_px, [1.5, -0.7], atol=1e-10)
    assert fit.latency_s == pytest.approx(0.02, abs=1e-12)
    assert fit.rms_after_px == pytest.approx(0.0, abs=1e-9)
    motion = A_j * 0.05
    expected = np.sqrt(np.mean(np.sum((motion - motion.mean(axis=0)) ** 2, axis=1)))
    assert fit.explained_px == pytest.approx(expected, rel=1e-12)


def test_joint_encoder_offset_is_found_and_named(robot):
    q_true, qd = _trajectory()
    T = _camera()
    recorded = q_true.copy()
    recorded[:, 1] += 0.05  # panda_joint2 reads 0.05 rad high
    seen = _seen(robot, q_true, T, shift=(1.2, -0.8))  # plus a constant 1.4 px marker paint offset
    out = joint_offset_check(seen, recorded, qd, robot, CENTER, T, K, DIST, (H, W), P, camera="rgb_primary")
    res, m = out
    assert res.name is Check.JOINT_OFFSET and res.severity is Severity.FLAG
    assert not res.passed and res.value > P.max_explained_frac and res.threshold == P.max_explained_frac
    assert m["joint"] == "panda_joint2"
    assert m["offset_rad"] == pytest.approx(0.05, abs=0.003)  # first-order fit of a 0.05 rad offset
    np.testing.assert_allclose(m["image_offset_px"], [1.2, -0.8], atol=0.3)
    assert m["residual_rms_after_px"] < 0.1 * m["residual_rms_px"]
    assert "panda_joint2" in res.detail and "encoder offset" in res.detail
    json.dumps({**res.to_json(), **m})


def test_constant_image_offset_alone_is_not_a_joint_offset(robot):
    q, qd = _trajectory()
    T = _camera()
    seen = _seen(robot, q, T, shift=(2.0, 0.5))  # a 2 px shift everywhere: ee_projection's business
    res, m = joint_offset_check(seen, q, qd, robot, CENTER, T, K, DIST, (H, W), P, camera="rgb_primary")
    assert res.passed and res.value == pytest.approx(0.0, abs=1e-6)
    assert m["frames_used"] == 60


def test_camera_latency_is_absorbed_and_reported(robot):
    q, qd = _trajectory()
    T = _camera()
    late = q - 0.03 * qd  # frames show the arm 30 ms earlier than their timestamps
    seen = _seen(robot, late, T)
    res, m = joint_offset_check(seen, q, qd, robot, CENTER, T, K, DIST, (H, W), P, camera="rgb_primary")
    assert res.passed and m["camera_latency_s"] == pytest.approx(0.03, abs=0.003)


def test_too_few_frames_do_not_run(robot):
    q, qd = _trajectory()
    seen = np.full((60, 2), np.nan)
    seen[:5] = 10.0
    res, m = joint_offset_check(seen, q, qd, robot, CENTER, _camera(), K, DIST, (H, W), P, camera="rgb_primary")
    assert res.passed and res.value is None and m["frames_used"] == 5
    assert res.detail == "rgb_primary: not run: 5 frames with the marker seen and projected (needs 10)"


def test_camera_pose_is_a_real_view(robot):
    # guard for the fixture itself: the sweep stays in the image
    uv = _seen(robot, _trajectory()[0], _camera())
    assert np.isfinite(uv).all() and (uv > 0).all() and (uv < W).all()
