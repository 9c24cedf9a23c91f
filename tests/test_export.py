"""Dataset assembly under real local Prefect: splits, statistics, both exports, layouts, verification.

One simulated dataset of 20 clean episodes: the first build sees 14 of them, a second build
over the same output root gets the other 6 (a nightly rebuild that adds episodes).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import TEST_PIPELINE

from flows.build import run_build
from tasks.deflate import compress
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT, PROJECT_ROOT
from tasks.resize import resize_frames
from tasks.vocab import ModalityKind

pytestmark = pytest.mark.flow
FIRST, ALL = 14, 20
SPEC = load_modality_spec(CONF_ROOT / "modalities.yaml")
TFDS_OLD = PROJECT_ROOT / ".venv" / "tfds-4.9.2"


@pytest.fixture(scope="module")
def world(tmp_path_factory, prefect_harness) -> dict:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("export")
    simulate(root / "all", episodes=ALL, seed=5, faults="none", image_size=32)
    files = sorted((root / "all" / "raw").rglob("*.h5"))
    raw = root / "raw"
    for p in files[:FIRST]:
        dest = raw / p.relative_to(root / "all" / "raw")
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, dest)
    conf = root / "conf"
    conf.mkdir()
    cfg = yaml.safe_load(TEST_PIPELINE.read_text())
    cfg["export"]["hdf5_layouts"] = ["contract", "robomimic", "act"]
    (conf / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    out = root / "out"
    report = run_build(raw, root / "all" / "calib", out, conf / "pipeline.yaml")
    export = out / "export" / report["dataset"] / report["version"]
    first = {"report": report, "splits": json.loads((export / "splits.json").read_text())}
    # the copy of this first export, before the growth build replaces it
    shutil.copytree(export, root / "first-export")
    return {"root": root, "raw": raw, "conf": conf, "out": out, "export": root / "first-export", "first": first,
            "new_files": files[FIRST:]}  # fmt: skip


def _train_files(export: Path) -> list[Path]:
    return sorted((export / "hdf5" / "train").glob("*.h5"))


def test_export_ships_everything(world: dict):
    export, rep = world["export"], world["first"]["report"]
    for rel in ("stats.json", "splits.json", "conventions.json", "modality_spec.md", "load_example.py",
                "lerobot/meta/stats.json", f"rlds/{rep['dataset']}/{rep['version']}/features.json",
                f"robomimic/{rep['dataset']}.hdf5", "act/train/episode_0.hdf5", "report.json"):  # fmt: skip
        assert (export / rel).is_file(), rel
    assert len(list(export.glob("dataset_statistics_*.json"))) == 1
    assert sorted(p.suffix for p in (export / "robots").iterdir()) == [".urdf"]
    calibs = list((export / "calibration").rglob("*.yaml"))
    assert calibs and all(c.read_text() for c in calibs)
    assert "| rgb_primary |" in (export / "modality_spec.md").read_text()
    # every configured target passed through both real loaders
    verify = rep["verify"]
    assert verify["passed"] and len(verify["targets"]) == 8
    assert {(t["target"], t["loader"]) for t in verify["targets"]} == {
        (n, loader) for n in ("rt2", "octo", "openvla", "diffusion_policy") for loader in ("rlds", "hdf5")
    }
    exported = sum(e["split"] is not None for e in rep["episodes"])
    assert all(t["episodes"] == exported for t in verify["targets"])


def test_splits_stratified_and_reported(world: dict):
    splits, rep = world["first"]["splits"], world["first"]["report"]
    ok = {e["episode_id"]: e["split"] for e in rep["episodes"] if e["status"] == "ok"}
    assert splits["episodes"] == ok and len(ok) == FIRST
    # 14 episodes in strata under 10 each: balanced together like one stratum of 14 (11/2/1)
    assert splits["counts"] == {"train": 11, "val": 2, "test": 1}
    assert sum(sum(c.values()) for c in splits["strata"].values()) == FIRST
    assert {s["stratum"] for s in splits["small_strata"]} == set(splits["strata"])
    n_small = len(splits["small_strata"])
    assert f"splits: {n_small} of {n_small} strata cannot reach every split" in " ".join(rep["notes"])
    assert sum(n.startswith("splits: stratum ") for n in rep["notes"]) == min(3, n_small)


def test_stats_are_train_only_and_match_the_data(world: dict):
    export = world["export"]
    stats = json.loads((export / "stats.json").read_text())
    train = _train_files(export)
    assert stats["episodes"] == sorted(p.stem for p in train) and stats["num_trajectories"] == len(train)
    actions, state, frames, every = [], [], [], stats["settings"]["image_every"]
    for p in train:
        with h5py.File(p, "r") as f:
            actions.append(f["actions"][()])
            state.append(f["observations/state"][()])
            frames.append(f["observations/rgb_primary"][::every])
    a = np.concatenate(actions)
    all_steps = sum(h5py.File(p, "r")["actions"].shape[0] for p in (export / "hdf5").rglob("*.h5"))
    assert stats["num_transitions"] == a.shape[0] < all_steps  # val and test are not in it
    s = stats["keys"]["action"]
    assert s["count"] == [a.shape[0]] * 7
    np.testing.assert_allclose(s["mean"], a.mean(axis=0), rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(s["std"], a.std(axis=0), rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(s["min"], a.min(axis=0))
    np.testing.assert_array_equal(s["max"], a.max(axis=0))
    alpha = stats["quantile_relative_accuracy"]
    for name, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
        truth = np.quantile(a, q, axis=0, method="lower")
        assert np.all(np.abs(np.array(s[name]) - truth) <= alpha * np.abs(truth) + 1e-9), name
    assert s["mask"] == [True] * 6 + [False]  # the gripper stays as it is
    assert stats["keys"]["state"]["mask"] == [True] * 3 + [False] * 4  # so does the unit quaternion
    px = np.concatenate(frames).reshape(-1, 3).astype(np.int64)  # integer sums: exact
    n, s1, s2 = px.shape[0], px.sum(axis=0), (px * px).sum(axis=0)
    np.testing.assert_allclose(stats["keys"]["rgb_primary"]["mean"], s1 / (255 * n), rtol=1e-15)
    np.testing.assert_allclose(stats["keys"]["rgb_primary"]["std"], np.sqrt(n * s2 - s1 * s1) / (255 * n), rtol=1e-12)
    # the loaders' forms say the same
    octo = json.loads(next(export.glob("dataset_statistics_*.json")).read_text())
    assert octo["action"]["mean"] == s["mean"] and octo["action"]["p99"] == s["q99"]
    assert octo["action"]["mask"] == s["mask"]
    assert octo["num_trajectories"] == len(train) and octo["num_transitions"] == a.shape[0]
    assert octo["proprio"]["mean"] == stats["keys"]["state"]["mean"]
    lerobot = json.loads((export / "lerobot" / "meta" / "stats.json").read_text())
    assert lerobot["action"]["q50"] == s["q50"] and lerobot["action"]["count"] == [a.shape[0]]
    assert np.array(lerobot["observation.images.rgb_primary"]["mean"]).shape == (3, 1, 1)


def test_hdf5_export_equals_the_processed_episodes(world: dict):
    export, out = world["export"], world["out"]
    files = sorted((export / "hdf5").rglob("*.h5"))
    assert len(files) == FIRST
    for path in files:
        with h5py.File(path, "r") as x, h5py.File(out / "processed" / path.name, "r") as p:
            names = [n.decode() if isinstance(n, bytes) else n for n in x["modality_mask"].attrs["names"]]
            mask = dict(zip(names, x["modality_mask"][()].tolist(), strict=True))
            for m in SPEC.modalities:
                if m.name not in names:
                    continue
                got = x["observations"][m.name][()]
                if not mask[m.name]:
                    assert m.name not in p["streams"] and not got.any()
                    continue
                want = p["streams"][m.name]["data"][()]
                if m.kind != ModalityKind.VECTOR:
                    assert got.shape[1:3] == tuple(m.export_size)
                    want = resize_frames(want, m.export_size, depth=m.kind == ModalityKind.DEPTH)
                np.testing.assert_array_equal(got, want.astype(got.dtype), err_msg=f"{path.name} {m.name}")
            np.testing.assert_array_equal(x["observations/state"][()], p["kinematics/ee_pose"][()])
            np.testing.assert_array_equal(x["actions"][()], p["kinematics/action"][()])
            np.testing.assert_array_equal(x["action_joint"][()], p["kinematics/action_joint"][()])
            assert x["observations/rgb_primary"].chunks[0] == 1


def test_rlds_frames_are_the_hdf5_frames_bit_for_bit(world: dict):
    import tensorflow_datasets as tfds

    export, rep = world["export"], world["first"]["report"]
    builder = tfds.builder_from_directory(str(export / "rlds" / rep["dataset"] / rep["version"]))
    obs = builder.info.features["steps"]["observation"]
    for m in SPEC.modalities:  # the features dict is the modality spec's
        if m.kind == ModalityKind.RGB:
            assert obs[m.name].shape == (*m.export_size, 3)
        elif m.kind == ModalityKind.DEPTH:
            assert obs[m.name].shape == tuple(m.export_size)
    n = 0
    for episode in tfds.as_numpy(builder.as_dataset(split="val")):
        eid = episode["episode_metadata"]["episode_id"].decode()
        steps = list(episode["steps"])
        with h5py.File(export / "hdf5" / "val" / f"{eid}.h5", "r") as f:
            for name in ("rgb_primary", "rgb_wrist", "depth_primary"):
                got = np.stack([s["observation"][name] for s in steps])
                np.testing.assert_array_equal(got, f["observations"][name][()])
            masks = np.stack([s["observation"]["modality_mask"] for s in steps])
            np.testing.assert_array_equal(masks, np.broadcast_to(f["modality_mask"][()], masks.shape))
        n += 1
    assert n == 2


def test_each_depth_frame_is_deflated_once_for_both_exports(world: dict):
    """The HDF5 file's depth chunks are gzip chunks at the export's level (one frame each), and the RLDS
    record's depth tensors are those very chunks' bytes: the frame was deflated once for both exports."""
    from tensorflow_datasets.proto import tf_example_pb2

    from tasks.rlds.tfrecord import read_records

    export, rep = world["export"], world["first"]["report"]
    rlds = export / "rlds" / rep["dataset"] / rep["version"]
    checked = 0
    for shard in sorted(rlds.glob(f"{rep['dataset']}-val.tfrecord-*")):
        (record,) = read_records(shard)
        example = tf_example_pb2.Example.FromString(record)
        eid = example.features.feature["episode_metadata/episode_id"].bytes_list.value[0].decode()
        tensors = list(example.features.feature["steps/observation/depth_primary"].bytes_list.value)
        with h5py.File(export / "hdf5" / "val" / f"{eid}.h5", "r") as f:
            ds = f["observations/depth_primary"]
            assert (ds.compression, ds.compression_opts, ds.chunks) == ("gzip", 4, (1, *ds.shape[1:]))
            chunks = [ds.id.read_direct_chunk((t, 0, 0))[1] for t in range(ds.shape[0])]
            assert len(chunks) == len(tensors) > 0
            assert chunks == tensors
            first = np.frombuffer(zlib.decompress(tensors[0]), "<f4").reshape(ds.shape[1:])
            np.testing.assert_array_equal(first, ds[0])
        checked += 1
    assert checked == 2


def test_layouts_are_written_from_the_contract_files(world: dict):
    export = world["export"]
    with h5py.File(export / "robomimic" / f"{world['first']['report']['dataset']}.hdf5", "r") as f:
        demos = sorted(f["data"], key=lambda k: int(k[5:]))
        assert len(demos) == FIRST and f["data"].attrs["total"] == sum(f["data"][d].attrs["num_samples"] for d in demos)
        assert len(f["mask/train"]) == 11 and len(f["mask/valid"]) == 2
    lengths = set()
    for p in (export / "act").rglob("episode_*.hdf5"):
        with h5py.File(p, "r") as f:
            lengths.add(f["action"].shape[0])
            assert f.attrs["sim"] == False  # noqa: E712 (numpy bool)
    assert len(lengths) == 1  # ACT stacks episodes: one padded length


def test_load_example_runs_offline(world: dict):
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
    run = subprocess.run([sys.executable, "load_example.py"], cwd=world["export"], capture_output=True, text=True,
                         env=env, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.splitlines()
    assert any(line.startswith("tfds train ") and "(256, 256, 3)" in line for line in lines), run.stdout
    assert any(line.startswith("h5py train ") and "(" in line for line in lines), run.stdout


def test_tfds_4_9_2_reads_the_rlds_export(world: dict):
    """The older tfds that Octo's and OpenVLA's loaders pin reads the export (installed by make)."""
    if not (TFDS_OLD / "tensorflow_datasets").is_dir():
        pytest.skip(f"tfds 4.9.2 not installed at {TFDS_OLD}: run make venv (installs it for this test)")
    rep = world["first"]["report"]
    code = (
        "import sys, tensorflow_datasets as tfds\n"
        "assert tfds.__version__ == '4.9.2', tfds.__version__\n"
        "b = tfds.builder_from_directory(sys.argv[1])\n"
        "for split in ('train', 'val', 'test'):\n"
        "    eps = list(tfds.as_numpy(b.as_dataset(split=split)))\n"
        "    step = next(iter(eps[0]['steps']))\n"
        "    o = step['observation']\n"
        "    print(split, len(eps), o['rgb_primary'].shape, o['depth_primary'].shape)\n"
        "print(','.join(b.info.metadata['modality_names']))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(TFDS_OLD), "TF_CPP_MIN_LOG_LEVEL": "2"}
    ds = world["export"] / "rlds" / rep["dataset"] / rep["version"]
    run = subprocess.run([sys.executable, "-c", code, str(ds)], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.splitlines()
    assert lines[:3] == [
        "train 11 (256, 256, 3) (256, 256)",
        "val 2 (256, 256, 3) (256, 256)",
        "test 1 (256, 256, 3) (256, 256)",
    ]
    assert lines[3].startswith("rgb_primary,rgb_wrist,depth_primary,joint_positions")  # metadata.json read too


def test_growth_keeps_every_split_and_merges_stats(world: dict):
    for p in world["new_files"]:
        dest = world["raw"] / p.relative_to(world["root"] / "all" / "raw")
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, dest)
    report = run_build(world["raw"], world["root"] / "all" / "calib", world["out"], world["conf"] / "pipeline.yaml")
    export = world["out"] / "export" / report["dataset"] / report["version"]
    splits = json.loads((export / "splits.json").read_text())
    before = world["first"]["splits"]["episodes"]
    assert {k: splits["episodes"][k] for k in before} == before  # nobody moved
    assert len(splits["episodes"]) == ALL and set(splits["ledger"]) == set(splits["episodes"])
    assert sum(splits["counts"].values()) == ALL
    assert report["splits"]["newcomers"] == ALL - FIRST
    # only the newcomers were exported afresh; stats merged the cached partials with theirs
    assert report["stages"]["export_hdf5"]["computed"] == ALL - FIRST
    assert report["stages"]["export_hdf5"]["cached"] == FIRST
    stats = json.loads((export / "stats.json").read_text())
    train = _train_files(export)
    assert stats["num_trajectories"] == len(train) == splits["counts"]["train"]
    a = np.concatenate([h5py.File(p, "r")["actions"][()] for p in train])
    np.testing.assert_allclose(stats["keys"]["action"]["mean"], a.mean(axis=0), rtol=1e-10, atol=1e-15)


def test_failing_target_fails_the_build_and_publishes_nothing(world: dict, tmp_path: Path):
    from flows.dataset_stages import VerifyError

    out = tmp_path / "out"
    shutil.copytree(world["out"], out)
    conf = tmp_path / "conf"
    (conf / "targets").mkdir(parents=True)
    cfg = yaml.safe_load((world["conf"] / "pipeline.yaml").read_text())
    cfg["export"]["targets"] = ["rt2", "narrow_gripper"]
    (conf / "pipeline.yaml").write_text(yaml.safe_dump(cfg))
    # a model whose loader takes the gripper command in [0, 0.5]: the export's closed gripper (1.0) breaks it
    narrow = yaml.safe_load((CONF_ROOT / "targets" / "rt2.yaml").read_text())
    narrow["name"] = "narrow_gripper"
    narrow["ranges"] = [*narrow["ranges"][:-1], {"key": "action", "index": 6, "min": 0.0, "max": 0.5}]
    (conf / "targets" / "narrow_gripper.yaml").write_text(yaml.safe_dump(narrow))
    published = out / "export" / "databuild_demo"
    before = (published / "LATEST").read_text(), sorted(p.name for p in (published / "0.1.0").iterdir())
    with pytest.raises(VerifyError, match=r"narrow_gripper \(rlds\): .*'action\[6\]'"):
        run_build(world["raw"], world["root"] / "all" / "calib", out, conf / "pipeline.yaml")
    assert ((published / "LATEST").read_text(), sorted(p.name for p in (published / "0.1.0").iterdir())) == before
    (failed_report,) = published.glob("*.failed-report.json")  # named for the version it would have been
    failed = json.loads(failed_report.read_text())
    assert failed_report.name == f"{failed['version']}.failed-report.json"
    assert not (published / failed["version"]).exists()
    assert not failed["verify"]["passed"]
    assert [t["passed"] for t in failed["verify"]["targets"] if t["target"] == "rt2"] == [True, True]


def _processed_reference_episode(reference_rig: Path, out: Path) -> Path:
    """The reference rig's episode with all three cameras, through every per-episode stage (no Prefect)."""
    from flows import episode_stages
    from flows.context import load_context
    from flows.fanout import run_episode

    ctx = load_context(reference_rig / "raw", reference_rig / "calib", out, TEST_PIPELINE)
    raw = next(p for p in sorted((reference_rig / "raw").glob("sess-*/*.h5")) if p.stem == "ref7-e0016")
    rec = run_episode(episode_stages.new_record(ctx.raw_root, raw), ctx)
    assert rec["status"] == "ok", rec
    return Path(rec["paths"]["processed"])


def _chunks(ds: h5py.Dataset) -> list[bytes]:
    origin = (0,) * (ds.ndim - 1)
    return [ds.id.read_direct_chunk((t, *origin))[1] for t in range(ds.shape[0])]


def test_frames_not_at_the_export_size_are_stored_at_gzip_1_and_deflated_by_the_export(world: dict):
    """The 32-px simulated cameras are resized by the export: the processed stacks are at the cheapest level
    (1), the export's frames are deflated at its own (4)."""
    ep = world["first"]["report"]["episodes"][0]
    processed = world["out"] / "processed" / f"{ep['episode_id']}.h5"
    with h5py.File(processed, "r") as p, h5py.File(world["export"] / "hdf5" / ep["split"] / processed.name) as x:
        for c in ("rgb_primary", "rgb_wrist", "depth_primary"):
            src, out = p[f"streams/{c}/data"], x[f"observations/{c}"]
            assert src.shape[1:3] != out.shape[1:3]
            assert (src.compression_opts, src.chunks) == (1, (1, *src.shape[1:]))
            frames = out[()]
            assert _chunks(out) == [compress(f.tobytes(), 4) for f in frames]


def test_frames_at_the_export_size_are_copied_not_deflated_again(reference_rig: Path, tmp_path: Path, monkeypatch):
    """The reference rig records at the export's sizes (256x256, wrist 128x128): the processed file's camera
    and depth chunks are ``tasks.deflate.compress(frame, 4)`` and go into the export as they are, no frame deflated
    again; the RLDS record's depth streams are those chunks, in frame order, and its bytes are TFDS's serializer's
    with no depth frame deflated for it. At another gzip level every frame is deflated."""
    import tasks.deflate
    import tasks.rlds.record
    from tasks.deflate import FrameStreams
    from tasks.export_hdf5 import dataset_shapes, write_export_episode
    from tasks.rlds.builder import EpisodeSerializer
    from tasks.rlds.episode import read_episode
    from tasks.rlds.record import RecordWriter
    from tasks.rlds.spec import spec_from_export

    processed = _processed_reference_episode(reference_rig, tmp_path / "out")
    cams = ("rgb_primary", "rgb_wrist", "depth_primary")
    with h5py.File(processed, "r") as p:
        frames = {c: p[f"streams/{c}/data"][()] for c in cams}
        stored = {c: _chunks(p[f"streams/{c}/data"]) for c in cams}
    for c in cams:
        assert frames[c].shape[1:3] == tuple(next(m for m in SPEC.modalities if m.name == c).export_size)
        assert stored[c] == [compress(f.tobytes(), 4) for f in frames[c]]
    shapes = dataset_shapes([processed], SPEC)
    sizes = {frames[c][0].nbytes for c in cams}
    deflated_frames: list[int] = []
    real = tasks.deflate.compress

    def counting(data, level):
        if len(data) in sizes:
            deflated_frames.append(level)
        return real(data, level)

    monkeypatch.setattr(tasks.deflate, "compress", counting)
    monkeypatch.setattr(tasks.rlds.record, "compress", counting)
    extra = {"calibration_id": "reference-rig", "calibration_revision": 1, "urdf_sha256": "ab" * 32}
    keep4 = FrameStreams(4)
    for level, copied in ((4, True), (5, False)):
        deflated_frames.clear()
        keep = FrameStreams(level)
        out = tmp_path / f"export-{level}" / "hdf5" / "train" / processed.name
        out.parent.mkdir(parents=True)
        write_export_episode(out, processed, SPEC, shapes, extra_metadata=extra, gzip_level=level, depth_streams=keep)
        T = frames["rgb_primary"].shape[0]
        assert deflated_frames == ([] if copied else [level] * (3 * T))
        with h5py.File(out, "r") as x:
            for c in cams:
                ds = x[f"observations/{c}"]
                assert (ds.compression, ds.compression_opts, ds.chunks) == ("gzip", level, (1, *ds.shape[1:]))
                np.testing.assert_array_equal(ds[()], frames[c].astype(ds.dtype))
                want = stored[c] if copied else [real(f.tobytes(), level) for f in frames[c]]
                assert _chunks(ds) == want, c
        depth = frames["depth_primary"]
        depth_chunks = stored["depth_primary"] if copied else [real(f.tobytes(), level) for f in depth]
        assert list(keep.streams) == ["depth_primary"] and keep.streams["depth_primary"] == depth_chunks
        spec = spec_from_export(out.parents[2], name="reference_rig", version="0.1.0")
        deflated_frames.clear()
        writer = RecordWriter(spec, 3, level)
        record = writer.serialize(out, depth=keep)  # the streams handed over
        assert writer.serialize(out) == record  # read from the file: its chunks as stored
        assert deflated_frames == []  # no depth frame deflated for the record
        assert record == EpisodeSerializer(spec, level)(read_episode(out, spec, 3)[1])
    with pytest.raises(ValueError, match="depth streams at level 4, the export's gzip level is 5"):
        write_export_episode(out, processed, SPEC, shapes, extra_metadata=extra, gzip_level=5, depth_streams=keep4)


@pytest.mark.parametrize("bad", ["cut short", "two frames"])
def test_a_chunk_that_is_not_one_frame_is_refused_naming_file_and_chunk(tmp_path: Path, bad: str):
    """The export copies a processed stack's chunks as they are; each must inflate to exactly one frame."""
    from tasks.deflate import create_frames, put_chunk, write_frames
    from tasks.export_hdf5 import _copy_frames

    frames = np.arange(3 * 4 * 4 * 3, dtype=np.uint8).reshape(3, 4, 4, 3)
    path = tmp_path / "processed.h5"
    with h5py.File(path, "w") as f:
        src = create_frames(f, "rgb", frames.shape, frames.dtype, 4)
        write_frames(src, frames, 4)
        wrong = compress(frames[1].tobytes(), 4)[:-6] if bad == "cut short" else compress(frames[:2].tobytes(), 4)
        put_chunk(src, 1, wrong)
        dst = create_frames(f, "out", frames.shape, frames.dtype, 4)
        with pytest.raises(ValueError, match=rf"^{path}: /rgb chunk 1 is not one frame: .*; rebuild the episode$"):
            _copy_frames(src, dst, None)
