"""Benchmark: the dataset stages with the card's plots and preview sheets drawn while the verify loaders run.

Against session 16's order (both drawn after the loaders, before the report), in the same run,
alternating. Each build starts from the per-episode stages of one cold build (their cache entries
kept), with no export, no verify finding and no preview sheet cached: the export pass, verify
reading every episode, the card and the page run cold, as in a cold build. Faults are simulated
(``faults="all"``), so some episodes are flagged and have preview sheets to draw.

Prints each build's wall time (and its verify stage's), the means and their ratio. Never asserts.

Run: .venv/bin/python bench/bench_card_overlap.py [--episodes 40] [--image-size 96] [--rounds 2]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

#: Cache stages a dataset-stage run fills: removed before each build so that it runs them cold.
DATASET_STAGE_CACHES = ("export_hdf5", "export_rlds", "export_rlds_episode", "verify", "verify_episode", "preview")


class AfterLoaders:
    """Session 16's order: nothing drawn while the loaders run; :meth:`result` draws (after them)."""

    def __init__(self, draft: dict[str, Any], records: list[dict[str, Any]], ctx: Any, staging: Path) -> None:
        self.args = (draft, records, ctx, staging)

    def result(self) -> tuple[dict[str, Any], dict[str, Any]]:
        from flows.presentation import EarlyDrawing

        return EarlyDrawing._draw(*self.args)

    def cancel(self) -> None:
        pass


def _cold_dataset_stages(first: Path, dest: Path) -> Path:
    shutil.copytree(first, dest, ignore=shutil.ignore_patterns("export"))
    for stage in DATASET_STAGE_CACHES:
        shutil.rmtree(dest / "cache" / stage, ignore_errors=True)
    return dest


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    from flows.prefect_env import configure

    work = Path(tempfile.mkdtemp(prefix="databuild-bench-card-"))
    configure(prefect_home=work / "prefect")
    from flows import presentation
    from flows.build import run_build
    from flows.prefect_env import local_api
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    early = presentation.EarlyDrawing
    times: dict[str, list[float]] = {"while the loaders run": [], "after them (session 16)": []}
    try:
        simulate(work / "sim", episodes=args.episodes, seed=5, faults="all", image_size=args.image_size)
        raw, calib = work / "sim" / "raw", work / "sim" / "calib"
        with local_api():  # one server for every build, its start outside the timings
            first = run_build(raw, calib, work / "first", DEFAULT_PIPELINE)
            flagged = first["summary"]["flagged"]
            for r in range(args.rounds):
                for name, drawing in zip(times, (early, AfterLoaders), strict=True):
                    out = _cold_dataset_stages(work / "first", work / f"out-{r}-{len(times[name])}-{drawing.__name__}")
                    presentation.EarlyDrawing = drawing
                    try:
                        t0 = time.perf_counter()
                        rep = run_build(raw, calib, out, DEFAULT_PIPELINE)
                        wall = time.perf_counter() - t0
                    finally:
                        presentation.EarlyDrawing = early
                    times[name].append(wall)
                    st = rep["stages"]
                    print(f"round {r + 1}  {name:24s} {wall:6.1f} s  (verify {st['verify']['seconds']:.1f} s, "
                          f"preview sheets {st['preview']['seconds']:.2f} s)", flush=True)  # fmt: skip
                    shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    means = {k: sum(v) / len(v) for k, v in times.items()}
    a, b = means.values()
    print(f"{args.episodes} episodes at {args.image_size} px ({flagged} flagged: preview sheets), "
          "the dataset stages cold:")  # fmt: skip
    for k, m in means.items():
        print(f"  {k:24s} {m:6.1f} s (mean of {len(times[k])})")
    print(f"ratio                      {a / b:6.3f}  ({b - a:+.1f} s)")


if __name__ == "__main__":
    main()
