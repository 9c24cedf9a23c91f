"""Lag estimates and lag checks on hand-built signals with a known delay."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt

from tasks.check_lag import (
    REASON_AT_LIMIT,
    REASON_LOW_CORRELATION,
    REASON_NO_OVERLAP,
    REASON_NO_VARIATION,
    REASON_OK,
    LagParams,
    camera_action_lag_check,
    estimate_lag,
    force_contact_lag_check,
    resample,
)
from tasks.vocab import Check, Severity

T0 = 1_796_000_000_000_000_000  # epoch-sized host ns, to catch float precision loss
BASE_HZ = 10_000.0  # the "continuous" signal is defined at 0.1 ms resolution
P = LagParams()


def smooth_noise(seed: int, seconds: float = 12.0, cutoff_hz: float = 8.0):
    """A callable t_s -> value: low-pass filtered white noise, linearly interpolated at 10 kHz."""
    rng = np.random.default_rng(seed)
    n = int(seconds * BASE_HZ)
    sos = butter(4, cutoff_hz, fs=BASE_HZ, output="sos")
    base = sosfiltfilt(sos, rng.standard_normal(n))  # (n,) zero-phase: no delay of its own
    t_base = np.arange(n) / BASE_HZ  # (n,)
    return lambda t_s: np.interp(t_s, t_base, base)


def stamps(rate_hz: float, seconds: float, start_s: float = 0.5, jitter_s: float = 0.0, seed: int = 1) -> np.ndarray:
    """(N,) int64 host-ns sample times from ``start_s`` at ``rate_hz``, optionally jittered."""
    t = start_s + np.arange(int(seconds * rate_hz)) / rate_hz  # (N,)
    if jitter_s:
        t = t + np.random.default_rng(seed).uniform(-jitter_s, jitter_s, t.size)
    return T0 + np.round(t * 1e9).astype(np.int64)


def secs(ts_ns: np.ndarray) -> np.ndarray:
    return (ts_ns - T0) / 1e9  # (N,) s since T0


def delayed_pair(
    lag_s: float, seed: int = 0, a_hz: float = 1000.0, b_hz: float = 1000.0, jitter_s: float = 0.0, cutoff_hz=8.0
):
    """Signal a and the same signal delayed by ``lag_s`` (b later when lag_s > 0)."""
    f = smooth_noise(seed, cutoff_hz=cutoff_hz)
    a_ns, b_ns = stamps(a_hz, 10.0), stamps(b_hz, 10.0, jitter_s=jitter_s)
    return a_ns, f(secs(a_ns)), b_ns, f(secs(b_ns) - lag_s)


# --- resample -----------------------------------------------------------------------------------


def test_resample_is_linear_and_exact_at_epoch_scale():
    ts = T0 + np.array([0, 10, 30], dtype=np.int64)
    out = resample(ts, np.array([0.0, 1.0, 3.0]), T0 + np.array([0, 5, 20, 30, 40], dtype=np.int64))
    np.testing.assert_allclose(out, [0.0, 0.5, 2.0, 3.0, 3.0])
    assert resample(ts, np.ones(3), np.array([], dtype=np.int64)).shape == (0,)


# --- estimate_lag: known delays -----------------------------------------------------------------


@pytest.mark.parametrize("lag", [0.037, -0.037, 0.0])
def test_whole_ms_delay_both_directions(lag):
    est = estimate_lag(*delayed_pair(lag), P)
    assert est.reason == REASON_OK
    assert est.lag_s == pytest.approx(lag, abs=1e-3)
    assert est.correlation > 0.99


@pytest.mark.parametrize("lag", [0.0374, -0.0374, 0.0126])
def test_sub_sample_delay_recovered_by_parabola(lag):
    est = estimate_lag(*delayed_pair(lag), P)
    assert est.lag_s == pytest.approx(lag, abs=3e-4)


def test_sign_convention_b_later_is_positive_and_swapping_negates():
    a_ns, a, b_ns, b = delayed_pair(0.05)
    forward, backward = estimate_lag(a_ns, a, b_ns, b, P), estimate_lag(b_ns, b, a_ns, a, P)
    assert forward.lag_s > 0 > backward.lag_s
    assert forward.lag_s == pytest.approx(-backward.lag_s, abs=1e-4)


def test_different_native_rates_with_jitter():
    # a at 1 kHz, b at 30 Hz with +-5 ms jitter on its (known) stamps.
    est = estimate_lag(*delayed_pair(0.06, a_hz=1000.0, b_hz=30.0, jitter_s=0.005), P)
    assert est.lag_s == pytest.approx(0.06, abs=5e-3)


def test_step_like_contact_spike_train_vs_smoothed_copy():
    rng = np.random.default_rng(3)
    onsets = np.sort(rng.uniform(0.5, 9.0, 8))  # contact events (s)
    t_base = np.arange(int(10.0 * BASE_HZ)) / BASE_HZ  # (n,)
    contact = np.zeros_like(t_base)  # (n,) 60 ms force pulses
    for t in onsets:
        contact[(t_base >= t) & (t_base < t + 0.06)] = 1.0
    kernel = np.exp(-0.5 * (np.arange(-600, 601) / 200.0) ** 2)  # (1201,) symmetric: sigma 20 ms
    visual = np.convolve(contact, kernel / kernel.sum(), mode="same")  # (n,) no delay of its own
    lag = 0.045
    ft_ns, vis_ns = stamps(1000.0, 9.5), stamps(30.0, 9.5, jitter_s=0.003)
    force = np.interp(secs(ft_ns) - lag, t_base, contact) * 40.0 + rng.normal(0, 0.5, ft_ns.size)  # (N,) N
    est = estimate_lag(vis_ns, np.interp(secs(vis_ns), t_base, visual), ft_ns, force, P)
    assert est.reason == REASON_OK
    assert est.lag_s == pytest.approx(lag, abs=3e-3)


def test_partial_overlap_and_nan_samples():
    a_ns, a, b_ns, b = delayed_pair(0.02)
    a[100:110] = np.nan  # dropped, not propagated
    est = estimate_lag(a_ns[:6000], a[:6000], b_ns[2000:], b[2000:], P)  # 4 s in common
    assert est.lag_s == pytest.approx(0.02, abs=1e-3)


# --- estimate_lag: the lag window ---------------------------------------------------------------


def test_lag_beyond_max_lag_on_a_smooth_signal_is_clipped_to_the_limit():
    # A slow signal keeps correlating more toward the true 0.4 s lag: the peak sits on the 0.3 s edge.
    f = smooth_noise(5, cutoff_hz=0.5)
    a_ns = stamps(1000.0, 10.0)
    for lag in (0.4, -0.4):
        est = estimate_lag(a_ns, f(secs(a_ns)), a_ns, f(secs(a_ns) - lag), P)
        assert est.reason == REASON_AT_LIMIT
        assert est.lag_s == pytest.approx(np.sign(lag) * P.max_lag_s)


def test_lag_beyond_max_lag_on_a_fast_signal_is_none_not_a_wrong_lag():
    est = estimate_lag(*delayed_pair(0.5), P)  # 8 Hz content decorrelates within 0.3 s
    assert est.lag_s is None
    assert est.reason == REASON_LOW_CORRELATION


def test_wider_window_finds_the_same_lag():
    est = estimate_lag(*delayed_pair(0.5), LagParams(max_lag_s=0.6))
    assert est.reason == REASON_OK
    assert est.lag_s == pytest.approx(0.5, abs=1e-3)


# --- estimate_lag: nothing to measure -----------------------------------------------------------


def test_constant_signal_has_no_variation():
    a_ns, a, b_ns, _ = delayed_pair(0.0)
    est = estimate_lag(a_ns, a, b_ns, np.full(b_ns.size, 3.0), P)
    assert (est.lag_s, est.reason) == (None, REASON_NO_VARIATION)


def test_unrelated_noise_is_below_min_correlation():
    a_ns = stamps(1000.0, 10.0)
    est = estimate_lag(a_ns, smooth_noise(10)(secs(a_ns)), a_ns, smooth_noise(11)(secs(a_ns)), P)
    assert (est.lag_s, est.reason) == (None, REASON_LOW_CORRELATION)
    assert abs(est.correlation) < P.min_correlation


def test_anti_correlated_copy_is_not_a_lag():
    a_ns, a, b_ns, b = delayed_pair(0.03)
    assert estimate_lag(a_ns, a, b_ns, -b, P).reason == REASON_LOW_CORRELATION


def test_disjoint_streams_have_no_overlap():
    a_ns = stamps(1000.0, 1.0)
    est = estimate_lag(a_ns, np.arange(a_ns.size, dtype=float), a_ns + 2 * 10**9, np.ones(a_ns.size), P)
    assert (est.lag_s, est.reason) == (None, REASON_NO_OVERLAP)


# --- the checks ---------------------------------------------------------------------------------


def force_case(lag: float):
    """Visual contact signal and the force norm lagging it by ``lag`` (args of the force check)."""
    vis_ns, vis, ft_ns, force = delayed_pair(lag, a_hz=30.0, b_hz=1000.0)
    return ft_ns, np.abs(force), vis_ns, np.abs(vis)


def test_force_lag_of_62_ms_is_flagged():
    result, metrics = force_contact_lag_check(*force_case(0.062), P)
    assert result.name == Check.FORCE_CONTACT_LAG and result.severity == Severity.FLAG
    assert not result.passed
    assert result.value == pytest.approx(0.062, abs=1e-3)
    assert result.threshold == 0.03
    assert result.detail == (
        "force-torque lags the visible contact by 62 ms: check force_torque.clock_offset_ns in the calibration"
    )
    assert metrics["lag_s"] == result.value and metrics["reason"] == REASON_OK and metrics["correlation"] > 0.9
    assert result.reason().startswith("force_contact_lag: value 0.06")
    json.dumps({**result.to_json(), **metrics})


def test_force_leading_is_flagged_on_absolute_value():
    result, _ = force_contact_lag_check(*force_case(-0.062), P)
    assert not result.passed and result.value == pytest.approx(-0.062, abs=1e-3)
    assert result.detail.startswith("force-torque leads the visible contact by 62 ms: ")
    assert "|value| > threshold 0.03" in result.reason()


def test_force_lag_of_10_ms_passes():
    result, metrics = force_contact_lag_check(*force_case(0.010), P)
    assert result.passed and result.value == pytest.approx(0.010, abs=1e-3)
    assert result.detail.startswith("force-torque lags the visible contact by 10 ms, within 30 ms")
    assert metrics["reason"] == REASON_OK


def test_force_lag_not_measured_passes_with_the_reason():
    ft_ns, force, vis_ns, _ = force_case(0.0)
    result, metrics = force_contact_lag_check(ft_ns, force, vis_ns, np.zeros(vis_ns.size), P)
    assert result.passed and result.value is None
    assert result.detail.startswith(f"lag not measured: {REASON_NO_VARIATION}")
    assert metrics == {"lag_s": None, "correlation": 0.0, "reason": REASON_NO_VARIATION}


def camera_case(lag: float, camera_hz: float = 30.0):
    """Commanded motion at the 10 Hz control rate (1.5 Hz content) and camera motion lagging it by ``lag``."""
    act_ns, act, cam_ns, cam = delayed_pair(lag, a_hz=10.0, b_hz=camera_hz, cutoff_hz=1.5)
    return cam_ns, cam, act_ns, act


def test_camera_lag_of_one_control_step():
    result, metrics = camera_action_lag_check(*camera_case(0.1), P, camera="rgb_primary")
    assert result.name == Check.CAMERA_ACTION_LAG and not result.passed
    # Linear interpolation of the 10 Hz command costs ~1 ms of accuracy, so the ms in the text is measured.
    assert result.value == pytest.approx(0.1, abs=2e-3) and result.threshold == 0.05
    assert metrics["lag_steps"] == 1 and metrics["control_hz"] == 10.0
    assert metrics["lag_s"] == result.value
    assert result.detail == (
        f"rgb_primary lags the commanded motion by {result.value * 1000:.0f} ms (1 control step at 10 Hz): "
        "check cameras.rgb_primary.clock_offset_ns in the calibration and the camera's frame timestamps"
    )


def test_camera_lag_in_steps_at_20_hz():
    _, metrics = camera_action_lag_check(*camera_case(0.1), P, control_hz=20.0)
    assert metrics["lag_steps"] == 2


def test_camera_in_sync_passes_with_zero_steps():
    result, metrics = camera_action_lag_check(*camera_case(0.0), P)
    assert result.passed and metrics["lag_steps"] == 0
    assert "(0 control steps at 10 Hz), within 50 ms" in result.detail


def test_force_lag_beyond_the_window_is_flagged_at_the_limit():
    f = smooth_noise(5, cutoff_hz=0.5)
    ft_ns, vis_ns = stamps(1000.0, 10.0), stamps(30.0, 10.0)
    result, metrics = force_contact_lag_check(ft_ns, f(secs(ft_ns) - 0.4), vis_ns, f(secs(vis_ns)), P)
    assert not result.passed and result.value == pytest.approx(P.max_lag_s)
    assert metrics["reason"] == REASON_AT_LIMIT
    assert result.detail.startswith("force-torque lags the visible contact by 300 ms (at least: the max_lag_s limit): ")
