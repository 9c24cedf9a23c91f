"""Benchmark: detection recall per soft fault and false-positive rate on clean episodes.

Simulates episodes with mixed soft faults (at the simulator's default magnitudes) at several
seeds, runs every consistency check and validation's causality on each, and prints, per fault
type, the share of its episodes each check flags, the share any check flags (recall) and the
share of clean episodes flagged (false positives), then each check's values on clean vs faulted
episodes. Never asserts. The targets (issue 4): recall >= 95% for every fault type, false
positives <= 2% on clean episodes, over >= 100 episodes.
Run: .venv/bin/python bench/bench_consistency.py [--seeds 6] [--episodes 35] [--image-size 96]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from tasks.config import PipelineConfig
from tasks.offline import soft_fault_checks
from tasks.simulate import SOFT_FAULTS, simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--episodes", type=int, default=35, help="per seed (rounds of every soft fault plus 2 clean)")
    ap.add_argument("--image-size", type=int, default=96, help="the simulator's default")
    ap.add_argument("--projection-frac", type=float, help="override consistency.projection_max_median_frac")
    args = ap.parse_args()
    cfg = PipelineConfig()
    if args.projection_frac is not None:
        over = {**cfg.consistency.model_dump(), "projection_max_median_frac": args.projection_frac}
        cfg = cfg.model_copy(update={"consistency": type(cfg.consistency)(**over)})
    faults = ",".join(SOFT_FAULTS)
    flags: dict[str, list[set[str]]] = defaultdict(list)  # fault kind -> per episode, the checks that flagged
    values: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))  # kind -> check -> values
    per_round = len(SOFT_FAULTS) + 2
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-consistency-") as tmp:
        for seed in range(args.seeds):
            for r in range(max(1, args.episodes // per_round)):
                sub = Path(tmp) / f"s{seed}r{r}"
                lab = simulate(sub, episodes=per_round, seed=1000 * seed + r, faults=faults, image_size=args.image_size)
                for stem, truth in lab["episodes"].items():
                    checks = soft_fault_checks(next((sub / "raw").rglob(f"{stem}.h5")), sub / "calib", cfg)
                    failed = [k for k, v in checks.items() if not v.passed]
                    vals = {k: v.value for k, v in checks.items()}
                    kind = truth["faults"][0] if truth["faults"] else "clean"
                    flags[kind].append({k.split(".")[0] for k in failed})
                    for k, v in vals.items():
                        if v is not None:
                            values[kind][k.split(".")[0]].append(abs(float(v)))
                shutil.rmtree(sub)
    wall = time.perf_counter() - t0
    n_total = sum(len(v) for v in flags.values())
    checks = sorted({c for per in values.values() for c in per} | {c for per in flags.values() for s in per for c in s})
    print(
        f"{n_total} episodes ({args.seeds} seeds, {args.image_size} px) in {wall:.0f} s; shipped thresholds; "
        f"projection limit {cfg.consistency.projection_max_median_frac:.3f} of the diagonal"
    )
    print("\nshare of episodes each check flags (rows: injected fault; recall = any check flags it)")
    head = "".join(f"{c[:14]:>15s}" for c in checks)
    print(f"{'':18s}{'n':>4s}{head}{'any':>9s}{'named':>9s}")
    for kind in [*SOFT_FAULTS, "clean"]:
        per = flags.get(kind, [])
        if not per:
            continue
        cells = "".join(f"{sum(c in s for s in per) / len(per):15.1%}" for c in checks)
        anyf = sum(bool(s) for s in per) / len(per)
        named = SOFT_FAULTS.get(kind)
        by_named = f"{sum(named in s for s in per) / len(per):9.1%}" if named else f"{'':9s}"
        label = "  <- false-positive rate" if kind == "clean" else ""
        print(f"{kind:18s}{len(per):4d}{cells}{anyf:9.1%}{by_named}{label}")
    print("\n|value| per check on clean episodes, and on each fault it mostly flags: median [max] / median [min]")
    for check in checks:
        clean_v = values["clean"].get(check, [])
        caught = [k for k in SOFT_FAULTS if flags.get(k) and sum(check in s for s in flags[k]) > len(flags[k]) / 2]
        if not clean_v or not caught:
            continue
        parts = [f"{k} {np.median(values[k][check]):.4g} [{min(values[k][check]):.4g}]" for k in caught]
        print(f"{check:20s} clean {np.median(clean_v):.4g} [{max(clean_v):.4g}]   " + "   ".join(parts))


if __name__ == "__main__":
    main()
