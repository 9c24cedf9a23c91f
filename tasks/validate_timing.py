"""Timing checks of validation (contract 1.1): sample count, order, discrepancy, gaps, causality, timeline.

``CheckResult`` lives here rather than in ``tasks.validate`` because both modules build it and
``tasks.validate`` imports this one; ``tasks.validate`` re-exports it, so callers never need to
know. Every timing check reads one precomputed ``StreamTiming`` per stream, so each clock
mapping and sort happens once per episode.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from tasks.config import ValidationConfig
from tasks.episode import RawEpisode, Stream
from tasks.modality_spec import ModalitySpec
from tasks.timebase import backwards_steps, clean_order, host_time_ns, period_ns
from tasks.vocab import NS_PER_S, Check, Severity, StreamKind

#: The stream whose frames the cross-modal discrepancy is measured at (contract 1.1).
REFERENCE_STREAM = "rgb_primary"

NS_PER_MS = 1_000_000


def fmt(x: float) -> str:
    """Format a number for details and reasons: short, and exact for round values."""
    return f"{x:.6g}"


def _num(x: float | None) -> float | None:
    return None if x is None else float(x)


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one validation check over a whole episode.

    Attributes:
        name: Which check.
        passed: False when the episode broke the check's limit.
        value: The measured value compared with ``threshold`` (None when nothing could be measured).
        threshold: The limit from ``ValidationConfig``.
        severity: What a failure does to the episode (a passed result's severity changes nothing).
        detail: Every offending stream with what to do next, or a short summary when passed.
        comparison: How ``value`` broke ``threshold`` in ``reasons()``; None means ``"> threshold <t>"``.

    """

    name: Check
    passed: bool
    value: float | None
    threshold: float | None
    severity: Severity
    detail: str
    comparison: str | None = None

    def to_json(self) -> dict[str, Any]:
        """Return the report.json entry (contract 2.1) plus ``severity``."""
        return {
            "passed": bool(self.passed),
            "value": _num(self.value),
            "threshold": _num(self.threshold),
            "detail": self.detail,
            "severity": self.severity.value,
        }

    def reason(self) -> str:
        """One line: ``"<check>: value <v> > threshold <t>: <detail>"``."""
        if self.value is None:
            return f"{self.name.value}: {self.detail}"
        bound = self.comparison
        if bound is None:
            bound = f"> threshold {'none' if self.threshold is None else fmt(self.threshold)}"
        return f"{self.name.value}: value {fmt(self.value)} {bound}: {self.detail}"


class CheckOutcome(NamedTuple):
    """What one check returns: its result plus the JSON-able metrics it measured on the way."""

    result: CheckResult
    metrics: dict[str, Any]


@dataclass(frozen=True)
class StreamTiming:
    """The time bases of one stream that the timing checks share."""

    name: str  # the stream's name in the file (actions colliding with an observation: "actions/<name>")
    kind: StreamKind
    rate_hz: float | None  # nominal rate; None when absent or unusable (<= 0, NaN)
    host_ns: np.ndarray  # (N,) int64 host receive time, arrival order
    device_ns: np.ndarray | None  # (N,) int64 sensor clock, arrival order
    mapped_ns: np.ndarray  # (N,) int64 host-clock time after clock mapping, arrival order
    clean_ns: np.ndarray  # (M,) int64 mapped times sorted, duplicates dropped


def _timing(label: str, key: str, stream: Stream, clock_offsets: Mapping[str, int]) -> StreamTiming:
    rate = stream.rate_hz
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        rate = None  # a zero or NaN rate would give no period; treat it as undeclared
    mapped = host_time_ns(stream, int(clock_offsets.get(key, 0)))  # (N,)
    device = None if stream.device_timestamps_ns is None else stream.device_timestamps_ns.astype(np.int64)
    return StreamTiming(
        name=label,
        kind=stream.kind,
        rate_hz=rate,
        host_ns=stream.timestamps_ns.astype(np.int64),
        device_ns=device,
        mapped_ns=mapped,
        clean_ns=mapped[clean_order(mapped)],
    )


def stream_timings(raw: RawEpisode, clock_offsets: Mapping[str, int]) -> dict[str, StreamTiming]:
    """Map every observation and action stream to host time and clean it, once.

    Args:
        raw: The episode.
        clock_offsets: Stream name -> ``clock_offset_ns`` from the calibration; missing names map with 0.

    Returns:
        Label -> timing. Observations keep their names; an action whose name an observation already
        uses is labelled ``"actions/<name>"`` so neither hides the other.

    """
    out = {name: _timing(name, name, s, clock_offsets) for name, s in raw.observations.items()}
    for name, s in raw.actions.items():
        label = f"actions/{name}" if name in out else name
        out[label] = _timing(label, name, s, clock_offsets)
    return out


def _join(problems: list[str]) -> str:
    return "; ".join(problems)


def check_sample_count(timings: Mapping[str, StreamTiming], cfg: ValidationConfig) -> CheckOutcome:
    """SAMPLE_COUNT: per stream with ``rate_hz``, the fraction of expected samples that never arrived.

    expected = (last - first) / period + 1 over the cleaned host times; drop = 1 - actual/expected,
    clipped at 0 (jitter can make a stream look slightly over-full).
    """
    drops: dict[str, float] = {}
    expected_counts: dict[str, float] = {}
    problems: list[str] = []
    for name, t in timings.items():
        if t.rate_hz is None or t.clean_ns.size == 0:
            continue
        span_ns = int(t.clean_ns[-1]) - int(t.clean_ns[0])  # Python ints: extreme int64 stamps do not wrap
        expected = span_ns / period_ns(t.rate_hz) + 1.0
        drop = max(0.0, 1.0 - t.clean_ns.size / expected)
        drops[name], expected_counts[name] = drop, expected
        if drop > cfg.max_drop_fraction:
            problems.append(
                f"{name}: {t.clean_ns.size} samples where {expected:.0f} were expected at "
                f"{fmt(t.rate_hz)} Hz over {span_ns / NS_PER_S:.3g} s (drop {drop:.1%}); check the sensor's "
                f"connection and the recorder's load and re-record, or fix its rate_hz attribute if the "
                f"rate is wrong"
            )
    value = max(drops.values()) if drops else None
    passed = not problems
    if passed:
        detail = "no stream declares rate_hz" if value is None else (f"worst drop {value:.1%} ({_worst(drops)})")
    else:
        detail = _join(problems)
    result = CheckResult(Check.SAMPLE_COUNT, passed, value, cfg.max_drop_fraction, Severity.REJECT, detail)
    return CheckOutcome(result, {"expected_samples": expected_counts, "drop_fraction": drops})


def _worst(values: Mapping[str, float]) -> str:
    return max(values, key=lambda k: values[k])


def check_monotonic(timings: Mapping[str, StreamTiming], cfg: ValidationConfig) -> CheckOutcome:
    """MONOTONIC: fraction of backwards steps in arrival order once exact duplicates are removed.

    A re-sent sample repeats an earlier stamp exactly; cleaning drops it, so it is counted (in
    metrics) but never held against the stream. Only stamps that go back in time count.
    """
    fractions: dict[str, float] = {}
    duplicates: dict[str, int] = {}
    backwards: dict[str, int] = {}
    problems: list[str] = []
    for name, t in timings.items():
        n = t.mapped_ns.size
        if n == 0:
            continue
        _, first = np.unique(t.mapped_ns, return_index=True)  # (M,) first arrival of each stamp
        dedup = t.mapped_ns[np.sort(first)]  # (M,) arrival order, every stamp once
        steps = dedup.size - 1
        back = backwards_steps(dedup)
        frac = back / steps if steps > 0 else 0.0
        fractions[name], duplicates[name], backwards[name] = frac, n - dedup.size, back
        if frac > cfg.max_nonmonotonic_fraction:
            problems.append(
                f"{name}: {back} of {steps} timestamp steps go backwards ({frac:.2%}) after removing "
                f"{n - dedup.size} duplicates; the recorder stamps {name} out of order: fix its timestamp "
                f"source (driver or recorder clock) and re-record"
            )
    value = max(fractions.values()) if fractions else None
    passed = not problems
    if passed:
        detail = "no stream has samples" if value is None else (f"worst {value:.2%} backwards ({_worst(fractions)})")
    else:
        detail = _join(problems)
    limit = cfg.max_nonmonotonic_fraction
    result = CheckResult(Check.MONOTONIC, passed, value, limit, Severity.REJECT, detail)
    metrics = {"duplicates": duplicates, "backwards_steps": backwards, "nonmonotonic_fraction": fractions}
    return CheckOutcome(result, metrics)


def _span_streams(timings: Mapping[str, StreamTiming], spec: ModalitySpec) -> list[str]:
    """Streams that define the timeline: the required ones present, or every observation if none is."""
    observed = [n for n, t in timings.items() if t.kind is StreamKind.OBSERVATION and t.clean_ns.size > 0]
    required = [n for n in spec.required if n in observed]
    # A spec with no required stream still needs a timeline; every observation must then cover it.
    return required if spec.required else observed


def common_span(timings: Mapping[str, StreamTiming], spec: ModalitySpec) -> tuple[int, int] | None:
    """Return the timeline: [max of first, min of last] cleaned host time over the required streams.

    Returns:
        (start_ns, end_ns), where end < start when the streams do not overlap; None when no
        required stream has samples.

    """
    names = _span_streams(timings, spec)
    if not names:
        return None
    start = max(int(timings[n].clean_ns[0]) for n in names)
    end = min(int(timings[n].clean_ns[-1]) for n in names)
    return start, end


def check_timeline(timings: Mapping[str, StreamTiming], spec: ModalitySpec, cfg: ValidationConfig) -> CheckOutcome:
    """TIMELINE: the common span of the required streams lasts at least ``min_duration_s``."""
    names = _span_streams(timings, spec)
    span = common_span(timings, spec)
    less = f"< threshold {fmt(cfg.min_duration_s)}"
    if span is None:
        detail = "no required stream has samples, so there is no timeline (see required_modalities)"
        result = CheckResult(Check.TIMELINE, False, 0.0, cfg.min_duration_s, Severity.REJECT, detail, less)
        return CheckOutcome(result, {"timeline": None})
    start, end = span
    duration = max(0, end - start) / NS_PER_S
    metrics = {"timeline": {"start_ns": start, "end_ns": end, "duration_s": duration, "streams": names}}
    if duration >= cfg.min_duration_s:
        detail = f"{duration:.3g} s covered by {', '.join(names)}"
        return CheckOutcome(
            CheckResult(Check.TIMELINE, True, duration, cfg.min_duration_s, Severity.REJECT, detail), metrics
        )
    origin = min(int(timings[n].clean_ns[0]) for n in names)
    late = max(names, key=lambda n: int(timings[n].clean_ns[0]))
    early = min(names, key=lambda n: int(timings[n].clean_ns[-1]))
    detail = (
        f"the required streams overlap for only {duration:.3g} s ({late} starts last at "
        f"{(start - origin) / NS_PER_S:.3g} s, {early} ends first at {(end - origin) / NS_PER_S:.3g} s); "
        f"need at least {fmt(cfg.min_duration_s)} s: re-record a longer episode or find out why {late} "
        f"starts late or {early} stops early"
    )
    result = CheckResult(Check.TIMELINE, False, duration, cfg.min_duration_s, Severity.REJECT, detail, less)
    return CheckOutcome(result, metrics)


def nearest_distance_ns(at: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Distance from each time in ``at`` to the nearest of the sorted ``samples``, either side.

    Args:
        at: (F,) int64 query times.
        samples: (M,) int64 sorted, M >= 1.

    Returns:
        (F,) int64 non-negative distances.

    """
    idx = np.searchsorted(samples, at)  # (F,) first sample at or after each query
    last = samples.size - 1
    before = samples[np.clip(idx - 1, 0, last)]  # (F,) clipped ends just repeat a valid sample
    after = samples[np.clip(idx, 0, last)]  # (F,)
    return np.minimum(np.abs(at - before), np.abs(after - at))


def check_discrepancy(timings: Mapping[str, StreamTiming], spec: ModalitySpec, cfg: ValidationConfig) -> CheckOutcome:
    """DISCREPANCY (contract 1.1): worst distance from an ``rgb_primary`` frame to another stream.

    For every ``rgb_primary`` frame inside the timeline, the distance to the nearest sample of each
    other present observation stream; the value is the maximum, in ms. Over the reject level the
    result is a failed REJECT, over the warning level a failed WARN (status unchanged).
    """

    def skip(detail: str) -> CheckOutcome:
        res = CheckResult(Check.DISCREPANCY, True, None, cfg.discrepancy_warn_ms, Severity.WARN, detail)
        return CheckOutcome(res, {"discrepancy_ms": {}})

    ref = timings.get(REFERENCE_STREAM)
    if ref is None or ref.kind is not StreamKind.OBSERVATION or ref.clean_ns.size == 0:
        return skip(f"no {REFERENCE_STREAM} frames to measure at")
    span = common_span(timings, spec)
    if span is None:
        return skip("no timeline (see timeline)")
    frames = ref.clean_ns[(ref.clean_ns >= span[0]) & (ref.clean_ns <= span[1])]  # (F,)
    if frames.size == 0:
        return skip(f"no {REFERENCE_STREAM} frame inside the timeline (see timeline)")
    worst_ms: dict[str, float] = {}
    worst_at: dict[str, int] = {}
    for name, t in timings.items():
        if name == REFERENCE_STREAM or t.kind is not StreamKind.OBSERVATION or t.clean_ns.size == 0:
            continue
        dist = nearest_distance_ns(frames, t.clean_ns)  # (F,)
        i = int(np.argmax(dist))
        worst_ms[name], worst_at[name] = float(dist[i]) / NS_PER_MS, int(frames[i])
    metrics = {"discrepancy_ms": worst_ms}
    if not worst_ms:
        return skip(f"no other observation stream to compare with {REFERENCE_STREAM}")
    value = max(worst_ms.values())
    if value > cfg.discrepancy_reject_ms:
        severity, limit, level = Severity.REJECT, cfg.discrepancy_reject_ms, "hard limit"
    elif value > cfg.discrepancy_warn_ms:
        severity, limit, level = Severity.WARN, cfg.discrepancy_warn_ms, "warning level"
    else:
        detail = f"worst {fmt(value)} ms ({_worst(worst_ms)})"
        return CheckOutcome(
            CheckResult(Check.DISCREPANCY, True, value, cfg.discrepancy_warn_ms, Severity.WARN, detail), metrics
        )
    problems = [
        f"{name}: nearest sample up to {fmt(ms)} ms from an {REFERENCE_STREAM} frame "
        f"({(worst_at[name] - span[0]) / NS_PER_S:.3g} s into the timeline, "
        f"over the {fmt(limit)} ms {level}); "
        f"check the clock offset for {name} in the calibration, and whether {name} dropped out, "
        f"started late or stopped early"
        for name, ms in worst_ms.items()
        if ms > cfg.discrepancy_warn_ms
    ]
    result = CheckResult(Check.DISCREPANCY, False, value, limit, severity, _join(problems))
    return CheckOutcome(result, metrics)


def check_longest_gap(timings: Mapping[str, StreamTiming], cfg: ValidationConfig) -> CheckOutcome:
    """LONGEST_GAP: per stream with ``rate_hz``, the longest interval without a sample, in periods.

    One or two dropped samples make a gap of 2-3 periods, which normal recordings have; only a
    longer stall than ``max_gap_periods`` rejects.
    """
    gaps: dict[str, float] = {}
    problems: list[str] = []
    for name, t in timings.items():
        if t.rate_hz is None or t.clean_ns.size < 2:
            continue
        diffs = np.diff(t.clean_ns)  # (M-1,) positive: cleaned times are strictly increasing
        i = int(np.argmax(diffs))
        gap = float(diffs[i]) / period_ns(t.rate_hz)
        gaps[name] = gap
        if gap > cfg.max_gap_periods:
            problems.append(
                f"{name}: no sample for {fmt(gap)} periods ({float(diffs[i]) / NS_PER_MS:.4g} ms at "
                f"{fmt(t.rate_hz)} Hz) from {(int(t.clean_ns[i]) - int(t.clean_ns[0])) / NS_PER_S:.3g} s "
                f"after its first sample; the sensor stalled: check its cable and driver and re-record, "
                f"or fix its rate_hz attribute if the rate is wrong"
            )
    value = max(gaps.values()) if gaps else None
    passed = not problems
    if passed:
        detail = (
            "no stream with rate_hz has two samples"
            if value is None
            else (f"worst {fmt(value)} periods ({_worst(gaps)})")
        )
    else:
        detail = _join(problems)
    result = CheckResult(Check.LONGEST_GAP, passed, value, cfg.max_gap_periods, Severity.REJECT, detail)
    return CheckOutcome(result, {"longest_gap_periods": gaps})


def check_causality(timings: Mapping[str, StreamTiming], cfg: ValidationConfig) -> CheckOutcome:
    """CAUSALITY (contract 1.1): mapped device time never after host receive, latency under the limit.

    latency = host receive - (device + clock offset), per sample. A negative latency (0 is fine)
    or one over ``max_latency_ms`` means the calibration's clock offset is wrong: flag, not reject,
    because a fixed calibration re-runs the episode. The value is the most negative latency when
    there is one, else the largest, in ms.
    """
    stats: dict[str, dict[str, float]] = {}
    problems: list[str] = []
    fix = (
        "the clock offset for {n} in the calibration looks wrong; fix its clock_offset_ns "
        "(host = device + offset) in a new calibration revision"
    )
    for name, t in timings.items():
        if t.device_ns is None or t.host_ns.size == 0:
            continue
        latency_ms = (t.host_ns - t.mapped_ns).astype(np.float64) / NS_PER_MS  # (N,)
        lo, hi = float(latency_ms.min()), float(latency_ms.max())
        stats[name] = {"min": lo, "mean": float(latency_ms.mean()), "max": hi}
        if lo < 0:
            problems.append(
                f"{name}: mapped device time is up to {fmt(-lo)} ms later than host receive "
                f"(negative latency): {fix.format(n=name)}"
            )
        if hi > cfg.max_latency_ms:
            problems.append(
                f"{name}: latency up to {fmt(hi)} ms, over {fmt(cfg.max_latency_ms)} ms: {fix.format(n=name)}"
            )
    metrics = {"latency_ms": stats}
    if not stats:
        res = CheckResult(
            Check.CAUSALITY, True, None, cfg.max_latency_ms, Severity.FLAG, "no stream has device timestamps"
        )
        return CheckOutcome(res, metrics)
    lowest = min(s["min"] for s in stats.values())
    value = lowest if lowest < 0 else max(s["max"] for s in stats.values())
    comparison = "< 0 (device time after host receive)" if value < 0 else None
    if not problems:
        detail = f"latency {fmt(lowest)} to {fmt(value)} ms"
        return CheckOutcome(
            CheckResult(Check.CAUSALITY, True, value, cfg.max_latency_ms, Severity.FLAG, detail), metrics
        )
    res = CheckResult(Check.CAUSALITY, False, value, cfg.max_latency_ms, Severity.FLAG, _join(problems), comparison)
    return CheckOutcome(res, metrics)
