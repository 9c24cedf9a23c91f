"""Export versions: chosen by content, never rewritten; the manifest; leftovers of killed builds."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from flows.publish import (
    LATEST,
    VersionError,
    choose_version,
    clean_leftovers,
    content_digests,
    publish,
    write_manifest,
)


def _published(root: Path, version: str, key: str, files: dict[str, bytes] | None = None) -> Path:
    staging = root / f".staging-{version}"
    staging.mkdir(parents=True)
    for rel, data in (files or {"stats.json": b"{}"}).items():
        (staging / rel).parent.mkdir(parents=True, exist_ok=True)
        (staging / rel).write_bytes(data)
    write_manifest(staging, key, {"version": version})
    publish(staging, root / version)
    return root / version


def test_first_then_unchanged_then_next_patch(tmp_path: Path):
    assert choose_version(tmp_path, "0.1.0", "k1", explicit=False) == ("0.1.0", False)
    _published(tmp_path, "0.1.0", "k1")
    assert (tmp_path / LATEST).read_text() == "0.1.0\n"
    assert choose_version(tmp_path, "0.1.0", "k1", explicit=False) == ("0.1.0", True)
    assert choose_version(tmp_path, "0.1.0", "k2", explicit=False) == ("0.1.1", False)
    _published(tmp_path, "0.1.1", "k2")
    assert choose_version(tmp_path, "0.1.0", "k3", explicit=False) == ("0.1.2", False)
    # content equal to an older version but not to LATEST is new content for LATEST's readers
    assert choose_version(tmp_path, "0.1.0", "k1", explicit=False) == ("0.1.2", False)
    assert choose_version(tmp_path, "0.2.0", "k3", explicit=False) == ("0.2.0", False)


def test_a_version_directory_without_manifest_is_never_reused(tmp_path: Path):
    (tmp_path / "0.1.0").mkdir()  # an export of a release before manifests
    (tmp_path / LATEST).write_text("0.1.0\n")
    assert choose_version(tmp_path, "0.1.0", "k", explicit=False) == ("0.1.1", False)
    with pytest.raises(VersionError, match="0.1.0 is already published"):
        choose_version(tmp_path, "0.1.0", "k", explicit=True)


def test_explicit_version(tmp_path: Path):
    _published(tmp_path, "0.1.0", "k1")
    assert choose_version(tmp_path, "0.1.0", "k1", explicit=True) == ("0.1.0", True)
    assert choose_version(tmp_path, "0.5.0", "k2", explicit=True) == ("0.5.0", False)
    with pytest.raises(VersionError, match=r"0\.1\.0 is already published .* never rewritten"):
        choose_version(tmp_path, "0.1.0", "k2", explicit=True)
    with pytest.raises(VersionError, match="not x.y.z"):
        choose_version(tmp_path, "nightly", "k2", explicit=False)


def test_publish_never_replaces_a_version(tmp_path: Path):
    v = _published(tmp_path, "0.1.0", "k1", {"a.txt": b"one"})
    staging = tmp_path / ".staging-again"
    staging.mkdir()
    (staging / "a.txt").write_bytes(b"two")
    with pytest.raises(VersionError, match="never rewritten"):
        publish(staging, v)
    assert (v / "a.txt").read_bytes() == b"one" and staging.is_dir()


def test_manifest_lists_every_file_and_leaves_out_the_volatile_ones(tmp_path: Path):
    files = {"hdf5/train/e1.h5": b"x" * 10, "report.json": b"{}", "stats.json": b'{"n": 1}'}
    v = _published(tmp_path, "0.1.0", "k1", files)
    manifest = json.loads((v / "manifest.json").read_text())
    assert set(manifest["files"]) == set(files)
    assert manifest["files"]["hdf5/train/e1.h5"] == {"sha256": hashlib.sha256(b"x" * 10).hexdigest(), "bytes": 10}
    assert set(content_digests(v)) == {"hdf5/train/e1.h5", "stats.json"}


def test_clean_leftovers_removes_only_what_killed_builds_leave(tmp_path: Path):
    keep = [tmp_path / "export/ds/0.1.0/stats.json", tmp_path / "cache/align/ab/abc123/record.json",
            tmp_path / "processed/e1.h5", tmp_path / "export/ds/LATEST"]  # fmt: skip
    gone = [tmp_path / "export/ds/.staging-0.1.1-1234/stats.json", tmp_path / "cache/align/ab/.build-abc-1-2/x.h5",
            tmp_path / "processed/.e2.h5.tmp-99", tmp_path / "export/ds/.LATEST.tmp-1-2",
            tmp_path / "state/.episodes.json.tmp-5-6"]  # fmt: skip
    for p in keep + gone:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"1")
    removed = clean_leftovers(tmp_path)
    assert all(p.exists() for p in keep)
    assert not any(p.exists() for p in gone)
    assert len(removed) == len(gone)


def test_manifest_from_early_digests_hashes_only_what_changed_since(tmp_path: Path, monkeypatch):
    """Digests taken while the loaders run are used for the files left as they were; a file rewritten,
    replaced (same size, new inode) or added since is hashed when the manifest is written, and one
    removed is not listed: the manifest equals the one hashing every file at the end."""
    import os

    from flows import publish as publish_mod

    staging = tmp_path / ".staging-0.1.0"
    files = {"a.bin": b"a" * 5000, "hdf5/train/e1.h5": b"e1" * 4000, "gone.txt": b"x", "same.bin": b"s" * 9}
    for rel, data in files.items():
        (staging / rel).parent.mkdir(parents=True, exist_ok=True)
        (staging / rel).write_bytes(data)
    early = publish_mod.EarlyDigests(staging)
    early.known()  # done hashing: what follows happens "after", as in a build
    (staging / "a.bin").write_bytes(b"b" * 6000)  # rewritten
    (staging / "tmp").write_bytes(b"t" * 9)
    os.replace(staging / "tmp", staging / "same.bin")  # replaced: same size, new inode
    (staging / "gone.txt").unlink()
    (staging / "report.json").write_bytes(b"{}")  # written after the loaders

    from flows import cache

    hashed: list[str] = []
    real = cache.file_digest
    monkeypatch.setattr(cache, "file_digest", lambda p: hashed.append(p.name) or real(p))
    doc = write_manifest(staging, "k", {"version": "0.1.0"}, early=early)
    assert sorted(hashed) == ["a.bin", "report.json", "same.bin"]  # e1.h5 came from the early digests
    monkeypatch.setattr(cache, "file_digest", real)
    (staging / "manifest.json").unlink()
    assert write_manifest(staging, "k", {"version": "0.1.0"}) == doc
    assert sorted(doc["files"]) == ["a.bin", "hdf5/train/e1.h5", "report.json", "same.bin"]
    assert doc["files"]["a.bin"]["sha256"] == hashlib.sha256(b"b" * 6000).hexdigest()


def test_early_digests_survive_files_removed_under_them_and_stop_when_cancelled(tmp_path: Path):
    """A verify failure discards the staged version while its files are being hashed: nothing raises,
    and a cancelled hashing thread is finished once ``cancel`` returns."""
    import shutil

    from flows import publish as publish_mod

    def staged(name: str) -> Path:
        d = tmp_path / name
        d.mkdir()
        for i in range(40):
            (d / f"f{i}").write_bytes(bytes([i]) * 200_000)
        return d

    staging = staged("a")
    early = publish_mod.EarlyDigests(staging)
    shutil.rmtree(staging)
    assert set(early.known()) <= {staging / f"f{i}" for i in range(40)}
    early = publish_mod.EarlyDigests(staged("b"))
    early.cancel()
    assert early._job.done()


def test_linked_files_are_hashed_once_across_versions(tmp_path: Path, monkeypatch):
    """A large file hard-linked into two staged versions (a cache entry's) is hashed for the first one only;
    a copy (one link), a small file and a memo whose mtime no longer matches are hashed every time."""
    import os

    from flows import publish as publish_mod

    memo = tmp_path / "fingerprints"
    entry = tmp_path / "cache" / "e1.h5"
    entry.parent.mkdir()
    entry.write_bytes(b"h" * (publish_mod.LINKED_MEMO_MIN_BYTES + 1))
    from flows import cache

    hashed: list[str] = []
    real = cache.file_digest
    monkeypatch.setattr(cache, "file_digest", lambda p: hashed.append(p.parent.name + "/" + p.name) or real(p))

    def stage(version: str) -> Path:
        d = tmp_path / f".staging-{version}"
        (d / "hdf5").mkdir(parents=True)
        os.link(entry, d / "hdf5" / "e1.h5")
        (d / "copy.bin").write_bytes(b"c" * (publish_mod.LINKED_MEMO_MIN_BYTES + 1))
        (d / "stats.json").write_bytes(b"{}")
        return d

    first = write_manifest(stage("0.1.0"), "k1", {}, memo_dir=memo)
    assert sorted(hashed) == [".staging-0.1.0/copy.bin", ".staging-0.1.0/stats.json", "hdf5/e1.h5"]
    assert [p.name for p in memo.iterdir()] == [f"inode-{entry.stat().st_dev}-{entry.stat().st_ino}.json"]
    hashed.clear()
    second = write_manifest(stage("0.1.1"), "k2", {}, memo_dir=memo)
    assert sorted(hashed) == [".staging-0.1.1/copy.bin", ".staging-0.1.1/stats.json"]  # the linked one: memo
    assert second["files"]["hdf5/e1.h5"] == first["files"]["hdf5/e1.h5"]
    assert first["files"]["hdf5/e1.h5"]["sha256"] == hashlib.sha256(entry.read_bytes()).hexdigest()
    hashed.clear()
    os.utime(entry, ns=(0, 0))  # same inode and size, other mtime: the memo is not trusted
    third = write_manifest(stage("0.1.2"), "k3", {}, memo_dir=memo)
    assert third["files"]["hdf5/e1.h5"] == first["files"]["hdf5/e1.h5"]
    assert "hdf5/e1.h5" in hashed
