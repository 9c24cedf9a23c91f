"""Validation stage: every hard and consistency check of one raw episode, as pure numpy.

``validate`` runs all checks, always, and each check reports every offending stream, so one
run tells the operator everything that is wrong with an episode. The timing checks live in
``tasks.validate_timing``; this module adds the content checks and the combined result.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tasks.config import ValidationConfig
from tasks.episode import FT_STREAM, RawEpisode, Stream, is_frame_stream
from tasks.modality_spec import ModalitySpec
from tasks.validate_timing import (
    REFERENCE_STREAM,
    CheckOutcome,
    CheckResult,
    StreamTiming,
    check_causality,
    check_discrepancy,
    check_longest_gap,
    check_monotonic,
    check_sample_count,
    check_timeline,
    common_span,
    fmt,
    nearest_distance_ns,
    stream_timings,
)
from tasks.vocab import Check, ModalityKind, Severity, Status

__all__ = [
    "REFERENCE_STREAM",
    "FT_STREAM",
    "STAGE_VERSION",
    "CheckOutcome",
    "CheckResult",
    "StreamTiming",
    "ValidationResult",
    "check_black_frames",
    "check_causality",
    "check_discrepancy",
    "check_finite",
    "check_ft_saturation",
    "check_longest_gap",
    "check_monotonic",
    "check_required",
    "check_sample_count",
    "check_timeline",
    "common_span",
    "depth_completion",
    "modality_kind",
    "nearest_distance_ns",
    "stream_timings",
    "validate",
]

#: Bump when a check's meaning changes, so cached validation results are recomputed.
STAGE_VERSION = 1

#: The force-torque axes (contract 1.1 stream table), when the stream names none.
_FT_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


@dataclass(frozen=True, eq=False)  # eq would compare ndarrays, which has no single truth value
class ValidationResult:
    """Everything validation found out about one episode.

    Attributes:
        checks: One result per check name, in the order they ran.
        metrics: JSON-able measurements (sample counts, drop fractions, gaps, discrepancy per
            stream, latency stats, depth completion summary, ...).
        depth_completion: Per depth stream, (N,) fraction of non-zero pixels of each frame, in
            arrival order.

    """

    checks: tuple[CheckResult, ...]
    metrics: dict[str, Any]
    depth_completion: dict[str, np.ndarray]

    @property
    def status(self) -> Status:
        """REJECTED if a REJECT check failed, else FLAGGED if a FLAG check failed, else OK."""
        failed = {c.severity for c in self.checks if not c.passed}
        if Severity.REJECT in failed:
            return Status.REJECTED
        if Severity.FLAG in failed:
            return Status.FLAGGED
        return Status.OK  # a failed WARN is carried in the report only

    def reasons(self) -> list[str]:
        """One line per failed check (WARN included): ``"<check>: value <v> > threshold <t>: <detail>"``."""
        return [c.reason() for c in self.checks if not c.passed]

    def get(self, name: Check) -> CheckResult | None:
        """Return the result of one check, by name."""
        return next((c for c in self.checks if c.name is name), None)

    def checks_json(self) -> dict[str, dict[str, Any]]:
        """Return the ``checks`` object of a report.json episode entry (contract 2.1)."""
        return {c.name.value: c.to_json() for c in self.checks}


def modality_kind(name: str, stream: Stream, spec: ModalitySpec) -> ModalityKind:
    """Kind of an observation stream: from the spec, else guessed from its dtype and shape.

    A rig may record streams the spec does not know; uint8 (N,H,W,3) is then an image and
    uint16 (N,H,W) depth (the contract's layouts), anything else a vector.
    """
    modality = spec.get(name)
    if modality is not None:
        return modality.kind
    data = stream.data
    if data.dtype == np.uint8 and data.ndim == 4 and data.shape[-1] == 3:
        return ModalityKind.RGB
    if data.dtype == np.uint16 and data.ndim == 3:
        return ModalityKind.DEPTH
    return ModalityKind.VECTOR


def _labelled(raw: RawEpisode) -> list[tuple[str, Stream]]:
    """Observations then actions, labelled as ``stream_timings`` labels them."""
    out = list(raw.observations.items())
    out += [(f"actions/{n}" if n in raw.observations else n, s) for n, s in raw.actions.items()]
    return out


def check_required(raw: RawEpisode, spec: ModalitySpec) -> CheckOutcome:
    """REQUIRED_MODALITIES: every required observation stream is present with at least one sample."""
    problems = []
    for name in spec.required:
        stream = raw.observations.get(name)
        if stream is None or len(stream) == 0:
            what = "is missing" if stream is None else "has no samples"
            problems.append(f"{name} {what}: record it or mark it optional in conf/modalities.yaml")
    passed = not problems
    detail = f"all {len(spec.required)} required streams present" if passed else "; ".join(problems)
    missing = float(len(problems))
    result = CheckResult(Check.REQUIRED_MODALITIES, passed, missing, 0.0, Severity.REJECT, detail)
    return CheckOutcome(result, {"missing_required": len(problems)})


def check_finite(raw: RawEpisode, cfg: ValidationConfig) -> CheckOutcome:
    """FINITE: NaN/inf values per float stream (observations and actions).

    ``max_nonfinite`` is an allowance per stream (``ValidationConfig``), so the value compared with it
    is the worst stream's count; the episode total is in metrics.
    """
    counts: dict[str, int] = {}
    problems = []
    for label, stream in _labelled(raw):
        if not np.issubdtype(stream.data.dtype, np.floating):
            continue  # integer images and depth cannot hold NaN
        if is_frame_stream(stream.name, stream.data.ndim):  # every frame's count, also of frames not held
            n = int(stream.frame_summary().nonfinite.sum())
        else:
            n = int(stream.data.size - np.count_nonzero(np.isfinite(stream.data)))
        counts[label] = n
        if n > cfg.max_nonfinite:
            problems.append(
                f"{label}: {n} NaN/inf values in {len(stream)} samples; find where the recorder or "
                f"driver writes them (sensor dropout, division by zero) and re-record"
            )
    value = float(max(counts.values(), default=0))
    passed = not problems
    detail = f"{len(counts)} float streams checked" if passed else "; ".join(problems)
    result = CheckResult(Check.FINITE, passed, value, float(cfg.max_nonfinite), Severity.REJECT, detail)
    return CheckOutcome(result, {"nonfinite": counts, "nonfinite_total": sum(counts.values())})


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """Length and start index of the longest run of True in a (N,) bool array; (0, -1) if none."""
    if not mask.any():
        return 0, -1
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))  # (N+1,) +1 run starts, -1 ends
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # (R,) each
    i = int(np.argmax(ends - starts))
    return int(ends[i] - starts[i]), int(starts[i])


def check_black_frames(raw: RawEpisode, spec: ModalitySpec, cfg: ValidationConfig) -> CheckOutcome:
    """BLACK_FRAMES: per rgb stream, the longest run of consecutive black frames in arrival order.

    A frame is black when its mean intensity (all pixels and channels, 0-255) is at most
    ``black_frame_max_mean``; a few black frames (auto-exposure) are allowed, a run longer than
    ``max_black_run`` rejects.
    """
    summary: dict[str, dict[str, int]] = {}
    problems = []
    for name, stream in raw.observations.items():
        if len(stream) == 0 or modality_kind(name, stream, spec) is not ModalityKind.RGB:
            continue
        means = stream.frame_summary().mean  # (N,) mean intensity per frame
        black = means <= cfg.black_frame_max_mean  # (N,)
        run, start = _longest_run(black)
        summary[name] = {"black": int(black.sum()), "longest_run": run}
        if run > cfg.max_black_run:
            problems.append(
                f"{name}: {run} consecutive black frames (mean intensity <= {fmt(cfg.black_frame_max_mean)}) "
                f"from frame {start}, {int(black.sum())} black in all; check the camera (lens cap, "
                f"exposure, cable) and re-record"
            )
    value = float(max((s["longest_run"] for s in summary.values()), default=0))
    passed = not problems
    detail = f"{len(summary)} rgb streams checked" if passed else "; ".join(problems)
    result = CheckResult(Check.BLACK_FRAMES, passed, value, float(cfg.max_black_run), Severity.REJECT, detail)
    return CheckOutcome(result, {"black_frames": summary})


def check_ft_saturation(raw: RawEpisode, cfg: ValidationConfig, ft_range: Sequence[float] | None) -> CheckOutcome:
    """FT_SATURATION: fraction of force-torque samples with any axis at or beyond the sensor range.

    Args:
        raw: The episode.
        cfg: Thresholds.
        ft_range: Per-axis ``|raw reading|`` limit from the calibration (``force_torque.range``).

    """
    threshold = cfg.ft_saturation_max_fraction

    def result(passed: bool, value: float | None, detail: str) -> CheckResult:
        return CheckResult(Check.FT_SATURATION, passed, value, threshold, Severity.REJECT, detail)

    stream = raw.observations.get(FT_STREAM)
    if stream is None:
        return CheckOutcome(result(True, None, f"no {FT_STREAM} stream"), {"ft_saturation": None})
    if ft_range is None:
        return CheckOutcome(result(True, None, "no range in calibration"), {"ft_saturation": None})
    if len(stream) == 0:
        return CheckOutcome(result(True, None, f"{FT_STREAM} has no samples"), {"ft_saturation": None})
    data = np.asarray(stream.data, dtype=np.float64).reshape(len(stream), -1)  # (N, 6) raw readings
    limit = np.asarray(ft_range, dtype=np.float64).reshape(-1)  # (6,)
    if data.shape[1] != limit.size:
        detail = (
            f"{FT_STREAM} has {data.shape[1]} axes but the calibration's force_torque.range has "
            f"{limit.size}; fix the range in the calibration"
        )
        return CheckOutcome(result(False, None, detail), {"ft_saturation": None})
    saturated = np.abs(data) >= limit  # (N, 6); NaN compares False and is FINITE's business
    hit = saturated.any(axis=1)  # (N,)
    fraction = float(hit.mean())
    names = stream.attrs.get("names")
    axes = (
        list(names)
        if names is not None and len(names) == limit.size
        else (list(_FT_AXES) if limit.size == len(_FT_AXES) else [str(i) for i in range(limit.size)])
    )
    per_axis = {str(a): int(n) for a, n in zip(axes, saturated.sum(axis=0), strict=True)}
    metrics = {"ft_saturation": {"saturated": int(hit.sum()), "fraction": fraction, "per_axis": per_axis}}
    if fraction <= threshold:
        return CheckOutcome(result(True, fraction, f"{int(hit.sum())} of {len(stream)} samples saturated"), metrics)
    axes_text = ", ".join(f"{a}: {n}" for a, n in per_axis.items() if n)
    detail = (
        f"{FT_STREAM}: {int(hit.sum())} of {len(stream)} samples ({fraction:.2%}) at or beyond the sensor "
        f"range ({axes_text}); the contact was harder than the sensor measures: re-record with gentler "
        f"contact, or check force_torque.range in the calibration"
    )
    return CheckOutcome(result(False, fraction, detail), metrics)


def depth_completion(raw: RawEpisode, spec: ModalitySpec) -> dict[str, np.ndarray]:
    """Per depth stream, the fraction of pixels with a return (non-zero) in each frame.

    Returns:
        Stream name -> (N,) float64 in [0, 1], arrival order (index it like the raw stream).

    """
    out = {}
    for name, stream in raw.observations.items():
        if modality_kind(name, stream, spec) is not ModalityKind.DEPTH:
            continue
        if len(stream) == 0:
            out[name] = np.zeros(0, dtype=np.float64)  # (0,) reshape(0, -1) cannot infer a width
            continue
        pixels = int(np.prod(stream.data.shape[1:], dtype=np.int64))  # H*W
        out[name] = stream.frame_summary().nonzero.astype(np.float64) / max(pixels, 1)  # (N,)
    return out


def _completion_summary(completion: Mapping[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    return {
        name: {
            "frames": int(c.size),
            "mean": float(c.mean()) if c.size else None,
            "min": float(c.min()) if c.size else None,
        }
        for name, c in completion.items()
    }


def validate(
    raw: RawEpisode,
    spec: ModalitySpec,
    cfg: ValidationConfig,
    clock_offsets: Mapping[str, int],
    *,
    ft_range: Sequence[float] | None = None,
) -> ValidationResult:
    """Run every check on one raw episode.

    Args:
        raw: The episode as read.
        spec: The modality spec (required streams, kinds).
        cfg: Thresholds.
        clock_offsets: Stream name -> ``clock_offset_ns`` (``Calibration.clock_offsets()``).
        ft_range: ``force_torque.range`` from the calibration; None skips the saturation check.

    Returns:
        One result per check (all run, whatever fails), metrics and depth completion.

    """
    timings = stream_timings(raw, clock_offsets)
    outcomes = [
        check_required(raw, spec),
        check_finite(raw, cfg),
        check_black_frames(raw, spec, cfg),
        check_ft_saturation(raw, cfg, ft_range),
        check_sample_count(timings, cfg),
        check_monotonic(timings, cfg),
        check_discrepancy(timings, spec, cfg),
        check_longest_gap(timings, cfg),
        check_causality(timings, cfg),
        check_timeline(timings, spec, cfg),
    ]
    completion = depth_completion(raw, spec)
    metrics: dict[str, Any] = {
        "sample_counts": {name: int(t.mapped_ns.size) for name, t in timings.items()},
        "unique_samples": {name: int(t.clean_ns.size) for name, t in timings.items()},
    }
    for outcome in outcomes:
        metrics.update(outcome.metrics)  # every check writes its own keys
    metrics["depth_completion"] = _completion_summary(completion)
    return ValidationResult(checks=tuple(o.result for o in outcomes), metrics=metrics, depth_completion=completion)
