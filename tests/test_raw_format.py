import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from tasks.atomic import canonical_json
from tasks.raw_format import RawEpisodeError, read_episode_header, read_raw_episode, write_raw_episode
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


def test_bgr_to_rgb_reverses_the_channels_of_any_stack():
    from tasks.raw_format import bgr_to_rgb

    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 255, (5, 7, 9, 4), dtype=np.uint8)
    for frames in (
        rgba[..., :3].copy(),  # uint8: through OpenCV
        rgba[..., :3],  # a strided view (PNG with alpha, sliced)
        rng.integers(0, 65535, (2, 4, 6, 3), dtype=np.uint16),  # other dtypes: numpy
        np.zeros((0, 4, 6, 3), np.uint8),
    ):
        out = bgr_to_rgb(frames)
        assert out.dtype == frames.dtype and out.flags.c_contiguous
        np.testing.assert_array_equal(out, frames[..., ::-1])
    frames = rgba[..., :3].copy()
    bgr_to_rgb(frames)
    np.testing.assert_array_equal(frames, rgba[..., :3])  # the input is left as it was


def test_bgr_to_rgb_in_place_converts_the_readers_own_stack_where_it_is():
    from tasks.raw_format import BGR_FRAMES, bgr_to_rgb

    rgba = np.random.default_rng(4).integers(0, 255, (2 * BGR_FRAMES + 5, 7, 9, 4), dtype=np.uint8)
    frames = rgba[..., :3].copy()
    assert bgr_to_rgb(frames, in_place=True) is frames  # no second stack in memory
    np.testing.assert_array_equal(frames, rgba[..., 2::-1])  # every slice converted, none twice
    view = rgba[..., :3]  # not contiguous: a new array, the view untouched
    out = bgr_to_rgb(view, in_place=True)
    assert out is not view and out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgba[..., 2::-1])
    np.testing.assert_array_equal(view, rgba[..., :3])


def test_encoded_frames_of_different_sizes_are_refused_naming_the_stream_and_both_sizes(tmp_path: Path):
    import imageio.v3 as iio

    ep = _with_encoding(make_episode(), "png", "rgb")
    path = tmp_path / "sess-1" / "ep-0001.h5"
    write_raw_episode(path, ep)
    with h5py.File(path, "r+") as f:
        blobs = f["observations/rgb_primary/data"]
        h, w = ep.observations["rgb_primary"].data.shape[1:3]
        blobs[2] = np.frombuffer(iio.imwrite("<bytes>", np.zeros((h + 1, w, 3), np.uint8), extension=".png"), np.uint8)
    with pytest.raises(RawEpisodeError) as err:
        read_raw_episode(path)
    sizes = f"[0] is ({h}, {w}, 3) uint8, [2] is ({h + 1}, {w}, 3) uint8"
    assert f"/observations/rgb_primary/data: frames have different sizes: {sizes}" in str(err.value)
    assert str(path) in str(err.value)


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


# --- what fuzzing the reader found (tests/test_raw_fuzz.py): each a RawEpisodeError, never a crash -------------


def _written(tmp_path: Path, ep=None) -> Path:
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, ep or make_episode())
    return path


def _rejected(path: Path, match: str, check: Check = Check.READABLE) -> RawEpisodeError:
    with pytest.raises(RawEpisodeError, match=match) as e:
        read_raw_episode(path)
    assert e.value.check == check and str(e.value).startswith(f"{path}: ")
    return e.value


def _replace(f: h5py.File, key: str, value) -> None:
    del f[key]
    f[key] = value


def test_stream_name_that_is_not_utf8(tmp_path: Path):
    # h5py hands such a name back as bytes, which every later JSON record and HDF5 key chokes on
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        f["observations"].move("gripper_width", b"gripper\xff")
    _rejected(path, r"/observations has a stream named b'gripper\\xff', not UTF-8")


@pytest.mark.parametrize(
    ("member", "value"),
    [
        ("device_timestamps_ns", np.int64(5)),  # was an IndexError while writing the length message
        ("device_timestamps_ns", np.full(60, np.nan)),  # was cast to int64 garbage
        ("timestamps_ns", np.zeros((60, 1), np.int64)),
    ],
)
def test_timestamps_that_are_not_int64_vectors(tmp_path: Path, member: str, value):
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        g = f["observations/rgb_primary"]
        if member in g:
            del g[member]
        g[member] = value
    _rejected(path, rf"/observations/rgb_primary/{member} must be int64 \(N,\)")


@pytest.mark.parametrize(
    ("stream", "attr", "value"),
    [
        ("joint_positions", "rate_hz", "fast"),  # validation's float() raised ValueError
        ("joint_positions", "rate_hz", 1 + 2j),
        ("joint_positions", "rate_hz", np.array([100.0, 100.0])),
        ("joint_positions", "rate_hz", 3e9),  # a period that rounds to 0 ns: ZeroDivisionError in validation
        ("joint_positions", "rate_hz", 1e-320),  # a period past float range: OverflowError in validation
        ("force_torque", "names", 7),  # the saturation check's len(names) raised TypeError
        ("depth_primary", "depth_scale", "mm"),  # alignment's float() raised ValueError
        ("rgb_primary", "encoding", "gif"),  # was "not a readable HDF5 episode (ValueError ...)"
    ],
)
def test_stream_attrs_later_stages_compute_with(tmp_path: Path, stream: str, attr: str, value):
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        f[f"observations/{stream}"].attrs[attr] = value
    _rejected(path, rf"/observations/{stream} attr '{attr}' is ")


def test_names_as_fixed_length_bytes_read_as_text(tmp_path: Path):
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        f["observations/force_torque"].attrs["names"] = np.array([b"fx", b"fy", b"fz", b"tx", b"ty", b"tz"])
    assert read_raw_episode(path).observations["force_torque"].attrs["names"] == ["fx", "fy", "fz", "tx", "ty", "tz"]


def test_zero_rate_stays_undeclared_for_validation(tmp_path: Path):
    # validation treats a rate of 0 or NaN as no rate at all (validate_timing._timing); the reader lets it through
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        f["observations/joint_positions"].attrs["rate_hz"] = 0.0
    assert read_raw_episode(path).observations["joint_positions"].rate_hz == 0.0


@pytest.mark.parametrize(
    ("stream", "value", "why"),
    [
        # png blobs declared raw: object arrays made the black-frame check raise ValueError
        ("rgb_primary", "png-as-raw", "encoding 'raw' cannot hold"),
        ("force_torque", np.zeros(2000, dtype=[("a", "<i4"), ("b", "<f8")]), "encoding 'raw' cannot hold"),
        ("force_torque", np.array([b"1.0"] * 2000), "encoding 'raw' cannot hold"),
        ("gripper_width", np.float64(0.08), "encoding 'raw' cannot hold"),  # a scalar: IndexError before
        ("rgb_primary", np.zeros((60, 0), np.uint8), r"has 60 samples of shape \(0,\): no values"),  # reshape error
    ],
)
def test_data_validation_cannot_compute_with(tmp_path: Path, stream: str, value, why: str):
    ep = make_episode()
    if isinstance(value, str):
        ep = _with_encoding(ep, "png", "rgb")
    path = _written(tmp_path, ep)
    with h5py.File(path, "r+") as f:
        if isinstance(value, str):
            f[f"observations/{stream}"].attrs["encoding"] = "raw"
        else:
            _replace(f, f"observations/{stream}/data", value)
    _rejected(path, f"/observations/{stream}/data .*{why}")


def test_text_attrs_that_are_not_utf8_read_with_replacement(tmp_path: Path):
    # h5py returns them as lone surrogates, which made ingest's cache record (UTF-8 JSON) raise
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        f.attrs.create("language_instruction", b"pick up the \xff cup", dtype=h5py.string_dtype())
        f["observations/rgb_primary"].attrs.create("units", b"\xc3", dtype=h5py.string_dtype())
    ep = read_raw_episode(path)
    assert ep.language_instruction == "pick up the \ufffd cup"
    assert ep.observations["rgb_primary"].attrs["units"] == "\ufffd"
    assert read_episode_header(path)[1] == "pick up the \ufffd cup"
    canonical_json({"language_instruction": ep.language_instruction}).encode("utf-8")


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ('{"episode_id": "\\ud800"}', r"holds a lone surrogate escape"),  # json.loads takes it; UTF-8 records do not
        ("[" * 100_000 + "]" * 100_000, r"cannot be parsed as JSON \(maximum recursion depth"),  # was READABLE
        ('{"x": 1' + "0" * 5000 + "}", r"cannot be parsed as JSON \(Exceeds the limit"),
    ],
)
def test_metadata_json_python_cannot_use(tmp_path: Path, text: str, why: str):
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        del f["metadata"]
        f.create_dataset("metadata", data=text, dtype=h5py.string_dtype())
    _rejected(path, f"/metadata {why}", Check.METADATA)
    with pytest.raises(RawEpisodeError, match=why):
        read_episode_header(path)


def test_metadata_group(tmp_path: Path):
    path = _written(tmp_path)
    with h5py.File(path, "r+") as f:
        del f["metadata"]
        f.create_group("metadata")
    _rejected(path, "/metadata is not a dataset", Check.METADATA)


def test_corrupt_dataspace_claiming_terabytes(tmp_path: Path):
    # dims and maxdims of rgb_primary/data (chunked) rewritten: numpy's MemoryError escaped the reader
    path = _written(tmp_path)
    data = bytearray(path.read_bytes())
    old, new = struct.pack("<4Q", 60, 8, 8, 3), struct.pack("<4Q", 60, 1, 2**40, 3)
    at = [i for i in range(len(data) - len(old)) if data[i : i + len(old)] == old]
    assert len(at) >= 2
    for i in at[:2]:  # the dataspace message: current dims, then max dims
        data[i : i + len(old)] = new
    path.write_bytes(bytes(data))
    _rejected(path, r"/observations/rgb_primary/data claims shape \(60, 1, 1099511627776, 3\), too large to read")


_CORRUPT_VLEN = """
import sys
from pathlib import Path
from tasks.raw_format import RawEpisodeError, read_raw_episode
path, data = Path(sys.argv[1]), Path(sys.argv[2]).read_bytes()
for at in map(int, sys.argv[3:]):
    bad = bytearray(data)
    bad[at + 1] = 0x0E  # the variable-length kind: 0 sequence, 1 string, 14 reserved
    path.write_bytes(bytes(bad))
    try:
        read_raw_episode(path)
        print(at, "read")
    except RawEpisodeError as exc:
        print(at, exc.problems[0])
"""


def test_corrupt_variable_length_datatype_is_an_error_not_a_segfault(tmp_path: Path):
    # libhdf5 1.14 segfaults reading a variable-length type whose kind is reserved; the reader checks first.
    # In a child process, so that a regression fails this test instead of killing the test run.
    ep = _with_encoding(make_episode(seconds=0.5, image=4), "png", "rgb")
    src = _written(tmp_path, ep)
    data = src.read_bytes()
    # on-disk datatype messages: vlen (class 9, version 1) UTF-8 string, and vlen sequence, 16 bytes per element
    found = [i for m in (b"\x19\x01\x01\x00\x10\x00\x00\x00", b"\x19\x00\x00\x00\x10\x00\x00\x00")
             for i in range(len(data)) if data.startswith(m, i)]  # fmt: skip
    assert len(found) >= 10  # root attrs, /metadata, every text stream attr, the png blobs
    target = tmp_path / "t" / "ep-0001.h5"
    target.parent.mkdir()
    run = subprocess.run(
        [sys.executable, "-c", _CORRUPT_VLEN, str(target), str(src), *map(str, found)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.splitlines()
    assert len(lines) == len(found)
    assert all(line.endswith("has a corrupt datatype; re-copy it from the rig") for line in lines), lines


@pytest.mark.parametrize(
    ("mode", "extension"),
    [
        ("RGB", ".jpeg"),
        ("RGB", ".png"),
        ("L", ".png"),
        ("I;16", ".png"),
        ("P", ".png"),
        ("RGBA", ".png"),
        ("L", ".jpeg"),
    ],
)
def test_decode_frame_reads_every_mode_as_imageio_does(mode, extension):
    """The direct Pillow path (RGB, grey, 16-bit grey) and the imageio path (palette, alpha) give
    imageio's own array: same dtype, shape and pixels."""
    import io

    import imageio.v3 as iio
    from PIL import Image

    from tasks.raw_format import decode_frame
    from tasks.vocab import Encoding

    rng = np.random.default_rng(7)
    if mode == "I;16":
        image = Image.fromarray(rng.integers(0, 65535, (12, 20), dtype=np.uint16))
    elif mode == "P":
        image = Image.fromarray(rng.integers(0, 255, (12, 20, 3), dtype=np.uint8)).convert("P")
    else:
        bands = {"RGB": 3, "RGBA": 4, "L": 1}[mode]
        image = Image.fromarray(rng.integers(0, 255, (12, 20, bands), dtype=np.uint8).squeeze(), mode=mode)
    buf = io.BytesIO()
    image.save(buf, format=extension[1:].upper())
    data = buf.getvalue()
    expected = iio.imread(io.BytesIO(data), extension=extension)
    got = decode_frame(data, Encoding(extension[1:]))
    assert got.dtype == expected.dtype and got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
