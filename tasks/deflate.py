"""zlib streams made once and reused: a depth frame is deflated once for both exports.

Every stream is made by :func:`compress`, libdeflate's zlib compressor (the ``deflate`` package):
about twice as fast as zlib's at the same level, ratios within 1% on camera frames (measured on
the real D435 frame of ``shared/data/real`` and on simulated ones; ``bench/bench_build.py``), and
an ordinary zlib stream that HDF5's deflate filter, TFDS's ZLIB tensors and ``zlib.decompress``
all read. Its output for given bytes and level is fixed by the pinned release.

The HDF5 export writes each depth frame as one gzip chunk (HDF5's deflate filter stores a zlib
stream of the chunk's bytes); the RLDS export stores the same frame as a ZLIB-encoded TFDS tensor
(a zlib stream of the same bytes). So the HDF5 writer deflates each frame once (or copies a
processed file's chunk made at the same level), writes it with ``write_direct_chunk`` and keeps
it in a :class:`FrameStreams`, in frame order; the RLDS record takes those very streams
(:mod:`tasks.rlds.record`) instead of compressing the frames again.

:func:`write_frames` is the one writer of per-frame gzip chunks (processed camera stacks and the
HDF5 export's), so that a chunk is always ``compress(frame, level)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import deflate as libdeflate
import h5py
import numpy as np
from h5py._objects import phil


def compress(data: bytes, level: int) -> bytes:
    """The zlib stream of ``data`` at ``level`` (0-9), made by libdeflate."""
    return bytes(libdeflate.zlib_compress(data, int(level)))


def decompress(stream: bytes, size: int) -> bytes:
    """The ``size`` bytes a zlib stream holds (libdeflate).

    Raises:
        ValueError: the stream is not a whole zlib stream, or holds more or fewer than ``size``
            bytes (libdeflate refuses more and returns fewer: both are refused here).
    """
    try:
        data = bytes(libdeflate.zlib_decompress(stream, int(size)))
    except libdeflate.DeflateError as exc:
        raise ValueError(f"not a zlib stream of {size} bytes ({exc})") from None
    if len(data) != size:
        raise ValueError(f"a zlib stream of {len(data)} bytes, not {size}")
    return data


@dataclass
class FrameStreams:
    """Each frame's zlib stream at one ``level``, in frame order, per frame stack (by modality name)."""

    level: int
    streams: dict[str, list[bytes]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 <= int(self.level) <= 9:
            raise ValueError(f"zlib level must be 0..9, got {self.level}")

    def stack(self, name: str) -> list[bytes]:
        """The (new, empty) list that ``name``'s streams are appended to as its frames are written."""
        self.streams[name] = []
        return self.streams[name]


def create_frames(group: h5py.Group, name: str, shape: tuple[int, ...], dtype: np.dtype, level: int) -> h5py.Dataset:
    """An empty (T, ...) frame stack, one frame per chunk, gzip at ``level`` (filled by :func:`write_frames`)."""
    return group.create_dataset(
        name, shape=shape, dtype=np.dtype(dtype).newbyteorder("<"), chunks=(1, *shape[1:]),
        compression="gzip", compression_opts=int(level),
    )  # fmt: skip


def stored_as_streams(ds: h5py.Dataset, shape: tuple[int, ...], dtype: np.dtype, level: int | None) -> bool:
    """Whether ``ds``'s chunks are the zlib streams at ``level`` of (T, ...) ``dtype`` frames of ``shape``, one each.

    Same shape and dtype (little-endian), one frame per chunk, gzip at ``level`` and no other filter:
    each chunk, as stored, is ``compress(frame.tobytes(), level)`` (a frame stack :func:`write_frames`
    wrote), so it can go into an export or a record as it is.
    """
    return (
        level is not None
        and ds.shape == tuple(shape)
        and ds.dtype == np.dtype(dtype).newbyteorder("<")
        and ds.chunks == (1, *shape[1:])
        and ds.compression == "gzip"
        and ds.compression_opts == level
        and not ds.shuffle
        and not ds.fletcher32
        and ds.scaleoffset is None
    )


def write_frames(ds: h5py.Dataset, frames: np.ndarray, level: int, keep: list[bytes] | None = None) -> None:
    """Each frame as one gzip chunk deflated here: what HDF5's deflate filter stores, a zlib stream of its bytes.

    ``ds`` is a stack made by :func:`create_frames` at ``level``; each stream is appended to ``keep``
    when given (the RLDS record of the same frames takes them from there).
    """
    frames = np.ascontiguousarray(frames, dtype=frames.dtype.newbyteorder("<"))
    for t in range(frames.shape[0]):
        stream = compress(frames[t].tobytes(), level)
        put_chunk(ds, t, stream)
        if keep is not None:
            keep.append(stream)


# put_chunk/get_chunk take h5py's global lock themselves: h5py 3.14 (the newest tensorflow 2.21 allows)
# runs read_direct_chunk/write_direct_chunk without it, unlike every other call, and two threads
# writing chunks crash the process (h5py/h5py#2764, merged after 3.14).


def put_chunk(ds: h5py.Dataset, t: int, stream: bytes) -> None:
    """Store ``stream`` as frame ``t``'s chunk of a one-frame-per-chunk stack, as it is (filters applied)."""
    with phil:
        ds.id.write_direct_chunk((t, *(0,) * (ds.ndim - 1)), stream)


def get_chunk(ds: h5py.Dataset, t: int) -> tuple[int, bytes]:
    """Frame ``t``'s chunk of a one-frame-per-chunk stack as stored: (filter mask, bytes); mask 0: filters applied."""
    with phil:
        mask, chunk = ds.id.read_direct_chunk((t, *(0,) * (ds.ndim - 1)))
    return int(mask), bytes(chunk)


def read_array(ds: h5py.Dataset) -> np.ndarray:
    """``ds[()]``, the chunks of a gzip-only chunked numeric dataset inflated by libdeflate.

    The same array as ``ds[()]`` (a zlib stream inflates to one sequence of bytes), 2.3-2.5x
    faster on camera streams (h5py's deflate filter is zlib's: 300-330 against 131 ms for a
    simulated 256 px episode's RGB stack; ``bench/bench_raw_read.py`` for whole raw episodes).
    Any other dataset, one whose shape cannot be allocated (a corrupt dataspace: h5py's error
    names it) and one with a chunk libdeflate cannot inflate to its size are read by h5py, so a
    damaged file fails as h5py fails on it.
    """
    fast = _inflated(ds)
    return ds[()] if fast is None else fast


def _gzip_only(ds: h5py.Dataset) -> bool:
    if ds.chunks is None or ds.dtype.kind not in "biuf" or ds.size == 0:
        return False
    with phil:
        plist = ds.id.get_create_plist()
        return plist.get_nfilters() == 1 and plist.get_filter(0)[0] == h5py.h5z.FILTER_DEFLATE


def _chunk_offsets(ds: h5py.Dataset) -> list[tuple[int, ...]] | None:
    """The offsets of the dataset's stored chunks, in index order (None: its chunk index cannot be read).

    One walk of the chunk index (``H5Dchunk_iter``) instead of one ``get_chunk_info(i)`` per chunk,
    each of which walks the index from its start again: 23 against 1 ms for the 1280 chunks of a
    simulated 256 px episode's auto-chunked RGB and depth (``bench/bench_raw_read.py``).
    """
    offsets: list[tuple[int, ...]] = []
    try:
        with phil:  # chunk_iter: HDF5 >= 1.12.3, which the pinned h5py's wheels bundle
            ds.id.chunk_iter(lambda info: offsets.append(tuple(info.chunk_offset)))
    except (OSError, RuntimeError):
        return None
    return offsets


def read_blocks(ds: h5py.Dataset, rows: int) -> Iterator[np.ndarray]:
    """``ds[a:b]`` for consecutive slabs of samples along the first axis, each inflated by libdeflate.

    :func:`read_array`'s values a slab at a time, so a stream can be consumed without ever being
    whole in memory. A slab is ``rows`` samples, or whole chunks of them when a chunk holds more
    (each chunk is inflated once); one that cannot be read so is h5py's ``ds[a:b]``, which fails
    as h5py fails. The slabs are inflated into one buffer: each is valid until the next is asked
    for (fresh pages cost more than the copy here: a new slab each time faulted in as many pages
    as the whole stream).
    """
    n = int(ds.shape[0]) if ds.ndim else 0
    step = max(int(rows), 1)
    offsets = _chunk_offsets(ds) if _gzip_only(ds) else None
    by_slab: dict[int, list[tuple[int, ...]]] = {}
    if offsets is not None and ds.chunks is not None and ds.chunks[0] > 0:
        step = -(-step // ds.chunks[0]) * ds.chunks[0]  # whole chunks
        for offset in offsets:
            by_slab.setdefault(offset[0] // step, []).append(offset)
    buffer: np.ndarray | None = None
    for lo in range(0, n, step):
        hi = min(lo + step, n)
        fast = None
        if offsets is not None:
            if buffer is None:
                buffer = _slab_buffer(ds, min(step, n))
            fast = None if buffer is None else _inflated(ds, by_slab.get(lo // step, []), lo, hi, buffer[: hi - lo])
        yield ds[lo:hi] if fast is None else fast


def _read_dtype(ds: h5py.Dataset) -> np.dtype:
    """The dtype as h5py's read gives it, native byte order spelled "=".

    ("<f4" has buffer format "<f", which pybind11 libraries such as Open3D refuse.)
    """
    return ds.dtype.newbyteorder("=") if ds.dtype.isnative else ds.dtype


def _slab_buffer(ds: h5py.Dataset, rows: int) -> np.ndarray | None:
    try:
        return np.empty((rows, *ds.shape[1:]), _read_dtype(ds))
    except ValueError:  # larger than numpy can index: h5py's read says what is wrong
        return None


def _inflated(
    ds: h5py.Dataset,
    offsets: list[tuple[int, ...]] | None = None,
    lo: int = 0,
    hi: int | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray | None:
    """``ds[lo:hi]`` read chunk by chunk (None when it is not gzip-only or a chunk does not inflate).

    ``offsets``: the offsets of the dataset's chunks in the slab (:func:`_chunk_offsets`), when the
    caller has them; ``lo`` is then a multiple of the chunks' first dimension. ``out``: the array
    to fill (the slab's shape, the dtype h5py reads), else a new one.
    """
    if not _gzip_only(ds):
        return None
    chunk, shape = tuple(ds.chunks), tuple(ds.shape)
    if len(chunk) != len(shape) or min(chunk) <= 0:  # a corrupt layout message: h5py's error names it
        return None
    dtype = _read_dtype(ds)
    size = math.prod(chunk) * dtype.itemsize  # HDF5 filters whole chunks, edge ones padded
    offsets = _chunk_offsets(ds) if offsets is None else offsets
    if offsets is None:  # a damaged chunk index: h5py's own read raises its error
        return None
    hi = shape[0] if hi is None else hi
    slab = (hi - lo, *shape[1:])
    grid = math.prod(-(-s // c) for s, c in zip(slab, chunk, strict=True))  # chunks in the slab
    try:
        out = np.empty(slab, dtype) if out is None else out
    except ValueError:  # larger than numpy can index
        return None
    if len(offsets) != grid:  # chunks never written hold the fill value
        out[...] = ds.fillvalue
    for offset in offsets:
        if any(o >= s for o, s in zip(offset, shape, strict=True)):
            return None  # a chunk past the extent (a resized dataset): h5py knows what it holds
        if offset[0] >= hi or offset[0] + chunk[0] <= lo:
            continue  # not in this slab
        try:
            with phil:
                mask, stored = ds.id.read_direct_chunk(offset)
        except (OSError, RuntimeError):  # a damaged chunk index: h5py's own read raises its error
            return None
        if mask & 1:  # the (optional) deflate filter was skipped: stored as it is
            data = bytes(stored)
        else:
            try:
                data = decompress(stored, size)
            except ValueError:
                return None
        if len(data) != size:
            return None
        block = np.frombuffer(data, dtype).reshape(chunk)
        where = [slice(o, min(o + c, s)) for o, c, s in zip(offset, chunk, shape, strict=True)]
        first = slice(max(where[0].start, lo), min(where[0].stop, hi))  # the chunk's rows in the slab
        src = (slice(first.start - offset[0], first.stop - offset[0]), *(slice(0, w.stop - w.start) for w in where[1:]))
        try:
            out[(slice(first.start - lo, first.stop - lo), *where[1:])] = block[src]
        except ValueError:  # an offset off the chunk grid (a corrupt chunk index)
            return None
    return out
