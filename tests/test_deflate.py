"""Per-frame gzip chunks (tasks/deflate.py): what they hold, and that threads may write them at once."""

from __future__ import annotations

import subprocess
import sys
import zlib

import deflate
import h5py
import numpy as np
import pytest

from tasks.deflate import compress, create_frames, decompress, get_chunk, read_array, write_frames
from tasks.paths import PROJECT_ROOT

_THREADS = """
import sys, tempfile, threading
import numpy as np, h5py
from tasks.deflate import create_frames, write_frames

root = tempfile.mkdtemp(dir=sys.argv[1])
finished = []

def frames(i, k):
    return np.random.default_rng([i, k]).integers(0, 255, (20, 64, 64, 3), dtype=np.uint8)

def work(i):
    for k in range(30):
        with h5py.File(f"{root}/{i}-{k}.h5", "w") as f:
            write_frames(create_frames(f, "x", (20, 64, 64, 3), np.uint8, 4), frames(i, k), 4)
            f["x"][0]  # an ordinary h5py call (under h5py's lock) beside the other thread's chunk writes
    finished.append(i)

threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
for t in threads: t.start()
for t in threads: t.join()
assert sorted(finished) == [0, 1], f"a thread died: {finished}"
for i in range(2):
    for k in range(30):
        with h5py.File(f"{root}/{i}-{k}.h5", "r") as f:
            assert np.array_equal(f["x"][()], frames(i, k)), (i, k)
print("ok")
"""


def test_frames_are_one_zlib_stream_each_and_read_back(tmp_path):
    frames = np.arange(3 * 4 * 5, dtype=np.float32).reshape(3, 4, 5)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ds = create_frames(f, "depth", frames.shape, frames.dtype, 4)
        write_frames(ds, frames, 4)
    with h5py.File(tmp_path / "f.h5", "r") as f:
        ds = f["depth"]
        assert (ds.compression, ds.compression_opts, ds.chunks, ds.dtype) == ("gzip", 4, (1, 4, 5), np.dtype("<f4"))
        np.testing.assert_array_equal(ds[()], frames)
        assert [get_chunk(ds, t) for t in range(3)] == [(0, compress(x.tobytes(), 4)) for x in frames]
        assert [zlib.decompress(get_chunk(ds, t)[1]) for t in range(3)] == [x.tobytes() for x in frames]


def test_streams_are_libdeflates_and_any_zlib_reads_them():
    """Each stream is libdeflate's at the level (not zlib's: the export's deflate costs about half), an ordinary
    zlib stream: zlib inflates it, and :func:`decompress` inflates zlib's; a stream of other bytes is refused."""
    ramp = np.add.outer(np.arange(64), np.arange(64))[..., None] * np.array([1, 2, 3])
    noise = np.random.default_rng(0).integers(0, 8, (64, 64, 3))
    data = ((ramp + noise) % 256).astype(np.uint8).tobytes()  # a camera-like frame: smooth, with sensor noise
    for level in (1, 4, 9):
        stream = compress(data, level)
        assert stream == bytes(deflate.zlib_compress(data, level)) and stream != zlib.compress(data, level)
        assert zlib.decompress(stream) == data and decompress(zlib.compress(data, level), len(data)) == data
    with pytest.raises(ValueError, match=rf"^not a zlib stream of {len(data)} bytes"):
        decompress(compress(data, 4)[:-8], len(data))  # cut short
    with pytest.raises(ValueError, match=rf"^not a zlib stream of {len(data) - 1} bytes"):
        decompress(compress(data, 4), len(data) - 1)  # holds more (libdeflate refuses)
    with pytest.raises(ValueError, match=rf"^a zlib stream of {len(data)} bytes, not {len(data) + 1}$"):
        decompress(compress(data, 4), len(data) + 1)  # holds fewer (libdeflate returns them)


def test_two_threads_write_chunks_without_crashing(tmp_path):
    """h5py 3.14 runs write_direct_chunk outside its global lock: two threads writing chunks crashed the
    process (SIGSEGV) or failed in HDF5 ("Unspecified error in H5Dwrite_chunk") before the lock was taken.
    In a child process, so a crash fails only this test; every file is read back."""
    run = subprocess.run(
        [sys.executable, "-c", _THREADS, str(tmp_path)], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=300
    )
    assert (run.returncode, run.stdout.strip()) == (0, "ok"), run.stderr[-2000:]


def _stacks() -> dict[str, tuple[np.ndarray, dict]]:
    """Arrays and the h5py layouts rigs write them with: per-frame chunks, auto-chunking, edge chunks, ..."""
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 255, (23, 30, 41, 3), dtype=np.uint8)
    depth = rng.integers(0, 9000, (23, 30, 41), dtype=np.uint16)
    ft = rng.normal(size=(1001, 6))
    ft[5, 2] = np.nan
    return {
        "per_frame": (rgb, {"chunks": (1, 30, 41, 3), "compression": "gzip", "compression_opts": 4}),
        "auto_chunked": (rgb, {"chunks": True, "compression": "gzip"}),
        "edge_chunks": (depth, {"chunks": (5, 16, 16), "compression": "gzip", "compression_opts": 1}),
        "big_endian": (depth.astype(">u2"), {"chunks": (4, 30, 41), "compression": "gzip"}),
        "float_nan": (ft, {"chunks": (100, 6), "compression": "gzip", "compression_opts": 9}),
    }


def test_read_array_inflates_gzip_chunks_with_libdeflate_to_h5pys_values(tmp_path, monkeypatch):
    from tasks import deflate as mod

    path = tmp_path / "s.h5"
    with h5py.File(path, "w") as f:
        for name, (data, layout) in _stacks().items():
            f.create_dataset(name, data=data, **layout)
    calls = []
    real = mod.decompress
    monkeypatch.setattr(mod, "decompress", lambda s, n: calls.append(n) or real(s, n))
    with h5py.File(path, "r") as f:
        for name, (data, _) in _stacks().items():
            calls.clear()
            got = mod.read_array(f[name])
            assert got.dtype == f[name].dtype == data.dtype, name
            assert memoryview(got).format == memoryview(f[name][()]).format, name  # "f", not "<f": Open3D takes it
            np.testing.assert_array_equal(got, data)
            np.testing.assert_array_equal(got, f[name][()])
            assert len(calls) == f[name].id.get_num_chunks() > 0, name  # every chunk by libdeflate, none by h5py


def test_read_array_fills_unwritten_chunks_and_takes_unfiltered_ones_as_stored(tmp_path):
    from tasks.deflate import _inflated

    frame = np.arange(12, dtype=np.int16).reshape(3, 4)
    with h5py.File(tmp_path / "s.h5", "w") as f:
        ds = f.create_dataset("x", shape=(4, 3, 4), dtype="<i2", chunks=(1, 3, 4), compression="gzip", fillvalue=-7)
        ds[0] = frame
        ds.id.write_direct_chunk((2, 0, 0), (frame + 100).tobytes(), filter_mask=1)  # deflate skipped
    with h5py.File(tmp_path / "s.h5", "r") as f:
        assert f["x"].id.get_num_chunks() == 2
        expected = np.stack([frame, np.full((3, 4), -7), frame + 100, np.full((3, 4), -7)]).astype(np.int16)
        np.testing.assert_array_equal(f["x"][()], expected)
        assert _inflated(f["x"]) is not None
        np.testing.assert_array_equal(read_array(f["x"]), expected)


def test_the_chunk_index_is_walked_once_in_the_order_hdf5_numbers_the_chunks(tmp_path):
    """``_chunk_offsets`` lists what ``get_chunk_info(i)`` gives for every i, unwritten chunks left out."""
    from tasks.deflate import _chunk_offsets

    with h5py.File(tmp_path / "s.h5", "w") as f:
        ds = f.create_dataset("x", shape=(7, 5, 6), dtype="u1", chunks=(2, 3, 4), compression="gzip")  # edge chunks
        ds[4:7, :, 2:] = 9  # chunk rows 2 and 3, columns 0 and 1: some chunks never written
        ds[0, 4, 5] = 1
    with h5py.File(tmp_path / "s.h5", "r") as f:
        ds = f["x"]
        lookups = [tuple(ds.id.get_chunk_info(i).chunk_offset) for i in range(ds.id.get_num_chunks())]
        assert _chunk_offsets(ds) == lookups
        written = [(0, 3, 4)] + [(t, r, c) for t in (4, 6) for r in (0, 3) for c in (0, 4)]
        assert sorted(lookups) == written


def test_read_array_reads_resized_datasets_as_h5py_does(tmp_path):

    data = np.arange(6 * 5 * 4, dtype=np.float32).reshape(6, 5, 4)
    with h5py.File(tmp_path / "s.h5", "w") as f:
        grown = f.create_dataset("grown", data=data[:2], maxshape=(None, 5, 4), chunks=(4, 5, 4), compression="gzip")
        grown.resize(6, axis=0)
        grown[2:] = data[2:]
        shrunk = f.create_dataset("shrunk", data=data, maxshape=(None, 5, 4), chunks=(1, 5, 4), compression="gzip")
        shrunk.resize(3, axis=0)
        f.create_dataset("wide", data=data[:2], maxshape=(None, 5, 4), chunks=(64, 5, 4), compression="gzip")
    with h5py.File(tmp_path / "s.h5", "r") as f:
        for name, expected in (("grown", data), ("shrunk", data[:3]), ("wide", data[:2])):
            np.testing.assert_array_equal(read_array(f[name]), expected)
            np.testing.assert_array_equal(read_array(f[name]), f[name][()])


def test_read_array_leaves_other_layouts_and_damaged_chunks_to_h5py(tmp_path):
    from tasks.deflate import _inflated

    rgb = _stacks()["per_frame"][0]
    with h5py.File(tmp_path / "s.h5", "w") as f:
        f.create_dataset("plain", data=rgb)
        f.create_dataset("shuffled", data=rgb, chunks=(1, 30, 41, 3), compression="gzip", shuffle=True)
        f.create_dataset("lzf", data=rgb, chunks=(1, 30, 41, 3), compression="lzf")
        f.create_dataset("text", data="hello")
        bad = f.create_dataset("damaged", data=rgb, chunks=(1, 30, 41, 3), compression="gzip")
        bad.id.write_direct_chunk((3, 0, 0, 0), b"\x78\x9c not a deflate stream")
    with h5py.File(tmp_path / "s.h5", "r") as f:
        for name in ("plain", "shuffled", "lzf"):
            assert _inflated(f[name]) is None, name
            np.testing.assert_array_equal(read_array(f[name]), rgb)
        assert read_array(f["text"]) == f["text"][()]
        assert _inflated(f["damaged"]) is None
        with pytest.raises(OSError, match="filter returned failure|inflate"):
            f["damaged"][()]
        with pytest.raises(OSError, match="filter returned failure|inflate"):  # the error h5py gives, as before
            read_array(f["damaged"])


def test_reference_rig_episodes_read_the_same_through_libdeflate(reference_rig, monkeypatch):
    """The independent rig's files (per-frame gzip chunks): every stream as h5py's own filter reads it."""
    from tasks import raw_format

    paths = sorted((reference_rig / "raw").rglob("*.h5"))
    assert len(paths) == 2
    fast = [raw_format.read_raw_episode(p) for p in paths]
    monkeypatch.setattr(raw_format, "read_array", lambda ds: ds[()])
    stock = [raw_format.read_raw_episode(p) for p in paths]
    for a, b in zip(fast, stock, strict=True):
        assert a.observations.keys() == b.observations.keys() and a.actions.keys() == b.actions.keys()
        for name in a.observations:
            x, y = a.observations[name], b.observations[name]
            assert x.data.dtype == y.data.dtype and x.data.shape == y.data.shape, name
            np.testing.assert_array_equal(x.data, y.data)
            np.testing.assert_array_equal(x.timestamps_ns, y.timestamps_ns)
    with h5py.File(paths[0], "r") as f:
        from tasks.deflate import _inflated

        assert _inflated(f["observations/rgb_primary/data"]) is not None  # the fast path, not h5py's


def test_a_damaged_raw_file_reads_or_fails_as_through_h5py(tmp_path, monkeypatch):
    """200 raw files with random bytes overwritten: libdeflate's read gives h5py's arrays, or the same rejection."""
    from tasks import raw_format
    from tests.factories import make_episode

    src = tmp_path / "s" / "ep-0001.h5"
    raw_format.write_raw_episode(src, make_episode())
    base, rng = src.read_bytes(), np.random.default_rng(0)

    def outcome(path, reader):
        monkeypatch.setattr(raw_format, "read_array", reader)
        try:
            ep = raw_format.read_raw_episode(path)
        except raw_format.RawEpisodeError as exc:
            return "rejected", exc.check
        return "read", {k: (v.data.dtype, v.data.tobytes()) for k, v in ep.observations.items()}

    seen = set()
    for i in range(200):
        data = bytearray(base)
        for _ in range(int(rng.integers(1, 6))):
            data[int(rng.integers(2048, len(data)))] = int(rng.integers(0, 256))
        path = tmp_path / f"t{i}" / "ep-0001.h5"
        path.parent.mkdir()
        path.write_bytes(bytes(data))
        fast = outcome(path, read_array)
        assert fast == outcome(path, lambda ds: ds[()]), i
        seen.add(fast[0])
    assert seen == {"read", "rejected"}  # both kinds of file were made
