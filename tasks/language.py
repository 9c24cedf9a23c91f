"""The language stage of one episode: Tier 2 narration and Tier 3 caption per control step, with sources.

Annotation times count in seconds from the metadata's ``recorded_at`` (contract 1.3); control
steps are host ns, so each step's time is ``(t_ns - recorded_at_ns) / 1e9``. The output is the
``language`` group of the processed episode (strings are UTF-8, one per step, ``""`` where none,
with a mask) and a JSON-able summary for the report. No annotation at all is not an error.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import yaml

from tasks.annotations import AnnotationFile
from tasks.captions import caption_per_step
from tasks.instructions import template_shares
from tasks.narration import merge_narrations, motion_offsets, narration_per_step
from tasks.relevance import relevance_per_step
from tasks.vocab import NS_PER_S

STAGE_VERSION = 1
STR = h5py.string_dtype()


@dataclass(frozen=True)
class LanguageSettings:
    """``conf/language/vocabulary.yaml``: the narration vocabulary and the merge limits."""

    narrations: tuple[str, ...]
    max_boundary_disagreement_s: float
    min_text_agreement: float
    caption_min_confidence: float


def load_settings(path: Path) -> LanguageSettings:
    """Read the vocabulary file; a ValueError names the file and the missing key."""
    data = yaml.safe_load(path.read_text()) or {}
    try:
        return LanguageSettings(
            narrations=tuple(str(s) for s in data["narrations"]),
            max_boundary_disagreement_s=float(data["max_boundary_disagreement_s"]),
            min_text_agreement=float(data["min_text_agreement"]),
            caption_min_confidence=float(data["caption_min_confidence"]),
        )
    except KeyError as exc:
        raise ValueError(f"{path}: missing key {exc}; see conf/language/vocabulary.yaml in the project") from None


def recorded_at_ns(recorded_at: str) -> int:
    """The metadata's ISO-8601 ``recorded_at`` as integer host ns (microsecond precision)."""
    dt = datetime.fromisoformat(str(recorded_at).replace("Z", "+00:00"))
    dt = dt if dt.tzinfo else dt.replace(tzinfo=UTC)
    delta = dt - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * NS_PER_S + delta.microseconds * 1_000


def language_per_step(
    timestamps_ns: np.ndarray,
    recorded_at: str,
    narrations: AnnotationFile,
    captions: AnnotationFile,
    settings: LanguageSettings,
    *,
    grasp_close_ns: np.ndarray | None = None,
    grasp_open_ns: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Merge the episode's narrations and captions onto its control steps.

    Args:
        timestamps_ns: (T,) int64 control step times, host ns.
        recorded_at: The metadata's ``recorded_at``.
        narrations: The episode's Tier 2 file as read.
        captions: The episode's Tier 3 file as read.
        settings: Vocabulary and limits.
        grasp_close_ns: (K,) grasp events from the kinematics stage (for the narration-motion offset).
        grasp_open_ns: (L,) release events.

    Returns:
        ``(arrays, summary)``: arrays ``narration``, ``narration_segment``, ``narration_sources``,
        ``narration_mask``, ``caption``, ``caption_age_s``, ``caption_model``, ``caption_confidence``,
        ``caption_mask``, ``relevance`` (all (T,)); the summary holds the merge's agreement,
        vocabulary and problems, the caption counts, the motion offsets and ``warnings``.
    """
    t0 = recorded_at_ns(recorded_at)
    step_s = (np.asarray(timestamps_ns, dtype=np.int64) - t0).astype(np.float64) / NS_PER_S  # (T,)
    duration = float(step_s[-1]) if step_s.size else 0.0
    merged = merge_narrations(narrations.records, duration, settings.narrations, source=narrations.path or "narrations")
    nar = narration_per_step(merged.segments, step_s)
    cap, cap_summary = caption_per_step(captions.records, step_s, settings.caption_min_confidence)
    rel = relevance_per_step(nar.text, cap.text)

    def seconds(ns: np.ndarray | None) -> np.ndarray:
        return np.zeros(0) if ns is None else (np.asarray(ns, dtype=np.int64) - t0).astype(np.float64) / NS_PER_S

    offsets = motion_offsets(merged.segments, seconds(grasp_close_ns), seconds(grasp_open_ns))
    warnings = [*narrations.problems, *captions.problems]
    if (
        merged.boundary_disagreement_s is not None
        and merged.boundary_disagreement_s > settings.max_boundary_disagreement_s
    ):
        warnings.append(
            f"narrations: annotators' boundaries disagree by {merged.boundary_disagreement_s:.2f} s on average "
            f"(limit {settings.max_boundary_disagreement_s:g} s)"
        )
    if merged.text_agreement is not None and merged.text_agreement < settings.min_text_agreement:
        warnings.append(
            f"narrations: annotators' texts agree {merged.text_agreement:.2f} (limit {settings.min_text_agreement:g}): "
            "they narrate in different words"
        )
    arrays = {
        "narration": nar.text.astype(STR),
        "narration_segment": nar.segment,
        "narration_sources": nar.sources.astype(STR),
        "narration_mask": nar.mask,
        "caption": cap.text.astype(STR),
        "caption_age_s": cap.age_s,
        "caption_model": cap.model.astype(STR),
        "caption_confidence": cap.confidence,
        "caption_mask": cap.mask,
        "relevance": rel,
    }
    summary = {
        "narrations": {**merged.summary(), "file": narrations.path},
        "captions": {**cap_summary, "file": captions.path},
        "motion": offsets,
        "relevance_mean": float(np.nanmean(rel)) if np.isfinite(rel).any() else None,
        "warnings": warnings,
    }
    return arrays, summary


def dataset_summary(records: list[dict[str, Any]], catalogue: Any) -> tuple[dict[str, Any], list[str]]:
    """The dataset's language at a glance, and notes for the report (skewed templates).

    Args:
        records: Every episode's build record (rejected ones are left out).
        catalogue: The task catalogue (``tasks.task_catalogue.TaskCatalogue``).

    Returns:
        ``({"episodes", "with_instruction", "with_narrations", "with_captions", "multi_annotator",
        "low_agreement", "out_of_vocabulary", "template_shares"}, notes)``.
    """
    kept = [r for r in records if r.get("status") != "rejected" and "language" in r]
    pairs = []
    for r in kept:
        found = r["language"]["instruction"]
        if found.get("task_id") in catalogue.ids and found.get("template_id"):
            pairs.append((found["task_id"], found["template_id"]))
    shares = template_shares(pairs, catalogue)
    notes = [
        f"language: template {tid} of task {task} is used in {v['share']:.0%} of its "
        f"{sum(x['count'] for x in per.values())} episodes (expected {v['expected']:.0%}): the instructions are skewed"
        for task, per in shares.items()
        for tid, v in per.items()
        if v["skewed"]
    ]
    oov: dict[str, int] = {}
    for r in kept:
        for text in r["language"]["narrations"]["out_of_vocabulary"]:
            oov[text] = oov.get(text, 0) + 1
    summary = {
        "episodes": len(kept),
        "with_instruction": sum(bool(r.get("language_instruction", "").strip()) for r in kept),
        "with_narrations": sum(r["language"]["narrations"]["segments"] > 0 for r in kept),
        "with_captions": sum(r["language"]["captions"]["steps_covered"] > 0 for r in kept),
        "multi_annotator": sum(len(r["language"]["narrations"]["annotators"]) > 1 for r in kept),
        "low_agreement": sorted(
            r["episode_id"]
            for r in kept
            if any(w.startswith("narrations: annotators'") for w in r["language"]["warnings"])
        ),
        "out_of_vocabulary": dict(sorted(oov.items(), key=lambda kv: (-kv[1], kv[0]))),
        "template_shares": shares,
    }
    return summary, notes
