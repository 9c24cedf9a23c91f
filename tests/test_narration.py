"""Tier 2 / Tier 3 merging on hand-written annotation files with known right answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from tasks.annotations import Narration, read_captions, read_narrations
from tasks.captions import caption_per_step
from tasks.narration import (
    align_sequences,
    merge_narrations,
    motion_offsets,
    narration_per_step,
)
from tasks.paths import CONF_ROOT
from tasks.relevance import content_words, lexical_similarity, relevance_per_step

VOCAB = yaml.safe_load((CONF_ROOT / "language" / "vocabulary.yaml").read_text())["narrations"]


def write_jsonl(path: Path, rows: list) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in rows) + "\n")
    return path


def seg(who: str, a: float, b: float, text: str) -> dict:
    return {"annotator_id": who, "start_s": a, "end_s": b, "text": text}


PHASES = [
    "reach toward the red block",
    "close gripper on red block",
    "lift red block to height",
    "transport red block toward blue coaster",
    "lower red block onto blue coaster",
    "open gripper",
]
BOUNDS = [0.5, 2.0, 2.6, 3.4, 4.8, 5.6, 6.2]


def test_two_annotators_with_shifted_boundaries_take_the_median(tmp_path: Path):
    rows = [seg("ann-a", BOUNDS[i], BOUNDS[i + 1], t) for i, t in enumerate(PHASES)]
    rows += [seg("ann-b", BOUNDS[i] + 0.2, BOUNDS[i + 1] + 0.2, t) for i, t in enumerate(PHASES)]  # 0.2 s late
    f = read_narrations(write_jsonl(tmp_path / "n.jsonl", rows))
    res = merge_narrations(f.records, duration_s=7.0, vocabulary=VOCAB)
    assert res.annotators == ("ann-a", "ann-b") and res.reference == "ann-a"  # tie on everything: smallest id
    assert [s.text for s in res.segments] == PHASES
    assert [s.annotators for s in res.segments] == [("ann-a", "ann-b")] * 6
    # the median of two is their mean: every boundary 0.1 s after ann-a's
    np.testing.assert_allclose([s.start_s for s in res.segments], np.array(BOUNDS[:-1]) + 0.1)
    np.testing.assert_allclose([s.end_s for s in res.segments], np.array(BOUNDS[1:]) + 0.1)
    assert res.boundary_disagreement_s == pytest.approx(0.1)  # each annotator 0.1 s from the consensus
    assert res.text_agreement == 1.0 and res.out_of_vocabulary == () and res.problems == ()
    assert res.coverage == pytest.approx((6.3 - 0.6) / 7.0)


def test_annotators_in_different_words_are_paired_by_time():
    ref = [Narration("a", 0.0, 1.0, "reach toward the red block", 1), Narration("a", 1.0, 2.0, "open gripper", 2)]
    other = [Narration("b", 0.1, 1.1, "move to the block", 1), Narration("b", 1.1, 2.2, "let go", 2)]
    assert align_sequences(ref, other) == [(0, 0), (1, 1)]
    far = [Narration("b", 5.0, 6.0, "let go", 1)]  # no time overlap, unlike words: left unpaired
    assert align_sequences(ref, far) == []
    res = merge_narrations([*ref, *other], 2.5, VOCAB)
    assert res.reference == "a" and [s.annotators for s in res.segments] == [("a", "b"), ("a", "b")]
    # "reach toward the red block" vs "move to the block": {block} of {reach, red, block, move}; then 0 words shared
    assert res.text_agreement == pytest.approx((1 / 4 + 0.0) / 2)


def test_overlap_gap_past_the_end_and_unknown_verb_are_reported(tmp_path: Path):
    rows = [
        seg("ann-a", 0.5, 2.3, "reach toward the red block"),  # overlaps the next by 0.3 s
        seg("ann-a", 2.0, 2.6, "close gripper on red block"),
        seg("ann-a", 3.4, 4.8, "yeet red block toward blue coaster"),  # 0.8 s gap before it; unknown verb
        seg("ann-a", 4.8, 9.5, "open gripper"),  # past the 7 s episode
    ]
    path = write_jsonl(tmp_path / "n.jsonl", rows)
    res = merge_narrations(read_narrations(path).records, duration_s=7.0, vocabulary=VOCAB, source=str(path))
    assert res.out_of_vocabulary == ("yeet red block toward blue coaster",)
    assert [s.text for s in res.segments][2] == "yeet red block toward blue coaster"  # reported, not dropped
    assert res.segments[-1].end_s == 7.0  # clipped to the episode
    problems = "\n".join(res.problems)
    assert f"{path}:1: ann-a: overlaps the next segment by 0.300 s" in problems
    assert f"{path}:3: ann-a: a 0.800 s gap before 'yeet red block toward blue coaster'" in problems
    assert f"{path}:4: ann-a: [4.8, 9.5] s reaches outside the episode [0, 7.000] s; clipped" in problems
    assert res.text_agreement is None and res.boundary_disagreement_s is None  # one annotator
    # the overlapping consensus segments meet halfway
    assert res.segments[0].end_s == pytest.approx(2.15) and res.segments[1].start_s == pytest.approx(2.15)


def test_broken_lines_are_reported_with_line_numbers_and_the_rest_kept(tmp_path: Path):
    path = write_jsonl(
        tmp_path / "n.jsonl",
        [
            seg("ann-a", 0.0, 1.0, "open gripper"),
            "{broken",
            {"annotator_id": "ann-a", "start_s": 1.0},
            seg("ann-a", 2.0, 1.0, "x"),
        ],
    )
    f = read_narrations(path)
    assert len(f.records) == 2
    assert f.problems[0].startswith(f"{path}:2: not JSON (")
    assert f.problems[1].startswith(f"{path}:3: missing key 'end_s'; a line looks like")
    res = merge_narrations(f.records, 5.0, VOCAB, source=str(path))
    assert f"{path}:4: ann-a: end_s 1.0 is not after start_s 2.0; dropped" in res.problems


def test_a_line_that_is_not_utf8_costs_only_that_line(tmp_path: Path):
    path = tmp_path / "n.jsonl"
    good = [
        json.dumps(seg("ann-a", 0.0, 1.0, "open gripper")),
        json.dumps(seg("ann-a", 1.0, 2.0, "lift\u2028cup"), ensure_ascii=False),
    ]
    path.write_bytes(b"\xef\xbb\xbf" + good[0].encode() + b"\n\xff\xfe broken\n" + good[1].encode() + b"\r\n")
    f = read_narrations(path, "annotations/narrations/n.jsonl")
    assert [r.text for r in f.records] == ["open gripper", "lift\u2028cup"]  # BOM, CRLF and U+2028 are no problem
    assert [r.line for r in f.records] == [1, 3]
    assert f.problems == (
        "annotations/narrations/n.jsonl:2: not UTF-8 (invalid start byte at byte 0); rewrite the line as UTF-8",
    )
    assert f.path == str(path)


def test_no_annotations_give_empty_strings_with_a_false_mask(tmp_path: Path):
    f = read_narrations(tmp_path / "missing.jsonl")
    assert f.path is None and f.records == () and f.problems == ()
    res = merge_narrations(f.records, 5.0, VOCAB)
    step = narration_per_step(res.segments, np.arange(0.0, 5.0, 0.1))
    assert step.text.tolist() == [""] * 50 and not step.mask.any() and (step.segment == -1).all()
    cap, summary = caption_per_step(read_captions(tmp_path / "none.jsonl").records, np.arange(0.0, 5.0, 0.1), 0.5)
    assert cap.text.tolist() == [""] * 50 and not cap.mask.any() and np.isnan(cap.age_s).all()
    assert summary["captions"] == 0


def test_narration_per_step_boundaries():
    from tasks.narration import Segment

    segs = [Segment(0.5, 1.0, "a", ("x",)), Segment(1.0, 2.0, "b", ("x", "y"))]
    step = narration_per_step(segs, np.array([0.0, 0.5, 0.99, 1.0, 1.5, 2.0, 2.1]))
    assert step.text.tolist() == ["", "a", "a", "b", "b", "b", ""]
    assert step.segment.tolist() == [-1, 0, 0, 1, 1, 1, -1]
    assert step.sources.tolist() == ["", "x", "x", "x,y", "x,y", "x,y", ""]


def test_captions_low_confidence_skipped_and_age_counted(tmp_path: Path):
    path = write_jsonl(
        tmp_path / "c.jsonl",
        [
            {"model": "vlm", "t_s": 0.0, "text": "the arm waits", "confidence": 0.9},
            {"model": "vlm", "t_s": 1.0, "text": "the arm grabs a green block", "confidence": 0.3},  # below the floor
            {"model": "vlm2", "t_s": 2.0, "text": "the arm lifts the red block"},  # no confidence: kept
        ],
    )
    cap, summary = caption_per_step(read_captions(path).records, np.array([-0.5, 0.0, 0.5, 1.5, 2.0, 2.75]), 0.5)
    assert cap.text.tolist() == [
        "",
        "the arm waits",
        "the arm waits",
        "the arm waits",
        "the arm lifts the red block",
    ] * 1 + ["the arm lifts the red block"]
    np.testing.assert_allclose(cap.age_s, [np.nan, 0.0, 0.5, 1.5, 0.0, 0.75], equal_nan=True)
    assert cap.model.tolist() == ["", "vlm", "vlm", "vlm", "vlm2", "vlm2"]
    assert summary == {
        "captions": 3,
        "below_confidence": 1,
        "min_confidence": 0.5,
        "models": ["vlm", "vlm2"],
        "steps_covered": 5,
    }


def test_relevance_is_lexical_and_nan_without_text():
    assert content_words("The arm lifts the red blocks") == {"arm", "lift", "red", "block"}
    assert lexical_similarity("lift red block to height", "the arm lifts the red block") == pytest.approx(3 / 5)
    rel = relevance_per_step(
        np.array(["open gripper", "", "lift red block"], dtype=object),
        np.array(["gripper opens", "x", ""], dtype=object),
    )
    assert rel[0] == 1.0 and np.isnan(rel[1]) and np.isnan(rel[2])  # "opens" -> "open": the same two words
    assert lexical_similarity("open gripper", "the gripper closes") == pytest.approx(1 / 3)


def test_motion_offsets_pair_grasp_narrations_with_events():
    from tasks.narration import Segment

    segs = [Segment(2.0, 2.6, "close gripper on red block", ("a",)), Segment(5.6, 6.2, "open gripper", ("a",))]
    out = motion_offsets(segs, close_s=np.array([2.3]), open_s=np.array([5.5]))
    assert out["grasp_offsets_s"] == [pytest.approx(-0.3)] and out["release_offsets_s"] == [pytest.approx(0.1)]
    assert out["median_offset_s"] == pytest.approx(-0.1)
    assert motion_offsets(segs, np.zeros(0), np.zeros(0))["median_offset_s"] is None
