"""Per-frame gzip chunks (tasks/deflate.py): what they hold, and that threads may write them at once."""

from __future__ import annotations

import subprocess
import sys
import zlib

import deflate
import h5py
import numpy as np
import pytest

from tasks.deflate import compress, create_frames, decompress, get_chunk, write_frames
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
