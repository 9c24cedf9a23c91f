"""RLDS export: hand-built HDF5 export episodes through the TFDS builder and back, offline."""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")

import contextlib  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import socket  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import tensorflow_datasets as tfds  # noqa: E402
from tensorflow_datasets.core.utils import gcs_utils  # noqa: E402

from tasks.deflate import FrameStreams  # noqa: E402
from tasks.resize import resize_depth  # noqa: E402
from tasks.rlds.builder import (  # noqa: E402
    assemble,
    episode_order,
    features_dict,
    make_builder,
    read_back,
    serialize_episodes,
    shard_ranges,
    write_record_file,
    write_rlds,
)
from tasks.rlds.episode import read_episode  # noqa: E402
from tasks.rlds.spec import RldsSpec, episode_files, spec_from_export  # noqa: E402

MODALITIES = (
    "rgb_primary",
    "rgb_wrist",
    "depth_primary",
    "joint_positions",
    "joint_velocities",
    "gripper_width",
    "force_torque",
)
VECTOR_DIMS = {"joint_positions": 7, "joint_velocities": 7, "gripper_width": 1, "force_torque": 6}
INSTRUCTION = "pick up the crème brûlée"
HOLE = (slice(10, 20), slice(30, 40))  # a depth hole block in the 64x64 source

# episode_id -> (split, T, success, has_wrist)
EPISODES = {
    "ep_train_0": ("train", 5, True, True),
    "ep_train_1": ("train", 6, False, False),
    "ep_train_2": ("train", 7, True, False),
    "ep_val_0": ("val", 8, False, False),
}


def _primary(T: int) -> np.ndarray:
    y, x = np.mgrid[0:64, 0:64]
    frames = [np.stack([x * 4 + t, y * 4 + t, np.full_like(x, 100 + t)], axis=-1) for t in range(T)]
    return np.clip(np.stack(frames), 0, 255).astype(np.uint8)


def _depth(T: int) -> np.ndarray:
    y, x = np.mgrid[0:64, 0:64]
    frames = []
    for t in range(T):
        d = (0.5 + 0.001 * x + 0.002 * y + 0.01 * t).astype(np.float32)
        d[HOLE] = 0.0
        d[50, 5] = 0.0
        frames.append(d)
    return np.stack(frames)


def _strings(values: list[str]) -> np.ndarray:
    return np.array(values, dtype=object)


def _episode_data(eid: str, T: int, success: bool, has_wrist: bool, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    narration = ["" if t % 2 == 0 else f"reach for the crème brûlée ({t})" for t in range(T)]
    caption = ["" if t < 2 else "a robot arm above a table — 桌子" for t in range(T)]
    wrist = rng.integers(0, 256, (T, 32, 32, 3), dtype=np.uint8)
    meta = {
        "episode_id": eid,
        "task_id": "pick_dessert",
        "robot": "panda",
        "success": success,
        "calibration_id": "rig1-2026-01",
        "calibration_revision": 3,
        "urdf_sha256": "ab" * 32,
        "split": EPISODES[eid][0],
        "consistency": {"ok": True, "lag_ms": 1.5, "checks": ["a", "b"]},
        "quality": {"duration_s": T / 10, "n_grasps": 1},
        "review": None,
        "note": "crème",
    }
    return {
        "timestamps_ns": np.arange(T, dtype=np.int64) * 100_000_000 + 1_700_000_000_000_000_000,
        "rgb_primary": _primary(T),
        "rgb_wrist": wrist if has_wrist else np.zeros_like(wrist),
        "depth_primary": _depth(T),
        **{n: rng.normal(size=(T, d)) for n, d in VECTOR_DIMS.items()},
        "state": rng.normal(size=(T, 7)),
        "actions": rng.normal(size=(T, 7)),
        "action_joint": rng.normal(size=(T, 7)),
        "mask": np.array([True, has_wrist, True, True, True, True, True]),
        "narration": narration,
        "narration_mask": np.array([bool(s) for s in narration]),
        "narration_sources": ["annotator_a" if s else "" for s in narration],
        "caption": caption,
        "caption_mask": np.array([bool(s) for s in caption]),
        "caption_model": ["captioner-v1" if s else "" for s in caption],
        "relevance": np.array([0.25 * t if narration[t] else np.nan for t in range(T)], np.float32),
        "metadata": meta,
        "metadata_json": json.dumps(meta, sort_keys=True),
        "success": success,
    }


def _write_episode(path: Path, d: dict[str, Any]) -> None:
    """One export episode in the layout of tasks/export_hdf5.py (contract 2.2)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "export-episode/1"
        f.attrs["language_instruction"] = INSTRUCTION
        f.create_dataset("timestamps_ns", data=d["timestamps_ns"])
        obs = f.create_group("observations")
        for name in MODALITIES:
            obs.create_dataset(name, data=d[name], compression="gzip")
        obs.create_dataset("state", data=d["state"])
        f.create_dataset("actions", data=d["actions"])
        f.create_dataset("action_joint", data=d["action_joint"])
        f.create_dataset("modality_mask", data=d["mask"])
        f["modality_mask"].attrs["names"] = np.array(MODALITIES, dtype=h5py.string_dtype())
        lang = f.create_group("language")
        for key in ("narration", "narration_sources", "caption", "caption_model"):
            lang.create_dataset(key, data=_strings(d[key]), dtype=h5py.string_dtype())
        for key in ("narration_mask", "caption_mask", "relevance"):
            lang.create_dataset(key, data=d[key])
        f.create_dataset("metadata", data=d["metadata_json"], dtype=h5py.string_dtype())


@contextlib.contextmanager
def _no_network() -> Iterator[list[str]]:
    """Every socket connection, DNS lookup and TFDS GCS probe is recorded and refused."""
    attempts: list[str] = []

    def refuse(what: str):
        def fn(*args: Any, **kwargs: Any) -> Any:
            attempts.append(f"{what}{args[1:] if what.startswith('socket.') else args}")
            raise OSError(f"network disabled in tests: {what}")

        return fn

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(socket.socket, "connect", refuse("socket.connect"))
        mp.setattr(socket.socket, "connect_ex", refuse("socket.connect_ex"))
        mp.setattr(socket, "create_connection", refuse("create_connection"))
        mp.setattr(socket, "getaddrinfo", refuse("getaddrinfo"))
        mp.setattr(gcs_utils, "exists", refuse("gcs_utils.exists"))
        yield attempts


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict[str, Any]]]:
    root = tmp_path_factory.mktemp("export")
    data = {}
    for i, (eid, (split, T, success, wrist)) in enumerate(EPISODES.items()):
        data[eid] = _episode_data(eid, T, success, wrist, seed=i)
        _write_episode(root / "hdf5" / split / f"{eid}.h5", data[eid])
    return root, data


def test_a_build_leaves_nothing_in_the_temporary_folder(export, tmp_path, monkeypatch):
    """TFDS makes a ``tmp*tfds`` folder in the temporary folder for every builder of an unprepared version
    (to fetch its info from GCS, which is off) and never removes it; the export leaves none."""
    import tempfile

    root, _ = export
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    spec = spec_from_export(root, name="databuild_tmp", version="1.0.0")
    ds_dir = write_rlds(root, tmp_path / "tfds", spec)
    assert (ds_dir / "dataset_info.json").is_file()
    assert sorted(scratch.iterdir()) == []


@pytest.fixture(scope="module")
def built(export, tmp_path_factory) -> dict[str, Any]:
    root, _ = export
    spec = spec_from_export(root, name="databuild_demo", version="1.0.0")
    data_dir = tmp_path_factory.mktemp("tfds")
    with _no_network() as attempts:
        ds_dir = write_rlds(root, data_dir, spec)
    return {"spec": spec, "data_dir": data_dir, "ds_dir": ds_dir, "attempts": attempts}


@pytest.fixture(scope="module")
def native(export, tmp_path_factory) -> dict[str, Any]:
    """Every image already at its target size: nothing is resized."""
    root, _ = export
    sizes = {"rgb_primary": (64, 64), "rgb_wrist": (32, 32), "depth_primary": (64, 64)}
    spec = spec_from_export(root, sizes, name="databuild_native", version="0.1.0")
    with _no_network() as attempts:
        ds_dir = write_rlds(root, tmp_path_factory.mktemp("tfds_native"), spec)
    return {"spec": spec, "ds_dir": ds_dir, "attempts": attempts}


def _episodes(ds_dir: Path, split: str) -> dict[str, dict[str, Any]]:
    out = {}
    for ep in read_back(ds_dir, split):
        meta = {k: v.numpy() for k, v in ep["episode_metadata"].items()}
        out[meta["episode_id"].decode()] = {"meta": meta, "steps": list(tfds.as_numpy(ep["steps"]))}
    return out


@pytest.fixture(scope="module")
def read(built) -> dict[str, dict[str, Any]]:
    return {**_episodes(built["ds_dir"], "train"), **_episodes(built["ds_dir"], "val")}


def test_spec_from_export(export):
    spec = spec_from_export(export[0], name="databuild_demo", version="1.0.0")
    assert spec.modality_names == MODALITIES
    assert spec.camera_names == ("rgb_primary", "rgb_wrist")
    assert spec.depth_names == ("depth_primary",)
    assert spec.image_sizes == {"rgb_primary": (256, 256), "rgb_wrist": (128, 128), "depth_primary": (256, 256)}
    assert spec.vector_dims == VECTOR_DIMS
    assert spec.n_joints == 7
    with pytest.raises(ValueError, match="snake_case"):
        RldsSpec("Databuild-Demo", "1.0.0", {}, (), {}, (), 7)
    with pytest.raises(ValueError):
        RldsSpec("databuild_demo", "1.0", {}, (), {}, (), 7)


def test_features_are_rlds_shaped(built):
    feats = features_dict(built["spec"])
    assert set(feats) == {"steps", "episode_metadata"}
    assert isinstance(feats["steps"], tfds.features.Dataset)
    step = feats["steps"].feature
    for key in ("observation", "action", "is_first", "is_last", "is_terminal", "reward", "discount"):
        assert key in step
    assert step["observation"]["rgb_primary"].shape == (256, 256, 3)
    assert step["observation"]["rgb_wrist"].shape == (128, 128, 3)
    assert step["observation"]["depth_primary"].shape == (256, 256)


def test_dataset_lands_in_data_dir_and_reads_back(built):
    ds_dir = built["ds_dir"]
    assert ds_dir == built["data_dir"] / "databuild_demo" / "1.0.0"
    assert (ds_dir / "dataset_info.json").is_file() and (ds_dir / "features.json").is_file()
    builder = tfds.builder_from_directory(str(ds_dir))
    assert builder.info.splits["train"].num_examples == 3
    assert builder.info.splits["val"].num_examples == 1
    assert set(builder.info.splits) == {"train", "val"}
    assert sum(1 for _ in read_back(ds_dir, "train")) == 3
    assert sum(1 for _ in read_back(ds_dir, "val")) == 1
    # the way Octo opens it: by name under the data dir, without the builder code
    with _no_network() as attempts:
        by_name = tfds.builder("databuild_demo", data_dir=str(built["data_dir"]))
        assert by_name.info.splits["train"].num_examples == 3
    assert attempts == []


def test_build_never_touches_network(export, tmp_path):
    root, _ = export
    spec = spec_from_export(root, name="databuild_offline", version="1.0.0")
    with _no_network() as attempts:
        with pytest.raises(OSError, match="network disabled"):
            socket.create_connection(("127.0.0.1", 9), timeout=1)  # the guard is live
        attempts.clear()
        ds_dir = write_rlds(root, tmp_path, spec)
        assert sum(1 for _ in read_back(ds_dir, "val")) == 1
        shard = ds_dir / "databuild_offline-val.tfrecord-00000-of-00001"
        before = shard.stat().st_mtime_ns
        assert write_rlds(root, tmp_path, spec) == ds_dir  # same version: reused, not rewritten
        assert shard.stat().st_mtime_ns == before
        assert write_rlds(root, tmp_path, spec, overwrite=True) == ds_dir
        assert shard.stat().st_mtime_ns != before  # overwrite regenerates
        assert sum(1 for _ in read_back(ds_dir, "train")) == 3
    assert attempts == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["databuild_offline"]  # no downloads/ left behind


def test_steps_round_trip(export, read):
    _, data = export
    assert set(read) == set(EPISODES)
    for eid, d in data.items():
        steps = read[eid]["steps"]
        T = EPISODES[eid][1]
        assert len(steps) == T
        for t, s in enumerate(steps):
            o = s["observation"]
            np.testing.assert_array_equal(s["action"], d["actions"][t].astype(np.float32))
            np.testing.assert_array_equal(s["action_joint"], d["action_joint"][t].astype(np.float32))
            np.testing.assert_array_equal(o["state"], d["state"][t].astype(np.float32))
            for name in VECTOR_DIMS:
                assert o[name].dtype == np.float32
                np.testing.assert_array_equal(o[name], d[name][t].astype(np.float32))
            np.testing.assert_array_equal(o["modality_mask"], d["mask"])
            assert s["language_instruction"].decode() == INSTRUCTION
            assert s["language_narration"].decode() == d["narration"][t]
            assert s["language_narration_sources"].decode() == d["narration_sources"][t]
            assert s["language_caption"].decode() == d["caption"][t]
            assert s["language_caption_model"].decode() == d["caption_model"][t]
            assert s["language_narration_mask"] == d["narration_mask"][t]
            assert s["language_caption_mask"] == d["caption_mask"][t]
            np.testing.assert_array_equal(s["language_relevance"], d["relevance"][t])  # NaN == NaN here
            assert s["timestamp_ns"] == d["timestamps_ns"][t]
            assert s["discount"] == 1.0
    assert read["ep_train_0"]["steps"][1]["language_narration"].decode() == "reach for the crème brûlée (1)"
    assert read["ep_train_0"]["steps"][0]["language_narration"] == b""


@pytest.mark.parametrize("eid,success", [("ep_train_0", True), ("ep_val_0", False)])
def test_episode_flags_and_reward(read, eid, success):
    steps = read[eid]["steps"]
    T = len(steps)
    assert [bool(s["is_first"]) for s in steps] == [True] + [False] * (T - 1)
    assert [bool(s["is_last"]) for s in steps] == [False] * (T - 1) + [True]
    assert [bool(s["is_terminal"]) for s in steps] == [False] * (T - 1) + [success]
    assert [float(s["reward"]) for s in steps] == [0.0] * (T - 1) + [1.0 if success else 0.0]


def test_images_resized_to_target(export, read):
    _, data = export
    for eid, d in data.items():
        for t, s in enumerate(read[eid]["steps"]):
            img = s["observation"]["rgb_primary"]
            assert img.shape == (256, 256, 3) and img.dtype == np.uint8
            src_mean = d["rgb_primary"][t].reshape(-1, 3).mean(axis=0)
            np.testing.assert_allclose(img.reshape(-1, 3).mean(axis=0), src_mean, atol=1.0)
            wrist = s["observation"]["rgb_wrist"]
            assert wrist.shape == (128, 128, 3)
            if not EPISODES[eid][3]:
                assert not wrist.any()  # the missing camera stays zeros, its mask False
    mask = read["ep_train_1"]["steps"][0]["observation"]["modality_mask"]
    assert not mask[MODALITIES.index("rgb_wrist")] and mask[MODALITIES.index("rgb_primary")]


def test_images_at_target_size_are_pixel_exact(export, native):
    _, data = export
    for eid, ep in _episodes(native["ds_dir"], "train").items():
        for t, s in enumerate(ep["steps"]):
            np.testing.assert_array_equal(s["observation"]["rgb_primary"], data[eid]["rgb_primary"][t])
            np.testing.assert_array_equal(s["observation"]["rgb_wrist"], data[eid]["rgb_wrist"][t])
            np.testing.assert_array_equal(s["observation"]["depth_primary"], data[eid]["depth_primary"][t])
    assert native["attempts"] == []


def test_depth_nearest_keeps_holes_and_values(export, read):
    _, data = export
    for eid, d in data.items():
        for t, s in enumerate(read[eid]["steps"]):
            src, out = d["depth_primary"][t], s["observation"]["depth_primary"]
            assert out.shape == (256, 256) and out.dtype == np.float32
            assert (out[40:80, 120:160] == 0.0).all()  # the 10:20, 30:40 hole block, x4
            assert (out[200:204, 20:24] == 0.0).all()  # the single-pixel hole at (50, 5)
            assert (out[100:104, 100:104] == src[25, 25]).all()  # a real depth keeps its exact value
            assert set(np.unique(out)) <= set(np.unique(src))  # nothing blended
            assert np.count_nonzero(out == 0) == 16 * np.count_nonzero(src == 0)
    # a non-integer ratio still only picks source values
    src = data["ep_train_0"]["depth_primary"][0]
    assert set(np.unique(resize_depth(src, (100, 90)))) <= set(np.unique(src))


def test_episode_metadata(export, read, built):
    _, data = export
    for eid, d in data.items():
        m, meta = read[eid]["meta"], d["metadata"]
        for key in ("episode_id", "task_id", "robot", "calibration_id", "urdf_sha256"):
            assert m[key].decode() == meta[key]
        assert m["calibration_revision"] == meta["calibration_revision"]
        assert bool(m["success"]) is meta["success"]
        assert m["metadata_json"].decode() == d["metadata_json"]
        assert json.loads(m["metadata_json"].decode()) == meta
    assert built["attempts"] == []


def test_multiple_shards(export, tmp_path):
    root, _ = export
    train_only = tmp_path / "export"
    shutil.copytree(root / "hdf5" / "train", train_only / "hdf5" / "train")
    spec = spec_from_export(train_only, name="databuild_shards", version="1.0.0")
    with pytest.raises(ValueError, match="num_shards=4"):
        write_rlds(train_only, tmp_path / "tfds", spec, num_shards=4)
    with _no_network() as attempts:
        ds_dir = write_rlds(train_only, tmp_path / "tfds", spec, num_shards=3)
    assert attempts == []
    shards = sorted(p.name for p in ds_dir.glob("databuild_shards-train.tfrecord-*"))
    assert shards == [f"databuild_shards-train.tfrecord-0000{i}-of-00003" for i in range(3)]
    builder = tfds.builder_from_directory(str(ds_dir))
    assert builder.info.splits["train"].num_shards == 3
    assert set(_episodes(ds_dir, "train")) == {"ep_train_0", "ep_train_1", "ep_train_2"}


def test_null_metadata_and_mismatched_spec(export, tmp_path):
    root, data = export
    d = dict(data["ep_val_0"])
    meta = {**d["metadata"], "episode_id": "ep_nulls", "calibration_id": None, "calibration_revision": None}
    d["metadata_json"] = json.dumps(meta)
    path = tmp_path / "ep_nulls.h5"
    _write_episode(path, d)
    spec = spec_from_export(root)
    eid, example = read_episode(path, spec)
    assert eid == "ep_nulls"
    m = example["episode_metadata"]
    assert m["calibration_id"] == "" and m["calibration_revision"] == -1 and m["metadata_json"] == d["metadata_json"]
    other = RldsSpec(
        "x", "1.0.0", spec.image_sizes, spec.depth_names, spec.vector_dims, spec.modality_names[::-1], spec.n_joints
    )
    with pytest.raises(ValueError, match="modality_mask names"):
        read_episode(path, other)


def _same_episodes(a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]]) -> None:
    assert sorted(a) == sorted(b)
    for eid, ep in a.items():
        assert ep["meta"].keys() == b[eid]["meta"].keys()
        for key, value in ep["meta"].items():
            assert value == b[eid]["meta"][key], (eid, key)
        for x, y in zip(ep["steps"], b[eid]["steps"], strict=True):
            for key in ("rgb_primary", "rgb_wrist", "depth_primary", "state", "modality_mask", *VECTOR_DIMS):
                np.testing.assert_array_equal(x["observation"][key], y["observation"][key])
            for key in set(x) - {"observation"}:
                np.testing.assert_array_equal(x[key], y[key])


def test_assembled_dataset_equals_what_tfds_own_writer_prepares(export, native, tmp_path):
    """The same builder through TFDS's ``download_and_prepare`` (its writer, shuffling and sharding; TFDS
    PNG-encoding in this process) reads back exactly what the assembled one-record files do (two worker
    processes PNG-encoding with cv2), with the same features and split sizes."""
    root, _ = export
    spec = replace(native["spec"], name="databuild_tfds_own")
    builder = make_builder(spec, root, tmp_path / "own")
    config = tfds.download.DownloadConfig(try_download_gcs=False, compute_stats=tfds.download.ComputeStatsMode.SKIP)
    with _no_network() as attempts:
        builder.download_and_prepare(download_dir=tmp_path / "downloads", download_config=config)
    assert attempts == []
    own = Path(builder.data_dir)
    ours = write_rlds(root, tmp_path / "ours", spec, workers=2, png_level=3)
    for split in ("train", "val"):
        _same_episodes(_episodes(own, split), _episodes(ours, split))
        _same_episodes(_episodes(native["ds_dir"], split), _episodes(ours, split))
    info_own, info_ours = (tfds.builder_from_directory(str(d)).info for d in (own, ours))
    assert json.loads((own / "features.json").read_text()) == json.loads((ours / "features.json").read_text())
    assert {s: i.num_examples for s, i in info_own.splits.items()} == {"train": 3, "val": 1}
    assert {s: i.num_examples for s, i in info_ours.splits.items()} == {"train": 3, "val": 1}
    assert info_ours.metadata == info_own.metadata and info_ours.description == info_own.description


def test_shard_ranges_follow_tfds_own_writer():
    """As many shards as TFDS's writer makes (64 MiB to 1 GiB each, a power of two), split evenly by count."""
    mib = 1 << 20
    assert shard_ranges([5 * mib] * 5) == [(0, 5)]  # under 64 MiB in all: one shard
    # 100 episodes of 7 MiB: 700 MiB -> TFDS picks 8 shards (<= 700/64 = 10, a power of two)
    assert shard_ranges([7 * mib] * 100) == [
        (0, 12), (12, 25), (25, 38), (38, 50), (50, 62), (62, 75), (75, 88), (88, 100)
    ]  # fmt: skip
    assert len(shard_ranges([10 * mib] * 1000)) == 128  # 9.8 GiB: <= 156 shards of 64 MiB, >= 10 of 1 GiB
    assert shard_ranges([1] * 7, num_shards=3) == [(0, 2), (2, 5), (5, 7)]


def _record_files(root: Path, spec: RldsSpec, dest: Path) -> dict[str, dict[str, Path]]:
    """split -> episode id -> its one-record TFRecord file in ``dest``, for every episode of the export."""
    records: dict[str, dict[str, Path]] = {}
    for split, paths in episode_files(root).items():
        for _, eid, data in serialize_episodes(paths, spec, png_level=3, zlib_level=3):
            write_record_file(dest / f"{eid}.tfrecord", data)
            records.setdefault(split, {})[eid] = dest / f"{eid}.tfrecord"
    return records


def test_assembly_orders_by_hash_links_lone_records_and_is_atomic(export, built, tmp_path):
    """Records in hash-of-id order, concatenated byte for byte into the shards; a shard of one record is that
    record's file (a hard link, no copy); an existing version is kept unless overwritten, and no temporary
    is left behind."""
    root, _ = export
    spec = replace(built["spec"], name="databuild_assembled")
    records = _record_files(root, spec, tmp_path)
    order = sorted(records["train"], key=episode_order)
    data_dir = tmp_path / "tfds"
    ds_dir = assemble(data_dir, spec, records)
    assert sorted(p.name for p in ds_dir.glob("*.tfrecord-*")) == [
        "databuild_assembled-train.tfrecord-00000-of-00001",
        "databuild_assembled-val.tfrecord-00000-of-00001",
    ]  # a few KiB: one shard each
    train = ds_dir / "databuild_assembled-train.tfrecord-00000-of-00001"
    assert train.read_bytes() == b"".join(records["train"][e].read_bytes() for e in order)
    val = ds_dir / "databuild_assembled-val.tfrecord-00000-of-00001"
    assert os.path.samefile(val, records["val"]["ep_val_0"])  # a lone record is linked, not copied
    assert list(_episodes(ds_dir, "train")) == order  # read in shard order: the hash order
    before = train.stat().st_mtime_ns
    assert assemble(data_dir, spec, records) == ds_dir and train.stat().st_mtime_ns == before  # kept
    two = assemble(tmp_path / "two", spec, {"train": records["train"]}, num_shards=2)
    info = tfds.builder_from_directory(str(two)).info
    assert info.splits["train"].shard_lengths == [2, 1] and list(_episodes(two, "train")) == order
    assert assemble(data_dir, spec, records, overwrite=True) == ds_dir
    assert train.stat().st_mtime_ns != before and set(_episodes(ds_dir, "val")) == {"ep_val_0"}
    assert sorted(p.name for p in (data_dir / "databuild_assembled").iterdir()) == ["1.0.0"]
    with pytest.raises(FileNotFoundError, match="no episode records"):
        assemble(data_dir, spec, {"train": {}})


def test_features_generated_from_the_modality_spec():
    from tasks.modality_spec import load_modality_spec
    from tasks.paths import CONF_ROOT
    from tasks.rlds.spec import spec_from_modalities

    modalities = load_modality_spec(CONF_ROOT / "modalities.yaml")
    shapes = {"rgb_primary": (256, 256, 3), "rgb_wrist": (128, 128, 3), "depth_primary": (256, 256),
              "joint_positions": (7,), "gripper_width": (1,), "force_torque": (6,)}  # fmt: skip
    spec = spec_from_modalities(modalities, shapes, name="from_conf", version="1.0.0")
    assert spec.modality_names == ("rgb_primary", "rgb_wrist", "depth_primary", "joint_positions", "gripper_width",
                                   "force_torque")  # fmt: skip
    obs = features_dict(spec)["steps"]["observation"]
    assert obs["rgb_primary"].shape == (256, 256, 3) and obs["rgb_wrist"].shape == (128, 128, 3)
    assert obs["depth_primary"].shape == (256, 256) and obs["force_torque"].shape == (6,)
    assert "joint_velocities" not in obs  # no episode recorded it: not in the export
    # the conf decides: another export size gives another feature shape
    rgb = modalities.get("rgb_primary").model_copy(update={"export_size": (224, 224)})
    other = modalities.model_copy(update={"modalities": (rgb, *modalities.modalities[1:])})
    spec = spec_from_modalities(other, {**shapes, "rgb_primary": (224, 224, 3)}, name="other", version="1.0.0")
    assert features_dict(spec)["steps"]["observation"]["rgb_primary"].shape == (224, 224, 3)


def test_mask_names_are_machine_readable(built):
    """metadata.json beside dataset_info.json names the modality mask's entries, in order."""
    assert (built["ds_dir"] / "metadata.json").is_file()
    info = tfds.builder_from_directory(str(built["ds_dir"])).info
    assert tuple(info.metadata["modality_names"]) == built["spec"].modality_names
    assert info.metadata["image_sizes"]["rgb_wrist"] == list(built["spec"].image_sizes["rgb_wrist"])


def test_tfrecord_framing_is_tensorflows(tmp_path):
    """Our TF-free framing writes the bytes ``tf.io.TFRecordWriter`` writes, and tf.data reads them back."""
    import tensorflow as tf

    from tasks.rlds.tfrecord import frame, masked_crc32c, read_records

    assert masked_crc32c(b"") == 0xA282EAD8  # CRC32C of nothing is 0: the mask's delta alone
    payloads = [b"", b"x", bytes(range(256)) * 4096, np.random.default_rng(0).bytes(3_000_001)]
    for i, data in enumerate(payloads):
        theirs = tmp_path / f"tf-{i}.tfrecord"
        with tf.io.TFRecordWriter(str(theirs)) as w:
            w.write(data)
        ours = tmp_path / f"ours-{i}.tfrecord"
        write_record_file(ours, data)
        assert ours.read_bytes() == theirs.read_bytes() == frame(data)
    both = tmp_path / "two.tfrecord"
    both.write_bytes(frame(payloads[1]) + frame(payloads[2]))
    assert [r.numpy() for r in tf.data.TFRecordDataset(str(both))] == payloads[1:3]
    assert read_records(both) == payloads[1:3] and read_records(tmp_path / "tf-0.tfrecord") == [b""]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporary left
    for cut, what in ((both.read_bytes()[:-1], "truncated"), (both.read_bytes()[:-1] + b"?", "data CRC")):
        bad = tmp_path / "bad.tfrecord"
        bad.write_bytes(cut)
        with pytest.raises(ValueError, match=what):
            read_records(bad)


def _streams(depth: list[np.ndarray], level: int) -> FrameStreams:
    """The HDF5 writer's streams of ``depth``'s frames at ``level``."""
    from tasks.deflate import compress

    streams = FrameStreams(level)
    streams.stack("depth_primary").extend(compress(np.ascontiguousarray(fr, "<f4").tobytes(), level) for fr in depth)
    return streams


def test_the_record_writer_writes_the_bytes_of_tfds_serializer(export, built, tmp_path):
    """RecordWriter's records (features serialized one by one, frames' bytes as they are, written in pieces) are
    TFDS's ``EpisodeSerializer`` bytes, framed as ``tf.io.TFRecordWriter`` frames them: for every episode, resized
    or not, with its frames read from the file or handed over (PNGs, depth streams), at a zlib level or TFDS's
    default, and with null metadata."""
    from tasks.rlds.builder import EpisodeSerializer
    from tasks.rlds.episode import export_frames
    from tasks.rlds.record import RecordWriter
    from tasks.rlds.tfrecord import frame

    root, data = export
    d = dict(data["ep_val_0"])
    meta = {**d["metadata"], "episode_id": "ep_nulls", "calibration_id": None, "calibration_revision": None}
    d["metadata_json"] = json.dumps(meta)
    _write_episode(tmp_path / "ep_nulls.h5", d)
    sizes = {"rgb_primary": (64, 64), "rgb_wrist": (32, 32), "depth_primary": (64, 64)}
    paths = [p for ps in episode_files(root).values() for p in ps] + [tmp_path / "ep_nulls.h5"]
    checked = 0
    for spec in (built["spec"], spec_from_export(root, sizes, name="databuild_native", version="0.1.0")):
        for level in (3, None):
            serialize, writer = EpisodeSerializer(spec, zlib_level=level), RecordWriter(spec, 3, level)
            for path in paths:
                tfds_bytes = serialize(read_episode(path, spec, 3)[1])
                assert writer.serialize(path) == tfds_bytes
                with h5py.File(path, "r") as f:
                    arrays = {n: f["observations"][n][()] for n in spec.camera_names}
                    size = spec.image_sizes["depth_primary"]
                    depth = [resize_depth(fr, size) for fr in f["observations"]["depth_primary"][()]]
                frames = {n: export_frames(n, a, spec, 3) for n, a in arrays.items()}
                assert writer.serialize(path, frames) == tfds_bytes
                if level is not None:  # the HDF5 writer's chunks are at its gzip level
                    assert writer.serialize(path, frames, _streams(depth, level)) == tfds_bytes
                size = writer.write(tmp_path / "one.tfrecord", path, frames)
                assert size == len(tfds_bytes) and (tmp_path / "one.tfrecord").read_bytes() == frame(tfds_bytes)
                checked += 1
    assert checked == 2 * 2 * 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep_nulls.h5", "one.tfrecord"]  # no temporary left
    writer = RecordWriter(built["spec"], 3, 3)
    with pytest.raises(ValueError, match="frame count other than T"):
        writer.serialize(path, {**frames, "rgb_primary": frames["rgb_primary"][:-1]})
    with pytest.raises(ValueError, match="depth streams at level 4, the record's zlib level is 3"):
        writer.serialize(path, frames, _streams(depth, 4))
    with pytest.raises(ValueError, match="rgb_primary: frame 0 is a ndarray, not its encoded bytes"):
        writer.serialize(path, {"rgb_primary": list(arrays["rgb_primary"])})


def test_a_record_given_in_pieces_is_framed_as_one_and_checked(tmp_path):
    """``write_record_pieces`` writes what ``write_record_file`` writes for the joined bytes; pieces that do not
    add up to the size are refused, and nothing is left at the path."""
    from tasks.rlds.tfrecord import read_records, write_record_pieces

    pieces = [b"ab", b"cdef", b"", bytes(range(256)) * 100]
    joined = b"".join(pieces)
    write_record_pieces(tmp_path / "pieces.tfrecord", len(joined), pieces)
    write_record_file(tmp_path / "joined.tfrecord", joined)
    assert (tmp_path / "pieces.tfrecord").read_bytes() == (tmp_path / "joined.tfrecord").read_bytes()
    assert read_records(tmp_path / "pieces.tfrecord") == [joined]
    with pytest.raises(ValueError, match="add up to 25606 bytes, not 25607"):
        write_record_pieces(tmp_path / "short.tfrecord", len(joined) + 1, pieces)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["joined.tfrecord", "pieces.tfrecord"]


def test_writing_records_never_loads_tensorflow(export, tmp_path):
    """Serializing and framing a record loads tensorflow_datasets only: the export's workers stay small."""
    import subprocess
    import sys

    root, _ = export
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from tasks.rlds.builder import serialize_episodes, write_record_file\n"
        "from tasks.rlds.spec import episode_files, spec_from_export\n"
        f"root = Path({str(root)!r})\n"
        "spec = spec_from_export(root, name='x', version='1.0.0')\n"
        "paths = episode_files(root)['train']\n"
        "for _, eid, data in serialize_episodes(paths, spec, png_level=3, zlib_level=3):\n"
        f"    write_record_file(Path({str(tmp_path)!r}) / (eid + '.tfrecord'), data)\n"
        "print(sorted(m for m in ('tensorflow', 'tensorflow_datasets') if m in sys.modules))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().splitlines()[-1] == "['tensorflow_datasets']"
    assert len(list(tmp_path.glob("*.tfrecord"))) == 3


def test_per_episode_shards_link_every_record(export, built, tmp_path):
    """One shard per episode, each the very file of its record (nothing copied), in hash-of-id order, with
    TFDS's names and shard lengths; it reads back as the concatenated layout does."""
    root, _ = export
    spec = replace(built["spec"], name="databuild_linked")
    records = _record_files(root, spec, tmp_path)
    ds_dir = assemble(tmp_path / "tfds", spec, records, per_episode=True)
    order = sorted(records["train"], key=episode_order)
    shards = sorted(ds_dir.glob("databuild_linked-train.tfrecord-*"))
    assert [p.name for p in shards] == [f"databuild_linked-train.tfrecord-{i:05d}-of-00003" for i in range(3)]
    assert [os.path.samefile(s, records["train"][e]) for s, e in zip(shards, order, strict=True)] == [True] * 3
    info = tfds.builder_from_directory(str(ds_dir)).info
    assert info.splits["train"].shard_lengths == [1, 1, 1] and info.splits["val"].shard_lengths == [1]
    assert list(_episodes(ds_dir, "train")) == order
    concatenated = assemble(tmp_path / "concat", spec, records)
    _same_episodes(_episodes(ds_dir, "train"), _episodes(concatenated, "train"))
    with pytest.raises(ValueError, match="exclude each other"):
        assemble(tmp_path / "x", spec, records, per_episode=True, num_shards=2)
