"""Typed containers the stages hand each other. Stages return new values, never mutate these."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasks.frame_summary import FrameSummary, summarize_frames
from tasks.vocab import StreamKind

#: The force-torque stream: 2-D like a vector stream, whatever its sensor's layout.
FT_STREAM = "force_torque"


def is_frame_stream(name: str, ndim: int) -> bool:
    """Whether a stream of decoded ``ndim`` is camera or depth frames (gathered frame by frame, not kept native)."""
    return ndim > 2 and name != FT_STREAM


@dataclass(frozen=True)
class Stream:
    """One sensor or command stream at its native rate, decoded.

    Images are always uint8 RGB ``(N, H, W, 3)`` after reading (BGR and PNG/JPEG are
    converted by the reader, which records the source form in ``attrs``); depth stays
    uint16 ``(N, H, W)`` in sensor units until alignment applies ``depth_scale``.

    A camera or depth stream read for one build may hold only some of its frames: ``rows`` then
    names the arrival-order samples ``data`` holds (those alignment takes), and ``summary`` is
    made of every frame. ``len`` is always the number of samples (of ``timestamps_ns``).
    """

    name: str
    kind: StreamKind
    data: np.ndarray  # (N, ...) first axis = samples; (K, ...) the samples ``rows`` names
    timestamps_ns: np.ndarray  # (N,) int64 host receive time
    device_timestamps_ns: np.ndarray | None = None  # (N,) int64 sensor clock, optional
    attrs: dict[str, Any] = field(default_factory=dict)  # units, frame, rate_hz, names, ...
    rows: np.ndarray | None = None  # (K,) int64 increasing arrival rows ``data`` holds; None: all N
    summary: FrameSummary | None = None  # of all N frames, when the reader made it

    @property
    def rate_hz(self) -> float | None:
        """Nominal rate from the stream's ``rate_hz`` attribute, if present."""
        rate = self.attrs.get("rate_hz")
        return float(rate) if rate is not None else None

    def __len__(self) -> int:
        return int(self.timestamps_ns.shape[0])

    def frame_summary(self) -> FrameSummary:
        """The summary of every frame: the reader's, else made of ``data`` (which then holds them all)."""
        if self.summary is not None:
            return self.summary
        if self.rows is not None:
            raise ValueError(f"stream {self.name!r} holds {self.rows.shape[0]} of its frames and no summary of them")
        return summarize_frames(self.data)


@dataclass(frozen=True)
class RawEpisode:
    """A raw episode file as read: metadata plus every stream, decoded, unaligned."""

    episode_id: str
    source: str  # path of the file it came from (for messages only, never to build paths)
    metadata: dict[str, Any]
    language_instruction: str
    observations: dict[str, Stream]
    actions: dict[str, Stream] = field(default_factory=dict)

    def stream(self, name: str) -> Stream | None:
        """Observation or action stream by name, observations first."""
        return self.observations.get(name) or self.actions.get(name)


@dataclass(frozen=True)
class AlignedStream:
    """One stream resampled to the control timeline by most-recent-sample-at-or-before."""

    data: np.ndarray  # (T, ...) chosen samples; rows with no sample yet are zeros
    source_index: np.ndarray  # (T,) int64 index into the cleaned native stream, -1 = none yet
    staleness_ns: np.ndarray  # (T,) int64 step time minus chosen sample time, -1 = none
    valid: np.ndarray  # (T,) bool sample exists and is fresher than the staleness limit


@dataclass(frozen=True)
class NativeStream:
    """A stream kept whole at its native rate, on host time after clock mapping and cleaning."""

    data: np.ndarray  # (N, ...)
    timestamps_ns: np.ndarray  # (N,) int64 host time, sorted, unique


@dataclass(frozen=True)
class AlignedEpisode:
    """Every stream on one control-rate timeline, plus what alignment measured."""

    episode_id: str
    timestamps_ns: np.ndarray  # (T,) int64 control steps, host time
    control_hz: float
    observations: dict[str, AlignedStream]
    actions: dict[str, AlignedStream]
    native: dict[str, NativeStream]  # non-image streams kept at raw rate
    ft_window_mean: np.ndarray | None = None  # (T, 6) mean over (t - period, t]
    ft_window_max_norm: np.ndarray | None = None  # (T,) max |force| over (t - period, t]
