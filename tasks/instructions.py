"""Tier 1 language: which template an instruction came from, and whether it is right for its task.

Pure functions over the task catalogue (``tasks/task_catalogue.py``): recover the template (and
slot values) an instruction came from, check an episode's instruction against its metadata, draw
a template deterministically per episode for the collection station, and measure how evenly a
dataset uses its templates.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Literal

from tasks.task_catalogue import SLOT_PATTERN, TaskCatalogue, TaskSpec
from tasks.validate_timing import CheckResult
from tasks.vocab import Check, Severity

#: Anything that looks like an unfilled placeholder in an instruction: ``{object}``, ``{ target }``, ``{}``.
_UNFILLED = re.compile(r"\{[^{}]*\}")
#: One slot value: one or more whitespace-separated words, as few words as possible.
_WORDS = r"\S+(?:\s+\S+)*?"
WARNING_PREFIX = "warning: "


@dataclass(frozen=True)
class TemplateMatch:
    """The template an instruction came from and the slot values recovered from it."""

    template_id: str
    slots: dict[str, str]


@dataclass(frozen=True)
class InstructionCheck:
    """The verdict on one episode's instruction.

    ``problems`` holds human-readable strings, each naming what is wrong and the fix. Strings
    starting with ``"warning: "`` do not make ``ok`` False (a free-form instruction is one).
    """

    ok: bool
    template_id: str | None
    template_source: Literal["metadata", "matched"] | None
    slots: dict[str, str] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def errors(self) -> list[str]:
        """The problems that make the instruction not ok."""
        return [p for p in self.problems if not p.startswith(WARNING_PREFIX)]

    @property
    def warnings(self) -> list[str]:
        """The problems that are only reported."""
        return [p for p in self.problems if p.startswith(WARNING_PREFIX)]


# --- matching --------------------------------------------------------------------------------


@lru_cache(maxsize=1024)
def template_regex(template: str) -> re.Pattern[str]:
    """The regex recognising sentences made from a template.

    Literal parts are escaped (runs of whitespace match any whitespace); each ``{slot}`` becomes a
    named non-greedy group of one or more words, and a repeated slot must repeat the same words.
    Case-insensitive; the pattern is meant for ``fullmatch`` on normalised text.

    Args:
        template: A template sentence.

    Returns:
        The compiled pattern.
    """
    parts, seen, pos = [], set(), 0
    for m in SLOT_PATTERN.finditer(template):
        parts.append(_literal_regex(template[pos : m.start()]))
        name = m.group(1)
        parts.append(f"(?P={name})" if name in seen else f"(?P<{name}>{_WORDS})")
        seen.add(name)
        pos = m.end()
    parts.append(_literal_regex(template[pos:]))
    return re.compile("".join(parts), re.IGNORECASE)


def _literal_regex(literal: str) -> str:
    """Escape a literal template part, letting any run of whitespace match any whitespace."""
    return "".join(r"\s+" if chunk.isspace() else re.escape(chunk) for chunk in re.split(r"(\s+)", literal) if chunk)


def _literal_length(template: str) -> int:
    """Characters of a template outside its placeholders."""
    return len(SLOT_PATTERN.sub("", template))


def _normalise(text: str) -> str:
    """Strip surrounding whitespace and one trailing period (matching only; the text is kept)."""
    text = text.strip()
    return text[:-1].rstrip() if text.endswith(".") else text


def _match_one(template: str, text: str) -> dict[str, str] | None:
    """Slot values when ``text`` was made from ``template``, else None."""
    m = template_regex(template).fullmatch(_normalise(text))
    return None if m is None else m.groupdict()


def match_template(task: TaskSpec, text: str) -> TemplateMatch | None:
    """Identify which of a task's templates an instruction came from and recover its slot values.

    Matching is case-insensitive and ignores surrounding whitespace and a trailing period. Slot
    values are returned as written in the text. When several templates match, the one with the
    most literal characters wins (then the first in catalogue order).

    Args:
        task: The task whose templates to try.
        text: The instruction.

    Returns:
        The match, or None when the text fits none of the templates.
    """
    best: tuple[int, TemplateMatch] | None = None
    for tid, template in task.templates.items():
        slots = _match_one(template, text)
        score = _literal_length(template)
        if slots is not None and (best is None or score > best[0]):
            best = (score, TemplateMatch(template_id=tid, slots=slots))
    return None if best is None else best[1]


# --- checking --------------------------------------------------------------------------------


def _same_value(a: str, b: str) -> bool:
    """Slot values agree ignoring case and whitespace differences."""
    return " ".join(a.split()).casefold() == " ".join(b.split()).casefold()


def _filled(slots: dict[str, str]) -> dict[str, str]:
    """Drop slot values that are themselves unfilled placeholders (reported once, elsewhere)."""
    return {k: v for k, v in slots.items() if not _UNFILLED.search(v)}


def _metadata_template(task: TaskSpec, text: str, tid: Any) -> tuple[str | None, dict[str, str] | None, list[str]]:
    """Check metadata's template id: (valid id or None, slots if the text matches it, problems)."""
    if not isinstance(tid, str) or tid not in task.templates:
        known = ", ".join(task.templates)
        return None, None, [f"metadata template_id {tid!r} is not a template of task '{task.id}' ({known}); fix it"]
    slots = _match_one(task.templates[tid], text)
    if slots is not None:
        return tid, slots, []
    other = match_template(task, text)
    hint = f" (it matches '{other.template_id}')" if other else ""
    problem = (
        f"text does not match metadata template '{tid}' (\"{task.templates[tid]}\"){hint}; "
        "fix the text or the metadata template_id"
    )
    return tid, None, [problem]


def _slot_problems(recovered: dict[str, str], claimed: Any) -> list[str]:
    """Metadata ``slots`` that disagree with the slots recovered from the text."""
    if claimed is None:
        return []
    if not isinstance(claimed, dict):
        return [f"metadata slots must be a mapping of slot name to value, got {type(claimed).__name__}; fix it"]
    return [
        f"slot '{name}': metadata says {claimed[name]!r} but the text says {value!r}; fix whichever is wrong"
        for name, value in recovered.items()
        if name in claimed and not _same_value(str(claimed[name]), value)
    ]


def _resolve_template(
    task: TaskSpec, text: str, claimed: Any
) -> tuple[str | None, Literal["metadata", "matched"] | None, dict[str, str] | None, list[str]]:
    """(template id, its source, slots recovered from the text, problems) for one instruction."""
    tid, slots, problems = (None, None, []) if claimed is None else _metadata_template(task, text, claimed)
    source: Literal["metadata", "matched"] | None = "metadata" if tid else None
    if slots is not None:
        return tid, source, slots, problems
    match = match_template(task, text)
    if match is None:
        if tid is None:  # a valid metadata template that the text misses is already an error
            problems.append(
                f"{WARNING_PREFIX}text matches none of task '{task.id}'s templates; allowed as free-form, "
                "but record it from a template if it was meant to be one"
            )
        return tid, source, None, problems
    if tid is None:
        return match.template_id, "matched", match.slots, problems
    return tid, source, match.slots, problems


def check_instruction(task: TaskSpec, text: str, metadata: dict[str, Any]) -> InstructionCheck:
    """Check one episode's instruction against its task and its metadata (the text is never modified).

    Errors: empty text on a task that needs language; unfilled placeholders; a metadata
    ``template_id`` that is not a template of the task, or that the text does not match; metadata
    ``slots`` disagreeing with the text. Text matching no template is only a warning: free-form
    instructions are allowed (operators may paraphrase), but they are reported so the share of
    templated language stays visible. Empty text on a task without ``needs_language`` is fine and
    nothing else is checked.

    Args:
        task: The episode's task.
        text: The instruction as recorded.
        metadata: The episode's language metadata; ``template_id`` and ``slots`` are used when present.

    Returns:
        The verdict; ``template_id`` comes from metadata when it names a template of the task
        (``template_source="metadata"``), else from matching (``"matched"``), else None.
    """
    if not text.strip():
        if not task.needs_language:
            return InstructionCheck(ok=True, template_id=None, template_source=None)
        problem = f"empty instruction, but task '{task.id}' needs language; record one from its templates"
        return InstructionCheck(ok=False, template_id=None, template_source=None, problems=[problem])
    problems = []
    unfilled = _UNFILLED.findall(text)
    if unfilled:
        problems.append(f"unfilled placeholder(s) {unfilled} in the text; fill them with the episode's slot values")
    tid, source, slots, found = _resolve_template(task, text, metadata.get("template_id"))
    problems += found
    slots = _filled(slots or {})
    problems += _slot_problems(slots, metadata.get("slots"))
    ok = all(p.startswith(WARNING_PREFIX) for p in problems)
    return InstructionCheck(ok=ok, template_id=tid, template_source=source, slots=slots, problems=problems)


# --- drawing and balance ---------------------------------------------------------------------


def draw_template(task: TaskSpec, episode_id: str, seed: int) -> str:
    """Draw a template id for an episode, uniform over the task's templates.

    Deterministic in ``(episode_id, seed)`` (sha256 of ``f"{seed}:{episode_id}"``), so a
    collection station gets the same draw every time it asks.

    Args:
        task: The episode's task.
        episode_id: The episode id.
        seed: The collection campaign's seed.

    Returns:
        A template id of the task.
    """
    digest = hashlib.sha256(f"{seed}:{episode_id}".encode()).digest()
    ids = list(task.templates)
    return ids[int.from_bytes(digest[:8], "big") % len(ids)]


def _skewed(share: float, expected: float, n: int) -> bool:
    """Share deviates from expected by more than max(0.1, two binomial standard errors)."""
    return abs(share - expected) > max(0.1, 2.0 * math.sqrt(expected * (1.0 - expected) / n))


def template_shares(
    assignments: list[tuple[str, str]], catalogue: TaskCatalogue
) -> dict[str, dict[str, dict[str, Any]]]:
    """How evenly each task's episodes use its templates.

    Args:
        assignments: ``(task_id, template_id)`` per episode.
        catalogue: The task catalogue.

    Returns:
        ``{task_id: {template_id: {"count", "share", "expected", "skewed"}}}`` for every task with at
        least one episode, in catalogue order, every template of the task included (count 0 when
        unused). ``share`` is of the task's episodes, ``expected`` is 1 / number of templates, and
        ``skewed`` is True when ``|share - expected| > max(0.1, 2 * sqrt(p (1 - p) / n))``.

    Raises:
        ValueError: For an unknown task id or a template id not of that task.
    """
    counts = Counter(assignments)
    per_task = Counter(task_id for task_id, _ in assignments)
    for task_id, tid in counts:
        if task_id not in catalogue.ids or tid not in catalogue.task(task_id).templates:
            raise ValueError(f"assignment ({task_id!r}, {tid!r}) names no template of the catalogue; fix the episode")
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for task in catalogue.tasks:
        n = per_task[task.id]
        if n == 0:
            continue
        expected = 1.0 / len(task.templates)
        out[task.id] = {}
        for tid in task.templates:
            share = counts[(task.id, tid)] / n
            row = {"count": counts[(task.id, tid)], "share": share, "expected": expected}
            out[task.id][tid] = row | {"skewed": _skewed(share, expected, n)}
    return out


# --- the build's Tier 1 check -------------------------------------------------------------------


def instruction_result(catalogue: TaskCatalogue, text: str, metadata: dict[str, Any]) -> dict[str, Any]:
    """The ``instruction`` check of one episode, JSON-able for the stage record.

    An error-level problem fails the check (it flags the episode for review: an unfilled template
    or an empty instruction is a collection bug to fix, not a reason to lose the episode); warnings
    (free-form text, a task missing from the catalogue) go to the report.

    Returns:
        ``{"check": CheckResult json (value: number of errors, threshold 0), "task_id", "template_id",
        "template_source", "slots", "warnings"}``.
    """
    task_id = metadata.get("task_id")
    out: dict[str, Any] = {"task_id": task_id, "template_id": None, "template_source": None, "slots": {}}
    if task_id not in catalogue.ids:
        why = f"task '{task_id}' is not in the task catalogue (conf/language/tasks.yaml); add it to check instructions"
        check = CheckResult(Check.INSTRUCTION, True, None, 0.0, Severity.FLAG, f"not checked: {why}")
        return {**out, "check": check.to_json(), "warnings": [f"instruction: {why}"]}
    res = check_instruction(catalogue.task(task_id), text, metadata)
    errors = res.errors
    if errors:
        detail = "; ".join(errors)
    elif res.template_id:
        detail = f"template {res.template_id} ({res.template_source}), slots {res.slots}"
    else:
        detail = "no template matched (free-form instruction)" if text.strip() else "no instruction (not needed)"
    check = CheckResult(Check.INSTRUCTION, not errors, float(len(errors)), 0.0, Severity.FLAG, detail)
    return {
        **out,
        "template_id": res.template_id,
        "template_source": res.template_source,
        "slots": res.slots,
        "check": check.to_json(),
        "warnings": [f"instruction: {w.removeprefix(WARNING_PREFIX)}" for w in res.warnings],
    }
