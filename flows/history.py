"""What the previous build ran, and so why this one recomputed what it did.

``<out_root>/state/episodes.json`` maps each raw file to the stage keys its episode had in the
last build that finished (written atomically at its end). A stage this build computed is
explained by comparing the parts of its old and new keys (:mod:`tasks.recompute`); each cache
record written since keys had parts carries them (:func:`flows.cache.run_cached`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from flows.cache import RECORD, StageCache
from tasks import recompute
from tasks.atomic import write_json_atomic

STATE = Path("state") / "episodes.json"


def previous_keys(out_root: Path) -> dict[str, dict[str, str]]:
    """``{raw file: {stage: key}}`` of the last finished build (empty on a first build)."""
    try:
        doc = json.loads((out_root / STATE).read_text())
    except (OSError, ValueError):
        return {}
    return doc.get("episodes", {}) if isinstance(doc, dict) else {}


def save_keys(out_root: Path, records: list[dict[str, Any]]) -> None:
    """Record this build's stage keys for the next one to explain against."""
    episodes = {r["file"]: {s: e["key"] for s, e in r.get("stages", {}).items() if "key" in e} for r in records}
    write_json_atomic(out_root / STATE, {"episodes": episodes}, indent=None)


def _parts(cache: StageCache, stage: str, key: str) -> dict[str, Any] | None:
    try:
        return json.loads((cache.dir(stage, key) / RECORD).read_text()).get("parts")
    except (OSError, ValueError):
        return None


def explain_records(
    records: list[dict[str, Any]], cache: StageCache, previous: dict[str, dict[str, str]], stages: tuple[str, ...]
) -> tuple[list[dict[str, Any]], dict[str, dict[str, int]]]:
    """Each computed stage entry gains ``why`` (a list of "cause: detail"); and the counts per stage and cause."""
    names = frozenset(stages)
    per_stage: dict[str, list[list[tuple[recompute.Why, str]]]] = {}
    out = []
    for r in records:
        before = previous.get(r["file"])
        entries = dict(r.get("stages", {}))
        for stage, e in entries.items():
            if e.get("cached", True) or "key" not in e:
                continue
            if before is None:
                causes = recompute.explain(None, None, names)
            elif stage not in before:
                causes = [(recompute.Why.NEW_INPUT, f"{stage} did not run on it in the previous build")]
            else:
                old = before[stage]
                causes = recompute.explain(
                    _parts(cache, stage, old), _parts(cache, stage, e["key"]), names, same_key=old == e["key"]
                )
            entries[stage] = {**e, "why": [f"{c.value}: {d}" if d else c.value for c, d in causes]}
            per_stage.setdefault(stage, []).append(causes)
        out.append({**r, "stages": entries})
    return out, recompute.summarize(per_stage)
