"""Benchmark: the RLDS record of an episode written piece by piece, against session 18's whole-message serializer.

Session 18 made each episode's record with TFDS's ``ExampleSerializer``: the per-step example
(``read_episode``) encoded step by step, one ``tf.train.Example`` message holding every PNG and
depth stream, serialized, then framed (each a copy of the record), with the depth frames kept as
float32 arrays and as the keys of their zlib streams. The build now writes the same bytes from
whole-episode arrays, each feature serialized on its own and the frames' bytes written as they are
(:mod:`tasks.rlds.record`).

Prints, from one run:
- one long episode (``--seconds`` at ``--image-size``, the simulator's motion slowed to fill it):
  the export worker's peak resident memory and time for that episode (HDF5 file and RLDS record,
  as :func:`flows.export_stage.export_one` makes them), each run in a fresh process, both ways,
  alternating for ``--rounds``; and whether the two records are the same bytes;
- ``--short`` simulated episodes at 96 px: the record's own time per episode (from the same
  PNGs and depth streams in memory, the PNG encoding itself not counted), both ways alternating.
Never asserts.

Run: .venv/bin/python bench/bench_record.py [--seconds 60] [--image-size 256] [--rounds 2] [--short 20]
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing
import resource
import shutil
import statistics
import tempfile
import time
import types
import zlib
from pathlib import Path
from typing import Any

import numpy as np


def _chain(root: str, out: str) -> list[dict[str, Any]]:
    """Every per-episode stage of every raw episode (no Prefect): the final records."""
    import logging

    from flows import episode_stages, fanout
    from flows.context import load_context
    from tasks.paths import DEFAULT_PIPELINE

    logging.disable(logging.WARNING)
    raw = Path(root) / "raw"
    ctx = load_context(raw, Path(root) / "calib", Path(out), DEFAULT_PIPELINE)
    return [fanout.run_episode(episode_stages.new_record(raw, p), ctx) for p in fanout.discover(raw)]


def _job(root: str, out: str, rec: dict[str, Any], cache: Path) -> dict[str, Any]:
    """The export job :func:`flows.export_stage.export_episodes` makes for this one episode (split train)."""
    from flows import export_stage
    from flows.context import load_context
    from tasks import export_hdf5
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.rlds.spec import spec_from_modalities

    ctx = load_context(Path(root) / "raw", Path(root) / "calib", Path(out), DEFAULT_PIPELINE)
    processed = Path(rec["paths"]["processed"])
    shapes = export_hdf5.dataset_shapes([processed], ctx.spec)
    cfg = ctx.cfg.export
    return {
        "episode_id": rec["episode_id"],
        "split": "train",
        "key": "0" * 64,
        "cache_root": str(cache),
        "processed": str(processed),
        "spec": ctx.spec,
        "shapes": {k: list(v) for k, v in shapes.items()},
        "extra": export_stage._extra_metadata(rec, "train", {}),
        "gzip_level": cfg.gzip_level,
        "stats": cfg.stats.model_dump(),
        "rlds": {
            "key": "1" * 64,
            "spec": spec_from_modalities(ctx.spec, shapes, name="bench_record", version="0.1.0"),
            "png_level": cfg.png_compression,
            "zlib_level": cfg.gzip_level,
        },
    }


def _old_record(path: Path, rlds: dict[str, Any], frames: dict[str, list[Any]], keyed: dict[bytes, bytes]) -> bytes:
    """Session 18's record: the per-step example, TFDS's whole-message serializer, depth streams looked up by bytes."""
    from tensorflow_datasets.core.features import tensor_feature

    from tasks.deflate import compress
    from tasks.rlds.builder import EpisodeSerializer
    from tasks.rlds.episode import read_episode

    level = rlds["zlib_level"]
    _, example = read_episode(path, rlds["spec"], rlds["png_level"], frames=frames)
    before = tensor_feature.zlib
    lookup = types.SimpleNamespace(compress=lambda d: keyed.get(d) or compress(d, level), decompress=zlib.decompress)
    tensor_feature.zlib = lookup
    try:
        return EpisodeSerializer(rlds["spec"], None)(example)  # None: the lookup above stays in place
    finally:
        tensor_feature.zlib = before


def _keyed(frames: dict[str, list[Any]], streams: Any, names: tuple[str, ...]) -> dict[bytes, bytes]:
    """Session 18's ``Deflated``: each depth frame's stream under the frame's bytes."""
    return {
        np.ascontiguousarray(fr, "<f4").tobytes(): s
        for d in names
        for fr, s in zip(frames[d], streams.streams[d], strict=True)
    }


def _old_export(job: dict[str, Any]) -> Path:
    """Session 18's export of one episode: depth frames kept as arrays and as their streams' keys, then the record."""
    from flows.export_stage import episode_partials
    from tasks import export_hdf5
    from tasks.deflate import FrameStreams
    from tasks.rlds.episode import export_frames
    from tasks.rlds.tfrecord import write_record_file

    spec, rlds = job["spec"], job["rlds"]
    frames: dict[str, list[Any]] = {}
    streams = FrameStreams(job["gzip_level"])

    def see(name: str, array: Any, present: bool) -> None:
        if present:
            episode_partials(name, array, spec, job["stats"])
        values = export_frames(name, array, rlds["spec"], rlds["png_level"])  # depth too, as float32 frames
        if values is not None:
            frames[name] = values

    out = Path(job["cache_root"]) / f"{job['episode_id']}.h5"
    shapes = {k: tuple(v) for k, v in job["shapes"].items()}
    export_hdf5.write_export_episode(
        out, Path(job["processed"]), spec, shapes, extra_metadata=job["extra"], gzip_level=job["gzip_level"],
        on_array=see, depth_streams=streams,
    )  # fmt: skip
    keyed = _keyed(frames, streams, rlds["spec"].depth_names)
    del streams
    record = Path(job["cache_root"]) / "old.tfrecord"
    write_record_file(record, _old_record(out, rlds, frames, keyed))
    return record


def _export(job: dict[str, Any], variant: str) -> tuple[float, float, str]:
    """One episode's export in this fresh process: (peak RSS MB, seconds, sha256 of its record file)."""
    import tasks.rlds.builder  # noqa: F401 - imported before the clock starts, as in a warm export worker
    from flows import export_stage
    from flows.cache import StageCache
    from tasks.vocab import Stage

    t0 = time.perf_counter()
    if variant == "the build":
        export_stage.export_one(job)
        cache = StageCache(Path(job["cache_root"]))
        record = cache.dir(Stage.EXPORT_RLDS_EPISODE.value, job["rlds"]["key"]) / export_stage.RLDS_RECORD
    else:
        record = _old_export(job)
    seconds = time.perf_counter() - t0
    digest = hashlib.sha256(record.read_bytes()).hexdigest()
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, seconds, digest


def _record_times(root: str, out: str, recs: list[dict[str, Any]], work: Path) -> dict[str, list[float]]:
    """Seconds of each short episode's record, both ways alternating, from the same PNGs and streams."""
    from tasks import export_hdf5
    from tasks.deflate import FrameStreams
    from tasks.rlds.episode import export_frames
    from tasks.rlds.record import RecordWriter
    from tasks.rlds.tfrecord import write_record_file

    times: dict[str, list[float]] = {"the build": [], "session 18": []}
    for i, rec in enumerate(recs):
        job = _job(root, out, rec, work)
        rlds, spec = job["rlds"], job["rlds"]["spec"]
        arrays: dict[str, Any] = {}
        streams = FrameStreams(job["gzip_level"])
        h5 = work / f"{rec['episode_id']}.h5"
        export_hdf5.write_export_episode(
            h5, Path(job["processed"]), job["spec"], {k: tuple(v) for k, v in job["shapes"].items()},
            extra_metadata=job["extra"], gzip_level=job["gzip_level"],
            on_array=lambda n, a, p, kept=arrays: kept.__setitem__(n, a), depth_streams=streams,
        )  # fmt: skip
        pngs = {c: export_frames(c, arrays[c], spec, rlds["png_level"]) for c in spec.camera_names}
        depth = {d: export_frames(d, arrays[d], spec, None) for d in spec.depth_names}
        keyed = _keyed(depth, streams, spec.depth_names)
        writer = RecordWriter(spec, rlds["png_level"], rlds["zlib_level"])
        order = ("the build", "session 18") if i % 2 == 0 else ("session 18", "the build")
        for variant in order:
            t0 = time.perf_counter()
            if variant == "the build":
                writer.write(work / "new.tfrecord", h5, pngs, streams)
            else:
                write_record_file(work / "old.tfrecord", _old_record(h5, rlds, {**pngs, **depth}, keyed))
            times[variant].append(time.perf_counter() - t0)
        if (work / "new.tfrecord").read_bytes() != (work / "old.tfrecord").read_bytes():
            raise SystemExit(f"{rec['episode_id']}: the two records differ")
    return times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--short", type=int, default=20, help="short simulated episodes for the record's time")
    args = ap.parse_args()
    from bench_episode_memory import _simulate  # the long episode, as that benchmark makes it

    from flows.prefect_env import configure
    from tasks.simulate import simulate

    configure()
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-record-"))
    try:
        spawn = multiprocessing.get_context("spawn")
        with spawn.Pool(1) as pool:  # each step in a process of its own: peaks do not mix
            pool.apply(_simulate, (work / "long", args.seconds, args.image_size))
        with spawn.Pool(1) as pool:
            (rec,) = pool.apply(_chain, (str(work / "long"), str(work / "long-out")))
        assert rec["status"] == "ok", rec["status"]
        runs: dict[str, list[tuple[float, float, str]]] = {"the build": [], "session 18": []}
        for r in range(args.rounds):
            for variant in runs:
                cache = work / f"cache-{r}-{variant.replace(' ', '')}"
                job = _job(str(work / "long"), str(work / "long-out"), rec, cache)
                with spawn.Pool(1) as pool:
                    runs[variant].append(pool.apply(_export, (job, variant)))
                shutil.rmtree(cache, ignore_errors=True)
        steps = rec["steps"] if "steps" in rec else "?"
        print(f"one {args.seconds:.0f} s episode at {args.image_size} px ({steps} steps), its export (HDF5 + RLDS):")
        base = statistics.median(mb for mb, _, _ in runs["session 18"])
        for variant, rs in runs.items():
            mb, s = statistics.median(m for m, _, _ in rs), statistics.median(x for _, x, _ in rs)
            print(f"  {variant:12s} peak RSS {mb:6.0f} MB ({mb / base:4.2f}x session 18's)  {s:5.2f} s")
        digests = {d for rs in runs.values() for _, _, d in rs}
        print(f"  the records are {'the same bytes' if len(digests) == 1 else 'DIFFERENT'} both ways")

        simulate(work / "short", episodes=args.short, seed=3, faults="none", image_size=96)
        recs = [r for r in _chain(str(work / "short"), str(work / "short-out")) if r["status"] == "ok"]
        (work / "records").mkdir()
        times = _record_times(str(work / "short"), str(work / "short-out"), recs, work / "records")
        new, old = (statistics.median(times[v]) * 1000 for v in ("the build", "session 18"))
        print(f"{len(recs)} simulated episodes at 96 px, the record alone (PNGs and depth streams in memory):")
        print(f"  the build {new:6.1f} ms, session 18 {old:6.1f} ms an episode (median): {new / old:4.2f}x")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
