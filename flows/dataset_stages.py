"""Dataset-level stages: splits, the HDF5 export, report and publishing, at the edge.

An export version is assembled in a staging directory beside its final place and renamed
into place at the end, so a reader sees the previous version or the new one, never half
(:mod:`flows.publish`); a build whose content equals the latest version's publishes nothing.
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from flows import episode_stages, export_stage, history, presentation
from flows import publish as publish_mod
from flows.cache import publish_link, run_cached, stage_key
from flows.context import BuildContext
from flows.episode_stages import metadata_with_template
from tasks import conventions as conventions_mod
from tasks import export_hdf5 as export_mod
from tasks import export_layouts as layouts_mod
from tasks import language as language_mod
from tasks import rlds as rlds_mod
from tasks import splits as splits_mod
from tasks import stats as stats_mod
from tasks.atomic import write_bytes_atomic, write_json_atomic
from tasks.conventions import conventions
from tasks.load_example import load_example_py
from tasks.report import build_report, modality_spec_markdown, review_queue_csv, stage_totals
from tasks.reviews import apply_reviews, exportable, parse_reviews
from tasks.task_catalogue import load_catalogue, modality_matrix_markdown
from tasks.vocab import CONSISTENCY_CHECKS, Check, Stage, Status

#: Metrics shipped beside each consistency check's value in the export's episode metadata.
EXPORTED_METRICS = {
    Check.CAMERA_ACTION_LAG.value: ("lag_s", "lag_steps", "robot_lag_s", "camera_delay_s"),
    Check.FORCE_CONTACT_LAG.value: ("lag_s", "correlation"),
    Check.JOINT_OFFSET.value: ("joint", "offset_rad", "explained_px", "camera_latency_s"),
    Check.JOINT_EE_VELOCITY.value: ("gain", "cosine"),
    Check.EE_PROJECTION.value: ("median_error_px", "fraction_within_tol"),
    Check.DEPTH_FK.value: ("median_m", "p90_m"),
}


#: Bump when what assembly writes changes for the same inputs (card, review page, report layout).
ASSEMBLY_VERSION = 1


class VerifyError(RuntimeError):
    """An export a configured target's dataloader cannot use; the version is not published."""


def previous_splits(root: Path) -> dict[str, Any] | None:
    """The ``splits.json`` of the latest published version under ``root`` (None on a first build).

    A placeholder-era file (hash splits, not stratified) is not adopted: the first stratified
    build rebalances once.
    """
    latest = root / "LATEST"
    if not latest.is_file():
        return None
    path = root / latest.read_text().strip() / "splits.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return None if doc.get("method") == "placeholder-hash" else doc


def assign_splits(
    records: list[dict[str, Any]], ctx: BuildContext, ledger: dict[str, str], groups: dict[str, str]
) -> splits_mod.SplitResult:
    """Stratified, growth-stable splits of every exportable episode (ok, or flagged and accepted).

    Strata: task variant (task id and instruction template) x the modalities the episode has.
    Episodes in the previous version's ledger keep their split.
    """
    episodes = []
    for r in records:
        if not exportable(r):
            continue
        meta = metadata_with_template(r)
        modalities = export_mod.present_modalities(Path(r["paths"]["processed"]))
        episodes.append(
            splits_mod.SplitEpisode(
                r["episode_id"],
                splits_mod.stratum_label(meta.get("task_id"), meta.get("template_id"), modalities),
                splits_mod.group_label(meta, ctx.cfg.export.grouping_keys),
            )
        )
    return splits_mod.assign_splits(
        episodes,
        ctx.cfg.export.split_fractions,
        previous=ledger,
        previous_groups=groups,
        grouping_keys=ctx.cfg.export.grouping_keys,
    )


def split_notes(result: splits_mod.SplitResult, shown: int = 3) -> list[str]:
    """The report's notes on strata too small to appear in every split: a count, then the first few."""
    small = result.small_strata
    notes = []
    if small:
        notes.append(
            f"splits: {len(small)} of {len(result.strata)} strata cannot reach every split "
            f"(fewer than {splits_mod.min_per_stratum(result.fractions)} episodes, or a split left empty); small "
            "strata are balanced together in one pool; all are listed in splits.json small_strata"
        )
        notes += [f"splits: stratum '{s.stratum}' ({s.total} episodes: {s.counts}) {s.reason}" for s in small[:shown]]
        if len(small) > shown:
            notes.append(f"splits: ... and {len(small) - shown} more strata in splits.json")
    return notes + [f"splits: {w}" for w in result.warnings]


def _export_layouts(staging: Path, ctx: BuildContext, dataset: str, hdf5_keys: list[str]) -> dict[str, Any]:
    """The extra HDF5 layouts of ``export.hdf5_layouts`` (robomimic, ACT), cached on the episodes' keys."""
    t0 = time.perf_counter()
    extra = [name for name in ctx.cfg.export.hdf5_layouts if name != "contract"]
    if not extra or not hdf5_keys:
        return {"computed": 0, "cached": 0, "seconds": 0.0, "files": {}}
    inputs = {"episodes": sorted(hdf5_keys), "dataset": dataset}
    config = ctx.cfg.slice("export.hdf5_layouts", "export.act_pad_to", "export.gzip_level")
    key = stage_key(Stage.EXPORT_LAYOUTS.value, layouts_mod.STAGE_VERSION, config, inputs)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        written = layouts_mod.write_layouts(
            staging,
            extra,
            dataset=dataset,
            pad_to=ctx.cfg.export.act_pad_to,
            gzip_level=ctx.cfg.export.gzip_level,
            out_dir=d,
        )
        files = [f for name in extra for f in written[name]]
        return {f"file:{i}": f for i, f in enumerate(files)}, {"files": written}

    record, cached = run_cached(ctx.cache, Stage.EXPORT_LAYOUTS.value, key, compute)
    src = ctx.cache.dir(Stage.EXPORT_LAYOUTS.value, key)
    for files in record["info"]["files"].values():
        for rel in files:
            publish_link(src / rel, staging / rel)
    return {
        "computed": 0 if cached else 1,
        "cached": 1 if cached else 0,
        "seconds": round(time.perf_counter() - t0, 4),
        "files": record["info"]["files"],
    }


def tasks_markdown(catalogue: Any, modalities: tuple[str, ...]) -> str:
    """``tasks.md`` of the export: the task catalogue's templates and its task-modality matrix."""
    lines = ["# Tasks", "", "Instruction templates per task (`conf/language/tasks.yaml`).", ""]
    for t in catalogue.tasks:
        lines.append(f"- `{t.id}` ({t.family}): " + "; ".join(f"`{k}` {v}" for k, v in t.templates.items()))
    lines += ["", "## Task-modality matrix", "", modality_matrix_markdown(catalogue, modalities), ""]
    return "\n".join(lines)


def consistency_metadata(rec: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per consistency check of an episode: verdict, value, threshold and its key metrics."""
    metrics = rec.get("consistency", {})
    out = {}
    for name, c in rec["checks"].items():
        check = name.split(".")[0]
        if check not in CONSISTENCY_CHECKS:
            continue
        extra = {k: metrics.get(name, {}).get(k) for k in EXPORTED_METRICS.get(check, ())}
        out[name] = {**{k: c[k] for k in ("passed", "value", "threshold")}, **extra}
    return out


def _copy_assets(records: list[dict[str, Any]], ctx: BuildContext, staging: Path) -> None:
    """Ship the calibrations and URDFs the export used, so it stands on its own."""
    for r in records:
        if "calibration_path" in r:
            src = Path(r["calibration_path"])
            dest = staging / "calibration" / src.parent.name / src.name
            if not dest.exists():
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dest)
        if "robot" in r:
            urdf = r["robot"]["urdf"]
            for base in (ctx.calib_root, ctx.conf_root):
                if (base / urdf).is_file():
                    dest = staging / "robots" / Path(urdf).name
                    if not dest.exists():
                        dest.parent.mkdir(parents=True, exist_ok=True)
                        shutil.copy2(base / urdf, dest)
                    break


def _copy_previews(records: list[dict[str, Any]], staging: Path) -> dict[str, dict[str, str]]:
    """Preview PNGs of flagged episodes into ``previews/<episode_id>/``; returns their export-relative paths."""
    out: dict[str, dict[str, str]] = {}
    for r in records:
        if r["status"] != Status.FLAGGED.value:
            continue
        for check, src in r.get("previews", {}).items():
            rel = Path("previews") / r["episode_id"] / f"{check}.png"
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, staging / rel)
            out.setdefault(r["episode_id"], {})[check] = rel.as_posix()
    return out


def flag_rate_warnings(records: list[dict[str, Any]], band: tuple[float, float]) -> list[str]:
    """A warning when the share of flagged episodes (of those not rejected) is outside the expected band."""
    checked = [r for r in records if r["status"] != Status.REJECTED.value]
    if not checked:
        return []
    rate = sum(r["status"] == Status.FLAGGED.value for r in checked) / len(checked)
    if band[0] <= rate <= band[1]:
        return []
    return [
        f"flag rate {rate:.1%} of {len(checked)} checked episodes is outside the expected "
        f"{band[0]:.0%}-{band[1]:.0%} (consistency.expected_flag_rate): look at the rig or the thresholds"
    ]


def prune_processed(records: list[dict[str, Any]], ctx: BuildContext) -> None:
    """processed/ mirrors this build: drop files of episodes that are now rejected or gone."""
    keep = {
        Path(r["paths"]["processed"]).name
        for r in records
        if r.get("paths", {}).get("processed") and r["status"] != Status.REJECTED.value
    }
    pdir = ctx.out_root / "processed"
    if pdir.is_dir():
        for p in pdir.glob("*.h5"):
            if p.name not in keep:
                p.unlink()


def content_key(records: list[dict[str, Any]], splits: dict[str, str], ctx: BuildContext) -> str:
    """What decides an export's content.

    Every episode's stage keys, status and split, the config (all but the runner's and the roots'),
    the modality spec and the dataset stages' versions.
    """
    episodes = sorted(
        (r["file"], r.get("episode_id"), r["status"], splits.get(r.get("episode_id") or ""),
         {s: e["key"] for s, e in r.get("stages", {}).items() if "key" in e})
        for r in records
    )  # fmt: skip
    config = {k: v for k, v in ctx.cfg.model_dump(mode="json").items() if k not in ("runner", "paths")}
    versions = {
        "assembly": ASSEMBLY_VERSION,
        "export_hdf5": export_mod.STAGE_VERSION,
        "export_layouts": layouts_mod.STAGE_VERSION,
        "export_rlds": rlds_mod.STAGE_VERSION,
        "splits": splits_mod.STAGE_VERSION,
        "stats": stats_mod.STAGE_VERSION,
        "verify": export_stage.VERIFY_VERSION,
        "preview": presentation.PREVIEW_VERSION,
        "conventions": conventions_mod.VERSION,
    }
    return stage_key("export", ASSEMBLY_VERSION, config, {"episodes": episodes, "spec": ctx.spec_sha256, **versions})


def _unchanged_report(
    records: list[dict[str, Any]], splits: dict[str, str], published: Path, started: float, dataset: str
) -> dict[str, Any]:
    """This build's report when its content is already published.

    The episodes as this build saw them, the dataset stages as cached from the published version
    (whose report.json stays as it is).
    """
    before = json.loads((published / "report.json").read_text())
    per_episode = set(episode_stages.STAGES)
    dataset_stages = {
        name: {"computed": 0, "cached": s["computed"] + s["cached"], "seconds": 0.0}
        for name, s in before["stages"].items()
        if name not in per_episode
    }
    report = build_report(
        dataset,
        published.name,
        records,
        splits,
        stage_totals(records, dataset_stages),
        [f"export unchanged: {dataset} {published.name} (LATEST) already holds this content; nothing published"],
        wall_seconds=time.perf_counter() - started,
    )
    for key in ("language", "splits", "stats", "layouts", "verify", "card"):
        if key in before:
            report[key] = before[key]
    return report


def _finish(report: dict[str, Any], records: list[dict[str, Any]], ctx: BuildContext) -> dict[str, Any]:
    """What every finished build leaves besides the export: its stage keys, its report, processed/ pruned."""
    history.save_keys(ctx.out_root, records)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    write_json_atomic(ctx.out_root / "reports" / f"{stamp}-{report['version']}-{uuid.uuid4().hex[:6]}.json", report)
    prune_processed(records, ctx)
    return report


def assemble_dataset(
    records: list[dict[str, Any]],
    ctx: BuildContext,
    *,
    dataset: str,
    version: str,
    started: float,
    explicit_version: bool = False,
) -> dict[str, Any]:
    """Splits, both exports, statistics, report; publish a new version atomically. Returns the report.

    ``version`` is ``export.version`` (the first version; later content gets the next patch) or,
    with ``explicit_version``, exactly the version to publish (:func:`flows.publish.choose_version`).
    """
    t0 = time.perf_counter()
    reviews = parse_reviews(ctx.raw_root / "reviews.jsonl")
    records = apply_reviews(records, reviews)
    root = ctx.out_root / "export" / dataset
    ledger, groups = splits_mod.ledger_from_splits_json(previous_splits(root))
    result = assign_splits(records, ctx, ledger, groups)
    splits = result.assignments
    records, recomputed = history.explain_records(
        records, ctx.cache, history.previous_keys(ctx.out_root), episode_stages.STAGES
    )
    ckey = content_key(records, splits, ctx)
    version, unchanged = publish_mod.choose_version(root, version, ckey, explicit=explicit_version)
    if unchanged:
        report = _unchanged_report(records, splits, root / version, started, dataset)
        report.update(published=False, content_key=ckey, recomputed=recomputed)
        return _finish(report, records, ctx)
    t_splits = round(time.perf_counter() - t0, 4)
    root.mkdir(parents=True, exist_ok=True)
    staging = root / f".staging-{version}-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    early: publish_mod.EarlyDigests | None = None
    drawing: presentation.EarlyDrawing | None = None
    try:
        consistency = {r["episode_id"]: consistency_metadata(r) for r in records if r.get("episode_id") in splits}
        exp = export_stage.export_episodes(records, splits, consistency, ctx, staging, rlds=(dataset, version))
        keys, shapes, exported, made = exp.pop("keys"), exp.pop("shapes"), exp.pop("episodes"), exp.pop("rlds")
        stats = export_stage.write_stats(exported, staging, ctx.cfg.export.stats.model_dump())
        rlds_counts = export_stage.export_rlds(staging, ctx, dataset, version, keys, shapes, made)
        layouts = _export_layouts(staging, ctx, dataset, keys)
        rlds_key, rlds_episodes = rlds_counts.pop("key"), rlds_counts.pop("episode_keys")
        digest_memo = ctx.cache.root / "fingerprints"  # the linked cache entries' sha256, by inode
        early = publish_mod.EarlyDigests(staging, digest_memo)  # the exports' sha256 while the loaders run
        # what does not depend on the loaders' verdict is written before they run; the preview sheets
        # and the card's plots are drawn on a thread meanwhile, from a draft of the report
        write_json_atomic(staging / "splits.json", result.to_json(ledger))
        write_bytes_atomic(staging / "modality_spec.md", modality_spec_markdown(ctx.spec).encode())
        catalogue = load_catalogue(ctx.language_conf("tasks.yaml"), ctx.spec.names)
        write_bytes_atomic(staging / "tasks.md", tasks_markdown(catalogue, ctx.spec.names).encode())
        write_bytes_atomic(staging / "load_example.py", load_example_py(dataset, version).encode())
        language, language_notes = language_mod.dataset_summary(records, catalogue)
        write_json_atomic(staging / "conventions.json", conventions(ctx.cfg))
        _copy_assets(records, ctx, staging)
        draft = build_report(dataset, version, records, splits, {}, [], wall_seconds=0.0)
        draft.update(language=language, stats={k: v for k, v in stats.items() if k != "seconds"})
        drawing = presentation.EarlyDrawing(draft, records, ctx, staging)
        verified = export_stage.verify(staging, ctx, dataset, version, keys, rlds_key, rlds_episodes)
        drawn = drawing.result()
        sheets = dict(drawn.sheets)
        previews = _copy_previews(records, staging)
        for eid, rel in sheets.pop("paths").items():
            previews.setdefault(eid, {})["contact_sheet"] = rel
        write_bytes_atomic(staging / "review_queue.csv", review_queue_csv(records, previews).encode())
        stages = stage_totals(
            records,
            {
                Stage.SPLITS.value: {"computed": 1, "cached": 0, "seconds": t_splits},
                Stage.EXPORT_HDF5.value: exp,
                Stage.STATS.value: {"computed": 1 if stats["files"] else 0, "cached": 0, "seconds": stats["seconds"]},
                Stage.EXPORT_RLDS.value: rlds_counts,
                Stage.EXPORT_LAYOUTS.value: {k: v for k, v in layouts.items() if k != "files"},
                Stage.VERIFY.value: {
                    k: verified.pop(k) for k in ("computed", "cached", "seconds", "episodes_read") if k in verified
                },
                Stage.PREVIEW.value: sheets,
            },
        )
        t_rep = time.perf_counter()
        notes = [
            *(f"calibration: {path}: {why}" for path, why in sorted(ctx.calibs.errors.items())),
            *split_notes(result),
            *reviews.problems,
            *flag_rate_warnings(records, ctx.cfg.consistency.expected_flag_rate),
            *language_notes,
            *(f"verify: does not apply: {n}" for r in verified.get("targets", []) for n in r.get("not_applicable", [])),
        ]
        report = build_report(
            dataset, version, records, splits, stages, notes, wall_seconds=time.perf_counter() - started
        )
        report["language"] = language
        report["splits"] = {"method": splits_mod.METHOD, "counts": result.counts(), "newcomers": len(result.newcomers)}
        report["stats"] = {k: v for k, v in stats.items() if k != "seconds"}
        report["layouts"] = layouts["files"]
        report["verify"] = verified
        report.update(published=True, content_key=ckey, recomputed=recomputed)
        shown = presentation.card_and_review_page(report, records, staging, previews, drawn)
        report["card"] = {"files": shown["files"]}
        report["stages"][Stage.REPORT.value] = {
            "computed": 1,
            "cached": 0,
            "seconds": round(time.perf_counter() - t_rep, 4),
        }
        write_json_atomic(staging / "report.json", report)
        failures = export_stage.verify_failures(verified)
        if failures:
            failed_report = root / f"{version}.failed-report.json"
            write_json_atomic(failed_report, report)
            raise VerifyError(
                f"export {dataset} {version} failed verification through the dataloaders; nothing was published "
                f"(the previous version is intact), report in {failed_report}: " + " | ".join(failures)
            )
        publish_mod.write_manifest(
            staging,
            ckey,
            {"dataset": dataset, "version": version},
            workers=ctx.cfg.runner.max_workers,
            early=early,
            memo_dir=digest_memo,
        )
        publish_mod.publish(staging, root / version)
    finally:
        if drawing is not None:
            drawing.cancel()
        if early is not None:
            early.cancel()
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return _finish(report, records, ctx)
