"""A full disk stops the build with a clear error instead of half-written files or a crash.

HDF5 is not safe against ENOSPC (a failed write, then ``close``, can crash the process), so every
stage checks before writing that the output root's filesystem keeps ``runner.min_free_mb`` free,
and an ENOSPC that still happens (outside HDF5) becomes the same error.
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

_FULL = (errno.ENOSPC, errno.EDQUOT)
_FIX = (
    "free space on that filesystem or build into another --out, then build again: nothing was published, "
    "the previous export is intact, and what was cached before stays valid"
)


class DiskFullError(RuntimeError):
    """The output root's filesystem is full (or over quota): the build stops, nothing is published."""


def ensure_space(where: Path, min_free_bytes: int, writing: str) -> None:
    """Raise :class:`DiskFullError` when the filesystem of ``where`` has less than ``min_free_bytes`` free."""
    if min_free_bytes <= 0:
        return
    probe = where
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < min_free_bytes:
        raise DiskFullError(
            f"no space left for {writing}: {free / 2**20:.1f} MB free on the filesystem of {probe}, "
            f"below the {min_free_bytes / 2**20:.0f} MB reserve (runner.min_free_mb); {_FIX}"
        )


def disk_full(exc: BaseException, out_root: Path) -> DiskFullError | None:
    """A :class:`DiskFullError` naming the file and the fix, if ``exc`` (or what it wraps) is a full disk.

    h5py reports a failed write as an OSError without an errno, its message carrying the C library's.
    """
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, DiskFullError):
            return seen
        text = str(seen)
        if isinstance(seen, OSError) and (seen.errno in _FULL or "No space left on device" in text
                                          or "Disk quota exceeded" in text):  # fmt: skip
            where = seen.filename or f"a file under {out_root}"
            return DiskFullError(f"no space left on the device writing {where} ({text}); {_FIX}")
        seen = seen.__cause__ or seen.__context__
    return None
