"""Write-then-rename helpers: nothing is ever half-written under its final name."""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; rename it into place only if the block succeeds."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(final: Path, data: bytes) -> None:
    """Write bytes under a temporary name, then rename."""
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def canonical_json(obj: Any) -> str:
    """Deterministic JSON (sorted keys, no whitespace variance): what hashes and records use."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def write_json_atomic(final: Path, obj: Any, *, indent: int | None = 2) -> None:
    """Write JSON (sorted keys, then a newline) under a temporary name, then rename.

    An indented document (the report, the manifest: one entry per episode) is streamed to the file
    chunk by chunk, so its text is never in memory: ``json.dumps`` with an indent collects every
    chunk in a list first, then the string and its bytes, 5-7x the file's size at the peak (the
    report of a 10,000-episode build is ~120 MB). A compact one (``indent=None``: the per-episode
    files, the build's key ledger) is one string from json's C encoder, which cannot indent and is faster.
    """
    with atomic_path(final) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        if indent is None:
            fh.write(json.dumps(obj, sort_keys=True, ensure_ascii=False))
        else:
            json.dump(obj, fh, sort_keys=True, indent=indent, ensure_ascii=False)
        fh.write("\n")
