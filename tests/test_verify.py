"""Verify: every target's loader (RLDS via tf.data, HDF5 via a torch DataLoader) over a tiny export."""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")

import json  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from tasks.config import ConfigError  # noqa: E402
from tasks.rlds.builder import write_rlds  # noqa: E402
from tasks.targets import load_targets  # noqa: E402
from tasks.verify import TORCH_MISSING, frame_steps, verify_export, verify_hdf5, verify_rlds  # noqa: E402

try:
    from tasks.rlds.spec import spec_from_export  # noqa: E402
except ImportError:  # pragma: no cover - the builder's older layout
    from tasks.rlds.builder import spec_from_export  # noqa: E402

CONF = Path(__file__).resolve().parents[1] / "conf" / "targets"
NAMES = ("rt2", "octo", "openvla", "diffusion_policy")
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
PRIMARY, WRIST = (32, 40), (16, 16)  # (H, W) in the export; the targets resize to their own sizes
# episode_id -> (split, T, has_wrist)
EPISODES = {
    "ep_a": ("train", 5, True),
    "ep_b": ("train", 6, False),
    "ep_c": ("train", 3, True),
    "ep_d": ("val", 4, False),
}
STEPS = sum(T for _, T, _ in EPISODES.values())  # 18
NO_WRIST_STEPS = sum(T for _, T, w in EPISODES.values() if not w)  # 10
# the steps whose frames the loaders decode at the default stride 4: ep_a 0, 4; ep_b 0, 4, 5; ep_c 0, 2; ep_d 0, 3
FRAMED, NO_WRIST_FRAMED = 9, 5


def _episode(eid: str, T: int, has_wrist: bool, seed: int) -> dict[str, Any]:
    """Valid values: unit quaternions, gripper 0-0.08 m, joints within limits, gripper action in [0, 1]."""
    rng = np.random.default_rng(seed)
    quat = Rotation.random(T, random_state=seed).as_quat()  # (T, 4) xyzw
    actions = rng.normal(0, 0.01, (T, 7))
    actions[:, 6] = rng.uniform(0, 1, T)
    wrist = rng.integers(1, 256, (T, *WRIST, 3), dtype=np.uint8)
    obs = {
        "rgb_primary": rng.integers(0, 256, (T, *PRIMARY, 3), dtype=np.uint8),
        "rgb_wrist": wrist if has_wrist else np.zeros_like(wrist),
        "depth_primary": rng.uniform(0.3, 2.0, (T, *PRIMARY)).astype(np.float32),
        "joint_positions": rng.uniform(-1, 1, (T, 7)),
        "joint_velocities": rng.normal(0, 0.1, (T, 7)),
        "gripper_width": rng.uniform(0, 0.08, (T, 1)),
        "force_torque": rng.normal(0, 1, (T, 6)),
    }
    meta = {
        "episode_id": eid,
        "task_id": "pick",
        "robot": "panda",
        "success": True,
        "calibration_id": "rig1",
        "calibration_revision": 1,
        "urdf_sha256": "ab" * 32,
    }
    return {
        "obs": obs,
        "state": np.concatenate([rng.normal(0, 0.3, (T, 3)), quat], axis=1),
        "actions": actions,
        "action_joint": rng.normal(0, 0.01, (T, 7)),
        "mask": np.array([True, has_wrist, True, True, True, True, True]),
        "meta": meta,
    }


def _write(path: Path, d: dict[str, Any], names: tuple[str, ...] = MODALITIES) -> None:
    """One export episode in the layout of tasks/export_hdf5.py (contract 2.2)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    T = d["actions"].shape[0]
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "export-episode/1"
        f.attrs["language_instruction"] = "pick up the cup"
        f.create_dataset("timestamps_ns", data=np.arange(T, dtype=np.int64) * 100_000_000)
        obs = f.create_group("observations")
        for name in names:
            obs.create_dataset(name, data=d["obs"][name])
        obs.create_dataset("state", data=d["state"])
        f.create_dataset("actions", data=d["actions"])
        f.create_dataset("action_joint", data=d["action_joint"])
        f.create_dataset("modality_mask", data=d["mask"][[MODALITIES.index(n) for n in names]])
        f["modality_mask"].attrs["names"] = np.array(names, dtype=h5py.string_dtype())
        f.create_dataset("metadata", data=json.dumps(d["meta"]), dtype=h5py.string_dtype())


def _rlds(export: Path, data_dir: Path, name: str) -> Path:
    sizes = {"rgb_primary": PRIMARY, "rgb_wrist": WRIST, "depth_primary": PRIMARY}  # native: no resize on write
    return write_rlds(export, data_dir, spec_from_export(export, sizes, name=name, version="1.0.0"))


@pytest.fixture(scope="module")
def targets():
    return load_targets(CONF, NAMES)


@pytest.fixture(scope="module")
def export(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export")
    for i, (eid, (split, T, wrist)) in enumerate(EPISODES.items()):
        _write(root / "hdf5" / split / f"{eid}.h5", _episode(eid, T, wrist, seed=i))
    return root


@pytest.fixture(scope="module")
def rlds_dir(export, tmp_path_factory) -> Path:
    return _rlds(export, tmp_path_factory.mktemp("tfds"), "verify_demo")


@pytest.fixture(scope="module")
def results(export, rlds_dir, targets) -> dict[str, Any]:
    return verify_export(export, targets, rlds_dir=rlds_dir)


def _by(results: dict[str, Any], loader: str) -> dict[str, dict[str, Any]]:
    return {r["target"]: r for r in results["targets"] if r["loader"] == loader}


def test_shipped_targets_load(targets):
    t = {x.name: x for x in targets}
    assert list(t) == list(NAMES)
    assert [(c.name, c.height, c.width, c.required) for c in t["rt2"].cameras] == [("rgb_primary", 256, 320, True)]
    assert [(c.name, c.height, c.width, c.required) for c in t["octo"].cameras] == [
        ("rgb_primary", 256, 256, True),
        ("rgb_wrist", 128, 128, False),
    ]
    assert [(p.key, p.dim) for p in t["octo"].proprio] == [("state", 7)]
    assert (t["openvla"].cameras[0].height, t["openvla"].cameras[0].width) == (224, 224)
    dp = t["diffusion_policy"]
    assert dp.min_cameras == 2 and dp.action.key == "action_joint" and not dp.language
    assert [(p.key, p.dim) for p in dp.proprio] == [("joint_positions", 7), ("gripper_width", 1)]
    assert all(x.action.dim == 7 and [str(v.value) for v in x.loaders] == ["rlds", "hdf5"] for x in targets)
    assert t["rt2"].source == CONF / "rt2.yaml"
    assert [x.name for x in load_targets(CONF.parent)] == sorted(NAMES)  # conf/ finds conf/targets/


@pytest.mark.parametrize("loader", ["rlds", "hdf5"])
def test_all_targets_pass_with_pinned_counts(results, loader):
    by = _by(results, loader)
    assert results["passed"] and results["not_verified"] == []
    assert list(by) == list(NAMES)
    for name, r in by.items():
        assert r["problems"] == [] and r["passed"], name
        assert (r["episodes"], r["steps"]) == (4, STEPS)
        assert r["splits"] == {"train": 3, "val": 1}
        assert r["source"].endswith(f"conf/targets/{name}.yaml")
    json.dumps(results)  # JSON-able


@pytest.mark.parametrize("loader", ["rlds", "hdf5"])
def test_masked_steps_counted_and_forward_finite(results, loader):
    by = _by(results, loader)
    assert by["octo"]["masked_steps"] == {"rgb_primary": 0, "rgb_wrist": NO_WRIST_STEPS}
    assert by["diffusion_policy"]["masked_steps"] == {
        "rgb_primary": 0,
        "rgb_wrist": NO_WRIST_STEPS,
        "joint_positions": 0,
        "gripper_width": 0,
    }
    assert by["rt2"]["masked_steps"] == {"rgb_primary": 0}
    for name in ("octo", "diffusion_policy"):
        assert by[name]["forward"] == {"steps": FRAMED, "masked_steps": NO_WRIST_FRAMED}
    assert by["openvla"]["forward"] == {"steps": FRAMED, "masked_steps": 0}
    assert {r["frame_steps"] for r in by.values()} == {FRAMED}
    assert by["octo"]["absent_optional"] == []


def test_frame_steps_every_kth_and_the_last():
    assert frame_steps(5, 4).tolist() == [True, False, False, False, True]
    assert frame_steps(8, 4).tolist() == [True, False, False, False, True, False, False, True]
    assert frame_steps(3, 1).tolist() == [True, True, True]
    assert frame_steps(1, 4).tolist() == [True] and frame_steps(0, 4).tolist() == []


@pytest.mark.parametrize("loader", ["rlds", "hdf5"])
def test_frame_stride_one_decodes_every_step(export, rlds_dir, targets, loader):
    res = (
        verify_rlds(rlds_dir, targets, frame_stride=1)
        if loader == "rlds"
        else verify_hdf5(export, targets, frame_stride=1)
    )
    by = _by(res, loader)
    assert by["octo"]["forward"] == {"steps": STEPS, "masked_steps": NO_WRIST_STEPS}
    assert {r["frame_steps"] for r in by.values()} == {STEPS}


@pytest.mark.parametrize("batch_size", [1, 3, 64])
def test_torch_batches_with_few_or_no_framed_steps_give_the_same_result(export, targets, results, batch_size):
    """Cameras are collated on the framed steps only: batches of one step, batches that hold no framed step
    (stride 4, batch 1 or 3) and batches spanning episodes (64) all give the result of the default pass."""
    from tasks.verify_torch import verify_hdf5 as torch_verify

    res = torch_verify(export, targets, batch_size=batch_size)
    assert res["targets"] == [r for r in results["targets"] if r["loader"] == "hdf5"]
    assert {r["frame_steps"] for r in res["targets"]} == {FRAMED}


def test_resize_tf_and_torch_agree_and_keep_native_size():
    import torch

    from tasks.verify_rlds import resize_uint8
    from tasks.verify_torch import resize_batch

    def resize_image(image, h, w):
        return resize_batch(torch.from_numpy(image)[None], h, w)[0]

    y, x = np.mgrid[0:32, 0:40]
    img = np.stack([x * 6, y * 7, np.full_like(x, 90)], axis=-1).astype(np.uint8)  # (32, 40, 3) smooth
    tf_out = resize_uint8(img, 256, 320).numpy()
    torch_out = resize_image(img, 256, 320).numpy()
    assert tf_out.shape == torch_out.shape == (256, 320, 3) and tf_out.dtype == torch_out.dtype == np.uint8
    assert np.abs(tf_out.astype(int) - torch_out.astype(int)).max() <= 2
    np.testing.assert_array_equal(resize_image(img, 32, 40).numpy(), img)
    np.testing.assert_array_equal(resize_uint8(img, 32, 40).numpy(), img)


def test_camera_ranges_the_dtype_already_bounds_are_not_scanned_but_others_are(targets):
    """0..255 on uint8 frames cannot fail (the check is skipped: frames are the bulk of a batch); a narrower
    range on them, and any range on floats, is still checked."""
    from tasks.targets import RangeCheck
    from tasks.verify import Plan, Tally, _dtype_bounds, check_batch

    assert _dtype_bounds(np.dtype(np.uint8)) == (0.0, 255.0)
    assert _dtype_bounds(np.dtype(np.float32)) == (-np.inf, np.inf)
    rt2 = next(t for t in targets if t.name == "rt2")
    assert [(r.key, r.min, r.max) for r in rt2.ranges if r.key == "rgb_primary"] == [("rgb_primary", 0, 255)]
    frames = np.full((2, 256, 320, 3), 3, np.uint8)
    frames[1, 0, 0, 0] = 250
    batch = {
        "rgb_primary": frames,
        "action": np.zeros((2, 7), np.float32),
        "_mask": np.ones((2, 1), bool),
        "_instruction": np.array(["pick", "pick"], dtype=object),
        "_episode": np.array(["e", "e"], dtype=object),
        "_step": np.array([0, 1]),
    }
    tally = Tally(rt2, "hdf5", Plan((), {"rgb_primary": 0}, ()))
    check_batch(tally, batch)
    assert tally.result()["problems"] == []
    narrow = rt2.model_copy(update={"ranges": [RangeCheck(key="rgb_primary", min=5, max=240)]})
    tally = Tally(narrow, "hdf5", Plan((), {"rgb_primary": 0}, ()))
    check_batch(tally, batch)
    assert tally.result()["problems"] == [
        "rt2: 'rgb_primary' has values below 5.0 in 2 step(s), first at episode e step 0",
        "rt2: 'rgb_primary' has values above 240.0 in 1 step(s), first at episode e step 1",
    ]


def test_check_batch_reports_wrong_shape_dtype_and_empty_instruction(targets):
    from tasks.verify import Plan, Tally, check_batch

    rt2 = next(t for t in targets if t.name == "rt2")
    tally = Tally(rt2, "hdf5", Plan((), {"rgb_primary": 0}, ()))
    batch = {
        "rgb_primary": np.zeros((2, 32, 40, 3), np.uint8),  # not resized to 256x320
        "action": np.zeros((2, 7), np.float64),
        "_mask": np.ones((2, 1), bool),
        "_instruction": np.array(["pick", ""], dtype=object),
        "_episode": np.array(["e", "e"], dtype=object),
        "_step": np.array([0, 1]),
    }
    check_batch(tally, batch)
    assert tally.result()["problems"] == [
        "rt2: 'rgb_primary' is uint8 (32, 40, 3) after the loader, expected uint8 (256, 320, 3) "
        "in 2 step(s), first at episode e step 0",
        "rt2: 'action' is float64 (7,) after the loader, expected float32 (7,) in 2 step(s), first at episode e step 0",
        "rt2: 'language_instruction' is empty in 1 step(s), first at episode e step 1",
    ]


def test_max_episodes(export, rlds_dir, targets):
    octo = [t for t in targets if t.name == "octo"]
    h = verify_hdf5(export, octo, max_episodes=2)["targets"][0]
    assert (h["episodes"], h["steps"], h["splits"], h["passed"]) == (2, 11, {"train": 2}, True)
    # TFDS orders a split's episodes by a key hash; 3 = every train episode, whatever the order
    r = verify_rlds(rlds_dir, octo, max_episodes=3)["targets"][0]
    assert (r["episodes"], r["steps"], r["splits"], r["passed"]) == (3, 14, {"train": 3}, True)
    one = verify_rlds(rlds_dir, octo, max_episodes=1)["targets"][0]
    assert one["episodes"] == 1 and one["steps"] in {5, 6, 3} and one["splits"] == {"train": 1}


def test_rlds_pipelines_read_without_autotune(rlds_dir):
    """An iterator of an autotuned pipeline waits out the tuner's sleep when deleted (seconds in a build)."""
    import tensorflow_datasets as tfds

    from tasks.verify_rlds import episode_ids, episode_pipeline

    builder = tfds.builder_from_directory(str(rlds_dir))
    pipeline = episode_pipeline(builder, "train", [("rgb_primary", 32, 32)], take=2)
    assert pipeline.options().autotune.enabled is False
    assert len(list(pipeline.as_numpy_iterator())) == 2
    assert len(episode_ids(builder, "train", take=3)) == 3


def test_rlds_pipeline_frames_are_each_framed_png_decoded_and_resized_as_a_batch_would_be(rlds_dir):
    """Frame by frame (less memory on long episodes): the bytes resizing all framed frames at once gives."""
    import tensorflow as tf
    import tensorflow_datasets as tfds

    from tasks.verify import FRAME_STRIDE, frame_steps
    from tasks.verify_rlds import episode_pipeline, resize_uint8

    builder = tfds.builder_from_directory(str(rlds_dir))
    H, W, _ = builder.info.features["steps"].feature["observation"]["rgb_primary"].shape
    sizes = [("rgb_primary", H, W), ("rgb_primary", H - 8, W + 8), ("rgb_primary", 2 * H, 2 * W)]
    got = next(iter(episode_pipeline(builder, "train", sizes, take=1)))
    episode = next(iter(builder.as_dataset(split="train", shuffle_files=False).take(1)))
    frames = tf.stack([s["observation"]["rgb_primary"] for s in episode["steps"]])  # (T, H, W, 3) every step
    framed = frame_steps(int(frames.shape[0]), FRAME_STRIDE)
    np.testing.assert_array_equal(got["framed"].numpy(), framed)
    whole = tf.boolean_mask(frames, framed)  # (F, H, W, 3)
    for cam, h, w in sizes:
        expected = whole if (h, w) == (H, W) else resize_uint8(whole, h, w)
        np.testing.assert_array_equal(got[f"{cam}@{h}x{w}"].numpy(), expected.numpy())


def test_dataloader_workers_open_their_own_files(export, targets):
    res = verify_hdf5(export, targets, num_workers=2, batch_size=4)
    assert res["passed"]
    assert [(r["episodes"], r["steps"]) for r in res["targets"]] == [(4, STEPS)] * 4


def _open_files() -> int:
    return h5py.h5f.get_obj_count(h5py.h5f.OBJ_ALL, h5py.h5f.OBJ_FILE)


def test_torch_dataset_keeps_only_the_episode_being_read_open(export, targets):
    """Memory stays flat with the episode count: each earlier file is closed once the next one is read."""
    from tasks.verify import plan_target
    from tasks.verify_torch import ExportSteps, export_files, hdf5_schema, scan_episodes

    t = targets[NAMES.index("diffusion_policy")]
    files = [p for _, p in export_files(export)]
    plan = plan_target(t, hdf5_schema(files[0]))
    episodes, problems = scan_episodes(files, t, plan)
    assert not problems and len(episodes) == len(EPISODES)
    data, before = ExportSteps(episodes, t, plan), _open_files()
    first = [data[i] for i in range(len(data))]
    assert [it["_episode"] for it in first] == [e for e, (_, T, _) in EPISODES.items() for _ in range(T)]
    assert _open_files() == before + 1  # the last episode's; the other three closed
    again = data[0]  # back to the first episode: reopened, the same values
    assert _open_files() == before + 1
    assert again.keys() == first[0].keys()
    for key, value in first[0].items():
        if hasattr(value, "numpy"):
            np.testing.assert_array_equal(again[key].numpy(), value.numpy())
        else:
            assert again[key] == value
    data.close()
    assert _open_files() == before


def test_nan_and_bad_values_in_hdf5_fail_naming_the_key(export, targets, tmp_path):
    bad = tmp_path / "export"
    shutil.copytree(export / "hdf5", bad / "hdf5")
    with h5py.File(bad / "hdf5/train/ep_a.h5", "r+") as f:
        f["observations/joint_positions"][2, 3] = np.nan
    with h5py.File(bad / "hdf5/train/ep_b.h5", "r+") as f:  # its wrist camera is masked out
        f["observations/rgb_wrist"][0] = 7
    with h5py.File(bad / "hdf5/train/ep_c.h5", "r+") as f:
        f["observations/gripper_width"][1] = 0.5
        f["observations/state"][0, 3:] *= 2.0
    sampled = _by(verify_hdf5(bad, targets), "hdf5")  # ep_a step 2 is not a framed step at stride 4
    assert (
        "diffusion_policy: 'joint_positions' has NaN/inf values in 1 step(s), first at episode ep_a step 2"
        in (sampled["diffusion_policy"]["problems"])
    )  # vectors are checked on every step
    assert not any("forward" in p for p in sampled["diffusion_policy"]["problems"])
    assert sampled["diffusion_policy"]["forward"]["steps"] == FRAMED
    by = _by(verify_hdf5(bad, targets, frame_stride=1), "hdf5")
    assert by["rt2"]["passed"] and by["openvla"]["passed"]  # they read none of the damaged keys
    assert sorted(by["octo"]["problems"]) == [
        "octo: 'rgb_wrist' is masked out (mask False) but not zeros in 1 step(s), first at episode ep_b step 0",
        "octo: 'state[3:7]' has a quaternion norm off 1 by more than 0.001 in 1 step(s), first at episode ep_c step 0",
    ]
    assert sorted(by["diffusion_policy"]["problems"]) == [
        "diffusion_policy: 'forward' output is not finite in 1 step(s), first at episode ep_a step 2",
        "diffusion_policy: 'gripper_width' has values above 0.1 in 1 step(s), first at episode ep_c step 1",
        "diffusion_policy: 'joint_positions' has NaN/inf values in 1 step(s), first at episode ep_a step 2",
        "diffusion_policy: 'rgb_wrist' is masked out (mask False) but not zeros in 1 step(s), "
        "first at episode ep_b step 0",
    ]
    assert not by["diffusion_policy"]["passed"] and by["diffusion_policy"]["steps"] == STEPS
    assert by["diffusion_policy"]["forward"]["steps"] == STEPS - 1


def test_nan_in_rlds_fails_naming_the_key(tmp_path, targets):
    d = _episode("ep_nan", 3, True, seed=9)
    d["obs"]["joint_positions"][1, 0] = np.nan
    _write(tmp_path / "export/hdf5/train/ep_nan.h5", d)
    ds_dir = _rlds(tmp_path / "export", tmp_path / "tfds", "verify_nan")
    sampled = _by(verify_rlds(ds_dir, targets), "rlds")  # frames at steps 0 and 2: step 1's vectors still checked
    assert sampled["diffusion_policy"]["problems"] == [
        "diffusion_policy: 'joint_positions' has NaN/inf values in 1 step(s), first at episode ep_nan step 1",
    ]
    by = _by(verify_rlds(ds_dir, targets, frame_stride=1), "rlds")
    assert [n for n, r in by.items() if r["passed"]] == ["rt2", "octo", "openvla"]
    assert by["diffusion_policy"]["problems"] == [
        "diffusion_policy: 'joint_positions' has NaN/inf values in 1 step(s), first at episode ep_nan step 1",
        "diffusion_policy: 'forward' output is not finite in 1 step(s), first at episode ep_nan step 1",
    ]
    assert (by["diffusion_policy"]["episodes"], by["diffusion_policy"]["steps"]) == (1, 3)


def test_missing_required_camera_makes_the_target_not_applicable(export, rlds_dir, tmp_path):
    """A dataset recorded without a camera a target needs: the target does not apply (named), the build goes on."""
    yaml_path = tmp_path / "side.yaml"
    yaml_path.write_text(
        "name: side\ndoc: a model that needs a side camera.\n"
        "cameras: [{name: rgb_side, height: 64, width: 64, required: true}]\n"
        "action: {key: action, dim: 7}\nlanguage: true\nloaders: [rlds, hdf5]\n"
    )
    side = load_targets(tmp_path, ["side"])
    res = verify_export(export, side, rlds_dir=rlds_dir)
    assert res["passed"]
    by_loader = {r["loader"]: r for r in res["targets"]}
    assert not by_loader["rlds"]["applicable"] and not by_loader["hdf5"]["applicable"]
    assert by_loader["rlds"]["problems"] == [] and by_loader["hdf5"]["problems"] == []
    assert by_loader["rlds"]["not_applicable"] == [
        f"side: required camera 'rgb_side' is not in the export (the RLDS features of {rlds_dir}); "
        f"export it, or set required: false for it in {yaml_path}"
    ]
    first = export / "hdf5/train/ep_a.h5"
    assert by_loader["hdf5"]["not_applicable"] == [
        f"side: required camera 'rgb_side' is not in the export (/observations of {first}); "
        f"export it, or set required: false for it in {yaml_path}"
    ]
    assert by_loader["hdf5"]["steps"] == 0


def test_export_without_wrist_camera(tmp_path, targets):
    """Without a wrist camera Octo passes (it is optional) and Diffusion Policy (min_cameras: 2) does not apply."""
    names = tuple(n for n in MODALITIES if n != "rgb_wrist")
    _write(tmp_path / "hdf5/val/ep_x.h5", _episode("ep_x", 4, False, seed=3), names)
    by = _by(verify_hdf5(tmp_path, targets), "hdf5")
    assert by["octo"]["passed"] and by["octo"]["absent_optional"] == ["rgb_wrist"]
    assert by["octo"]["masked_steps"] == {"rgb_primary": 0, "rgb_wrist": 4}
    assert by["octo"]["forward"] == {"steps": 2, "masked_steps": 2}  # steps 0 and 3 framed
    assert by["diffusion_policy"]["passed"] and not by["diffusion_policy"]["applicable"]
    assert by["diffusion_policy"]["not_applicable"] == [
        "diffusion_policy: the export carries 1 of its cameras ['rgb_primary', 'rgb_wrist'], "
        f"but {CONF / 'diffusion_policy.yaml'} asks for min_cameras: 2"
    ]


def test_verify_export_without_rlds_dir(export, targets):
    res = verify_export(export, targets, rlds_dir=None, max_episodes=1)
    assert res["passed"] and res["rlds_dir"] is None
    assert [(r["loader"], r["episodes"], r["steps"]) for r in res["targets"]] == [("hdf5", 1, 5)] * 4
    assert res["not_verified"] == [f"{n}: rlds (no rlds_dir given)" for n in NAMES]


def test_without_torch(export, targets, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    res = verify_hdf5(export, targets)
    assert not res["passed"]
    assert [r["problems"] for r in res["targets"]] == [[TORCH_MISSING]] * 4


GOOD = (CONF / "octo.yaml").read_text()


@pytest.mark.parametrize(
    "edit,expected",
    [
        (("height: 256, width: 256", "height: -1, width: 256"), r"key 'cameras\[0\]\.height': Input should be greater"),
        (("proprio:", "proprioo:"), "key 'proprioo': Extra inputs are not permitted"),
        (("key: action, dim: 7}", "key: actions, dim: 7}"), "key 'action': action key 'actions' is not one of"),
        (("{key: state, quat", "{key: force_torque, quat"), r"ranges\[2\]\.key 'force_torque' is not an input"),
        (("name: octo", "name: octo2"), "key 'name': 'octo2' differs from the file name 'octo'"),
        (("min_cameras: 1", "min_cameras: 3"), "min_cameras 3 exceeds the 2 cameras listed"),
        (("language: true", "language: [true"), "not valid YAML at line"),
    ],
)
def test_load_targets_errors_name_file_and_key(tmp_path, edit, expected):
    path = tmp_path / "octo.yaml"
    assert edit[0] in GOOD
    path.write_text(GOOD.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError, match=expected) as err:
        load_targets(tmp_path)
    assert str(path) in str(err.value)


def test_load_targets_unknown_name(tmp_path):
    with pytest.raises(ConfigError, match=r"no target file for \['pi0'\]; available: \['diffusion_policy', 'octo'"):
        load_targets(CONF, ["octo", "pi0"])
    with pytest.raises(ConfigError, match="no target yaml files"):
        load_targets(tmp_path)


@pytest.mark.parametrize("loader", ["hdf5", "rlds"])
def test_episodes_verified_before_are_not_read_and_merge_to_the_full_result(export, targets, tmp_path, loader):
    """Per-episode findings (what a build caches) of earlier episodes, merged in read order, give the result a
    full pass gives, issues' counts and first places included; only the other episodes are read."""
    bad = tmp_path / "export"
    shutil.copytree(export / "hdf5", bad / "hdf5")
    with h5py.File(bad / "hdf5/train/ep_a.h5", "r+") as f:
        f["observations/joint_positions"][2, 3] = np.nan
        f["observations/joint_positions"][4, 0] = np.nan
    with h5py.File(bad / "hdf5/train/ep_c.h5", "r+") as f:
        f["observations/joint_positions"][0, 1] = np.nan
    if loader == "rlds":
        where = _rlds(bad, tmp_path / "tfds", "verify_known")

        def run(**kw: Any) -> dict:
            return verify_rlds(where, targets, **kw)
    else:

        def run(**kw: Any) -> dict:
            return verify_hdf5(bad, targets, **kw)

    full = run()
    states = full["episodes"]
    assert sorted(states) == sorted(EPISODES)
    dp = _by(full, loader)["diffusion_policy"]
    nan = "'joint_positions' has NaN/inf values in 3 step(s), first at episode"
    assert [p for p in dp["problems"] if nan in p] and not dp["passed"]
    for known_ids in (["ep_a"], ["ep_b", "ep_c"], sorted(EPISODES)):
        merged = run(known={e: states[e] for e in known_ids})
        assert merged["targets"] == full["targets"], known_ids
        assert sorted(merged["episodes"]) == sorted(set(EPISODES) - set(known_ids))  # only those were read
    # a known episode is trusted, not re-read: its recorded findings are what the result reports
    doctored = {e: json.loads(json.dumps(s)) for e, s in states.items() if e == "ep_d"}
    doctored["ep_d"]["octo"]["issues"] = [["action", "has values above 1.0", 2, "episode ep_d step 1"]]
    octo = _by(run(known=doctored), loader)["octo"]
    assert octo["problems"] == ["octo: 'action' has values above 1.0 in 2 step(s), first at episode ep_d step 1"]
    # findings missing for a target count as unknown: the episode is read again
    partial = {"ep_d": {k: v for k, v in states["ep_d"].items() if k != "octo"}}
    assert "ep_d" in run(known=partial)["episodes"]


def test_rlds_with_known_episodes_reads_only_the_others_records_and_sets_up_before_ready(
    rlds_dir, results, targets, monkeypatch
):
    """With known findings, the RLDS loader reads every record's id and makes one pipeline of the other
    episodes' records before ``ready`` (while a staggered HDF5 loader still reads); after it, only
    those records are decoded, in the read order a whole pass meets them, and the result is the whole
    pass's."""
    import tensorflow_datasets as tfds

    import tasks.verify_rlds as impl

    states = results["episodes"]["rlds"]
    builder = tfds.builder_from_directory(str(rlds_dir))
    orders = impl.read_orders(builder, ["train", "val"], 100)
    assert orders is not None and sorted(e for o in orders.values() for e in o) == sorted(EPISODES)
    whole = [text_id for s in ("train", "val") for text_id in _tfds_ids(builder, s)]
    assert [e for o in orders.values() for e in o] == whole  # the ids' scan meets the records as TFDS reads them
    known_ids = [orders["train"][1], orders["val"][0]]
    wanted = impl.fresh_reads(orders, {e: None for e in known_ids})
    fresh = [e for e in whole if e not in known_ids]
    got = [impl.text(ep["episode_metadata"]["episode_id"].numpy()) for ep in builder.as_dataset(split=wanted)]
    assert got == fresh
    assert impl.fresh_reads(orders, dict.fromkeys(EPISODES)) is None

    events: list[tuple[str, bool]] = []
    made: list[Any] = []
    gate = [False]
    ids, pipeline = impl.episode_ids, impl.episode_pipeline

    def ids_(*a: Any, **kw: Any) -> list[str]:
        events.append(("ids", gate[0]))
        return ids(*a, **kw)

    def pipeline_(*a: Any, **kw: Any) -> Any:
        events.append(("pipeline", gate[0]))
        made.append(pipeline(*a, **kw))
        return made[-1]

    monkeypatch.setattr(impl, "episode_ids", ids_)
    monkeypatch.setattr(impl, "episode_pipeline", pipeline_)
    merged = impl.verify_rlds(
        rlds_dir, targets, known={e: states[e] for e in known_ids}, ready=lambda: gate.__setitem__(0, True)
    )
    assert merged["targets"] == [r for r in results["targets"] if r["loader"] == "rlds"]
    assert sorted(merged["episodes"]) == sorted(fresh)
    assert events == [("ids", False), ("ids", False), ("pipeline", False)]  # nothing set up after ready
    (one,) = made
    assert [impl.text(ep["episode_id"]) for ep in one.as_numpy_iterator()] == fresh  # only those records


def test_id_scan_reads_every_slice_as_tfds_does_through_one_reader_and_nothing_is_autograph_converted(
    tmp_path, targets, monkeypatch
):
    """The ids' scan of a split or a slice of it (records skipped and taken within a shard and across
    shards) meets the records in TFDS's own read order, and however many shards the split has, one
    ``TFRecordDataset`` is made, in one traced function (one per shard took ~15 ms each: 1.3 s of a
    nightly's 100 shards). Neither the scan nor the episodes' pipeline goes through autograph's
    source conversion (0.6 s of the loader's set-up before), and the result is unchanged."""
    import tensorflow as tf
    import tensorflow_datasets as tfds
    from tensorflow.python.autograph.impl import api as autograph_api

    import tasks.verify_rlds as impl

    export = tmp_path / "export"
    sizes = {"ep_p": 3, "ep_q": 2, "ep_r": 4, "ep_s": 2, "ep_t": 3, "ep_u": 2}
    for i, (eid, T) in enumerate(sizes.items()):
        split = "val" if eid in ("ep_t", "ep_u") else "train"
        _write(export / "hdf5" / split / f"{eid}.h5", _episode(eid, T, True, i))
    native = {"rgb_primary": PRIMARY, "rgb_wrist": WRIST, "depth_primary": PRIMARY}
    spec = spec_from_export(export, native, name="ids", version="1.0.0")
    dataset = write_rlds(export, tmp_path / "tfds", spec, num_shards=2)
    builder = tfds.builder_from_directory(str(dataset))
    assert [len(builder.info.splits[s].file_instructions) for s in ("train", "val")] == [2, 2]
    made: list[Any] = []
    reader = tf.data.TFRecordDataset

    def counted(*a: Any, **kw: Any) -> Any:
        made.append(a)
        return reader(*a, **kw)

    converted: list[Any] = []
    convert = autograph_api._convert_actual

    def spy(entity: Any, *a: Any) -> Any:
        converted.append(entity)
        return convert(entity, *a)

    monkeypatch.setattr(autograph_api, "_convert_actual", spy)
    monkeypatch.setattr(tf.data, "TFRecordDataset", counted)
    for split in ("train", "train[1:]", "train[:3]", "train[1:3]", "train[2:3]", "val", "val[1:]"):
        made.clear()
        ids = [impl.text(e) for e in impl._id_records(builder, split).as_numpy_iterator()]
        assert len(made) == 1, split
        assert ids == _tfds_ids(builder, split), split
    assert [(fi.skip, fi.take) for fi in builder.info.splits["train[1:3]"].file_instructions] == [(1, 1), (0, 1)]
    monkeypatch.setattr(tf.data, "TFRecordDataset", reader)
    whole = impl.verify_rlds(dataset, targets)  # every episode read, pipelines per split
    part = impl.verify_rlds(dataset, targets, known={"ep_q": whole["episodes"]["ep_q"]})
    assert converted == []
    assert part["targets"] == whole["targets"] and sorted(part["episodes"]) == sorted(set(sizes) - {"ep_q"})


def _tfds_ids(builder: Any, split: str) -> list[str]:
    from tasks.rlds.spec import text

    episodes = builder.as_dataset(split=split, shuffle_files=False)
    return [text(ep["episode_metadata"]["episode_id"].numpy()) for ep in episodes]


def test_batch_resize_equals_frame_by_frame_and_tf_enlargement_takes_the_plain_kernel():
    """torch: one batched uint8 resize gives each frame's own resize; tf: an enlargement on both axes
    (the plain bilinear kernel) gives what the antialiased kernel gives, a reduction still antialiases."""
    import tensorflow as tf
    import torch

    from tasks.verify_rlds import resize_uint8
    from tasks.verify_torch import resize_batch

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (5, 48, 64, 3), dtype=np.uint8)
    batch = resize_batch(torch.from_numpy(frames), 40, 80).numpy()
    assert batch.shape == (5, 40, 80, 3) and batch.dtype == np.uint8
    for i in range(5):
        np.testing.assert_array_equal(batch[i], resize_batch(torch.from_numpy(frames[i])[None], 40, 80)[0].numpy())
    assert resize_batch(torch.zeros((0, 48, 64, 3), dtype=torch.uint8), 40, 80).shape == (0, 40, 80, 3)

    def antialiased(x, h, w):
        y = tf.image.resize(x, (h, w), method="bilinear", antialias=True)
        return tf.cast(tf.clip_by_value(tf.round(y), 0.0, 255.0), tf.uint8).numpy()

    up = resize_uint8(frames, 96, 80).numpy()
    assert np.abs(up.astype(int) - antialiased(frames, 96, 80).astype(int)).max() <= 1
    down = resize_uint8(frames, 24, 80).numpy()  # one axis shrinks: antialiased, exactly
    np.testing.assert_array_equal(down, antialiased(frames, 24, 80))
    plain = tf.cast(tf.round(tf.image.resize(frames, (24, 80), method="bilinear")), tf.uint8).numpy()
    assert not np.array_equal(down, plain)


def test_numpy_policy_pools_the_mean_of_each_grid_cell():
    """The tiny RLDS policy's image input: the mean of each of POOL x POOL cells of the every-4th-pixel
    image in [0, 1], cell-major then channel, for images large (disjoint cells) and tiny (overlapping)."""
    from tasks.paths import CONF_ROOT
    from tasks.targets import load_target
    from tasks.verify_rlds import NumpyPolicy

    policy = NumpyPolicy(load_target(CONF_ROOT / "targets" / "octo.yaml"))
    rng = np.random.default_rng(5)
    for shape in ((3, 256, 256, 3), (2, 240, 320, 3), (2, 8, 12, 3)):
        images = rng.integers(0, 256, shape, dtype=np.uint8)
        x = images[:, ::4, ::4].astype(np.float64) / 255.0
        n = policy.POOL
        edges = [np.linspace(0, x.shape[a], n + 1).astype(int) for a in (1, 2)]
        expected = []
        for r in range(n):
            r0, r1 = edges[0][r], edges[0][r + 1]
            r0, r1 = min(r0, x.shape[1] - 1), max(r1, min(r0, x.shape[1] - 1) + 1)
            for c in range(n):
                c0, c1 = edges[1][c], edges[1][c + 1]
                c0, c1 = min(c0, x.shape[2] - 1), max(c1, min(c0, x.shape[2] - 1) + 1)
                expected.append(x[:, r0:r1, c0:c1].mean(axis=(1, 2)))
        np.testing.assert_allclose(policy._pool(images), np.concatenate(expected, axis=1), rtol=0, atol=1e-6)


@pytest.mark.parametrize("workers", [2, 1])
def test_loaders_in_their_own_processes_give_the_result_of_one_process(export, rlds_dir, targets, results, workers):
    """What a build runs (``runner.isolate``): each loader in its own process, side by side on a thread
    each (2) or staggered (1, the RLDS one set up while the HDF5 one reads); the same result as both here."""
    here = verify_export(export, targets, rlds_dir=rlds_dir, workers=0)
    apart = verify_export(export, targets, rlds_dir=rlds_dir, workers=workers)
    assert apart == here
    assert apart["targets"] == results["targets"]
    assert [r["loader"] for r in apart["targets"]] == ["rlds"] * 4 + ["hdf5"] * 4


@pytest.mark.parametrize("fail", [False, True])
def test_staggered_rlds_loader_starts_at_once_and_reads_after_the_hdf5_one(tmp_path, fail):
    """The RLDS loader's process starts with the HDF5 one's but passes the gate only once that one is done and
    its process gone; when the HDF5 loader fails, its error is raised and the RLDS one's process ended (nothing
    hangs, nothing is left running). Each computes on its share of the cores (one thread each on two), as side by
    side: one after the other, each loader is faster on it than on every core."""
    import threading

    from factories import note_threads, staggered_probe

    from tasks.verify import _staggered

    log = tmp_path / "log"
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            jobs = [("rlds", "r"), ("hdf5", "h")]
            out["result"] = _staggered(jobs, (str(log), fail), fn=staggered_probe, initializer=note_threads)
        except Exception as exc:  # noqa: BLE001 - checked below
            out["error"] = exc

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(120)
    assert not worker.is_alive(), "a staggered loader hangs"
    when = {" ".join(line.split()[:2]): float(line.split()[2]) for line in log.read_text().splitlines()}
    assert when["rlds started"] < when.get("hdf5 done", when["hdf5 started"] + 1.0)  # set up while the HDF5 one reads
    if fail:
        assert str(out["error"]) == "hdf5 loader broke" and "hdf5 done" not in when
        rlds_pid = next(int(k.split("-")[1]) for k in when if k.startswith("rlds rpid-"))
        with pytest.raises(ProcessLookupError):
            os.kill(rlds_pid, 0)  # ended with the failure, not left reading
    else:
        assert [r["loader"] for r in out["result"]] == ["rlds", "hdf5"]  # in the jobs' order
        share = max(1, len(os.sched_getaffinity(0)) // 2)
        assert [r["threads"] for r in out["result"]] == [share, share]
        assert when["rlds reading"] >= when["hdf5 done"]
        assert "rlds hdf5-process-gone" in when  # its memory is freed before the RLDS loader's grows


def test_rlds_ready_is_called_once_set_up_and_before_reading(rlds_dir, targets, results, monkeypatch):
    from tasks import verify_rlds as impl

    read: list[str] = []
    batch = impl.target_batch
    monkeypatch.setattr(impl, "target_batch", lambda t, *a: read.append(t.name) or batch(t, *a))
    seen: list[int] = []
    res = verify_rlds(rlds_dir, targets, ready=lambda: seen.append(len(read)))
    assert seen == [0]  # called once, before any episode was read
    assert len(read) == 4 * len(EPISODES)  # every target read every episode after it
    assert res["targets"] == [r for r in results["targets"] if r["loader"] == "rlds"]
