"""The full-disk error: the reserve check and the mapping of an ENOSPC that still happens."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest

from tasks.disk_space import DiskFullError, disk_full, ensure_space


def test_reserve_names_the_place_the_free_space_and_the_fix(tmp_path: Path):
    ensure_space(tmp_path / "not" / "yet", 1, "x")  # probes the nearest existing parent
    ensure_space(tmp_path, 0, "x")  # 0: no reserve
    expected = (
        rf"no space left for stage align's outputs: [\d.]+ MB free on the filesystem of {tmp_path}, "
        rf"below the \d+ MB reserve \(runner.min_free_mb\); free space"
    )
    with pytest.raises(DiskFullError, match=expected):
        ensure_space(tmp_path, 2**60, "stage align's outputs")


def test_enospc_and_hdf5_messages_become_disk_full(tmp_path: Path):
    plain = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "a.json"))
    full = disk_full(plain, tmp_path)
    assert str(full).startswith(f"no space left on the device writing {tmp_path / 'a.json'} (")
    h5 = OSError("Unable to synchronously create file (file write failed: errno = 28, error message = "
                 "'No space left on device')")  # fmt: skip
    try:
        try:
            raise h5
        except OSError as exc:
            raise RuntimeError("writing the export") from exc
    except RuntimeError as wrapped:
        found = str(disk_full(wrapped, tmp_path))
        assert found.startswith(f"no space left on the device writing a file under {tmp_path}")
    assert disk_full(OSError(errno.EACCES, "Permission denied"), tmp_path) is None
    assert disk_full(ValueError("No space left on device"), tmp_path) is None
    quota = OSError(errno.EDQUOT, "Disk quota exceeded")
    assert disk_full(quota, tmp_path) is not None
