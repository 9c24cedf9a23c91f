"""Tests of the validation stage on tiny synthetic episodes (2 s, 8x8 images)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from tasks.config import ValidationConfig
from tasks.episode import RawEpisode, Stream
from tasks.modality_spec import ModalitySpec, load_modality_spec
from tasks.timebase import period_ns
from tasks.validate import (
    CheckResult,
    StreamTiming,
    ValidationResult,
    check_black_frames,
    check_causality,
    check_discrepancy,
    check_finite,
    check_ft_saturation,
    check_longest_gap,
    check_monotonic,
    check_required,
    check_sample_count,
    check_timeline,
    depth_completion,
    stream_timings,
    validate,
)
from tasks.vocab import Check, Severity, Status, StreamKind

T0 = 1_000_000_000_000  # ns; a non-zero epoch so nothing relies on time starting at 0
MS = 1_000_000
RGB_LATENCY_NS = 5 * MS  # rgb_primary arrives 5 ms after its device stamp
FT_RANGE = (100.0, 100.0, 100.0, 10.0, 10.0, 10.0)
CFG = ValidationConfig()
SPEC: ModalitySpec = load_modality_spec(Path(__file__).resolve().parents[1] / "conf" / "modalities.yaml")


# ---------------------------------------------------------------------------------------------- factories


def grid(rate_hz: float, duration_s: float = 2.0, start_ns: int = T0) -> np.ndarray:
    """Ideal stamps: (N,) int64 at the nominal period."""
    n = int(round(duration_s * rate_hz))
    return start_ns + np.arange(n, dtype=np.int64) * period_ns(rate_hz)


def vector(name: str, rate_hz: float, width: int, kind: StreamKind = StreamKind.OBSERVATION) -> Stream:
    """Make a float64 (N, width) stream filled with 0.1."""
    ts = grid(rate_hz)
    return Stream(name, kind, np.full((ts.size, width), 0.1), ts, attrs={"rate_hz": rate_hz})


def image(name: str, fill: int = 128) -> Stream:
    """Make a uint8 (N, 8, 8, 3) mid-grey camera at 30 Hz."""
    ts = grid(30)
    return Stream(name, StreamKind.OBSERVATION, np.full((ts.size, 8, 8, 3), fill, np.uint8), ts, attrs={"rate_hz": 30})


def make_episode(**replace: Stream | None) -> RawEpisode:
    """Make a clean 2 s episode of every default stream; keywords replace (or, with None, drop) one."""
    rgb = image("rgb_primary")
    # rgb_primary carries device stamps on the ideal grid; the host receives each frame 5 ms later.
    rgb = dataclasses.replace(
        rgb, timestamps_ns=rgb.timestamps_ns + RGB_LATENCY_NS, device_timestamps_ns=rgb.timestamps_ns.copy()
    )
    depth_ts = grid(30)
    observations = {
        "rgb_primary": rgb,
        "rgb_wrist": image("rgb_wrist"),
        "depth_primary": Stream(
            "depth_primary",
            StreamKind.OBSERVATION,
            np.full((depth_ts.size, 8, 8), 1000, np.uint16),
            depth_ts,
            attrs={"rate_hz": 30, "depth_scale": 0.001},
        ),
        "joint_positions": vector("joint_positions", 100, 7),
        "joint_velocities": vector("joint_velocities", 100, 7),
        "gripper_width": vector("gripper_width", 100, 1),
        "force_torque": vector("force_torque", 1000, 6),
    }
    actions = {
        "joint_positions_cmd": vector("joint_positions_cmd", 100, 7, StreamKind.ACTION),
        "gripper_cmd": vector("gripper_cmd", 100, 1, StreamKind.ACTION),
    }
    for name, stream in replace.items():
        target = actions if name in actions else observations
        if stream is None:
            del target[name]
        else:
            target[name] = stream
    return RawEpisode("ep-0001", "synthetic", {"episode_id": "ep-0001"}, "pick up the cup", observations, actions)


def stream_of(name: str) -> Stream:
    """Return a default stream of the clean episode, to modify."""
    ep = make_episode()
    stream = ep.stream(name)
    assert stream is not None
    return stream


def take(stream: Stream, idx: np.ndarray) -> Stream:
    """Keep samples ``idx`` (any order, repeats allowed), arriving in that order."""
    dev = None if stream.device_timestamps_ns is None else stream.device_timestamps_ns[idx]
    return dataclasses.replace(
        stream, data=stream.data[idx], timestamps_ns=stream.timestamps_ns[idx], device_timestamps_ns=dev
    )


def without(stream: Stream, drop: np.ndarray | range | list[int]) -> Stream:
    """Remove the samples at ``drop``."""
    keep = np.setdiff1d(np.arange(len(stream)), np.asarray(list(drop), dtype=np.int64))
    return take(stream, keep)


def run(ep: RawEpisode, offsets: dict[str, int] | None = None) -> ValidationResult:
    """Validate with the default spec and config and the test force-torque range."""
    return validate(ep, SPEC, CFG, offsets or {}, ft_range=FT_RANGE)


def timings(ep: RawEpisode, offsets: dict[str, int] | None = None) -> dict[str, StreamTiming]:
    """Compute the inputs of the timing checks."""
    return stream_timings(ep, offsets or {})


# ---------------------------------------------------------------------------------------------- whole episode


def test_clean_episode_is_ok_with_every_check_passed():
    """A clean episode passes every check with the exact values its grids imply."""
    result = run(make_episode())
    assert result.status is Status.OK
    assert result.reasons() == []
    assert [c.name for c in result.checks] == [
        Check.REQUIRED_MODALITIES,
        Check.FINITE,
        Check.BLACK_FRAMES,
        Check.FT_SATURATION,
        Check.SAMPLE_COUNT,
        Check.MONOTONIC,
        Check.DISCREPANCY,
        Check.LONGEST_GAP,
        Check.CAUSALITY,
        Check.TIMELINE,
    ]
    assert all(c.passed for c in result.checks)
    values = {c.name: c.value for c in result.checks}
    assert values[Check.REQUIRED_MODALITIES] == 0
    assert values[Check.FINITE] == 0
    assert values[Check.BLACK_FRAMES] == 0
    assert values[Check.FT_SATURATION] == 0.0
    assert values[Check.SAMPLE_COUNT] == 0.0
    assert values[Check.MONOTONIC] == 0.0
    # 30 Hz frames against a 100 Hz grid are at most a third of 10 ms apart.
    assert values[Check.DISCREPANCY] == pytest.approx(10 / 3, abs=1e-3)
    assert values[Check.LONGEST_GAP] == 1.0
    assert values[Check.CAUSALITY] == 5.0
    assert values[Check.TIMELINE] == pytest.approx(59 * period_ns(30) / 1e9)


def test_result_is_json_able_in_the_report_shape():
    """Checks serialise in the report.json shape and metrics are plain JSON."""
    result = run(make_episode())
    entry = result.get(Check.FINITE).to_json()
    assert set(entry) == {"passed", "value", "threshold", "detail", "severity"}
    assert entry["severity"] == "reject" and entry["threshold"] == 0.0
    text = json.dumps({"checks": result.checks_json(), "metrics": result.metrics})
    back = json.loads(text)
    assert list(back["checks"]) == [
        "required_modalities",
        "finite_values",
        "black_frames",
        "ft_saturation",
        "sample_count",
        "timestamps_monotonic",
        "cross_modal_discrepancy",
        "longest_gap",
        "causality",
        "timeline",
    ]
    assert back["metrics"]["sample_counts"]["force_torque"] == 2000
    assert back["metrics"]["latency_ms"]["rgb_primary"] == {"min": 5.0, "mean": 5.0, "max": 5.0}


def test_every_check_runs_and_collects_even_when_several_fail():
    """One failing check never stops the others; each failure gives one reason line."""
    jp = stream_of("joint_positions")
    jp_data = jp.data.copy()
    jp_data[3, 0] = np.nan
    rgb = stream_of("rgb_primary")
    rgb_data = rgb.data.copy()
    rgb_data[:10] = 0
    ep = make_episode(
        gripper_width=None,
        joint_positions=dataclasses.replace(jp, data=jp_data),
        rgb_primary=dataclasses.replace(rgb, data=rgb_data),
    )
    result = run(ep)
    assert len({c.name for c in result.checks}) == len(result.checks) == 10
    failed = {c.name for c in result.checks if not c.passed}
    assert failed == {Check.REQUIRED_MODALITIES, Check.FINITE, Check.BLACK_FRAMES}
    assert result.status is Status.REJECTED
    assert len(result.reasons()) == 3


def test_episode_without_any_stream_is_rejected_not_crashed():
    """An episode with no streams at all is rejected, not an exception."""
    ep = RawEpisode("ep-empty", "synthetic", {}, "", {}, {})
    result = run(ep)
    assert result.status is Status.REJECTED
    assert result.get(Check.REQUIRED_MODALITIES).value == 3
    assert not result.get(Check.TIMELINE).passed
    assert result.get(Check.DISCREPANCY).passed and result.get(Check.DISCREPANCY).value is None


# ---------------------------------------------------------------------------------------------- status


def _res(name: Check, severity: Severity, passed: bool = False) -> CheckResult:
    return CheckResult(name, passed, 1.0, 0.0, severity, "x")


@pytest.mark.parametrize(
    ("failed", "status"),
    [
        ([], Status.OK),
        ([Severity.WARN], Status.OK),
        ([Severity.FLAG, Severity.WARN], Status.FLAGGED),
        ([Severity.WARN, Severity.FLAG, Severity.REJECT], Status.REJECTED),
        ([Severity.REJECT], Status.REJECTED),
    ],
)
def test_status_precedence_reject_beats_flag_beats_warn(failed, status):
    """Status is the most severe failed check; a failed WARN leaves the episode ok."""
    names = [Check.FINITE, Check.CAUSALITY, Check.DISCREPANCY]
    checks = [_res(n, s) for n, s in zip(names, failed, strict=False)]
    checks.append(_res(Check.TIMELINE, Severity.REJECT, passed=True))  # a passed REJECT changes nothing
    result = ValidationResult(tuple(checks), {}, {})
    assert result.status is status
    assert len(result.reasons()) == len(failed)


def test_reject_beats_flag_in_a_real_episode():
    """A wrong clock offset (flag) next to an inf (reject) rejects."""
    # Wrong rgb_primary offset (flag) together with a NaN (reject).
    jp = stream_of("joint_positions")
    data = jp.data.copy()
    data[0, 0] = np.inf
    result = run(make_episode(joint_positions=dataclasses.replace(jp, data=data)), {"rgb_primary": 10 * MS})
    assert not result.get(Check.CAUSALITY).passed
    assert result.status is Status.REJECTED


# ---------------------------------------------------------------------------------------------- required


def test_required_passes_when_all_present():
    """All required streams present: passes with value 0."""
    res = check_required(make_episode(), SPEC).result
    assert (res.passed, res.value, res.threshold, res.severity) == (True, 0, 0, Severity.REJECT)


def test_required_names_every_missing_stream_and_what_to_do():
    """Both an absent and an empty required stream are named, with the fix."""
    empty = take(stream_of("joint_positions"), np.arange(0))
    res = check_required(make_episode(gripper_width=None, joint_positions=empty), SPEC).result
    assert not res.passed
    assert (res.value, res.threshold) == (2, 0)
    assert res.detail == (
        "joint_positions has no samples: record it or mark it optional in conf/modalities.yaml; "
        "gripper_width is missing: record it or mark it optional in conf/modalities.yaml"
    )
    assert res.reason() == "required_modalities: value 2 > threshold 0: " + res.detail


def test_optional_stream_missing_is_fine():
    """Optional streams may be absent."""
    assert check_required(make_episode(rgb_wrist=None, force_torque=None), SPEC).result.passed


# ---------------------------------------------------------------------------------------------- finite


def _with_values(name: str, cells: list[tuple[int, int]], value: float) -> Stream:
    stream = stream_of(name)
    data = stream.data.copy()
    for r, c in cells:
        data[r, c] = value
    return dataclasses.replace(stream, data=data)


def test_finite_passes_clean():
    """No NaN/inf: passes with value 0."""
    res = check_finite(make_episode(), CFG).result
    assert (res.passed, res.value, res.threshold) == (True, 0, 0)


def test_finite_names_both_streams_with_nan_and_inf():
    """NaN in an observation and inf in an action are both reported."""
    ep = make_episode(
        joint_positions=_with_values("joint_positions", [(1, 0), (2, 3), (50, 6)], np.nan),
        gripper_cmd=_with_values("gripper_cmd", [(7, 0)], -np.inf),
    )
    outcome = check_finite(ep, CFG)
    res = outcome.result
    assert not res.passed
    assert (res.value, res.threshold) == (3, 0)  # the worst stream's count (the allowance is per stream)
    assert "joint_positions: 3 NaN/inf values in 200 samples" in res.detail
    assert "gripper_cmd: 1 NaN/inf values in 200 samples" in res.detail
    assert outcome.metrics["nonfinite_total"] == 4


def test_finite_allowance_is_per_stream():
    """``max_nonfinite`` is an allowance per stream, not per episode."""
    ep = make_episode(
        joint_positions=_with_values("joint_positions", [(1, 0), (2, 3)], np.nan),
        gripper_width=_with_values("gripper_width", [(1, 0), (2, 0)], np.nan),
    )
    assert check_finite(ep, ValidationConfig(max_nonfinite=2)).result.passed
    assert not check_finite(ep, ValidationConfig(max_nonfinite=1)).result.passed


def test_action_named_like_an_observation_keeps_its_own_label():
    """An action sharing an observation's name is reported as ``actions/<name>``."""
    clash = dataclasses.replace(_with_values("gripper_width", [(0, 0)], np.nan), kind=StreamKind.ACTION)
    ep = dataclasses.replace(make_episode(), actions={"gripper_width": clash})
    res = check_finite(ep, CFG).result
    assert "actions/gripper_width: 1 NaN/inf" in res.detail
    assert res.detail.count("NaN/inf") == 1  # the observation of the same name is clean


# ---------------------------------------------------------------------------------------------- black frames


def _blacken(name: str, frames: range, fill: int = 0) -> Stream:
    stream = stream_of(name)
    data = stream.data.copy()
    data[list(frames)] = fill
    return dataclasses.replace(stream, data=data)


def test_black_frames_clean_passes():
    """No black frame: passes with value 0."""
    res = check_black_frames(make_episode(), SPEC, CFG).result
    assert (res.passed, res.value, res.threshold) == (True, 0, 3)


def test_black_run_at_the_limit_passes():
    """A run of exactly ``max_black_run`` black frames passes."""
    ep = make_episode(rgb_primary=_blacken("rgb_primary", range(10, 13)))
    res = check_black_frames(ep, SPEC, CFG).result
    assert (res.passed, res.value) == (True, 3)


def test_black_runs_in_two_cameras_both_reported():
    """Black runs in both cameras are named; the reason line is pinned."""
    ep = make_episode(
        rgb_primary=_blacken("rgb_primary", range(10, 15)), rgb_wrist=_blacken("rgb_wrist", range(30, 34), fill=4)
    )  # mean == 4 counts as black
    outcome = check_black_frames(ep, SPEC, CFG)
    res = outcome.result
    assert not res.passed
    assert (res.value, res.threshold) == (5, 3)
    assert res.reason() == (
        "black_frames: value 5 > threshold 3: rgb_primary: 5 consecutive black frames (mean intensity <= 4) "
        "from frame 10, 5 black in all; check the camera (lens cap, exposure, cable) and re-record; "
        "rgb_wrist: 4 consecutive black frames (mean intensity <= 4) from frame 30, 4 black in all; "
        "check the camera (lens cap, exposure, cable) and re-record"
    )
    assert outcome.metrics["black_frames"]["rgb_wrist"] == {"black": 4, "longest_run": 4}


def test_scattered_black_frames_are_not_a_run():
    """Isolated black frames are counted but are no run."""
    res = check_black_frames(make_episode(rgb_primary=_blacken("rgb_primary", range(0, 40, 2))), SPEC, CFG)
    assert (res.result.passed, res.result.value) == (True, 1)
    assert res.metrics["black_frames"]["rgb_primary"]["black"] == 20


# ---------------------------------------------------------------------------------------------- FT saturation


def test_ft_clean_passes():
    """Readings inside the range: passes with value 0."""
    res = check_ft_saturation(make_episode(), CFG, FT_RANGE).result
    assert (res.passed, res.value, res.threshold) == (True, 0.0, 0.005)


def test_ft_saturation_fraction_and_axes():
    """Saturated fraction counts samples with any axis at or beyond the range."""
    ft = stream_of("force_torque")
    data = ft.data.copy()
    data[100:120, 2] = 100.0  # exactly at the range counts as saturated
    data[500:505, 3] = -10.5
    ep = make_episode(force_torque=dataclasses.replace(ft, data=data))
    res = check_ft_saturation(ep, CFG, FT_RANGE).result
    assert not res.passed
    assert (res.value, res.threshold) == (0.0125, 0.005)
    assert res.detail.startswith(
        "force_torque: 25 of 2000 samples (1.25%) at or beyond the sensor range (fz: 20, tx: 5); "
    )


def test_ft_saturation_at_the_allowed_fraction_passes():
    """Exactly the allowed fraction passes."""
    ft = stream_of("force_torque")
    data = ft.data.copy()
    data[0:10, 0] = 150.0
    ep = make_episode(force_torque=dataclasses.replace(ft, data=data))
    res = check_ft_saturation(ep, CFG, FT_RANGE).result
    assert (res.passed, res.value) == (True, 0.005)


def test_ft_skipped_without_stream_or_range():
    """Without a force-torque stream or a calibrated range the check is skipped."""
    absent = check_ft_saturation(make_episode(force_torque=None), CFG, FT_RANGE).result
    assert (absent.passed, absent.value, absent.detail) == (True, None, "no force_torque stream")
    no_range = check_ft_saturation(make_episode(), CFG, None).result
    assert (no_range.passed, no_range.value, no_range.detail) == (True, None, "no range in calibration")


# ---------------------------------------------------------------------------------------------- sample count


def test_sample_count_clean_passes():
    """Full streams: drop fraction 0."""
    res = check_sample_count(timings(make_episode()), CFG).result
    assert (res.passed, res.value, res.threshold) == (True, 0.0, 0.2)


def test_sample_count_half_missing_fails():
    """Half the interior samples missing: drop 0.5 fails."""
    ep = make_episode(joint_positions=without(stream_of("joint_positions"), range(50, 150)))
    outcome = check_sample_count(timings(ep), CFG)
    assert not outcome.result.passed
    assert (outcome.result.value, outcome.result.threshold) == (0.5, 0.2)
    assert outcome.result.detail.startswith(
        "joint_positions: 100 samples where 200 were expected at 100 Hz over 1.99 s (drop 50.0%)"
    )
    assert outcome.metrics["expected_samples"]["joint_positions"] == 200.0


def test_sample_count_counts_unique_samples():
    """Sending every sample twice neither over-fills a stream nor hides the samples it lost."""
    jp = stream_of("joint_positions")
    twice = make_episode(joint_positions=take(jp, np.repeat(np.arange(len(jp)), 2)))
    assert check_sample_count(timings(twice), CFG).result.value == 0.0
    kept = np.setdiff1d(np.arange(len(jp)), np.arange(50, 150))  # (100,)
    lossy = make_episode(joint_positions=take(jp, np.repeat(kept, 2)))
    assert check_sample_count(timings(lossy), CFG).result.value == 0.5


# ---------------------------------------------------------------------------------------------- monotonic


def _swap_pairs(stream: Stream, firsts: list[int]) -> Stream:
    idx = np.arange(len(stream))
    for i in firsts:
        idx[[i, i + 1]] = idx[[i + 1, i]]
    return take(stream, idx)


def test_duplicates_alone_do_not_fail_monotonic():
    """Exact duplicates, adjacent or re-sent late, are counted but never fail."""
    jp = stream_of("joint_positions")
    idx = np.concatenate([np.arange(0, 21), [5], np.arange(21, 200)])  # a re-sent sample arrives late
    idx = np.insert(idx, 11, [10, 10, 10, 10])  # and one is sent five times in a row
    outcome = check_monotonic(timings(make_episode(joint_positions=take(jp, idx))), CFG)
    assert (outcome.result.passed, outcome.result.value) == (True, 0.0)
    assert outcome.metrics["duplicates"]["joint_positions"] == 5


def test_backwards_steps_fail_and_name_every_stream():
    """Backwards steps over the limit fail, every such stream named."""
    ep = make_episode(
        gripper_width=_swap_pairs(stream_of("gripper_width"), [10, 30, 50, 70, 90]),
        joint_velocities=_swap_pairs(stream_of("joint_velocities"), [5, 15, 25]),
    )
    outcome = check_monotonic(timings(ep), CFG)
    res = outcome.result
    assert not res.passed
    assert res.value == pytest.approx(5 / 199)
    assert res.threshold == 0.01
    assert "gripper_width: 5 of 199 timestamp steps go backwards (2.51%)" in res.detail
    assert "joint_velocities: 3 of 199 timestamp steps go backwards (1.51%)" in res.detail
    assert outcome.metrics["backwards_steps"]["gripper_width"] == 5


def test_one_backwards_step_is_within_the_limit():
    """One backwards step in 199 is within the 1% limit."""
    ep = make_episode(gripper_width=_swap_pairs(stream_of("gripper_width"), [10]))
    res = check_monotonic(timings(ep), CFG).result
    assert (res.passed, res.value) == (True, pytest.approx(1 / 199))


# ---------------------------------------------------------------------------------------------- discrepancy


def _late(name: str, delay_ms: int) -> Stream:
    stream = stream_of(name)
    return take(stream, np.flatnonzero(stream.timestamps_ns >= T0 + delay_ms * MS))


@pytest.mark.parametrize(
    ("delay_ms", "passed", "severity", "threshold", "status"),
    [
        (20, True, Severity.WARN, 20.0, Status.OK),  # exactly the warning level is not over it
        (30, False, Severity.WARN, 20.0, Status.OK),
        (50, False, Severity.WARN, 20.0, Status.OK),  # exactly the hard limit only warns
        (60, False, Severity.REJECT, 50.0, Status.REJECTED),
    ],
)
def test_discrepancy_warn_and_reject_levels(delay_ms, passed, severity, threshold, status):
    """Over 20 ms warns (status unchanged), over 50 ms rejects; the levels themselves do not."""
    # An optional stream starting late leaves the first rgb_primary frame delay_ms from its nearest sample.
    ep = make_episode(joint_velocities=_late("joint_velocities", delay_ms))
    result = run(ep)
    res = result.get(Check.DISCREPANCY)
    assert (res.passed, res.value) == (passed, float(delay_ms))
    assert (res.severity, res.threshold) == (severity, threshold)
    assert result.metrics["discrepancy_ms"]["joint_velocities"] == float(delay_ms)
    assert result.status is status
    assert [c.name for c in result.checks if not c.passed] == ([] if passed else [Check.DISCREPANCY])


def test_discrepancy_warning_message():
    """The warning names the stream, where, and what to check."""
    res = check_discrepancy(timings(make_episode(joint_velocities=_late("joint_velocities", 30))), SPEC, CFG)
    assert res.result.reason() == (
        "cross_modal_discrepancy: value 30 > threshold 20: joint_velocities: nearest sample up to 30 ms from "
        "an rgb_primary frame (0 s into the timeline, over the 20 ms warning level); check the clock offset "
        "for joint_velocities in the calibration, and whether joint_velocities dropped out, started late or "
        "stopped early"
    )


def test_late_required_stream_trims_the_timeline_instead_of_failing():
    """A required stream starting late shortens the timeline instead of failing."""
    result = run(make_episode(joint_positions=_late("joint_positions", 500)))
    assert result.status is Status.OK
    assert result.get(Check.DISCREPANCY).value == pytest.approx(10 / 3, abs=1e-3)
    assert result.get(Check.TIMELINE).value == pytest.approx((59 * period_ns(30) - 500 * MS) / 1e9)


def test_clock_offsets_are_applied_before_discrepancy_and_causality():
    """Device stamps are mapped with the calibration offset before measuring."""
    wrist = stream_of("rgb_wrist")
    # Its sensor clock runs 500 ms behind host time; the calibration's offset says so.
    wrist = dataclasses.replace(
        wrist, timestamps_ns=wrist.timestamps_ns + 2 * MS, device_timestamps_ns=wrist.timestamps_ns - 500 * MS
    )
    ep = make_episode(rgb_wrist=wrist)
    good = run(ep, {"rgb_wrist": 500 * MS})
    assert good.status is Status.OK
    assert good.metrics["discrepancy_ms"]["rgb_wrist"] == 0.0
    bad = run(ep, {})
    assert bad.get(Check.DISCREPANCY).value == pytest.approx(500.0)
    assert bad.get(Check.DISCREPANCY).severity is Severity.REJECT
    assert bad.get(Check.CAUSALITY).value == 502.0


def test_discrepancy_without_rgb_primary_is_skipped():
    """Without the reference camera there is nothing to measure."""
    res = check_discrepancy(timings(make_episode(rgb_primary=None)), SPEC, CFG).result
    assert (res.passed, res.value) == (True, None)


# ---------------------------------------------------------------------------------------------- longest gap


def test_gap_clean_is_one_period():
    """Ideal grids: longest gap is exactly one period."""
    res = check_longest_gap(timings(make_episode()), CFG).result
    assert (res.passed, res.value, res.threshold) == (True, 1.0, 4.0)


@pytest.mark.parametrize(("dropped", "gap"), [([10], 2.0), ([10, 11], 3.0)])
def test_one_or_two_dropped_frames_pass(dropped, gap):
    """One or two dropped frames (2-3 periods) are normal and pass."""
    ep = make_episode(rgb_primary=without(stream_of("rgb_primary"), dropped))
    result = run(ep)
    assert result.get(Check.LONGEST_GAP).passed
    assert result.metrics["longest_gap_periods"]["rgb_primary"] == gap
    assert result.status is Status.OK


def test_ten_period_hole_fails_and_every_stalled_stream_is_named():
    """A 10-period hole fails, and every stalled stream is named."""
    ep = make_episode(
        joint_positions=without(stream_of("joint_positions"), range(100, 109)),
        gripper_width=without(stream_of("gripper_width"), range(20, 39)),
    )
    result = run(ep)
    res = result.get(Check.LONGEST_GAP)
    assert not res.passed
    assert (res.value, res.threshold) == (20.0, 4.0)
    assert "joint_positions: no sample for 10 periods (100 ms at 100 Hz) from 0.99 s" in res.detail
    assert "gripper_width: no sample for 20 periods (200 ms at 100 Hz) from 0.19 s" in res.detail
    assert result.get(Check.SAMPLE_COUNT).passed  # 9 of 200 missing is a hole, not a low count
    assert result.status is Status.REJECTED


# ---------------------------------------------------------------------------------------------- causality


def test_causality_clean_passes():
    """5 ms latency passes."""
    res = check_causality(timings(make_episode()), CFG).result
    assert (res.passed, res.value, res.threshold, res.severity) == (True, 5.0, 100.0, Severity.FLAG)


def test_zero_latency_is_allowed():
    """Mapped time equal to host receive (latency 0) passes."""
    res = check_causality(timings(make_episode(), {"rgb_primary": RGB_LATENCY_NS}), CFG).result
    assert (res.passed, res.value) == (True, 0.0)


def test_negative_latency_flags_with_the_fix():
    """A mapped device time after host receive flags; the reason line is pinned."""
    result = run(make_episode(), {"rgb_primary": 10 * MS})
    res = result.get(Check.CAUSALITY)
    assert not res.passed
    assert (res.value, res.threshold) == (-5.0, 100.0)
    assert res.reason() == (
        "causality: value -5 < 0 (device time after host receive): rgb_primary: mapped device time is up "
        "to 5 ms later than host receive (negative latency): the clock offset for rgb_primary in the "
        "calibration looks wrong; fix its clock_offset_ns (host = device + offset) in a new calibration "
        "revision"
    )
    assert result.status is Status.FLAGGED


def test_latency_over_the_limit_flags():
    """Latency over ``max_latency_ms`` flags."""
    result = run(make_episode(), {"rgb_primary": -200 * MS})
    res = result.get(Check.CAUSALITY)
    assert not res.passed
    assert (res.value, res.threshold) == (205.0, 100.0)
    assert res.detail.startswith(
        "rgb_primary: latency up to 205 ms, over 100 ms: the clock offset for "
        "rgb_primary in the calibration looks wrong"
    )
    assert result.status is Status.FLAGGED


def test_causality_skipped_without_device_stamps():
    """Streams without device stamps have no latency to check."""
    rgb = dataclasses.replace(stream_of("rgb_primary"), device_timestamps_ns=None)
    res = check_causality(timings(make_episode(rgb_primary=rgb)), CFG).result
    assert (res.passed, res.value, res.detail) == (True, None, "no stream has device timestamps")


# ---------------------------------------------------------------------------------------------- timeline


def test_timeline_clean_passes():
    """The clean timeline ends at the last rgb_primary frame."""
    res = check_timeline(timings(make_episode()), SPEC, CFG).result
    assert res.passed and res.threshold == 1.0
    assert res.value == pytest.approx(1.966666647)


def test_short_overlap_fails_and_names_the_stream_that_stops_early():
    """Required streams overlapping < 1 s reject, naming the stream that stops early."""
    gripper = stream_of("gripper_width")
    result = run(make_episode(gripper_width=take(gripper, np.arange(80))))
    res = result.get(Check.TIMELINE)
    assert not res.passed
    assert (res.value, res.threshold) == (pytest.approx(0.79), 1.0)
    assert "gripper_width ends first at 0.79 s" in res.detail
    assert res.reason().startswith("timeline: value 0.79 < threshold 1: the required streams overlap for only 0.79 s")
    assert [c.name for c in result.checks if not c.passed] == [Check.TIMELINE]


# ---------------------------------------------------------------------------------------------- depth


def test_depth_completion_per_frame_and_summary():
    """Depth completion is per frame in arrival order, summarised in metrics."""
    depth = stream_of("depth_primary")
    data = depth.data.copy()
    data[7, :4] = 0  # half the frame has no return
    data[8] = 0
    result = run(make_episode(depth_primary=dataclasses.replace(depth, data=data)))
    completion = result.depth_completion["depth_primary"]
    assert completion.shape == (60,)
    assert (completion[6], completion[7], completion[8]) == (1.0, 0.5, 0.0)
    summary = result.metrics["depth_completion"]["depth_primary"]
    assert summary == {"frames": 60, "mean": pytest.approx(58.5 / 60), "min": 0.0}
    assert set(depth_completion(make_episode(depth_primary=None), SPEC)) == set()


def test_depth_completion_from_a_summary_made_in_blocks_is_the_whole_stack_count():
    """The reader summarises a stack FRAME_BLOCK frames at a time: the same completion as counted over the stack."""
    from tasks.frame_summary import joined_summaries, summarize_frames
    from tasks.raw_format import FRAME_BLOCK

    n = 2 * FRAME_BLOCK + 3
    data = np.random.default_rng(5).integers(0, 3, size=(n, 4, 5), dtype=np.uint16)  # ~1/3 of pixels 0
    data[FRAME_BLOCK] = 0
    stamps = np.arange(n, dtype=np.int64) * 33_000_000
    blocks = joined_summaries([summarize_frames(data[t : t + FRAME_BLOCK]) for t in range(0, n, FRAME_BLOCK)])
    whole = dataclasses.replace(stream_of("depth_primary"), data=data, timestamps_ns=stamps)
    kept = dataclasses.replace(whole, data=data[[0, 9]], rows=np.array([0, 9]), summary=blocks)
    for depth in (whole, kept):
        completion = depth_completion(make_episode(depth_primary=depth), SPEC)["depth_primary"]
        np.testing.assert_array_equal(completion, (data != 0).sum(axis=(1, 2)) / 20.0)
        assert completion[FRAME_BLOCK] == 0.0


def test_timeline_of_exactly_the_minimum_passes():
    """A common span of exactly ``min_duration_s`` is long enough."""
    gripper = stream_of("gripper_width")
    res = check_timeline(timings(make_episode(gripper_width=take(gripper, np.arange(101)))), SPEC, CFG).result
    assert (res.passed, res.value) == (True, 1.0)
