"""The output root on a small tmpfs: read-only, then full. Clear errors, the published export untouched.

Needs to mount a tmpfs (root, as in CI's container); skips naming why otherwise.
"""

from __future__ import annotations

import errno
import json
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from conftest import TEST_PIPELINE

from flows.build import run_build
from flows.context import BuildError
from flows.publish import LATEST, file_digest
from tasks.disk_space import DiskFullError
from tasks.raw_format import read_raw_episode, write_raw_episode

pytestmark = [pytest.mark.flow, pytest.mark.slow]
DATASET = "databuild_demo"


def _mount(point: Path, *options: str) -> None:
    subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(point)], check=True,
                   capture_output=True)  # fmt: skip


@pytest.fixture
def tmpfs(tmp_path: Path):
    point = tmp_path / "mnt"
    point.mkdir()
    try:
        _mount(point, "size=192m")
    except (subprocess.CalledProcessError, FileNotFoundError) as exc:
        why = getattr(exc, "stderr", b"") or exc
        pytest.skip(f"cannot mount a tmpfs here ({why}); run as root to test a full disk")
    yield point
    subprocess.run(["umount", "-l", str(point)], check=False)


def _files(v: Path) -> dict[str, str]:
    return {p.relative_to(v).as_posix(): file_digest(p) for p in sorted(v.rglob("*")) if p.is_file()}


def _fill(point: Path, leave: int) -> Path:
    """A file that takes all but ``leave`` bytes of the filesystem."""
    filler = point / "filler.bin"
    free = shutil.disk_usage(point).free
    with open(filler, "wb") as fh:
        fh.truncate(0)
        chunk = b"\0" * (1 << 20)
        want = max(free - leave, 0)
        while want > 0:
            try:
                fh.write(chunk[: min(len(chunk), want)])
                fh.flush()
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
            want -= min(len(chunk), want)
    return filler


def test_read_only_then_full_output_root(tmpfs: Path, tmp_path: Path, prefect_harness):
    from tasks.simulate import simulate

    sim = tmp_path / "sim"
    simulate(sim, episodes=6, seed=9, faults="none", image_size=32)
    raw = tmp_path / "raw"
    for p in sorted((sim / "raw").rglob("*.h5"))[:4]:
        (raw / p.parent.name).mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, raw / p.parent.name / p.name)
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["runner"]["min_free_mb"] = 16
    conf = tmp_path / "conf" / "pipeline.yaml"
    conf.parent.mkdir()
    conf.write_text(yaml.safe_dump(cfg))
    out = tmpfs / "out"
    first = run_build(raw, sim / "calib", out, conf)
    v1 = out / "export" / DATASET / "0.1.0"
    before = _files(v1)
    processed = _files(out / "processed")

    # read-only: refused before any work, naming the root and the fix
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    try:
        with pytest.raises(BuildError, match=rf"output root {out} is not writable \(Read-only file system\); choose"):
            run_build(raw, sim / "calib", out, conf)
    finally:
        subprocess.run(["mount", "-o", "remount,rw", str(tmpfs)], check=True)
    assert _files(v1) == before

    # full: two new episodes arrive, the disk has 256 KB left
    for src in sorted(raw.rglob("*.h5"))[:2]:
        ep = read_raw_episode(src)
        new_id = f"{ep.episode_id}-late"
        late = replace(ep, episode_id=new_id, metadata={**ep.metadata, "episode_id": new_id})
        write_raw_episode(src.with_name(f"{new_id}.h5"), late)
    filler = _fill(tmpfs, leave=8 * 2**20)
    with pytest.raises(DiskFullError) as caught:
        run_build(raw, sim / "calib", out, conf)
    msg = str(caught.value)
    pattern = (
        rf"no space left for stage ingest's outputs in {out}/cache/ingest/\w\w/\w{{64}}: [78]\.\d MB free on "
        rf"the filesystem of {out}/cache, below the 16 MB reserve \(runner.min_free_mb\)"
    )
    assert re.match(pattern, msg), msg
    assert "nothing was published, the previous export is intact" in msg
    assert (out / "export" / DATASET / LATEST).read_text() == "0.1.0\n"
    assert not (out / "export" / DATASET / "0.1.1").exists()
    assert _files(v1) == before and _files(out / "processed") == processed
    assert not list(out.glob("export/*/.staging-*"))
    reports = sorted((out / "reports").glob("*.json"))
    assert len(reports) == 1  # the failed build left no report of a finished build

    # space again: the next build finishes, the two newcomers in, every earlier episode as it was
    filler.unlink()
    rep = run_build(raw, sim / "calib", out, conf)
    assert rep["version"] == "0.1.1" and rep["summary"]["ok"] == 6
    assert rep["recomputed"]["align"] == {"new input": 2}
    assert _files(v1) == before
    old = {e["episode_id"]: e["split"] for e in first["episodes"]}
    assert {e["episode_id"]: e["split"] for e in rep["episodes"] if e["episode_id"] in old} == old
    assert json.loads((out / "export" / DATASET / "0.1.1" / "manifest.json").read_text())["version"] == "0.1.1"
