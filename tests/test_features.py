import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tasks.features import (
    GraspEvents,
    contact_events,
    ee_velocity,
    grasp_events,
    joint_velocities,
    quality_metrics,
    savgol_derivative,
)

DT = 0.1  # 10 Hz control
MS = 1_000_000  # ns
T0 = 1_796_000_000_000_000_000  # ns since the epoch, like tests/factories.py


def _poses(pos: np.ndarray | None, rot: Rotation) -> np.ndarray:
    quat = rot.as_quat()  # (T, 4)
    pos = np.zeros((len(quat), 3)) if pos is None else pos  # (T, 3)
    return np.concatenate([pos, quat], axis=1)  # (T, 7)


def _lsq_reference(x: np.ndarray, dt: float, window: int, order: int) -> np.ndarray:
    """Independent SG: per step, fit a polynomial to the (end-clamped) window and differentiate it there."""
    n, h = len(x), window // 2
    out = np.empty(n)
    for i in range(n):
        lo = min(max(i - h, 0), n - window)
        k = np.arange(lo, lo + window) - i
        out[i] = np.polyfit(k * dt, x[lo : lo + window], order)[-2]
    return out


# --- Savitzky-Golay derivatives -------------------------------------------------------------------


def test_constant_velocity_is_exact_at_every_step():
    t = np.arange(40) * DT
    x = np.array([1.0, -2.0, 0.5]) + np.outer(t, [0.3, -0.2, 0.05])  # (T, 3)
    v = savgol_derivative(x, DT, window=11, order=3)
    np.testing.assert_allclose(v, np.tile([0.3, -0.2, 0.05], (40, 1)), rtol=0, atol=1e-12)


@pytest.mark.parametrize("order", [2, 3, 4])
def test_quadratic_is_exact_for_order_at_least_two(order):
    t = np.arange(50) * DT
    x = np.stack([1 + 0.3 * t - 0.7 * t**2, -2 + 0.1 * t + 0.25 * t**2], axis=1)  # (T, 2)
    v = savgol_derivative(x, DT, window=11, order=order)
    a = savgol_derivative(x, DT, window=11, order=order, deriv=2)
    # rounding only: values up to ~17 differenced over 0.1 s (and 0.01 s^2 for the 2nd derivative)
    np.testing.assert_allclose(v, np.stack([0.3 - 1.4 * t, 0.1 + 0.5 * t], axis=1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, np.tile([-1.4, 0.5], (50, 1)), rtol=0, atol=1e-10)


def test_quadratic_is_not_exact_for_order_one_at_the_ends():
    # order 1 is exact in the interior (symmetric window) but its end fit is a line: the bounds above bite
    t = np.arange(30) * DT
    v = savgol_derivative(0.5 * t**2, DT, window=11, order=1)
    assert np.max(np.abs(v[5:-5] - t[5:-5])) < 1e-12
    assert abs(v[0] - t[0]) == pytest.approx(0.5, abs=1e-12)  # line through t=0..1 has slope 0.5


def test_sinusoid_window11_order3_at_10hz():
    """x = A sin(wt), f = 0.5 Hz: the 1 s window spans half a period, a demanding case.

    Interior: the filter is antisymmetric, so its estimate is exactly G * A w cos(wt) with
    G = sum_k c_k sin(w k dt) / w (frequency response): relative error |G - 1| = 1.42 %.
    Ends: a cubic fitted to the first/last 11 samples; measured relative error <= 27.3 % at the
    first/last step and <= 7.9 % on steps 1-4 from either end.
    """
    A, w = 0.2, 2 * np.pi * 0.5
    t = np.arange(51) * DT
    v = savgol_derivative(A * np.sin(w * t), DT, window=11, order=3)
    truth = A * w * np.cos(w * t)  # (T,)
    k = np.arange(-5, 6)
    c = np.linalg.pinv(np.vander(k * DT, 4, increasing=True))[1]  # (11,) centred derivative weights
    G = float(np.sum(c * np.sin(w * k * DT)) / w)
    assert G - 1 == pytest.approx(-0.014237726673, abs=1e-11)
    np.testing.assert_allclose(v[5:-5], G * truth[5:-5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(v, _lsq_reference(A * np.sin(w * t), DT, 11, 3), rtol=0, atol=1e-12)
    rel = np.abs(v - truth) / (A * w)  # (T,)
    assert rel[5:-5].max() <= abs(G - 1) + 1e-12
    assert rel[[0, -1]].max() < 0.273
    assert np.r_[rel[1:5], rel[-5:-1]].max() < 0.079


def test_rotation_about_fixed_axis_is_exact_and_unwrapped():
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    t = np.arange(60) * DT
    rot = Rotation.from_rotvec(np.outer(2.0 * t, axis))  # 2 rad/s, 11.8 rad in all: wraps past pi
    v, om = ee_velocity(_poses(None, rot), DT, window=11, order=3)
    np.testing.assert_allclose(om, np.tile(2.0 * axis, (60, 1)), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(v, np.zeros((60, 3)))


def test_quaternion_sign_flips_give_the_identical_result():
    axis = np.array([0.0, 0.6, 0.8])
    t = np.arange(60) * DT
    pose = _poses(None, Rotation.from_rotvec(np.outer(1.5 * t, axis)))
    flipped = pose.copy()
    flipped[1::2, 3:] *= -1.0
    assert np.abs(np.diff(flipped[:, 3:], axis=0)).max() > 1.9  # the flips really are there
    np.testing.assert_array_equal(
        ee_velocity(flipped, DT, window=11, order=3)[1], ee_velocity(pose, DT, window=11, order=3)[1]
    )


def test_rotation_about_moving_axis_matches_space_angular_velocity():
    """R(t) = Rz(a t) Rx(b t): space w_s = [b cos at, b sin at, a], body w_b = R^T w_s.

    Summing increment rotvecs differs from integrating w_s by the Magnus commutator term,
    dt^2 / 12 |w_s x dw_s/dt| = dt^2 / 12 * a b sqrt(a^2 + b^2) = 3.14e-4 rad/s here; the interior error
    (measured 3.10e-4) is held to 1.1x that; the end fits add SG end error (measured 1.12e-3).
    """
    a, b = 0.5, 0.8
    t = np.arange(61) * DT
    rot = Rotation.from_euler("z", a * t[:, None]) * Rotation.from_euler("x", b * t[:, None])
    _, om = ee_velocity(_poses(None, rot), DT, window=11, order=3)
    w_space = np.stack([b * np.cos(a * t), b * np.sin(a * t), np.full_like(t, a)], axis=1)  # (T, 3)
    w_body = rot.inv().apply(w_space)  # (T, 3)
    err = np.linalg.norm(om - w_space, axis=1)  # (T,)
    magnus = DT**2 / 12 * a * b * np.hypot(a, b)
    assert err[5:-5].max() < 1.1 * magnus
    assert err.max() < 1.2e-3
    assert np.linalg.norm(om - w_body, axis=1)[10:].min() > 0.1  # base frame, not the body frame


def test_joint_velocities_per_column():
    t = np.arange(25) * DT
    q = np.stack([0.1 + 0.5 * t, -0.3 * t, 0.2 * t**2], axis=1)  # (T, 3)
    qd = joint_velocities(q, DT, window=7, order=2)
    np.testing.assert_allclose(qd, np.stack([np.full_like(t, 0.5), np.full_like(t, -0.3), 0.4 * t], 1), atol=1e-12)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 7, 10])
def test_short_series_do_not_raise_and_differentiate_a_line(n):
    # n < window: 5, 7, 10 -> windows 5, 7, 9; n <= order or no odd window > order (2, 3, 4): np.gradient
    x = 0.7 + np.outer(np.arange(n) * DT, [0.4, -1.1])  # (n, 2)
    np.testing.assert_allclose(savgol_derivative(x, DT, window=11, order=3), np.tile([0.4, -1.1], (n, 1)), atol=1e-12)
    v, om = ee_velocity(
        _poses(np.c_[x, x[:, :1]], Rotation.from_rotvec(np.outer(np.arange(n) * DT, [0, 0, 0.3]))),
        DT,
        window=11,
        order=3,
    )
    np.testing.assert_allclose(v, np.tile([0.4, -1.1, 0.4], (n, 1)), atol=1e-12)
    np.testing.assert_allclose(om, np.tile([0, 0, 0.3], (n, 1)), atol=1e-12)


def test_degenerate_lengths_and_higher_derivatives():
    assert savgol_derivative(np.zeros((0, 3)), DT, window=11, order=3).shape == (0, 3)
    np.testing.assert_array_equal(savgol_derivative(np.array([[1.0, 2.0]]), DT, window=11, order=3), [[0.0, 0.0]])
    x = 0.5 * (np.arange(3) * DT) ** 2  # (3,)
    np.testing.assert_allclose(savgol_derivative(x, DT, window=11, order=3), np.arange(3) * DT, atol=1e-12)
    np.testing.assert_array_equal(savgol_derivative(x, DT, window=11, order=3, deriv=2), np.zeros(3))
    x5 = 0.5 * (np.arange(5) * DT) ** 2  # (5,) window shrinks to 5 > order 3: a real fit
    np.testing.assert_allclose(savgol_derivative(x5, DT, window=11, order=3, deriv=2), np.ones(5), atol=1e-10)


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="odd window"):
        savgol_derivative(np.zeros(20), DT, window=10, order=3)
    with pytest.raises(ValueError, match="odd window"):
        savgol_derivative(np.zeros(20), DT, window=3, order=3)


# --- grasp events ---------------------------------------------------------------------------------

GRASP = dict(max_width=0.08, close_fraction=0.9, open_fraction=0.5, min_travel_m=0.005)


def test_grasp_close_and_open_steps_on_a_constant_speed_profile():
    # open 0.08 (0-9), close at 5 mm/step from step 10 to the object (0.045) at step 17, hold, reopen
    # from step 40 at 5 mm/step (0.08 at 47), hold to 59. Noise is bounded, +-0.3 mm, so w_min is in
    # [0.0447, 0.045] and the thresholds sit at widths [0.0482, 0.0485] (close) and [0.0624, 0.0625] (open):
    # step 16 (>= 0.0497) is still open, 17 (<= 0.0453) closed; 43 (<= 0.0603) closed, 44 (>= 0.0647) open.
    w = np.concatenate([np.full(10, 0.08), 0.08 - 0.005 * np.arange(8), np.full(22, 0.045)])  # (40,)
    w = np.concatenate([w, 0.045 + 0.005 * np.arange(8), np.full(12, 0.08)])  # (60,)
    w = w + np.random.default_rng(7).uniform(-3e-4, 3e-4, size=60)
    ev = grasp_events(w, **GRASP)
    np.testing.assert_array_equal(ev.close_steps, [17])
    np.testing.assert_array_equal(ev.open_steps, [44])
    np.testing.assert_array_equal(ev.closed, (np.arange(60) >= 17) & (np.arange(60) < 44))
    assert ev.close_steps.dtype == np.int64 and ev.open_steps.dtype == np.int64


def test_grasp_hysteresis_suppresses_chatter():
    # closedness given directly (travel 0.035 m): dithering across the close and the open threshold
    c = np.concatenate([np.zeros(5), np.tile([0.85, 0.95], 6), np.ones(5), np.tile([0.55, 0.45], 6), np.zeros(5)])
    w = 0.08 - 0.035 * c  # (39,)
    ev = grasp_events(w, **GRASP)
    np.testing.assert_array_equal(ev.close_steps, [6])  # first 0.95
    np.testing.assert_array_equal(ev.open_steps, [23])  # 5 + 12 + 5 + 1: first 0.45
    assert np.count_nonzero(np.diff((c >= 0.9).astype(int))) > 2  # a single threshold would chatter


def test_grasp_without_travel_has_no_events():
    w = 0.08 - np.concatenate([np.zeros(10), np.full(10, 0.004), np.zeros(10)])  # 4 mm < min travel 5 mm
    ev = grasp_events(w + np.random.default_rng(1).uniform(-2e-4, 2e-4, 30), **GRASP)
    assert ev.close_steps.size == 0 and ev.open_steps.size == 0
    np.testing.assert_array_equal(ev.closed, np.zeros(30, bool))


def test_grasp_starting_closed_is_not_a_close_event():
    ev = grasp_events(np.r_[np.full(5, 0.045), np.full(5, 0.08)], **GRASP)
    np.testing.assert_array_equal(ev.closed, np.arange(10) < 5)
    assert ev.close_steps.size == 0
    np.testing.assert_array_equal(ev.open_steps, [5])
    mid = grasp_events(0.08 - 0.035 * np.array([0.7, 0.7, 1.0, 1.0]), **GRASP)  # step 0 between thresholds: open
    np.testing.assert_array_equal(mid.closed, [False, False, True, True])
    np.testing.assert_array_equal(mid.close_steps, [2])


# --- contact events -------------------------------------------------------------------------------

CONTACT = dict(on_n=2.0, off_n=1.0, min_duration_s=0.05)


def _ft(force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1 kHz samples from T0; torque columns of 10 N·m, which would count as contact if they were used."""
    ts = T0 + np.arange(force.shape[0], dtype=np.int64) * MS  # (N,)
    return ts, np.concatenate([force, np.full((force.shape[0], 3), 10.0)], axis=1)  # (N, 6)


def test_push_is_one_interval_and_ringing_is_dropped():
    rng = np.random.default_rng(3)
    f = rng.uniform(-0.2, 0.2, size=(2000, 3))  # (N, 3) compensated sensor noise
    f[500:800] += [3.6, 0.0, -4.8]  # 6 N push, samples 500-799: 300 ms
    f[1200:1220, 2] += 3.0 * (-1.0) ** np.arange(20)  # 20 ms ringing at 3 N, alternating sign
    ts, ft = _ft(f)
    grid = T0 + 30 * MS + np.arange(20, dtype=np.int64) * 100 * MS  # (20,) steps at 30, 130, ... ms
    ev = contact_events(ts, ft, grid, **CONTACT)
    np.testing.assert_array_equal(ev.intervals_ns, [[T0 + 500 * MS, T0 + 800 * MS]])
    np.testing.assert_array_equal(ev.intervals_steps, [[5, 8]])  # steps at 530, 630, 730 ms
    np.testing.assert_array_equal(ev.contact, (np.arange(20) >= 5) & (np.arange(20) < 8))
    np.testing.assert_allclose(ev.force_norm, np.linalg.norm(f, axis=1), rtol=1e-15)
    assert ev.intervals_ns.dtype == np.int64 and ev.intervals_steps.dtype == np.int64
    edges = np.array([499, 500, 799, 800], dtype=np.int64) * MS + T0  # [start, end) is half-open
    np.testing.assert_array_equal(contact_events(ts, ft, edges, **CONTACT).contact, [False, True, True, False])
    kept = contact_events(ts, ft, grid, on_n=2.0, off_n=1.0, min_duration_s=0.0)
    np.testing.assert_array_equal(kept.intervals_ns[:, 0], [T0 + 500 * MS, T0 + 1200 * MS])  # the burst is there


def test_contact_hysteresis_dithering_around_on_threshold_is_one_interval():
    f = np.zeros((600, 3))
    f[100:400, 0] = np.tile([2.1, 1.9], 150)  # crosses on_n every sample, never falls below off_n
    ts, ft = _ft(f)
    ev = contact_events(ts, ft, ts[::100], **CONTACT)
    np.testing.assert_array_equal(ev.intervals_ns, [[T0 + 100 * MS, T0 + 400 * MS]])
    np.testing.assert_array_equal(ev.contact, [False, True, True, True, False, False])
    assert np.count_nonzero(np.diff((f[:, 0] > 2.0).astype(int))) > 2  # a single threshold would chatter


def test_short_contact_between_steps_and_contact_at_end_of_data():
    f = np.zeros((1000, 3))
    f[110:170, 1] = 5.0  # 60 ms: kept (>= 50 ms) but between the 100 ms steps at 100 and 200 ms
    f[900:, 1] = 5.0  # still pushing when the recording stops: ends one period after the last sample
    ts, ft = _ft(f)
    grid = T0 + np.arange(10, dtype=np.int64) * 100 * MS  # (10,)
    ev = contact_events(ts, ft, grid, **CONTACT)
    np.testing.assert_array_equal(ev.intervals_ns, [[T0 + 110 * MS, T0 + 170 * MS], [T0 + 900 * MS, T0 + 1000 * MS]])
    np.testing.assert_array_equal(ev.intervals_steps, [[2, 2], [9, 10]])
    np.testing.assert_array_equal(ev.contact, np.arange(10) == 9)


def test_short_gaps_between_contacts_merge():
    # 6 N from 100-400 ms and 410-700 ms: a 10 ms dip below off_n (a load hand-over) is one contact
    t = np.arange(1000)
    force = np.where(((t >= 100) & (t < 400)) | ((t >= 410) & (t < 700)), 6.0, 0.0)
    ts, ft = _ft(np.stack([force, 0 * force, 0 * force], axis=1))
    ev = contact_events(ts, ft, ts[::100], **{**CONTACT, "min_gap_s": 0.05})
    np.testing.assert_array_equal(ev.intervals_ns, [[T0 + 100 * MS, T0 + 700 * MS]])
    ev0 = contact_events(ts, ft, ts[::100], **{**CONTACT, "min_gap_s": 0.0})
    np.testing.assert_array_equal(ev0.intervals_ns, [[T0 + 100 * MS, T0 + 400 * MS], [T0 + 410 * MS, T0 + 700 * MS]])


def test_grasp_events_on_the_native_stream_map_to_steps():
    from tasks.features import grasp_events_native

    # 100 Hz: open, close at 0.1 m/s from 0.30 s to contact at 0.65 s (0.08 -> 0.045), hold, reopen at 1.50 s
    t = np.arange(0, 2.0, 0.01)
    w = np.clip(0.08 - 0.1 * np.clip(t - 0.3, 0, None), 0.045, 0.08)
    w = np.where(t >= 1.5, np.minimum(0.045 + 0.1 * (t - 1.5), 0.08), w)
    ns = T0 + np.round(t * 1e9).astype(np.int64)
    grid = T0 + np.arange(0, 20) * 100 * MS  # 10 Hz
    ev = grasp_events_native(ns, w, grid, **{**GRASP, "close_fraction": 0.95, "open_fraction": 0.9})
    # c >= 0.95 first at 0.64 s (w = 0.0460 <= 0.08 - 0.95 * 0.035); c <= 0.9 first at 1.54 s (w = 0.0490 >= 0.0485)
    np.testing.assert_array_equal(ev.close_ns, [T0 + 640 * MS])
    np.testing.assert_array_equal(ev.open_ns, [T0 + 1540 * MS])
    np.testing.assert_array_equal(ev.close_steps, [7])
    np.testing.assert_array_equal(ev.open_steps, [16])
    np.testing.assert_array_equal(ev.closed, (np.arange(20) >= 7) & (np.arange(20) < 16))


# --- quality metrics ------------------------------------------------------------------------------


def test_quality_metrics_straight_line_constant_speed():
    t = np.arange(41) * DT
    pos = np.array([0.4, 0.0, 0.3]) + np.outer(0.07 * t, np.array([2.0, 3.0, 6.0]) / 7.0)  # (41, 3) 0.07 m/s
    pose = _poses(pos, Rotation.from_quat(np.tile([0.0, 1.0, 0.0, 0.0], (41, 1))))
    v, om = ee_velocity(pose, DT, window=11, order=3)
    grasps = GraspEvents(np.zeros(41, bool), np.array([5, 20], np.int64), np.array([12], np.int64))
    m = quality_metrics(
        pose,
        DT,
        linear_velocity=v,
        angular_velocity=om,
        grasps=grasps,
        force_norm=np.array([0.5, 6.25, 3.0]),
        window=11,
        order=3,
        idle_speed_mps=0.01,
        idle_angular_radps=0.05,
    )
    assert m.duration_s == pytest.approx(4.0, abs=1e-12)
    assert m.path_length_m == pytest.approx(0.28, abs=1e-12)
    assert m.rms_jerk_mps3 < 1e-9  # rounding, amplified by 1/dt^3
    assert m.idle_fraction == 0.0 and m.n_grasps == 2 and m.max_force_n == 6.25
    js = m.to_json()
    assert set(js) == {"duration_s", "path_length_m", "rms_jerk_mps3", "idle_fraction", "n_grasps", "max_force_n"}
    assert js["n_grasps"] == 2 and js["max_force_n"] == 6.25


@pytest.mark.parametrize(("window", "order"), [(11, 3), (11, 2), (3, 1)])
def test_rms_jerk_of_a_cubic_is_six_c_even_for_low_order(window, order):
    t = np.arange(31) * DT
    pose = _poses(np.outer(0.2 * t**3, [0.6, 0.8, 0.0]), Rotation.identity(31))  # jerk = 1.2 m/s^3 throughout
    zeros = np.zeros((31, 3))
    m = quality_metrics(
        pose,
        DT,
        linear_velocity=zeros,
        angular_velocity=zeros,
        grasps=grasp_events(np.full(31, 0.08), **GRASP),
        force_norm=None,
        window=window,
        order=order,
        idle_speed_mps=0.01,
        idle_angular_radps=0.05,
    )
    assert m.rms_jerk_mps3 == pytest.approx(1.2, abs=1e-8)
    assert m.n_grasps == 0 and m.max_force_n is None and m.idle_fraction == 1.0


def test_idle_fraction_needs_both_speeds_below_threshold():
    speed = np.array([0.0, 0.0, 0.005, 0.2, 0.2, 0.2, 0.2, 0.005, 0.0, 0.0])
    v = np.outer(speed, [0.0, 0.6, 0.8])  # (10, 3)
    om = np.zeros((10, 3))
    om[8] = [0.0, 0.0, 0.5]  # slow translation but turning: not idle
    m = quality_metrics(
        _poses(None, Rotation.identity(10)),
        DT,
        linear_velocity=v,
        angular_velocity=om,
        grasps=grasp_events(np.full(10, 0.08), **GRASP),
        force_norm=None,
        window=5,
        order=3,
        idle_speed_mps=0.01,
        idle_angular_radps=0.05,
    )
    assert m.idle_fraction == 0.5  # steps 0, 1, 2, 7, 9
