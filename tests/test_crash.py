"""kill -9 at three moments of a nightly build: the published export survives, the rerun equals an uninterrupted build.

Each killed build is a real ``databuild build`` process in a session of its own, killed with its
workers and its Prefect server by SIGKILL to the whole process group, by the build itself at a
crash point (``DATABUILD_CRASH_AT``): during alignment (between the stage's writes and their
commit), during RLDS writing (the new episodes' records committed, the shards not yet assembled:
the rerun must reuse them) and during the statistics (one of the three files written).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
from conftest import TEST_PIPELINE

from flows.build import run_build
from flows.publish import LATEST, content_digests, file_digest

pytestmark = [pytest.mark.flow, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[1]
DATASET = "databuild_demo"


@pytest.fixture(scope="module")
def nights(tmp_path_factory, prefect_harness) -> dict:
    """Night 1 built from 4 raw episodes; night 2 adds 2; the uninterrupted night 2 as reference."""
    from tasks.simulate import simulate

    sim = tmp_path_factory.mktemp("crash-sim")
    simulate(sim, episodes=6, seed=3, faults="none", image_size=32)
    night1 = tmp_path_factory.mktemp("night1-raw")
    files = sorted((sim / "raw").rglob("*.h5"))
    for p in files[:4]:
        dest = night1 / p.relative_to(sim / "raw")
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, dest)
    after1 = tmp_path_factory.mktemp("after-night1")
    run_build(night1, sim / "calib", after1, TEST_PIPELINE)
    ref = tmp_path_factory.mktemp("reference") / "out"
    shutil.copytree(after1, ref)
    rep = run_build(sim / "raw", sim / "calib", ref, TEST_PIPELINE)
    assert rep["version"] == "0.1.1"
    return {"sim": sim, "after1": after1, "reference": content_digests(ref / "export" / DATASET / "0.1.1")}


def _version_files(v: Path) -> dict[str, str]:
    manifest = json.loads((v / "manifest.json").read_text())
    return {rel: file_digest(v / rel) for rel in manifest["files"]}


def _readable(v: Path) -> None:
    """The published version loads: every HDF5 episode opens, TFDS reads an episode of every split."""
    import tensorflow_datasets as tfds

    for p in (v / "hdf5").rglob("*.h5"):
        with h5py.File(p, "r") as f:
            assert f["actions"].shape[0] > 0
    builder = tfds.builder_from_directory(str(v / "rlds" / DATASET / v.name))
    for split in builder.info.splits:
        next(iter(builder.as_dataset(split=split).take(1)))


def _cli_build(nights: dict, out: Path, env: dict[str, str]) -> subprocess.Popen:
    sim = nights["sim"]
    args = ["--raw", str(sim / "raw"), "--calib", str(sim / "calib"), "--out", str(out), "--config", str(TEST_PIPELINE)]
    return subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "build", *args],
        cwd=ROOT,
        env={**os.environ, **env},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: the kill takes the build, its workers, its server
    )


@pytest.mark.parametrize(
    ("moment", "crash_at", "seen"),
    [
        ("alignment", "stage:align", "cache/align/*/.build-*"),
        ("RLDS writing", "rlds", "cache/export_rlds/*/.build-*"),
        ("statistics", "stats", "export/*/.staging-*/stats.json"),
    ],
)
def test_kill_9_leaves_the_export_and_the_rerun_equals_an_uninterrupted_build(
    nights: dict, tmp_path: Path, moment: str, crash_at: str, seen: str
):
    out = tmp_path / "out"
    shutil.copytree(nights["after1"], out)
    v1 = out / "export" / DATASET / "0.1.0"
    before = _version_files(v1)
    proc = _cli_build(nights, out, {"DATABUILD_CRASH_AT": crash_at})
    proc.wait(timeout=600)
    log = proc.stdout.read().decode(errors="replace")
    assert proc.returncode == -signal.SIGKILL, f"the build was not killed during {moment}:\n{log[-3000:]}"
    assert next(out.glob(seen), None) is not None, f"killed, but not during {moment}"
    # the published version is untouched and readable; nothing new was published
    assert (out / "export" / DATASET / LATEST).read_text() == "0.1.0\n"
    assert not (out / "export" / DATASET / "0.1.1").exists()
    assert _version_files(v1) == before
    _readable(v1)
    # the next build clears what the killed one left and publishes exactly the uninterrupted content
    rep = run_build(nights["sim"] / "raw", nights["sim"] / "calib", out, TEST_PIPELINE)
    assert rep["version"] == "0.1.1" and rep["published"] is True
    assert (out / "export" / DATASET / LATEST).read_text() == "0.1.1\n"
    assert content_digests(out / "export" / DATASET / "0.1.1") == nights["reference"]
    assert next(out.glob(seen), None) is None
    assert not list(out.glob("export/*/.staging-*")) and not list(out.glob("cache/*/*/.build-*"))
    assert _version_files(v1) == before
