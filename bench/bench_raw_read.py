"""Benchmark: reading raw episodes (ingest's first step): libdeflate and OpenCV against h5py's filter and numpy.

Prints, for simulated episodes at the reference rig's resolution (256x256 RGB and depth, 128x128
wrist; h5py's auto-chunking, and PNG frames on some rigs) and for the reference rig's own two
episodes (one frame per chunk, BGR), the CPU milliseconds per episode and MB/s (of decoded arrays)
of :func:`tasks.raw_format.read_raw_episode`:
- as the build reads: gzip chunks inflated by libdeflate (:func:`tasks.deflate.read_array`), BGR
  frames turned RGB by OpenCV (:func:`tasks.raw_format.bgr_to_rgb`);
- with every dataset read by h5py's own deflate filter (zlib), BGR by OpenCV;
- the baseline, session 15's reader: h5py's filter, and numpy's copy of the reversed channels.
They alternate, three rounds each, and the figures are the medians; all give the same arrays
(``tests/test_deflate.py``, ``tests/test_raw_format.py``). Never asserts.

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

from tasks import raw_format
from tasks.deflate import read_array
from tasks.raw_format import bgr_to_rgb

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference-rig-sample" / "raw"


def _h5py_read(ds):  # the baseline: h5py's deflate filter for every dataset
    return ds[()]


def _numpy_flip(frames):  # the baseline's BGR -> RGB
    return np.ascontiguousarray(frames[..., ::-1])


READERS = {  # name: (read_array, bgr_to_rgb)
    "libdeflate + OpenCV (the build)": (read_array, bgr_to_rgb),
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
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if SHARED.is_dir():
        measure("reference rig sample", sorted(SHARED.rglob("*.h5")), args.rounds)


if __name__ == "__main__":
    main()
