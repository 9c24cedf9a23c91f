"""Time bases shared by validation and alignment: clock mapping and timestamp cleaning."""

from __future__ import annotations

import numpy as np

from tasks.episode import Stream
from tasks.vocab import NS_PER_S


def host_time_ns(stream: Stream, clock_offset_ns: int) -> np.ndarray:
    """Host-clock time of each sample: ``device + offset`` when device stamps exist, else host.

    Returns:
        (N,) int64, in arrival order (not yet cleaned).
    """
    if stream.device_timestamps_ns is not None:
        return stream.device_timestamps_ns.astype(np.int64) + np.int64(clock_offset_ns)
    return stream.timestamps_ns.astype(np.int64)


def clean_order(ts: np.ndarray) -> np.ndarray:
    """Indices that sort samples by time and drop duplicated timestamps (first arrival wins).

    A stable sort keeps arrival order among equal stamps, so the first-received copy of a
    duplicated sample is the one kept.

    Returns:
        (M,) int64 indices into ``ts``; ``ts[idx]`` is strictly increasing.
    """
    order = np.argsort(ts, kind="stable")
    sorted_ts = ts[order]
    keep = np.ones(order.shape[0], dtype=bool)
    keep[1:] = sorted_ts[1:] != sorted_ts[:-1]
    return order[keep].astype(np.int64)


def backwards_steps(ts: np.ndarray) -> int:
    """Number of consecutive pairs (in arrival order) whose time goes backwards."""
    if ts.shape[0] < 2:
        return 0
    return int(np.count_nonzero(np.diff(ts) < 0))


def period_ns(rate_hz: float) -> int:
    """Nominal sample period in integer nanoseconds."""
    return int(round(NS_PER_S / rate_hz))
