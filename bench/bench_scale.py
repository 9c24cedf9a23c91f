"""Benchmark: the whole build's peak memory as the dataset grows past the 100 episodes of bench_build.

``bench_build.py`` compares 10 and 100 episodes. This builds ``--sizes`` (default 100 and 400)
episodes cold, each a subset of one simulated set and in its own process (bench_build's
``_build``: every worker and the Prefect server sampled), and prints each build's wall time, the
build process's peak resident memory (the flow holds one small record per episode) and the peak of
all its processes, with their ratios to the first size's; then a no-change rebuild of each (every
stage from cache: what a nightly rebuild of an unchanged dataset costs), its wall time and what each
episode adds to it beyond the first size's. The raw frames are small (``--image-size``,
default 32 px) to keep the simulation short; both exports still carry the export sizes of
``conf/modalities.yaml``, so the export pass does its full work per episode. Never asserts.

Run: .venv/bin/python bench/bench_scale.py [--sizes 100,400] [--image-size 32]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_build  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="100,400", help="episode counts, comma-separated, smallest first")
    ap.add_argument("--image-size", type=int, default=32)
    args = ap.parse_args()
    sizes = sorted(int(n) for n in args.sizes.split(","))
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    work = Path(tempfile.mkdtemp(prefix="databuild-bench-scale-"))
    try:
        simulate(work / "sim", episodes=sizes[-1], seed=3, faults="none", image_size=args.image_size)
        raw, calib = work / "sim" / "raw", work / "sim" / "calib"
        runs = []
        for n in sizes:
            out = work / f"out-{n}"
            subset = bench_build._subset(raw, work / f"raw-{n}", n)
            r = bench_build._build(subset, calib, out, DEFAULT_PIPELINE)
            again = bench_build._build(subset, calib, out, DEFAULT_PIPELINE)  # in a new process, as a nightly run is
            runs.append((n, r, again))
            shutil.rmtree(out, ignore_errors=True)  # the next build's disk
        (n0, base, base_again) = runs[0]
        counts = ", ".join(str(n) for n in sizes)
        print(f"cold builds of {counts} episodes ({args.image_size} px raw, export sizes from conf)")
        for n, r, _ in runs:
            per_ep = (r["self_mb"] - base["self_mb"]) / (n - n0) * 1024 if n > n0 else 0.0
            print(
                f"  {n:5d} episodes  {r['wall']:7.1f} s  build process {r['self_mb']:6.0f} MB "
                f"({r['self_mb'] / base['self_mb']:4.2f}x; {per_ep:5.1f} KB an episode more)  "
                f"all processes {r['total_mb']:6.0f} MB ({r['total_mb'] / base['total_mb']:4.2f}x; "
                f"at the peak: {r['at_peak']})"
            )
        print("no-change rebuilds (every stage from cache; the Prefect server's start not counted)")
        for n, _, again in runs:
            per_ep = (again["wall"] - base_again["wall"]) / (n - n0) * 1000 if n > n0 else 0.0
            print(
                f"  {n:5d} episodes  {again['wall']:7.2f} s  ({again['wall'] / base_again['wall']:4.2f}x; "
                f"{per_ep:5.2f} ms an episode more)  build process {again['self_mb']:6.0f} MB"
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
