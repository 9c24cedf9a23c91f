"""Consistency checks composed over an episode's cameras (not yet a pipeline stage)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tasks.config import ConsistencyConfig
from tasks.consistency import consistency_checks, params
from tasks.offline import prepare


def _checks(path: Path, calib_root: Path):
    p = prepare(path, calib_root)
    projection, geometry = params(ConsistencyConfig())  # the shipped defaults
    return consistency_checks(p.aligned, p.robot, p.calib, projection=projection, geometry=geometry).checks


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
