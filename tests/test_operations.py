"""Operations: nightly rebuilds, calibration fixes, immutable versions, the lock, determinism."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import h5py
import pytest
import yaml
from conftest import TEST_PIPELINE, new_revision

from flows.build import run_build
from flows.calib_diff import calib_diff
from flows.context import load_context
from flows.publish import LATEST, VersionError, content_digests, file_digest
from tasks.build_lock import BuildLockedError
from tasks.raw_format import read_raw_episode, write_raw_episode

pytestmark = pytest.mark.flow
PER_EPISODE = ("ingest", "validate", "align", "kinematics", "consistency", "language", "process")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("ops-sim")
    simulate(root, episodes=8, seed=5, faults="none", image_size=32)
    return root


@pytest.fixture(scope="module")
def base(sim: Path, tmp_path_factory, prefect_harness) -> dict:
    out = tmp_path_factory.mktemp("ops-out")
    report = run_build(sim / "raw", sim / "calib", out, TEST_PIPELINE)
    return {"out": out, "report": report}


def _fork(base: dict, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(base["out"], out, symlinks=True)
    return out


def _export(out: Path, version: str) -> Path:
    return out / "export" / "databuild_demo" / version


def _on_disk(version_dir: Path) -> dict[str, str]:
    """sha256 of every content file actually on disk (the manifest's volatile files left out)."""
    manifest = json.loads((version_dir / "manifest.json").read_text())
    return {
        rel: file_digest(version_dir / rel) for rel in manifest["files"] if Path(rel).name not in manifest["volatile"]
    }


def test_first_build_publishes_a_version_with_a_manifest(base: dict):
    rep, out = base["report"], base["out"]
    assert rep["version"] == "0.1.0" and rep["published"] is True
    v = _export(out, "0.1.0")
    assert (v.parent / LATEST).read_text() == "0.1.0\n"
    manifest = json.loads((v / "manifest.json").read_text())
    listed = set(manifest["files"])
    assert listed == {p.relative_to(v).as_posix() for p in v.rglob("*") if p.is_file()} - {"manifest.json"}
    for rel, f in manifest["files"].items():
        assert f["sha256"] == file_digest(v / rel) and f["bytes"] == (v / rel).stat().st_size, rel
    assert manifest["content_key"] == rep["content_key"]
    # the large files linked from cache entries have their digest memoised on their inode (the next version's
    # manifest does not hash them again)
    linked = [rel for rel in listed if (v / rel).stat().st_nlink > 1 and (v / rel).stat().st_size >= 1 << 20]
    assert {Path(rel).parent.name for rel in linked} >= {"train", "0.1.0"}  # HDF5 episodes and RLDS records
    for rel in linked:
        st = (v / rel).stat()
        memo = json.loads((out / "cache" / "fingerprints" / f"inode-{st.st_dev}-{st.st_ino}.json").read_text())
        assert memo["sha256"] == manifest["files"][rel]["sha256"], rel
    assert rep["recomputed"] == {s: {"new input": 8} for s in PER_EPISODE}
    assert all(e["stages"]["align"]["why"] == ["new input: not in the previous build"] for e in rep["episodes"])
    assert len(list((out / "reports").glob("*.json"))) == 1


def test_no_change_rebuild_publishes_nothing_and_recomputes_nothing(sim: Path, base: dict, tmp_path: Path):
    out = _fork(base, tmp_path)
    before = _on_disk(_export(out, "0.1.0"))
    rep = run_build(sim / "raw", sim / "calib", out, TEST_PIPELINE)
    assert rep["published"] is False and rep["version"] == "0.1.0"
    assert rep["recomputed"] == {}
    assert all(rep["stages"][s]["computed"] == 0 for s in rep["stages"])
    assert any("export unchanged" in n for n in rep["notes"])
    assert sorted(p.name for p in _export(out, "").iterdir() if not p.name.startswith(".")) == ["0.1.0", LATEST]
    assert _on_disk(_export(out, "0.1.0")) == before
    assert len(list((out / "reports").glob("*.json"))) == 2


def _add_copies(sim: Path, tmp_path: Path, n: int) -> tuple[Path, list[str]]:
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    added = []
    for src in sorted(raw.rglob("*.h5"))[:n]:
        ep = read_raw_episode(src)
        new_id = f"{ep.episode_id}-night2"
        write_raw_episode(
            src.with_name(f"{new_id}.h5"),
            replace(ep, episode_id=new_id, metadata={**ep.metadata, "episode_id": new_id}),
        )
        added.append(new_id)
    return raw, added


def test_nightly_with_new_episodes_computes_only_them_and_publishes_the_next_version(
    sim: Path, base: dict, tmp_path: Path
):
    out = _fork(base, tmp_path)
    old = _on_disk(_export(out, "0.1.0"))
    raw, added = _add_copies(sim, tmp_path, 2)
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    assert rep["version"] == "0.1.1" and rep["published"] is True
    assert rep["recomputed"] == {s: {"new input": 2} for s in PER_EPISODE}
    computed = {e["episode_id"] for e in rep["episodes"] if not e["stages"]["align"]["cached"]}
    assert computed == set(added)
    # the earlier version is as it was, LATEST moved, the old episodes kept their splits
    assert _on_disk(_export(out, "0.1.0")) == old
    assert (_export(out, "").joinpath(LATEST)).read_text() == "0.1.1\n"
    first = {e["episode_id"]: e["split"] for e in base["report"]["episodes"]}
    now = {e["episode_id"]: e["split"] for e in rep["episodes"]}
    assert {k: now[k] for k in first} == first
    assert rep["splits"]["newcomers"] == 2
    # the exports of the old episodes are reused: only the newcomers are written, encoded and read
    fresh = len({e["episode_id"] for e in rep["episodes"] if e["split"]} & set(added))
    stages = rep["stages"]
    assert fresh and stages["export_hdf5"]["computed"] == fresh == stages["export_rlds"]["episodes_encoded"]
    assert rep["stages"]["verify"]["episodes_read"] == {"hdf5": fresh, "rlds": fresh}
    # one RLDS shard per episode, each a hard link to its cached record: the old episodes' bytes are not copied
    shards = {
        v: sorted((_export(out, v) / "rlds" / "databuild_demo" / v).glob("*.tfrecord-*")) for v in ("0.1.0", "0.1.1")
    }
    records = [p for p in (out / "cache" / "export_rlds_episode").rglob("episode.tfrecord")]
    assert len(shards["0.1.1"]) == len([e for e in rep["episodes"] if e["split"]]) == len(shards["0.1.0"]) + fresh
    assert all(any(os.path.samefile(s, r) for r in records) for s in shards["0.1.1"])
    assert {file_digest(s) for s in shards["0.1.0"]} < {file_digest(s) for s in shards["0.1.1"]}


def test_calibration_fix_reruns_its_rig_from_raw_and_says_why(sim: Path, base: dict, tmp_path: Path):
    out = _fork(base, tmp_path)

    def shift_clock(data: dict) -> None:
        cam = data["cameras"]["rgb_primary"]
        cam["clock_offset_ns"] = int(cam["clock_offset_ns"]) + 2_000_000

    calib, data = new_revision(sim, tmp_path, "rig-a", shift_clock)
    rig_a = {e["episode_id"] for e in base["report"]["episodes"] if e["calibration"]["rig_id"] == "rig-a"}
    assert rig_a and len(rig_a) < 8
    predicted = calib_diff(load_context(sim / "raw", calib, out, TEST_PIPELINE))
    assert {e["episode_id"] for e in predicted["episodes"]} == rig_a and predicted["unchanged"] == 8 - len(rig_a)
    rep = run_build(sim / "raw", calib, out, TEST_PIPELINE)
    ran = {e["episode_id"]: [s for s in PER_EPISODE if not e["stages"][s]["cached"]] for e in rep["episodes"]}
    assert {e["episode_id"]: e["stages"] for e in predicted["episodes"]} == {k: v for k, v in ran.items() if v}
    assert predicted["episodes"][0]["changed"]["align"] == ["clock_offsets.rgb_primary"]
    assert predicted["episodes"][0]["from"] == "2026-12-01 revision 1"
    assert rep["recomputed"] == {
        "validate": {"calibration changed": len(rig_a)},
        "align": {"calibration changed": len(rig_a)},
        "kinematics": {"upstream stage re-ran": len(rig_a)},
        "consistency": {"upstream stage re-ran": len(rig_a), "calibration changed": len(rig_a)},
        "language": {"upstream stage re-ran": len(rig_a)},
        "process": {"upstream stage re-ran": len(rig_a), "calibration changed": len(rig_a)},
    }
    # downstream of the episodes, only rig-a's exported episodes are written, encoded and read again
    exported = {e["episode_id"] for e in rep["episodes"] if e["split"]}
    changed = len(rig_a & exported)
    assert changed and (rep["stages"]["export_hdf5"]["computed"], rep["stages"]["export_hdf5"]["cached"]) == (
        changed, len(exported) - changed)  # fmt: skip
    rlds = rep["stages"]["export_rlds"]
    reused = len(exported) - changed
    assert (rlds["computed"], rlds["episodes_encoded"], rlds["episodes_reused"]) == (1, changed, reused)
    assert rep["stages"]["verify"]["episodes_read"] == {"hdf5": changed, "rlds": changed}
    for e in rep["episodes"]:
        align = e["stages"]["align"]
        assert align["cached"] is (e["episode_id"] not in rig_a)
        if e["episode_id"] in rig_a:
            assert align["why"] == ["calibration changed: clock_offsets.rgb_primary"]
            assert e["calibration"]["revision"] == data["revision"]

    # the old export names revision 1 for every episode; the new one names revision 2 for rig-a's
    def revisions(version: str) -> dict[str, int]:
        doc = json.loads((_export(out, version) / "report.json").read_text())
        return {e["episode_id"]: e["calibration"]["revision"] for e in doc["episodes"]}

    assert set(revisions("0.1.0").values()) == {1}
    assert revisions("0.1.1") == {e: (data["revision"] if e in rig_a else 1) for e in revisions("0.1.0")}
    for eid in rig_a:
        split = {e["episode_id"]: e["split"] for e in rep["episodes"]}[eid]
        with h5py.File(_export(out, "0.1.1") / "hdf5" / split / f"{eid}.h5", "r") as f:
            assert json.loads(f["metadata"][()])["calibration_revision"] == data["revision"]


def test_config_edit_is_named_in_the_report(sim: Path, base: dict, tmp_path: Path):
    out = _fork(base, tmp_path)
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["validation"]["max_gap_periods"] = 4.5
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    rep = run_build(sim / "raw", sim / "calib", out, tmp_path / "conf" / "pipeline.yaml")
    assert rep["recomputed"]["validate"] == {"config changed": 8}
    assert "ingest" not in rep["recomputed"] and "align" not in rep["recomputed"]
    assert {tuple(e["stages"]["validate"]["why"]) for e in rep["episodes"]} == {
        ("config changed: validation.max_gap_periods",)
    }


def test_explicit_version_is_never_rewritten(sim: Path, base: dict, tmp_path: Path):
    out = _fork(base, tmp_path)
    raw, _ = _add_copies(sim, tmp_path, 1)
    with pytest.raises(VersionError, match=r"0\.1\.0 is already published .* never rewritten"):
        run_build(raw, sim / "calib", out, TEST_PIPELINE, version="0.1.0")
    assert not list(_export(out, "").glob(".staging-*"))
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE, version="0.3.0")
    assert rep["version"] == "0.3.0" and (_export(out, "").joinpath(LATEST)).read_text() == "0.3.0\n"


_HOLD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from tasks.build_lock import BuildLock
    with BuildLock(Path(sys.argv[1])):
        print("held", flush=True)
        time.sleep(120)
    """
)


def test_a_second_build_on_the_same_root_is_refused(sim: Path, base: dict, tmp_path: Path):
    out = _fork(base, tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(out)], cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ}
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(BuildLockedError, match=rf"in use by another build: pid {holder.pid} on .*wait for it"):
            run_build(sim / "raw", sim / "calib", out, TEST_PIPELINE)
        cli = subprocess.run(
            [sys.executable, "-m", "flows.cli", "build", "--raw", str(sim / "raw"), "--calib", str(sim / "calib"),
             "--out", str(out), "--config", str(TEST_PIPELINE)],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert cli.returncode == 2, cli.stderr
        assert f"pid {holder.pid}" in cli.stderr and "in use by another build" in cli.stderr
    finally:
        holder.kill()
        holder.wait()
    assert len(list((out / "reports").glob("*.json"))) == 1  # the refused builds wrote nothing
    rep = run_build(sim / "raw", sim / "calib", out, TEST_PIPELINE)  # the lock died with its holder
    assert rep["published"] is False


def test_two_cold_builds_have_identical_content(sim: Path, base: dict, tmp_path: Path):
    """The second build in a process of its own: protobuf's map order differs between processes."""
    other = tmp_path / "other"
    cli = subprocess.run(
        [sys.executable, "-m", "flows.cli", "build", "--raw", str(sim / "raw"), "--calib", str(sim / "calib"),
         "--out", str(other), "--config", str(TEST_PIPELINE)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert cli.returncode == 0, cli.stderr[-3000:]
    rep = json.loads((_export(other, "0.1.0") / "report.json").read_text())
    assert rep["content_key"] == base["report"]["content_key"]
    a, b = content_digests(_export(base["out"], "0.1.0")), content_digests(_export(other, "0.1.0"))
    assert set(a) == set(b)
    assert {k for k in a if a[k] != b[k]} == set()
    assert any(k.startswith("rlds/") and ".tfrecord" in k for k in a) and any(k.startswith("hdf5/") for k in a)


@pytest.mark.slow
def test_dask_local_cluster_build_equals_the_local_build(sim: Path, base: dict, tmp_path: Path):
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["runner"] = {**cfg["runner"], "kind": "dask", "max_workers": 2, "episodes_per_task": 2}
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    other = tmp_path / "dask-out"
    rep = run_build(sim / "raw", sim / "calib", other, tmp_path / "conf" / "pipeline.yaml")
    assert rep["content_key"] == base["report"]["content_key"]
    assert content_digests(_export(other, "0.1.0")) == content_digests(_export(base["out"], "0.1.0"))
    assert _counts_computed(rep) == {s: 8 for s in PER_EPISODE}
    pids = {e["worker"]["pid"] for e in rep["episodes"]}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2  # the cluster's two worker processes ran them


def _counts_computed(rep: dict) -> dict[str, int]:
    return {s: rep["stages"][s]["computed"] for s in PER_EPISODE}


def test_calib_diff_of_an_extrinsics_fix_names_only_the_checks(sim: Path, base: dict, tmp_path: Path):
    """A camera moved (T_base_camera): consistency and the processed file re-run; alignment and FK stay cached."""
    out = _fork(base, tmp_path)

    def move_camera(data: dict) -> None:
        data["cameras"]["rgb_primary"]["T_base_camera"][0][3] += 0.01

    calib, _ = new_revision(sim, tmp_path, "rig-b", move_camera)
    cli = subprocess.run(
        [sys.executable, "-m", "flows.cli", "calib", "diff", "--raw", str(sim / "raw"), "--calib", str(calib),
         "--out", str(out), "--config", str(TEST_PIPELINE), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert cli.returncode == 0, cli.stderr
    predicted = json.loads(cli.stdout)
    rig_b = {e["episode_id"] for e in base["report"]["episodes"] if e["calibration"]["rig_id"] == "rig-b"}
    assert {e["episode_id"] for e in predicted["episodes"]} == rig_b
    assert {tuple(e["stages"]) for e in predicted["episodes"]} == {("consistency", "process")}
    assert predicted["stages"] == {"consistency": len(rig_b), "process": len(rig_b)}
    assert {e["changed"]["consistency"][0] for e in predicted["episodes"]} == {
        "calib.cameras.rgb_primary.T_base_camera"
    }
    rep = run_build(sim / "raw", calib, out, TEST_PIPELINE)
    ran = {e["episode_id"]: [s for s in PER_EPISODE if not e["stages"][s]["cached"]] for e in rep["episodes"]}
    assert {k: v for k, v in ran.items() if v} == {e: ["consistency", "process"] for e in rig_b}
    none = subprocess.run(
        [sys.executable, "-m", "flows.cli", "calib", "diff", "--raw", str(sim / "raw"), "--calib", str(calib),
         "--out", str(out), "--config", str(TEST_PIPELINE)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert none.returncode == 0 and "0 episodes change, 8 keep their calibration; re-runs: none" in none.stdout
