"""The ``databuild`` command: ``simulate``, ``build``, ``verify``, ``render``, ``calib diff`` and ``templates``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from tasks.paths import CONF_ROOT, DEFAULT_PIPELINE, PROJECT_ROOT

DEMO_OUT = PROJECT_ROOT / "demo" / "out"  # what `make demo` builds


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
    b.add_argument("--version", help="publish exactly this x.y.z (default: export.version, then the next patch)")
    b.add_argument(
        "--wait",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="wait this long for another build on the same --out to finish (default: refuse at once)",
    )
    t = sub.add_parser("templates", help="Tier 1 instruction templates: draw one for an episode, or their shares")
    tsub = t.add_subparsers(dest="action", required=True)
    d = tsub.add_parser("draw", help="the template a collection station should show for an episode (seeded)")
    d.add_argument("--task", required=True)
    d.add_argument("--episode", required=True)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--slot", action="append", default=[], metavar="NAME=VALUE", help="fill a slot, e.g. object=red cup")
    sh = tsub.add_parser("shares", help="each template's share across a raw dataset, skews marked")
    sh.add_argument("--raw", required=True, type=Path)
    for q in (d, sh):
        q.add_argument("--catalogue", type=Path, default=CONF_ROOT / "language" / "tasks.yaml")
    v = sub.add_parser("verify", help="load an export through tf.data and a PyTorch DataLoader for each target")
    v.add_argument("export", type=Path, help="export version folder (export/<dataset>/<version>)")
    v.add_argument(
        "--config",
        type=Path,
        help="check as the build with this pipeline.yaml does: its export.targets (targets/ beside it first), "
        "verify_max_episodes, verify_frame_stride and verify_side_by_side; the flags below override them",
    )
    v.add_argument("--targets", nargs="*", default=None, help="target names (default: every conf/targets/*.yaml)")
    v.add_argument("--max-episodes", type=int, help="episodes each loader reads per target (default: 100)")
    v.add_argument("--frame-stride", type=int, help="decode the frames of every k-th step (default: 1, all)")
    c = sub.add_parser("calib", help="calibration revisions: what a fix changes before it is built")
    csub = c.add_subparsers(dest="action", required=True)
    cd = csub.add_parser("diff", help="episodes of the last build a new calibration changes; stages that re-run")
    cd.add_argument("--raw", required=True, type=Path)
    cd.add_argument("--calib", required=True, type=Path, help="the calibration root with the new revision")
    cd.add_argument("--out", required=True, type=Path, help="the output root of the last build")
    cd.add_argument("--config", type=Path, default=DEFAULT_PIPELINE)
    cd.add_argument("--json", action="store_true", help="print the result as JSON")
    r = sub.add_parser("render", help="an episode as a synchronized multi-panel MP4 (and a contact sheet PNG)")
    r.add_argument("episode", help="episode id (OUT_ROOT/processed/<id>.h5) or a path to a processed or export .h5")
    r.add_argument("--out", required=True, type=Path, help="the MP4 to write")
    r.add_argument("--root", type=Path, default=DEMO_OUT, help="output root of a build (default: demo/out)")
    r.add_argument("--sheet", type=Path, help="also write a contact sheet PNG here")
    r.add_argument("--calib", type=Path, help="calibration root, for the EE marker (default: found beside the build)")
    r.add_argument("--fps", type=float, help="frames per second (default: the control rate)")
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
    for stage, causes in report.get("recomputed", {}).items():
        con.print(f"recomputed {stage}: " + ", ".join(f"{n} ({why})" for why, n in causes.items()))
    con.print(f"processed episodes: {out_root / 'processed'}")
    con.print(f"export:             {export}")
    con.print(" " * 20 + "(hdf5/, rlds/, stats.json, splits.json, report.json, load_example.py)")
    con.print(" " * 20 + "read first: dataset_card.md; flagged episodes: review.html (open it in a browser)")


def _build(args: argparse.Namespace) -> int:
    from flows.context import BuildError, load_context
    from flows.prefect_env import configure, start_server
    from tasks.build_lock import BuildLock, BuildLockedError
    from tasks.config import ConfigError

    try:
        ctx = load_context(args.raw, args.calib, args.out, args.config)  # fail before Prefect starts
    except (ConfigError, BuildError) as exc:
        return _fail(str(exc))
    try:
        lock = BuildLock(ctx.out_root, wait_s=args.wait).__enter__()  # before Prefect, whose home is in the root
    except BuildLockedError as exc:
        return _fail(str(exc))
    configure(prefect_home=ctx.out_root / "cache" / "prefect")
    start_server()  # the server starts on the other core while the build's modules import (run_build waits for it)
    from flows import worker_preload
    from flows.build import run_build
    from flows.dataset_stages import VerifyError
    from flows.publish import VersionError
    from tasks.disk_space import DiskFullError

    if ctx.cfg.runner.kind == "processes":  # after the imports: beside the server's start and the cache lookups
        worker_preload.preload()

    t0 = time.perf_counter()
    try:
        report = run_build(
            args.raw, args.calib, args.out, args.config, args.dataset, args.version, progress_bars=sys.stderr.isatty()
        )
    except (VerifyError, VersionError, BuildError, DiskFullError) as exc:
        return _fail(str(exc))
    finally:
        lock.__exit__(None, None, None)
    print_summary(report, args.out, total_seconds=time.perf_counter() - t0)
    return 0


def _calib(args: argparse.Namespace) -> int:
    import json

    from rich.console import Console
    from rich.table import Table

    from flows.calib_diff import calib_diff
    from flows.context import BuildError, load_context
    from tasks.calibration import CalibrationError
    from tasks.config import ConfigError

    try:
        result = calib_diff(load_context(args.raw, args.calib, args.out, args.config))
    except (ConfigError, BuildError, CalibrationError) as exc:
        return _fail(str(exc))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    con = Console(width=160)
    t = Table(title=f"calibration changes against the last build ({result['compared_with']})")
    for col in ("episode", "rig", "from", "to", "stages that re-run", "changed"):
        t.add_column(col, overflow="fold")
    for e in result["episodes"]:
        fields = "; ".join(f"{s}: {', '.join(f)}" for s, f in e["changed"].items()) or e.get("error", "")
        t.add_row(e["episode_id"], e["rig_id"], e["from"], e["to"] or "-", " ".join(e["stages"]), fields)
    con.print(t)
    per_stage = ", ".join(f"{s} {n}" for s, n in result["stages"].items()) or "none"
    n, kept = len(result["episodes"]), result["unchanged"]
    con.print(f"{n} episodes change, {kept} keep their calibration; re-runs: {per_stage}")
    return 0


def _verify(args: argparse.Namespace) -> int:
    import json

    from flows.context import conf_dirs_of, target_conf
    from tasks.config import ConfigError, load_pipeline_config
    from tasks.paths import CONF_ROOT
    from tasks.targets import load_target, load_targets
    from tasks.verify import verify_export

    export = args.export
    if not (export / "hdf5").is_dir():
        return _fail(f"{export} has no hdf5/: pass an export version folder (export/<dataset>/<version>)")
    settings = {"max_episodes": 100, "frame_stride": 1, "workers": 2}  # a thorough check
    try:
        if args.config is None:
            targets = load_targets(CONF_ROOT / "targets", args.targets)
        else:  # the build's verify stage
            cfg = load_pipeline_config(args.config)
            dirs = conf_dirs_of(args.config)
            names = cfg.export.targets if args.targets is None else args.targets
            named_by = "export.targets" if args.targets is None else "--targets"
            targets = [load_target(target_conf(dirs, name, named_by)) for name in names]
            settings = {
                "max_episodes": cfg.export.verify_max_episodes,
                "frame_stride": cfg.export.verify_frame_stride,
                "workers": cfg.verify_workers(),
            }
    except ConfigError as exc:
        return _fail(str(exc))
    given = {"max_episodes": args.max_episodes, "frame_stride": args.frame_stride}
    settings |= {k: v for k, v in given.items() if v is not None}
    rlds = [p.parent for p in sorted((export / "rlds").glob("*/*/dataset_info.json"))]
    result = verify_export(export, targets, rlds_dir=rlds[0] if rlds else None, **settings)
    for r in result["targets"]:
        status = "ok  " if r["passed"] else "FAIL"
        print(f"{status} {r['target']:18s} {r['loader']:5s} {r['episodes']:4d} episodes {r['steps']:6d} steps")
        for problem in r["problems"]:
            print(f"       {problem}")
    for n in result["not_verified"]:
        print(f"not verified: {n}")
    print(json.dumps({"passed": result["passed"]}))
    return 0 if result["passed"] else 1


def _templates(args: argparse.Namespace) -> int:
    from tasks.config import ConfigError
    from tasks.instructions import draw_template
    from tasks.task_catalogue import load_catalogue

    try:
        catalogue = load_catalogue(args.catalogue)
    except ConfigError as exc:
        return _fail(str(exc))
    if args.action == "draw":
        if args.task not in catalogue.ids:
            return _fail(f"task '{args.task}' is not in {args.catalogue}; known: {', '.join(catalogue.ids)}")
        task = catalogue.task(args.task)
        tid = draw_template(task, args.episode, args.seed)
        slots = dict(s.split("=", 1) for s in args.slot if "=" in s)
        text = task.templates[tid]
        missing = [n for n in task.slots if n not in slots and f"{{{n}}}" in text]
        print(f"{tid}\t{text.format(**{n: slots.get(n, '{' + n + '}') for n in task.slots})}")
        if missing:
            print(f"(fill {', '.join(missing)} with --slot NAME=VALUE)", file=sys.stderr)
        return 0
    return _template_shares(args.raw, catalogue)


def _template_shares(raw: Path, catalogue: Any) -> int:
    from flows.fanout import discover
    from tasks.instructions import match_template, template_shares
    from tasks.raw_format import RawEpisodeError, read_episode_header

    if not raw.is_dir():
        return _fail(f"raw root {raw} is not a directory")
    pairs, skipped = [], []
    for path in discover(raw):
        try:
            meta, text = read_episode_header(path)
        except RawEpisodeError as exc:
            skipped.append(f"{path.name}: {exc}")
            continue
        task_id, tid = meta.get("task_id"), meta.get("template_id")
        if task_id not in catalogue.ids:
            skipped.append(f"{path.name}: task '{task_id}' is not in the catalogue")
            continue
        task = catalogue.task(task_id)
        if tid not in task.templates:
            found = match_template(task, text)
            tid = found.template_id if found else None
        if tid is None:
            skipped.append(f"{path.name}: instruction matches no template of '{task_id}'")
            continue
        pairs.append((task_id, tid))
    for task_id, per in template_shares(pairs, catalogue).items():
        n = sum(v["count"] for v in per.values())
        print(f"{task_id} ({n} episodes)")
        for tid, v in per.items():
            mark = "  <- skewed" if v["skewed"] else ""
            print(f"  {tid:24s} {v['count']:5d}  {v['share']:6.1%}  (expected {v['expected']:.1%}){mark}")
    for s in skipped:
        print(f"skipped {s}", file=sys.stderr)
    return 0


def _render_path(episode: str, root: Path) -> Path | str:
    """The .h5 file to render, or the reason (for ``_fail``) there is none."""
    if episode.endswith(".h5") or "/" in episode or Path(episode).is_file():
        path = Path(episode)
        if not path.is_file():
            return f"{path} does not exist; pass a processed or export episode .h5, or an episode id"
        return path
    from tasks.vocab import ID_PATTERN

    if not ID_PATTERN.match(episode):
        return f"'{episode}' is not an episode id ({ID_PATTERN.pattern}) nor a path to an .h5 file"
    path = root / "processed" / f"{episode}.h5"
    if not path.is_file():
        known = sorted(p.stem for p in (root / "processed").glob("*.h5"))
        hint = f" (it has {', '.join(known[:5])}{', ...' if len(known) > 5 else ''})" if known else ""
        return (
            f"episode '{episode}' not found: {path} does not exist; pass an id from {root / 'processed'}{hint}, "
            "--root OUT_ROOT for another build, or a path to a processed or export .h5"
        )
    return path


def _render(args: argparse.Namespace) -> int:
    from tasks.episode_view import RenderError, read_episode
    from tasks.render import contact_sheet, render_video

    path = _render_path(args.episode, args.root)
    if isinstance(path, str):
        return _fail(path)
    try:
        view = read_episode(path, calib_root=args.calib)
        video = render_video(view, args.out, fps=args.fps)
        sheet = contact_sheet(view, args.sheet) if args.sheet is not None else None
    except RenderError as exc:
        return _fail(str(exc))
    except OSError as exc:  # an unwritable --out / --sheet
        return _fail(f"cannot write {exc.filename or args.out}: {exc.strerror or exc}; pass a writable --out/--sheet")
    for note in view.notes:
        print(f"note: {note}", file=sys.stderr)
    print(
        f"rendered {view.episode_id}: {video['frames']} frames at {video['fps']:g} fps "
        f"({video['duration_s']:.2f} s, {video['width']}x{video['height']}) to {args.out}"
    )
    if sheet is not None:
        print(f"contact sheet ({sheet['width']}x{sheet['height']}, steps {sheet['steps']}) to {args.sheet}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    args = _parser().parse_args(argv)
    commands = {
        "simulate": _simulate,
        "build": _build,
        "templates": _templates,
        "verify": _verify,
        "render": _render,
        "calib": _calib,
    }
    return commands[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
