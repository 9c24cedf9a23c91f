"""Export versions: immutable once published, chosen by content, swapped in by one rename.

- A build assembles its version in ``export/<dataset>/.staging-*`` and publishes it with one
  ``rename`` to a directory that does not exist yet, then points ``LATEST`` at it (written to a
  temporary name and renamed). A reader sees the previous version or the new one, never half,
  and a build killed at any moment leaves every published version as it was.
- A published version is never rewritten. A build whose content (its *content key*: every
  episode's stage keys and status, the config, the dataset stages' versions) equals LATEST's
  publishes nothing; one with other content publishes the configured ``export.version`` if it is
  free, else the next patch version (0.1.0 -> 0.1.1). ``--version`` names a version exactly and is
  refused when that version holds other content.
- ``manifest.json`` in every version lists each file's sha256 and size, and the content key.
- Leftovers of a killed build (staging directories, cache build directories, temporary files)
  are removed at the start of the next build, under the output root's lock.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from flows.cache import file_digest as file_digest  # re-exported: readers check a manifest with it
from flows.cache import memoised_sha256
from tasks.atomic import write_bytes_atomic, write_json_atomic

LATEST = "LATEST"
MANIFEST = "manifest.json"
_SEMVER = re.compile(r"^(\d+)\.(\d+)\.(\d+)$")
#: Files whose bytes carry this build's timings or times; the manifest marks them, and content
#: comparisons (determinism, crash recovery) leave them out.
VOLATILE = ("report.json", "dataset_card.md", "review.html", "manifest.json")


class VersionError(RuntimeError):
    """A requested export version cannot be published (it is taken by other content)."""


def semver(version: str) -> tuple[int, int, int] | None:
    """``(major, minor, patch)`` of an ``x.y.z`` version, else None."""
    m = _SEMVER.match(version)
    return (int(m[1]), int(m[2]), int(m[3])) if m else None


def latest_version(root: Path) -> str | None:
    """The version ``LATEST`` names, if it is there."""
    try:
        name = (root / LATEST).read_text().strip()
    except OSError:
        return None
    return name if (root / name).is_dir() else None


def content_key_of(version_dir: Path) -> str | None:
    """The content key a published version's manifest records."""
    try:
        return json.loads((version_dir / MANIFEST).read_text()).get("content_key")
    except (OSError, ValueError):
        return None


def choose_version(root: Path, configured: str, content_key: str, *, explicit: bool) -> tuple[str, bool]:
    """The version this build publishes, and whether its content is already published there.

    Args:
        root: ``export/<dataset>/``.
        configured: ``export.version`` (a base) or the ``--version`` asked for.
        content_key: this build's content key.
        explicit: the version was asked for by name (``--version``): exactly it, or refuse.

    Returns:
        ``(version, unchanged)``: with ``unchanged`` True nothing is to be published.
    """
    if semver(configured) is None:
        raise VersionError(f"export version {configured!r} is not x.y.z (TFDS needs that form); fix export.version")
    if explicit:
        if (root / configured).exists():
            if content_key_of(root / configured) == content_key:
                return configured, True
            raise VersionError(
                f"export version {configured} is already published under {root} with other content, and a "
                "published version is never rewritten; pass a new --version, or omit it to publish the next one"
            )
        return configured, False
    latest = latest_version(root)
    if latest is not None and content_key_of(root / latest) == content_key:
        return latest, True
    if not (root / configured).exists():
        return configured, False
    major, minor, _ = semver(configured) or (0, 0, 0)
    taken = [semver(p.name) for p in root.iterdir() if semver(p.name)]  # with a manifest or not: never reused
    patch = max(v[2] for v in taken if v is not None and v[:2] == (major, minor))
    return f"{major}.{minor}.{patch + 1}", False


#: Files smaller than this are always hashed (cheap); larger hard-linked ones are memoised on their inode.
LINKED_MEMO_MIN_BYTES = 1 << 20


def linked_digest(path: Path, memo_dir: Path | None = None) -> str:
    """sha256 of a file; a large hard-linked one (a cache entry's, published by link) memoised on its inode.

    A nightly version links the same cache entries as the last one (every unchanged episode's
    HDF5 file and RLDS record), so its manifest hashes only what is new: the memo is
    ``<memo_dir>/inode-<dev>-<ino>.json`` holding size, mtime and sha256, trusted only while size
    and mtime are unchanged. A copy (another filesystem: one link) is hashed every time and adds no memo.
    """
    st = path.stat()
    linked = st.st_nlink > 1 and st.st_size >= LINKED_MEMO_MIN_BYTES
    memo = memo_dir / f"inode-{st.st_dev}-{st.st_ino}.json" if memo_dir is not None and linked else None
    return memoised_sha256(path, memo, {"size": st.st_size, "mtime_ns": st.st_mtime_ns})


def _stamp(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns, st.st_ino


class EarlyDigests:
    """The sha256 of the files a staged version holds now, on one background thread, for :func:`write_manifest`.

    Started when the exports are complete and before the verify loaders run: this process only
    waits for them then, and the hashing fills the share of a core they leave idle. A file whose
    size, mtime or inode differ by the time the manifest is written is hashed again there.
    """

    def __init__(self, staging: Path, memo_dir: Path | None = None) -> None:
        self._memo_dir = memo_dir
        self._paths = sorted((p for p in staging.rglob("*") if p.is_file()), key=lambda p: -p.stat().st_size)
        self._done: dict[Path, tuple[tuple[int, int, int], str]] = {}
        self._stop = False
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="manifest-digests")
        self._job = self._pool.submit(self._run)

    def _run(self) -> None:
        for p in self._paths:
            if self._stop:
                return
            try:
                before = _stamp(p)
                digest = linked_digest(p, self._memo_dir)
                if _stamp(p) == before:
                    self._done[p] = (before, digest)
            except OSError:  # gone or replaced meanwhile: the manifest hashes what is there
                continue

    def known(self) -> dict[Path, tuple[tuple[int, int, int], str]]:
        """Wait for the hashing; ``{path: ((size, mtime_ns, inode), sha256)}``."""
        self._job.result()
        self._pool.shutdown()
        return dict(self._done)

    def cancel(self) -> None:
        """Stop after the file being hashed (the staged version is being discarded)."""
        self._stop = True
        self._pool.shutdown(wait=True)


def write_manifest(
    staging: Path,
    content_key: str,
    extra: dict[str, Any],
    workers: int = 2,
    early: EarlyDigests | None = None,
    memo_dir: Path | None = None,
) -> dict[str, Any]:
    """``manifest.json``: every file's sha256 and size (relative paths), the content key, and ``extra``.

    Files are hashed on ``workers`` threads (hashlib releases the GIL on large blocks); those
    ``early`` hashed already are not, unless they changed since; ``memo_dir``: see :func:`linked_digest`.
    """
    paths = [p for p in sorted(staging.rglob("*")) if p.is_file() and p.name != MANIFEST]
    known = early.known() if early is not None else {}

    def digest(p: Path) -> str:
        stamp, sha = known.get(p, (None, ""))
        return sha if stamp == _stamp(p) else linked_digest(p, memo_dir)

    with ThreadPoolExecutor(max(1, workers)) as pool:
        digests = list(pool.map(digest, paths))
    files = {
        p.relative_to(staging).as_posix(): {"sha256": d, "bytes": p.stat().st_size}
        for p, d in zip(paths, digests, strict=True)
    }
    doc = {"content_key": content_key, **extra, "volatile": list(VOLATILE), "files": files}
    write_json_atomic(staging / MANIFEST, doc)
    return doc


def content_digests(version_dir: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of a published version's content files (the volatile ones left out)."""
    doc = json.loads((version_dir / MANIFEST).read_text())
    return {rel: f["sha256"] for rel, f in doc["files"].items() if Path(rel).name not in VOLATILE}


def publish(staging: Path, final: Path) -> None:
    """Rename the staged version to ``final`` (which must not exist) and point ``LATEST`` at it."""
    if final.exists():
        raise VersionError(f"{final} exists; a published version is never rewritten")
    os.rename(staging, final)
    write_bytes_atomic(final.parent / LATEST, (final.name + "\n").encode())


def clean_leftovers(out_root: Path) -> list[Path]:
    """Remove what killed builds left half-done (call only while holding the root's lock)."""
    removed: list[Path] = []
    patterns = (
        "export/*/.staging-*",  # a version being assembled
        "export/*/.trash-*",
        "export/*/.*.tmp-*",  # LATEST being rewritten
        "cache/*/*/.build-*",  # a stage's outputs, not yet committed
        "cache/fingerprints/.*.tmp-*",
        "processed/.*.tmp-*",
        "state/.*.tmp-*",
        "reports/.*.tmp-*",
    )
    for pattern in patterns:
        for p in out_root.glob(pattern):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed
