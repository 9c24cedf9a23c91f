"""What validation reads of every camera and depth frame, made as the frames are decoded.

The reader keeps only the frames alignment takes (:data:`tasks.raw_format.KeepFrames`); the
checks that read every frame (black frames, depth completion, NaN in float frames) read this
summary of all of them instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FrameSummary:
    """Per frame of one stream, in arrival order."""

    mean: np.ndarray  # (N,) float64 mean of all the frame's values (pixels x channels)
    nonzero: np.ndarray  # (N,) int64 values that are not 0 (depth: pixels with a return)
    nonfinite: np.ndarray  # (N,) int64 NaN/inf values (0 for integer frames)

    def __len__(self) -> int:
        return int(self.mean.shape[0])


def _exact_sums(frames: np.ndarray) -> np.ndarray | None:
    """(N,) float64 sums of uint8/uint16 (N, H, W[, C<=4]) frames by OpenCV (7x numpy's cast-and-add), else None.

    OpenCV adds 8- and 16-bit values in integers, so each sum is exact (< 2**53).
    """
    planes = frames.ndim == 3 or (frames.ndim == 4 and frames.shape[-1] <= 4)  # OpenCV sums up to 4 channels
    if frames.dtype not in (np.uint8, np.uint16) or not planes:
        return None
    frames = np.ascontiguousarray(frames)
    return np.array([sum(cv2.sumElems(f)) for f in frames], np.float64)


def summarize_frames(frames: np.ndarray) -> FrameSummary:
    """The :class:`FrameSummary` of an (N, ...) stack of frames.

    The values validation computed over a whole stack, frame by frame: an integer frame's mean is
    its exact sum divided by its size once (numpy's ``mean`` of a uint8/uint16 stack gives those
    very values: its float64 sums of integers are exact), so a summary made a block of frames at a
    time equals one made of the whole stream.
    """
    n = int(frames.shape[0])
    flat = frames.reshape(n, -1)  # (N, P)
    size = max(flat.shape[1], 1)
    if flat.dtype.kind in "biu":
        sums = _exact_sums(frames)
        sums = flat.sum(axis=1, dtype=np.int64).astype(np.float64) if sums is None else sums  # (N,) exact
        nonfinite = np.zeros(n, np.int64)
    else:
        sums = flat.sum(axis=1, dtype=np.float64)
        nonfinite = (flat.shape[1] - np.count_nonzero(np.isfinite(flat), axis=1)).astype(np.int64)
    # row by row: count_nonzero along an axis makes a bool copy of what it counts (9x slower)
    nonzero = np.fromiter((np.count_nonzero(row) for row in flat), np.int64, n)
    return FrameSummary(mean=sums / size, nonzero=nonzero, nonfinite=nonfinite)


def joined_summaries(parts: list[FrameSummary]) -> FrameSummary:
    """Summaries of consecutive blocks of one stream, as one."""
    if not parts:
        return FrameSummary(np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))
    fields = ("mean", "nonzero", "nonfinite")
    return FrameSummary(*(np.concatenate([getattr(p, f) for p in parts]) for f in fields))
