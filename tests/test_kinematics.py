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
