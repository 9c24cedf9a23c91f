import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tasks.check_geometry import (
    GeometryParams,
    depth_fk_check,
    ee_velocity_from_joints,
    joint_ee_velocity_check,
    marker_track_from_depth,
)
from tasks.kinematics import load_robot
from tasks.paths import CONF_ROOT
from tasks.vocab import Check, Severity

URDF = CONF_ROOT / "robots" / "panda" / "panda.urdf"
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
P = GeometryParams()

# 64x64 camera, f = 200 px: one pixel is 5 mm at 1 m.
H = W = 64
K = np.array([[200.0, 0.0, 31.5], [0.0, 200.0, 31.5], [0.0, 0.0, 1.0]])
T_BASE_CAM = np.eye(4)
T_BASE_CAM[:3, :3] = Rotation.from_euler("xyz", [2.6, 0.1, -0.4]).as_matrix()
T_BASE_CAM[:3, 3] = [0.9, -0.2, 1.1]


@pytest.fixture(scope="module")
def robot():
    return load_robot(URDF, "panda_hand_tcp")


def _trajectory(n=40, seed=0):
    rng = np.random.default_rng(seed)
    q = READY + rng.uniform(-0.4, 0.4, (n, 7))  # (n, 7)
    qd = rng.uniform(-0.8, 0.8, (n, 7))  # (n, 7)
    return q, qd


# ---------------------------------------------------------------- Jacobian velocity


def test_jacobian_matches_finite_differences_of_fk(robot):
    q, qd = _trajectory(10, seed=1)
    eps = 1e-6
    Tp, Tm = robot.frame_poses(q + eps * qd), robot.frame_poses(q - eps * qd)  # (T, 4, 4)
    v_fd = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * eps)
    dR = Rotation.from_matrix(Tp[:, :3, :3]) * Rotation.from_matrix(Tm[:, :3, :3]).inv()  # world-frame increment
    w_fd = dR.as_rotvec() / (2 * eps)
    vel = ee_velocity_from_joints(robot, q, qd)
    assert vel.shape == (10, 6)
    np.testing.assert_allclose(vel[:, :3], v_fd, atol=1e-6)
    np.testing.assert_allclose(vel[:, 3:], w_fd, atol=1e-6)


def test_joint1_rotation_is_w_cross_r(robot):
    q, _ = _trajectory(5, seed=2)
    qd = np.zeros_like(q)
    qd[:, 0] = 0.7
    vel = ee_velocity_from_joints(robot, q, qd)
    p = robot.frame_poses(q)[:, :3, 3]  # (T, 3); joint 1 axis is the base z axis through the origin
    w = np.array([0.0, 0.0, 0.7])
    np.testing.assert_allclose(vel[:, 3:], np.tile(w, (5, 1)), atol=1e-12)
    np.testing.assert_allclose(vel[:, :3], np.cross(w, p), atol=1e-12)


def test_shape_mismatch_raises(robot):
    with pytest.raises(ValueError):
        ee_velocity_from_joints(robot, np.zeros((3, 7)), np.zeros((3, 6)))


# ---------------------------------------------------------------- joint / ee velocity check


def test_exact_velocity_passes(robot):
    q, qd = _trajectory()
    v = ee_velocity_from_joints(robot, q, qd)[:, :3]
    res, m = joint_ee_velocity_check(robot, q, qd, v, P)
    assert res.passed and res.value < 1e-12
    assert res.name is Check.JOINT_EE_VELOCITY and res.severity is Severity.FLAG
    assert res.threshold == 0.25
    assert m["steps_used"] == int((np.linalg.norm(v, axis=1) >= P.min_speed_mps).sum()) >= 30
    json.dumps(m), json.dumps(res.to_json())


def test_scaled_velocity_flagged_by_its_gain(robot):
    q, qd = _trajectory()
    v = ee_velocity_from_joints(robot, q, qd)[:, :3]
    res, m = joint_ee_velocity_check(robot, q, qd, 1.5 * v, P)
    # the observed motion is 1.5 x J qd: gain 1.5, |gain - 1| = 0.5; per step |v - 1.5 v| / |1.5 v| = 1/3
    assert not res.passed
    assert res.value == pytest.approx(0.5, abs=1e-12) and m["gain"] == pytest.approx(1.5, abs=1e-12)
    assert m["cosine"] == pytest.approx(1.0, abs=1e-12)
    assert m["median_step_rel_error"] == pytest.approx(1 / 3, abs=1e-12)
    assert m["p90_step_rel_error"] == pytest.approx(1 / 3, abs=1e-12)
    assert "encoder" in res.detail and "URDF" in res.detail


def test_degrees_per_second_units_bug_is_flagged(robot):
    q, qd = _trajectory()
    v = ee_velocity_from_joints(robot, q, qd)[:, :3]
    res, m = joint_ee_velocity_check(robot, q, np.degrees(qd), v, P)  # velocities logged in deg/s
    assert not res.passed and m["gain"] == pytest.approx(np.pi / 180.0, rel=1e-9)


def test_zero_mean_noise_averages_out_of_the_gain(robot):
    q, qd = _trajectory()
    v = ee_velocity_from_joints(robot, q, qd)[:, :3]
    noise = np.random.default_rng(3).normal(0.0, 0.05, v.shape)  # 5 cm/s per axis
    res, m = joint_ee_velocity_check(robot, q, qd, v + noise, P)
    expected_gain = 1.0 + float(np.sum(v * noise) / np.sum(v * v))  # the least-squares gain, by hand
    assert res.passed and m["gain"] == pytest.approx(expected_gain, abs=1e-12)
    assert res.value == pytest.approx(abs(expected_gain - 1.0), abs=1e-12)


def test_joint2_encoder_offset_gives_expected_gain(robot):
    q, qd = _trajectory()
    q_true = q.copy()
    q_true[:, 1] += 0.05  # encoder reads 0.05 rad low on joint 2
    eps = 1e-6  # observed velocity from the true configuration, by finite differences of FK
    v_obs = (robot.frame_poses(q_true + eps * qd)[:, :3, 3] - robot.frame_poses(q_true - eps * qd)[:, :3, 3]) / (
        2 * eps
    )
    v_model = ee_velocity_from_joints(robot, q, qd)[:, :3]
    keep = np.linalg.norm(v_model, axis=1) >= P.min_speed_mps
    gain = np.sum(v_model[keep] * v_obs[keep]) / np.sum(v_model[keep] ** 2)
    expected = abs(gain - 1.0)
    assert expected < 0.25  # a 0.05 rad offset barely changes the speed: the joint_offset check's job
    res, _ = joint_ee_velocity_check(robot, q, qd, v_obs, P)
    assert res.passed and res.value == pytest.approx(expected, abs=1e-9)
    tight, _ = joint_ee_velocity_check(robot, q, qd, v_obs, GeometryParams(max_velocity_rel_error=expected / 2))
    assert not tight.passed and tight.value == pytest.approx(expected, abs=1e-9)


def test_slow_steps_are_excluded(robot):
    q, qd = _trajectory()
    qd[::3] *= 1e-3  # every third step nearly still
    v = ee_velocity_from_joints(robot, q, qd)[:, :3]
    v_obs = v.copy()
    slow = np.linalg.norm(v, axis=1) < P.min_speed_mps
    assert slow.sum() >= 10
    v_obs[slow] = [0.3, 0.0, 0.0]  # garbage at slow steps: would wreck the gain
    v_obs[5] = np.nan
    res, m = joint_ee_velocity_check(robot, q, qd, v_obs, P)
    assert res.passed and res.value < 1e-12
    assert m["steps_used"] == int((~slow & (np.arange(40) != 5)).sum()) and m["steps_total"] == 40


def test_marker_point_velocity_adds_the_rotation(robot):
    q, qd = _trajectory()
    twist = ee_velocity_from_joints(robot, q, qd)
    c = np.array([0.0, 0.0, 0.05])
    R = robot.frame_poses(q)[:, :3, :3]
    v_point = twist[:, :3] + np.cross(twist[:, 3:], R @ c)
    res, _ = joint_ee_velocity_check(robot, q, qd, v_point, P, point_in_ee=c)
    assert res.passed and res.value < 1e-12
    off, _ = joint_ee_velocity_check(robot, q, qd, v_point, P)  # compared at the ee origin instead
    assert off.value > 1e-6


def test_too_few_moving_steps_not_run(robot):
    q, qd = _trajectory(8)
    qd[4:] = 0.0  # four moving steps left
    v = ee_velocity_from_joints(robot, q, qd)[:, :3]
    res, m = joint_ee_velocity_check(robot, q, qd, 3.0 * v, P)
    assert res.passed and res.value is None and "not run" in res.detail
    assert m["steps_used"] == 4 and m["gain"] is None
    json.dumps(res.to_json())


# ---------------------------------------------------------------- depth vs FK


def _ray(u, v):
    return np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])


def _to_base(p_cam):
    return np.asarray(p_cam) @ T_BASE_CAM[:3, :3].T + T_BASE_CAM[:3, 3]


PIXELS = [(10, 12), (31, 31), (50, 20), (40, 55), (20, 40), (5, 60), (58, 8), (33, 17)]


def _plane(n=8, z=1.0):
    return np.full((n, H, W), z, dtype=np.float32)


def _sphere_depth(c, r, background=1.0):
    """Depth of a sphere (camera frame centre ``c``, radius ``r``) in front of a plane, by ray casting."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)  # (H, W, 3)
    b = d @ c  # ray: t d, |t d - c|^2 = r^2
    a = (d * d).sum(-1)
    disc = b * b - a * (c @ c - r * r)
    t = (b - np.sqrt(np.maximum(disc, 0))) / a  # near intersection; depth = t since d_z = 1
    return np.where(disc > 0, t, background).astype(np.float32)


def test_point_on_plane_is_zero():
    pts = _to_base([_ray(u, v) for u, v in PIXELS])  # on the z = 1 plane, at pixel centres
    res, m = depth_fk_check(_plane(), K, T_BASE_CAM, pts, P)
    assert res.passed and res.value < 1e-3 and m["frames_used"] == len(PIXELS)
    assert res.name is Check.DEPTH_FK and res.severity is Severity.FLAG and res.threshold == 0.02
    json.dumps(m), json.dumps(res.to_json())


def test_sub_pixel_points_on_plane_within_pixel_footprint():
    rng = np.random.default_rng(3)
    pts = _to_base([_ray(u, v) for u, v in rng.uniform(3, 60, (10, 2))])
    res, _ = depth_fk_check(_plane(10), K, T_BASE_CAM, pts, P)
    assert res.passed and res.value <= 0.71 * 1.0 / 200  # half a pixel diagonal at 1 m


def test_point_5cm_in_front_flagged():
    pts = _to_base([0.95 * _ray(u, v) for u, v in PIXELS])  # z = 0.95
    res, m = depth_fk_check(_plane(), K, T_BASE_CAM, pts, P)
    assert not res.passed and res.value == pytest.approx(0.05, abs=2e-3)
    assert "T_base_camera" in res.detail and m["p90_m"] >= m["median_m"]


def test_holes_and_outside_frames_skipped():
    depth = _plane()
    pts = _to_base([0.95 * _ray(u, v) for u, v in PIXELS])  # would all fail...
    for t, (u, v) in enumerate(PIXELS[:5]):
        depth[t, v - 3 : v + 4, u - 3 : u + 4] = 0.0  # ...but five of them sit on holes
    pts[5] = _to_base(_ray(-20, 30))  # projects left of the image
    pts[6] = _to_base(-_ray(30, 30))  # behind the camera
    pts[7] = _to_base(_ray(33, 17))  # the one usable frame, on the surface
    res, m = depth_fk_check(depth, K, T_BASE_CAM, pts, P)
    assert res.passed and res.value is None and "not run" in res.detail
    assert m["frames_skipped_hole"] == 5 and m["frames_skipped_outside"] == 2 and m["frames_used"] == 1
    res2, m2 = depth_fk_check(depth, K, T_BASE_CAM, pts, GeometryParams(min_depth_frames=1))
    assert res2.passed and res2.value < 1e-3 and m2["frames_used"] == 1


def test_nan_depth_and_points_are_holes():
    depth = _plane()
    pts = _to_base([_ray(u, v) for u, v in PIXELS])
    u, v = PIXELS[0]
    depth[0, v - 3 : v + 4, u - 3 : u + 4] = np.nan
    pts[1] = np.nan
    _, m = depth_fk_check(depth, K, T_BASE_CAM, pts, P)
    assert m["frames_skipped_hole"] == 1 and m["frames_skipped_outside"] == 1 and m["frames_used"] == 6


def _sphere_episode(shift_px=0):
    r = 0.04
    centres = [0.8 * _ray(u, v) for u, v in PIXELS[:6]]
    depth = np.stack([_sphere_depth(c, r) for c in centres])  # (6, H, W)
    depth = np.roll(depth, shift_px, axis=2)  # depth misaligned by shift_px columns
    return depth, _to_base(centres), r


def test_sphere_centre_with_surface_offset_is_zero():
    depth, pts, r = _sphere_episode()
    res, _ = depth_fk_check(depth, K, T_BASE_CAM, pts, P, surface_offset_m=r)
    assert res.passed and res.value < 1e-6
    raw, _ = depth_fk_check(depth, K, T_BASE_CAM, pts, P)  # without the offset: the radius, flagged
    assert not raw.passed and raw.value == pytest.approx(r, abs=1e-6)


def test_one_pixel_misalignment_still_passes():
    depth, pts, r = _sphere_episode(shift_px=1)
    res, _ = depth_fk_check(depth, K, T_BASE_CAM, pts, P, surface_offset_m=r)
    assert res.passed and 1e-4 < res.value < 0.01  # one pixel at 0.8 m is 4 mm
    plane = np.roll(_plane(), 1, axis=1)
    res2, _ = depth_fk_check(plane, K, T_BASE_CAM, _to_base([_ray(u, v) for u, v in PIXELS]), P)
    assert res2.passed


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        depth_fk_check(_plane(3), K, T_BASE_CAM, np.zeros((4, 3)), P)


# ---------------------------------------------------------------- marker track from depth


def test_marker_track_back_projects_pixel_and_depth():
    # a sphere of radius 2 cm centred at a known base point: the camera sees its near surface
    u, v, z_surface = 20.3, 40.7, 1.1  # the marker's pixel, and the depth (z) of its near surface point
    ray = _ray(u, v)
    c_cam = z_surface * ray + 0.02 * ray / np.linalg.norm(ray)  # the centre is 2 cm behind it along the ray
    c_base = T_BASE_CAM[:3, :3] @ c_cam + T_BASE_CAM[:3, 3]
    depth = np.full((2, H, W), z_surface, dtype=np.float32)
    depth[1] = 0.0  # the second frame sees a hole
    seen = np.array([[u, v], [u, v]])
    track = marker_track_from_depth(seen, depth, K, T_BASE_CAM, P, surface_offset_m=0.02)
    np.testing.assert_allclose(track[0], c_base, atol=1e-5)  # float32 depth
    assert np.isnan(track[1]).all()
    gone = marker_track_from_depth(np.full((1, 2), np.nan), depth[:1], K, T_BASE_CAM, P)
    assert np.isnan(gone).all()


def test_rows_of_a_depth_stack_give_what_a_copy_of_those_frames_gives():
    """The consistency stage passes the aligned stack and the frames' rows, not a copy of the frames."""
    depth = _plane(12)
    for t in range(12):
        depth[t] *= 1.0 + 0.01 * t  # each frame its own plane
    depth[4, 20:40, 20:40] = 0.0
    rows = np.array([1, 4, 7, 11, 9])
    pts = _to_base([_ray(u, v) for u, v in PIXELS[:5]])
    copied = depth_fk_check(depth[rows], K, T_BASE_CAM, pts, GeometryParams(min_depth_frames=1))
    by_rows = depth_fk_check(depth, K, T_BASE_CAM, pts, GeometryParams(min_depth_frames=1), rows=rows)
    assert by_rows[0] == copied[0] and by_rows[1] == copied[1] and by_rows[1]["frames_total"] == 5
    assert by_rows[1]["frames_skipped_hole"] == 1  # frame 4's hole, where PIXELS[1] lands
    seen = np.array(PIXELS[:5], dtype=float)
    np.testing.assert_array_equal(
        marker_track_from_depth(seen, depth, K, T_BASE_CAM, P, rows=rows),
        marker_track_from_depth(seen, depth[rows], K, T_BASE_CAM, P),
    )
    with pytest.raises(ValueError, match="gripper points"):
        depth_fk_check(depth, K, T_BASE_CAM, pts, P, rows=rows[:3])
