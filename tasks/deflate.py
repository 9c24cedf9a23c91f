"""zlib streams made once and reused: a depth frame is deflated once for both exports.

The HDF5 export writes each depth frame as one gzip chunk (HDF5's deflate filter stores a zlib
stream of the chunk's bytes); the RLDS export stores the same frame as a ZLIB-encoded TFDS tensor
(a zlib stream of the same bytes). At the same level the two streams are the same bytes, so
the HDF5 writer deflates each frame once (:meth:`Deflated.add`, written with
``write_direct_chunk``) and the RLDS serializer takes the stream from here
(:meth:`Deflated.compress`) instead of compressing the frame again.

A stream is looked up by the very bytes it compresses, so a hit is always
``zlib.compress(data, level)``: whatever reaches :meth:`compress`, the result is the one
compressing would give. Nothing here depends on which frames were added.
"""

from __future__ import annotations

import zlib


class Deflated:
    """zlib streams at one level, by the bytes they compress."""

    def __init__(self, level: int) -> None:
        if not 0 <= int(level) <= 9:
            raise ValueError(f"zlib level must be 0..9, got {level}")
        self.level = int(level)
        self._streams: dict[bytes, bytes] = {}

    def add(self, data: bytes) -> bytes:
        """Compress ``data`` and keep the stream for a later :meth:`compress` of the same bytes."""
        stream = self._streams.get(data)
        if stream is None:
            stream = self._streams[data] = zlib.compress(data, self.level)
        return stream

    def compress(self, data: bytes) -> bytes:
        """``zlib.compress(data, level)``: the stream kept for these bytes, else compressed now (not kept)."""
        stream = self._streams.get(data)
        return zlib.compress(data, self.level) if stream is None else stream

    def __len__(self) -> int:
        return len(self._streams)
