from pathlib import Path

import pytest

from flows.cache import StageCache, file_sha256, publish_link, stage_key


def test_key_depends_on_every_part():
    base = stage_key("align", 1, {"alignment": {"control_hz": 10}}, {"ingest": "abc"})
    assert base == stage_key("align", 1, {"alignment": {"control_hz": 10}}, {"ingest": "abc"})
    assert (
        len(
            {
                base,
                stage_key("validate", 1, {"alignment": {"control_hz": 10}}, {"ingest": "abc"}),
                stage_key("align", 2, {"alignment": {"control_hz": 10}}, {"ingest": "abc"}),
                stage_key("align", 1, {"alignment": {"control_hz": 20}}, {"ingest": "abc"}),
                stage_key("align", 1, {"alignment": {"control_hz": 10}}, {"ingest": "abd"}),
            }
        )
        == 5
    )
    # dict order does not matter (canonical JSON)
    assert stage_key("s", 1, {"a": 1, "b": 2}, {}) == stage_key("s", 1, {"b": 2, "a": 1}, {})


def test_build_commit_lookup(tmp_path: Path):
    cache = StageCache(tmp_path)
    key = stage_key("s", 1, {}, {})
    assert cache.lookup("s", key) is None
    with cache.build("s", key) as d:
        (d / "out.h5").write_bytes(b"x")
        cache.write_record(d, {"outputs": {"out": "out.h5"}, "info": {"n": 1}})
    rec = cache.lookup("s", key)
    assert rec == {"outputs": {"out": "out.h5"}, "info": {"n": 1}}
    (cache.dir("s", key) / "out.h5").unlink()
    assert cache.lookup("s", key) is None  # outputs gone: a miss, never a stale hit


def test_failed_build_leaves_nothing(tmp_path: Path):
    cache = StageCache(tmp_path)
    key = stage_key("s", 1, {}, {})
    with pytest.raises(RuntimeError, match="boom"), cache.build("s", key) as d:
        (d / "half.h5").write_bytes(b"x")
        raise RuntimeError("boom")
    assert cache.lookup("s", key) is None
    assert [p.name for p in cache.dir("s", key).parent.iterdir()] == []


def test_file_sha256_memo(tmp_path: Path):
    f = tmp_path / "a.bin"
    f.write_bytes(b"hello")
    memo = tmp_path / "memo"
    h = file_sha256(f, memo)
    assert h == "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
    assert file_sha256(f, memo) == h and len(list(memo.iterdir())) == 1
    f.write_bytes(b"hellO")  # size equal, content and mtime differ
    assert file_sha256(f, memo) != h


def test_publish_link_replaces(tmp_path: Path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_bytes(b"1")
    publish_link(a, tmp_path / "out" / "x")
    b.write_bytes(b"2")
    publish_link(b, tmp_path / "out" / "x")
    assert (tmp_path / "out" / "x").read_bytes() == b"2"
