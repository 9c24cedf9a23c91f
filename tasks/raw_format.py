"""The contract's raw episode file (contract 1.1): read it robustly, write it atomically.

The reader returns decoded streams (images uint8 RGB whatever the file's encoding and
channel order) and turns every way a file can be broken into a ``RawEpisodeError`` that
names the file, the key, the problem and the fix: a bad file is a rejected episode, never a
crash. The writer is used by the rig simulator and by the ingest cache.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import imageio.v3 as iio
import numpy as np

from tasks.atomic import atomic_path
from tasks.episode import RawEpisode, Stream
from tasks.vocab import ID_PATTERN, META_REQUIRED, RAW_FORMAT, Check, ColorOrder, Encoding, StreamKind


class RawEpisodeError(Exception):
    """A raw episode that cannot be used. ``check`` says which report check it fails."""

    def __init__(self, path: Path | str, check: Check, problems: list[str]):
        self.path = str(path)
        self.check = check
        self.problems = problems
        super().__init__(f"{self.path}: " + "; ".join(problems))


def _py(value: Any) -> Any:
    """HDF5 attribute value -> plain JSON-able Python."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        return [_py(v) for v in value.tolist()] if value.dtype == object else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list):
        return [_py(v) for v in value]
    return value


def _decode_frames(path: Path, key: str, blobs: np.ndarray, encoding: Encoding) -> np.ndarray:
    """Decode a (N,) array of PNG/JPEG byte blobs into (N, H, W, C) uint8."""
    frames = []
    for i, blob in enumerate(blobs):
        try:
            img = iio.imread(io.BytesIO(np.asarray(blob, dtype=np.uint8).tobytes()), extension=f".{encoding.value}")
        except Exception as exc:  # noqa: BLE001 - any decoder failure is the same defect to the user
            raise RawEpisodeError(
                path, Check.READABLE, [f"{key}[{i}]: cannot decode {encoding.value} frame ({exc}); re-export it"]
            ) from exc
        frames.append(img)
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise RawEpisodeError(path, Check.READABLE, [f"{key}: frames have different sizes {sorted(shapes)}"])
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)


def _read_stream(path: Path, group: h5py.Group, kind: StreamKind, name: str) -> Stream:
    key = f"/{kind.value}/{name}"
    for member in ("data", "timestamps_ns"):
        if member not in group:
            raise RawEpisodeError(path, Check.READABLE, [f"{key}/{member} is missing; every stream needs it"])
    attrs = {k: _py(v) for k, v in group.attrs.items()}
    ts = np.asarray(group["timestamps_ns"][()])
    if ts.ndim != 1 or not np.issubdtype(ts.dtype, np.integer):
        raise RawEpisodeError(
            path, Check.READABLE, [f"{key}/timestamps_ns must be int64 (N,), got {ts.dtype} {ts.shape}"]
        )
    dev = None
    if "device_timestamps_ns" in group:
        dev = np.asarray(group["device_timestamps_ns"][()]).astype(np.int64)
        if dev.shape != ts.shape:
            raise RawEpisodeError(
                path,
                Check.READABLE,
                [f"{key}/device_timestamps_ns has {dev.shape[0]} samples, timestamps_ns {ts.shape[0]}"],
            )
    dset = group["data"]
    encoding = Encoding(attrs.get("encoding", Encoding.RAW.value))
    if encoding == Encoding.RAW:
        data = np.asarray(dset[()])
    else:
        data = _decode_frames(path, f"{key}/data", dset[()], encoding)
    if data.ndim == 4 and data.shape[-1] == 4:
        data = data[..., :3]  # PNG with alpha: the contract has no alpha channel
    if attrs.get("color_order", ColorOrder.RGB.value) == ColorOrder.BGR.value and data.ndim == 4:
        data = data[..., ::-1]  # OpenCV rigs write BGR; the pipeline is RGB everywhere
    data = np.ascontiguousarray(data)
    if data.shape[0] != ts.shape[0]:
        raise RawEpisodeError(
            path, Check.READABLE, [f"{key}/data has {data.shape[0]} samples but timestamps_ns has {ts.shape[0]}"]
        )
    return Stream(
        name=name, kind=kind, data=data, timestamps_ns=ts.astype(np.int64), device_timestamps_ns=dev, attrs=attrs
    )


def _read_metadata(path: Path, f: h5py.File) -> dict[str, Any]:
    if "metadata" not in f:
        raise RawEpisodeError(path, Check.METADATA, ["/metadata is missing; write the JSON object of contract 1.1"])
    raw = f["metadata"][()]
    text = raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else str(raw)
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RawEpisodeError(
            path, Check.METADATA, [f"/metadata is not valid JSON ({exc.msg} at char {exc.pos})"]
        ) from exc
    if not isinstance(meta, dict):
        raise RawEpisodeError(path, Check.METADATA, ["/metadata must be a JSON object"])
    missing = [k for k in META_REQUIRED if k not in meta]
    if missing:
        raise RawEpisodeError(
            path, Check.METADATA, [f"/metadata lacks required key(s) {missing}; add them at the collection station"]
        )
    return meta


def check_episode_id(path: Path, meta: dict[str, Any]) -> str:
    """The metadata's episode_id, if it matches the pattern and the file name; else raise."""
    eid = meta.get("episode_id")
    problems = []
    if not isinstance(eid, str) or not ID_PATTERN.match(eid):
        problems.append(f"/metadata episode_id {eid!r} does not match {ID_PATTERN.pattern}")
    elif eid != path.stem:
        problems.append(f"/metadata episode_id {eid!r} disagrees with the file name '{path.name}'")
    if problems:
        raise RawEpisodeError(path, Check.EPISODE_ID, [*problems, "rename the file or fix the metadata"])
    return eid


@contextmanager
def _readable(path: Path) -> Iterator[None]:
    """Turn any low-level failure of reading ``path`` into a RawEpisodeError under ``readable``."""
    try:
        yield
    except RawEpisodeError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
        raise RawEpisodeError(
            path,
            Check.READABLE,
            [f"not a readable HDF5 episode ({type(exc).__name__}: {exc}); re-copy it from the rig"],
        ) from exc


def read_episode_header(path: Path) -> tuple[dict[str, Any], str]:
    """Only the metadata and the language instruction of a raw episode (no stream is decoded).

    Raises:
        RawEpisodeError: the file is not a readable episode, or its metadata is unusable.
    """
    with _readable(path), h5py.File(path, "r") as f:
        meta = _read_metadata(path, f)
        check_episode_id(path, meta)
        return meta, str(_py(f.attrs.get("language_instruction", "")))


def read_raw_episode(path: Path) -> RawEpisode:
    """Read a raw episode file; raise RawEpisodeError for anything that makes it unusable."""
    with _readable(path):
        with h5py.File(path, "r") as f:
            fmt = _py(f.attrs.get("format"))
            if fmt != RAW_FORMAT:
                raise RawEpisodeError(path, Check.READABLE, [f"root attr 'format' is {fmt!r}, expected '{RAW_FORMAT}'"])
            meta = _read_metadata(path, f)
            eid = check_episode_id(path, meta)
            streams: dict[StreamKind, dict[str, Stream]] = {StreamKind.OBSERVATION: {}, StreamKind.ACTION: {}}
            for kind, found in streams.items():
                if kind.value not in f:
                    continue
                for name, group in f[kind.value].items():
                    if isinstance(group, h5py.Group):
                        found[name] = _read_stream(path, group, kind, name)
            instruction = _py(f.attrs.get("language_instruction", ""))
    return RawEpisode(
        episode_id=eid,
        source=str(path),
        metadata=meta,
        language_instruction=str(instruction),
        observations=streams[StreamKind.OBSERVATION],
        actions=streams[StreamKind.ACTION],
    )


def _encode_frames(data: np.ndarray, encoding: Encoding) -> np.ndarray:
    blobs = np.empty(data.shape[0], dtype=object)
    for i, frame in enumerate(data):
        kwargs = {"quality": 95} if encoding == Encoding.JPEG else {}
        blobs[i] = np.frombuffer(iio.imwrite("<bytes>", frame, extension=f".{encoding.value}", **kwargs), np.uint8)
    return blobs


def _write_attr(group: h5py.Group | h5py.File, key: str, value: Any) -> None:
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        group.attrs[key] = np.array(value, dtype=h5py.string_dtype())
    elif isinstance(value, dict):
        group.attrs[key] = json.dumps(value)
    else:
        group.attrs[key] = value


def write_stream(root: h5py.File, stream: Stream, *, compression: str | None = "gzip") -> None:
    """Write one stream in contract form, encoding images as its attrs say (RGB data in memory)."""
    g = root.require_group(stream.kind.value).create_group(stream.name)
    for k, v in stream.attrs.items():
        _write_attr(g, k, v)
    data = stream.data
    if data.ndim == 4 and stream.attrs.get("color_order") == ColorOrder.BGR.value:
        data = data[..., ::-1]
    encoding = Encoding(stream.attrs.get("encoding", Encoding.RAW.value))
    if data.ndim >= 3 and encoding != Encoding.RAW:
        g.create_dataset("data", data=_encode_frames(data, encoding), dtype=h5py.vlen_dtype(np.uint8))
    else:
        comp = compression if data.ndim >= 3 else None
        g.create_dataset("data", data=np.ascontiguousarray(data), compression=comp)
    g.create_dataset("timestamps_ns", data=stream.timestamps_ns.astype(np.int64))
    if stream.device_timestamps_ns is not None:
        g.create_dataset("device_timestamps_ns", data=stream.device_timestamps_ns.astype(np.int64))


def write_raw_episode(path: Path, episode: RawEpisode, *, compression: str | None = "gzip") -> None:
    """Write an episode in the contract's raw format, atomically (temporary name, then rename)."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = RAW_FORMAT
        f.attrs["language_instruction"] = episode.language_instruction
        f.create_dataset("metadata", data=json.dumps(episode.metadata, sort_keys=True), dtype=h5py.string_dtype())
        for stream in (*episode.observations.values(), *episode.actions.values()):
            write_stream(f, stream, compression=compression)
