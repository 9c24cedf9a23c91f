"""Benchmark: a nightly rebuild that adds episodes to a built dataset, against a cold build of as many.

Simulates ``--episodes`` + ``--new`` episodes, builds the first ``--episodes`` cold, then rebuilds
the same output with all of them (the new ones computed, every other stage entry from cache, the
earlier episodes' verification findings merged, not read again), and, as the baseline in the same
run, builds only the ``--new`` episodes cold into an output of their own. Each build runs in its own
process (bench_build's ``_build``: every worker sampled, the Prefect server's start not counted).
Prints each build's wall time and CPU seconds by process role, the verify stage's seconds and the
episodes each loader read, and the ratio of the rebuild to the cold build of the new episodes alone:
what the dataset already built adds to a nightly run. Never asserts.

Run: .venv/bin/python bench/bench_incremental.py [--episodes 100] [--new 10] [--image-size 96]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_build  # noqa: E402


def _episodes(src: Path, dest: Path, ids: set[str]) -> Path:
    """A raw root of the episodes ``ids``: their raw files and their annotation files, hard-linked."""
    for p in src.rglob("*"):
        if p.is_file() and p.stem in ids:
            d = dest / p.relative_to(src)
            d.parent.mkdir(parents=True, exist_ok=True)
            d.hardlink_to(p)
    return dest


def _line(label: str, r: dict) -> str:
    verify = r["stages"].get("verify", {})
    read = verify.get("episodes_read", {})
    cpu = ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["cpu"].items(), key=lambda kv: -kv[1]) if v >= 0.05)
    return (
        f"  {label:34s} {r['wall']:6.1f} s  (from the command's start {r['command_s']:5.1f} s; fan-out "
        f"{r['timing']['episodes_s']:5.1f} s, verify "
        f"{verify.get('seconds', 0.0):5.1f} s reading rlds {read.get('rlds', 0)} / hdf5 {read.get('hdf5', 0)}; "
        f"CPU s: {cpu})"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100, help="episodes built before the nightly run")
    ap.add_argument("--new", type=int, default=10, help="episodes the nightly run adds")
    ap.add_argument("--image-size", type=int, default=96)
    args = ap.parse_args()
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    total = args.episodes + args.new
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-incremental-"))
    try:
        simulate(work / "sim", episodes=total, seed=3, faults="none", image_size=args.image_size)
        raw, calib = work / "sim" / "raw", work / "sim" / "calib"
        ids = sorted(p.stem for p in raw.glob("sess-*/*.h5"))  # the raw episodes; the newest added last
        old = _episodes(raw, work / "raw-old", set(ids[: args.episodes]))
        new_only = _episodes(raw, work / "raw-new", set(ids[args.episodes :]))
        out = work / "out"
        cold = bench_build._build(old, calib, out, DEFAULT_PIPELINE)
        nightly = bench_build._build(raw, calib, out, DEFAULT_PIPELINE)  # every episode: the new ones added
        alone = bench_build._build(new_only, calib, work / "out-new", DEFAULT_PIPELINE)
        sizes = f"{args.image_size} px raw, export sizes from conf"
        print(f"{args.episodes} episodes built, then {args.new} added ({sizes})")
        print(_line(f"cold build of {args.episodes}", cold))
        print(_line(f"nightly rebuild, {args.new} added", nightly))
        print(_line(f"baseline: cold build of the {args.new}", alone))
        print(
            f"ratio nightly / baseline  {nightly['wall'] / alone['wall']:.2f} wall, "
            f"verify {nightly['stages']['verify']['seconds'] / alone['stages']['verify']['seconds']:.2f}"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
