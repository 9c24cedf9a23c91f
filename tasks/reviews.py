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


class ReviewsError(RuntimeError):
    """reviews.jsonl exists but cannot be read: the build stops before it publishes anything.

    Going on without the decisions would export episodes a reviewer rejected; a broken *line* only
    costs that line's decision, and is reported.
    """


@dataclass(frozen=True)
class Reviews:
    """The last decision per episode, and every line that could not be used (file:line: why)."""

    decisions: dict[str, dict[str, Any]]
    problems: tuple[str, ...]


def parse_reviews(path: Path) -> Reviews:
    """Read reviews.jsonl; a broken line is reported (file:line, the fix) and skipped, never fatal. Later lines win.

    The problems go into the report's notes; every other line's decision still applies.

    Raises:
        ReviewsError: the file is there but cannot be read at all.
    """
    if not path.is_file():
        return Reviews({}, ())
    try:
        text = path.read_bytes().decode("utf-8-sig", errors="replace")
    except OSError as exc:
        raise ReviewsError(
            f"{path}: cannot read ({exc.strerror}); fix its permissions, or move it away to build without decisions"
        ) from exc
    decisions: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    for n, line in enumerate(text.split("\n"), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as exc:
            problems.append(f"{path}:{n}: not JSON ({exc.msg}); fix or delete the line")
            continue
        except RecursionError:
            problems.append(f"{path}:{n}: not JSON (nested too deeply); fix or delete the line")
            continue
        eid = d.get("episode_id") if isinstance(d, dict) else None
        if not isinstance(eid, str) or not ID_PATTERN.match(eid):
            problems.append(
                f"{path}:{n}: 'episode_id' missing or invalid; a line looks like {review_line('<id>', 'accept')}"
            )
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
