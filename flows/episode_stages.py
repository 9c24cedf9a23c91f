"""Per-episode stages at the edge: fingerprint inputs, hit or fill the cache, call ``tasks/``.

Each function takes the episode's record (a small JSON-able dict) and returns a new one with
its stage's outcome added; a rejected record passes through untouched. What each stage
reads (and so what re-runs it) is written down once, in its ``stage_key`` call:

| stage      | key inputs                                                                        |
|------------|-----------------------------------------------------------------------------------|
| ingest     | raw file sha256                                                                   |
| validate   | ingest key, ``validation`` config, modality spec, calibration clock offsets + FT range |
| align      | ingest key, ``alignment`` config, clock offsets, depth scales, FT zero offset       |
| kinematics | align key, URDF sha256, ee frame, robot.yaml sha256                                |
| process    | ingest, validate, align, kinematics keys, modality spec                            |
"""

from __future__ import annotations

import time
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from flows.cache import file_sha256, publish_link, stage_key
from flows.context import BuildContext
from tasks import actions as actions_mod
from tasks import align as align_mod
from tasks import kinematics as kin_mod
from tasks import validate as validate_mod
from tasks.calibration import CalibrationError, CalibrationFile, resolve_urdf
from tasks.config import ConfigError
from tasks.processed_io import read_aligned, write_aligned, write_processed
from tasks.raw_format import RawEpisodeError, read_raw_episode, write_raw_episode
from tasks.vocab import ID_PATTERN, Check, ColorOrder, Encoding, Severity, Stage, Status

INGEST_VERSION = 1
PROCESS_VERSION = 1


def new_record(raw_root: Path, path: Path) -> dict[str, Any]:
    """The record an episode starts with; a file whose name breaks the id pattern is rejected here."""
    rel = path.relative_to(raw_root).as_posix()
    rec: dict[str, Any] = {"file": rel, "episode_id": None, "status": None, "checks": {}, "reasons": [], "stages": {}}
    if not ID_PATTERN.match(path.stem) or not ID_PATTERN.match(path.parent.name):
        return reject(rec, Check.EPISODE_ID, f"file name '{rel}' breaks {ID_PATTERN.pattern}; rename it")
    return rec


def reject(rec: dict[str, Any], check: Check, detail: str, value: float | None = None) -> dict[str, Any]:
    """A record rejected by ``check`` (the reason names the check)."""
    checks = {
        **rec["checks"],
        check.value: {
            "passed": False,
            "value": value,
            "threshold": None,
            "severity": Severity.REJECT.value,
            "detail": detail,
        },
    }
    return {
        **rec,
        "status": Status.REJECTED.value,
        "checks": checks,
        "reasons": [*rec["reasons"], f"{check.value}: {detail}"],
    }


def _timed(rec: dict[str, Any], stage: Stage, key: str, cached: bool, t0: float) -> dict[str, Any]:
    entry = {"key": key, "cached": cached, "seconds": round(time.perf_counter() - t0, 4)}
    return {**rec, "stages": {**rec["stages"], stage.value: entry}}


def _done(rec: dict[str, Any]) -> bool:
    return rec["status"] == Status.REJECTED.value


# --- ingest -----------------------------------------------------------------------------------


def ingest(rec: dict[str, Any], ctx: BuildContext) -> dict[str, Any]:
    """Read and decode the raw file into the cache's normalised form (RGB, raw encoding)."""
    if _done(rec):
        return rec
    t0 = time.perf_counter()
    path = ctx.raw_root / rec["file"]
    try:
        sha = file_sha256(path, ctx.cache.root / "fingerprints")
    except OSError as exc:
        return reject(rec, Check.READABLE, f"{path}: cannot read ({exc.strerror})")
    key = stage_key(Stage.INGEST.value, INGEST_VERSION, {}, {"raw_sha256": sha})
    hit = ctx.cache.lookup(Stage.INGEST.value, key)
    if hit is None:
        with ctx.cache.build(Stage.INGEST.value, key) as d:
            info: dict[str, Any] = {"raw_sha256": sha}
            outputs = {}
            try:
                ep = read_raw_episode(path)
            except RawEpisodeError as exc:
                info["error"] = {"check": exc.check.value, "detail": "; ".join(exc.problems)}
            else:
                normal = {
                    n: replace(
                        s, attrs={**s.attrs, "encoding": Encoding.RAW.value, "color_order": ColorOrder.RGB.value}
                    )
                    if s.data.ndim == 4
                    else s
                    for n, s in ep.observations.items()
                }
                write_raw_episode(d / f"{ep.episode_id}.h5", replace(ep, observations=normal), compression="lzf")
                outputs["episode"] = f"{ep.episode_id}.h5"
                info.update(
                    episode_id=ep.episode_id, metadata=ep.metadata, language_instruction=ep.language_instruction
                )
            hit = {"stage": Stage.INGEST.value, "key": key, "outputs": outputs, "info": info}
            ctx.cache.write_record(d, hit)
        cached = False
    else:
        cached = True
    rec = _timed(rec, Stage.INGEST, key, cached, t0)
    info = hit["info"]
    if "error" in info:
        return reject(rec, Check(info["error"]["check"]), info["error"]["detail"])
    return {
        **rec,
        "episode_id": info["episode_id"],
        "metadata": info["metadata"],
        "language_instruction": info["language_instruction"],
        "paths": {"ingested": str(ctx.cache.dir(Stage.INGEST.value, key) / hit["outputs"]["episode"])},
    }


# --- calibration ------------------------------------------------------------------------------


def _calibration(rec: dict[str, Any], ctx: BuildContext) -> CalibrationFile:
    meta = rec["metadata"]
    try:
        when = datetime.fromisoformat(str(meta["recorded_at"]).replace("Z", "+00:00"))
    except ValueError as exc:
        raise CalibrationError(f"/metadata recorded_at {meta['recorded_at']!r} is not ISO-8601 UTC") from exc
    if when.tzinfo is None:
        raise CalibrationError(f"/metadata recorded_at {meta['recorded_at']!r} has no timezone; write it with 'Z'")
    return ctx.calibs.resolve(str(meta["rig_id"]), when)


def _calib_slice(cf: CalibrationFile) -> dict[str, Any]:
    c = cf.calib
    return {
        "clock_offsets": c.clock_offsets(),
        "depth_scales": c.depth_scales(),
        "ft_range": list(c.force_torque.range) if c.force_torque else None,
        "ft_zero_offset": list(c.force_torque.zero_offset) if c.force_torque else None,
    }


# --- validate ---------------------------------------------------------------------------------


def validate(rec: dict[str, Any], ctx: BuildContext) -> dict[str, Any]:
    """Hard checks on the ingested episode; decides rejected vs not."""
    if _done(rec):
        return rec
    t0 = time.perf_counter()
    try:
        cf = _calibration(rec, ctx)
    except (CalibrationError, ConfigError) as exc:
        return reject(rec, Check.CALIBRATION, str(exc))
    rec = {**rec, "calibration": cf.ref, "calibration_path": str(cf.path)}
    cal = _calib_slice(cf)
    key = stage_key(
        Stage.VALIDATE.value,
        validate_mod.STAGE_VERSION,
        ctx.cfg.slice("validation"),
        {
            "ingest": rec["stages"]["ingest"]["key"],
            "spec": ctx.spec_sha256,
            "clock_offsets": cal["clock_offsets"],
            "ft_range": cal["ft_range"],
        },
    )
    hit = ctx.cache.lookup(Stage.VALIDATE.value, key)
    cached = hit is not None
    if hit is None:
        with ctx.cache.build(Stage.VALIDATE.value, key) as d:
            raw = read_raw_episode(Path(rec["paths"]["ingested"]))
            result = validate_mod.validate(
                raw, ctx.spec, ctx.cfg.validation, cal["clock_offsets"], ft_range=cal["ft_range"]
            )
            info = {
                "status": result.status.value,
                "checks": {c.name.value: c.to_json() for c in result.checks},
                "reasons": result.reasons(),
                "metrics": result.metrics,
            }
            hit = {"stage": Stage.VALIDATE.value, "key": key, "outputs": {}, "info": info}
            ctx.cache.write_record(d, hit)
    rec = _timed(rec, Stage.VALIDATE, key, cached, t0)
    info = hit["info"]
    warnings = [
        f"{n}: {c['detail']}"
        for n, c in info["checks"].items()
        if not c["passed"] and c["severity"] == Severity.WARN.value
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


def align(rec: dict[str, Any], ctx: BuildContext) -> dict[str, Any]:
    """Resample every stream to the control timeline (cache: ``aligned.h5``)."""
    if _done(rec):
        return rec
    t0 = time.perf_counter()
    cal = _calib_slice_from_rec(rec, ctx)
    key = stage_key(
        Stage.ALIGN.value,
        align_mod.STAGE_VERSION,
        ctx.cfg.slice("alignment"),
        {
            "ingest": rec["stages"]["ingest"]["key"],
            "required": list(ctx.spec.required),
            "clock_offsets": cal["clock_offsets"],
            "depth_scales": cal["depth_scales"],
            "ft_zero_offset": cal["ft_zero_offset"],
        },
    )
    hit = ctx.cache.lookup(Stage.ALIGN.value, key)
    cached = hit is not None
    if hit is None:
        with ctx.cache.build(Stage.ALIGN.value, key) as d:
            raw = read_raw_episode(Path(rec["paths"]["ingested"]))
            try:
                aligned = align_mod.align(
                    raw,
                    cal["clock_offsets"],
                    control_hz=ctx.cfg.alignment.control_hz,
                    required=ctx.spec.required,
                    max_staleness_periods=ctx.cfg.alignment.max_staleness_periods,
                    depth_scales=cal["depth_scales"],
                    ft_zero_offset=cal["ft_zero_offset"],
                )
            except align_mod.AlignError as exc:
                info: dict[str, Any] = {"error": str(exc)}
                outputs = {}
            else:
                attrs = {n: s.attrs for n, s in (*raw.observations.items(), *raw.actions.items())}
                write_aligned(d / "aligned.h5", aligned, attrs)
                info = {"steps": int(aligned.timestamps_ns.shape[0])}
                outputs = {"aligned": "aligned.h5"}
            hit = {"stage": Stage.ALIGN.value, "key": key, "outputs": outputs, "info": info}
            ctx.cache.write_record(d, hit)
    rec = _timed(rec, Stage.ALIGN, key, cached, t0)
    if "error" in hit["info"]:
        return reject(rec, Check.TIMELINE, hit["info"]["error"])
    aligned_path = str(ctx.cache.dir(Stage.ALIGN.value, key) / "aligned.h5")
    return {**rec, "paths": {**rec["paths"], "aligned": aligned_path}, "steps": hit["info"]["steps"]}


def _calib_slice_from_rec(rec: dict[str, Any], ctx: BuildContext) -> dict[str, Any]:
    return _calib_slice(ctx.calibs.by_path(rec["calibration_path"]))


# --- kinematics -------------------------------------------------------------------------------


def kinematics(rec: dict[str, Any], ctx: BuildContext) -> dict[str, Any]:
    """FK of the aligned joints: EE state, 7-D delta EE action, joint-space action."""
    if _done(rec):
        return rec
    t0 = time.perf_counter()
    calib = ctx.calibs.by_path(rec["calibration_path"]).calib
    try:
        urdf = resolve_urdf(ctx.calib_root, ctx.conf_root, calib.robot.urdf)
        robot_conf, robot_sha = ctx.robot_conf(str(rec["metadata"]["robot"]))
    except ConfigError as exc:
        return reject(rec, Check.ROBOT, str(exc))
    urdf_sha = file_sha256(urdf, ctx.cache.root / "fingerprints")
    key = stage_key(
        Stage.KINEMATICS.value,
        kin_mod.STAGE_VERSION + 100 * actions_mod.STAGE_VERSION,
        {},
        {
            "align": rec["stages"]["align"]["key"],
            "urdf_sha256": urdf_sha,
            "ee_frame": calib.robot.ee_frame,
            "robot_conf": robot_sha,
        },
    )
    hit = ctx.cache.lookup(Stage.KINEMATICS.value, key)
    cached = hit is not None
    if hit is None:
        with ctx.cache.build(Stage.KINEMATICS.value, key) as d:
            aligned, attrs = read_aligned(Path(rec["paths"]["aligned"]))
            try:
                arrays = compute_kinematics(aligned, attrs, urdf, calib.robot.ee_frame, robot_conf)
            except kin_mod.KinematicsError as exc:
                info: dict[str, Any] = {"error": f"{urdf.name}: {exc}"}
                outputs = {}
            else:
                with h5py.File(d / "kinematics.h5", "w") as f:
                    for name, arr in arrays.items():
                        f.create_dataset(name, data=arr)
                info = {"urdf_sha256": urdf_sha, "ee_frame": calib.robot.ee_frame, "urdf": calib.robot.urdf}
                outputs = {"kinematics": "kinematics.h5"}
            hit = {"stage": Stage.KINEMATICS.value, "key": key, "outputs": outputs, "info": info}
            ctx.cache.write_record(d, hit)
    rec = _timed(rec, Stage.KINEMATICS, key, cached, t0)
    if "error" in hit["info"]:
        return reject(rec, Check.ROBOT, hit["info"]["error"])
    path = str(ctx.cache.dir(Stage.KINEMATICS.value, key) / "kinematics.h5")
    return {**rec, "paths": {**rec["paths"], "kinematics": path}, "robot": hit["info"]}


def compute_kinematics(aligned, attrs, urdf: Path, ee_frame: str, robot_conf: dict[str, Any]) -> dict[str, np.ndarray]:
    """EE pose by FK, the delta EE action and absolute joint targets, per control step."""
    q = aligned.observations["joint_positions"].data  # (T, n)
    names = attrs.get("joint_positions", {}).get("names")
    robot = kin_mod.load_robot(urdf, ee_frame, tuple(names) if names else None)
    if q.shape[1] != len(robot.arm_joints):
        raise kin_mod.KinematicsError(
            f"joint_positions has {q.shape[1]} columns but the URDF's arm has {len(robot.arm_joints)} joints "
            f"({', '.join(robot.arm_joints)}); add a 'names' attribute to the stream"
        )
    ee = robot.fk(q)  # (T, 7) xyzw
    max_width = float(robot_conf.get("gripper", {}).get("max_width", 0.08))
    cmd = aligned.actions.get("gripper_cmd")
    if cmd is not None and cmd.valid.all():
        grip = np.clip(cmd.data[:, 0], 0.0, 1.0)  # (T,) 0 open, 1 closed
    else:
        grip = actions_mod.gripper_closedness(aligned.observations["gripper_width"].data[:, 0], max_width)
    jcmd = aligned.actions.get("joint_positions_cmd")
    if jcmd is not None and jcmd.valid.all() and jcmd.data.shape[1] == q.shape[1]:
        action_joint = jcmd.data.astype(np.float64)  # (T, n) commanded targets
    else:
        action_joint = np.concatenate([q[1:], q[-1:]], axis=0)  # (T, n) next measured position
    return {"ee_pose": ee, "action": actions_mod.delta_ee_actions(ee, grip), "action_joint": action_joint}


# --- process ----------------------------------------------------------------------------------


def process(rec: dict[str, Any], ctx: BuildContext) -> dict[str, Any]:
    """Assemble ``processed/<episode_id>.h5`` from the aligned arrays, FK and the records."""
    if _done(rec):
        return rec
    t0 = time.perf_counter()
    upstream = {s: rec["stages"][s]["key"] for s in ("ingest", "validate", "align", "kinematics")}
    key = stage_key(Stage.PROCESS.value, PROCESS_VERSION, {}, {**upstream, "spec": ctx.spec_sha256})
    hit = ctx.cache.lookup(Stage.PROCESS.value, key)
    cached = hit is not None
    eid = rec["episode_id"]
    if hit is None:
        with ctx.cache.build(Stage.PROCESS.value, key) as d:
            with h5py.File(rec["paths"]["aligned"], "r") as f:
                present = set(f["streams"])
            with h5py.File(rec["paths"]["kinematics"], "r") as f:
                kin = {n: f[n][()] for n in f}
            mask = np.array([n in present for n in ctx.spec.names])
            write_processed(
                d / f"{eid}.h5",
                Path(rec["paths"]["aligned"]),
                language_instruction=rec["language_instruction"],
                metadata=rec["metadata"],
                validation={"status": rec["status"], "checks": rec["checks"], "metrics": rec.get("metrics", {})},
                provenance={
                    "raw_file": rec["file"],
                    "stage_keys": upstream,
                    "calibration": rec["calibration"],
                    "robot": rec["robot"],
                },
                kinematics=kin,
                modality_names=ctx.spec.names,
                modality_mask=mask,
            )
            hit = {"stage": Stage.PROCESS.value, "key": key, "outputs": {"processed": f"{eid}.h5"}, "info": {}}
            ctx.cache.write_record(d, hit)
    src = ctx.cache.dir(Stage.PROCESS.value, key) / f"{eid}.h5"
    publish_link(src, ctx.out_root / "processed" / f"{eid}.h5")
    rec = _timed(rec, Stage.PROCESS, key, cached, t0)
    return {**rec, "paths": {**rec["paths"], "processed": str(ctx.out_root / "processed" / f"{eid}.h5")}}


PER_EPISODE = (ingest, validate, align, kinematics, process)
