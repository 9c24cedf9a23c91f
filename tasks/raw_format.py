"""The contract's raw episode file (contract 1.1): read it robustly, write it atomically.

The reader returns decoded streams (images uint8 RGB whatever the file's encoding and
channel order) and turns every way a file can be broken into a ``RawEpisodeError`` that
names the file, the key, the problem and the fix: a bad file is a rejected episode, never a
crash. The writer is used by the rig simulator and by the ingest cache.
"""

from __future__ import annotations

import io
import itertools
import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import h5py
import imageio.v3 as iio
import numpy as np
from PIL import Image

from tasks.atomic import atomic_path
from tasks.deflate import read_array, read_blocks
from tasks.episode import RawEpisode, Stream, is_frame_stream
from tasks.frame_summary import FrameSummary, joined_summaries, summarize_frames
from tasks.vocab import ID_PATTERN, META_REQUIRED, RAW_FORMAT, Check, ColorOrder, Encoding, StreamKind


class RawEpisodeError(Exception):
    """A raw episode that cannot be used. ``check`` says which report check it fails."""

    def __init__(self, path: Path | str, check: Check, problems: list[str]):
        self.path = str(path)
        self.check = check
        self.problems = problems
        super().__init__(f"{self.path}: " + "; ".join(problems))


def _py(value: Any) -> Any:
    """HDF5 attribute value -> plain JSON-able Python (text that is not UTF-8 gets U+FFFD)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:  # h5py hands back invalid UTF-8 as lone surrogates, which nothing can write
            return value.encode("utf-8", errors="surrogateescape").decode("utf-8", errors="replace")
        return value
    if isinstance(value, np.ndarray):
        return [_py(v) for v in value.tolist()] if value.dtype.kind in "OS" else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list):
        return [_py(v) for v in value]
    return value


#: Pillow modes whose pixels imageio returns as they are (no palette, bit-depth or orientation transform).
_PLAIN_MODES = ("RGB", "L", "I;16")


def decode_frame(data: bytes, encoding: Encoding) -> np.ndarray:
    """One PNG/JPEG frame as imageio reads it (``imageio.v3.imread``, its Pillow plugin's defaults).

    RGB, grey and 16-bit grey images go straight from Pillow to numpy: imageio does the same for
    them, but its plugin's set-up costs ~0.2 ms a frame, as much as decoding a small frame. Any
    other mode goes through imageio itself.
    """
    with Image.open(io.BytesIO(data)) as im:
        if im.mode in _PLAIN_MODES:
            im.load()
            return np.asarray(im)
    return iio.imread(io.BytesIO(data), extension=f".{encoding.value}")


def _blob_blocks(path: Path, key: str, dset: h5py.Dataset) -> Iterator[np.ndarray]:
    """An (N,) column of PNG/JPEG blobs, :data:`FRAME_BLOCK` rows at a time, once its datatype is safe to read.

    Only one block of encoded frames is in memory at once: a whole column is most of a camera's
    size again (a 60 s 256 px PNG stream: ~170 MB of blobs for ~120 MB of frames kept).
    """
    _check_type(path, key, dset.id.get_type())
    for lo in range(0, dset.shape[0], FRAME_BLOCK):
        try:
            block = dset[lo : lo + FRAME_BLOCK]
        except MemoryError as exc:  # a corrupt heap entry can claim terabytes
            raise RawEpisodeError(
                path, Check.READABLE, [f"{key}[{lo}:{lo + FRAME_BLOCK}] is too large to read; re-copy it from the rig"]
            ) from exc
        yield block


def _decode_frames(
    path: Path, key: str, blocks: Iterable[np.ndarray], n: int, encoding: Encoding, rows: np.ndarray | None
) -> tuple[np.ndarray, FrameSummary]:
    """Decode N PNG/JPEG byte blobs, given in blocks: the ``rows`` frames (all when None) and every frame's summary.

    The kept frames form a (K, H, W[, C]) uint8 stack, each decoded into its place (an alpha
    channel dropped). Every frame is decoded and checked, its summary made as it is.
    """
    keep = np.arange(n) if rows is None else rows
    slot = np.full(n, -1, np.int64)  # (N,) place in the stack of each kept frame, -1: not kept
    slot[keep] = np.arange(keep.shape[0])
    frames: np.ndarray | None = None
    block: np.ndarray | None = None  # the last FRAME_BLOCK frames decoded, summarised together
    parts: list[FrameSummary] = []
    for i, blob in enumerate(itertools.chain.from_iterable(blocks)):
        try:
            img = decode_frame(np.asarray(blob, dtype=np.uint8).tobytes(), encoding)
        except Exception as exc:  # noqa: BLE001 - any decoder failure is the same defect to the user
            raise RawEpisodeError(
                path, Check.READABLE, [f"{key}[{i}]: cannot decode {encoding.value} frame ({exc}); re-export it"]
            ) from exc
        if img.ndim == 3 and img.shape[-1] == 4:
            img = img[..., :3]  # PNG with alpha: the contract has no alpha channel
        if frames is None:
            frames = np.empty((keep.shape[0], *img.shape), img.dtype)
            block = None if rows is None else np.empty((min(FRAME_BLOCK, n), *img.shape), img.dtype)
        elif img.shape != frames.shape[1:] or img.dtype != frames.dtype:
            first, this = f"{tuple(frames.shape[1:])} {frames.dtype}", f"{img.shape} {img.dtype}"
            raise RawEpisodeError(
                path, Check.READABLE, [f"{key}: frames have different sizes: [0] is {first}, [{i}] is {this}"]
            )
        if slot[i] >= 0:
            frames[slot[i]] = img
        if block is not None:
            block[i % FRAME_BLOCK] = img
            if i % FRAME_BLOCK == FRAME_BLOCK - 1 or i == n - 1:
                parts.append(summarize_frames(block[: i % FRAME_BLOCK + 1]))
    if frames is None:
        return np.zeros((0, 0, 0, 3), np.uint8), joined_summaries([])
    if rows is None:  # the stack holds every frame: summarised where it is
        parts = [summarize_frames(frames[t : t + FRAME_BLOCK]) for t in range(0, n, FRAME_BLOCK)]
    return frames, joined_summaries(parts)


def _read_frames(path: Path, key: str, dset: h5py.Dataset, rows: np.ndarray | None) -> tuple[np.ndarray, FrameSummary]:
    """A raw (N, H, W[, C]) frame stack: the ``rows`` frames (all when None) and the summary of every frame.

    Read :data:`FRAME_BLOCK` frames at a time (libdeflate), so only the kept frames and one block
    are ever in memory; an alpha channel is dropped.
    """
    _check_type(path, key, dset.id.get_type())
    alpha = dset.ndim == 4 and dset.shape[-1] == 4
    parts: list[FrameSummary] = []
    try:
        if rows is None:
            data = read_array(dset)
            data = np.ascontiguousarray(data[..., :3]) if alpha else data
            for t in range(0, data.shape[0], FRAME_BLOCK):
                parts.append(summarize_frames(data[t : t + FRAME_BLOCK]))
            return data, joined_summaries(parts)
        data = None
        lo = held = 0
        for block in read_blocks(dset, FRAME_BLOCK):  # (one buffer, refilled)
            block = block[..., :3] if alpha else block
            if data is None:  # the dtype as read
                data = np.empty((rows.shape[0], *block.shape[1:]), block.dtype)
            parts.append(summarize_frames(block))
            hi = lo + block.shape[0]
            take = rows[(rows >= lo) & (rows < hi)] - lo
            np.take(block, take, axis=0, out=data[held : held + take.shape[0]], mode="clip")  # (in range)
            lo, held = hi, held + take.shape[0]
    except MemoryError as exc:  # a corrupt dataspace can claim terabytes
        raise RawEpisodeError(
            path, Check.READABLE, [f"{key} claims shape {dset.shape}, too large to read; re-copy it from the rig"]
        ) from exc
    if data is None:  # no frames
        data = np.zeros((0, *dset.shape[1:-1], 3) if alpha else (0, *dset.shape[1:]), dset.dtype)
    return data, joined_summaries(parts)


#: Frames of a raw stack read (and summarised) at a time by :func:`_read_frames`.
FRAME_BLOCK = 32

#: Frames converted per OpenCV call by :func:`bgr_to_rgb` in place.
BGR_FRAMES = 64


def bgr_to_rgb(frames: np.ndarray, *, in_place: bool = False) -> np.ndarray:
    """(N, H, W, 3) BGR -> RGB, a C-contiguous array: ``frames[..., ::-1]``'s values.

    uint8 frames go through OpenCV's ``cvtColor`` (one call over the stack seen as rows of pixels),
    ~4x numpy's copy of the reversed view (29 against 115 ms for the reference rig's 284 frames).
    ``in_place``: the frames are the caller's own, converted where they are when they are a
    writeable C-contiguous uint8 stack (the reader's), :data:`BGR_FRAMES` frames a call, since
    OpenCV copies an input that is also its output: no second copy of a camera stream in memory
    (a 60 s 256 px stream: 78 ms against 513 ms for the copy, most of it the new pages).
    """
    if frames.dtype != np.uint8 or frames.shape[-1] != 3 or frames.size == 0:
        return np.ascontiguousarray(frames[..., ::-1])
    rows = np.ascontiguousarray(frames).reshape(-1, frames.shape[-2], 3)
    if in_place and frames.flags.c_contiguous and frames.flags.writeable:
        step = BGR_FRAMES * int(np.prod(frames.shape[1:-2], dtype=np.int64))  # rows of pixels per call
        for r in range(0, rows.shape[0], step):
            cv2.cvtColor(rows[r : r + step], cv2.COLOR_BGR2RGB, dst=rows[r : r + step])
        return frames
    return cv2.cvtColor(rows, cv2.COLOR_BGR2RGB).reshape(frames.shape)


_VLEN_CLASS = 9  # datatype message class of variable-length types (HDF5 file format spec, datatype message)


def _corrupt_type(type_id: h5py.h5t.TypeID) -> bool:
    """A variable-length type (at any depth) whose kind is a reserved value: a corrupt datatype message.

    libhdf5 (1.14) converts such a type with its write callback and segfaults, which no ``except`` can
    catch, so the reader checks every type before it reads data of it. ``H5Tencode`` gives the datatype
    message after a 2-byte prefix: bits 0-3 of its byte 0 are the class, of byte 1 the variable-length kind
    (0 sequence, 1 string; 2-15 reserved).
    """
    msg = type_id.encode()[2:]
    if msg[0] & 0x0F == _VLEN_CLASS:
        kind = msg[1] & 0x0F
        return kind > 1 or (kind == 0 and _corrupt_type(type_id.get_super()))
    if isinstance(type_id, h5py.h5t.TypeCompoundID):
        return any(_corrupt_type(type_id.get_member_type(i)) for i in range(type_id.get_nmembers()))
    if isinstance(type_id, h5py.h5t.TypeArrayID):
        return _corrupt_type(type_id.get_super())
    return False


def _check_type(path: Path, key: str, type_id: h5py.h5t.TypeID) -> None:
    if _corrupt_type(type_id):
        raise RawEpisodeError(path, Check.READABLE, [f"{key} has a corrupt datatype; re-copy it from the rig"])


def _read(path: Path, key: str, dset: h5py.Dataset) -> Any:
    """``dset[()]``, once its datatype is safe to read; a shape too large to hold is an error, not a crash.

    gzip chunks are inflated by libdeflate (:func:`tasks.deflate.read_array`): the same values.
    """
    _check_type(path, key, dset.id.get_type())
    try:
        return read_array(dset)
    except MemoryError as exc:  # a corrupt dataspace can claim terabytes
        raise RawEpisodeError(
            path, Check.READABLE, [f"{key} claims shape {dset.shape}, too large to read; re-copy it from the rig"]
        ) from exc


def _attrs(path: Path, owner: str, obj: h5py.Group | h5py.File) -> dict[str, Any]:
    """Every attribute of ``obj`` as plain Python, once its datatype is safe to read."""
    out = {}
    for name in obj.attrs:
        _check_type(path, f"{owner} attr {name!r}", obj.attrs.get_id(name).get_type())
        out[name] = _py(obj.attrs[name])
    return out


#: Positive finite ``rate_hz`` the time bases can use: a period of 1 ns up to ~31 years, in int64 ns.
_RATE_RANGE_HZ = (1e-9, 1e9)


def _dataset(path: Path, group: h5py.Group, key: str, member: str) -> h5py.Dataset:
    if member not in group:
        raise RawEpisodeError(path, Check.READABLE, [f"{key}/{member} is missing; every stream needs it"])
    obj = group[member]
    if not isinstance(obj, h5py.Dataset):
        raise RawEpisodeError(path, Check.READABLE, [f"{key}/{member} is not a dataset; re-export the stream"])
    return obj


def _timestamps(path: Path, key: str, dset: h5py.Dataset) -> np.ndarray:
    if dset.ndim != 1 or not np.issubdtype(dset.dtype, np.integer):
        raise RawEpisodeError(path, Check.READABLE, [f"{key} must be int64 (N,), got {dset.dtype} {dset.shape}"])
    return np.asarray(_read(path, key, dset)).astype(np.int64)


def _check_attrs(path: Path, key: str, attrs: dict[str, Any]) -> Encoding:
    """The stream attributes later stages compute with (contract 1.1); return the image encoding."""
    problems = []
    rate = attrs.get("rate_hz")
    if rate is not None:
        if isinstance(rate, bool) or not isinstance(rate, int | float):
            problems.append(f"{key} attr 'rate_hz' is {rate!r}; write the nominal rate as a number of Hz")
        elif math.isfinite(rate) and rate > 0 and not _RATE_RANGE_HZ[0] <= rate <= _RATE_RANGE_HZ[1]:
            problems.append(
                f"{key} attr 'rate_hz' is {rate!r} Hz, outside [{_RATE_RANGE_HZ[0]:g}, {_RATE_RANGE_HZ[1]:g}] "
                f"(timestamps are int64 ns); fix the recorder's rate"
            )
    scale = attrs.get("depth_scale")
    if scale is not None and (isinstance(scale, bool) or not isinstance(scale, int | float)):
        problems.append(f"{key} attr 'depth_scale' is {scale!r}; write the metres per unit as a number")
    names = attrs.get("names")
    if names is not None and not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
        problems.append(f"{key} attr 'names' is {names!r}; write one string per column")
    encoding = attrs.get("encoding", Encoding.RAW.value)
    known = [e.value for e in Encoding]
    if not isinstance(encoding, str) or encoding not in known:
        problems.append(f"{key} attr 'encoding' is {encoding!r}, expected one of {known}")
    if problems:
        raise RawEpisodeError(path, Check.READABLE, problems)
    return Encoding(encoding)


def _check_data(path: Path, key: str, dset: h5py.Dataset, encoding: Encoding, n: int) -> None:
    """A stream's data layout and length, checked before anything of it is read."""
    if encoding != Encoding.RAW and dset.ndim != 1:
        raise RawEpisodeError(
            path, Check.READABLE, [f"{key} must be (N,) {encoding.value} blobs, got shape {dset.shape}"]
        )
    if dset.ndim == 0 or (encoding == Encoding.RAW and dset.dtype.kind not in "biuf"):
        raise RawEpisodeError(
            path,
            Check.READABLE,
            [
                f"{key} is {dset.dtype} {dset.shape}, which encoding 'raw' cannot hold: write numbers, first axis "
                f"= samples (images uint8 (N,H,W,3), depth uint16 (N,H,W)), or set 'encoding' to the frames' format"
            ],
        )
    if dset.shape[0] != n:
        raise RawEpisodeError(path, Check.READABLE, [f"{key} has {dset.shape[0]} samples but timestamps_ns has {n}"])
    if encoding == Encoding.RAW and n > 0 and dset.size == 0:
        raise RawEpisodeError(path, Check.READABLE, [f"{key} has {n} samples of shape {dset.shape[1:]}: no values"])


@dataclass(frozen=True)
class _Header:
    """A stream's timestamps and attributes, read before its data (the timeline can be known first)."""

    key: str
    data: h5py.Dataset
    encoding: Encoding
    stream: Stream  # its data an (N, 0) placeholder


def _read_header(path: Path, group: h5py.Group, kind: StreamKind, name: str) -> _Header:
    key = f"/{kind.value}/{name}"
    data_set = _dataset(path, group, key, "data")
    ts = _timestamps(path, f"{key}/timestamps_ns", _dataset(path, group, key, "timestamps_ns"))
    attrs = _attrs(path, key, group)
    dev = None
    if "device_timestamps_ns" in group:
        dev_key = f"{key}/device_timestamps_ns"
        dev = _timestamps(path, dev_key, _dataset(path, group, key, "device_timestamps_ns"))
        if dev.shape != ts.shape:
            raise RawEpisodeError(
                path, Check.READABLE, [f"{dev_key} has {dev.shape[0]} samples, timestamps_ns {ts.shape[0]}"]
            )
    encoding = _check_attrs(path, key, attrs)
    placeholder = np.zeros((ts.shape[0], 0), np.uint8)
    stream = Stream(name=name, kind=kind, data=placeholder, timestamps_ns=ts, device_timestamps_ns=dev, attrs=attrs)
    return _Header(key=key, data=data_set, encoding=encoding, stream=stream)


def _read_stream(path: Path, header: _Header, rows: np.ndarray | None) -> Stream:
    """The stream's data decoded; a camera or depth stream's only at ``rows`` (all when None), with its summary."""
    stream, key, dset = header.stream, f"{header.key}/data", header.data
    n = len(stream)
    _check_data(path, key, dset, header.encoding, n)
    frames = is_frame_stream(stream.name, 3 if header.encoding != Encoding.RAW else dset.ndim)
    rows = rows if frames else None
    if rows is not None:
        rows = np.unique(np.asarray(rows, np.int64))  # (K,) increasing
        if rows.size and (rows[0] < 0 or rows[-1] >= n):
            # the caller's mistake, not the file's (an IndexError is not turned into the file's READABLE)
            raise IndexError(f"{key}: rows to keep must lie in [0, {n}), got {rows[0]}..{rows[-1]}")
    summary = None
    if header.encoding != Encoding.RAW:
        data, summary = _decode_frames(path, key, _blob_blocks(path, key, dset), n, header.encoding, rows)
    elif frames:
        data, summary = _read_frames(path, key, dset, rows)
    else:
        data = np.asarray(_read(path, key, dset))
    if not frames:
        summary = None  # (an encoded stream named force_torque: align refuses its shape)
    if stream.attrs.get("color_order", ColorOrder.RGB.value) == ColorOrder.BGR.value and data.ndim == 4:
        data = bgr_to_rgb(data, in_place=True)  # OpenCV rigs write BGR; the pipeline is RGB everywhere
    data = np.ascontiguousarray(data)
    return replace(stream, data=data, rows=rows, summary=summary)


def _read_metadata(path: Path, f: h5py.File) -> dict[str, Any]:
    if "metadata" not in f:
        raise RawEpisodeError(path, Check.METADATA, ["/metadata is missing; write the JSON object of contract 1.1"])
    if not isinstance(f["metadata"], h5py.Dataset):
        raise RawEpisodeError(path, Check.METADATA, ["/metadata is not a dataset; write it as contract 1.1 says"])
    raw = _read(path, "/metadata", f["metadata"])
    text = raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else str(raw)
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RawEpisodeError(
            path, Check.METADATA, [f"/metadata is not valid JSON ({exc.msg} at char {exc.pos})"]
        ) from exc
    except (RecursionError, ValueError) as exc:  # nested too deeply; an integer past Python's digit limit
        raise RawEpisodeError(path, Check.METADATA, [f"/metadata cannot be parsed as JSON ({exc})"]) from exc
    if not isinstance(meta, dict):
        raise RawEpisodeError(path, Check.METADATA, ["/metadata must be a JSON object"])
    try:
        json.dumps(meta, ensure_ascii=False).encode("utf-8")
    except UnicodeEncodeError as exc:  # JSON allows "\ud800"; UTF-8, and so every record written from it, does not
        raise RawEpisodeError(
            path, Check.METADATA, ["/metadata holds a lone surrogate escape (e.g. \\ud800), not text; write UTF-8"]
        ) from exc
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
        return meta, str(_attrs(path, "root", f).get("language_instruction", ""))


#: What a build keeps of a raw episode's camera and depth streams: given the episode with its streams'
#: timestamps and attributes (their data an (N, 0) placeholder), the arrival rows to keep of each
#: stream it names (a stream it does not name, and every stream when it returns None, is kept whole).
KeepFrames = Callable[[RawEpisode], Mapping[str, np.ndarray] | None]


def read_raw_episode(path: Path, keep: KeepFrames | None = None) -> RawEpisode:
    """Read a raw episode file; raise RawEpisodeError for anything that makes it unusable.

    ``keep``: the frames of each camera and depth stream to hold (:data:`KeepFrames`); every frame is
    still decoded and checked, and its :class:`~tasks.episode.FrameSummary` made, whatever is kept.
    """
    with _readable(path):
        with h5py.File(path, "r") as f:
            root_attrs = _attrs(path, "root", f)
            fmt = root_attrs.get("format")
            if fmt != RAW_FORMAT:
                raise RawEpisodeError(path, Check.READABLE, [f"root attr 'format' is {fmt!r}, expected '{RAW_FORMAT}'"])
            meta = _read_metadata(path, f)
            eid = check_episode_id(path, meta)
            headers: dict[StreamKind, dict[str, _Header]] = {StreamKind.OBSERVATION: {}, StreamKind.ACTION: {}}
            for kind, found in headers.items():
                if kind.value not in f:
                    continue
                for name, group in f[kind.value].items():
                    if not isinstance(name, str):  # h5py hands back a name that is not UTF-8 as bytes
                        raise RawEpisodeError(
                            path,
                            Check.READABLE,
                            [f"/{kind.value} has a stream named {name!r}, not UTF-8; re-copy it from the rig"],
                        )
                    if isinstance(group, h5py.Group):
                        found[name] = _read_header(path, group, kind, name)
            instruction = str(root_attrs.get("language_instruction", ""))

            def episode(streams: dict[StreamKind, dict[str, Stream]]) -> RawEpisode:
                return RawEpisode(
                    episode_id=eid,
                    source=str(path),
                    metadata=meta,
                    language_instruction=instruction,
                    observations=streams[StreamKind.OBSERVATION],
                    actions=streams[StreamKind.ACTION],
                )

            timeline = episode({k: {n: h.stream for n, h in hs.items()} for k, hs in headers.items()})
            rows = (keep(timeline) if keep is not None else None) or {}
            streams = {
                kind: {n: _read_stream(path, h, rows.get(n) if kind is StreamKind.OBSERVATION else None)
                       for n, h in hs.items()}
                for kind, hs in headers.items()
            }  # fmt: skip
    return episode(streams)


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
