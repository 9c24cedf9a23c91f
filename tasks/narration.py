"""Tier 2: one consensus segmentation from one or more annotators' narrations, on the control timeline.

Each annotator's segments are checked on their own (ordering, overlaps, gaps, segments outside
the episode, coverage). With several annotators, every other annotator's sequence is aligned to a
reference one by dynamic programming (order kept; a pair scores by temporal overlap and by how
alike the texts are; a segment may stay unpaired), and each consensus segment takes the median
start and end of its paired segments and the reference's text. Agreement is the mean boundary
disagreement in seconds and the mean text similarity of the paired segments (an unpaired
reference segment counts 0): annotators who say the same thing in other words agree in time
but not in text, and the report warns about it.
Narrations outside the standard vocabulary are reported, never dropped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from tasks.annotations import Narration
from tasks.instructions import template_regex
from tasks.relevance import lexical_similarity

#: Gaps and overlaps shorter than this between consecutive segments are annotation jitter, not problems.
BOUNDARY_TOLERANCE_S = 0.05


@dataclass(frozen=True)
class Segment:
    """A consensus segment: times in seconds from ``recorded_at``, the text, who said it."""

    start_s: float
    end_s: float
    text: str
    annotators: tuple[str, ...]


@dataclass(frozen=True)
class NarrationResult:
    """The merged Tier 2 of one episode and what was noticed on the way."""

    segments: tuple[Segment, ...]
    annotators: tuple[str, ...]
    reference: str | None
    boundary_disagreement_s: float | None  # mean |annotator boundary - consensus boundary| over paired segments
    text_agreement: float | None  # mean text similarity of paired segments (unpaired reference segments: 0)
    coverage: float  # share of the episode span the consensus covers
    out_of_vocabulary: tuple[str, ...]
    problems: tuple[str, ...] = field(default_factory=tuple)

    def summary(self) -> dict:
        """JSON-able record for the report."""
        return {
            "annotators": list(self.annotators),
            "reference": self.reference,
            "segments": len(self.segments),
            "boundary_disagreement_s": self.boundary_disagreement_s,
            "text_agreement": self.text_agreement,
            "coverage": self.coverage,
            "out_of_vocabulary": list(self.out_of_vocabulary),
            "problems": list(self.problems),
        }


def in_vocabulary(text: str, vocabulary: Sequence[str]) -> bool:
    """Whether a narration is one of the vocabulary's sentences with its slots filled (case-insensitive)."""
    t = text.strip().removesuffix(".").strip()
    return any(template_regex(v).fullmatch(t) for v in vocabulary)


def check_annotator(segments: Sequence[Narration], duration_s: float, source: str) -> tuple[list[Narration], list[str]]:
    """One annotator's segments, sorted, with segments outside the episode clipped; the problems noticed.

    Args:
        segments: That annotator's narrations, in file order.
        duration_s: Episode length in seconds from ``recorded_at`` (the last control step).
        source: The file, for messages.

    Returns:
        The usable segments (start < end after clipping to [0, duration]), sorted by start, and messages
        for: segments out of order in the file, with start >= end, past the episode's end or before its
        start, overlapping the next one, and gaps between consecutive segments.
    """
    problems: list[str] = []
    who = segments[0].annotator_id if segments else "?"
    starts = [s.start_s for s in segments]
    if starts != sorted(starts):
        problems.append(f"{source}: {who}'s segments are not in time order in the file (sorted here)")
    kept: list[Narration] = []
    for s in sorted(segments, key=lambda n: (n.start_s, n.end_s)):
        if s.end_s <= s.start_s:
            problems.append(f"{source}:{s.line}: {who}: end_s {s.end_s} is not after start_s {s.start_s}; dropped")
            continue
        start, end = max(s.start_s, 0.0), min(s.end_s, duration_s)
        if s.end_s > duration_s + BOUNDARY_TOLERANCE_S or s.start_s < -BOUNDARY_TOLERANCE_S:
            problems.append(
                f"{source}:{s.line}: {who}: [{s.start_s:g}, {s.end_s:g}] s reaches outside the episode "
                f"[0, {duration_s:.3f}] s; clipped"
            )
        if end <= start:
            problems.append(f"{source}:{s.line}: {who}: nothing of the segment is inside the episode; dropped")
            continue
        kept.append(Narration(s.annotator_id, start, end, s.text, s.line))
    for a, b in zip(kept, kept[1:], strict=False):
        if a.end_s > b.start_s + BOUNDARY_TOLERANCE_S:
            problems.append(
                f"{source}:{a.line}: {who}: overlaps the next segment by {a.end_s - b.start_s:.3f} s "
                f"('{a.text}' until {a.end_s:g} s, '{b.text}' from {b.start_s:g} s)"
            )
        elif b.start_s - a.end_s > BOUNDARY_TOLERANCE_S:
            problems.append(f"{source}:{b.line}: {who}: a {b.start_s - a.end_s:.3f} s gap before '{b.text}'")
    return kept, problems


def _iou(a: Narration, b: Narration) -> float:
    inter = min(a.end_s, b.end_s) - max(a.start_s, b.start_s)
    union = max(a.end_s, b.end_s) - min(a.start_s, b.start_s)
    return max(inter, 0.0) / union if union > 0 else 0.0


def align_sequences(
    ref: Sequence[Narration], other: Sequence[Narration], similarity: Callable[[str, str], float] = lexical_similarity
) -> list[tuple[int, int]]:
    """Order-preserving pairing of two annotators' segments (Needleman-Wunsch, no gap cost).

    A pair scores ``IoU + 0.5 * text similarity`` and is only allowed when the two overlap in time
    or their texts are alike; the pairing with the highest total wins.

    Returns:
        ``(i, j)`` index pairs into ``ref`` and ``other``, increasing in both.
    """
    n, m = len(ref), len(other)
    score = np.zeros((n + 1, m + 1))  # (n+1, m+1) best total of the prefixes
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            a, b = ref[i - 1], other[j - 1]
            iou, sim = _iou(a, b), similarity(a.text, b.text)
            pair = iou + 0.5 * sim if (iou > 0 or sim >= 0.5) else -np.inf
            score[i, j] = max(score[i - 1, j], score[i, j - 1], score[i - 1, j - 1] + pair)
    pairs: list[tuple[int, int]] = []
    i, j = n, m
    while i > 0 and j > 0:
        if score[i, j] == score[i - 1, j]:
            i -= 1
        elif score[i, j] == score[i, j - 1]:
            j -= 1
        else:
            pairs.append((i - 1, j - 1))
            i, j = i - 1, j - 1
    return pairs[::-1]


def merge_narrations(
    narrations: Sequence[Narration],
    duration_s: float,
    vocabulary: Sequence[str],
    *,
    source: str = "narrations",
    similarity: Callable[[str, str], float] = lexical_similarity,
) -> NarrationResult:
    """The consensus segmentation of one episode's narrations.

    The reference annotator is the one with the most in-vocabulary segments (then the most segments,
    then the smallest id). Each of its segments becomes a consensus segment with the median start
    and end over the annotators paired to it (``align_sequences``); unpaired segments of the others
    are reported. With one annotator the consensus is that annotator's segmentation.

    Args:
        narrations: Every annotator's segments of the episode.
        duration_s: Episode length in seconds from ``recorded_at``.
        vocabulary: The standard narration sentences with ``{slot}`` placeholders.
        source: The file, for messages.
        similarity: Text similarity in [0, 1] used to pair segments.
    """
    by: dict[str, list[Narration]] = {}
    for s in narrations:
        by.setdefault(s.annotator_id, []).append(s)
    problems: list[str] = []
    clean: dict[str, list[Narration]] = {}
    for who in sorted(by):
        clean[who], issues = check_annotator(by[who], duration_s, source)
        problems.extend(issues)
    clean = {w: s for w, s in clean.items() if s}
    oov = sorted({s.text for segs in clean.values() for s in segs if not in_vocabulary(s.text, vocabulary)})
    if not clean:
        return NarrationResult((), tuple(sorted(by)), None, None, None, 0.0, tuple(oov), tuple(problems))

    def rank(who: str) -> tuple[int, int, str]:
        segs = clean[who]
        return (-sum(in_vocabulary(s.text, vocabulary) for s in segs), -len(segs), who)

    reference = min(clean, key=rank)
    ref = clean[reference]
    others = [w for w in sorted(clean) if w != reference]
    paired: list[dict[str, Narration]] = [{reference: s} for s in ref]
    for who in others:
        pairs = align_sequences(ref, clean[who], similarity)
        for i, j in pairs:
            paired[i][who] = clean[who][j]
        lone = sorted(set(range(len(clean[who]))) - {j for _, j in pairs})
        for j in lone:
            s = clean[who][j]
            problems.append(f"{source}:{s.line}: {who}'s '{s.text}' matches no segment of {reference}")
    segments, diffs = [], []
    for group in paired:
        start = float(np.median([s.start_s for s in group.values()]))
        end = float(np.median([s.end_s for s in group.values()]))
        diffs.extend(abs(s.start_s - start) for s in group.values())
        diffs.extend(abs(s.end_s - end) for s in group.values())
        segments.append(Segment(start, end, group[reference].text, tuple(sorted(group))))
    segments = _untangle(segments)
    covered = sum(s.end_s - s.start_s for s in segments)
    text_agreement = None
    disagreement = None
    if others:
        # each reference segment against each other annotator: the paired text's similarity, 0 when unpaired
        sims = [similarity(g[reference].text, g[w].text) if w in g else 0.0 for g in paired for w in others]
        text_agreement = float(np.mean(sims))
        disagreement = float(np.mean(diffs))
    return NarrationResult(
        tuple(segments),
        tuple(sorted(by)),
        reference,
        disagreement,
        text_agreement,
        min(1.0, covered / duration_s) if duration_s > 0 else 0.0,
        tuple(oov),
        tuple(problems),
    )


def _untangle(segments: list[Segment]) -> list[Segment]:
    """Consecutive consensus segments that overlap meet halfway instead (medians can cross)."""
    out = list(segments)
    for k in range(len(out) - 1):
        a, b = out[k], out[k + 1]
        if a.end_s > b.start_s:
            mid = 0.5 * (a.end_s + b.start_s)
            out[k] = Segment(a.start_s, max(mid, a.start_s), a.text, a.annotators)
            out[k + 1] = Segment(min(mid, b.end_s), b.end_s, b.text, b.annotators)
    return [s for s in out if s.end_s > s.start_s]


@dataclass(frozen=True)
class StepNarration:
    """Tier 2 per control step."""

    text: np.ndarray  # (T,) object array of str, "" where no segment covers the step
    segment: np.ndarray  # (T,) int64 consensus segment index, -1 = none
    sources: np.ndarray  # (T,) object array of str: the annotators, comma-joined
    mask: np.ndarray  # (T,) bool: a segment covers the step


def narration_per_step(segments: Sequence[Segment], step_s: np.ndarray) -> StepNarration:
    """Which consensus segment covers each step (``start <= t < end``; the last one also at its end).

    Args:
        segments: Consensus segments, in time order, not overlapping.
        step_s: (T,) step times in seconds from ``recorded_at``.
    """
    step_s = np.asarray(step_s, dtype=np.float64)  # (T,)
    idx = np.full(step_s.shape[0], -1, dtype=np.int64)  # (T,)
    for k, s in enumerate(segments):
        last = k == len(segments) - 1
        inside = (step_s >= s.start_s) & ((step_s <= s.end_s) if last else (step_s < s.end_s))
        idx[inside & (idx < 0)] = k
    text = np.array([segments[i].text if i >= 0 else "" for i in idx], dtype=object)  # (T,)
    sources = np.array([",".join(segments[i].annotators) if i >= 0 else "" for i in idx], dtype=object)
    return StepNarration(text, idx, sources, idx >= 0)


#: Narrations that name taking hold of, and letting go of, the object.
GRASP_WORDS = ("close gripper", "grasp", "grab", "pick up")
RELEASE_WORDS = ("open gripper", "release", "let go", "drop")


def motion_offsets(segments: Sequence[Segment], close_s: np.ndarray, open_s: np.ndarray) -> dict:
    """How far narrations of grasping / releasing sit from the grasp events the kinematics found.

    Each segment whose text names a grasp (``GRASP_WORDS``) is paired with the nearest close event,
    a release (``RELEASE_WORDS``) with the nearest open event; the offset is segment start minus event
    time. A large median offset means a narration shifted in time or attached to the wrong episode.

    Args:
        segments: Consensus segments.
        close_s: (K,) grasp (close) event times in seconds from ``recorded_at``.
        open_s: (L,) release (open) event times, same clock.

    Returns:
        ``{"grasp_offsets_s": [...], "release_offsets_s": [...], "median_offset_s": float | None}``.
    """
    out: dict[str, list[float]] = {"grasp_offsets_s": [], "release_offsets_s": []}
    for s in segments:
        low = s.text.lower()
        for words, events, key in (
            (GRASP_WORDS, close_s, "grasp_offsets_s"),
            (RELEASE_WORDS, open_s, "release_offsets_s"),
        ):
            if len(events) and any(w in low for w in words):
                nearest = float(events[int(np.argmin(np.abs(np.asarray(events) - s.start_s)))])
                out[key].append(round(s.start_s - nearest, 6))
    both = out["grasp_offsets_s"] + out["release_offsets_s"]
    return {**out, "median_offset_s": float(np.median(both)) if both else None}
