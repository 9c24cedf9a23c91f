"""Benchmark: how a build's cost grows with episodes, and what nightly rebuilds and calibration fixes cost.

Prints, from one run (the shipped conf/pipeline.yaml: Prefect's process pool, isolated writers):
- cold builds at 1x, 2x and 4x the demo size (16 episodes): seconds and the ratio to 1x
  (target: 4x episodes within 4.4x the time);
- a no-change rebuild at each size, against the cold build, beyond Prefect's fixed start-up (a
  no-change rebuild of one episode) (target: at most 2% of the cold build);
- a calibration fix touching 10% of the episodes at 4x (one rig's revision valid from a time only
  the last tenth of the episodes were recorded after) (target: at most 15% of the cold build);
- the per-episode fan-out on a Dask LocalCluster of 1 and of 2 workers, 8 episodes per Dask task,
  started by the build and already running with warm workers (target: 2 workers at least 1.8x one).
Never asserts: the figures go into README.md by hand.

Run: .venv/bin/python bench/bench_operations.py [--demo 16] [--image-size 96]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from flows.prefect_env import configure


def _conf(work: Path, name: str, **runner: Any) -> Path:
    from tasks.paths import DEFAULT_PIPELINE

    cfg = yaml.safe_load(DEFAULT_PIPELINE.read_text())
    cfg["runner"] = {**cfg["runner"], **runner}
    path = work / "conf" / name / "pipeline.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg))
    return path


def _subset(sim: Path, dest: Path, n: int) -> Path:
    files = sorted((sim / "raw").rglob("*.h5"))[:n]
    for p in files:
        target = dest / p.relative_to(sim / "raw")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, target)
    return dest


def _tenth_revision(raw: Path, calib: Path, dest: Path) -> tuple[Path, int]:
    """A calibration root where one rig has a fixed revision in force for ~10% of the episodes."""
    from tasks.raw_format import read_episode_header

    shutil.copytree(calib, dest)
    seen = sorted(
        (str(meta["recorded_at"]), str(meta["rig_id"]))
        for meta, _ in (read_episode_header(p) for p in sorted(raw.rglob("*.h5")))
    )
    rig = "rig-a"
    ours = [t for t, r in seen if r == rig]
    want = max(1, round(0.1 * len(seen)))
    valid_from = ours[-want]
    src = sorted((dest / rig).glob("*.yaml"))[0]
    data = yaml.safe_load(src.read_text())
    data["calibration_id"] = f"{data['calibration_id']}-fix"
    data["valid_from"] = valid_from
    cam = data["cameras"]["rgb_primary"]
    cam["clock_offset_ns"] = int(cam["clock_offset_ns"]) + 2_000_000
    (dest / rig / f"{data['calibration_id']}.yaml").write_text(yaml.safe_dump(data))
    return dest, want


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", type=int, default=16, help="episodes of 1x (make demo builds 16)")
    ap.add_argument("--image-size", type=int, default=96)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-ops-"))
    configure(prefect_home=work / "prefect")
    from prefect.testing.utilities import prefect_test_harness

    from flows.build import run_build
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    sizes = [args.demo, 2 * args.demo, 4 * args.demo]
    sim = work / "sim"
    simulate(sim, episodes=sizes[-1], seed=3, faults="none", image_size=args.image_size)
    calib = sim / "calib"
    rows: dict[str, float] = {}
    with prefect_test_harness(server_startup_timeout=120):
        one = _subset(sim, work / "raw-1", 1)
        run_build(one, calib, work / "out-1", DEFAULT_PIPELINE)  # server, imports, URDF parse: warm
        t0 = time.perf_counter()
        run_build(one, calib, work / "out-1", DEFAULT_PIPELINE)
        fixed = time.perf_counter() - t0
        for n in sizes:
            raw = _subset(sim, work / f"raw-{n}", n)
            out = work / f"out-{n}"
            t0 = time.perf_counter()
            run_build(raw, calib, out, DEFAULT_PIPELINE)
            rows[f"cold {n}"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            rep = run_build(raw, calib, out, DEFAULT_PIPELINE)
            rows[f"no-change {n}"] = time.perf_counter() - t0
            assert rep["published"] is False and rep["recomputed"] == {}, rep["recomputed"]
        n = sizes[-1]
        raw = work / f"raw-{n}"
        fixed_calib, touched = _tenth_revision(raw, calib, work / "calib-fix")
        t0 = time.perf_counter()
        rep = run_build(raw, fixed_calib, work / f"out-{n}", DEFAULT_PIPELINE)
        rows["calibration fix"] = time.perf_counter() - t0
        aligned = rep["stages"]["align"]["computed"]
        encoded = rep["stages"]["export_rlds"]["episodes_encoded"]
        read = rep["stages"]["verify"].get("episodes_read", {})
        fan: dict[int, float] = {}
        warm: dict[int, float] = {}
        four = _subset(sim, work / "raw-4", 4)
        for workers in (1, 2):  # a LocalCluster the build starts (and stops) itself
            conf = _conf(work, f"dask-{workers}", kind="dask", max_workers=workers, episodes_per_task=8)
            rep = run_build(raw, calib, work / f"out-dask-{workers}", conf)
            fan[workers] = rep["timing"]["episodes_s"]
        for workers in (1, 2):  # a running cluster at an address, its workers warm (imports done), as in production
            from distributed import LocalCluster

            with LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=None) as cluster:
                addr = cluster.scheduler_address
                run_build(four, calib, work / f"warm-{workers}", _conf(work, f"w1-{workers}", kind="dask",
                          address=addr, max_workers=workers, episodes_per_task=1))  # fmt: skip
                conf = _conf(work, f"w-{workers}", kind="dask", address=addr, max_workers=workers, episodes_per_task=8)
                rep = run_build(raw, calib, work / f"out-warm-{workers}", conf)
                warm[workers] = rep["timing"]["episodes_s"]
    kind = yaml.safe_load(DEFAULT_PIPELINE.read_text())["runner"]["kind"]
    print(f"{args.demo} episodes = 1x, {args.image_size} px, conf/pipeline.yaml (runner {kind})")
    print(f"Prefect fixed start-up (no-change rebuild of 1 episode)  {fixed:7.1f} s")
    base = rows[f"cold {sizes[0]}"]
    for n in sizes:
        cold, again = rows[f"cold {n}"], rows[f"no-change {n}"]
        beyond = max(again - fixed, 0.0) / cold
        print(
            f"{n:4d} episodes  cold {cold:7.1f} s  ({cold / base:4.2f}x of 1x)   no-change rebuild {again:6.1f} s  "
            f"= {beyond:6.1%} of cold beyond start-up (target <= 2%)"
        )
    print(f"cost growth 4x episodes: {rows[f'cold {sizes[-1]}'] / base:4.2f}x the time (target <= 4.4x)")
    cold = rows[f"cold {sizes[-1]}"]
    print(
        f"calibration fix, {touched} of {sizes[-1]} episodes ({aligned} re-aligned, {encoded} RLDS-encoded, "
        f"verify read {read}): {rows['calibration fix']:6.1f} s "
        f"= {rows['calibration fix'] / cold:5.1%} of the cold build (target <= 15%)"
    )
    print(
        f"Dask LocalCluster started by the build, {sizes[-1]} episodes, 8 per task: per-episode fan-out "
        f"1 worker {fan[1]:6.1f} s, 2 workers {fan[2]:6.1f} s = {fan[1] / fan[2]:4.2f}x (target >= 1.8x)"
    )
    print(
        f"Dask cluster already running (workers warm), {sizes[-1]} episodes, 8 per task: per-episode fan-out "
        f"1 worker {warm[1]:6.1f} s, 2 workers {warm[2]:6.1f} s = {warm[1] / warm[2]:4.2f}x (target >= 1.8x)"
    )
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
