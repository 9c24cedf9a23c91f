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
from scipy.ndimage import median_filter
from scipy.signal import correlate, correlation_lags

from tasks.validate_timing import CheckResult
from tasks.vocab import NS_PER_S, Check, Severity

STAGE_VERSION = 1

REASON_OK = "ok"
REASON_NO_OVERLAP = "no overlap"
REASON_NO_VARIATION = "no variation"
REASON_LOW_CORRELATION = "low correlation"
REASON_AT_LIMIT = "at max_lag_s limit"

#: Width of the force departure's ramp above its threshold, as a share of the threshold.
CONTACT_RAMP = 0.25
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
        camera_lag_threshold_s: Largest |lag| of a camera vs the commanded motion that passes (beyond the
            robot's own response when that is given).
        camera_min_judged_correlation: A camera lag whose correlation peak is below this is reported but
            never flags (a weak motion proxy, e.g. frame differences of a wrist camera).
        contact_half_window_s: Half-width of the window around each finger contact the force is read in.
        contact_baseline_s: The first part of that window, where the free-space force level and spread are taken.
        contact_smooth_s: Median filter applied to the force before the departure is measured.
        contact_envelope_factor: The force has departed from free space once it is this many times
            farther from the free-space level than free space itself went during the baseline.
        contact_k_sigma: ... and at least this many robust noise sigmas.
    """

    resample_hz: float = 1000.0
    max_lag_s: float = 0.3
    min_correlation: float = 0.3
    force_lag_threshold_s: float = 0.03
    camera_lag_threshold_s: float = 0.05
    camera_min_judged_correlation: float = 0.7
    contact_half_window_s: float = 0.3
    contact_baseline_s: float = 0.12
    contact_smooth_s: float = 0.015
    contact_envelope_factor: float = 2.0
    contact_k_sigma: float = 5.0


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
    """Drop samples with any non-finite value and sort by time; ``x`` is (N,) or (N, C)."""
    ts_ns = np.asarray(ts_ns, dtype=np.int64).ravel()  # (N,)
    x = np.asarray(x, dtype=np.float64)
    x = x.ravel() if x.ndim <= 1 else x  # (N,) or (N, C)
    if ts_ns.shape[0] != x.shape[0]:
        raise ValueError(f"timestamps {ts_ns.shape} and values {x.shape} differ in length")
    keep = np.isfinite(x) if x.ndim == 1 else np.isfinite(x).all(axis=1)  # (N,)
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


def finger_contact_times(width_ns: np.ndarray, width: np.ndarray, close_ns: np.ndarray) -> np.ndarray:
    """When the closing fingers met the object, to a fraction of a sample: the knee of ramp and plateau.

    A parallel gripper closes at constant speed and stops when the pads meet the object, so its
    width is a straight ramp down and then a plateau. Around each close event (e.g. from
    ``features.grasp_events_native``) the ramp samples between 20% and 80% of the travel are fitted
    with a line and the plateau level is the median width after the event; the knee is where the
    line meets the plateau. Without enough ramp samples the event time itself is kept.

    Args:
        width_ns: (N,) int64 host times of the width samples, sorted.
        width: (N,) finger opening, m.
        close_ns: (K,) int64 close-event times (threshold crossings near the contact).

    Returns:
        (K,) int64 contact times in host ns.
    """
    width_ns = np.asarray(width_ns, dtype=np.int64)  # (N,)
    width = np.asarray(width, dtype=np.float64)  # (N,)
    out = np.asarray(close_ns, dtype=np.int64).copy()  # (K,)
    for k, t_ev in enumerate(out.tolist()):
        rel = (width_ns - t_ev).astype(np.float64) / NS_PER_S  # (N,) s after the event
        before, after = (rel > -0.5) & (rel < 0.0), (rel > 0.03) & (rel < 0.3)
        if before.sum() < 3 or after.sum() < 3:
            continue
        plateau = float(np.median(width[after]))
        travel = float(width[before].max()) - plateau
        if travel <= 0:
            continue
        ramp = (rel > -0.5) & (rel < 0.02) & (width > plateau + 0.2 * travel) & (width < plateau + 0.8 * travel)
        if ramp.sum() < 2:
            continue
        slope, icpt = np.polyfit(rel[ramp], width[ramp], 1)
        if slope >= 0:
            continue
        knee_s = (plateau - icpt) / slope
        if abs(knee_s) < 0.1:  # a knee far from the crossing means the fit saw something else
            out[k] = t_ev + round(knee_s * NS_PER_S)
    return out


def force_departure(
    ft_ns: np.ndarray, force: np.ndarray, center_ns: int, params: LagParams
) -> tuple[np.ndarray, np.ndarray] | None:
    """Has the force left its free-space level yet? A latched 0..1 signal on a grid around one contact.

    The force vector (or magnitude) is resampled at ``resample_hz`` over ``center +- contact_half_window_s``
    and median-filtered over ``contact_smooth_s`` (isolated spikes of a few ms, which real sensors and
    physics engines both produce, vanish; a step keeps its edge); its free-space level is the median
    over the first ``contact_baseline_s``, and ``d(t)`` is the distance from that level. Free space
    itself strays from the level (noise, the transients a new command at the control rate causes):
    the threshold ``t0`` is ``contact_envelope_factor`` times the largest ``d`` over the baseline (at
    least ``contact_k_sigma`` robust sigmas). The signal is ``(d - t0) / (CONTACT_RAMP t0)`` clipped to
    [0, 1] (a narrow ramp, so the step sits at the threshold crossing, sub-sample, whatever the
    transient's size) and
    latched by a running maximum, so it is a soft step at the force onset whatever the transient does afterwards (a
    ringing contact crosses zero; a latched departure does not).

    Args:
        ft_ns: (N,) int64 host times of the force-torque samples.
        force: (N, 3) force vectors, or (N,) magnitudes.
        center_ns: The window's centre (a finger contact), host ns.
        params: Window, baseline, smoothing and k.

    Returns:
        ``(grid_ns (M,), signal (M,))``, or None when the force stream does not cover the window.
    """
    ft_ns, force = _clean(ft_ns, force)
    force = force[:, None] if force.ndim == 1 else force  # (N, C)
    half = round(params.contact_half_window_s * NS_PER_S)
    if ft_ns.size < 3 or ft_ns[0] > center_ns - half or ft_ns[-1] < center_ns + half:
        return None
    step_ns = NS_PER_S / params.resample_hz
    n = int(2 * half // step_ns) + 1
    grid = center_ns - half + np.round(np.arange(n) * step_ns).astype(np.int64)  # (n,)
    size = max(1, round(params.contact_smooth_s * params.resample_hz)) | 1  # odd
    fs = np.stack(
        [median_filter(resample(ft_ns, force[:, c], grid), size=size, mode="nearest") for c in range(force.shape[1])]
    )  # (C, n)
    nb = max(size + 3, round(params.contact_baseline_s * params.resample_hz))
    level = np.median(fs[:, :nb], axis=1)  # (C,)
    d = np.linalg.norm(fs - level[:, None], axis=0)  # (n,)
    envelope = float(d[:nb].max())  # how far free space itself strays (noise, control-rate transients)
    spread = 1.4826 * float(np.median(np.abs(d[:nb] - np.median(d[:nb]))))
    floor = max(params.contact_k_sigma * spread, 1e-9 * max(1.0, float(np.abs(level).max())))
    t0 = max(params.contact_envelope_factor * envelope, floor)
    dep = np.clip((d - t0) / (CONTACT_RAMP * t0), 0.0, 1.0)  # (n,) 0 up to t0, 1 from (1 + ramp) t0
    dep[:nb] = 0.0  # the baseline itself defines "not yet"
    return grid, np.maximum.accumulate(dep)


def force_contact_lag_at_contacts(
    ft_ns: np.ndarray, force: np.ndarray, contact_ns: np.ndarray, params: LagParams
) -> tuple[CheckResult, dict[str, Any]]:
    """Force-torque vs the fingers' contact with the object: the lag of the force onset, per contact.

    The visible contact is a step at each finger contact (``finger_contact_times``); the force side
    is its latched departure from free space (``force_departure``). The two are cross-correlated on
    a ``resample_hz`` grid (``estimate_lag``, sub-sample by the parabola) within
    ``max_lag_s`` (at most the window minus its baseline). The value is the median over contacts.

    Args:
        ft_ns: (N,) int64 host-ns times of the (raw-rate) force-torque stream.
        force: (N, 3) force vectors (or (N,) magnitudes), zero-compensated.
        contact_ns: (K,) int64 finger contact times.
        params: Lag settings; ``force_lag_threshold_s`` is the limit.

    Returns:
        The result (value: median lag of the force behind the contacts in s, None without a
        measurable contact) and metrics ``lag_s``, ``correlation``, ``reason``, ``contacts`` (one
        ``{"t_ns", "lag_s", "correlation", "reason"}`` per contact).
    """
    reach = params.contact_half_window_s - params.contact_baseline_s - 0.01
    p = LagParams(**{**params.__dict__, "max_lag_s": min(params.max_lag_s, reach)})
    per: list[dict[str, Any]] = []
    for t_k in np.asarray(contact_ns, dtype=np.int64).tolist():
        dep = force_departure(ft_ns, force, t_k, p)
        if dep is None:
            per.append({"t_ns": t_k, "lag_s": None, "correlation": 0.0, "reason": REASON_NO_OVERLAP})
            continue
        grid, signal = dep
        est = estimate_lag(grid, (grid >= t_k).astype(np.float64), grid, signal, p)
        per.append({"t_ns": t_k, **_metrics(est)})
    lags = [c["lag_s"] for c in per if c["lag_s"] is not None]
    if not per:
        est = LagEstimate(None, 0.0, "no finger contact")
    elif not lags:
        est = LagEstimate(None, max(c["correlation"] for c in per), per[0]["reason"])
    else:
        lag = float(np.median(lags))
        limit = any(c["reason"] == REASON_AT_LIMIT for c in per)
        corr = float(np.median([c["correlation"] for c in per if c["lag_s"] is not None]))
        est = LagEstimate(lag, corr, REASON_AT_LIMIT if limit else REASON_OK)
    summary = "" if est.lag_s is None else _describe("the force onset", "the finger contact", est.lag_s)
    if est.lag_s is not None:
        summary += f" (median of {len(lags)} contact(s))"
    remedy = "check force_torque.clock_offset_ns in the calibration and the sensor's timestamps"
    result, metrics = _lag_result(Check.FORCE_CONTACT_LAG, est, params.force_lag_threshold_s, summary, remedy)
    metrics["contacts"] = per
    return result, metrics


def camera_action_lag_check(
    camera_ns: np.ndarray,
    camera_motion: np.ndarray,
    action_ns: np.ndarray,
    action_motion: np.ndarray,
    params: LagParams,
    *,
    control_hz: float = 10.0,
    camera: str = "camera",
    robot_lag_s: float | None = None,
) -> tuple[CheckResult, dict[str, Any]]:
    """Check that motion seen by a camera follows the commanded motion without a lag.

    A camera lagging by whole control steps is a known rig defect, so the lag is also reported in steps.
    A commanded target always leads the arm's motion by the controller's response (``robot_lag_s``,
    e.g. the measured joint motion's lag behind the command); when given, the check judges the
    camera's own delay, ``lag_s - robot_lag_s``, and the lag in steps stays the whole camera-action lag.

    Args:
        camera_ns: (N,) int64 host-ns frame times.
        camera_motion: (N,) motion signal derived from the frames (e.g. mean optical-flow magnitude).
        action_ns: (M,) int64 host-ns times of the commanded motion.
        action_motion: (M,) commanded-motion signal (e.g. commanded speed).
        params: Lag settings; ``camera_lag_threshold_s`` is the limit.
        control_hz: Control rate the whole-step lag is counted in.
        camera: Camera stream name, used in the detail.
        robot_lag_s: The arm's own lag behind the command, subtracted before judging (None: judge ``lag_s``).

    Returns:
        The result (value: the camera's delay in s, ``lag_s - robot_lag_s`` (or ``lag_s``), None when
        not measured; flagged when ``|value| > camera_lag_threshold_s`` and the correlation is at least
        ``camera_min_judged_correlation``) and metrics ``lag_s``,
        ``correlation``, ``reason``, ``lag_steps`` (``round(lag_s * control_hz)``, None without a
        lag), ``control_hz``, ``robot_lag_s`` and ``camera_delay_s``.
    """
    est = estimate_lag(action_ns, action_motion, camera_ns, camera_motion, params)
    steps = None if est.lag_s is None else round(est.lag_s * control_hz)
    judged = est
    summary = ""
    if est.lag_s is not None:
        unit = "step" if abs(steps) == 1 else "steps"
        summary = (
            f"{_describe(camera, 'the commanded motion', est.lag_s)} ({steps} control {unit} at {control_hz:g} Hz)"
        )
        if robot_lag_s is not None:
            judged = LagEstimate(est.lag_s - robot_lag_s, est.correlation, est.reason)
            summary += f"; the arm itself follows the command by {robot_lag_s * 1000:.0f} ms, so " + _describe(
                camera, "the arm", judged.lag_s
            )
    remedy = f"check cameras.{camera}.clock_offset_ns in the calibration and the camera's frame timestamps"
    result, metrics = _lag_result(Check.CAMERA_ACTION_LAG, judged, params.camera_lag_threshold_s, summary, remedy)
    if est.lag_s is not None and est.correlation < params.camera_min_judged_correlation:
        # a weakly correlated motion proxy measures a lag, but is not evidence enough to flag on
        detail = (
            f"{summary} (correlation {est.correlation:.2f}, below {params.camera_min_judged_correlation:g}: "
            "reported, not judged)"
        )
        result = CheckResult(
            Check.CAMERA_ACTION_LAG, True, judged.lag_s, params.camera_lag_threshold_s, Severity.FLAG, detail
        )
    metrics.update(
        lag_s=est.lag_s,
        lag_steps=steps,
        control_hz=float(control_hz),
        robot_lag_s=robot_lag_s,
        camera_delay_s=judged.lag_s,
    )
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
    "finger_contact_times",
    "force_contact_lag_at_contacts",
    "force_departure",
    "resample",
]
