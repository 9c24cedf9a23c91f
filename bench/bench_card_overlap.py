"""Benchmark: the dataset stages with the card's plots and preview sheets drawn while the verify loaders run.

Against session 16's order (both drawn after the loaders, before the report), in the same run,
alternating. Each build starts from the per-episode stages of one cold build (their cache entries
kept), with no export, no verify finding and no preview sheet cached: the export pass, verify
reading every episode, the card and the page run cold, as in a cold build. Faults are simulated
(``faults="all"``), so some episodes are flagged and have preview sheets to draw.

Prints each build's wall time, its export pass (the same work in both: how far the machine
drifted), its verify stage (the loaders, with the drawing beside them or not) and the time after
the loaders (the report, card and page, and the drawing in the old order), their means and
ratios. Never asserts.

Run: .venv/bin/python bench/bench_card_overlap.py [--episodes 40] [--image-size 96] [--rounds 2]
"""

from __future__ import annotations

import argparse
import atexit
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

#: Cache stages a dataset-stage run fills: removed before each build so that it runs them cold.
DATASET_STAGE_CACHES = ("export_hdf5", "export_rlds", "export_rlds_episode", "verify", "verify_episode", "preview")


class AfterLoaders:
    """Session 16's order: nothing drawn while the loaders run; :meth:`result` draws (after them)."""

    draw: Any = None  # the build's own drawing (EarlyDrawing._draw), set before the class stands in for it

    def __init__(self, draft: dict[str, Any], records: list[dict[str, Any]], ctx: Any, staging: Path) -> None:
        self.args = (draft, records, ctx, staging)

    def result(self) -> Any:
        return AfterLoaders.draw(*self.args)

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
    sys.stdout.reconfigure(line_buffering=True)
    from flows.prefect_env import configure

    work = Path(tempfile.mkdtemp(prefix="databuild-bench-card-"))
    home = Path(tempfile.mkdtemp(prefix="databuild-bench-card-prefect-"))
    atexit.register(shutil.rmtree, home, True)  # registered first, so it runs after Prefect's own exit handlers
    configure(prefect_home=home)
    from flows import export_stage, presentation
    from flows.build import run_build
    from flows.prefect_env import local_api
    from tasks.paths import DEFAULT_PIPELINE
    from tasks.simulate import simulate

    early = presentation.EarlyDrawing
    AfterLoaders.draw = early._draw
    real_verify, ended = export_stage.verify, {}

    def verify(*a: Any, **kw: Any) -> Any:  # the loaders' stage, its end time noted
        try:
            return real_verify(*a, **kw)
        finally:
            ended["verify"] = time.perf_counter()

    export_stage.verify = verify
    variants = {"while the loaders run": early, "after them (session 16)": AfterLoaders}
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in variants}
    try:
        simulate(work / "sim", episodes=args.episodes, seed=5, faults="all", image_size=args.image_size)
        raw, calib = work / "sim" / "raw", work / "sim" / "calib"
        with local_api():  # one server for every build, its start outside the timings
            first = run_build(raw, calib, work / "first", DEFAULT_PIPELINE)
            flagged = first["summary"]["flagged"]
            for r in range(args.rounds):
                for name, drawing in variants.items():
                    out = _cold_dataset_stages(work / "first", work / f"out-{r}-{drawing.__name__}")
                    presentation.EarlyDrawing = drawing
                    try:
                        t0 = time.perf_counter()
                        rep = run_build(raw, calib, out, DEFAULT_PIPELINE)
                        end = time.perf_counter()
                    finally:
                        presentation.EarlyDrawing = early
                    st = rep["stages"]
                    row = {"wall": end - t0, "export": st["export_hdf5"]["seconds"], "verify": st["verify"]["seconds"]}
                    row["after"] = end - ended["verify"]
                    rows[name].append(row)
                    print(f"round {r + 1}  {name:24s} {row['wall']:6.1f} s  (export pass {row['export']:.1f} s, "
                          f"verify {row['verify']:.1f} s, after the loaders {row['after']:.2f} s)")  # fmt: skip
                    shutil.rmtree(out, ignore_errors=True)
    finally:
        export_stage.verify = real_verify
        shutil.rmtree(work, ignore_errors=True)
    mean = {k: {f: sum(r[f] for r in v) / len(v) for f in v[0]} for k, v in rows.items()}
    print(f"{args.episodes} episodes at {args.image_size} px ({flagged} flagged: preview sheets), "
          f"the dataset stages cold, means of {args.rounds}:")  # fmt: skip
    for k, m in mean.items():
        print(f"  {k:24s} {m['wall']:6.1f} s  (export pass {m['export']:.1f} s, verify {m['verify']:.1f} s, "
              f"after the loaders {m['after']:.2f} s)")  # fmt: skip
    a, b = mean.values()
    print(f"ratio, after the loaders   {a['after'] / b['after']:6.3f}  ({b['after'] - a['after']:+.2f} s)")
    print(f"ratio, verify              {a['verify'] / b['verify']:6.3f}  (the drawing beside the loaders)")
    print(f"ratio, whole               {a['wall'] / b['wall']:6.3f}  ({b['wall'] - a['wall']:+.1f} s; the export pass "
          f"{b['export'] - a['export']:+.1f} s of it, drift: that pass is the same in both)")  # fmt: skip


if __name__ == "__main__":
    main()
