"""The kinematics stage's pure function on small aligned episodes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tasks.config import FeaturesConfig, KinematicsConfig
from tasks.derive import derive
from tasks.episode import AlignedEpisode, AlignedStream, NativeStream
from tasks.kinematics import KinematicsError, load_robot
from tasks.paths import CONF_ROOT
from tasks.vocab import ActionSource, GripperPolarity

ROBOT = load_robot(CONF_ROOT / "robots/panda/panda.urdf", "panda_hand_tcp")
HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
T = 30


def _s(data: np.ndarray) -> AlignedStream:
    n = data.shape[0]
    return AlignedStream(data, np.arange(n), np.zeros(n, np.int64), np.ones(n, bool))


def _episode(q: np.ndarray, extra: dict[str, np.ndarray] | None = None, actions=None) -> AlignedEpisode:
    grid = np.arange(T, dtype=np.int64) * 100_000_000
    width = np.full((T, 1), 0.08)
    obs = {"joint_positions": _s(q), "gripper_width": _s(width), **{k: _s(v) for k, v in (extra or {}).items()}}
    native = {"gripper_width": NativeStream(width, grid), "joint_positions": NativeStream(q, grid)}
    return AlignedEpisode("ep", grid, 10.0, obs, {k: _s(v) for k, v in (actions or {}).items()}, native)


def _q() -> np.ndarray:
    s = np.linspace(0, 1, T)[:, None]
    return HOME + 0.3 * np.sin(2 * np.pi * s) * np.array([1, 0.5, -1, 0.5, 1, 0.5, 1])


def test_recorded_ee_pose_disagreement_and_derived_joint_velocities():
    q = _q()
    fk = ROBOT.fk(q)
    recorded = fk.copy()
    recorded[:, 2] += 0.01  # the rig's own ee_pose sits 1 cm higher
    recorded[:, 3:] = (Rotation.from_euler("z", 2, degrees=True) * Rotation.from_quat(fk[:, 3:])).as_quat()
    d = derive(
        _episode(q, {"ee_pose": recorded}),
        ROBOT,
        kin=KinematicsConfig(),
        features=FeaturesConfig(),
        max_gripper_width=0.08,
    )
    np.testing.assert_allclose(d.groups["kinematics"]["fk_vs_recorded_position_m"], 0.01, atol=1e-12)
    np.testing.assert_allclose(d.groups["kinematics"]["fk_vs_recorded_angle_rad"], np.radians(2), atol=1e-9)
    assert d.info["fk_vs_recorded"]["position_m"]["max"] == pytest.approx(0.01, abs=1e-12)
    assert d.groups["features"]["joint_velocities"].shape == (T, 7)  # not recorded: derived by SG
    assert d.info["quality"]["n_grasps"] == 0 and d.info["quality"]["max_force_n"] is None
    assert "contact" not in d.groups["features"]  # no force-torque stream


def test_commanded_source_and_polarity():
    q = _q()
    cmd = np.concatenate([q[1:], q[-1:]]) + 0.01
    grip = np.r_[np.zeros(10), np.ones(20)][:, None]
    ep = _episode(q, actions={"joint_positions_cmd": cmd, "gripper_cmd": grip})
    kin = KinematicsConfig(action_source=ActionSource.COMMANDED, gripper_polarity=GripperPolarity.CLOSED_IS_1)
    d = derive(ep, ROBOT, kin=kin, features=FeaturesConfig(), max_gripper_width=0.08)
    a = d.groups["kinematics"]["action"]
    target = ROBOT.fk(cmd)
    np.testing.assert_allclose(a[:, :3], target[:, :3] - d.groups["kinematics"]["ee_pose"][:, :3], atol=1e-12)
    np.testing.assert_array_equal(a[:, 6], grip[:, 0])  # closed_is_1 keeps the contract's 1 = closed
    np.testing.assert_array_equal(d.groups["kinematics"]["action_joint"], cmd)
    assert d.info["sources"] == {"gripper": "gripper_cmd", "action_joint": "joint_positions_cmd", "action": "commanded"}
    d2 = derive(ep, ROBOT, kin=KinematicsConfig(), features=FeaturesConfig(), max_gripper_width=0.08)
    np.testing.assert_array_equal(d2.groups["kinematics"]["action"][:, 6], 1 - grip[:, 0])  # default: 1 = open
    assert d2.info["sources"]["action"] == "measured"


def test_joint_stream_width_must_match_the_urdf():
    with pytest.raises(
        KinematicsError, match=r"joint_positions has 6 columns but the URDF's arm has 7 joints \(panda_joint1"
    ):
        derive(_episode(_q()[:, :6]), ROBOT, kin=KinematicsConfig(), features=FeaturesConfig(), max_gripper_width=0.08)
