"""Benchmark: reading raw episodes (ingest's first step): libdeflate and OpenCV against h5py's filter and numpy.

Prints, for simulated episodes at the reference rig's resolution (256x256 RGB and depth, 128x128
wrist; h5py's auto-chunking, and PNG frames on some rigs) and for the reference rig's own two
episodes (one frame per chunk, BGR), the CPU milliseconds per episode and MB/s (of decoded arrays)
of :func:`tasks.raw_format.read_raw_episode`:
- as the build reads: gzip chunks inflated by libdeflate (:func:`tasks.deflate.read_array`), BGR
  frames turned RGB by OpenCV (:func:`tasks.raw_format.bgr_to_rgb`);
- the same, with the chunk index looked up once per chunk (``get_chunk_info(i)``, session 17's
  reader) instead of walked once (``H5Dchunk_iter``);
- with every dataset read by h5py's own deflate filter (zlib), BGR by OpenCV;
- the baseline, session 15's reader: h5py's filter, and numpy's copy of the reversed channels.
They alternate, three rounds each, and the figures are the medians; all give the same arrays
(``tests/test_deflate.py``, ``tests/test_raw_format.py``). Then the chunk index of one camera
stack of 500, 2,000 and 8,000 one-frame chunks (a 30 Hz camera's 17 s, 67 s and 4.4 min), walked
once against looked up once per chunk: the lookups grow with the square of the chunks. Never asserts.

Run: .venv/bin/python bench/bench_raw_read.py [--episodes 6] [--image-size 256]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from tasks import deflate, raw_format
from tasks.deflate import read_array
from tasks.raw_format import bgr_to_rgb

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference-rig-sample" / "raw"


def _h5py_read(ds):  # the baseline: h5py's deflate filter for every dataset
    return ds[()]


def _indexed_offsets(ds):  # session 17's chunk lookups: the index walked from its start for each chunk
    with deflate.phil:
        return [tuple(ds.id.get_chunk_info(i).chunk_offset) for i in range(ds.id.get_num_chunks())]


def _read_indexed(ds):  # the build's reader with session 17's chunk lookups
    walk, deflate._chunk_offsets = deflate._chunk_offsets, _indexed_offsets
    try:
        return read_array(ds)
    finally:
        deflate._chunk_offsets = walk


def _numpy_flip(frames):  # the baseline's BGR -> RGB
    return np.ascontiguousarray(frames[..., ::-1])


READERS = {  # name: (read_array, bgr_to_rgb)
    "libdeflate + OpenCV (the build)": (read_array, bgr_to_rgb),
    "chunk lookups (session 17)": (_read_indexed, bgr_to_rgb),
    "h5py's filter + OpenCV": (_h5py_read, bgr_to_rgb),
    "h5py + numpy (session 15)": (_h5py_read, _numpy_flip),
}


def _read_all(files: list[Path], reader: tuple) -> tuple[float, float]:
    """CPU seconds to read every file with ``reader``'s two functions in the reader's place, and the MB decoded."""
    raw_format.read_array, raw_format.bgr_to_rgb = reader
    try:
        t0, mb = time.process_time(), 0.0
        for p in files:
            ep = raw_format.read_raw_episode(p)
            mb += sum(s.data.nbytes for s in (*ep.observations.values(), *ep.actions.values())) / 1e6
        return time.process_time() - t0, mb
    finally:
        raw_format.read_array, raw_format.bgr_to_rgb = read_array, bgr_to_rgb


def measure(label: str, files: list[Path], rounds: int) -> None:
    runs: dict[str, list[float]] = {name: [] for name in READERS}
    mb = 0.0
    _read_all(files[:1], READERS["libdeflate + OpenCV (the build)"])  # page cache and imports warm for all
    for _ in range(rounds):
        for name, reader in READERS.items():
            s, mb = _read_all(files, reader)
            runs[name].append(s)
    median = {name: statistics.median(r) for name, r in runs.items()}
    base = median["h5py + numpy (session 15)"]
    n = len(files)
    print(f"{label}: {n} episodes, {mb / n:.0f} MB of arrays each (CPU seconds, medians of {rounds} rounds)")
    for name, s in median.items():
        print(f"  {name:32s} {s / n * 1000:7.1f} ms/episode  {mb / s:6.0f} MB/s  {s / base:5.2f}x the baseline")


def chunk_index(work: Path, rounds: int) -> None:
    import h5py

    print(f"chunk index of a stack of one-frame chunks (ms, medians of {rounds} rounds)")
    for n in (500, 2000, 8000):
        path = work / f"chunks-{n}.h5"
        with h5py.File(path, "w") as f:
            ds = f.create_dataset("x", shape=(n, 8, 8), dtype="u1", chunks=(1, 8, 8), compression="gzip")
            ds[...] = 1
        with h5py.File(path, "r") as f:
            times = {"walked once": [], "looked up per chunk": []}
            for _ in range(rounds):
                for name, fn in (("walked once", deflate._chunk_offsets), ("looked up per chunk", _indexed_offsets)):
                    t0 = time.perf_counter()
                    assert len(fn(f["x"])) == n
                    times[name].append(time.perf_counter() - t0)
        once, each = (statistics.median(times[k]) * 1000 for k in times)
        print(f"  {n:5d} chunks: walked once {once:7.2f} ms, looked up per chunk {each:8.1f} ms ({each / once:5.0f}x)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    from tasks.simulate import simulate

    work = Path(tempfile.mkdtemp(prefix="databuild-bench-raw-"))
    try:
        simulate(work / "sim", episodes=args.episodes, seed=3, faults="none", image_size=args.image_size)
        measure(f"simulated, {args.image_size} px", sorted((work / "sim" / "raw").rglob("*.h5")), args.rounds)
        if SHARED.is_dir():
            measure("reference rig sample", sorted(SHARED.rglob("*.h5")), args.rounds)
        chunk_index(work, args.rounds)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
