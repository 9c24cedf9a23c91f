"""Benchmark: the per-episode stages' peak memory on a long episode, against session 17's chain.

A real rig's demonstration can last a minute or more (1,800 frames per camera at 30 Hz); the
simulator's last a few seconds. This simulates one episode of ``--seconds`` (its motion slowed to
fill them) at ``--image-size`` and runs every per-episode stage on it (:func:`flows.fanout.run_episode`,
no Prefect), each run in a fresh process, printing the process's peak resident memory and time:
- as the build runs them: a BGR stream turned RGB where it is and encoded frames decoded into
  their place in the stack; depth completion counted a slice of frames at a time; align consumes
  the raw episode stream by stream, camera frames gathered straight into the aligned stack, depth
  scaled to metres a few frames at a time; nothing of raw kept after align;
- session 17's chain: BGR turned RGB into a new stack, encoded frames decoded into a list then
  stacked, depth completion counted over the whole stack, raw kept to the end, each aligned stack
  gathered through a copy, each depth stack scaled as one float64 product.
Both give the same processed file (``tests/test_align.py``, ``tests/test_validate.py`` and
``tests/test_raw_format.py`` pin the values). Alternates, two rounds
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

import numpy as np


def _old_take(arr: np.ndarray, idx: np.ndarray) -> np.ndarray:  # session 17: through a copy of the rows
    out = np.zeros((idx.shape[0], *arr.shape[1:]), dtype=arr.dtype)
    has = idx >= 0
    out[has] = arr[idx[has]]
    return out


def _old_metres(depth: np.ndarray, scale: float) -> np.ndarray:  # session 17: one float64 product
    return (depth.astype(np.float64) * scale).astype(np.float32)


def _old_decode_frames(path, key, blobs, encoding):  # session 17: a list of frames, then stacked
    from tasks.raw_format import decode_frame

    frames = [decode_frame(np.asarray(b, dtype=np.uint8).tobytes(), encoding) for b in blobs]
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)


def _run(root: str, out: str, variant: str) -> tuple[float, float, str]:
    """Every per-episode stage on the one raw episode: (peak RSS MB, seconds, status), in this fresh process."""
    import logging

    from flows import episode_stages, fanout
    from flows.context import load_context
    from tasks import align, raw_format, validate
    from tasks.paths import DEFAULT_PIPELINE

    if variant == "session 17":
        align._take, align._metres = _old_take, _old_metres
        validate.COUNT_FRAMES = 2**62  # the whole stack in one count
        bgr_to_rgb, aligned_from = raw_format.bgr_to_rgb, align.align
        raw_format.bgr_to_rgb = lambda frames, in_place=False: bgr_to_rgb(frames)
        raw_format._decode_frames = _old_decode_frames
        align.align = lambda *a, consume=False, **k: aligned_from(*a, **k)
        real_align = episode_stages.align

        def keeping_raw(rec, ctx, memo=None):
            raw = None if memo is None else memo.get("raw")
            try:
                return real_align(rec, ctx, memo)
            finally:
                if raw is not None:
                    memo["raw"] = raw

        episode_stages.align = keeping_raw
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
        runs: dict[str, list[tuple[float, float]]] = {"the build": [], "session 17": []}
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
        base = statistics.median(mb for mb, _ in runs["session 17"])
        for variant, rs in runs.items():
            mb, s = statistics.median(m for m, _ in rs), statistics.median(x for _, x in rs)
            print(f"  {variant:12s} peak RSS {mb:6.0f} MB ({mb / base:4.2f}x session 17's)  {s:5.2f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
