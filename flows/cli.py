"""The ``databuild`` command: ``simulate`` and ``build``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from tasks.paths import DEFAULT_PIPELINE


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="databuild", description="Build VLA training datasets from raw robot episodes.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="write a simulated raw dataset (DIR/raw, DIR/calib, DIR/labels.json)")
    s.add_argument("--out", required=True, type=Path)
    s.add_argument("--episodes", type=int, default=16)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--faults", default="none", help="none | all | comma-separated fault names")
    s.add_argument("--image-size", type=int, default=96)
    b = sub.add_parser("build", help="build the dataset from raw (incremental: unchanged work comes from cache)")
    b.add_argument("--raw", required=True, type=Path)
    b.add_argument("--calib", required=True, type=Path)
    b.add_argument("--out", required=True, type=Path)
    b.add_argument("--config", type=Path, default=DEFAULT_PIPELINE)
    b.add_argument("--dataset")
    b.add_argument("--version")
    return p


def _fail(msg: str) -> int:
    print(f"databuild: error: {msg}", file=sys.stderr)
    return 2


def _simulate(args: argparse.Namespace) -> int:
    from tasks.simulate import simulate

    try:
        labels = simulate(
            args.out, episodes=args.episodes, seed=args.seed, faults=args.faults, image_size=args.image_size
        )
    except ValueError as exc:
        return _fail(str(exc))
    faulty = sum(1 for e in labels["episodes"].values() if e["faults"])
    print(
        f"simulated {len(labels['episodes'])} episodes ({faulty} with faults) into {args.out}/raw, "
        f"calibration in {args.out}/calib, truth in {args.out}/labels.json"
    )
    return 0


def print_summary(report: dict[str, Any], out_root: Path, total_seconds: float | None = None) -> None:
    """The end-of-build table: outcomes with reasons, per-stage computed vs cached, wall time."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    con = Console(width=140)
    ep = Table(title=f"{report['dataset']} {report['version']}: episodes")
    for col in ("episode", "status", "split", "reason"):
        ep.add_column(col, overflow="fold")
    for e in sorted(report["episodes"], key=lambda e: e["episode_id"]):
        failed = [n for n, c in e["checks"].items() if not c["passed"] and c.get("severity") != "warn"]
        why = e["reasons"][0] if e["reasons"] else "; ".join(e.get("warnings", []))
        head = f"[{', '.join(failed)}] " if len(failed) > 1 else ""
        ep.add_row(e["episode_id"], e["status"], e["split"] or "-", escape((head + why)[:200]))
    con.print(ep)
    st = Table(title="stages")
    for col in ("stage", "computed", "cached", "seconds"):
        st.add_column(col, justify="right" if col != "stage" else "left")
    for name, s in report["stages"].items():
        st.add_row(name, str(s["computed"]), str(s["cached"]), f"{s['seconds']:.2f}")
    con.print(st)
    s = report["summary"]
    export = out_root / "export" / report["dataset"] / report["version"]
    con.print(
        f"ok {s['ok']}  flagged {s['flagged']}  rejected {s['rejected']}  of {s['episodes']}; "
        f"wall time {s['wall_seconds']:.1f} s"
    )
    for n in report.get("notes", []):
        con.print(f"note: {n}")
    con.print(f"processed episodes: {out_root / 'processed'}")
    con.print(f"export:             {export}  (hdf5/, report.json, splits.json, review_queue.csv)")


def _build(args: argparse.Namespace) -> int:
    from flows.context import BuildError, load_context
    from flows.prefect_env import configure
    from tasks.config import ConfigError

    try:
        ctx = load_context(args.raw, args.calib, args.out, args.config)  # fail before Prefect starts
    except (ConfigError, BuildError) as exc:
        return _fail(str(exc))
    configure(prefect_home=ctx.out_root / "cache" / "prefect")
    from flows.build import run_build

    t0 = time.perf_counter()
    report = run_build(args.raw, args.calib, args.out, args.config, args.dataset, args.version)
    print_summary(report, args.out, total_seconds=time.perf_counter() - t0)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    args = _parser().parse_args(argv)
    return {"simulate": _simulate, "build": _build}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
