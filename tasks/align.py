"""Alignment: every stream resampled onto one control-rate timeline, causally.

Each control step takes the most recent sample at or before it, never a later one: a policy
acting at time t could only have seen the past, and a future sample would leak it. Each
chosen sample carries its staleness and is marked invalid once it is older than a limit
counted in the stream's own native periods. Force-torque also gets per-step window
statistics, because a contact spike between two steps is invisible to a single sample.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace

import numpy as np

from tasks.episode import FT_STREAM, AlignedEpisode, AlignedStream, NativeStream, RawEpisode, Stream, is_frame_stream
from tasks.timebase import clean_order, host_time_ns
from tasks.timebase import period_ns as rate_to_period_ns

STAGE_VERSION = 3  # bump when output for the same inputs changes; 2: stacks at export size at gzip 4; 3: libdeflate

FT_DIM = 6
DEPTH_SCALE_ATTR = "depth_scale"


class AlignError(ValueError):
    """An episode that cannot be aligned; the message names the episode and the streams."""


def _quoted(names: Sequence[str]) -> str:
    return ", ".join(repr(n) for n in names)


def common_span(raw: RawEpisode, clock_offsets: Mapping[str, int], required: Sequence[str]) -> tuple[int, int]:
    """Host-time interval covered by all required observation streams, after clock mapping.

    Cleaning only reorders and drops duplicates, so min and max host time are its first and last.

    Args:
        raw: The episode.
        clock_offsets: Stream name -> ns added to device stamps (absent = 0).
        required: Observation streams that must all cover the timeline.

    Returns:
        ``(start, end)`` in host ns: the latest first sample and the earliest last sample.

    Raises:
        AlignError: No required streams, a required stream missing or without samples, or
            the streams do not overlap (``end < start``).

    """
    eid = raw.episode_id
    if not required:
        raise AlignError(f"episode {eid!r}: no required streams given; they define the timeline")
    missing = [n for n in required if n not in raw.observations]
    if missing:
        present = _quoted(sorted(raw.observations)) or "none"
        raise AlignError(
            f"episode {eid!r}: required observation stream(s) missing: {_quoted(missing)} (present: {present})"
        )
    times = {n: host_time_ns(raw.observations[n], clock_offsets.get(n, 0)) for n in required}
    empty = [n for n, t in times.items() if t.shape[0] == 0]
    if empty:
        raise AlignError(f"episode {eid!r}: required observation stream(s) have no samples: {_quoted(empty)}")
    firsts = {n: int(t.min()) for n, t in times.items()}
    lasts = {n: int(t.max()) for n, t in times.items()}
    starter = max(firsts, key=firsts.__getitem__)
    ender = min(lasts, key=lasts.__getitem__)
    start, end = firsts[starter], lasts[ender]
    if end < start:
        raise AlignError(
            f"episode {eid!r}: required streams share no time span: {ender!r} ends at {end} ns "
            f"before {starter!r} starts at {start} ns"
        )
    return start, end


def control_grid(start_ns: int, end_ns: int, control_hz: float) -> np.ndarray:
    """Control-step times ``start + k * period`` for ``k = 0, 1, ...`` while ``<= end``.

    Returns:
        (T,) int64; empty when ``end < start``.

    Raises:
        AlignError: ``control_hz`` is not positive.

    """
    if not control_hz > 0:
        raise AlignError(f"control_hz must be positive, got {control_hz!r}")
    step = rate_to_period_ns(control_hz)
    # Python ints: no int64 overflow in the difference of two far-apart stamps.
    n = max(0, (int(end_ns) - int(start_ns)) // step + 1)
    return np.int64(start_ns) + np.arange(n, dtype=np.int64) * np.int64(step)  # (T,) int64


def nearest_before(sample_ns: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    """Index of the most recent sample at or before each grid time (never a future sample).

    Args:
        sample_ns: (N,) int64 sample times, strictly increasing.
        grid_ns: (T,) int64 query times.

    Returns:
        (T,) int64 indices into ``sample_ns``; -1 where no sample exists yet.

    """
    # side="right" counts samples <= t, so a sample exactly at t is taken and one 1 ns later is not.
    return np.searchsorted(sample_ns, grid_ns, side="right").astype(np.int64) - 1  # (T,) int64


def _take(arr: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows ``arr[idx]`` with zeros where ``idx < 0`` (also works on an empty ``arr``).

    Gathered straight into the result: ``out[has] = arr[idx[has]]`` made a copy of every chosen
    row first, a camera stream's aligned frames twice in memory at once (and ``np.take``'s
    ``out`` is buffered unless its ``mode`` is ``clip``, so the bounds are checked here).
    """
    out = np.empty((idx.shape[0], *arr.shape[1:]), dtype=arr.dtype)  # (T, ...)
    has = idx >= 0  # (T,) bool
    if not has.any():  # (also an empty arr)
        out[...] = 0
        return out
    rows = np.where(has, idx, 0)  # (T,)
    if int(rows.max()) >= arr.shape[0]:
        raise IndexError(f"row {int(rows.max())} of a stream of {arr.shape[0]}")
    np.take(arr, rows, axis=0, out=out, mode="clip")
    out[~has] = 0
    return out


def window_stats(
    sample_ns: np.ndarray, data: np.ndarray, grid_ns: np.ndarray, period_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and peak force magnitude of the samples in each window ``(t - period, t]``.

    Half-open windows with ``period`` equal to the grid step tile time: each sample counts once.
    An empty window falls back to the nearest-before sample (value and force magnitude), the
    reading the step holds anyway, or zeros before the first sample; the result is NaN-free.
    Sums use ``np.add.reduceat`` over ``[lo, hi)`` rather than differences of a cumulative
    sum, whose cancellation error grows with episode length.

    Args:
        sample_ns: (N,) int64 sample times, strictly increasing.
        data: (N, D) readings, D >= 3; columns 0-2 are the force.
        grid_ns: (T,) int64 step times.
        period_ns: Window length in ns, > 0.

    Returns:
        ``(mean, max_norm)``: (T, D) float64 and (T,) float64.

    """
    data = np.asarray(data, dtype=np.float64)  # (N, D)
    if data.ndim != 2 or data.shape[1] < 3 or data.shape[0] != sample_ns.shape[0]:
        raise AlignError(f"window_stats needs (N, D>=3) data matching {sample_ns.shape[0]} stamps, got {data.shape}")
    n = data.shape[0]
    if grid_ns.shape[0] == 0:
        return np.zeros((0, data.shape[1])), np.zeros(0)
    lo = np.searchsorted(sample_ns, grid_ns - np.int64(period_ns), side="right")  # (T,) first index > t - p
    hi = np.searchsorted(sample_ns, grid_ns, side="right")  # (T,) one past the last index <= t
    count = hi - lo  # (T,)
    # One zero padding row keeps index N legal for reduceat; the odd (gap) segments are discarded.
    bounds = np.stack([lo, hi], axis=1).ravel()  # (2T,)
    padded = np.concatenate([data, np.zeros((1, data.shape[1]))])  # (N+1, D)
    norms = np.linalg.norm(padded[:, :3], axis=1)  # (N+1,)
    sums = np.add.reduceat(padded, bounds, axis=0)[::2]  # (T, D) garbage where count == 0
    peaks = np.maximum.reduceat(norms, bounds)[::2]  # (T,) garbage where count == 0
    empty = count == 0  # (T,) bool
    before = hi - 1  # (T,) nearest-before index, -1 = none
    mean = np.where(empty[:, None], _take(data, before), sums / np.maximum(count, 1)[:, None])  # (T, D)
    max_norm = np.where(empty, _take(norms[:n], before), peaks)  # (T,)
    return mean, max_norm


def _clean(eid: str, name: str, stream: Stream, offset_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Host times sorted and de-duplicated, and the arrival-order index of each kept sample."""
    ts = host_time_ns(stream, offset_ns)  # (N,) int64 arrival order
    held = stream.data.shape[0] if stream.rows is None else ts.shape[0]
    if ts.shape[0] != held:
        raise AlignError(f"episode {eid!r}: stream {name!r} has {held} samples but {ts.shape[0]} timestamps")
    order = clean_order(ts)  # (M,) int64
    return ts[order], order


def frame_rows(
    raw: RawEpisode, clock_offsets: Mapping[str, int], *, control_hz: float, required: Sequence[str]
) -> dict[str, np.ndarray]:
    """The arrival rows :func:`align` takes of each observation stream: all it reads of a camera's frames.

    A function of the streams' timestamps alone (their data may be unread: the reader's
    :data:`~tasks.raw_format.KeepFrames` calls this), with the same timeline and choice as ``align``.

    Returns:
        Stream name -> (K,) int64 increasing, unique arrival-order rows.

    Raises:
        AlignError: as ``align`` raises for the timeline (a required stream missing, no shared span).
    """
    grid = control_grid(*common_span(raw, clock_offsets, required), control_hz)  # (T,) int64
    out = {}
    for name, stream in raw.observations.items():
        ts = host_time_ns(stream, clock_offsets.get(name, 0))  # (N,) arrival order
        order = clean_order(ts)  # (M,)
        idx = nearest_before(ts[order], grid)  # (T,) into the cleaned stream
        out[name] = np.unique(order[idx[idx >= 0]])  # (K,)
    return out


def _held(eid: str, name: str, stream: Stream, rows: np.ndarray) -> np.ndarray:
    """Where arrival ``rows`` (-1: none) are in ``stream.data``, which holds only ``stream.rows`` of them."""
    if stream.rows is None:
        return rows
    has = rows >= 0  # (T,)
    if stream.rows.shape[0] == 0:
        at, absent = np.zeros_like(rows), has
    else:
        at = np.minimum(np.searchsorted(stream.rows, rows), stream.rows.shape[0] - 1)  # (T,)
        absent = has & (stream.rows[at] != rows)
    if absent.any():
        missing = np.setdiff1d(rows[has], stream.rows)
        raise AlignError(
            f"episode {eid!r}: stream {name!r} was read without frame(s) {missing[:5].tolist()} that the timeline "
            f"takes (its frames were kept for other clock offsets or settings); read it with every frame"
        )
    return np.where(has, at, -1)


def _native_period_ns(stream: Stream, ts: np.ndarray, fallback_ns: int) -> float:
    """Nominal period from ``rate_hz``; else the median cleaned spacing; else ``fallback_ns``."""
    rate = stream.rate_hz
    if rate is not None and np.isfinite(rate) and rate > 0:
        return float(rate_to_period_ns(rate))
    if ts.shape[0] >= 2:
        return float(np.median(np.diff(ts)))
    # One sample and no nominal rate: nothing to measure, so judge freshness in control periods.
    return float(fallback_ns)


def _resample(
    ts: np.ndarray,
    data: np.ndarray,
    grid: np.ndarray,
    limit_ns: float,
    order: np.ndarray | None = None,
    held: Callable[[np.ndarray], np.ndarray] | None = None,
    alias: bool = False,
) -> AlignedStream:
    """Causal resampling of a cleaned stream.

    ``order`` maps cleaned to arrival rows; ``held`` maps those to rows of ``data`` (a stream read
    with only some of its frames). ``alias``: ``data`` is the caller's to give up, so when the
    steps take its rows once each, in order (a camera read with only the frames the timeline
    takes), it is the aligned data itself, not a copy.
    """
    idx = nearest_before(ts, grid)  # (T,) int64 into the cleaned stream
    has = idx >= 0  # (T,) bool
    rows = idx if order is None else np.where(has, _take(order, idx), -1)  # (T,) int64 rows of data
    rows = rows if held is None else held(rows)  # (T,) where those rows are in data
    staleness = np.where(has, grid - _take(ts, idx), -1).astype(np.int64)  # (T,) int64
    same = alias and rows.shape[0] == data.shape[0] and bool((rows == np.arange(rows.shape[0])).all())
    return AlignedStream(
        data=data if same else _take(data, rows),  # (T, ...)
        source_index=idx,
        staleness_ns=staleness,
        valid=has & (staleness <= limit_ns),  # (T,) bool
    )


#: Depth frames scaled at a time: the float64 products of a whole stream were 4x its uint16 frames.
METRES_FRAMES = 32


def _metres(depth: np.ndarray, scale: float) -> np.ndarray:
    """(T, H, W) depth units as float32 metres: each scaled in float64 then rounded once; a 0 (no return) stays 0."""
    out = np.empty(depth.shape, np.float32)
    for t in range(0, depth.shape[0], METRES_FRAMES):
        out[t : t + METRES_FRAMES] = np.multiply(depth[t : t + METRES_FRAMES], scale, dtype=np.float64)
    return out


def _depth_scale(eid: str, name: str, stream: Stream, overrides: Mapping[str, float]) -> float | None:
    """Metres per unit for a depth stream (calibration beats the file's attr); None if not depth."""
    if name in overrides:
        scale = overrides[name]
    elif DEPTH_SCALE_ATTR in stream.attrs:
        scale = stream.attrs[DEPTH_SCALE_ATTR]
    else:
        return None
    scale = float(scale)
    if not (np.isfinite(scale) and scale > 0):
        raise AlignError(f"episode {eid!r}: depth stream {name!r} has unusable depth_scale {scale!r}")
    return scale


def _ft_compensated(eid: str, data: np.ndarray, zero_offset: Sequence[float] | None) -> np.ndarray:
    if data.ndim != 2 or data.shape[1] != FT_DIM:
        raise AlignError(f"episode {eid!r}: {FT_STREAM!r} must be (N, {FT_DIM}), got {data.shape}")
    if zero_offset is None:
        return data
    offset = np.asarray(zero_offset, dtype=np.float64)  # (6,)
    if offset.shape != (FT_DIM,):
        raise AlignError(f"episode {eid!r}: ft_zero_offset must have {FT_DIM} values, got {offset.shape}")
    return data.astype(np.float64) - offset  # (N, 6)


def align(
    raw: RawEpisode,
    clock_offsets: Mapping[str, int],
    *,
    control_hz: float,
    required: Sequence[str],
    max_staleness_periods: float,
    depth_scales: Mapping[str, float] | None = None,
    ft_zero_offset: Sequence[float] | None = None,
    consume: bool = False,
) -> AlignedEpisode:
    """Resample every observation and action stream onto the control timeline.

    The timeline is ``control_grid`` over ``common_span`` of the required streams. Every
    stream is mapped to host time, cleaned (sorted, first arrival of a duplicate kept) and
    resampled by ``nearest_before``; ``source_index`` indexes the cleaned stream. Depth
    becomes float32 metres, force-torque is zero-compensated before anything else sees it,
    and non-image observations (``ndim <= 2``) are also kept whole in ``native``.

    Args:
        raw: The episode; never modified, unless ``consume``.
        clock_offsets: Stream name -> ns added to device stamps (absent = 0).
        control_hz: Control rate of the timeline.
        required: Observation streams that define the timeline.
        max_staleness_periods: A sample older than this many native periods is invalid.
        depth_scales: Calibrated metres-per-unit by depth stream; wins over the file's attr.
        ft_zero_offset: Six values subtracted from raw force-torque readings.
        consume: the caller gives ``raw`` up: each camera and depth stream is taken out of
            ``raw.observations`` once it is aligned, so a long episode's raw frames (if nothing
            else holds them) go as its aligned ones come, instead of all of both at once. A
            camera stream read with only the frames the steps take, once each and in order,
            becomes the aligned frames as it is (no copy).

    Returns:
        The aligned episode (all arrays new, but for those frames when ``consume``).

    Raises:
        AlignError: A required stream is missing or empty, the span is empty, or a stream's
            shape or calibration value is unusable.

    """
    eid = raw.episode_id
    grid = control_grid(*common_span(raw, clock_offsets, required), control_hz)  # (T,) int64
    control_period = rate_to_period_ns(control_hz)
    scales = depth_scales or {}

    def resample(stream: Stream, ts: np.ndarray, data: np.ndarray, order: np.ndarray | None = None) -> AlignedStream:
        limit = max_staleness_periods * _native_period_ns(stream, ts, control_period)
        held = None if stream.rows is None else functools.partial(_held, eid, stream.name, stream)
        return _resample(ts, data, grid, limit, order, held, alias=consume and stream.rows is not None)

    observations: dict[str, AlignedStream] = {}
    native: dict[str, NativeStream] = {}
    ft_mean = ft_max_norm = None
    for name in list(raw.observations):
        stream = raw.observations[name]
        scale = _depth_scale(eid, name, stream, scales)
        ts, order = _clean(eid, name, stream, clock_offsets.get(name, 0))
        if is_frame_stream(name, stream.data.ndim):
            # Images and depth: gather only the T chosen frames; a cleaned copy of the whole
            # stream would double the episode's memory for nothing.
            aligned = resample(stream, ts, stream.data, order)
            if consume:
                del raw.observations[name]
            del stream
        else:
            data = stream.data[order]  # (N, ...) cleaned copy
            if name == FT_STREAM:
                data = _ft_compensated(eid, data, ft_zero_offset)  # (N, 6)
                ft_mean, ft_max_norm = window_stats(ts, data, grid, control_period)
            native[name] = NativeStream(data=data, timestamps_ns=ts)
            aligned = resample(stream, ts, data)
        if scale is not None:
            aligned = replace(aligned, data=_metres(aligned.data, scale))
        observations[name] = aligned

    actions: dict[str, AlignedStream] = {}
    for name, stream in raw.actions.items():
        ts, order = _clean(eid, name, stream, clock_offsets.get(name, 0))
        actions[name] = resample(stream, ts, stream.data, order)

    return AlignedEpisode(
        episode_id=eid,
        timestamps_ns=grid,
        control_hz=float(control_hz),
        observations=observations,
        actions=actions,
        native=native,
        ft_window_mean=ft_mean,
        ft_window_max_norm=ft_max_norm,
    )
