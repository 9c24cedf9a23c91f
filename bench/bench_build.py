"""Benchmark: a cold 100-episode build against the encode floor, and its peak memory at 10 vs 100 episodes.

Prints, from one run:
- the whole cold build (every stage, both exports, stats, verify): episodes/s and MB/s of raw input,
  each stage's share of the stage seconds, and the RLDS export's share of the build (its records are
  made in the HDF5 export's pass, from the same frames: their share of that pass's worker seconds,
  plus the shards' assembly);
- the **encode floor**: read every exported camera frame (one per control step) from raw once, PNG-encode
  each RGB frame once and write RGB and float32 depth once with HDF5 gzip level 4, on both cores (also
  with the resize to the export size, which both exports need, as a second figure), with OpenCV's PNG
  and h5py's gzip filter (writing and reading raw); and the resized floor again with the export's own
  codecs (zlib's RLE strategy for the PNGs, libdeflate for the gzip chunks written and read), the
  least work for the exports as built;
- the build's peak resident memory (this process and its worker processes) at 10 and 100 episodes.
- the CPU seconds (user + system) the build and the floor use, by process role: their ratio is what
  the build's wall time could reach against the floor's with both cores busy throughout.
The resized floors run before the builds and again after them, and count as the mean of the two: the
machine's speed drifts by 15-25% within minutes, and both runs are printed.
Targets (printed as ratios, never asserted): cold build <= 1.5x the encode floor; peak RSS < 2 GB and
within 20% between 10 and 100 episodes. Each build runs in its own process, so peaks do not mix, on
the one local Prefect server `databuild build` starts (:func:`flows.prefect_env.local_api`), and
starts as that command does: the server launched, the build's imports, the fan-out workers'
forkserver (:mod:`flows.worker_preload`); the wait for the server is not counted, the time from
the process's start is printed too.

Run: .venv/bin/python bench/bench_build.py [--episodes 100] [--small 10] [--image-size 96] [--pipeline PATH]
     [--seconds S]
(``--seconds``: long episodes, e.g. ``--episodes 4 --small 2 --seconds 60 --image-size 256`` for
the peak memory of a minute-long demonstration's build.)
(``--pipeline``: another pipeline.yaml for the builds, e.g. to measure a setting; the floor is the same.)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


class _Sampler:
    """Samples the resident memory of this process and of all its descendants every 0.05 s.

    Often enough for a short-lived worker (the verify stage's on 10 episodes peaks for a second or
    two). ``getrusage(RUSAGE_CHILDREN)`` is no use here: a spawned worker's maxrss counts the
    parent's pages it was forked with.
    """

    def __init__(self) -> None:
        import psutil

        self.me = psutil.Process()
        self.peak: dict[str, Any] = {"self_mb": 0.0, "total_mb": 0.0, "largest_child_mb": 0.0}
        self.peak |= {"largest_child": "", "at_peak": ""}
        self._cpu: dict[int, list[Any]] = {}  # pid -> [role, cpu seconds at first sight, last seen, sightings]
        self._me_cpu0 = _cpu_s(self.me)
        self._sampler_cpu = 0.0
        self._started = False  # the processes of the first sample (the Prefect server) count from there
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        while not self._stop.wait(0.05):
            self._sampler_cpu = time.thread_time()
            try:
                me = self.me.memory_info().rss / 2**20
                kids = []
                for c in self.me.children(recursive=True):
                    try:
                        kids.append((c.memory_info().rss / 2**20, c))
                        self._account(c)
                    except psutil.Error:
                        pass
            except psutil.Error:
                continue
            self._started = True
            top, child = max(kids, key=lambda x: x[0], default=(0.0, None))
            if child is not None and top > self.peak["largest_child_mb"]:
                self.peak["largest_child"] = _role(child)
            if me + sum(m for m, _ in kids) > self.peak["total_mb"]:  # who holds what at the peak
                self.peak["at_peak"] = ", ".join(f"{_role(c)} {m:.0f}" for m, c in sorted(kids, key=lambda x: -x[0]))
            for k, v in (("self_mb", me), ("total_mb", me + sum(m for m, _ in kids)), ("largest_child_mb", top)):
                self.peak[k] = max(self.peak[k], round(v, 1))

    def __enter__(self) -> _Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak["cpu"] = self.cpu()

    def _account(self, proc: Any) -> None:
        """Note a descendant's CPU seconds; a process already running at the start counts from there.

        Its role is looked up again every 20 sightings (a verify loader's process maps tensorflow or
        torch only once it imported them); a look-up that fails keeps the role seen before.
        """
        now = _cpu_s(proc)
        entry = self._cpu.get(proc.pid)
        if entry is None:
            entry = self._cpu[proc.pid] = ["?", now if not self._started else 0.0, now, 0]
        entry[2] = now
        if entry[3] % 20 == 0:
            role = _role(proc)  # "?" when its maps cannot be read (it is exiting): the role seen before stands
            entry[0] = entry[0] if role == "?" else role
        entry[3] += 1

    def cpu(self) -> dict[str, float]:
        """CPU seconds since the start by role: ``build process`` (less this sampler's thread), then each child role."""
        out = {"build process": round(_cpu_s(self.me) - self._me_cpu0 - self._sampler_cpu, 1)}
        for role, first, last, _ in self._cpu.values():
            out[role] = round(out.get(role, 0.0) + last - first, 1)
        return out


def _cpu_s(proc: Any) -> float:
    """A process's own CPU seconds, user + system (its children are counted as processes of their own)."""
    t = proc.cpu_times()
    return t.user + t.system


def _role(proc: Any) -> str:
    """What a worker process is, from the libraries it has mapped (spawned workers share one command line)."""
    try:
        if "uvicorn" in " ".join(proc.cmdline()):
            return "Prefect server"
        maps = Path(f"/proc/{proc.pid}/maps").read_text()
    except (OSError, Exception):
        return "?"
    for lib, name in (("libtorch", "torch"), ("libtensorflow", "tensorflow"), ("_pywrap_tensorflow", "tensorflow")):
        if lib in maps:
            return name
    return "python"


def child_build(raw: Path, calib: Path, out: Path, config: Path) -> None:
    t_start = time.perf_counter()
    from flows.prefect_env import configure, start_server

    configure(prefect_home=out.parent / f"prefect-{out.name}")
    start_server()  # as `databuild build` starts: the server, the imports, then the fan-out workers' forkserver
    from flows import worker_preload
    from flows.build import run_build
    from flows.prefect_env import local_api
    from tasks.config import load_pipeline_config

    if load_pipeline_config(config).runner.kind == "processes":
        worker_preload.preload()

    t_api = time.perf_counter()
    with local_api():  # the server `databuild build` runs on (run_build's own local_api finds it), outside the clock
        api_s = time.perf_counter() - t_api
        with _Sampler() as mem:
            t0 = time.perf_counter()
            rep = run_build(raw, calib, out, config)
            wall = time.perf_counter() - t0
    result = {"wall": wall, "api_s": api_s, "stages": rep["stages"], "summary": rep["summary"], "timing": rep["timing"]}
    result["command_s"] = time.perf_counter() - t_start  # as `databuild build` takes: imports, server, build
    result |= mem.peak
    print(json.dumps(result))


def _exported(stream: Any, control_hz: int) -> np.ndarray:
    """The frames an export carries: one per control step over the stream's span (most recent at or before)."""
    ts = stream.timestamps_ns
    steps = np.arange(ts[0], ts[-1] + 1, 1_000_000_000 // control_hz)
    return stream.data[np.searchsorted(ts, steps, side="right") - 1]


def _h5py_read(ds: h5py.Dataset) -> Any:
    """The stock floor's raw reads: h5py's own deflate filter (zlib)."""
    return ds[()]


def _floor_episode(args: tuple[str, str, bool, str]) -> tuple[int, float]:
    """Encode-floor work of one raw episode; returns bytes written and the CPU seconds it took.

    ``codecs``: ``stock`` (OpenCV's PNG at level 3 with zlib's default strategy, h5py's gzip filter at
    level 4, and h5py's filter reading the raw file: the floor as this benchmark has measured it since
    it was written) or ``build`` (the export's own: :func:`tasks.rlds.episode.encode_png`, and each
    frame one chunk made by :func:`tasks.deflate.write_frames`, libdeflate, at level 4; the raw file
    read as ingest reads it, its gzip chunks inflated by libdeflate, :func:`tasks.deflate.read_array`).
    """
    t0 = time.process_time()
    import cv2

    from tasks import raw_format
    from tasks.config import load_pipeline_config
    from tasks.deflate import create_frames, read_array, write_frames
    from tasks.modality_spec import load_modality_spec
    from tasks.paths import CONF_ROOT, DEFAULT_PIPELINE
    from tasks.resize import resize_frames
    from tasks.rlds.episode import encode_png
    from tasks.vocab import ModalityKind

    raw, out, resize, codecs = Path(args[0]), Path(args[1]), args[2], args[3]
    spec = load_modality_spec(CONF_ROOT / "modalities.yaml")
    control_hz = load_pipeline_config(DEFAULT_PIPELINE).alignment.control_hz
    raw_format.read_array = read_array if codecs == "build" else _h5py_read
    ep = raw_format.read_raw_episode(raw)
    with h5py.File(out, "w") as f:
        for m in spec.modalities:
            if m.kind == ModalityKind.VECTOR or m.name not in ep.observations:
                continue
            frames = _exported(ep.observations[m.name], control_hz)
            if resize:
                frames = resize_frames(frames, m.export_size, depth=m.kind == ModalityKind.DEPTH)
            if m.kind == ModalityKind.RGB:
                for frame in frames:
                    if codecs == "build":
                        encode_png(frame, 3)
                    else:
                        cv2.imencode(".png", np.ascontiguousarray(frame[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 3])
            data = frames.astype(np.float32 if m.kind == ModalityKind.DEPTH else np.uint8)
            if codecs == "build":
                write_frames(create_frames(f, m.name, data.shape, data.dtype, 4), data, 4)
            else:
                f.create_dataset(m.name, data=data, chunks=(1, *data.shape[1:]), compression="gzip", compression_opts=4)
    n = out.stat().st_size
    out.unlink()
    return n, time.process_time() - t0


def encode_floor(files: list[Path], work: Path, resize: bool, codecs: str = "stock") -> tuple[float, float]:
    """The floor's wall seconds on two worker processes, and the CPU seconds its episodes took."""
    work.mkdir(parents=True, exist_ok=True)
    jobs = [(str(p), str(work / f"{i}.h5"), resize, codecs) for i, p in enumerate(files)]
    with ProcessPoolExecutor(2) as pool:
        list(pool.map(_floor_episode, jobs[:2]))  # warm the workers' imports, outside the timing
        t0 = time.perf_counter()
        done = list(pool.map(_floor_episode, jobs))
        return time.perf_counter() - t0, sum(cpu for _, cpu in done)


def _subset(src: Path, dest: Path, n: int) -> Path:
    files = sorted(src.rglob("*.h5"))[:n]
    for p in files:
        d = dest / p.relative_to(src)
        d.parent.mkdir(parents=True, exist_ok=True)
        os.link(p, d)
    return dest


def _build(raw: Path, calib: Path, out: Path, config: Path) -> dict:
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", "TF_ENABLE_ONEDNN_OPTS": "0"}
    cmd = [sys.executable, __file__, "--child", str(raw), str(calib), str(out), str(config)]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if run.returncode != 0:
        raise SystemExit(f"build failed:\n{run.stderr[-4000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--small", type=int, default=10)
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--pipeline", type=Path, default=None, help="the builds' pipeline.yaml (default: conf's)")
    long = "episodes this long (the simulator's motion slowed to fill them; default: its own ~6 s)"
    ap.add_argument("--seconds", type=float, default=None, help=long)
    ap.add_argument("--child", nargs=4, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child_build(*args.child)
        return
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    config = (args.pipeline or DEFAULT_PIPELINE).resolve()
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-build-"))
    try:
        if args.seconds is None:
            simulate(work / "sim", episodes=args.episodes, seed=3, faults="none", image_size=args.image_size)
        else:  # long episodes, as bench_episode_memory makes them
            from bench_episode_memory import _simulate

            _simulate(work / "sim", args.seconds, args.image_size, episodes=args.episodes, seed=3)
        raw, calib = work / "sim" / "raw", work / "sim" / "calib"
        files = sorted(raw.rglob("*.h5"))
        raw_mb = sum(p.stat().st_size for p in files) / 1e6
        floor, _ = encode_floor(files, work / "floor", resize=False)
        resized_before = encode_floor(files, work / "floor", resize=True)
        own_before = encode_floor(files, work / "floor", resize=True, codecs="build")
        small = _build(_subset(raw, work / "raw-small", args.small), calib, work / "out-small", config)
        big = _build(raw, calib, work / "out-big", config)
        resized_after = encode_floor(files, work / "floor", resize=True)  # again: the machine's speed drifts
        own_after = encode_floor(files, work / "floor", resize=True, codecs="build")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    stages = big["stages"]
    stage_s = sum(v["seconds"] for v in stages.values())
    # the RLDS records are made in the HDF5 export's pass (same workers, same frames): its share of that pass
    hdf5_ws = stages["export_hdf5"].get("worker_seconds", 0.0)
    rlds_ws = stages["export_rlds"].get("encode_worker_seconds", 0.0)
    in_pass = stages["export_hdf5"]["seconds"] * rlds_ws / max(hdf5_ws + rlds_ws, 1e-9)
    rlds_s = stages["export_rlds"]["seconds"] + in_pass
    print(f"{args.episodes} episodes at {args.image_size} px, {raw_mb:.1f} MB raw (export size: conf/modalities.yaml; "
          f"built with {config})")  # fmt: skip
    print(f"cold build           {big['wall']:8.1f} s  {args.episodes / big['wall']:6.2f} episodes/s  "
          f"{raw_mb / big['wall']:6.2f} MB/s raw  ({big['summary']})")  # fmt: skip
    print(f"  Prefect server     {big['api_s']:8.1f} s  (the wait for its start after the imports, outside the "
          f"build's time; from the command's start to the build's end {big['command_s']:.1f} s)")  # fmt: skip
    print(f"  per-episode fan-out {big['timing']['episodes_s']:7.1f} s  (every per-episode stage, on the task runner)")
    for name in ("ingest", "align", "export_hdf5", "export_rlds", "verify"):
        s = stages.get(name, {}).get("seconds", 0.0)
        print(f"  {name:18s} {s:8.1f} s  {s / stage_s:6.1%} of stage seconds")
    print(f"RLDS export          {rlds_s:8.1f} s  {rlds_s / big['wall']:6.1%} of the build: its records' share of the "
          f"export pass ({in_pass:.1f} s: {rlds_ws:.1f} of {hdf5_ws + rlds_ws:.1f} worker seconds) + the assembly "
          f"({stages['export_rlds']['seconds']:.1f} s)")  # fmt: skip
    print(f"encode floor         {floor:8.1f} s  (read raw frames, PNG-encode RGB, HDF5 gzip 4 RGB + depth, 2 cores; "
          "OpenCV's PNG at level 3, h5py's gzip filter)")  # fmt: skip
    floors = {}
    for name, before, after, what in (
        ("resized", resized_before, resized_after, "the same codecs"),
        ("resized, build's codecs", own_before, own_after, "OpenCV's PNG at zlib's RLE strategy, libdeflate chunks"),
    ):
        floors[name] = ((before[0] + after[0]) / 2, (before[1] + after[1]) / 2)
        print(f"  {name + ':':23s} {floors[name][0]:6.1f} s  (frames at the export size, as both exports carry them; "
              f"{what}; the mean of {before[0]:.1f} s before the builds and {after[0]:.1f} s after; "
              f"CPU {before[1]:.0f} and {after[1]:.0f} s)")  # fmt: skip
    ratios = ", ".join(f"the {k} floor {big['wall'] / w:.2f}" for k, (w, _) in floors.items())
    print(f"ratio cold / floor   {big['wall'] / floor:8.2f}  (target <= 1.5); against {ratios}")
    cpu = big["cpu"]
    build_cpu = sum(cpu.values())
    roles = ", ".join(f"{k} {v:.0f}" for k, v in sorted(cpu.items(), key=lambda x: -x[1]))
    print(f"CPU seconds          build {build_cpu:.0f} ({roles})")
    busy = build_cpu / big["wall"] / 2
    for k, (w, c) in floors.items():
        print(f"ratio of CPU seconds {build_cpu / c:8.2f}  against the {k} floor's {c:.0f} (cores busy: the build "
              f"{busy:.0%}, the floor {c / w / 2:.0%}); with both cores busy throughout, this work takes "
              f">= {build_cpu / 2:.1f} s = {build_cpu / 2 / w:.2f}x that floor")  # fmt: skip
    peak_small, peak_big = small["total_mb"], big["total_mb"]
    for n, r in ((args.small, small), (args.episodes, big)):
        print(f"peak RSS {n:3d} episodes {r['total_mb']:7.0f} MB with every worker and the Prefect server "
              f"(build process {r['self_mb']:.0f} MB, largest child {r['largest_child_mb']:.0f} MB, "
              f"{r['largest_child']}; at the peak, its children in MB: {r['at_peak']})")  # fmt: skip
    print(f"ratio peak {args.episodes}/{args.small}   {peak_big / peak_small:8.2f}  (target <= 1.2; < 2048 MB)")


if __name__ == "__main__":
    main()
