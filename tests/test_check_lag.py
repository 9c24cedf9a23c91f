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
    finger_contact_times,
    force_contact_lag_at_contacts,
    force_departure,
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


CONTACT_S = 4.2371  # true finger contact, s after T0 (not on any sample)


def gripper_width(contact_s: float = CONTACT_S, obj_w: float = 0.046, speed: float = 0.1):
    """100 Hz width: open, a constant-speed ramp down, a plateau at the object from ``contact_s``."""
    ts = stamps(100.0, 8.0, start_s=0.0023)
    t = secs(ts)
    w = np.clip(obj_w + speed * (contact_s - t), obj_w, 0.08)  # (N,)
    return ts, w


def contact_force(lag_s: float, seed: int = 0, spikes: bool = True):
    """1 kHz force vectors: free-space noise (+ a 20 Hz train of control-rate jolts), a ringing grasp at
    ``CONTACT_S + lag_s``, and the object's weight from 0.3 s later."""
    rng = np.random.default_rng(seed)
    ts = stamps(1000.0, 8.0, start_s=0.0007)
    t = secs(ts)
    f = rng.normal(0.0, 0.07, (t.size, 3))  # (N, 3)
    f[:, 2] += 0.4  # an uncompensated offset: the level is measured, not assumed to be 0
    if spikes:
        jolt = np.zeros(t.size)
        for tj in np.arange(0.05, 8.0, 0.05):
            dt = t - tj
            jolt += 6.0 * np.exp(-np.clip(dt, 0.0, None) / 0.003) * (dt >= 0)
        f[:, 1] += jolt
    dt = np.clip(t - (CONTACT_S + lag_s), 0.0, None)
    on = t >= CONTACT_S + lag_s
    f[:, 1] += on * 2.5 * np.exp(-dt / 0.04) * np.sin(2 * np.pi * 18.0 * dt)
    f[:, 2] += (t >= CONTACT_S + lag_s + 0.3) * 3.0
    return ts, f


def test_finger_contact_is_the_knee_of_ramp_and_plateau():
    ts, w = gripper_width()
    crossing = ts[np.argmax(w <= 0.0465)]  # a threshold crossing just before the contact
    (knee,) = finger_contact_times(ts, w, np.array([crossing]))
    assert knee == pytest.approx(T0 + round(CONTACT_S * 1e9), abs=1000)  # within 1 us


def test_finger_contact_without_a_ramp_keeps_the_event_time():
    ts = stamps(100.0, 2.0)
    w = np.full(ts.size, 0.03)  # already closed: no ramp to fit
    np.testing.assert_array_equal(finger_contact_times(ts, w, ts[[50]]), ts[[50]])


def test_force_departure_is_a_latched_step_at_the_onset():
    ts, f = contact_force(0.0)
    grid, dep = force_departure(ts, f, T0 + round(CONTACT_S * 1e9), P)
    rel = (grid - T0) / 1e9 - CONTACT_S
    assert dep[rel < -0.002].max() == 0.0  # free space, jolts included, never departs
    assert dep[rel > 0.008].min() > 0.3  # departed within 8 ms of the onset
    assert dep[rel > 0.02].min() == dep.max() > 0.5  # and latched through the ring's zero crossings
    assert np.all(np.diff(dep) >= 0)
    # without the jolts free space strays less, so the same ring departs fully
    _, quiet = force_departure(*contact_force(0.0, spikes=False), T0 + round(CONTACT_S * 1e9), P)
    assert quiet[rel < -0.002].max() == 0.0 and quiet[rel > 0.01].min() == 1.0


def test_force_departure_needs_the_window_covered():
    ts, f = contact_force(0.0)
    assert force_departure(ts, f, ts[100], P) is None


@pytest.mark.parametrize("spikes", [False, True])
@pytest.mark.parametrize("lag", [0.0, 0.012, 0.060, -0.045])
def test_force_lag_at_contacts_recovers_the_delay(lag, spikes):
    ts_w, w = gripper_width()
    contacts = finger_contact_times(ts_w, w, ts_w[[np.argmax(w <= 0.0465)]])
    ts, f = contact_force(lag, spikes=spikes)
    result, metrics = force_contact_lag_at_contacts(ts, f, contacts, P)
    assert result.name == Check.FORCE_CONTACT_LAG and result.severity == Severity.FLAG
    # the onset is where the ring first clears free space's own excursions: within ~1 ms of the true
    # contact, within ~6 ms when 6 N control-rate jolts (2.4x the ring) set that threshold high
    assert result.value == pytest.approx(lag, abs=7e-3 if spikes else 1.5e-3)
    assert result.passed is (abs(lag) <= 0.03) and result.threshold == 0.03
    assert metrics["reason"] == REASON_OK and metrics["correlation"] > 0.9
    assert len(metrics["contacts"]) == 1 and metrics["contacts"][0]["t_ns"] == int(contacts[0])
    json.dumps({**result.to_json(), **metrics})


def test_force_lag_detail_names_the_direction_and_the_fix():
    ts_w, w = gripper_width()
    contacts = finger_contact_times(ts_w, w, ts_w[[np.argmax(w <= 0.0465)]])
    late, _ = force_contact_lag_at_contacts(*contact_force(0.060, spikes=False), contacts, P)
    assert late.detail.startswith("the force onset lags the finger contact by 61 ms (median of 1 contact(s)): ")
    assert "force_torque.clock_offset_ns" in late.detail and "|value| > threshold 0.03" in late.reason()
    early, _ = force_contact_lag_at_contacts(*contact_force(-0.045, spikes=False), contacts, P)
    assert early.detail.startswith("the force onset leads the finger contact by 44 ms")


def test_force_lag_median_over_two_contacts():
    ts_w, w = gripper_width()
    c = finger_contact_times(ts_w, w, ts_w[[np.argmax(w <= 0.0465)]])[0]
    ts, f = contact_force(0.060, spikes=False)
    ts2, f2 = contact_force(0.060, seed=1, spikes=False)
    shift = 2_000_000_000  # a second grasp 2 s later: same shape
    later = np.searchsorted(ts, c + shift - 500_000_000)
    f[later:] = f2[: ts.size - later] + 0.0
    _, metrics = force_contact_lag_at_contacts(ts, f, np.array([c, c + shift]), P)
    assert [m["t_ns"] for m in metrics["contacts"]] == [int(c), int(c + shift)]


def test_no_finger_contact_is_not_measured_and_passes():
    ts, f = contact_force(0.0)
    result, metrics = force_contact_lag_at_contacts(ts, f, np.zeros(0, dtype=np.int64), P)
    assert result.passed and result.value is None and metrics["contacts"] == []
    assert result.detail == "lag not measured: no finger contact (correlation 0.00)"


def test_force_stream_not_covering_the_contact_is_not_measured():
    ts, f = contact_force(0.0)
    result, metrics = force_contact_lag_at_contacts(ts, f, np.array([ts[-1] + 10**9]), P)
    assert result.passed and result.value is None and metrics["reason"] == REASON_NO_OVERLAP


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


def test_camera_delay_beyond_the_arm_response_is_judged():
    # the camera lags the command by 170 ms; the arm itself follows the command by 140 ms
    result, metrics = camera_action_lag_check(*camera_case(0.17), P, robot_lag_s=0.14, camera="rgb_primary")
    assert metrics["lag_s"] == pytest.approx(0.17, abs=2e-3) and metrics["lag_steps"] == 2
    assert result.value == pytest.approx(0.03, abs=2e-3) and metrics["camera_delay_s"] == result.value
    assert metrics["robot_lag_s"] == 0.14 and result.passed
    assert result.detail == (
        f"rgb_primary lags the commanded motion by {metrics['lag_s'] * 1000:.0f} ms (2 control steps at 10 Hz); "
        f"the arm itself follows the command by 140 ms, so rgb_primary lags the arm by {result.value * 1000:.0f} ms, "
        f"within 50 ms (correlation {metrics['correlation']:.2f})"
    )
    late, _ = camera_action_lag_check(*camera_case(0.25), P, robot_lag_s=0.11)
    assert not late.passed and late.value == pytest.approx(0.14, abs=2e-3)


def test_weakly_correlated_camera_lag_is_reported_not_judged():
    strict = LagParams(camera_min_judged_correlation=1.01)  # no estimate is that good
    result, metrics = camera_action_lag_check(*camera_case(0.25), strict, robot_lag_s=0.11, camera="rgb_wrist")
    assert result.passed and result.value == pytest.approx(0.14, abs=2e-3)
    assert metrics["camera_delay_s"] == result.value and metrics["lag_steps"] == 2
    assert result.detail.endswith("below 1.01: reported, not judged)")
