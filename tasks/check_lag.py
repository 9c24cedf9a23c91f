"""Time-lag estimates between two signals with sub-step resolution, and the two lag checks built on them.

Both signals are resampled linearly onto one uniform grid over their common span, z-normalised, and
cross-correlated (``scipy.signal.correlate``); each lag is normalised by the energies of the two
overlapping parts, so every value is a correlation in [-1, 1] with no taper toward long lags. The
peak within ``max_lag_s`` is refined by a parabola through its 3 samples.

Sign convention: ``lag_s > 0`` means signal b lags signal a (b's events happen later than a's).

A peak on the edge of the lag window means the true lag is at least that far out: the estimate is
then clipped to the window edge (``reason == REASON_AT_LIMIT``) rather than reported as a wrong
in-range lag, so a check still flags it. Timestamps are int64 host ns; they are made relative to the
grid start in int64 before any float conversion, so epoch-sized stamps lose no precision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import correlate, correlation_lags

from tasks.validate_timing import CheckResult
from tasks.vocab import NS_PER_S, Check, Severity

STAGE_VERSION = 1

REASON_OK = "ok"
REASON_NO_OVERLAP = "no overlap"
REASON_NO_VARIATION = "no variation"
REASON_LOW_CORRELATION = "low correlation"
REASON_AT_LIMIT = "at max_lag_s limit"

#: Resampled samples needed for a parabolic peak (3 around it).
_MIN_SAMPLES = 3


@dataclass(frozen=True)
class LagParams:
    """Settings of the lag estimate and the two lag checks.

    Attributes:
        resample_hz: Rate of the common grid both signals are interpolated onto.
        max_lag_s: Largest |lag| searched; a peak on this edge is clipped to it.
        min_correlation: Peak correlation below which no lag is reported.
        force_lag_threshold_s: Largest |lag| of force-torque vs the visible contact that passes.
        camera_lag_threshold_s: Largest |lag| of a camera vs the commanded motion that passes.
    """

    resample_hz: float = 1000.0
    max_lag_s: float = 0.3
    min_correlation: float = 0.3
    force_lag_threshold_s: float = 0.03
    camera_lag_threshold_s: float = 0.05


@dataclass(frozen=True)
class LagEstimate:
    """One lag estimate.

    Attributes:
        lag_s: Lag of b behind a in seconds (> 0: b later), or None when it could not be measured.
        correlation: Normalised correlation at the peak in [-1, 1] (0.0 when nothing was correlated).
        reason: ``REASON_OK``, or why ``lag_s`` is None or clipped (one of the ``REASON_*`` names).
    """

    lag_s: float | None
    correlation: float
    reason: str


def resample(ts_ns: np.ndarray, x: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    """Linearly interpolate samples onto a grid (``np.interp``; held constant outside ``ts_ns``).

    Args:
        ts_ns: (N,) int64 increasing sample times in host ns.
        x: (N,) sample values.
        grid_ns: (M,) int64 times to interpolate at.

    Returns:
        (M,) float64 values at ``grid_ns``.
    """
    grid_ns = np.asarray(grid_ns, dtype=np.int64)  # (M,)
    if grid_ns.size == 0:
        return np.empty(0)
    ref = grid_ns[0]
    xp = (np.asarray(ts_ns, dtype=np.int64) - ref).astype(np.float64)  # (N,) ns after the grid start
    return np.interp((grid_ns - ref).astype(np.float64), xp, np.asarray(x, dtype=np.float64))  # (M,)


def _clean(ts_ns: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop non-finite samples and sort by time."""
    ts_ns = np.asarray(ts_ns, dtype=np.int64).ravel()  # (N,)
    x = np.asarray(x, dtype=np.float64).ravel()  # (N,)
    if ts_ns.shape != x.shape:
        raise ValueError(f"timestamps {ts_ns.shape} and values {x.shape} differ in length")
    keep = np.isfinite(x)  # (N,)
    ts_ns, x = ts_ns[keep], x[keep]
    order = np.argsort(ts_ns, kind="stable")  # (N',)
    return ts_ns[order], x[order]


def _zscore(x: np.ndarray) -> np.ndarray | None:
    """Mean 0, std 1; None when ``x`` is constant (up to rounding)."""
    std = float(np.std(x))
    if std <= 1e-12 * max(1.0, float(np.max(np.abs(x)))):
        return None
    return (x - np.mean(x)) / std  # (N,)


def estimate_lag(a_ns: np.ndarray, a: np.ndarray, b_ns: np.ndarray, b: np.ndarray, params: LagParams) -> LagEstimate:
    """Estimate how far signal b lags signal a.

    Both are resampled on a common uniform grid at ``resample_hz`` over their overlap and z-normalised;
    the cross-correlation at each lag is normalised by the energies of the overlapping parts and
    searched within ``|lag| <= max_lag_s`` (and at most half the overlap). The highest peak is refined
    by parabolic interpolation of the 3 samples around it.

    Args:
        a_ns: (Na,) int64 host-ns times of signal a.
        a: (Na,) values of signal a.
        b_ns: (Nb,) int64 host-ns times of signal b.
        b: (Nb,) values of signal b.
        params: Grid rate, lag window and correlation floor.

    Returns:
        The lag (> 0: b later than a). ``lag_s`` is None with reason ``REASON_NO_OVERLAP`` (fewer than
        3 grid samples in common), ``REASON_NO_VARIATION`` (a constant signal) or
        ``REASON_LOW_CORRELATION`` (peak below ``min_correlation``, including anti-correlation); a peak
        on the window edge is clipped to it with reason ``REASON_AT_LIMIT``.
    """
    a_ns, a = _clean(a_ns, a)
    b_ns, b = _clean(b_ns, b)
    if a_ns.size == 0 or b_ns.size == 0:
        return LagEstimate(None, 0.0, REASON_NO_OVERLAP)
    t0, t1 = max(a_ns[0], b_ns[0]), min(a_ns[-1], b_ns[-1])
    step_ns = NS_PER_S / params.resample_hz
    n = int((t1 - t0) // step_ns) + 1 if t1 >= t0 else 0
    if n < _MIN_SAMPLES:
        return LagEstimate(None, 0.0, REASON_NO_OVERLAP)
    grid_ns = t0 + np.round(np.arange(n) * step_ns).astype(np.int64)  # (n,)
    az, bz = _zscore(resample(a_ns, a, grid_ns)), _zscore(resample(b_ns, b, grid_ns))  # (n,) each
    if az is None or bz is None:
        return LagEstimate(None, 0.0, REASON_NO_VARIATION)

    # correlate(b, a)[k] = sum_n b[n + k] a[n]: peaks at k > 0 when b is a delayed copy of a.
    num = correlate(bz, az, mode="full")  # (2n-1,)
    ones = np.ones(n)  # (n,)
    energy_b = correlate(bz**2, ones, mode="full")  # (2n-1,) sum of b^2 over the overlap at each lag
    energy_a = correlate(ones, az**2, mode="full")  # (2n-1,) sum of a^2 over the overlap at each lag
    lags = correlation_lags(n, n, mode="full")  # (2n-1,)
    k_max = max(1, min(round(params.max_lag_s * params.resample_hz), n // 2))
    window = np.abs(lags) <= k_max  # (2n-1,)
    den = np.sqrt(np.clip(energy_a[window] * energy_b[window], 0.0, None))  # (2k+1,)
    corr = np.where(den > 0, num[window] / np.where(den > 0, den, 1.0), 0.0)  # (2k+1,)
    corr = np.clip(corr, -1.0, 1.0)  # (2k+1,)
    lags = lags[window]  # (2k+1,)

    i = int(np.argmax(corr))
    if i in (0, corr.size - 1):
        peak, delta = float(corr[i]), 0.0
    else:
        y0, y1, y2 = (float(v) for v in corr[i - 1 : i + 2])
        curvature = y0 - 2.0 * y1 + y2
        delta = 0.5 * (y0 - y2) / curvature if curvature < 0 else 0.0
        peak = float(np.clip(y1 - 0.25 * (y0 - y2) * delta, -1.0, 1.0))
    if peak < params.min_correlation:
        return LagEstimate(None, peak, REASON_LOW_CORRELATION)
    lag_s = (float(lags[i]) + delta) / params.resample_hz
    if i in (0, corr.size - 1):
        return LagEstimate(lag_s, peak, REASON_AT_LIMIT)
    return LagEstimate(lag_s, peak, REASON_OK)


def _metrics(est: LagEstimate) -> dict[str, Any]:
    return {"lag_s": est.lag_s, "correlation": float(est.correlation), "reason": est.reason}


def _describe(subject: str, reference: str, lag_s: float) -> str:
    """``"<subject> lags|leads <reference> by <n> ms"``."""
    verb = "lags" if lag_s >= 0 else "leads"
    return f"{subject} {verb} {reference} by {abs(lag_s) * 1000:.0f} ms"


def _lag_result(
    name: Check, est: LagEstimate, threshold: float, summary: str, remedy: str
) -> tuple[CheckResult, dict[str, Any]]:
    """Build the check result for a lag: fails when ``|lag| > threshold``; a None lag passes."""
    if est.lag_s is None:
        detail = f"lag not measured: {est.reason} (correlation {est.correlation:.2f})"
        return CheckResult(name, True, None, threshold, Severity.FLAG, detail), _metrics(est)
    passed = abs(est.lag_s) <= threshold
    limit = " (at least: the max_lag_s limit)" if est.reason == REASON_AT_LIMIT else ""
    if passed:
        detail = f"{summary}{limit}, within {threshold * 1000:g} ms (correlation {est.correlation:.2f})"
    else:
        detail = f"{summary}{limit}: {remedy}"
    comparison = None if passed else f"|value| > threshold {threshold:g}"
    result = CheckResult(name, passed, est.lag_s, threshold, Severity.FLAG, detail, comparison)
    return result, _metrics(est)


def force_contact_lag_check(
    ft_ns: np.ndarray, force_norm: np.ndarray, visual_ns: np.ndarray, visual_signal: np.ndarray, params: LagParams
) -> tuple[CheckResult, dict[str, Any]]:
    """Check that force-torque and a visual/kinematic contact signal agree in time.

    Args:
        ft_ns: (N,) int64 host-ns times of the force-torque stream.
        force_norm: (N,) force magnitude.
        visual_ns: (M,) int64 host-ns times of the contact signal.
        visual_signal: (M,) visual or kinematic contact signal.
        params: Lag settings; ``force_lag_threshold_s`` is the limit.

    Returns:
        The result (value: lag of the force behind the visual signal in s, or None; flagged when
        ``|value| > force_lag_threshold_s``) and metrics ``lag_s``, ``correlation``, ``reason``.
    """
    est = estimate_lag(visual_ns, visual_signal, ft_ns, force_norm, params)
    summary = "" if est.lag_s is None else _describe("force-torque", "the visible contact", est.lag_s)
    remedy = "check force_torque.clock_offset_ns in the calibration"
    return _lag_result(Check.FORCE_CONTACT_LAG, est, params.force_lag_threshold_s, summary, remedy)


def camera_action_lag_check(
    camera_ns: np.ndarray,
    camera_motion: np.ndarray,
    action_ns: np.ndarray,
    action_motion: np.ndarray,
    params: LagParams,
    *,
    control_hz: float = 10.0,
    camera: str = "camera",
) -> tuple[CheckResult, dict[str, Any]]:
    """Check that motion seen by a camera follows the commanded motion without a lag.

    A camera lagging by whole control steps is a known rig defect, so the lag is also reported in steps.

    Args:
        camera_ns: (N,) int64 host-ns frame times.
        camera_motion: (N,) motion signal derived from the frames (e.g. mean optical-flow magnitude).
        action_ns: (M,) int64 host-ns times of the commanded motion.
        action_motion: (M,) commanded-motion signal (e.g. commanded speed).
        params: Lag settings; ``camera_lag_threshold_s`` is the limit.
        control_hz: Control rate the whole-step lag is counted in.
        camera: Camera stream name, used in the detail.

    Returns:
        The result (value: lag of the camera behind the command in s, or None; flagged when
        ``|value| > camera_lag_threshold_s``) and metrics ``lag_s``, ``correlation``, ``reason``,
        ``lag_steps`` (``round(lag_s * control_hz)``, None without a lag) and ``control_hz``.
    """
    est = estimate_lag(action_ns, action_motion, camera_ns, camera_motion, params)
    steps = None if est.lag_s is None else round(est.lag_s * control_hz)
    summary = ""
    if est.lag_s is not None:
        unit = "step" if abs(steps) == 1 else "steps"
        summary = (
            f"{_describe(camera, 'the commanded motion', est.lag_s)} ({steps} control {unit} at {control_hz:g} Hz)"
        )
    remedy = f"check cameras.{camera}.clock_offset_ns in the calibration and the camera's frame timestamps"
    result, metrics = _lag_result(Check.CAMERA_ACTION_LAG, est, params.camera_lag_threshold_s, summary, remedy)
    metrics.update(lag_steps=steps, control_hz=float(control_hz))
    return result, metrics


__all__ = [
    "REASON_AT_LIMIT",
    "REASON_LOW_CORRELATION",
    "REASON_NO_OVERLAP",
    "REASON_NO_VARIATION",
    "REASON_OK",
    "STAGE_VERSION",
    "LagEstimate",
    "LagParams",
    "camera_action_lag_check",
    "estimate_lag",
    "force_contact_lag_check",
    "resample",
]
