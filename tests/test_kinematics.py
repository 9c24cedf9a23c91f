import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tasks.actions import delta_ee_actions, gripper_closedness
from tasks.kinematics import KinematicsError, continuous_quaternions, load_robot
from tasks.paths import CONF_ROOT

URDF = CONF_ROOT / "robots" / "panda" / "panda.urdf"


def _chain_fk(urdf: Path, q: np.ndarray, tip: str) -> np.ndarray:
    """Independent FK: multiply the URDF's joint origins and axis rotations by hand."""
    root = ET.parse(urdf).getroot()
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    chain = []
    link = tip
    while link in by_child:
        j = by_child[link]
        chain.append(j)
        link = j.find("parent").get("link")
    T = np.eye(4)
    qi = iter(q)
    for j in reversed(chain):
        o = j.find("origin")
        xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
        rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
        A = np.eye(4)
        A[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
        A[:3, 3] = xyz
        T = T @ A
        if j.get("type") == "revolute":
            axis = np.array([float(v) for v in j.find("axis").get("xyz").split()])
            R = np.eye(4)
            R[:3, :3] = Rotation.from_rotvec(axis * next(qi)).as_matrix()
            T = T @ R
    return T


def test_fk_matches_hand_built_chain():
    robot = load_robot(URDF, "panda_hand_tcp")
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.5, 1.5, size=(5, 7))
    ee = robot.fk(q)
    for t in range(5):
        T = _chain_fk(URDF, q[t], "panda_hand_tcp")
        np.testing.assert_allclose(ee[t, :3], T[:3, 3], atol=1e-9)
        R = Rotation.from_quat(ee[t, 3:]).as_matrix()
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)


def test_unknown_frame_and_joint_are_named():
    with pytest.raises(KinematicsError, match="ee_frame 'panda_tool' is not in the URDF"):
        load_robot(URDF, "panda_tool")
    with pytest.raises(KinematicsError, match=r"joint names \['joint_a'\] are not in the URDF"):
        load_robot(URDF, "panda_hand_tcp", ("joint_a",))


def test_quaternion_continuity():
    q = np.array([[0, 0, 0, 1.0], [0, 0, 0, -1.0], [0, 0, 0.1, -0.99]])
    np.testing.assert_array_equal(continuous_quaternions(q), [[0, 0, 0, 1.0], [0, 0, 0, 1.0], [0, 0, -0.1, 0.99]])


def test_delta_action_literal():
    rz90 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    ee = np.array([[0.1, 0.2, 0.3, 0, 0, 0, 1], [0.15, 0.2, 0.25, *rz90]])
    a = delta_ee_actions(ee, np.array([0.0, 1.0]))
    np.testing.assert_allclose(a[0], [0.05, 0.0, -0.05, 0, 0, np.pi / 2, 0.0], atol=1e-12)
    np.testing.assert_allclose(a[1], [0, 0, 0, 0, 0, 0, 1.0])


def test_rotation_delta_is_in_base_frame():
    # R_cur = 90 deg about x; R_next = rz(10 deg) * R_cur: the base-frame delta is 10 deg about z
    r_cur = Rotation.from_euler("x", 90, degrees=True)
    r_next = Rotation.from_euler("z", 10, degrees=True) * r_cur
    ee = np.array([[0, 0, 0, *r_cur.as_quat()], [0, 0, 0, *r_next.as_quat()]])
    np.testing.assert_allclose(delta_ee_actions(ee, np.zeros(2))[0, 3:6], [0, 0, np.radians(10)], atol=1e-12)


def test_gripper_closedness():
    np.testing.assert_allclose(gripper_closedness(np.array([0.08, 0.04, 0.0, 0.1]), 0.08), [0, 0.5, 1, 0])


# Franka's published modified (Craig) DH parameters: (a_{i-1}, d_i, alpha_{i-1}); the flange is row 8.
PANDA_DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
    (0.0, 0.107, 0.0),
]


def _dh_flange(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for (a, d, alpha), theta in zip(PANDA_DH, [*q, 0.0], strict=True):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        T = T @ np.array(
            [
                [ct, -st, 0, a],
                [st * ca, ct * ca, -sa, -d * sa],
                [st * sa, ct * sa, ca, d * ca],
                [0, 0, 0, 1],
            ]
        )
    return T


def test_fk_matches_published_dh_parameters():
    robot = load_robot(URDF, "panda_hand_tcp")
    rng = np.random.default_rng(7)
    q = rng.uniform(-2.0, 2.0, size=(8, 7))
    flange = robot.frame_poses(q, "panda_link8")  # (8, 4, 4)
    tcp = robot.fk(q)  # (8, 7)
    for t in range(8):
        T = _dh_flange(q[t])
        np.testing.assert_allclose(flange[t, :3, 3], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(flange[t, :3, :3], T[:3, :3], atol=1e-6)
        # the hand is the flange turned -45 deg about z; the TCP is 0.1034 m further along z
        hand = T @ np.block([[Rotation.from_euler("z", -np.pi / 4).as_matrix(), np.zeros((3, 1))], [0, 0, 0, 1]])
        np.testing.assert_allclose(tcp[t, :3], hand[:3, :3] @ [0, 0, 0.1034] + hand[:3, 3], atol=1e-6)
        np.testing.assert_allclose(Rotation.from_quat(tcp[t, 3:]).as_matrix(), hand[:3, :3], atol=1e-6)


def test_delta_actions_integrate_back_to_the_fk_trajectory():
    from tasks.actions import integrate_delta_actions

    robot = load_robot(URDF, "panda_hand_tcp")
    s = np.linspace(0, 1, 60)[:, None]
    q = np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785]) + np.sin(2 * np.pi * s) * [0.6, 0.4, -0.5, 0.3, 1.2, 0.5, 2.5]
    ee = robot.fk(q)  # (60, 7)
    replay = integrate_delta_actions(ee[0], delta_ee_actions(ee, np.zeros(60)))
    np.testing.assert_allclose(replay[:, :3], ee[:, :3], atol=1e-6)
    angle = (Rotation.from_quat(replay[:, 3:]) * Rotation.from_quat(ee[:, 3:]).inv()).magnitude()
    assert angle.max() < 1e-6


def test_delta_to_commanded_target():
    from tasks.actions import delta_to_target

    cur = np.array([[0.0, 0.0, 0.0, 0, 0, 0, 1.0]])
    tgt = np.array([[0.01, -0.02, 0.0, *Rotation.from_euler("y", 5, degrees=True).as_quat()]])
    np.testing.assert_allclose(
        delta_to_target(cur, tgt, np.array([1.0]))[0], [0.01, -0.02, 0.0, 0.0, np.radians(5), 0.0, 1.0], atol=1e-12
    )


def test_gripper_polarity():
    from tasks.actions import gripper_channel
    from tasks.vocab import GripperPolarity

    closed = np.array([0.0, 0.25, 1.0])
    np.testing.assert_allclose(gripper_channel(closed, GripperPolarity.OPEN_IS_1), [1.0, 0.75, 0.0])
    np.testing.assert_allclose(gripper_channel(closed, GripperPolarity.CLOSED_IS_1), [0.0, 0.25, 1.0])


def test_pose_disagreement_literal():
    from tasks.kinematics import pose_disagreement

    fk = np.array([[0.0, 0.0, 0.0, 0, 0, 0, 1.0], [1.0, 0, 0, 0, 0, 0, 1.0]])
    rec = np.array(
        [[0.0, 0.03, 0.04, 0, 0, 0, 1.0], [1.0, 0, 0, *Rotation.from_euler("x", 10, degrees=True).as_quat()]]
    )
    pos, ang = pose_disagreement(fk, rec)
    np.testing.assert_allclose(pos, [0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(ang, [0.0, np.radians(10)], atol=1e-12)


def test_conventions_manifest_follows_config():
    from tasks.config import PipelineConfig
    from tasks.conventions import conventions

    m = conventions(PipelineConfig())
    assert m["quaternion_order"] == "xyzw"
    assert m["actions"]["action"]["rotation"] == "rotation vector (axis * angle, rad) of R[t+1] · R[t]^T, base frame"
    assert m["actions"]["action"]["gripper"]["polarity"] == "1 = open, 0 = closed"
    assert m["actions"]["action"]["kind"] == "delta" and m["actions"]["action_joint"]["kind"] == "absolute"
    flipped = conventions(PipelineConfig.model_validate({"kinematics": {"gripper_polarity": "closed_is_1"}}))
    assert flipped["actions"]["action"]["gripper"]["polarity"] == "1 = closed, 0 = open"
