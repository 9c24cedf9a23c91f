"""Bad input never loses data: a broken calibration, annotation line, review line or raw file, in real builds.

Each case builds a clean dataset once, introduces the bad input into a copy of the raw or calibration
root, rebuilds into a copy of the clean build's output root, and checks that

- the build does not stop, and the error names the file, the problem and the fix;
- only what depends on the bad input is affected (exact episode ids; every other episode's stages
  come from the cache with the same status and split);
- earlier outputs are untouched: the clean build's published version, byte for byte, and every
  processed / exported file of an unaffected episode;
- for the calibration, fixing the file restores every episode from the cache, bit for bit.

What "depends on" a broken calibration means: a file whose ``valid_from`` cannot be read (a YAML
syntax error) may be the calibration in force for any episode of its rig, so every episode of that
rig is rejected (building them with the older file would silently use a calibration its owner
replaced); a file whose ``valid_from`` and revision can be read rejects only the episodes it would be
in force for; other rigs are never affected (``tasks.calibration.CalibrationIndex.resolve``).
A broken annotation or review line is skipped and named file:line (episode warnings, report notes);
the episode keeps its status. A truncated raw file rejects that episode only (check ``readable``).

The builds use a faster pipeline than the suite's (one worker, so no process pools; one verify target
on two episodes): six 32 px episodes, two per rig.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from datetime import datetime
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import TEST_PIPELINE

from flows.build import run_build

pytestmark = pytest.mark.flow
PER_EPISODE = ("ingest", "validate", "align", "kinematics", "consistency", "language", "process")
#: The simulator's rigs take the episodes in turn (k % 3), whatever the seed.
RIGS = {
    "sim-e0000": "rig-a",
    "sim-e0001": "rig-b",
    "sim-e0002": "rig-c",
    "sim-e0003": "rig-a",
    "sim-e0004": "rig-b",
    "sim-e0005": "rig-c",
}


def _tree_sha(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _processed(out: Path) -> dict[str, str]:
    """sha256 of each ``processed/<episode_id>.h5`` (what readers see; hidden temporary names left out)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((out / "processed").glob("[!.]*.h5"))}


def _by_id(report: dict) -> dict[str, dict]:
    return {e["file"].split("/")[-1][:-3]: e for e in report["episodes"]}


def _counts(report: dict, stage: str) -> tuple[int, int]:
    s = report["stages"].get(stage, {"computed": 0, "cached": 0})
    return s["computed"], s["cached"]


def _recorded_at(sim: Path, eid: str) -> str:
    stamp = json.loads((sim / "labels.json").read_text())["episodes"][eid]["recorded_at"]
    return datetime.fromisoformat(stamp.replace("Z", "+00:00")).isoformat()


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("sim")
    simulate(root, episodes=6, seed=3, faults="none", image_size=32)
    for p in (root / "raw").rglob("*"):
        if p.is_file():
            p.chmod(0o444)  # raw is read-only; a build that tried to write would fail loudly
    return root


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory) -> Path:
    """The suite's pipeline.yaml with one worker (no process pools) and one verify target on two episodes."""
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["runner"] = {**cfg["runner"], "max_workers": 1}
    cfg["export"] = {**cfg["export"], "targets": ["rt2"], "verify_max_episodes": 2}
    path = tmp_path_factory.mktemp("conf") / "pipeline.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def clean(sim: Path, pipeline: Path, tmp_path_factory, prefect_harness) -> dict:
    out = tmp_path_factory.mktemp("clean") / "out"
    report = run_build(sim / "raw", sim / "calib", out, pipeline)
    assert {eid: e["status"] for eid, e in _by_id(report).items()} == dict.fromkeys(RIGS, "ok")
    export = out / "export" / report["dataset"] / report["version"]
    return {"out": out, "report": report, "export": _tree_sha(export), "processed": _processed(out)}


def _fork(clean: dict, tmp_path: Path) -> Path:
    """A copy of the clean build's output root: the rebuild finds the clean build's cache and outputs."""
    out = tmp_path / "out"
    shutil.copytree(clean["out"], out)
    return out


def _writable_copy(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest)
    for p in dest.rglob("*"):
        if p.is_file():
            p.chmod(0o644)
    return dest


def _assert_untouched(clean: dict, out: Path, rep: dict, affected: set[str]) -> None:
    """Every episode outside ``affected`` as the clean build left it; the clean build's version intact."""
    first, now = _by_id(clean["report"]), _by_id(rep)
    assert set(now) == set(first)
    for eid in set(RIGS) - affected:
        assert (now[eid]["status"], now[eid]["split"]) == (first[eid]["status"], first[eid]["split"]), eid
        assert {s: now[eid]["stages"][s]["cached"] for s in PER_EPISODE} == dict.fromkeys(PER_EPISODE, True), eid
        assert now[eid]["checks"] == first[eid]["checks"], eid
    processed = _processed(out)
    for eid in set(RIGS) - affected:
        assert processed[f"{eid}.h5"] == clean["processed"][f"{eid}.h5"], eid
    root = out / "export" / clean["report"]["dataset"]
    if rep["version"] != clean["report"]["version"]:  # a published version is never rewritten: all of it intact
        assert _tree_sha(root / clean["report"]["version"]) == clean["export"]
    exported = _tree_sha(root / rep["version"])
    for eid in set(RIGS) - affected:
        rel = f"hdf5/{first[eid]['split']}/{eid}.h5"
        assert exported[rel] == clean["export"][rel], eid


# --- calibration ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def broken_calibs(sim: Path, clean: dict, pipeline: Path, tmp_path_factory) -> dict:
    """One rebuild with three broken calibration files, one per rig.

    - rig-b: a re-issue (revision 2) with a YAML syntax error: its valid_from cannot be read;
    - rig-c: a re-issue (revision 2) without ``cameras.rgb_primary.K``: in force for both episodes;
    - rig-a: a calibration for next year without ``robot``: in force for none of this build's episodes.
    """
    tmp = tmp_path_factory.mktemp("broken-calibs")
    calib = _writable_copy(sim / "calib", tmp / "calib")
    text = (calib / "rig-b" / "2026-12-01.yaml").read_text()
    assert "\nrevision: 1\n" in text
    (calib / "rig-b" / "2026-12-01-r2.yaml").write_text(text.replace("\nrevision: 1\n", "\nrevision: [2\n"))
    data = yaml.safe_load((calib / "rig-c" / "2026-12-01.yaml").read_text())
    del data["cameras"]["rgb_primary"]["K"]
    (calib / "rig-c" / "2026-12-01-r2.yaml").write_text(yaml.safe_dump({**data, "revision": 2}))
    data = yaml.safe_load((calib / "rig-a" / "2026-12-01.yaml").read_text())
    del data["robot"]
    future = {**data, "calibration_id": "2027-01-01", "valid_from": "2027-01-01T00:00:00Z"}
    (calib / "rig-a" / "2027-01-01.yaml").write_text(yaml.safe_dump(future))
    out = _fork(clean, tmp)
    return {"calib": calib, "out": out, "report": run_build(sim / "raw", calib, out, pipeline)}


def test_yaml_syntax_error_rejects_only_its_rigs_episodes(sim: Path, clean: dict, broken_calibs: dict):
    calib, by = broken_calibs["calib"], _by_id(broken_calibs["report"])
    bad = calib / "rig-b" / "2026-12-01-r2.yaml"
    for eid in ("sim-e0001", "sim-e0004"):
        assert by[eid]["status"] == "rejected" and by[eid]["split"] is None
        assert by[eid]["reasons"] == [
            f"calibration: {bad}: not valid YAML at line 6, column 6: expected ',' or ']', but got ':'; "
            f"correct the YAML syntax in 2026-12-01-r2.yaml; so rig 'rig-b' has no usable calibration for an "
            f"episode recorded at {_recorded_at(sim, eid)}: its valid_from cannot be read, so it may be the one "
            f"in force for any episode of the rig; once the file loads, rebuild (or move it out of "
            f"{calib / 'rig-b'}/ if it is not a calibration)"
        ]
        assert by[eid]["stages"]["ingest"]["cached"] is True and "validate" not in by[eid]["stages"]
    _assert_untouched(
        clean, broken_calibs["out"], broken_calibs["report"], affected=set(RIGS) - {"sim-e0000", "sim-e0003"}
    )
    assert not (broken_calibs["out"] / "processed" / "sim-e0001.h5").exists()  # rejected now: not in processed/


def test_missing_key_rejects_only_the_episodes_it_is_in_force_for(sim: Path, clean: dict, broken_calibs: dict):
    calib, rep = broken_calibs["calib"], broken_calibs["report"]
    by = _by_id(rep)
    bad = calib / "rig-c" / "2026-12-01-r2.yaml"
    for eid in ("sim-e0002", "sim-e0005"):
        assert by[eid]["status"] == "rejected"
        assert by[eid]["checks"]["calibration"]["detail"] == (
            f"{bad}: key 'cameras.rgb_primary.K' is missing; add it to 2026-12-01-r2.yaml (contract 1.2 lists "
            f"the keys); so rig 'rig-c' has no usable calibration for an episode recorded at "
            f"{_recorded_at(sim, eid)}: with valid_from 2026-12-01T00:00:00+00:00 and revision 2 it is the one in "
            f"force; once the file loads, rebuild (or move it out of {calib / 'rig-c'}/ if it is not a calibration)"
        )
    # rig-a's broken file is for next year: its episodes build as before, and say the file was ignored
    future = calib / "rig-a" / "2027-01-01.yaml"
    for eid in ("sim-e0000", "sim-e0003"):
        assert by[eid]["status"] == "ok"
        assert by[eid]["warnings"] == [
            f"calibration: {future}: key 'robot' is missing; add it to 2027-01-01.yaml (contract 1.2 lists the "
            "keys) (ignored: not the calibration in force for this episode)"
        ]
    assert _counts(rep, "ingest") == (0, 6)
    for stage in PER_EPISODE[1:]:
        assert _counts(rep, stage) == (0, 2), stage  # rig-a's two episodes, from the cache
    _assert_untouched(clean, broken_calibs["out"], rep, affected={"sim-e0001", "sim-e0002", "sim-e0004", "sim-e0005"})


def test_fixing_the_calibration_restores_every_episode_from_the_cache(
    sim: Path, clean: dict, broken_calibs: dict, pipeline: Path, tmp_path: Path
):
    out = tmp_path / "out"  # the broken build's output root, copied: the tests above read the original
    shutil.copytree(broken_calibs["out"], out)
    rep = run_build(sim / "raw", sim / "calib", out, pipeline)  # the broken files removed again
    for stage in (*PER_EPISODE, "export_hdf5"):  # (the RLDS export is keyed on the version it is published as)
        assert _counts(rep, stage) == (0, 6), stage
    first = _by_id(clean["report"])
    assert {eid: (e["status"], e["split"]) for eid, e in _by_id(rep).items()} == {
        eid: (e["status"], e["split"]) for eid, e in first.items()
    }
    assert _processed(out) == clean["processed"]  # the rejected episodes' files are back, bit for bit
    exported = _tree_sha(out / "export" / rep["dataset"] / rep["version"])
    hdf5 = {k: v for k, v in clean["export"].items() if k.startswith("hdf5/")}
    assert {k: v for k, v in exported.items() if k.startswith("hdf5/")} == hdf5


# --- annotations and reviews ----------------------------------------------------------------------


def test_broken_annotation_and_review_lines_are_skipped_and_named(sim: Path, clean: dict, pipeline: Path, tmp_path):
    raw = _writable_copy(sim / "raw", tmp_path / "raw")
    narrations = raw / "annotations" / "narrations" / "sim-e0003.jsonl"
    lines = narrations.read_text().split("\n")
    narrations.write_text("\n".join([lines[0], "{not json", *lines[1:]]))  # a stray line 2; every segment kept
    captions = raw / "annotations" / "captions" / "sim-e0000.jsonl"
    n_captions = len(captions.read_text().splitlines())
    captions.write_text(captions.read_text() + '{"model": "vlm-1", "t_s": 3.')  # a write cut short
    reviews = [
        json.dumps({"episode_id": "sim-e0005", "decision": "reject", "reviewer": "ana", "note": "cup fell"}),
        "{broken json",
        json.dumps({"episode_id": "sim-e0002", "decision": "reject", "reviewer": "bo", "note": "table bumped"}),
    ]
    (raw / "reviews.jsonl").write_text("\n".join(reviews) + "\n")
    out = _fork(clean, tmp_path)
    rep = run_build(raw, sim / "calib", out, pipeline)
    by = _by_id(rep)
    assert by["sim-e0003"]["status"] == "ok" and by["sim-e0003"]["warnings"] == [
        "annotations/narrations/sim-e0003.jsonl:2: not JSON (Expecting property name enclosed in double quotes); "
        "fix or delete the line"
    ]
    assert by["sim-e0000"]["status"] == "ok" and by["sim-e0000"]["warnings"] == [
        f"annotations/captions/sim-e0000.jsonl:{n_captions + 1}: not JSON (Expecting ',' delimiter); "
        "fix or delete the line"
    ]
    first = _by_id(clean["report"])
    for eid in ("sim-e0000", "sim-e0003"):  # only their language (and so process) stage re-ran
        cached = {s: by[eid]["stages"][s]["cached"] for s in PER_EPISODE}
        assert cached == {**dict.fromkeys(PER_EPISODE, True), "language": False, "process": False}, eid
        assert by[eid]["split"] == first[eid]["split"]
        with h5py.File(out / "processed" / f"{eid}.h5") as f:
            now = {k: f["language"][k][()] for k in f["language"]}
        with h5py.File(clean["out"] / "processed" / f"{eid}.h5") as f:  # the clean build's own output root
            before = {k: f["language"][k][()] for k in f["language"]}
        assert now.keys() == before.keys()
        for k in now:  # the skipped line held nothing: the language is the clean build's
            np.testing.assert_array_equal(now[k], before[k], err_msg=f"{eid} {k}")
    assert _counts(rep, "language") == (2, 4) and _counts(rep, "process") == (2, 4)
    for stage in PER_EPISODE[:-2]:
        assert _counts(rep, stage) == (0, 6), stage
    # reviews: the broken line is named in the notes, the decisions around it still apply
    note = f"{raw / 'reviews.jsonl'}:2: not JSON (Expecting property name enclosed in double quotes); fix or delete"
    assert f"{note} the line" in rep["notes"]
    assert by["sim-e0005"]["reasons"] == ["review: rejected by reviewer ana: cup fell"]
    assert by["sim-e0002"]["reasons"] == ["review: rejected by reviewer bo: table bumped"]
    assert not (out / "processed" / "sim-e0005.h5").exists()
    _assert_untouched(clean, out, rep, affected={"sim-e0000", "sim-e0003", "sim-e0002", "sim-e0005"})


# --- raw episode ----------------------------------------------------------------------------------


def test_truncated_raw_file_rejects_only_that_episode(sim: Path, clean: dict, pipeline: Path, tmp_path: Path):
    raw = _writable_copy(sim / "raw", tmp_path / "raw")
    victim = raw / "sess-20261201-b" / "sim-e0004.h5"
    whole = victim.read_bytes()
    victim.write_bytes(whole[: len(whole) // 2])
    out = _fork(clean, tmp_path)
    rep = run_build(raw, sim / "calib", out, pipeline)
    got = _by_id(rep)["sim-e0004"]
    assert got["status"] == "rejected" and got["split"] is None
    assert got["reasons"] == [
        f"readable: {victim}: not a readable HDF5 episode (OSError: Unable to synchronously open file (truncated "
        f"file: eof = {len(whole) // 2}, sblock->base_addr = 0, stored_eof = {len(whole)})); re-copy it from the rig"
    ]
    assert _counts(rep, "ingest") == (1, 5)
    for stage in PER_EPISODE[1:]:
        assert _counts(rep, stage) == (0, 5), stage
    assert not (out / "processed" / "sim-e0004.h5").exists()
    _assert_untouched(clean, out, rep, affected={"sim-e0004"})


def test_a_robot_name_from_the_data_never_becomes_a_path(tmp_path: Path):
    from flows.context import load_context
    from tasks.config import ConfigError
    from tasks.paths import DEFAULT_PIPELINE

    for d in ("raw", "calib"):
        (tmp_path / d).mkdir()
    ctx = load_context(tmp_path / "raw", tmp_path / "calib", tmp_path / "out", DEFAULT_PIPELINE)
    assert ctx.robot_conf("panda")[0]
    for bad in ("../../etc/passwd", "/etc", "panda/../../x", ".hidden", ""):
        with pytest.raises(ConfigError, match="is not a plain name"):
            ctx.robot_conf(bad)
