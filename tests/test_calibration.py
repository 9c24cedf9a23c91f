from datetime import UTC, datetime
from pathlib import Path

import pytest
import yaml

from tasks.calibration import CalibrationError, index_calibrations, resolve_urdf
from tasks.paths import CONF_ROOT

BASE = {
    "rig_id": "rig-a",
    "calibration_id": "2026-12-01",
    "valid_from": "2026-12-01T00:00:00Z",
    "revision": 1,
    "robot": {"urdf": "robots/panda/panda.urdf", "ee_frame": "panda_hand_tcp"},
    "cameras": {
        "rgb_primary": {
            "width": 4,
            "height": 4,
            "K": [[2, 0, 2], [0, 2, 2], [0, 0, 1]],
            "mount": "static",
            "T_base_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
            "clock_offset_ns": -5,
        },
        "depth_primary": {"aligned_to": "rgb_primary", "depth_scale": 0.001, "clock_offset_ns": -7},
    },
    "force_torque": {"zero_offset": [1, 2, 3, 0, 0, 0], "range": [100, 100, 200, 10, 10, 10], "clock_offset_ns": 3},
}


def _write(root: Path, rig: str, name: str, **over) -> Path:
    p = root / rig / f"{name}.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump({**BASE, "rig_id": rig, **over}))
    return p


def t(day: int, hour: int = 12) -> datetime:
    return datetime(2026, 12, day, hour, tzinfo=UTC)


def test_resolution_latest_valid_from_then_highest_revision(tmp_path: Path):
    _write(tmp_path, "rig-a", "2026-12-01")
    _write(tmp_path, "rig-a", "2026-12-01-r2", revision=2)
    _write(tmp_path, "rig-a", "2026-12-05", calibration_id="2026-12-05", valid_from="2026-12-05T00:00:00Z")
    ix = index_calibrations(tmp_path)
    assert ix.errors == {}
    assert ix.resolve("rig-a", t(2)).path.name == "2026-12-01-r2.yaml"
    assert ix.resolve("rig-a", t(5, 0)).path.name == "2026-12-05.yaml"  # at valid_from exactly
    with pytest.raises(CalibrationError, match="no calibration for rig 'rig-a' valid at 2026-11-30"):
        ix.resolve("rig-a", datetime(2026, 11, 30, tzinfo=UTC))


def test_offsets_and_scales():
    from tasks.calibration import Calibration

    c = Calibration.model_validate(BASE)
    assert c.clock_offsets() == {"rgb_primary": -5, "depth_primary": -7, "force_torque": 3}
    assert c.depth_scales() == {"depth_primary": 0.001}


def test_broken_files_reported_and_only_affect_their_rig(tmp_path: Path):
    _write(tmp_path, "rig-a", "good")
    (tmp_path / "rig-b").mkdir()
    (tmp_path / "rig-b" / "bad.yaml").write_text("rig_id: rig-b\nrevision: [1\n")
    _write(tmp_path, "rig-c", "wrong-folder", rig_id="rig-z")
    p = _write(tmp_path, "rig-d", "missing-key")
    data = yaml.safe_load(p.read_text())
    del data["robot"]
    p.write_text(yaml.safe_dump(data))
    ix = index_calibrations(tmp_path)
    assert ix.resolve("rig-a", t(2)).calib.rig_id == "rig-a"
    errs = {Path(k).name: v for k, v in ix.errors.items()}
    assert "not valid YAML at line 3, column 1" in errs["bad.yaml"]
    assert "rig_id 'rig-z' does not match its folder 'rig-c'" in errs["wrong-folder.yaml"]
    assert "key 'robot': Field required" in errs["missing-key.yaml"]
    with pytest.raises(CalibrationError, match="unusable calibration files for this rig"):
        ix.resolve("rig-b", t(2))


def test_reference_rig_calibration(reference_rig: Path):
    ix = index_calibrations(reference_rig / "calib")
    cf = ix.resolve("rig-ref", datetime(2026, 12, 2, 9, tzinfo=UTC))
    assert cf.calib.clock_offsets()["rgb_primary"] == -2718281828
    assert resolve_urdf(reference_rig / "calib", CONF_ROOT, cf.calib.robot.urdf).parent.parent.parent.name == "calib"


def test_urdf_falls_back_to_conf_and_refuses_escape(tmp_path: Path):
    assert resolve_urdf(tmp_path, CONF_ROOT, "robots/panda/panda.urdf") == CONF_ROOT / "robots/panda/panda.urdf"
    with pytest.raises(CalibrationError, match="without '..'"):
        resolve_urdf(tmp_path, CONF_ROOT, "../../etc/passwd")
