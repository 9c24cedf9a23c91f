"""``report.json`` (contract 2.1), ``review_queue.csv`` and ``modality_spec.md``, as pure functions."""

from __future__ import annotations

import csv
import io
from typing import Any

from tasks.modality_spec import ModalitySpec
from tasks.reviews import review_line
from tasks.vocab import Status


def episode_entry(rec: dict[str, Any], split: str | None) -> dict[str, Any]:
    """One episode of the report: status, split, every check with value and threshold."""
    entry = {
        "episode_id": rec.get("episode_id") or rec["file"].rsplit("/", 1)[-1].removesuffix(".h5"),
        "file": rec["file"],
        "status": rec["status"],
        "split": split,
        "checks": rec["checks"],
        "reasons": rec["reasons"],
        "warnings": rec.get("warnings", []),
        "stages": rec["stages"],  # per stage: key, cached or computed, seconds
    }
    if "derived" in rec:
        entry["quality"] = rec["derived"]["quality"]
        entry["action_sources"] = rec["derived"]["sources"]
        if "fk_vs_recorded" in rec["derived"]:
            entry["fk_vs_recorded"] = rec["derived"]["fk_vs_recorded"]
    for key in ("calibration", "robot", "steps", "review", "consistency", "language", "worker"):
        if key in rec:
            entry[key] = rec[key]
    return entry


def stage_totals(records: list[dict[str, Any]], extra: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per stage: how many runs were computed vs taken from cache, and their summed seconds."""
    out: dict[str, dict[str, Any]] = {}
    for rec in records:
        for stage, s in rec["stages"].items():
            t = out.setdefault(stage, {"computed": 0, "cached": 0, "seconds": 0.0})
            t["cached" if s["cached"] else "computed"] += 1
            t["seconds"] = round(t["seconds"] + s["seconds"], 4)
    out.update(extra)
    return out


def build_report(
    dataset: str,
    version: str,
    records: list[dict[str, Any]],
    splits: dict[str, str],
    stages: dict[str, dict[str, Any]],
    notes: list[str],
    wall_seconds: float,
) -> dict[str, Any]:
    """The whole report.json."""
    episodes = [episode_entry(r, splits.get(r.get("episode_id") or "")) for r in records]
    counts = {s.value: sum(e["status"] == s.value for e in episodes) for s in Status}
    return {
        "dataset": dataset,
        "version": version,
        "episodes": episodes,
        "stages": stages,
        "summary": {"episodes": len(episodes), **counts, "wall_seconds": round(wall_seconds, 3)},
        "notes": notes,
    }


def review_queue_csv(records: list[dict[str, Any]], previews: dict[str, dict[str, str]]) -> str:
    """Flagged episodes, one row per failed check, with the preview and the lines that decide them."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        [
            "episode_id",
            "file",
            "check",
            "value",
            "threshold",
            "detail",
            "preview",
            "review",
            "accept_line",
            "reject_line",
        ]
    )
    for r in records:
        if r["status"] != Status.FLAGGED.value:
            continue
        eid = r["episode_id"]
        decided = r.get("review", {}).get("decision", "")
        for name, c in sorted(r["checks"].items()):
            if not c["passed"] and c.get("severity") == "flag":
                w.writerow(
                    [
                        eid,
                        r["file"],
                        name,
                        c["value"],
                        c["threshold"],
                        c["detail"],
                        previews.get(eid, {}).get(name, ""),
                        decided,
                        review_line(eid, "accept"),
                        review_line(eid, "reject"),
                    ]
                )
    return buf.getvalue()


def modality_spec_markdown(spec: ModalitySpec) -> str:
    """The modality spec as a table (generated, never written by hand)."""
    lines = [
        f"# Modality spec (version {spec.version})",
        "",
        "| name | kind | shape | dtype | units | frame | rate (Hz) | required | models | description |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in (*spec.modalities, *spec.actions):
        shape = "(" + ", ".join(str(s) for s in m.shape) + ")"
        rate = "" if m.rate_hz is None else f"{m.rate_hz:g}"
        lines.append(
            f"| {m.name} | {m.kind.value} | {shape} | {m.dtype} | {m.units} | {m.frame} | {rate} | "
            f"{'yes' if m.required else 'no'} | {', '.join(m.models)} | {m.doc} |"
        )
    return "\n".join(lines) + "\n"
