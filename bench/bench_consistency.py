"""Benchmark: detection recall per soft fault and false-positive rate on clean episodes.

Simulates episodes with mixed soft faults at several seeds, runs the consistency checks that
exist so far on each, and prints, per fault type, the share of its episodes that some check
flags, plus the share of clean episodes flagged. Never asserts. The targets (issue 4):
recall >= 95% for every fault type, false positives <= 2% on clean episodes.
Run: .venv/bin/python bench/bench_consistency.py [--seeds 4] [--episodes 30] [--image-size 64]
"""

from __future__ import annotations

import argparse
import tempfile
from collections import defaultdict
from pathlib import Path

from tasks.config import PipelineConfig
from tasks.consistency import consistency_checks
from tasks.consistency import params as consistency_params
from tasks.modality_spec import load_modality_spec
from tasks.offline import prepare
from tasks.paths import CONF_ROOT
from tasks.simulate import SOFT_FAULTS, simulate
from tasks.validate import validate
from tasks.vocab import Check


def flagged_checks(path: Path, calib_root: Path, cfg: PipelineConfig) -> tuple[list[str], dict[str, float | None]]:
    p = prepare(path, calib_root, cfg)
    raw, c, aligned, robot = p.raw, p.calib, p.aligned, p.robot
    projection, geometry = consistency_params(cfg.consistency)
    res = consistency_checks(aligned, robot, c, projection=projection, geometry=geometry)
    checks = dict(res.checks)
    val = validate(
        raw,
        load_modality_spec(CONF_ROOT / "modalities.yaml"),
        cfg.validation,
        c.clock_offsets(),
        ft_range=c.force_torque.range,
    )
    checks["causality"] = val.get(Check.CAUSALITY)
    return [k for k, v in checks.items() if not v.passed], {k: v.value for k, v in checks.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--projection-frac", type=float, help="override consistency.projection_max_median_frac")
    args = ap.parse_args()
    cfg = PipelineConfig()
    if args.projection_frac is not None:
        over = {**cfg.consistency.model_dump(), "projection_max_median_frac": args.projection_frac}
        cfg = cfg.model_copy(update={"consistency": type(cfg.consistency)(**over)})
    faults = ",".join(SOFT_FAULTS)
    hits: dict[str, list[bool]] = defaultdict(list)
    values: dict[str, list[dict]] = defaultdict(list)
    for seed in range(args.seeds):
        root = Path(tempfile.mkdtemp(prefix=f"bench-consistency-{seed}-"))
        # several rounds of every soft fault per seed, the rest clean
        labels = {"episodes": {}}
        per_round = len(SOFT_FAULTS) + 2
        for r in range(max(1, args.episodes // per_round)):
            sub = root / f"round{r}"
            lab = simulate(sub, episodes=per_round, seed=1000 * seed + r, faults=faults, image_size=args.image_size)
            labels["episodes"].update({(sub, k): v for k, v in lab["episodes"].items()})
        for (sub, stem), truth in labels["episodes"].items():
            flags, vals = flagged_checks(next((sub / "raw").rglob(f"{stem}.h5")), sub / "calib", cfg)
            kind = truth["faults"][0] if truth["faults"] else "clean"
            hits[kind].append(bool(flags))
            values[kind].append(vals)
    frac = cfg.consistency.projection_max_median_frac
    print(
        f"seeds {args.seeds}, image size {args.image_size}, projection limit {frac:.3f} of the diagonal; "
        "checks: ee_projection.<camera>, depth_fk.<depth>, causality"
    )
    for kind in [*SOFT_FAULTS, "clean"]:
        h = hits.get(kind, [])
        rate = sum(h) / len(h) if h else float("nan")
        label = "false-positive rate" if kind == "clean" else "recall"
        print(f"{kind:18s} n={len(h):4d}  {label} {rate:6.1%}")


if __name__ == "__main__":
    main()
