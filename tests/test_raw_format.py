from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from tasks.raw_format import RawEpisodeError, read_raw_episode, write_raw_episode
from tasks.vocab import Check
from tests.factories import make_episode


def _with_encoding(ep, encoding: str, color_order: str):
    rgb = ep.observations["rgb_primary"]
    s = replace(rgb, attrs={**rgb.attrs, "encoding": encoding, "color_order": color_order})
    return replace(ep, observations={**ep.observations, "rgb_primary": s})


@pytest.mark.parametrize("color_order", ["rgb", "bgr"])
@pytest.mark.parametrize("encoding", ["raw", "png"])
def test_lossless_roundtrip_any_encoding_and_order(tmp_path: Path, encoding: str, color_order: str):
    ep = _with_encoding(make_episode(), encoding, color_order)
    path = tmp_path / "sess-1" / "ep-0001.h5"
    write_raw_episode(path, ep)
    back = read_raw_episode(path)
    np.testing.assert_array_equal(back.observations["rgb_primary"].data, ep.observations["rgb_primary"].data)
    np.testing.assert_array_equal(back.observations["depth_primary"].data, ep.observations["depth_primary"].data)
    assert back.metadata == ep.metadata
    assert back.language_instruction == ep.language_instruction
    assert back.observations["joint_positions"].attrs["names"][0] == "panda_joint1"


def test_bgr_on_disk_is_rgb_in_memory(tmp_path: Path):
    ep = _with_encoding(make_episode(), "raw", "bgr")
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, ep)
    with h5py.File(path) as f:
        on_disk = f["observations/rgb_primary/data"][()]
    np.testing.assert_array_equal(on_disk[..., ::-1], ep.observations["rgb_primary"].data)


def test_jpeg_decodes_close(tmp_path: Path):
    ep = make_episode()
    flat = np.zeros_like(ep.observations["rgb_primary"].data)
    flat[..., 0] = 200  # a flat red image survives JPEG almost exactly
    s = replace(
        ep.observations["rgb_primary"],
        data=flat,
        attrs={**ep.observations["rgb_primary"].attrs, "encoding": "jpeg", "color_order": "bgr"},
    )
    ep = replace(ep, observations={**ep.observations, "rgb_primary": s})
    write_raw_episode(tmp_path / "s" / "ep-0001.h5", ep)
    back = read_raw_episode(tmp_path / "s" / "ep-0001.h5").observations["rgb_primary"].data
    assert np.abs(back.astype(int) - flat.astype(int)).max() <= 3


def test_reference_rig_reads_rgb(reference_rig: Path):
    path = reference_rig / "raw" / "sess-20261204-2" / "ref7-e0016.h5"
    ep = read_raw_episode(path)
    assert ep.episode_id == "ref7-e0016"
    assert set(ep.observations) == {
        "rgb_primary",
        "rgb_wrist",
        "depth_primary",
        "joint_positions",
        "joint_velocities",
        "gripper_width",
        "force_torque",
    }
    with h5py.File(path) as f:
        first = f["observations/rgb_primary/data"][0]
    np.testing.assert_array_equal(ep.observations["rgb_primary"].data[0], first[..., ::-1])
    assert ep.observations["rgb_primary"].device_timestamps_ns.shape == (244,)


def test_truncated_file_is_an_error_naming_the_file(tmp_path: Path):
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, make_episode())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RawEpisodeError) as e:
        read_raw_episode(path)
    assert e.value.check == Check.READABLE
    assert str(path) in str(e.value) and "re-copy it from the rig" in str(e.value)


def test_not_hdf5(tmp_path: Path):
    path = tmp_path / "ep-0001.h5"
    path.write_text("hello")
    with pytest.raises(RawEpisodeError, match="not a readable HDF5 episode") as e:
        read_raw_episode(path)
    assert e.value.check == Check.READABLE


@pytest.mark.parametrize(
    ("eid", "why"),
    [
        ("../../etc/x", "does not match"),
        ("ep-0002", "disagrees with the file name 'ep-0001.h5'"),
    ],
)
def test_bad_episode_id(tmp_path: Path, eid: str, why: str):
    ep = make_episode()
    ep = replace(ep, metadata={**ep.metadata, "episode_id": eid})
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, ep)
    with pytest.raises(RawEpisodeError, match=why) as e:
        read_raw_episode(path)
    assert e.value.check == Check.EPISODE_ID


def test_missing_metadata_keys_listed(tmp_path: Path):
    ep = make_episode()
    meta = {k: v for k, v in ep.metadata.items() if k not in ("rig_id", "success")}
    write_raw_episode(tmp_path / "s" / "ep-0001.h5", replace(ep, metadata=meta))
    with pytest.raises(RawEpisodeError, match=r"lacks required key\(s\) \['rig_id', 'success'\]") as e:
        read_raw_episode(tmp_path / "s" / "ep-0001.h5")
    assert e.value.check == Check.METADATA


def test_length_mismatch(tmp_path: Path):
    ep = make_episode()
    gw = ep.observations["gripper_width"]
    bad = replace(gw, timestamps_ns=gw.timestamps_ns[:-3])
    write_raw_episode(
        tmp_path / "s" / "ep-0001.h5", replace(ep, observations={**ep.observations, "gripper_width": bad})
    )
    with pytest.raises(RawEpisodeError, match="gripper_width/data has 200 samples but timestamps_ns has 197"):
        read_raw_episode(tmp_path / "s" / "ep-0001.h5")


def test_write_is_atomic_no_partial_file_on_failure(tmp_path: Path):
    ep = make_episode()
    bad = replace(ep.observations["rgb_primary"], attrs={**ep.observations["rgb_primary"].attrs, "encoding": "gif?"})
    path = tmp_path / "s" / "ep-0001.h5"
    with pytest.raises(ValueError):
        write_raw_episode(path, replace(ep, observations={**ep.observations, "rgb_primary": bad}))
    assert list(path.parent.iterdir()) == []
