"""Content-addressed per-stage cache: ``cache/<stage>/<key>/`` holds the outputs and ``record.json``.

Key = sha256 over stage name, the stage's ``STAGE_VERSION``, the config slice it reads and
its input fingerprints (raw file hash, calibration slice, upstream keys). A record is
written last, after every output is in place, and a directory appears under its key only
by an atomic rename, so a hit always has complete outputs. Records are JSON, never pickles.
Deleting ``cache/`` costs only time.
"""

from __future__ import annotations

import contextvars
import hashlib
import json
import os
import shutil
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from flows.faults import crash_point
from tasks.atomic import canonical_json, write_json_atomic
from tasks.disk_space import ensure_space

RECORD = "record.json"


#: What the most recent keys of this process were made from (key -> payload), so that a cache
#: miss can record its parts and a later build can say why it recomputed (:mod:`tasks.recompute`).
_PARTS: OrderedDict[str, dict[str, Any]] = OrderedDict()
_PARTS_KEPT = 4096


def stage_key(stage: str, version: int, config: dict[str, Any], inputs: dict[str, Any]) -> str:
    """The content address of one stage run."""
    payload = {"stage": stage, "version": version, "config": config, "inputs": inputs}
    key = hashlib.sha256(canonical_json(payload).encode()).hexdigest()
    _PARTS[key] = payload
    if len(_PARTS) > _PARTS_KEPT:
        _PARTS.popitem(last=False)
    return key


def key_parts(key: str) -> dict[str, Any] | None:
    """The payload ``key`` was made from in this process, if it was made here recently."""
    return _PARTS.get(key)


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def memoised_sha256(path: Path, memo: Path | None, stamp: dict[str, Any]) -> str:
    """sha256 of ``path``: from the JSON ``memo`` when it holds ``stamp``, else hashed (and the memo written)."""
    if memo is not None:
        try:
            cached = json.loads(memo.read_text())
            if {k: cached.get(k) for k in stamp} == stamp:
                return str(cached["sha256"])
        except (OSError, ValueError, KeyError):
            pass
    digest = file_digest(path)
    if memo is not None:
        memo.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(memo, {**stamp, "sha256": digest}, indent=None)
    return digest


def file_sha256(path: Path, memo_dir: Path | None = None) -> str:
    """sha256 of a file's bytes, memoised on (path, size, mtime, inode) so nightly rebuilds skip re-hashing."""
    st = path.stat()
    stamp = {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns, "ino": st.st_ino}
    memo = None if memo_dir is None else memo_dir / (hashlib.sha256(stamp["path"].encode()).hexdigest() + ".json")
    return memoised_sha256(path, memo, stamp)


class StageCache:
    """The cache under ``<out_root>/cache``."""

    def __init__(self, root: Path, min_free_bytes: int = 0):
        self.root = root
        self.min_free_bytes = min_free_bytes  # a stage run refuses to start below this much free space

    def dir(self, stage: str, key: str) -> Path:
        """Directory of one stage run's outputs."""
        return self.root / stage / key[:2] / key

    def lookup(self, stage: str, key: str) -> dict[str, Any] | None:
        """The record of a complete earlier run, or None (a record whose outputs vanished is a miss)."""
        path = self.dir(stage, key) / RECORD
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if not all((path.parent / name).exists() for name in record.get("outputs", {}).values()):
            return None
        return record

    @contextmanager
    def build(self, stage: str, key: str) -> Iterator[Path]:
        """Yield a private build directory; on success it is renamed to the key's directory."""
        final = self.dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".build-{key[:12]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            yield tmp
            if not (tmp / RECORD).exists():
                raise RuntimeError(f"stage {stage} wrote no {RECORD}")
            if final.exists():
                shutil.rmtree(final)  # a stale or concurrent copy of the same content
            os.replace(tmp, final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    @staticmethod
    def write_record(build_dir: Path, record: dict[str, Any]) -> None:
        """Write the record last: its presence marks the outputs complete."""
        write_json_atomic(build_dir / RECORD, record)


class CacheMiss(Exception):
    """Raised by :func:`run_cached` instead of computing while :func:`lookup_only` is in effect."""


_LOOKUP_ONLY: contextvars.ContextVar[bool] = contextvars.ContextVar("databuild_lookup_only", default=False)


@contextmanager
def lookup_only() -> Iterator[None]:
    """Within the block, a stage whose result is not cached raises :class:`CacheMiss` rather than computing."""
    token = _LOOKUP_ONLY.set(True)
    try:
        yield
    finally:
        _LOOKUP_ONLY.reset(token)


def run_cached(
    cache: StageCache, stage: str, key: str, compute: Callable[[Path], tuple[dict[str, str], dict[str, Any]]]
) -> tuple[dict[str, Any], bool]:
    """The record of ``stage`` under ``key``: from cache, or by ``compute(build_dir) -> (outputs, info)``.

    Returns:
        The record and whether it came from cache.
    """
    hit = cache.lookup(stage, key)
    if hit is not None:
        return hit, True
    if _LOOKUP_ONLY.get():
        raise CacheMiss(stage)
    ensure_space(cache.root, cache.min_free_bytes, f"stage {stage}'s outputs in {cache.dir(stage, key)}")
    with cache.build(stage, key) as d:
        outputs, info = compute(d)
        record = {"stage": stage, "key": key, "outputs": outputs, "info": info}
        parts = key_parts(key)
        if parts is not None:  # what the key was made from: a later miss is explained against it
            record["parts"] = parts
        crash_point(f"stage:{stage}")  # outputs written, not yet committed
        cache.write_record(d, record)
    return record, False


def publish_link(src: Path, dest: Path) -> None:
    """Make ``dest`` a hard link (or copy, across filesystems) of ``src``, replaced atomically."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        if os.path.samefile(src, dest):
            return  # already that file (renaming a hard link over itself would leave the temporary behind)
    except OSError:
        pass
    tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copy2(src, tmp)
    os.replace(tmp, dest)
