"""``databuild calib diff``: which episodes a calibration change moves, and which of their stages re-run.

Against the last finished build of an output root: for every episode it built, the calibration
in force is resolved again in the (new) calibration root. Where the file differs, the two
files' per-stage calibration inputs (:func:`flows.episode_stages.calibration_inputs`, what the
stage keys are made of) are compared, and a stage re-runs when its own slice changed or a stage
upstream of it re-runs (:data:`flows.episode_stages.UPSTREAM`). No stage runs here.
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import Any

from flows import history
from flows.cache import RECORD, file_sha256
from flows.context import BuildContext, BuildError
from flows.episode_stages import STAGES, UPSTREAM, calibration_inputs
from tasks.calibration import CalibrationError, CalibrationFile, load_calibration, resolve_urdf
from tasks.config import ConfigError
from tasks.recompute import changed_leaves
from tasks.vocab import Stage


def _last_report(out_root: Path) -> dict[str, Any]:
    reports = sorted((out_root / "reports").glob("*.json"))
    if not reports:
        raise BuildError(f"{out_root} has no finished build (no reports/*.json); run databuild build first")
    return json.loads(reports[-1].read_text())


def _metadata(ctx: BuildContext, ingest_key: str) -> dict[str, Any] | None:
    try:
        record = json.loads((ctx.cache.dir(Stage.INGEST.value, ingest_key) / RECORD).read_text())
    except (OSError, ValueError):
        return None
    return record.get("info", {}).get("metadata")


def _old_file(ctx: BuildContext, out_root: Path, report: dict[str, Any], ref: dict[str, Any]) -> CalibrationFile:
    """The calibration file the last build used: in the calibration root, else the copy its export ships."""
    shipped = out_root / "export" / report["dataset"] / report["version"] / "calibration"
    candidates = [ctx.calib_root / ref["rig_id"] / ref["file"], shipped / ref["rig_id"] / ref["file"]]
    for path in candidates:
        if path.is_file():
            cf = load_calibration(path)
            if cf.sha256 == ref["sha256"]:
                return cf
    raise CalibrationError(
        f"the calibration {ref['rig_id']}/{ref['file']} (sha256 {ref['sha256'][:12]}) the last build used is neither "
        f"in {ctx.calib_root} nor in its export; restore it to compare"
    )


def _urdf_sha(ctx: BuildContext, cf: CalibrationFile) -> str | None:
    try:
        return file_sha256(resolve_urdf(ctx.calib_root, ctx.conf_root, cf.calib.robot.urdf))
    except (ConfigError, OSError):
        return None


def rerun_stages(before: dict[str, dict[str, Any]], after: dict[str, dict[str, Any]]) -> tuple[list[str], dict]:
    """The stages (in run order) that re-run, and per directly affected stage the changed fields."""
    direct = {s: changed_leaves(before.get(s), after.get(s), limit=5) for s in after if before.get(s) != after.get(s)}
    rerun: list[str] = []
    for stage in STAGES:
        if stage in direct or any(u in rerun for u in UPSTREAM[stage]):
            rerun.append(stage)
    return rerun, direct


def calib_diff(ctx: BuildContext) -> dict[str, Any]:
    """The episodes of the last build whose calibration changes in ``ctx.calib_root``, with the stages that re-run.

    Returns:
        ``{"compared_with": report file, "episodes": [{episode_id, file, rig_id, from, to, stages, changed}],
        "unchanged": n, "stages": {stage: episodes re-running it}}``.
    """
    report = _last_report(ctx.out_root)
    previous = history.previous_keys(ctx.out_root)
    changed, unchanged = [], 0
    for e in report["episodes"]:
        ref = e.get("calibration")
        keys = previous.get(e["file"], {})
        meta = _metadata(ctx, keys[Stage.INGEST.value]) if Stage.INGEST.value in keys else None
        if ref is None or meta is None:
            continue  # never got as far as its calibration
        entry = {"episode_id": e["episode_id"], "file": e["file"], "rig_id": ref["rig_id"],
                 "from": f"{ref['calibration_id']} revision {ref['revision']}"}  # fmt: skip
        when = datetime.fromisoformat(str(meta["recorded_at"]).replace("Z", "+00:00"))
        try:
            new = ctx.calibs.resolve(str(meta["rig_id"]), when)
        except CalibrationError as exc:  # the build will reject it at validate
            changed.append({**entry, "to": None, "error": str(exc), "stages": [Stage.VALIDATE.value], "changed": {}})
            continue
        if new.sha256 == ref["sha256"]:
            unchanged += 1
            continue
        old = _old_file(ctx, ctx.out_root, report, ref)
        before = calibration_inputs(old, _urdf_sha(ctx, old))
        after = calibration_inputs(new, _urdf_sha(ctx, new))
        stages, fields = rerun_stages(before, after)
        ran = set(keys)
        changed.append({
            **entry,
            "to": f"{new.calib.calibration_id} revision {new.calib.revision} ({new.path.name})",
            "stages": [s for s in stages if s in ran],
            "changed": fields,
        })  # fmt: skip
    per_stage = {s: sum(s in c["stages"] for c in changed) for s in STAGES}
    return {
        "compared_with": f"{report['dataset']} {report['version']}",
        "episodes": changed,
        "unchanged": unchanged,
        "stages": {s: n for s, n in per_stage.items() if n},
    }
