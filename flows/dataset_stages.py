"""Dataset-level stages: splits, the HDF5 export, report and publishing, at the edge.

An export version is assembled in a staging directory beside its final place and renamed
into place at the end, so a reader sees the previous version or the new one, never half.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from flows.cache import publish_link, run_cached, stage_key
from flows.context import BuildContext
from tasks import export_hdf5 as export_mod
from tasks import language as language_mod
from tasks import splits as splits_mod
from tasks.atomic import write_bytes_atomic, write_json_atomic
from tasks.conventions import conventions
from tasks.report import build_report, modality_spec_markdown, review_queue_csv, stage_totals
from tasks.reviews import apply_reviews, exportable, parse_reviews
from tasks.rlds import STAGE_VERSION as RLDS_STAGE_VERSION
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
PLACEHOLDER_NOTE = (
    "splits are a PLACEHOLDER (stable hash of the episode id, not stratified); "
    "stratified splits come with the splits issue"
)


def assign_splits(records: list[dict[str, Any]], ctx: BuildContext) -> dict[str, str]:
    """episode_id -> split for every exportable episode (ok, or flagged and accepted by a reviewer)."""
    frac = ctx.cfg.export.split_fractions
    return {r["episode_id"]: splits_mod.hash_split(r["episode_id"], frac).value for r in records if exportable(r)}


def _export_episodes(
    records: list[dict[str, Any]], splits: dict[str, str], ctx: BuildContext, staging: Path
) -> dict[str, Any]:
    t0 = time.perf_counter()
    ok = [r for r in records if r["episode_id"] in splits]
    shapes = export_mod.dataset_shapes([Path(r["paths"]["processed"]) for r in ok], ctx.spec)
    counts: dict[str, Any] = {"computed": 0, "cached": 0, "keys": []}
    for r in ok:
        eid, split = r["episode_id"], splits[r["episode_id"]]
        extra = {
            "split": split,
            "calibration_id": r["calibration"]["calibration_id"],
            "calibration_revision": r["calibration"]["revision"],
            "urdf_sha256": r["robot"]["urdf_sha256"],
            "ee_frame": r["robot"]["ee_frame"],
            "action_sources": r["derived"]["sources"],
            "quality": r["derived"]["quality"],
            "consistency": consistency_metadata(r),
            "review": r.get("review"),
        }
        key = stage_key(
            Stage.EXPORT_HDF5.value,
            export_mod.STAGE_VERSION,
            ctx.cfg.slice("export.gzip_level"),
            {
                "process": r["stages"]["process"]["key"],
                "spec": ctx.spec_sha256,
                "shapes": {k: list(v) for k, v in shapes.items()},
                "extra": extra,
            },
        )

        def compute(d: Path, r: dict[str, Any] = r, eid: str = eid, extra: dict[str, Any] = extra):
            export_mod.write_export_episode(
                d / f"{eid}.h5",
                Path(r["paths"]["processed"]),
                ctx.spec,
                shapes,
                extra_metadata=extra,
                gzip_level=ctx.cfg.export.gzip_level,
            )
            return {"episode": f"{eid}.h5"}, {}

        _, cached = run_cached(ctx.cache, Stage.EXPORT_HDF5.value, key, compute)
        counts["cached" if cached else "computed"] += 1
        counts["keys"].append(f"{split}/{eid}/{key}")
        publish_link(ctx.cache.dir(Stage.EXPORT_HDF5.value, key) / f"{eid}.h5", staging / "hdf5" / split / f"{eid}.h5")
    return {**counts, "seconds": round(time.perf_counter() - t0, 4)}


def _export_rlds(staging: Path, ctx: BuildContext, dataset: str, version: str, hdf5_keys: list[str]) -> dict[str, Any]:
    """RLDS (TFDS) from the staged HDF5 export, cached on the exported episodes' keys.

    Lands at ``rlds/<dataset>/<version>/`` in the export (the ``data_dir/<name>/<version>`` shape
    ``tfds.builder(name, data_dir=...)`` and Octo's loaders expect). With no exported episode there
    is nothing to write.
    """
    t0 = time.perf_counter()
    if not hdf5_keys:
        return {"computed": 0, "cached": 0, "seconds": 0.0}

    inputs = {"episodes": sorted(hdf5_keys), "dataset": dataset, "version": version}
    key = stage_key(Stage.EXPORT_RLDS.value, RLDS_STAGE_VERSION, {}, inputs)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        from tasks.rlds import builder  # tensorflow loads only when there is something to write

        spec = builder.spec_from_export(staging, name=dataset, version=version)
        out = builder.write_rlds(staging, d, spec)
        files = sorted(p.relative_to(d).as_posix() for p in out.rglob("*") if p.is_file())
        return {f"file:{i}": f for i, f in enumerate(files)}, {"files": files}

    record, cached = run_cached(ctx.cache, Stage.EXPORT_RLDS.value, key, compute)
    src = ctx.cache.dir(Stage.EXPORT_RLDS.value, key)
    for rel in record["info"]["files"]:
        publish_link(src / rel, staging / "rlds" / rel)
    return {"computed": 0 if cached else 1, "cached": 1 if cached else 0, "seconds": round(time.perf_counter() - t0, 4)}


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


def publish(staging: Path, final: Path) -> None:
    """Swap the staged version into place and point ``LATEST`` at it."""
    trash = None
    if final.exists():
        trash = final.with_name(f".trash-{final.name}-{uuid.uuid4().hex[:8]}")
        os.replace(final, trash)
    os.replace(staging, final)
    write_bytes_atomic(final.parent / "LATEST", (final.name + "\n").encode())
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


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


def assemble_dataset(
    records: list[dict[str, Any]], ctx: BuildContext, *, dataset: str, version: str, started: float
) -> dict[str, Any]:
    """Splits, export, report; publish the version atomically. Returns the report."""
    t0 = time.perf_counter()
    reviews = parse_reviews(ctx.raw_root / "reviews.jsonl")
    records = apply_reviews(records, reviews)
    splits = assign_splits(records, ctx)
    t_splits = round(time.perf_counter() - t0, 4)
    root = ctx.out_root / "export" / dataset
    root.mkdir(parents=True, exist_ok=True)
    staging = root / f".staging-{version}-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    try:
        exp = _export_episodes(records, splits, ctx, staging)
        rlds_counts = _export_rlds(staging, ctx, dataset, version, exp.pop("keys"))
        counts: dict[str, int] = {}
        for s in splits.values():
            counts[s] = counts.get(s, 0) + 1
        write_json_atomic(
            staging / "splits.json",
            {"method": splits_mod.METHOD, "note": PLACEHOLDER_NOTE, "episodes": splits, "counts": counts},
        )
        previews = _copy_previews(records, staging)
        write_bytes_atomic(staging / "review_queue.csv", review_queue_csv(records, previews).encode())
        write_bytes_atomic(staging / "modality_spec.md", modality_spec_markdown(ctx.spec).encode())
        catalogue = load_catalogue(ctx.language_conf("tasks.yaml"), ctx.spec.names)
        write_bytes_atomic(staging / "tasks.md", tasks_markdown(catalogue, ctx.spec.names).encode())
        language, language_notes = language_mod.dataset_summary(records, catalogue)
        write_json_atomic(staging / "conventions.json", conventions(ctx.cfg))
        _copy_assets(records, ctx, staging)
        stages = stage_totals(
            records,
            {
                Stage.SPLITS.value: {"computed": 1, "cached": 0, "seconds": t_splits},
                Stage.EXPORT_HDF5.value: exp,
                Stage.EXPORT_RLDS.value: rlds_counts,
            },
        )
        t_rep = time.perf_counter()
        notes = [
            PLACEHOLDER_NOTE,
            *reviews.problems,
            *flag_rate_warnings(records, ctx.cfg.consistency.expected_flag_rate),
            *language_notes,
        ]
        report = build_report(
            dataset, version, records, splits, stages, notes, wall_seconds=time.perf_counter() - started
        )
        report["language"] = language
        report["stages"][Stage.REPORT.value] = {
            "computed": 1,
            "cached": 0,
            "seconds": round(time.perf_counter() - t_rep, 4),
        }
        write_json_atomic(staging / "report.json", report)
        publish(staging, root / version)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    prune_processed(records, ctx)
    return report
