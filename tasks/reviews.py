"""Reviewer decisions (``<raw_root>/reviews.jsonl``, contract 1.3) and applying them to a build.

A flagged episode is exported only once a reviewer accepts it; a reject removes any episode
for good. Decisions act at the dataset level, so applying one recomputes nothing else.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasks.vocab import ID_PATTERN, Check, Severity, Status

DECISIONS = ("accept", "reject")


@dataclass(frozen=True)
class Reviews:
    """The last decision per episode, and every line that could not be used (file:line: why)."""

    decisions: dict[str, dict[str, Any]]
    problems: tuple[str, ...]


def parse_reviews(path: Path) -> Reviews:
    """Read reviews.jsonl; a broken line is reported with its number, never fatal. Later lines win."""
    if not path.is_file():
        return Reviews({}, ())
    decisions: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as exc:
            problems.append(f"{path}:{n}: not JSON ({exc.msg}); fix or delete the line")
            continue
        eid = d.get("episode_id") if isinstance(d, dict) else None
        if not isinstance(eid, str) or not ID_PATTERN.match(eid):
            problems.append(f"{path}:{n}: 'episode_id' missing or invalid")
            continue
        if d.get("decision") not in DECISIONS:
            problems.append(f"{path}:{n}: 'decision' must be one of {list(DECISIONS)}, got {d.get('decision')!r}")
            continue
        decisions[eid] = {
            "decision": d["decision"],
            "reviewer": str(d.get("reviewer", "")),
            "note": str(d.get("note", "")),
        }
    return Reviews(decisions, tuple(problems))


def apply_reviews(records: list[dict[str, Any]], reviews: Reviews) -> list[dict[str, Any]]:
    """New records with decisions applied: accepted flagged episodes become exportable, rejects are rejected."""
    out = []
    for r in records:
        d = reviews.decisions.get(r.get("episode_id") or "")
        if d is None:
            out.append(r)
            continue
        r = {**r, "review": d}
        if d["decision"] == "reject":
            detail = f"rejected by reviewer {d['reviewer'] or '?'}: {d['note']}".rstrip(": ")
            entry = {
                "passed": False,
                "value": None,
                "threshold": None,
                "severity": Severity.REJECT.value,
                "detail": detail,
            }
            r = {
                **r,
                "status": Status.REJECTED.value,
                "checks": {**r["checks"], Check.REVIEW.value: entry},
                "reasons": [*r["reasons"], f"{Check.REVIEW.value}: {detail}"],
            }
        out.append(r)
    return out


def exportable(rec: dict[str, Any]) -> bool:
    """Ok episodes, and flagged ones a reviewer accepted."""
    accepted = rec.get("review", {}).get("decision") == "accept"
    return rec["status"] == Status.OK.value or (rec["status"] == Status.FLAGGED.value and accepted)


def review_line(episode_id: str, decision: str) -> str:
    """The exact line a reviewer appends to reviews.jsonl."""
    return json.dumps({"episode_id": episode_id, "decision": decision, "reviewer": "<you>", "note": "<why>"})
