"""The whole DAG under real local Prefect (ephemeral server, temporary home, offline)."""

from __future__ import annotations

import hashlib
import html
import json
import os
import re
import shutil
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import TEST_PIPELINE, new_revision

from flows.build import run_build
from tasks.paths import DEFAULT_PIPELINE
from tasks.raw_format import read_raw_episode, write_raw_episode
from tasks.simulate import SOFT_FAULTS
from tasks.vocab import CONSISTENCY_CHECKS

pytestmark = pytest.mark.flow
PER_EPISODE = ("ingest", "validate", "align", "kinematics", "consistency", "language", "process")


def _tree_sha(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _by_id(report: dict) -> dict[str, dict]:
    return {e["file"].split("/")[-1][:-3]: e for e in report["episodes"]}


def _counts(report: dict, stage: str) -> tuple[int, int]:
    s = report["stages"].get(stage, {"computed": 0, "cached": 0})
    return s["computed"], s["cached"]


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("sim")
    simulate(root, episodes=14, seed=11, faults="all", image_size=48)
    for p in (root / "raw").rglob("*"):
        if p.is_file():
            p.chmod(0o444)  # raw is read-only; a build that tried to write would fail loudly
    return root


@pytest.fixture(scope="module")
def first(sim: Path, tmp_path_factory, prefect_harness):
    out = tmp_path_factory.mktemp("out")
    before = _tree_sha(sim / "raw")
    report = run_build(sim / "raw", sim / "calib", out, DEFAULT_PIPELINE)
    return {"out": out, "report": report, "raw_before": before}


def _fork(first: dict, tmp_path: Path) -> Path:
    """A copy of the first build's output root, so each scenario starts from the same cache."""
    out = tmp_path / "out"
    shutil.copytree(first["out"], out)
    return out


def test_defective_rejected_with_right_check_clean_ok(sim: Path, first: dict):
    labels = json.loads((sim / "labels.json").read_text())
    eps = _by_id(first["report"])
    assert set(eps) == set(labels["episodes"])
    hard = {k: v for k, v in labels["episodes"].items() if v["expected_status"] == "rejected"}
    assert len(hard) == 7
    for stem, truth in labels["episodes"].items():
        got = eps[stem]
        if truth["expected_status"] == "rejected":
            assert got["status"] == "rejected", (stem, truth, got["reasons"])
            failed = {n for n, c in got["checks"].items() if not c["passed"] and c["severity"] == "reject"}
            assert truth["expected_check"] in failed, (stem, truth["expected_check"], got["reasons"])
            assert got["split"] is None
        elif truth["faults"]:  # soft faults: flagged when a consistency check sees them (test_soft_faults_flagged)
            assert got["status"] in ("ok", "flagged"), (stem, truth["faults"], got["reasons"])
        else:
            assert got["status"] == "ok", (stem, truth["faults"], got["reasons"])
            assert got["split"] in ("train", "val", "test")


def test_outputs_on_disk(sim: Path, first: dict):
    out, report = first["out"], first["report"]
    export = out / "export" / report["dataset"] / report["version"]
    assert (out / "export" / report["dataset"] / "LATEST").read_text().strip() == report["version"]
    on_disk = json.loads((export / "report.json").read_text())
    assert on_disk["episodes"] == report["episodes"]
    ok = [e for e in report["episodes"] if e["status"] == "ok"]
    files = sorted(p.relative_to(export / "hdf5").as_posix() for p in (export / "hdf5").rglob("*.h5"))
    assert files == sorted(f"{e['split']}/{e['episode_id']}.h5" for e in ok)
    processed = sorted(e["episode_id"] for e in report["episodes"] if e["status"] != "rejected")
    assert sorted(p.stem for p in (out / "processed").glob("*.h5")) == processed  # flagged ones too
    with h5py.File(export / "hdf5" / files[0]) as f:
        T = f["timestamps_ns"].shape[0]
        assert f["observations/rgb_primary"].dtype == np.uint8 and f["observations/rgb_primary"].shape[0] == T
        assert f["observations/rgb_primary"].compression == "gzip"
        assert f["observations/rgb_primary"].compression_opts == 4
        assert f["observations/state"].shape == (T, 7)
        assert f["actions"].shape == (T, 7)
        assert f["observations/depth_primary"].dtype == np.float32
        assert list(f["modality_mask"].attrs["names"])[:3] == ["rgb_primary", "rgb_wrist", "depth_primary"]
        meta = json.loads(f["metadata"][()])
        assert {"episode_id", "task_id", "robot", "success", "calibration_id", "calibration_revision"} <= set(meta)
        assert f.attrs["language_instruction"]
    splits = json.loads((export / "splits.json").read_text())
    assert splits["method"] == "stratified-stable/1"
    assert splits["episodes"] == {e["episode_id"]: e["split"] for e in ok}
    assert sum(splits["counts"].values()) == len(ok)


def test_raw_untouched(sim: Path, first: dict):
    assert _tree_sha(sim / "raw") == first["raw_before"]


def test_the_fan_out_forks_its_workers_from_the_preloading_forkserver_and_stops_it(first: dict):
    """conf's runner (processes): the pool forked from the forkserver set to the workers' modules (Prefect's
    own spawns and sets nothing), and the build stopped it when the fan-out ended (flows.worker_preload)."""
    from multiprocessing import forkserver

    from flows.worker_preload import WORKER_MODULES

    server = forkserver._forkserver
    assert server._preload_modules == list(WORKER_MODULES)
    assert server._forkserver_pid is None
    workers = {e["worker"]["pid"] for e in first["report"]["episodes"]}
    assert len(workers) == 2 and os.getpid() not in workers


def test_cache_records_are_json_and_nothing_is_pickled(first: dict):
    """Every cache entry's record is JSON naming its key; no file the build wrote is a pickle (protocol 2+
    starts with 0x80 and the protocol byte; TFRecord files, which start with a record length, are not looked at)."""
    out = first["out"]
    records = sorted((out / "cache").rglob("record.json"))
    stages = {p.relative_to(out / "cache").parts[0] for p in records}
    assert {"ingest", "align", "process", "export_hdf5", "export_rlds_episode", "export_rlds", "verify_episode",
            "verify"} <= stages  # fmt: skip
    for p in records:
        record = json.loads(p.read_text())
        assert record["key"] == p.parent.name and record["stage"] == p.relative_to(out / "cache").parts[0]
    pickled = []
    for p in out.rglob("*"):
        if p.is_file() and ".tfrecord" not in p.name:
            with open(p, "rb") as fh:
                head = fh.read(2)
            if len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
                pickled.append(p)
    assert pickled == []


def test_second_build_recomputes_nothing_per_episode(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    again = run_build(sim / "raw", sim / "calib", out, DEFAULT_PIPELINE)
    for stage in (*PER_EPISODE, "export_hdf5", "export_rlds"):
        computed, cached = _counts(again, stage)
        assert computed == 0, stage
        assert cached == _counts(first["report"], stage)[0], stage
    assert [e["status"] for e in again["episodes"]] == [e["status"] for e in first["report"]["episodes"]]


def test_threshold_edit_reruns_validation_not_reading(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["validation"]["max_gap_periods"] = 4.5
    conf = tmp_path / "conf"  # only pipeline.yaml: the spec and robots come from the project's conf/
    conf.mkdir()
    (conf / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    rep = run_build(sim / "raw", sim / "calib", out, conf / "pipeline.yaml")
    n_read = _counts(first["report"], "ingest")[0]
    n_valid = _counts(first["report"], "validate")[0]
    assert _counts(rep, "ingest") == (0, n_read)
    assert _counts(rep, "validate") == (n_valid, 0)
    assert _counts(rep, "align") == (0, _counts(first["report"], "align")[0])  # alignment reads no threshold
    assert _counts(rep, "process")[0] == _counts(first["report"], "process")[0]  # embeds the new checks
    assert {
        e["episode_id"]: e["checks"]["longest_gap"]["threshold"]
        for e in rep["episodes"]
        if "longest_gap" in e["checks"]
    } == {e["episode_id"]: 4.5 for e in rep["episodes"] if "longest_gap" in e["checks"]}


def test_new_calibration_revision_reruns_only_that_rig(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)

    def shift_clock(data: dict) -> None:
        cam = data["cameras"]["rgb_primary"]
        cam["clock_offset_ns"] = int(cam["clock_offset_ns"]) + 2_000_000

    calib, data = new_revision(sim, tmp_path, "rig-a", shift_clock)
    rep = run_build(sim / "raw", calib, out, TEST_PIPELINE)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    first_eps = _by_id(first["report"])
    reached_align = {s for s, e in first_eps.items() if "align" in e["stages"]}
    rig_a = {s for s in reached_align if labels[s]["rig_id"] == "rig-a"}
    assert rig_a and reached_align - rig_a
    by = _by_id(rep)
    for stem in reached_align:
        assert by[stem]["calibration"]["revision"] == (data["revision"] if stem in rig_a else 1)
        assert by[stem]["stages"]["ingest"]["cached"] is True
        for stage in ("validate", "align", "kinematics", "process"):
            assert by[stem]["stages"][stage]["cached"] is (stem not in rig_a), (stem, stage)
        assert first_eps[stem]["status"] == by[stem]["status"]
    assert _counts(rep, "ingest")[0] == 0
    assert _counts(rep, "align")[0] == len(rig_a)
    assert _counts(rep, "kinematics")[0] == len(rig_a)
    assert _counts(rep, "process")[0] == len(rig_a)


def test_adding_one_episode_computes_only_it(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    stem = next(s for s, v in labels.items() if not v["faults"])
    src = next(raw.rglob(f"{stem}.h5"))
    ep = read_raw_episode(src)
    new_id = f"{stem}-copy"
    write_raw_episode(
        src.with_name(f"{new_id}.h5"), replace(ep, episode_id=new_id, metadata={**ep.metadata, "episode_id": new_id})
    )
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    for stage in PER_EPISODE:
        assert _counts(rep, stage)[0] == 1, stage
    assert _by_id(rep)[new_id]["status"] == "ok"
    assert len(rep["episodes"]) == len(first["report"]["episodes"]) + 1


def test_prefect_is_local_offline_and_quiet(prefect_harness):
    from prefect.settings import (
        PREFECT_API_URL,
        PREFECT_HOME,
        PREFECT_LOGGING_LEVEL,
        PREFECT_SERVER_ANALYTICS_ENABLED,
    )

    assert PREFECT_SERVER_ANALYTICS_ENABLED.value() is False
    assert PREFECT_LOGGING_LEVEL.value() == "WARNING"
    assert "databuild-prefect-home-" in str(PREFECT_HOME.value())
    api = PREFECT_API_URL.value()
    assert api is None or api.startswith("http://127.0.0.1")


def test_fan_out_workers_import_no_dataset_stage():
    """A task runner's worker imports the module of the task it runs: the fan-out's pulls in no export,
    card or plotting code (what only the build's own process runs), so each worker starts ~1 s sooner."""
    import subprocess
    import sys

    heavy = ("flows.build", "flows.dataset_stages", "flows.export_stage", "matplotlib", "tensorflow", "torch")
    code = f"import sys, flows.fanout; print([m for m in {heavy!r} if m in sys.modules])"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "[]"
    from flows import build, fanout

    assert build.episodes_flow is fanout.episodes_flow  # the build runs this very subflow
    assert fanout.episodes_task.fn.__module__ == "flows.fanout"


def test_unexpected_error_rejects_only_its_episode(sim: Path, first: dict, tmp_path: Path, monkeypatch):
    from flows import episode_stages

    out = _fork(first, tmp_path)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    victim = next(s for s, v in labels.items() if not v["faults"])
    real_align = episode_stages.align

    def flaky(rec, ctx, memo=None):
        if rec["episode_id"] == victim:
            raise MemoryError("simulated worker trouble")
        return real_align(rec, ctx, memo)

    monkeypatch.setattr(episode_stages, "align", flaky)
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["runner"] = {"kind": "threads", "max_workers": 2, "episodes_per_task": 3}  # in this process: patched
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    rep = run_build(sim / "raw", sim / "calib", out, conf / "pipeline.yaml")
    by = _by_id(rep)
    assert by[victim]["status"] == "rejected"
    assert by[victim]["reasons"] == [
        "internal_error: unexpected error in stage align: MemoryError: simulated worker trouble"
    ]
    others = {s: e["status"] for s, e in by.items() if s != victim}
    assert others == {s: e["status"] for s, e in _by_id(first["report"]).items() if s != victim}


def test_grasp_and_contact_match_simulator_truth(sim: Path, first: dict):
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    checked = 0
    harmless = {"extrinsic_drift", "depth_bias", "joint_offset", "camera_clock"}  # gripper and FT timing intact
    for stem, truth in labels.items():
        if not set(truth["faults"]) <= harmless:
            continue
        with h5py.File(first["out"] / "processed" / f"{stem}.h5") as f:
            ts = f["timestamps_ns"][()]
            close, opened = f["features/grasp_close_steps"][()], f["features/grasp_open_steps"][()]
            close_ns, open_ns = f["features/grasp_close_ns"][()], f["features/grasp_open_ns"][()]
            contact = f["features/contact"][()]
        period = int(1e9 / 10)
        ev = truth["events_ns"]
        assert len(close) == len(ev["grasp"]) == 1 and len(opened) == len(ev["release"]) == 1, stem
        assert abs(int(close_ns[0]) - ev["grasp"][0]) <= period, stem
        assert abs(int(open_ns[0]) - ev["release"][0]) <= period, stem
        # the event's step is the step at or after the true event, or the next one
        assert close[0] - np.searchsorted(ts, ev["grasp"][0]) in (0, 1), stem
        assert opened[0] - np.searchsorted(ts, ev["release"][0]) in (0, 1), stem
        want = np.zeros(ts.shape, bool)
        near_edge = np.zeros(ts.shape, bool)
        for a, b in ev["contact"]:
            want |= (ts >= a) & (ts < b)
            near_edge |= (np.abs(ts - a) <= period) | (np.abs(ts - b) <= period)
        for a, b in ev["contact_ambiguous"]:  # the clean force within sensor noise of a threshold
            near_edge |= (ts >= a) & (ts <= b)
        assert want.any(), stem
        assert np.array_equal(contact[~near_edge], want[~near_edge]), stem
        assert (~near_edge).mean() > 0.8, stem  # the comparison covers most of the episode
        checked += 1
    assert checked >= 5


def test_kinematics_provenance_metadata_and_conventions(first: dict):
    out, report = first["out"], first["report"]
    export = out / "export" / report["dataset"] / report["version"]
    manifest = json.loads((export / "conventions.json").read_text())
    assert manifest["actions"]["action"]["gripper"]["polarity"] == "1 = open, 0 = closed"
    ok = [e for e in report["episodes"] if e["status"] == "ok"]
    urdf_sha = hashlib.sha256((DEFAULT_PIPELINE.parent / "robots/panda/panda.urdf").read_bytes()).hexdigest()
    for e in ok:
        with h5py.File(out / "processed" / f"{e['episode_id']}.h5") as f:
            prov = json.loads(f["provenance"][()])
            assert prov["robot"] == {
                "urdf": "robots/panda/panda.urdf",
                "urdf_sha256": urdf_sha,
                "ee_frame": "panda_hand_tcp",
            }
            T = f["timestamps_ns"].shape[0]
            assert f["features/ee_linear_velocity"].shape == (T, 3)
            assert f["kinematics/ee_pose"].shape == (T, 7)
        with h5py.File(export / "hdf5" / e["split"] / f"{e['episode_id']}.h5") as f:
            meta = json.loads(f["metadata"][()])
            assert meta["urdf_sha256"] == urdf_sha and meta["ee_frame"] == "panda_hand_tcp"
            q = meta["quality"]
            assert q["n_grasps"] == 1 and 4.0 < q["duration_s"] < 9.0 and q["path_length_m"] > 0.2
            assert e["quality"] == q
            g = f["actions"][:, 6]
            assert set(np.unique(g)) <= {0.0, 1.0} and g[0] == 1.0  # starts open: 1 = open


def test_urdf_without_the_frame_rejects_that_rigs_episodes(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    calib, _ = new_revision(sim, tmp_path, "rig-b", lambda d: d["robot"].update(ee_frame="panda_tool"))
    rep = run_build(sim / "raw", calib, out, TEST_PIPELINE)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    by = _by_id(rep)
    rig_b = [
        s for s, e in _by_id(first["report"]).items() if "kinematics" in e["stages"] and labels[s]["rig_id"] == "rig-b"
    ]
    assert rig_b
    for stem in rig_b:
        assert by[stem]["status"] == "rejected"
        detail = by[stem]["checks"]["robot"]["detail"]
        assert detail.startswith("robots/panda/panda.urdf: ee_frame 'panda_tool' is not in the URDF (frames: ")
    others = [s for s, e in by.items() if labels[s]["rig_id"] != "rig-b" and "kinematics" in e["stages"]]
    first_by = _by_id(first["report"])
    assert others and all(by[s]["status"] == first_by[s]["status"] for s in others)


def test_extrinsics_only_revision_keeps_alignment_and_kinematics(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)

    def nudge_camera(data: dict) -> None:
        data["cameras"]["rgb_primary"]["T_base_camera"][0][3] += 0.01

    calib, data = new_revision(sim, tmp_path, "rig-a", nudge_camera)
    rep = run_build(sim / "raw", calib, out, TEST_PIPELINE)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    by = _by_id(rep)
    reached = [s for s, e in by.items() if "process" in e["stages"]]
    rig_a = [s for s in reached if labels[s]["rig_id"] == "rig-a"]
    assert rig_a and len(rig_a) < len(reached)
    for stem in reached:
        for stage in ("ingest", "validate", "align", "kinematics"):
            assert by[stem]["stages"][stage]["cached"] is True, (stem, stage)
        assert by[stem]["stages"]["process"]["cached"] is (stem not in rig_a), stem
    with h5py.File(out / "processed" / f"{rig_a[0]}.h5") as f:
        assert json.loads(f["provenance"][()])["calibration"]["revision"] == data["revision"]


def test_reference_rig_builds_ok(reference_rig: Path, tmp_path: Path, prefect_harness):
    rep = run_build(reference_rig / "raw", reference_rig / "calib", tmp_path / "out", TEST_PIPELINE)
    assert {e["episode_id"]: e["status"] for e in rep["episodes"]} == {"ref7-e0002": "ok", "ref7-e0016": "ok"}
    export = tmp_path / "out" / "export" / rep["dataset"] / rep["version"]
    assert sorted(p.name for p in (export / "hdf5").rglob("*.h5")) == ["ref7-e0002.h5", "ref7-e0016.h5"]
    for e in rep["episodes"]:
        assert e["robot"]["ee_frame"] == "panda_grasptarget" and e["quality"]["n_grasps"] == 1


def test_soft_faults_flagged_with_values_and_previews(sim: Path, first: dict):
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    by = _by_id(first["report"])
    depth_bias = next(s for s, v in labels.items() if v["faults"] == ["depth_bias"])
    got = by[depth_bias]
    assert got["status"] == "flagged" and got["split"] is None
    assert not got["checks"]["depth_fk.depth_primary"]["passed"]
    assert got["checks"]["depth_fk.depth_primary"]["value"] > 0.02
    clock = by[next(s for s, v in labels.items() if v["faults"] == ["camera_clock"])]
    assert clock["status"] == "flagged" and not clock["checks"]["causality"]["passed"]
    for fault, check in SOFT_FAULTS.items():  # every soft fault: flagged by its check, with the value
        got = by[next(s for s, v in labels.items() if v["faults"] == [fault])]
        failed = [n for n, c in got["checks"].items() if not c["passed"] and n.split(".")[0] == check]
        assert got["status"] == "flagged" and failed, (fault, got["checks"])
        assert all(got["checks"][n]["value"] is not None for n in failed)
    lag = by[next(s for s, v in labels.items() if v["faults"] == ["ft_lag"])]["checks"]["force_contact_lag"]
    assert 0.05 < lag["value"] < 0.062  # 60 ms injected
    clean = [s for s, v in labels.items() if not v["faults"]]
    for s in clean:
        consistency = {n: c for n, c in by[s]["checks"].items() if n.split(".")[0] in CONSISTENCY_CHECKS}
        assert {"force_contact_lag", "camera_action_lag.rgb_primary", "joint_offset.rgb_primary"} <= set(consistency)
        assert all(c["passed"] for c in consistency.values()), consistency
        # the camera-action lag is reported for every episode, in s and whole steps
        cam = by[s]["consistency"]["camera_action_lag.rgb_primary"]
        assert cam["lag_steps"] == round(cam["lag_s"] * 10) and cam["robot_lag_s"] is not None
    # ... and the values travel with the exported episode
    export = first["out"] / "export" / first["report"]["dataset"] / first["report"]["version"]
    with h5py.File(export / "hdf5" / by[clean[0]]["split"] / f"{clean[0]}.h5", "r") as f:
        meta = json.loads(f["metadata"][()])["consistency"]
    report_checks = by[clean[0]]["checks"]
    for name, entry in meta.items():
        assert entry["value"] == report_checks[name]["value"] and entry["passed"] is True
    assert (
        meta["camera_action_lag.rgb_primary"]["lag_steps"]
        == by[clean[0]]["consistency"]["camera_action_lag.rgb_primary"]["lag_steps"]
    )
    assert meta["joint_offset.rgb_primary"]["joint"].startswith("panda_joint")
    export = first["out"] / "export" / first["report"]["dataset"] / first["report"]["version"]
    import csv

    rows = list(csv.DictReader((export / "review_queue.csv").open()))
    flagged = {e["episode_id"] for e in first["report"]["episodes"] if e["status"] == "flagged"}
    assert {r["episode_id"] for r in rows} == flagged
    row = next(r for r in rows if r["episode_id"] == depth_bias and r["check"] == "depth_fk.depth_primary")
    assert float(row["value"]) > 0.02 and float(row["threshold"]) == 0.02
    assert json.loads(row["accept_line"])["decision"] == "accept"
    for r in rows:
        if r["preview"]:
            assert (export / r["preview"]).stat().st_size > 0


def test_review_decisions_apply_without_recomputing(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    by = _by_id(first["report"])
    flagged = sorted(s for s, e in by.items() if e["status"] == "flagged")
    ok = sorted(s for s, e in by.items() if e["status"] == "ok")
    assert flagged and ok
    lines = [
        json.dumps({"episode_id": flagged[0], "decision": "accept", "reviewer": "ana", "note": "depth ok by eye"}),
        "{broken json",
        json.dumps({"episode_id": ok[0], "decision": "reject", "reviewer": "bo", "note": "operator bumped the table"}),
    ]
    (raw / "reviews.jsonl").write_text("\n".join(lines) + "\n")
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    for stage in PER_EPISODE:
        assert _counts(rep, stage)[0] == 0, stage
    got = _by_id(rep)
    assert got[flagged[0]]["status"] == "flagged" and got[flagged[0]]["split"] in ("train", "val", "test")
    assert got[ok[0]]["status"] == "rejected" and got[ok[0]]["split"] is None
    assert got[ok[0]]["reasons"][-1] == "review: rejected by reviewer bo: operator bumped the table"
    assert any(
        n.endswith(
            "reviews.jsonl:2: not JSON (Expecting property name enclosed in double quotes); fix or delete the line"
        )
        for n in rep["notes"]
    )
    assert not (out / "processed" / f"{ok[0]}.h5").exists()
    export = out / "export" / rep["dataset"] / rep["version"]
    assert (export / "hdf5" / got[flagged[0]]["split"] / f"{flagged[0]}.h5").is_file()


def test_card_plots_and_preview_sheets_are_drawn_while_the_loaders_run(
    sim: Path, first: dict, tmp_path: Path, monkeypatch
):
    from flows import export_stage
    from tasks.card_facts import PLOT_FILES

    published = first["out"] / "export" / first["report"]["dataset"] / first["report"]["version"]
    sheets = sorted(p.relative_to(published).as_posix() for p in published.glob("previews/*/sheet.png"))
    want = sorted([*PLOT_FILES.values(), *sheets])
    assert sheets and all((published / rel).is_file() for rel in want)
    real, seen = export_stage.verify, {}

    def watching(staging: Path, *args, **kw):  # the loaders' stage: what is drawn before it returns
        deadline = time.monotonic() + 120
        while not all((staging / rel).is_file() for rel in want) and time.monotonic() < deadline:
            time.sleep(0.05)
        seen["drawn"] = sorted(rel for rel in want if (staging / rel).is_file())
        return real(staging, *args, **kw)

    monkeypatch.setattr(export_stage, "verify", watching)
    rep = run_build(sim / "raw", sim / "calib", _fork(first, tmp_path), TEST_PIPELINE, version="0.9.0")
    assert rep["version"] == "0.9.0" and rep["published"]
    assert seen["drawn"] == want
    again = tmp_path / "out" / "export" / rep["dataset"] / "0.9.0"
    for rel in want:  # drawn from the draft, the same as the first build drew after its loaders
        assert (again / rel).read_bytes() == (published / rel).read_bytes(), rel


def test_consistency_threshold_edit_skips_alignment_and_kinematics(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["consistency"]["depth_max_error_m"] = 0.05
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    rep = run_build(sim / "raw", sim / "calib", out, conf / "pipeline.yaml")
    for stage in ("ingest", "validate", "align", "kinematics"):
        assert _counts(rep, stage)[0] == 0, stage
    n = _counts(first["report"], "consistency")[0]
    assert _counts(rep, "consistency") == (n, 0)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    depth_bias = next(s for s, v in labels.items() if v["faults"] == ["depth_bias"])
    assert _by_id(rep)[depth_bias]["checks"]["depth_fk.depth_primary"]["passed"] is True


# --- language -------------------------------------------------------------------------------------


def _exported(first: dict, rep: dict, eid: str) -> Path:
    e = _by_id(rep)[eid]
    return first_export(first, rep) / "hdf5" / e["split"] / f"{eid}.h5"


def first_export(first: dict, rep: dict) -> Path:
    return first["out"] / "export" / rep["dataset"] / rep["version"]


def _strings(ds) -> list[str]:
    return [s.decode() if isinstance(s, bytes) else s for s in ds[()]]


def test_language_reaches_processed_and_export_with_sources(sim: Path, first: dict):
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    rep = first["report"]
    eid = next(s for s, v in labels.items() if not v["faults"] and _by_id(rep)[s]["status"] == "ok")
    truth = labels[eid]
    with h5py.File(first["out"] / "processed" / f"{eid}.h5", "r") as f:
        t_ns = f["timestamps_ns"][()]
        lang = {k: f["language"][k][()] for k in f["language"]}
    with h5py.File(_exported(first, rep, eid), "r") as f:
        exported = {k: f["language"][k][()] for k in f["language"]}
        assert (
            f.attrs["language_instruction"]
            == read_raw_episode(next((sim / "raw").rglob(f"{eid}.h5"))).language_instruction
        )
    assert set(exported) >= {
        "narration",
        "caption",
        "narration_sources",
        "caption_model",
        "relevance",
        "narration_mask",
    }
    for k in ("narration", "caption", "narration_sources", "caption_model"):
        assert exported[k].tolist() == lang[k].tolist() and len(exported[k]) == len(t_ns)
    # mid-way through the true lift phase every annotator narrates the lift (boundary noise is < 0.3 s)
    from tasks.language import recorded_at_ns

    t0 = recorded_at_ns(truth["recorded_at"])
    a, b = truth["phases_s"]["lift"]
    step = int(np.argmin(np.abs((t_ns - t0) / 1e9 - (a + b) / 2)))
    obj = truth["slots"]["object"]
    assert lang["narration"][step].decode() == f"lift {obj} to height"
    assert lang["narration_mask"][step] and lang["narration_sources"][step].decode().startswith("ann-")
    assert lang["caption_mask"][step] and lang["caption_model"][step].decode() == "sim-captioner-v0"
    assert 0.0 <= lang["relevance"][step] <= 1.0
    summary = _by_id(rep)[eid]["language"]
    assert summary["narrations"]["segments"] == 6 and summary["captions"]["models"] == ["sim-captioner-v0"]
    assert summary["motion"]["median_offset_s"] is not None and abs(summary["motion"]["median_offset_s"]) < 0.5


def test_annotation_edit_reruns_only_language_and_what_follows(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    eid = next(s for s, v in labels.items() if not v["faults"] and _by_id(first["report"])[s]["status"] == "ok")
    narr = raw / "annotations" / "narrations" / f"{eid}.jsonl"
    narr.chmod(0o644)
    rows = [json.loads(x) for x in narr.read_text().splitlines()]
    rows = [{**r, "text": "yeet the block"} if i == 0 else r for i, r in enumerate(rows)]
    narr.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    for stage in ("ingest", "validate", "align", "kinematics", "consistency"):
        assert _counts(rep, stage)[0] == 0, stage
    assert _counts(rep, "language")[0] == 1 and _counts(rep, "process")[0] == 1
    got = _by_id(rep)[eid]
    assert "yeet the block" in got["language"]["narrations"]["out_of_vocabulary"]
    with h5py.File(out / "processed" / f"{eid}.h5", "r") as f:
        assert "yeet the block" in _strings(f["language"]["narration"])


def test_episode_without_annotations_exports_empty_language_with_a_false_mask(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    eid = next(s for s, v in labels.items() if not v["faults"] and _by_id(first["report"])[s]["status"] == "ok")
    for kind in ("narrations", "captions"):
        (raw / "annotations" / kind / f"{eid}.jsonl").unlink()
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    got = _by_id(rep)[eid]
    assert got["status"] == "ok" and got["language"]["narrations"]["file"] is None
    export = out / "export" / rep["dataset"] / rep["version"] / "hdf5" / got["split"] / f"{eid}.h5"
    with h5py.File(export, "r") as f:
        T = f["timestamps_ns"].shape[0]
        assert _strings(f["language"]["narration"]) == [""] * T and _strings(f["language"]["caption"]) == [""] * T
        assert not f["language"]["narration_mask"][()].any() and not f["language"]["caption_mask"][()].any()
        assert np.isnan(f["language"]["relevance"][()]).all()


def test_instruction_checked_against_the_task_catalogue(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    clean = [s for s, v in labels.items() if not v["faults"] and _by_id(first["report"])[s]["status"] == "ok"]
    unfilled, untagged = clean[0], clean[1]
    original_template = read_raw_episode(next(raw.rglob(f"{untagged}.h5"))).metadata["template_id"]
    for eid in (unfilled, untagged):
        src = next(raw.rglob(f"{eid}.h5"))
        src.chmod(0o644)
        ep = read_raw_episode(src)
        if eid == unfilled:
            ep = replace(ep, language_instruction="pick up the {object} and place it on the blue coaster")
        else:
            ep = replace(ep, metadata={k: v for k, v in ep.metadata.items() if k != "template_id"})
        src.unlink()
        write_raw_episode(src, ep)
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    bad = _by_id(rep)[unfilled]
    assert bad["status"] == "flagged" and not bad["checks"]["instruction"]["passed"]
    assert any(r.startswith("instruction: unfilled placeholder(s) ['{object}']") for r in bad["reasons"])
    good = _by_id(rep)[untagged]
    assert good["status"] == "ok" and good["checks"]["instruction"]["passed"]
    with h5py.File(out / "processed" / f"{untagged}.h5", "r") as f:
        meta = json.loads(f["metadata"][()])
    assert meta["template_id"] == original_template and meta["template_id_source"] == "matched"


def test_report_language_summary_and_task_matrix(sim: Path, first: dict):
    from collections import Counter

    rep = first["report"]
    kept = [e for e in rep["episodes"] if e["status"] != "rejected"]
    lang = rep["language"]
    assert lang["episodes"] == len(kept) and lang["with_narrations"] == len(kept) == lang["with_captions"]
    counts = Counter()
    for e in kept:  # independently: the template ids the raw metadata carries
        with h5py.File(sim / "raw" / e["file"], "r") as f:
            counts[json.loads(f["metadata"][()])["template_id"]] += 1
    shares = lang["template_shares"]["pick_place_block"]
    assert {t: v["count"] for t, v in shares.items() if v["count"]} == dict(counts)
    assert sum(v["share"] for v in shares.values()) == pytest.approx(1.0)
    tasks_md = (first_export(first, rep) / "tasks.md").read_text()
    assert "## Task-modality matrix" in tasks_md and "| pick_place_block |" in tasks_md


def test_task_missing_a_required_modality_is_rejected(sim: Path, first: dict, tmp_path: Path):
    out = _fork(first, tmp_path)
    raw = tmp_path / "raw"
    shutil.copytree(sim / "raw", raw)
    labels = json.loads((sim / "labels.json").read_text())["episodes"]
    eid = next(
        s
        for s, v in labels.items()
        if not v["faults"] and not v["has_wrist"] and _by_id(first["report"])[s]["status"] == "ok"
    )
    src = next(raw.rglob(f"{eid}.h5"))
    src.chmod(0o644)
    ep = read_raw_episode(src)
    src.unlink()
    write_raw_episode(src, replace(ep, metadata={**ep.metadata, "task_id": "scoop_into_container"}))  # needs a wrist
    rep = run_build(raw, sim / "calib", out, TEST_PIPELINE)
    got = _by_id(rep)[eid]
    assert got["status"] == "rejected" and got["split"] is None
    assert got["reasons"][-1] == (
        "task_modalities: task 'scoop_into_container' requires rgb_wrist, which the episode did not record; "
        "record it, or correct the metadata's task_id"
    )
    ok = next(e for e in rep["episodes"] if e["status"] == "ok")
    assert ok["checks"]["task_modalities"]["passed"]


def test_rlds_export_carries_the_same_steps_and_language_as_hdf5(first: dict):
    import tensorflow_datasets as tfds

    rep = first["report"]
    export = first_export(first, rep)
    ds_dir = export / "rlds" / rep["dataset"] / rep["version"]
    assert (ds_dir / "dataset_info.json").is_file() and _counts(rep, "export_rlds") == (1, 0)
    builder = tfds.builder_from_directory(str(ds_dir))
    by_split: dict[str, list[str]] = {}
    for e in rep["episodes"]:
        if e["split"]:
            by_split.setdefault(e["split"], []).append(e["episode_id"])
    for split, ids in by_split.items():
        assert builder.info.splits[split].num_examples == len(ids)
    split, ids = next(iter(sorted(by_split.items())))
    for episode in tfds.as_numpy(builder.as_dataset(split=split)):
        eid = episode["episode_metadata"]["episode_id"].decode()
        steps = list(episode["steps"])
        with h5py.File(export / "hdf5" / split / f"{eid}.h5", "r") as f:
            assert len(steps) == f["timestamps_ns"].shape[0]
            narration, caption = _strings(f["language"]["narration"]), _strings(f["language"]["caption"])
            sources, model = _strings(f["language"]["narration_sources"]), _strings(f["language"]["caption_model"])
            relevance = f["language"]["relevance"][()]
            actions = f["actions"][()].astype(np.float32)
            instruction = f.attrs["language_instruction"]
        assert [s["language_narration"].decode() for s in steps] == narration
        assert [s["language_caption"].decode() for s in steps] == caption
        assert [s["language_narration_sources"].decode() for s in steps] == sources
        assert [s["language_caption_model"].decode() for s in steps] == model
        np.testing.assert_array_equal(np.array([s["language_relevance"] for s in steps]), relevance)
        assert all(s["language_instruction"].decode() == instruction for s in steps)
        np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), actions)
        assert steps[0]["is_first"] and steps[-1]["is_last"] and not any(s["is_last"] for s in steps[:-1])
        assert eid in ids


def test_export_shows_what_is_in_it_and_what_is_wrong(first: dict):
    """Card, plots, review page and a preview sheet per flagged episode ship with the export (issue 7)."""
    from tasks.card_facts import PLOT_FILES, availability
    from tasks.reviews import review_line

    rep = first["report"]
    export = first_export(first, rep)
    flagged = sorted(e["episode_id"] for e in rep["episodes"] if e["status"] == "flagged")
    assert flagged  # every soft fault is simulated: some episodes are flagged
    assert rep["card"]["files"] == ["dataset_card.md", "review.html", *PLOT_FILES.values()]
    for rel in rep["card"]["files"]:
        assert (export / rel).stat().st_size > 0, rel
    for eid in flagged:
        sheet = export / "previews" / eid / "sheet.png"
        assert sheet.stat().st_size > 0, eid
    assert rep["stages"]["preview"]["computed"] == len(flagged)
    page = (export / "review.html").read_text()
    for eid in flagged:
        assert eid in page and f"previews/{eid}/sheet.png" in page
        for decision in ("accept", "reject"):
            line = review_line(eid, decision)
            assert html.escape(line, quote=False) in page or html.escape(line) in page, (eid, decision)
    # the card's availability matrix, against the processed files read here
    processed = {p.stem: p for p in (first["out"] / "processed").glob("*.h5")}
    card = (export / "dataset_card.md").read_text()
    counts: dict[tuple[str, ...], int] = {}
    for p in processed.values():
        with h5py.File(p, "r") as f:
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["modality_mask"].attrs["names"]]
            present = tuple(n for n, m in zip(names, f["modality_mask"][()], strict=True) if m)
        counts[present] = counts.get(present, 0) + 1
    got = {tuple(v["modalities"]): v["episodes"] for v in availability(processed).values()}
    assert got == counts and sum(counts.values()) == len(processed)
    assert "## Modality availability" in card


def test_review_page_of_a_real_build_in_headless_chromium(first: dict, tmp_path: Path):
    """The built export's review.html, rendered by Chromium: every flagged episode is on the page."""
    import subprocess

    chromium = Path("/usr/bin/chromium")
    if not chromium.exists():
        pytest.skip("headless Chromium not found at /usr/bin/chromium: `make browser-deps` installs it")
    rep = first["report"]
    page = first_export(first, rep) / "review.html"
    flags = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync")  # fmt: skip
    cmd = [str(chromium), *flags, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", page.as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=True).stdout
    flagged = {e["episode_id"] for e in rep["episodes"] if e["status"] == "flagged"}
    shown = set(re.findall(r'data-episode-id="([^"]+)"', dom))
    rejected = {e["episode_id"] for e in rep["episodes"] if e["status"] == "rejected" and e.get("episode_id")}
    assert flagged and flagged <= shown and shown <= flagged | rejected


def test_build_publishes_prefect_artifacts(first: dict):
    """The episode-outcome table, the summary and the episode progress are artifacts of the Prefect run."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        keys = ["databuild-episode-outcomes", "databuild-summary", "databuild-episodes"]
        found = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))
    by_key: dict[str, list] = {}
    for a in found:  # every build of this test session published its own versions of the keys
        by_key.setdefault(a.key, []).append(a.data if not isinstance(a.data, str) or a.key.endswith("summary")
                                            else json.loads(a.data))  # fmt: skip
    assert set(by_key) == set(keys)
    expect = {e.get("episode_id") or e["file"]: e["status"] for e in first["report"]["episodes"]}
    tables = [{row["episode_id"]: row["status"] for row in t} for t in by_key["databuild-episode-outcomes"]]
    assert expect in tables  # the first build's outcome table, one row per episode
    assert any(f"# {first['report']['dataset']} {first['report']['version']}" in m for m in by_key["databuild-summary"])
    assert 100.0 in [float(p) for p in by_key["databuild-episodes"]]
