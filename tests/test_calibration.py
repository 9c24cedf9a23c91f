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
    assert errs["missing-key.yaml"] == (
        f"{p}: key 'robot' is missing; add it to missing-key.yaml (contract 1.2 lists the keys)"
    )
    with pytest.raises(CalibrationError, match="bad.yaml: not valid YAML at line 3, column 1"):
        ix.resolve("rig-b", t(2))
    # a file naming another rig is not this rig's calibration (contract 1.2): reported, blocks nothing
    assert set(ix.broken) == {"rig-b", "rig-d"}
    with pytest.raises(CalibrationError, match="unusable calibration files for this rig"):
        ix.resolve("rig-c", t(2))


def _broken(root: Path, rig: str, name: str, drop: str, **over) -> Path:
    """A calibration of ``rig`` without the dotted key ``drop`` (e.g. ``cameras.rgb_primary.K``)."""
    p = _write(root, rig, name, **over)
    data = yaml.safe_load(p.read_text())
    *parents, leaf = drop.split(".")
    node = data
    for k in parents:
        node = node[k]
    del node[leaf]
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize(
    ("drop", "message"),
    [
        ("cameras", "key 'cameras' is missing; add it to {name} (contract 1.2 lists the keys)"),
        (
            "cameras.rgb_primary.K",
            "key 'cameras.rgb_primary.K' is missing; add it to {name} (contract 1.2 lists the keys)",
        ),
        ("cameras.depth_primary.depth_scale", "key 'cameras.depth_primary.depth_scale' is missing; add it to {name}"),
        ("cameras.rgb_primary.T_base_camera", "key 'cameras.rgb_primary': a static camera needs T_base_camera"),
        ("valid_from", "key 'valid_from' is missing; add it to {name} (contract 1.2 lists the keys)"),
    ],
)
def test_missing_key_names_the_file_and_the_dotted_key(tmp_path: Path, drop: str, message: str):
    _write(tmp_path, "rig-a", "2026-11-01", valid_from="2026-11-01T00:00:00Z")
    p = _broken(tmp_path, "rig-a", "2026-12-01", drop)
    ix = index_calibrations(tmp_path)
    assert ix.errors[str(p)].startswith(f"{p}: " + message.format(name=p.name))
    assert ix.errors[str(p)].count(f"{p}: ") == 1  # one problem, one line (a camera is color or depth, not both)
    with pytest.raises(CalibrationError) as err:  # in force on Dec 2 if it loaded: never the Nov 1 file instead
        ix.resolve("rig-a", t(2))
    assert str(err.value).startswith(ix.errors[str(p)] + "; so rig 'rig-a' has no usable calibration")
    assert str(err.value).endswith(
        f"once the file loads, rebuild (or move it out of {p.parent}/ if it is not a calibration)"
    )


def test_broken_file_blocks_only_the_episodes_it_may_apply_to(tmp_path: Path):
    """An unusable file rejects exactly the episodes it would be in force for; unknown valid_from: all of its rig."""
    _write(tmp_path, "rig-a", "2026-12-01")
    later = _broken(
        tmp_path, "rig-a", "2026-12-05", "cameras", calibration_id="2026-12-05", valid_from="2026-12-05T00:00:00Z"
    )
    lower = _broken(tmp_path, "rig-a", "2026-12-01-r0", "robot", revision=0)  # lower revision: superseded
    _write(tmp_path, "rig-a", "2026-12-08", calibration_id="2026-12-08", valid_from="2026-12-08T00:00:00Z")
    _write(tmp_path, "rig-b", "2026-12-01", rig_id="rig-b")
    ix = index_calibrations(tmp_path)
    assert set(ix.errors) == {str(later), str(lower)}
    assert ix.resolve("rig-a", t(4)).path.name == "2026-12-01.yaml"  # before the broken file's valid_from
    with pytest.raises(CalibrationError) as err:
        ix.resolve("rig-a", t(6))
    assert str(err.value) == (
        f"{later}: key 'cameras' is missing; add it to 2026-12-05.yaml (contract 1.2 lists the keys); "
        "so rig 'rig-a' has no usable calibration for an episode recorded at 2026-12-06T12:00:00+00:00: "
        "with valid_from 2026-12-05T00:00:00+00:00 and revision 1 it is the one in force; "
        f"once the file loads, rebuild (or move it out of {later.parent}/ if it is not a calibration)"
    )
    assert ix.resolve("rig-a", t(9)).path.name == "2026-12-08.yaml"  # superseded by a later valid_from
    # a YAML syntax error hides valid_from: every episode of rig-a, before and after, and only rig-a
    (tmp_path / "rig-a" / "2026-12-03.yaml").write_text("rig_id: rig-a\nvalid_from: [2026-12-03\n")
    ix = index_calibrations(tmp_path)
    for day in (1, 4, 9):
        with pytest.raises(
            CalibrationError,
            match=r"2026-12-03.yaml: not valid YAML at line 3, column 1: .*"
            r"its valid_from cannot be read, so it may be the one in force for any episode of the rig",
        ):
            ix.resolve("rig-a", t(day))
    assert ix.resolve("rig-b", t(2)).path.name == "2026-12-01.yaml"
    assert ix.ignored("rig-b") == []


def test_broken_file_reported_even_when_no_episode_depends_on_it(tmp_path: Path):
    _write(tmp_path, "rig-a", "2026-12-01")
    later = _broken(tmp_path, "rig-a", "2026-12-20", "robot", valid_from="2026-12-20T00:00:00Z")
    ix = index_calibrations(tmp_path)
    assert ix.resolve("rig-a", t(2)).path.name == "2026-12-01.yaml"
    assert ix.ignored("rig-a") == [ix.errors[str(later)]]  # named in those episodes' warnings


def test_reference_rig_calibration(reference_rig: Path):
    ix = index_calibrations(reference_rig / "calib")
    cf = ix.resolve("rig-ref", datetime(2026, 12, 2, 9, tzinfo=UTC))
    assert cf.calib.clock_offsets()["rgb_primary"] == -2718281828
    assert resolve_urdf(reference_rig / "calib", CONF_ROOT, cf.calib.robot.urdf).parent.parent.parent.name == "calib"


def test_urdf_falls_back_to_conf_and_refuses_escape(tmp_path: Path):
    assert resolve_urdf(tmp_path, CONF_ROOT, "robots/panda/panda.urdf") == CONF_ROOT / "robots/panda/panda.urdf"
    with pytest.raises(CalibrationError, match="without '..'"):
        resolve_urdf(tmp_path, CONF_ROOT, "../../etc/passwd")
