"""Per-episode stages at the edge: fingerprint inputs, hit or fill the cache, call ``tasks/``.

Each function takes the episode's record (a small JSON-able dict) and returns a new one with
its stage's outcome added; a rejected record passes through untouched. What each stage
reads (and so what re-runs it) is written down once, in its ``stage_key`` call:

| stage      | key inputs                                                                             |
|------------|----------------------------------------------------------------------------------------|
| ingest     | raw file sha256                                                                        |
| validate   | ingest key, ``validation`` config, modality spec, calibration clock offsets + FT range |
| align      | ingest key, ``alignment`` config, required streams, clock offsets, depth scales,       |
|            | FT zero offset                                                                         |
| kinematics | align key, URDF sha256, ee frame, robot.yaml sha256, ``kinematics`` + ``features`` config |
| consistency| align, kinematics keys, calibration cameras + gripper marker + force-torque,           |
|            | ``consistency`` config                                                                 |
| language   | align, kinematics keys, narration + caption file sha256 (or none), the language conf   |
|            | file sha256, ``recorded_at``                                                           |
| process    | all the keys above, modality spec, calibration sha256 (provenance)                     |
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

import h5py
import imageio.v3 as iio
import numpy as np

from flows.cache import file_sha256, publish_link, run_cached, stage_key
from flows.context import BuildContext
from tasks import align as align_mod
from tasks import consistency as consistency_mod
from tasks import derive as derive_mod
from tasks import instructions as instructions_mod
from tasks import kinematics as kin_mod
from tasks import language as language_mod
from tasks import validate as validate_mod
from tasks.annotations import captions_path, narrations_path, read_captions, read_narrations
from tasks.calibration import CalibrationError, CalibrationFile, resolve_urdf
from tasks.config import ConfigError
from tasks.episode import RawEpisode
from tasks.processed_io import (
    aligned_as_read,
    depth_completion,
    read_aligned,
    read_groups,
    write_aligned,
    write_groups,
    write_processed,
)
from tasks.raw_format import KeepFrames, RawEpisodeError, read_raw_episode
from tasks.task_catalogue import load_catalogue, task_modalities_check
from tasks.vocab import ID_PATTERN, Check, ColorOrder, Encoding, ModalityKind, Severity, Stage, Status

Record = dict[str, Any]
#: What one chain of stages shares in memory (the decoded raw episode until align has run, then the
#: aligned arrays): never cached.
Memo = dict[str, Any]
#: The per-episode stages in order (by name: looked up on this module when run).
STAGES = ("ingest", "validate", "align", "kinematics", "consistency", "language", "process")
INGEST_VERSION = 2
PROCESS_VERSION = 4


def new_record(raw_root: Path, path: Path) -> Record:
    """The record an episode starts with; a file whose name breaks the id pattern is rejected here."""
    rel = path.relative_to(raw_root).as_posix()
    rec: Record = {"file": rel, "episode_id": None, "status": None, "checks": {}, "reasons": [], "stages": {}}
    if not ID_PATTERN.match(path.stem) or not ID_PATTERN.match(path.parent.name):
        return reject(rec, Check.EPISODE_ID, f"file name '{rel}' breaks {ID_PATTERN.pattern}; rename it")
    return rec


def reject(rec: Record, check: Check, detail: str, value: float | None = None) -> Record:
    """A record rejected by ``check`` (the reason names the check)."""
    entry = {"passed": False, "value": value, "threshold": None, "severity": Severity.REJECT.value, "detail": detail}
    return {
        **rec,
        "status": Status.REJECTED.value,
        "checks": {**rec["checks"], check.value: entry},
        "reasons": [*rec["reasons"], f"{check.value}: {detail}"],
    }


def _timed(rec: Record, stage: Stage, key: str, cached: bool, t0: float) -> Record:
    entry = {"key": key, "cached": cached, "seconds": round(time.perf_counter() - t0, 4)}
    return {**rec, "stages": {**rec["stages"], stage.value: entry}}


def _rejected(rec: Record) -> bool:
    return rec["status"] == Status.REJECTED.value


def _key_of(rec: Record, stage: Stage) -> str:
    return rec["stages"][stage.value]["key"]


# --- ingest -----------------------------------------------------------------------------------


def _decoded(ep: RawEpisode) -> RawEpisode:
    """The raw episode as later stages see it: frames decoded (by the reader) to RGB, so marked raw."""
    plain = {"encoding": Encoding.RAW.value, "color_order": ColorOrder.RGB.value}
    obs = {n: replace(s, attrs={**s.attrs, **plain}) if s.data.ndim == 4 else s for n, s in ep.observations.items()}
    return replace(ep, observations=obs)


def _frames_align_takes(ctx: BuildContext) -> KeepFrames:
    """What the reader keeps of each camera and depth stream: the frames align takes.

    About a third of a 30 Hz camera's frames on a 10 Hz timeline; validation reads every frame's
    summary, made as the reader decodes them. The episode's calibration (for its clock offsets) is
    resolved here as validate resolves it; when it or the timeline is unusable every frame is
    kept, and the stage that needs them says why.
    """

    def keep(timeline: RawEpisode) -> dict[str, np.ndarray] | None:
        try:
            clock = _calibration({"metadata": timeline.metadata}, ctx).calib.clock_offsets()
            alignment = ctx.cfg.alignment
            return align_mod.frame_rows(timeline, clock, control_hz=alignment.control_hz, required=ctx.spec.required)
        except (CalibrationError, ConfigError, align_mod.AlignError):
            return None

    return keep


def _raw(rec: Record, ctx: BuildContext, memo: Memo | None) -> RawEpisode:
    """The decoded raw episode, read once per chain (ingest's cache entry holds no copy of it).

    Its camera and depth streams hold only the frames align takes (:func:`_frames_align_takes`).
    """
    if memo is None:
        return _decoded(read_raw_episode(ctx.raw_root / rec["file"], keep=_frames_align_takes(ctx)))
    if "raw" not in memo:
        memo["raw"] = _decoded(read_raw_episode(ctx.raw_root / rec["file"], keep=_frames_align_takes(ctx)))
    return memo["raw"]


def _aligned(rec: Record, memo: Memo | None) -> tuple[Any, dict[str, dict[str, Any]]]:
    """The aligned episode as written to the align stage's cache (read once per chain; not at all after align ran)."""
    if memo is None:
        return read_aligned(Path(rec["paths"]["aligned"]))
    if "aligned" not in memo:
        memo["aligned"] = read_aligned(Path(rec["paths"]["aligned"]))
    return memo["aligned"]


def ingest(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """Fingerprint the raw file and read it: its id, metadata and instruction, or why it cannot be read.

    The decoded episode stays in ``memo`` for the stages after it; the cache keeps only the record
    (raw is always there to re-read, and a copy of every frame cost more than the read).
    """
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    path = ctx.raw_root / rec["file"]
    try:
        sha = file_sha256(path, ctx.cache.root / "fingerprints")
    except OSError as exc:
        return reject(rec, Check.READABLE, f"{path}: cannot read ({exc.strerror})")
    key = stage_key(Stage.INGEST.value, INGEST_VERSION, {}, {"raw_sha256": sha})

    def compute(_: Path) -> tuple[dict[str, str], dict[str, Any]]:
        try:
            ep = _raw(rec, ctx, memo)
        except RawEpisodeError as exc:
            return {}, {"error": {"check": exc.check.value, "detail": "; ".join(exc.problems)}}
        info = {"episode_id": ep.episode_id, "metadata": ep.metadata, "language_instruction": ep.language_instruction}
        return {}, info

    record, cached = run_cached(ctx.cache, Stage.INGEST.value, key, compute)
    rec = _timed(rec, Stage.INGEST, key, cached, t0)
    info = record["info"]
    if "error" in info:  # the cached detail names no path (raw roots move); the reason names this one
        return reject(rec, Check(info["error"]["check"]), f"{path}: {info['error']['detail']}")
    return {**rec, **info, "paths": {}}


# --- calibration ------------------------------------------------------------------------------


def _calibration(rec: Record, ctx: BuildContext) -> CalibrationFile:
    """The calibration in force for the episode; CalibrationError naming the file and problem when none is usable.

    A broken file of the episode's rig rejects the episodes it may be in force for (all of the rig's
    when its ``valid_from`` cannot be read; see ``CalibrationIndex.resolve``); other rigs build as before.
    """
    stamp = str(rec["metadata"]["recorded_at"])
    try:
        when = datetime.fromisoformat(stamp.replace("Z", "+00:00"))
    except ValueError as exc:
        raise CalibrationError(f"/metadata recorded_at {stamp!r} is not ISO-8601 UTC") from exc
    if when.tzinfo is None:
        raise CalibrationError(f"/metadata recorded_at {stamp!r} has no timezone; write it with 'Z'")
    return ctx.calibs.resolve(str(rec["metadata"]["rig_id"]), when)


#: Each per-episode stage's upstream stages (their keys are among its inputs): a stage re-runs
#: when its own inputs change or when one of these re-ran. ``databuild calib diff`` walks it.
UPSTREAM: dict[str, tuple[str, ...]] = {
    Stage.INGEST.value: (),
    Stage.VALIDATE.value: (Stage.INGEST.value,),
    Stage.ALIGN.value: (Stage.INGEST.value,),
    Stage.KINEMATICS.value: (Stage.ALIGN.value,),
    Stage.CONSISTENCY.value: (Stage.ALIGN.value, Stage.KINEMATICS.value),
    Stage.LANGUAGE.value: (Stage.ALIGN.value, Stage.KINEMATICS.value),
    Stage.PROCESS.value: tuple(s.value for s in (Stage.INGEST, Stage.VALIDATE, Stage.ALIGN, Stage.KINEMATICS,
                                                 Stage.CONSISTENCY, Stage.LANGUAGE)),
}  # fmt: skip


def calibration_inputs(cf: CalibrationFile, urdf_sha256: str | None) -> dict[str, dict[str, Any]]:
    """Per stage, the calibration values its key includes: the one place that decides them.

    The stages key on exactly these (so a revision re-runs a stage only when its slice changed), and
    ``databuild calib diff`` compares them between two revisions to say which stages a fix re-runs.
    """
    c = cf.calib
    ft = c.force_torque
    clock = c.clock_offsets()
    return {
        Stage.VALIDATE.value: {"clock_offsets": clock, "ft_range": list(ft.range) if ft else None},
        Stage.ALIGN.value: {
            "clock_offsets": clock,
            "depth_scales": c.depth_scales(),
            "ft_zero_offset": list(ft.zero_offset) if ft else None,
        },
        Stage.KINEMATICS.value: {"urdf_sha256": urdf_sha256, "ee_frame": c.robot.ee_frame},
        Stage.CONSISTENCY.value: {
            "calib": {
                "cameras": {n: cam.model_dump(mode="json") for n, cam in c.cameras.items()},
                "gripper_marker": c.gripper_marker.model_dump(mode="json") if c.gripper_marker else None,
                "force_torque": ft.model_dump(mode="json") if ft else None,
            }
        },
        # the file itself goes into the provenance, so any revision re-assembles the processed file
        Stage.PROCESS.value: {"calibration": cf.sha256},
    }


def _calib_inputs(rec: Record, ctx: BuildContext, stage: Stage, urdf_sha256: str | None = None) -> dict[str, Any]:
    return calibration_inputs(ctx.calibs.by_path(rec["calibration_path"]), urdf_sha256)[stage.value]


# --- validate ---------------------------------------------------------------------------------


def validate(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """Hard checks on the ingested episode; decides rejected vs not."""
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    try:
        cf = _calibration(rec, ctx)
    except (CalibrationError, ConfigError) as exc:
        return reject(rec, Check.CALIBRATION, str(exc))
    rec = {**rec, "calibration": cf.ref, "calibration_path": str(cf.path)}
    cal = _calib_inputs(rec, ctx, Stage.VALIDATE)
    inputs = {"ingest": _key_of(rec, Stage.INGEST), "spec": ctx.spec_sha256, **cal}
    key = stage_key(Stage.VALIDATE.value, validate_mod.STAGE_VERSION, ctx.cfg.slice("validation"), inputs)

    def compute(_: Path) -> tuple[dict[str, str], dict[str, Any]]:
        raw = _raw(rec, ctx, memo)
        result = validate_mod.validate(
            raw, ctx.spec, ctx.cfg.validation, cal["clock_offsets"], ft_range=cal["ft_range"]
        )
        return {}, {
            "status": result.status.value,
            "checks": result.checks_json(),
            "reasons": result.reasons(),
            "metrics": result.metrics,
        }

    record, cached = run_cached(ctx.cache, Stage.VALIDATE.value, key, compute)
    rec = _timed(rec, Stage.VALIDATE, key, cached, t0)
    info = record["info"]
    warnings = [
        f"{n}: {c['detail']}"
        for n, c in info["checks"].items()
        if not c["passed"] and c["severity"] == Severity.WARN.value
    ]
    # unusable files of the rig that are not in force here: not silently dropped, named on each episode
    warnings += [
        f"{Check.CALIBRATION.value}: {why} (ignored: not the calibration in force for this episode)"
        for why in ctx.calibs.ignored(str(rec["metadata"]["rig_id"]))
    ]
    return {
        **rec,
        "status": info["status"],
        "checks": {**rec["checks"], **info["checks"]},
        "reasons": [*rec["reasons"], *info["reasons"]],
        "warnings": warnings,
        "metrics": info["metrics"],
    }


# --- align ------------------------------------------------------------------------------------


def align(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """Resample every stream to the control timeline (cache: ``aligned.h5``)."""
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    cal = _calib_inputs(rec, ctx, Stage.ALIGN)
    # a camera recorded at its export size is stored at the export's gzip level (the export copies its chunks)
    sizes = {
        m.name: None if m.export_size is None else list(m.export_size)
        for m in ctx.spec.modalities
        if m.kind in (ModalityKind.RGB, ModalityKind.DEPTH)
    }
    inputs = {"ingest": _key_of(rec, Stage.INGEST), "required": list(ctx.spec.required), "export_sizes": sizes, **cal}
    key = stage_key(Stage.ALIGN.value, align_mod.STAGE_VERSION, ctx.cfg.slice("alignment"), inputs)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        raw = _raw(rec, ctx, memo)
        if memo is not None:  # no stage after this one reads raw: align consumes it, stream by stream
            memo.pop("raw", None)
        attrs = {n: s.attrs for n, s in (*raw.observations.items(), *raw.actions.items())}
        try:
            aligned = align_mod.align(
                raw,  # this chain's own now (or read for this call): its frames go as their aligned ones come
                cal["clock_offsets"],
                control_hz=ctx.cfg.alignment.control_hz,
                required=ctx.spec.required,
                max_staleness_periods=ctx.cfg.alignment.max_staleness_periods,
                depth_scales=cal["depth_scales"],
                ft_zero_offset=cal["ft_zero_offset"],
                consume=True,
            )
        except align_mod.AlignError as exc:
            return {}, {"error": str(exc)}
        del raw
        write_aligned(d / "aligned.h5", aligned, attrs, export_sizes=sizes)
        if memo is not None:  # the later stages see what they would read back, without reading it
            memo["aligned"] = aligned_as_read(d / "aligned.h5", aligned)
        return {"aligned": "aligned.h5"}, {"steps": int(aligned.timestamps_ns.shape[0])}

    record, cached = run_cached(ctx.cache, Stage.ALIGN.value, key, compute)
    if memo is not None:  # also when align came from cache (ingest or validate may have read raw)
        memo.pop("raw", None)
    rec = _timed(rec, Stage.ALIGN, key, cached, t0)
    if "error" in record["info"]:
        return reject(rec, Check.TIMELINE, record["info"]["error"])
    aligned_path = ctx.cache.dir(Stage.ALIGN.value, key) / "aligned.h5"
    return {**rec, "paths": {**rec["paths"], "aligned": str(aligned_path)}, "steps": record["info"]["steps"]}


# --- kinematics -------------------------------------------------------------------------------


def kinematics(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """FK of the aligned joints: EE state, 7-D delta EE action, joint-space action."""
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    calib = ctx.calibs.by_path(rec["calibration_path"]).calib
    try:
        urdf = resolve_urdf(ctx.calib_root, ctx.conf_root, calib.robot.urdf)
        robot_conf, robot_sha = ctx.robot_conf(str(rec["metadata"]["robot"]))
    except ConfigError as exc:
        return reject(rec, Check.ROBOT, str(exc))
    urdf_sha = file_sha256(urdf, ctx.cache.root / "fingerprints")
    cal = _calib_inputs(rec, ctx, Stage.KINEMATICS, urdf_sha)
    inputs = {"align": _key_of(rec, Stage.ALIGN), "robot_conf": robot_sha, **cal}
    key = stage_key(Stage.KINEMATICS.value, derive_mod.STAGE_VERSION, ctx.cfg.slice("kinematics", "features"), inputs)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        aligned, attrs = _aligned(rec, memo)
        names = attrs.get("joint_positions", {}).get("names")
        try:
            robot = kin_mod.load_robot(urdf, calib.robot.ee_frame, tuple(names) if names else None)
            derived = derive_mod.derive(
                aligned,
                robot,
                kin=ctx.cfg.kinematics,
                features=ctx.cfg.features,
                max_gripper_width=float(robot_conf.get("gripper", {}).get("max_width", 0.08)),
            )
        except kin_mod.KinematicsError as exc:
            return {}, {"error": f"{calib.robot.urdf}: {exc}"}
        with h5py.File(d / "kinematics.h5", "w") as f:
            write_groups(f, derived.groups)
        robot_ref = {"urdf": calib.robot.urdf, "urdf_sha256": urdf_sha, "ee_frame": calib.robot.ee_frame}
        return {"kinematics": "kinematics.h5"}, {"robot": robot_ref, **derived.info}

    record, cached = run_cached(ctx.cache, Stage.KINEMATICS.value, key, compute)
    rec = _timed(rec, Stage.KINEMATICS, key, cached, t0)
    info = record["info"]
    if "error" in info:
        return reject(rec, Check.ROBOT, info["error"])
    path = ctx.cache.dir(Stage.KINEMATICS.value, key) / "kinematics.h5"
    derived_info = {k: v for k, v in info.items() if k != "robot"}
    return {**rec, "paths": {**rec["paths"], "kinematics": str(path)}, "robot": info["robot"], "derived": derived_info}


# --- consistency ------------------------------------------------------------------------------


def consistency(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """Cross-modal checks; a failure flags the episode for review (a preview PNG per failed camera)."""
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    calib = ctx.calibs.by_path(rec["calibration_path"]).calib
    # the kinematics key covers the URDF, the robot conf and the grasp events (features slice) the checks use
    upstream = {"align": _key_of(rec, Stage.ALIGN), "kinematics": _key_of(rec, Stage.KINEMATICS)}
    inputs = {**upstream, **_calib_inputs(rec, ctx, Stage.CONSISTENCY)}
    key = stage_key(Stage.CONSISTENCY.value, consistency_mod.STAGE_VERSION, ctx.cfg.slice("consistency"), inputs)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        aligned, attrs = _aligned(rec, memo)
        names = attrs.get("joint_positions", {}).get("names")
        urdf = resolve_urdf(ctx.calib_root, ctx.conf_root, calib.robot.urdf)
        robot = kin_mod.load_robot(urdf, calib.robot.ee_frame, tuple(names) if names else None)
        features = read_groups(Path(rec["paths"]["kinematics"]))["features"]
        result = consistency_mod.consistency_checks(
            aligned,
            robot,
            calib,
            consistency_mod.params(ctx.cfg.consistency),
            grasp_close_ns=features["grasp_close_ns"],
        )
        outputs = {}
        for name, img in result.previews.items():
            outputs[f"preview:{name}"] = f"{name}.png"
            iio.imwrite(d / f"{name}.png", img)
        checks = {n: c.to_json() for n, c in result.checks.items()}
        # "<check>.<camera>: value ... > threshold ...: detail"
        reasons = [f"{n}: {c.reason().split(': ', 1)[1]}" for n, c in result.checks.items() if not c.passed]
        return outputs, {"checks": checks, "reasons": reasons, "metrics": result.metrics}

    record, cached = run_cached(ctx.cache, Stage.CONSISTENCY.value, key, compute)
    rec = _timed(rec, Stage.CONSISTENCY, key, cached, t0)
    info = record["info"]
    previews = {
        n.removeprefix("preview:"): str(ctx.cache.dir(Stage.CONSISTENCY.value, key) / f)
        for n, f in record["outputs"].items()
    }
    status = Status.FLAGGED.value if info["reasons"] and rec["status"] == Status.OK.value else rec["status"]
    return {
        **rec,
        "status": status,
        "checks": {**rec["checks"], **info["checks"]},
        "reasons": [*rec["reasons"], *info["reasons"]],
        "consistency": info["metrics"],
        "previews": previews,
    }


# --- language ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _parsed(load: Callable[..., Any], path: Path, sha256: str, *args: Any) -> Any:
    """``load(path, *args)`` once per process and file content (the sha256 is the cache's key)."""
    del sha256
    return load(path, *args)


def _annotation_sha(path: Path, ctx: BuildContext) -> str | None:
    return file_sha256(path, ctx.cache.root / "fingerprints") if path.is_file() else None


def language(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """Tier 2 narrations and Tier 3 captions onto the timeline; no annotation file is no language, not an error."""
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    eid = rec["episode_id"]  # validated against ID_PATTERN at ingest: safe in a path
    nar_path, cap_path = narrations_path(ctx.raw_root, eid), captions_path(ctx.raw_root, eid)
    settings_path, catalogue_path = ctx.language_conf("vocabulary.yaml"), ctx.language_conf("tasks.yaml")
    meta = rec["metadata"]
    inputs = {
        "align": _key_of(rec, Stage.ALIGN),
        "kinematics": _key_of(rec, Stage.KINEMATICS),
        "narrations": _annotation_sha(nar_path, ctx),
        "captions": _annotation_sha(cap_path, ctx),
        "settings": file_sha256(settings_path, ctx.cache.root / "fingerprints"),
        "catalogue": file_sha256(catalogue_path, ctx.cache.root / "fingerprints"),
        "instruction": rec["language_instruction"],
        "metadata": {k: meta.get(k) for k in ("recorded_at", "task_id", "template_id", "slots")},
    }
    key = stage_key(Stage.LANGUAGE.value, language_mod.STAGE_VERSION, {}, inputs)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        with h5py.File(rec["paths"]["aligned"], "r") as f:
            timestamps, present = f["timestamps_ns"][()], list(f["streams"])
        features = read_groups(Path(rec["paths"]["kinematics"])).get("features", {})
        arrays, summary = language_mod.language_per_step(
            timestamps,
            str(rec["metadata"]["recorded_at"]),
            # messages name the file relative to the raw root, as the report's "file" does: the cached
            # warnings stay true when the raw root moves (the key is the files' content, not their place)
            read_narrations(nar_path, nar_path.relative_to(ctx.raw_root).as_posix()),
            read_captions(cap_path, cap_path.relative_to(ctx.raw_root).as_posix()),
            _parsed(language_mod.load_settings, settings_path, inputs["settings"]),
            grasp_close_ns=features.get("grasp_close_ns"),
            grasp_open_ns=features.get("grasp_open_ns"),
        )
        with h5py.File(d / "language.h5", "w") as f:
            write_groups(f, {"language": arrays})
        catalogue = _parsed(load_catalogue, catalogue_path, inputs["catalogue"], ctx.spec.names)
        check = instructions_mod.instruction_result(catalogue, rec["language_instruction"], meta)
        summary = {**summary, "instruction": check, "task_modalities": None}
        if meta.get("task_id") in catalogue.ids:
            task = catalogue.task(meta["task_id"])
            summary["task_modalities"] = task_modalities_check(task, present).to_json()
        return {"language": "language.h5"}, summary

    record, cached = run_cached(ctx.cache, Stage.LANGUAGE.value, key, compute)
    rec = _timed(rec, Stage.LANGUAGE, key, cached, t0)
    info = record["info"]
    path = ctx.cache.dir(Stage.LANGUAGE.value, key) / record["outputs"]["language"]
    check = info["instruction"]["check"]
    failed = not check["passed"]
    status = Status.FLAGGED.value if failed and rec["status"] == Status.OK.value else rec["status"]
    rec = {
        **rec,
        "status": status,
        "checks": {**rec["checks"], Check.INSTRUCTION.value: check},
        "reasons": [*rec["reasons"], *([f"{Check.INSTRUCTION.value}: {check['detail']}"] if failed else [])],
        "paths": {**rec["paths"], "language": str(path)},
        "language": info,
        "warnings": [*rec.get("warnings", []), *info["warnings"], *info["instruction"]["warnings"]],
    }
    modalities = info.get("task_modalities")
    if modalities is not None:
        if not modalities["passed"]:
            return reject(rec, Check.TASK_MODALITIES, modalities["detail"], modalities["value"])
        rec["checks"] = {**rec["checks"], Check.TASK_MODALITIES.value: modalities}
    return rec


# --- process ----------------------------------------------------------------------------------


def metadata_with_template(rec: Record) -> dict[str, Any]:
    """The episode's metadata, with the ``template_id`` its instruction matched when the metadata lacks one."""
    meta = dict(rec["metadata"])
    found = rec.get("language", {}).get("instruction", {})
    if not meta.get("template_id") and found.get("template_id"):
        meta["template_id"] = found["template_id"]
        meta["template_id_source"] = found["template_source"]
    return meta


def process(rec: Record, ctx: BuildContext, memo: Memo | None = None) -> Record:
    """Assemble ``processed/<episode_id>.h5`` from the aligned arrays, FK and the records."""
    if _rejected(rec):
        return rec
    t0 = time.perf_counter()
    stages = (Stage.INGEST, Stage.VALIDATE, Stage.ALIGN, Stage.KINEMATICS, Stage.CONSISTENCY, Stage.LANGUAGE)
    upstream = {s.value: _key_of(rec, s) for s in stages}
    # the calibration ref goes into the provenance, so a revision that changes nothing upstream still re-assembles
    inputs = {**upstream, "spec": ctx.spec_sha256, **_calib_inputs(rec, ctx, Stage.PROCESS)}
    key = stage_key(Stage.PROCESS.value, PROCESS_VERSION, {}, inputs)
    eid = rec["episode_id"]

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        aligned, _ = _aligned(rec, memo)
        present = {*aligned.observations, *aligned.actions}
        depth = [m.name for m in ctx.spec.of_kind(ModalityKind.DEPTH) if m.name in present]
        extras = {n: {"completion": depth_completion(aligned.observations[n].data)} for n in depth}
        write_processed(
            d / f"{eid}.h5",
            Path(rec["paths"]["aligned"]),
            language_instruction=rec["language_instruction"],
            metadata=metadata_with_template(rec),
            validation={
                "status": rec["status"],
                "checks": rec["checks"],
                "metrics": rec.get("metrics", {}),
                "consistency": rec.get("consistency", {}),
            },
            provenance={
                "raw_file": rec["file"],
                "stage_keys": upstream,
                "calibration": rec["calibration"],
                "robot": rec["robot"],
                "derived": rec["derived"],
            },
            groups={**read_groups(Path(rec["paths"]["kinematics"])), **read_groups(Path(rec["paths"]["language"]))},
            modality_names=ctx.spec.names,
            modality_mask=np.array([n in present for n in ctx.spec.names]),
            stream_extras=extras,
        )
        return {"processed": f"{eid}.h5"}, {}

    _, cached = run_cached(ctx.cache, Stage.PROCESS.value, key, compute)
    published = ctx.out_root / "processed" / f"{eid}.h5"
    publish_link(ctx.cache.dir(Stage.PROCESS.value, key) / f"{eid}.h5", published)
    rec = _timed(rec, Stage.PROCESS, key, cached, t0)
    return {**rec, "paths": {**rec["paths"], "processed": str(published)}}
