"""Benchmark: the per-episode stages' peak memory on a long episode, against holding every raw frame.

A real rig's demonstration can last a minute or more (1,800 frames per camera at 30 Hz); the
simulator's last a few seconds. This simulates one episode of ``--seconds`` (its motion slowed to
fill them) at ``--image-size`` and runs every per-episode stage on it (:func:`flows.fanout.run_episode`,
no Prefect), each run in a fresh process, printing the process's peak resident memory and time:
- as the build runs them: the reader decodes every camera and depth frame, summarises each (for
  validation) and keeps only those on the control timeline (``flows.episode_stages._frames_align_takes``),
  about a third of a 30 Hz camera's at 10 Hz;
- every frame held until align, as session 20's reader held them (the reader given no frames to
  keep); the rest of the chain is the build's.
Both give the same processed file (``tests/test_frames_kept.py`` pins it). Alternates, two rounds
each; never asserts.

Run: .venv/bin/python bench/bench_episode_memory.py [--seconds 60] [--image-size 256]
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

BASELINE = "every frame held"


def _run(root: str, out: str, variant: str) -> tuple[float, float, str]:
    """Every per-episode stage on the one raw episode: (peak RSS MB, seconds, status), in this fresh process."""
    import logging

    from flows import episode_stages, fanout
    from flows.context import load_context
    from tasks.paths import DEFAULT_PIPELINE

    if variant == BASELINE:
        episode_stages._frames_align_takes = lambda ctx: lambda timeline: None  # every frame held
    fanout.get_run_logger = lambda: logging.getLogger("bench")
    ctx = load_context(Path(root) / "raw", Path(root) / "calib", Path(out), DEFAULT_PIPELINE)
    (raw,) = fanout.discover(ctx.raw_root)
    t0 = time.perf_counter()
    rec = fanout.run_episode(episode_stages.new_record(ctx.raw_root, raw), ctx)
    seconds = time.perf_counter() - t0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, seconds, rec["status"]


def _simulate(root: Path, seconds: float, image_size: int, episodes: int = 1, seed: int = 5) -> None:
    """``episodes`` of ``seconds`` each: the scene's duration set, every motion segment slowed to fill it."""
    from tasks.simulate import simulate, trajectory, world

    sample_scene, time_segments = world.sample_scene, trajectory._time_segments

    def long_scene(rng):
        return dataclasses.replace(sample_scene(rng), duration_s=seconds)

    def slowed(segs, vlim, budget):
        timed = time_segments(segs, vlim, budget)
        k = max(1.0, budget / sum(d for _, _, d in timed))
        return [(name, seg, d * k) for name, seg, d in timed]

    world.sample_scene, trajectory._time_segments = long_scene, slowed
    try:
        simulate(root, episodes=episodes, seed=seed, faults="none", image_size=image_size)
    finally:
        world.sample_scene, trajectory._time_segments = sample_scene, time_segments


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    from flows.prefect_env import configure

    configure()
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-memory-"))
    try:
        spawn = multiprocessing.get_context("spawn")
        # every step in a process of its own: a spawned process starts with its parent's peak as its own
        with spawn.Pool(1) as pool:
            pool.apply(_simulate, (work / "sim", args.seconds, args.image_size))
        import h5py

        (raw,) = (work / "sim" / "raw").rglob("*.h5")
        with h5py.File(raw) as f:
            frames = f["observations/rgb_primary/timestamps_ns"].shape[0]
        runs: dict[str, list[tuple[float, float]]] = {"the build": [], BASELINE: []}
        for r in range(args.rounds):
            for variant in runs:
                out = work / f"out-{r}-{variant.replace(' ', '')}"
                with spawn.Pool(1) as pool:
                    mb, s, status = pool.apply(_run, (str(work / "sim"), str(out), variant))
                assert status == "ok", (variant, status)
                runs[variant].append((mb, s))
                shutil.rmtree(out, ignore_errors=True)
        size = f"{args.image_size} px ({frames} RGB frames)"
        print(f"one {args.seconds:.0f} s episode at {size}, every per-episode stage:")
        base = statistics.median(mb for mb, _ in runs[BASELINE])
        for variant, rs in runs.items():
            mb, s = statistics.median(m for m, _ in rs), statistics.median(x for _, x in rs)
            print(f"  {variant:16s} peak RSS {mb:6.0f} MB ({mb / base:4.2f}x {BASELINE}'s)  {s:5.2f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
