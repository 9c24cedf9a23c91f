"""Alignment on tiny synthetic episodes, with literal expected indices, staleness and data.

Times are written in milliseconds (``ms(...)``) and compared in ns; data values usually
encode the sample they came from, so a wrong choice shows up as a wrong number.
"""

from __future__ import annotations

import numpy as np
import pytest

from tasks.align import (
    STAGE_VERSION,
    AlignError,
    align,
    common_span,
    control_grid,
    nearest_before,
    window_stats,
)
from tasks.episode import RawEpisode, Stream
from tasks.vocab import StreamKind

MS = 1_000_000
OBS, ACT = StreamKind.OBSERVATION, StreamKind.ACTION


def ms(*values: float) -> np.ndarray:
    """Convert milliseconds to int64 nanoseconds."""
    return (np.asarray(values, dtype=np.float64) * MS).astype(np.int64)


def stream(
    name: str,
    t_ns: np.ndarray,
    data: object = None,
    *,
    kind: StreamKind = OBS,
    rate_hz: float | None = 10.0,
    device_ns: np.ndarray | None = None,
    **attrs: object,
) -> Stream:
    """Build a stream; default data is one column holding each sample's host time in ms."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    values = np.asarray(t_ns // MS, dtype=np.float64)[:, None] if data is None else np.asarray(data)
    if rate_hz is not None:
        attrs["rate_hz"] = rate_hz
    return Stream(name, kind, values, t_ns, device_ns, dict(attrs))


def episode(*streams: Stream) -> RawEpisode:
    """Wrap observation and action streams in an episode."""
    return RawEpisode(
        episode_id="ep1",
        source="memory://ep1",
        metadata={},
        language_instruction="",
        observations={s.name: s for s in streams if s.kind is OBS},
        actions={s.name: s for s in streams if s.kind is ACT},
    )


def run(*streams: Stream, required=("a",), offsets=None, control_hz=10, periods=2.0, **kw):
    """Align with the defaults most tests share: 10 Hz, stream 'a' required, limit 2 periods."""
    raw = episode(*streams)
    return align(raw, offsets or {}, control_hz=control_hz, required=required, max_staleness_periods=periods, **kw)


def col(*values: float) -> np.ndarray:
    """Make a one-column float64 array, the shape default stream data has."""
    return np.asarray(values, dtype=np.float64)[:, None]


# --- building blocks -------------------------------------------------------------------


def test_stage_version_is_pinned():
    """Changing the version is a deliberate act: it invalidates every cached alignment."""
    assert STAGE_VERSION == 3


def test_control_grid_10_vs_20_hz():
    """One second spans 11 steps at 10 Hz and 21 at 20 Hz, both ends included."""
    np.testing.assert_array_equal(control_grid(0, 1000 * MS, 10), ms(*range(0, 1001, 100)))
    np.testing.assert_array_equal(control_grid(0, 1000 * MS, 20), ms(*range(0, 1001, 50)))
    assert control_grid(0, 1000 * MS, 10).shape == (11,)
    assert control_grid(0, 1000 * MS, 20).shape == (21,)
    assert control_grid(0, 1000 * MS, 20).dtype == np.int64


def test_control_grid_stops_at_or_before_end():
    """The grid never passes the end; a single-instant span has one step, a reversed one none."""
    np.testing.assert_array_equal(control_grid(5, 5 + 299 * MS, 10), [5, 5 + 100 * MS, 5 + 200 * MS])
    np.testing.assert_array_equal(control_grid(7, 7, 10), [7])
    assert control_grid(10, 9, 10).shape == (0,)


def test_control_grid_rejects_non_positive_rate():
    """A zero rate is refused with a message rather than a ZeroDivisionError."""
    with pytest.raises(AlignError) as err:
        control_grid(0, MS, 0)
    assert str(err.value) == "control_hz must be positive, got 0"


def test_nearest_before_takes_equal_time_and_never_a_future_sample():
    """Equal time is taken, 1 ns later is not, and before the first sample is -1."""
    samples = np.array([0, 100 * MS + 1, 200 * MS], dtype=np.int64)
    grid = np.array([-1, 0, 100 * MS, 100 * MS + 1, 200 * MS, 900 * MS], dtype=np.int64)
    idx = nearest_before(samples, grid)
    np.testing.assert_array_equal(idx, [-1, 0, 0, 1, 2, 2])
    assert idx.dtype == np.int64
    np.testing.assert_array_equal(nearest_before(np.zeros(0, np.int64), grid[:2]), [-1, -1])


def test_window_stats_half_open_windows_and_empty_window_fallback():
    """Windows are (t - p, t]; an empty one holds the nearest-before sample, or zeros."""
    t = ms(0, 50, 100)
    data = np.array([[3, 4, 0, 1, 0, 0], [0, 0, 2, 0, 1, 0], [6, 8, 0, 0, 0, 3]], dtype=np.float64)
    grid = ms(-100, 0, 100, 300)
    mean, peak = window_stats(t, data, grid, 100 * MS)
    # -100: nothing yet -> zeros; 0: (-100, 0] = {s0}; 100: (0, 100] = {s1, s2}, s0 excluded;
    # 300: (200, 300] is empty -> held nearest-before sample s2.
    np.testing.assert_array_equal(
        mean, [[0, 0, 0, 0, 0, 0], [3, 4, 0, 1, 0, 0], [3, 4, 1, 0, 0.5, 1.5], [6, 8, 0, 0, 0, 3]]
    )
    np.testing.assert_array_equal(peak, [0.0, 5.0, 10.0, 10.0])


# --- timeline --------------------------------------------------------------------------


def test_control_hz_10_vs_20_timeline_length():
    """The same episode gives 4 steps at 10 Hz and 7 at 20 Hz."""
    a = stream("a", ms(*range(0, 301, 10)), rate_hz=100.0)
    ten, twenty = run(a, control_hz=10), run(a, control_hz=20)
    np.testing.assert_array_equal(ten.timestamps_ns, ms(0, 100, 200, 300))
    np.testing.assert_array_equal(twenty.timestamps_ns, ms(0, 50, 100, 150, 200, 250, 300))
    np.testing.assert_array_equal(twenty.observations["a"].source_index, [0, 5, 10, 15, 20, 25, 30])
    assert (ten.control_hz, twenty.control_hz) == (10.0, 20.0)


def test_required_stream_starting_late_trims_the_start():
    """The timeline starts at the latest first sample of the required streams."""
    a = stream("a", ms(0, 100, 200, 300, 400, 500))
    b = stream("b", ms(230, 330, 430, 530))
    assert common_span(episode(a, b), {}, ["a", "b"]) == (230 * MS, 500 * MS)
    out = run(a, b, required=("a", "b"))
    np.testing.assert_array_equal(out.timestamps_ns, ms(230, 330, 430))
    np.testing.assert_array_equal(out.observations["a"].source_index, [2, 3, 4])
    np.testing.assert_array_equal(out.observations["a"].staleness_ns, ms(30, 30, 30))
    np.testing.assert_array_equal(out.observations["a"].data, col(200, 300, 400))
    np.testing.assert_array_equal(out.observations["b"].source_index, [0, 1, 2])
    np.testing.assert_array_equal(out.observations["b"].staleness_ns, [0, 0, 0])


def test_required_stream_ending_early_trims_the_end():
    """The timeline ends at or before the earliest last sample of the required streams."""
    a = stream("a", ms(0, 100, 200, 300, 400, 500))
    b = stream("b", ms(0, 100, 250))
    assert common_span(episode(a, b), {}, ["a", "b"]) == (0, 250 * MS)
    out = run(a, b, required=("a", "b"))
    np.testing.assert_array_equal(out.timestamps_ns, ms(0, 100, 200))
    np.testing.assert_array_equal(out.observations["b"].source_index, [0, 1, 1])
    np.testing.assert_array_equal(out.observations["b"].staleness_ns, ms(0, 0, 100))


def test_optional_stream_ending_early_goes_stale_then_invalid():
    """An optional stream that stops keeps its last sample, valid up to the limit inclusive."""
    a = stream("a", ms(0, 100, 200, 300, 400, 500))
    c = stream("c", ms(0, 100))
    out = run(a, c, periods=2.0)  # limit 2 x 100 ms = 200 ms, inclusive
    np.testing.assert_array_equal(out.timestamps_ns, ms(0, 100, 200, 300, 400, 500))
    got = out.observations["c"]
    np.testing.assert_array_equal(got.source_index, [0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(got.staleness_ns, ms(0, 0, 100, 200, 300, 400))
    np.testing.assert_array_equal(got.valid, [True, True, True, True, False, False])
    np.testing.assert_array_equal(got.data, col(0, 100, 100, 100, 100, 100))


def test_optional_stream_starting_late_is_zeros_and_invalid_until_first_sample():
    """Rows before an optional stream's first sample are zeros of its dtype, invalid."""
    a = stream("a", ms(0, 100, 200, 300))
    c = stream("c", ms(250, 350), data=np.array([[7, 7], [9, 9]], dtype=np.int32))
    got = run(a, c).observations["c"]
    np.testing.assert_array_equal(got.source_index, [-1, -1, -1, 0])
    np.testing.assert_array_equal(got.staleness_ns, [-1, -1, -1, 50 * MS])
    np.testing.assert_array_equal(got.valid, [False, False, False, True])
    np.testing.assert_array_equal(got.data, [[0, 0], [0, 0], [0, 0], [7, 7]])
    assert got.data.dtype == np.int32


# --- messy timestamps ------------------------------------------------------------------


def test_jitter_picks_latest_sample_not_the_closest():
    """With jittered samples the most recent past one wins even when a future one is closer."""
    a = stream("a", ms(0, 21, 39, 62, 79, 101, 118, 142, 160, 181, 199, 222), rate_hz=50.0)
    got = run(a).observations["a"]
    # At 100 ms the sample at 101 ms is closer but in the future; 79 ms is taken.
    np.testing.assert_array_equal(got.source_index, [0, 4, 10])
    np.testing.assert_array_equal(got.staleness_ns, ms(0, 21, 1))
    np.testing.assert_array_equal(got.data, col(0, 79, 199))
    np.testing.assert_array_equal(got.valid, [True, True, True])


def test_dropped_samples_grow_staleness_and_flip_valid():
    """A gap makes the older sample repeat with growing staleness until it is invalid."""
    a = stream("a", ms(0, 100, 400, 500))  # 200 and 300 ms dropped
    got = run(a, periods=1.5).observations["a"]  # limit 150 ms
    np.testing.assert_array_equal(got.source_index, [0, 1, 1, 1, 2, 3])
    np.testing.assert_array_equal(got.staleness_ns, ms(0, 0, 100, 200, 0, 0))
    np.testing.assert_array_equal(got.valid, [True, True, True, False, True, True])
    np.testing.assert_array_equal(got.data, col(0, 100, 100, 100, 400, 500))


def test_native_period_estimated_from_median_spacing_without_rate_attr():
    """Without rate_hz the staleness limit counts periods of the median spacing."""
    a = stream("a", ms(0, 100, 200, 300, 400))
    b = stream("b", ms(0, 50, 100, 150, 400), rate_hz=None)  # median spacing 50 ms -> limit 100 ms
    got = run(a, b, periods=2.0).observations["b"]
    np.testing.assert_array_equal(got.staleness_ns, ms(0, 0, 50, 150, 0))
    np.testing.assert_array_equal(got.valid, [True, True, True, False, True])


def test_duplicated_timestamps_keep_first_arrival():
    """Of two samples with one timestamp the first received is kept, aligned and native."""
    a = stream("a", ms(0, 100, 100, 200), data=col(1, 2, 3, 4))
    out = run(a)
    got = out.observations["a"]
    np.testing.assert_array_equal(got.source_index, [0, 1, 2])
    np.testing.assert_array_equal(got.data, col(1, 2, 4))
    np.testing.assert_array_equal(out.native["a"].timestamps_ns, ms(0, 100, 200))
    np.testing.assert_array_equal(out.native["a"].data, col(1, 2, 4))


def test_non_monotonic_timestamps_are_sorted_before_alignment():
    """Out-of-order samples are sorted (indices refer to the cleaned order); inputs stay."""
    t = ms(0, 200, 100, 300, 200)
    data = col(10, 20, 11, 30, 21)  # the late 200 ms copy (21) is a duplicate and is dropped
    a = stream("a", t, data=data)
    before = (t.copy(), data.copy())
    out = run(a)
    got = out.observations["a"]
    np.testing.assert_array_equal(out.timestamps_ns, ms(0, 100, 200, 300))
    np.testing.assert_array_equal(got.source_index, [0, 1, 2, 3])
    np.testing.assert_array_equal(got.data, col(10, 11, 20, 30))
    np.testing.assert_array_equal(out.native["a"].timestamps_ns, ms(0, 100, 200, 300))
    np.testing.assert_array_equal(a.timestamps_ns, before[0])  # inputs untouched
    np.testing.assert_array_equal(a.data, before[1])


def test_never_a_future_sample_even_by_one_ns():
    """A sample 1 ns after a step belongs to the next step."""
    a = stream("a", ms(0, 100, 200))
    b = stream("b", ms(0, 100, 200) + [0, 1, 1])
    got = run(a, b).observations["b"]
    np.testing.assert_array_equal(got.source_index, [0, 0, 1])
    np.testing.assert_array_equal(got.staleness_ns, [0, 100 * MS, 100 * MS - 1])


def test_clock_offsets_map_device_stamps_and_shift_the_chosen_sample():
    """Device stamps plus the offset are the host time; the receive stamps are ignored."""
    a = stream("a", ms(0, 100, 200, 300, 400))
    device = ms(1005, 1105, 1205, 1305, 1405)  # sensor clock ~1 s ahead of the host
    receive = ms(20, 120, 220, 320, 420)  # ignored once device stamps exist
    b = stream("b", receive, data=col(0, 1, 2, 3, 4), device_ns=device)
    early = run(a, b, offsets={"b": -1010 * MS}).observations["b"]  # host -5, 95, ...
    np.testing.assert_array_equal(early.source_index, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(early.staleness_ns, ms(5, 5, 5, 5, 5))
    late = run(a, b, offsets={"b": -1000 * MS}).observations["b"]  # host 5, 105, ...
    np.testing.assert_array_equal(late.source_index, [-1, 0, 1, 2, 3])
    np.testing.assert_array_equal(late.staleness_ns, [-1, *ms(95, 95, 95, 95)])
    np.testing.assert_array_equal(late.data, col(0, 0, 1, 2, 3))
    # A required stream's offset moves the span itself.
    assert common_span(episode(a, b), {"b": -1000 * MS}, ["a", "b"]) == (5 * MS, 400 * MS)


def test_actions_are_resampled_too_but_not_kept_native():
    """Action streams get the same causal resampling; native holds observations only."""
    a = stream("a", ms(0, 100, 200, 300))
    cmd = stream("gripper_cmd", ms(50, 150, 250), data=col(0, 1, 1), kind=ACT)
    out = run(a, cmd)
    got = out.actions["gripper_cmd"]
    np.testing.assert_array_equal(got.source_index, [-1, 0, 1, 2])
    np.testing.assert_array_equal(got.staleness_ns, [-1, *ms(50, 50, 50)])
    np.testing.assert_array_equal(got.data, col(0, 0, 1, 1))
    np.testing.assert_array_equal(got.valid, [False, True, True, True])
    assert set(out.native) == {"a"}


# --- modalities ------------------------------------------------------------------------


def test_depth_scaled_to_float32_metres_with_calibration_override_and_images_kept_uint8():
    """Depth becomes float32 metres (calibration wins over the attr); holes stay 0; images stay uint8."""
    a = stream("a", ms(0, 100, 200))
    units = np.array([[[0, 1000]], [[250, 4000]]], dtype=np.uint16)  # (N, H=1, W=2)
    depth = stream("depth_primary", ms(100, 200), data=units, depth_scale=0.001)
    raw_depth = stream("depth_raw", ms(100, 200), data=units)  # no attr: scaled only if calibrated
    image = np.array([[[[1, 2, 3]]], [[[4, 5, 6]]]], dtype=np.uint8)  # (N, 1, 1, 3)
    rgb = stream("rgb_primary", ms(100, 200), data=image)

    from_attr = run(a, depth, raw_depth, rgb).observations
    np.testing.assert_array_equal(
        from_attr["depth_primary"].data, np.array([[[0, 0]], [[0, 1.0]], [[0.25, 4.0]]], np.float32)
    )
    assert from_attr["depth_primary"].data.dtype == np.float32
    assert from_attr["depth_raw"].data.dtype == np.uint16

    calibrated = run(a, depth, raw_depth, rgb, depth_scales={"depth_primary": 0.002, "depth_raw": 0.5}).observations
    np.testing.assert_array_equal(
        calibrated["depth_primary"].data, np.array([[[0, 0]], [[0, 2.0]], [[0.5, 8.0]]], np.float32)
    )
    np.testing.assert_array_equal(
        calibrated["depth_raw"].data, np.array([[[0, 0]], [[0, 500]], [[125, 2000]]], np.float32)
    )
    assert calibrated["rgb_primary"].data.dtype == np.uint8
    expected_rgb = np.concatenate([np.zeros_like(image[:1]), image])  # (3, 1, 1, 3) no frame at 0 ms
    np.testing.assert_array_equal(calibrated["rgb_primary"].data, expected_rgb)
    np.testing.assert_array_equal(units, [[[0, 1000]], [[250, 4000]]])  # input untouched


def test_depth_metres_scaled_in_slices_equal_one_float64_product_rounded_once():
    """``_metres`` scales METRES_FRAMES frames at a time: bit for bit the whole stack's product, rounded once."""
    from tasks.align import METRES_FRAMES, _metres

    units = np.random.default_rng(3).integers(0, 2**16, size=(2 * METRES_FRAMES + 5, 3, 4), dtype=np.uint16)
    units[0, 0, 0], units[-1, -1, -1] = 0, 2**16 - 1
    for scale in (0.001, 0.000125, 1 / 3000):
        got = _metres(units, scale)
        assert got.dtype == np.float32 and got.shape == units.shape
        whole = (units.astype(np.float64) * scale).astype(np.float32)
        np.testing.assert_array_equal(got.view(np.uint32), whole.view(np.uint32))
        assert got[0, 0, 0] == 0.0


def test_take_gathers_rows_with_zeros_before_the_first_sample():
    from tasks.align import _take

    frames = np.arange(4 * 2 * 3, dtype=np.uint8).reshape(4, 2, 3)
    got = _take(frames, np.array([-1, 0, 3, 3, 1, -1]))
    none = np.zeros((2, 3))
    np.testing.assert_array_equal(got, np.stack([none, frames[0], frames[3], frames[3], frames[1], none]))
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(_take(np.zeros((0, 2)), np.array([-1, -1])), np.zeros((2, 2)))
    with pytest.raises(IndexError):
        _take(frames, np.array([0, 4]))  # a row past the stream is an error, not a zero


def test_images_and_depth_are_not_kept_native():
    """Only streams with ndim <= 2 are kept at their native rate."""
    a = stream("a", ms(0, 100))
    rgb = stream("rgb_primary", ms(0, 100), data=np.zeros((2, 1, 1, 3), np.uint8))
    depth = stream("depth_primary", ms(0, 100), data=np.zeros((2, 1, 1), np.uint16), depth_scale=0.001)
    assert set(run(a, rgb, depth).native) == {"a"}


def test_force_torque_zero_offset_and_window_stats():
    """The zero offset is removed before alignment, native and window statistics."""
    a = stream("a", ms(0, 100, 200))
    offset = [1.0, 2.0, 3.0, 0.5, -1.0, 0.25]
    compensated = np.array(
        [
            [3, 4, 0, 0, 0, 0],  # 0 ms    |f| = 5
            [0, 0, 3, 0, 0, 0],  # 40 ms   |f| = 3
            [6, 8, 0, 3, 0, 0],  # 90 ms   |f| = 10
            [0, -2, 0, 0, 0, 6],  # 100 ms |f| = 2
            [1, 0, 0, 0, 0, 4],  # 150 ms  |f| = 1
            [0, -3, 0, 0, 0, 0],  # 200 ms |f| = 3
        ],
        dtype=np.float64,
    )
    readings = compensated + offset
    ft = stream("force_torque", ms(0, 40, 90, 100, 150, 200), data=readings, rate_hz=1000.0)
    out = run(a, ft, ft_zero_offset=offset)

    np.testing.assert_array_equal(out.observations["force_torque"].data, compensated[[0, 3, 5]])
    np.testing.assert_array_equal(out.native["force_torque"].data, compensated)
    np.testing.assert_array_equal(out.native["force_torque"].timestamps_ns, ms(0, 40, 90, 100, 150, 200))
    # Windows (t - 100 ms, t]: {0}, {40, 90, 100}, {150, 200}.
    np.testing.assert_array_equal(out.ft_window_mean, [[3, 4, 0, 0, 0, 0], [2, 2, 1, 1, 0, 2], [0.5, -1.5, 0, 0, 0, 2]])
    np.testing.assert_array_equal(out.ft_window_max_norm, [5.0, 10.0, 3.0])
    np.testing.assert_array_equal(readings, compensated + offset)  # input untouched

    plain = run(a, ft)
    np.testing.assert_array_equal(plain.observations["force_torque"].data, readings[[0, 3, 5]])
    assert run(a).ft_window_mean is None and run(a).ft_window_max_norm is None


# --- errors ----------------------------------------------------------------------------


def test_error_required_stream_missing():
    """A missing required stream names every missing one and what is present."""
    with pytest.raises(AlignError) as err:
        run(stream("a", ms(0, 100)), required=("a", "rgb_primary", "gripper_width"))
    assert str(err.value) == (
        "episode 'ep1': required observation stream(s) missing: 'rgb_primary', 'gripper_width' (present: 'a')"
    )


def test_error_required_stream_without_samples():
    """A required stream with zero samples is named."""
    empty = stream("b", np.zeros(0, np.int64), data=np.zeros((0, 1)))
    with pytest.raises(AlignError) as err:
        run(stream("a", ms(0, 100)), empty, required=("a", "b"))
    assert str(err.value) == "episode 'ep1': required observation stream(s) have no samples: 'b'"


def test_error_empty_common_span_names_the_streams():
    """Non-overlapping required streams name which ends before which starts."""
    with pytest.raises(AlignError) as err:
        run(stream("a", ms(0, 100)), stream("b", ms(300, 400)), required=("a", "b"))
    assert str(err.value) == (
        "episode 'ep1': required streams share no time span: 'a' ends at 100000000 ns before 'b' starts at 300000000 ns"
    )


def test_error_no_required_streams():
    """Without required streams there is no timeline."""
    with pytest.raises(AlignError) as err:
        run(stream("a", ms(0, 100)), required=())
    assert str(err.value) == "episode 'ep1': no required streams given; they define the timeline"


def test_error_timestamps_and_data_disagree():
    """A stream whose data and timestamps differ in length is refused."""
    bad = Stream("a", OBS, np.zeros((3, 1)), ms(0, 100), None, {})
    with pytest.raises(AlignError) as err:
        run(bad)
    assert str(err.value) == "episode 'ep1': stream 'a' has 3 samples but 2 timestamps"


def test_error_bad_ft_zero_offset_and_depth_scale():
    """Calibration values of the wrong shape or sign are refused with the stream named."""
    a = stream("a", ms(0, 100))
    ft = stream("force_torque", ms(0, 100), data=np.zeros((2, 6)))
    with pytest.raises(AlignError) as err:
        run(a, ft, ft_zero_offset=[0.0, 0.0, 0.0])
    assert str(err.value) == "episode 'ep1': ft_zero_offset must have 6 values, got (3,)"
    depth = stream("depth_primary", ms(0, 100), data=np.zeros((2, 1, 1), np.uint16), depth_scale=0.0)
    with pytest.raises(AlignError) as err:
        run(a, depth)
    assert str(err.value) == "episode 'ep1': depth stream 'depth_primary' has unusable depth_scale 0.0"


def test_align_error_is_a_value_error():
    """Callers catching ValueError also catch alignment failures."""
    assert issubclass(AlignError, ValueError)


def test_window_stats_and_nearest_before_match_a_loop_reference():
    """The vectorised code agrees with a plain per-step loop on a random irregular stream."""
    rng = np.random.default_rng(0)
    t = np.unique(rng.integers(0, 2000 * MS, size=300))  # (N,) irregular, with gaps
    data = rng.normal(size=(t.shape[0], 6))  # (N, 6)
    grid = control_grid(-150 * MS, 2100 * MS, 20)  # (T,) starts before and ends after the samples
    period = 50 * MS
    mean, peak = window_stats(t, data, grid, period)
    idx = nearest_before(t, grid)
    for k, g in enumerate(grid):
        past = np.flatnonzero(t <= g)
        assert idx[k] == (past[-1] if past.size else -1)
        inside = (t > g - period) & (t <= g)
        if inside.any():
            np.testing.assert_allclose(mean[k], data[inside].mean(axis=0), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(peak[k], np.linalg.norm(data[inside, :3], axis=1).max(), rtol=1e-12)
        else:
            held = data[idx[k]] if idx[k] >= 0 else np.zeros(6)
            np.testing.assert_array_equal(mean[k], held)
            np.testing.assert_allclose(peak[k], np.linalg.norm(held[:3]), rtol=1e-12)


def test_images_and_actions_out_of_order_pick_the_right_arrival_row():
    """Frames are gathered through the cleaning order (no cleaned copy), duplicates first-arrival."""
    a = stream("a", ms(0, 100, 200))
    frames = np.array([0, 2, 1, 9], dtype=np.uint8)[:, None, None, None] * np.ones((1, 1, 1, 3), np.uint8)
    rgb = stream("rgb_primary", ms(0, 200, 100, 100), data=frames)  # (4, 1, 1, 3)
    cmd = stream("joint_positions_cmd", ms(100, 0, 0), data=col(1, 0, 5), kind=ACT)
    out = run(a, rgb, cmd)
    np.testing.assert_array_equal(out.observations["rgb_primary"].source_index, [0, 1, 2])
    np.testing.assert_array_equal(out.observations["rgb_primary"].data[:, 0, 0, 0], [0, 1, 2])
    np.testing.assert_array_equal(out.actions["joint_positions_cmd"].source_index, [0, 1, 1])
    np.testing.assert_array_equal(out.actions["joint_positions_cmd"].data, col(0, 1, 1))


def test_aligned_as_read_is_what_read_aligned_gives(reference_rig, tmp_path):
    """The chain hands the stages after align the episode it wrote (no read back): the same streams in the
    same order, dtypes, values and attributes as reading the file gives; its arrays read-only."""
    from tasks.processed_io import aligned_as_read, read_aligned, write_aligned
    from tasks.raw_format import read_raw_episode

    raw = read_raw_episode(sorted((reference_rig / "raw").glob("sess-*/*.h5"))[0])
    aligned = align(raw, {}, control_hz=10, required=("joint_positions",), max_staleness_periods=2.0)
    attrs = {n: s.attrs for n, s in (*raw.observations.items(), *raw.actions.items())}
    path = tmp_path / "aligned.h5"
    write_aligned(path, aligned, attrs)
    mine, my_attrs = aligned_as_read(path, aligned)
    back, back_attrs = read_aligned(path)

    assert my_attrs == back_attrs and list(my_attrs) == list(back_attrs)
    assert (mine.episode_id, mine.control_hz) == (back.episode_id, back.control_hz) and type(mine.control_hz) is float
    for group in ("observations", "actions", "native"):
        a, b = getattr(mine, group), getattr(back, group)
        assert list(a) == list(b), group  # the file's order, not the aligner's
        for name in a:
            for field in ("data", "source_index", "staleness_ns", "valid", "timestamps_ns"):
                if hasattr(b[name], field):
                    x, y = getattr(a[name], field), getattr(b[name], field)
                    assert x.dtype == y.dtype and x.shape == y.shape, (group, name, field)
                    np.testing.assert_array_equal(x, y)
                    assert not x.flags.writeable, (group, name, field)
    assert len(mine.observations) >= 5 and "rgb_primary" in mine.observations
    for field in ("timestamps_ns", "ft_window_mean", "ft_window_max_norm"):
        np.testing.assert_array_equal(getattr(mine, field), getattr(back, field))
    with pytest.raises(ValueError, match="read-only"):
        mine.observations["rgb_primary"].data[0] = 0


def test_frame_level_is_the_exports_only_for_a_stack_at_its_export_size():
    """A camera recorded at its export size (or exported at its own size) is stored at gzip 4, others at 1."""
    from tasks.processed_io import frame_level

    sizes = {"rgb_primary": [256, 256], "depth_primary": [256, 256], "rgb_wrist": None}
    assert frame_level("rgb_primary", (58, 256, 256, 3), sizes) == 4
    assert frame_level("depth_primary", (58, 256, 256), sizes) == 4
    assert frame_level("rgb_primary", (58, 480, 640, 3), sizes) == 1
    assert frame_level("depth_primary", (58, 96, 96), sizes) == 1
    assert frame_level("rgb_wrist", (58, 100, 120, 3), sizes) == 4
    assert frame_level("rgb_side", (58, 256, 256, 3), sizes) == 1  # not a camera of the spec
    assert frame_level("rgb_primary", (1, 256, 256, 3), {}) == 1  # no export sizes given


def test_the_raw_frames_leave_the_chain_once_align_has_run(reference_rig, tmp_path):
    """Raw frames are needed by ingest, validate and align only: the chain's memo holds the aligned ones after."""
    from conftest import TEST_PIPELINE

    from flows import episode_stages
    from flows.context import load_context

    ctx = load_context(reference_rig / "raw", reference_rig / "calib", tmp_path / "out", TEST_PIPELINE)
    raw = sorted((reference_rig / "raw").glob("sess-*/*.h5"))[0]
    for computed in (True, False):  # align computed, then from cache (ingest and validate read raw again)
        memo: dict = {}
        rec = episode_stages.new_record(ctx.raw_root, raw)
        for stage in ("ingest", "validate"):
            rec = getattr(episode_stages, stage)(rec, ctx, memo)
        assert "raw" in memo or not computed
        memo.setdefault("raw", episode_stages._raw(rec, ctx, None))
        rec = episode_stages.align(rec, ctx, memo)
        assert rec["stages"]["align"]["cached"] is not computed
        assert "raw" not in memo
        assert ("aligned" in memo) is computed  # from cache: read back by the first stage that needs it


def test_consume_takes_each_camera_stream_out_once_aligned_and_aligns_the_same():
    """``consume=True``: the same aligned episode; raw keeps only its streams of ndim <= 2 (and the actions)."""
    a = stream("a", ms(0, 100, 200))
    units = np.array([[[0, 1000]], [[250, 4000]]], dtype=np.uint16)
    depth = stream("depth_primary", ms(100, 200), data=units, depth_scale=0.001)
    rgb = stream("rgb_primary", ms(100, 200), data=np.arange(6, dtype=np.uint8).reshape(2, 1, 1, 3))
    kept = run(a, depth, rgb)
    ep = episode(a, depth, rgb)
    consumed = align(ep, {}, control_hz=10, required=("a",), max_staleness_periods=2.0, consume=True)
    assert list(ep.observations) == ["a"]
    assert consumed.observations.keys() == kept.observations.keys()
    for name, s in kept.observations.items():
        np.testing.assert_array_equal(consumed.observations[name].data, s.data)
        np.testing.assert_array_equal(consumed.observations[name].valid, s.valid)
    untouched = episode(a, depth, rgb)
    align(untouched, {}, control_hz=10, required=("a",), max_staleness_periods=2.0)
    assert list(untouched.observations) == ["a", "depth_primary", "rgb_primary"]
