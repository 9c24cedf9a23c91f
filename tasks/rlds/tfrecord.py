"""TFRecord files without tensorflow: the framing ``tf.io.TFRecordWriter`` writes, byte for byte.

A TFRecord file is records back to back, each framed as::

    uint64 length (little-endian) | uint32 masked CRC32C of the length | data | uint32 masked CRC32C of the data

(``tensorflow/core/lib/io/record_writer.cc``; the mask is ``((crc >> 15) | (crc << 17)) + 0xa282ead8``).
The export's worker processes frame their episodes' records with this and Google's CRC32C
library, so tensorflow (~550 MB and ~5 s of import per process) never loads to write the RLDS
export; a test pins the bytes against ``tf.io.TFRecordWriter``'s.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from pathlib import Path

import google_crc32c

from tasks.atomic import atomic_path

_MASK_DELTA = 0xA282EAD8


def _masked(crc: int) -> int:
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC32C of ``data``."""
    return _masked(google_crc32c.value(data))


def frame(data: bytes) -> bytes:
    """One record as TFRecord bytes (header, data, footer)."""
    length = struct.pack("<Q", len(data))
    return b"".join((length, struct.pack("<I", masked_crc32c(length)), data, struct.pack("<I", masked_crc32c(data))))


def write_record_file(path: Path | str, serialized: bytes) -> None:
    """One serialized example as a one-record TFRecord file, written under a temporary name and renamed.

    TFRecord files are framed records back to back, so a shard is such files concatenated.
    """
    write_record_pieces(path, len(serialized), [serialized])


def write_record_pieces(path: Path | str, size: int, pieces: Iterable[bytes]) -> None:
    """One record given as pieces that add up to ``size`` bytes, as :func:`write_record_file` writes it.

    The pieces are written as they come (never joined), the data's CRC extended piece by piece.

    Raises:
        ValueError: when the pieces do not add up to ``size`` (nothing is left at ``path``).
    """
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
        length = struct.pack("<Q", size)
        fh.write(length + struct.pack("<I", masked_crc32c(length)))
        crc, written = 0, 0
        for piece in pieces:
            fh.write(piece)
            crc = google_crc32c.extend(crc, piece)
            written += len(piece)
        if written != size:
            raise ValueError(f"{path}: the record's pieces add up to {written} bytes, not {size}")
        fh.write(struct.pack("<I", _masked(crc)))


def read_records(path: Path | str) -> list[bytes]:
    """Every record of a TFRecord file, each checked against its two CRCs.

    Raises:
        ValueError: on a truncated file or a CRC that does not match (naming the file and the offset).
    """
    path = Path(path)
    blob = path.read_bytes()
    out, at = [], 0
    while at < len(blob):
        if at + 12 > len(blob):
            raise ValueError(f"{path}: truncated record header at byte {at}")
        header = blob[at : at + 8]
        (length,) = struct.unpack("<Q", header)
        (crc,) = struct.unpack("<I", blob[at + 8 : at + 12])
        data, footer = blob[at + 12 : at + 12 + length], blob[at + 12 + length : at + 16 + length]
        if crc != masked_crc32c(header) or len(data) != length or len(footer) != 4:
            raise ValueError(f"{path}: bad or truncated record at byte {at}")
        if struct.unpack("<I", footer)[0] != masked_crc32c(data):
            raise ValueError(f"{path}: record at byte {at} fails its data CRC")
        out.append(data)
        at += 16 + length
    return out
