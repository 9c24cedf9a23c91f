"""Consistency checks composed over an episode's cameras (not yet a pipeline stage)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import pytest

from tasks import align as align_mod
from tasks.calibration import index_calibrations, resolve_urdf
from tasks.config import ConsistencyConfig
from tasks.consistency import consistency_checks, params
from tasks.kinematics import load_robot
from tasks.paths import CONF_ROOT
from tasks.raw_format import read_raw_episode


def _checks(path: Path, calib_root: Path):
    raw = read_raw_episode(path)
    when = datetime.fromisoformat(raw.metadata["recorded_at"].replace("Z", "+00:00"))
    c = index_calibrations(calib_root).resolve(raw.metadata["rig_id"], when).calib
    aligned = align_mod.align(
        raw,
        c.clock_offsets(),
        control_hz=10,
        required=("rgb_primary", "joint_positions", "gripper_width"),
        max_staleness_periods=4,
        depth_scales=c.depth_scales(),
        ft_zero_offset=c.force_torque.zero_offset,
    )
    robot = load_robot(resolve_urdf(calib_root, CONF_ROOT, c.robot.urdf), c.robot.ee_frame)
    projection, geometry = params(ConsistencyConfig())  # the shipped defaults
    return consistency_checks(aligned, robot, c, projection=projection, geometry=geometry).checks


def test_reference_rig_is_consistent(reference_rig: Path):
    for path in sorted((reference_rig / "raw").glob("*/*.h5")):
        checks = _checks(path, reference_rig / "calib")
        assert {"ee_projection.rgb_primary", "depth_fk.depth_primary"} <= set(checks), path.name
        assert all(c.passed for c in checks.values()), (path.name, {k: c.value for k, c in checks.items()})
        assert checks["ee_projection.rgb_primary"].value < 5.0  # px, on 256x256 (measured ~3.4)
        assert checks["depth_fk.depth_primary"].value < 0.02  # m (measured ~0.016)


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> tuple[Path, dict]:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("sim")
    return root, simulate(root, episodes=3, seed=5, faults="depth_bias", image_size=64)


def test_clean_simulated_episode_passes_and_depth_bias_is_flagged(sim):
    root, labels = sim
    seen = set()
    for stem, truth in labels["episodes"].items():
        checks = _checks(next((root / "raw").rglob(f"{stem}.h5")), root / "calib")
        if "depth_primary" not in truth["streams"]:
            continue
        depth = checks["depth_fk.depth_primary"]
        if truth["faults"] == ["depth_bias"]:
            assert not depth.passed and depth.value > 0.02, depth
            seen.add("depth_bias")
        else:
            assert all(c.passed for c in checks.values()), {k: c.value for k, c in checks.items()}
            assert checks["ee_projection.rgb_primary"].value < 1.0 and depth.value < 0.01
            seen.add("clean")
    assert seen == {"depth_bias", "clean"}
