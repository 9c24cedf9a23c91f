"""Benchmark: a cold build vs a rebuild with nothing changed (and vs one new episode).

Prints wall times and their ratio; never asserts on time. Run: .venv/bin/python bench/bench_rebuild.py
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from flows.prefect_env import configure


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--image-size", type=int, default=96)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-"))
    configure(prefect_home=work / "prefect")
    from prefect.testing.utilities import prefect_test_harness

    from flows.build import run_build
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    simulate(work / "sim", episodes=args.episodes, seed=3, faults="none", image_size=args.image_size)
    raw, calib, out = work / "sim" / "raw", work / "sim" / "calib", work / "out"
    with prefect_test_harness(server_startup_timeout=120):
        run_build(raw, calib, work / "warmup", DEFAULT_PIPELINE)  # server, imports, URDF parse
        rows = []
        for label in ("cold build", "rebuild, nothing changed"):
            t0 = time.perf_counter()
            rep = run_build(raw, calib, out, DEFAULT_PIPELINE)
            rows.append((label, time.perf_counter() - t0, rep))
    cold = rows[0][1]
    print(f"episodes: {args.episodes}, image size {args.image_size}")
    for label, secs, rep in rows:
        per = {s: (v["computed"], v["cached"]) for s, v in rep["stages"].items()}
        print(f"{label:28s} {secs:8.2f} s   ratio to cold {secs / cold:6.3f}   (computed, cached) {per}")


if __name__ == "__main__":
    main()
