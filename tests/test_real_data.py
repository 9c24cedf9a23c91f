"""Real recordings nobody here made (``shared/data/real``), where a file from outside beats our simulator.

The BridgeData V2 RLDS set (Octo's test data, real WidowX episodes) comes with the statistics file
Octo's own code computed from it: the known right answer for our Octo-format statistics. It is also
an RLDS dataset as Octo's and OpenVLA's loaders read one, to hold our features against.

The RealSense D435 recording has what our simulator's cameras lack: a real sensor's resolution
(640x480, 4:3), real depth holes (about 7% of the pixels, at edges and shadows) and the device's
own depth units (a float32 0.001 m).
"""

from __future__ import annotations

import json
import shutil
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import SHARED, TEST_PIPELINE

from tasks.conventions import ACTION_LAYOUT
from tasks.stats import ALPHA, MIN_POSITIVE, finalize, merge_all, normalization_mask, octo_statistics, vector_partial

BRIDGE = SHARED / "data" / "real" / "bridge_rlds_debug" / "bridge_dataset" / "1.0.0"
D435 = SHARED / "data" / "real" / "realsense_d435" / "single_depth_color_640x480.bag"


@pytest.fixture(scope="module")
def bridge() -> dict:
    """Every Bridge episode of both splits (Octo reads ``split="all"``): its actions and states, and Octo's stats."""
    if not BRIDGE.is_dir():
        pytest.skip(f"the real BridgeData RLDS set is not at {BRIDGE}")
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(str(BRIDGE))
    obs = builder.info.features["steps"].feature["observation"]
    skip = {"steps": {"observation": {k: tfds.decode.SkipDecoding() for k in obs if k.startswith("image_")}}}
    episodes = []
    for split in ("train", "val"):
        for ep in builder.as_dataset(split=split, shuffle_files=False, decoders=skip):
            steps = ep["steps"].batch(10_000).get_single_element()
            episodes.append((steps["action"].numpy(), steps["observation"]["state"].numpy()))
    (stats_file,) = BRIDGE.glob("dataset_statistics_*.json")
    return {"builder": builder, "episodes": episodes, "octo": json.loads(stats_file.read_text())}


def _octo_bridge(action: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Octo's ``bridge_dataset_transform``, in numpy: its (action, proprio) of one episode (T - 1 steps).

    The gripper action binarised (open above 0.95, closed below 0.05, a value between takes the next
    decided one, the last value where none follows), then the six motion dimensions relabelled as the
    reached state's change, the last step dropped; proprio is the state.
    """
    grip, carry = np.empty_like(action[:, -1]), action[-1, -1]
    for i in reversed(range(len(grip))):
        if not 0.05 <= action[i, -1] <= 0.95:
            carry = np.float32(action[i, -1] > 0.95)
        grip[i] = carry
    motion = state[1:, :6] - state[:-1, :6]
    return np.concatenate([motion, grip[:-1, None]], axis=1), state[:-1]


def test_octo_statistics_of_real_bridge_data_equal_octos_own_file(bridge):
    """Our partials, merged per episode, give the numbers Octo's ``get_dataset_statistics`` wrote.

    Octo concatenates every step and computes in float32: min and max are its values exactly, mean
    and std agree to float32 rounding, and its p01/p99 (numpy's linear interpolation between the two
    order statistics around rank q * (n - 1)) lie within our sketch's documented bound of the lower
    one plus the gap to the upper one.
    """
    ref = bridge["octo"]
    per_episode = [_octo_bridge(a, s) for a, s in bridge["episodes"]]
    finalized = {
        "action": finalize(merge_all(vector_partial(a, "action") for a, _ in per_episode)),
        "state": finalize(merge_all(vector_partial(p, "state") for _, p in per_episode)),
    }
    masks = {"action": normalization_mask("action", 7, ACTION_LAYOUT)}
    steps = sum(len(a) for a, _ in per_episode)
    ours = octo_statistics(finalized, masks, num_transitions=steps, num_trajectories=len(per_episode))
    assert (ours["num_transitions"], ours["num_trajectories"]) == (ref["num_transitions"], ref["num_trajectories"])
    assert (ours["num_transitions"], ours["num_trajectories"]) == (450, 50)
    assert ours["action"]["mask"] == [True] * 6 + [False]  # Octo's bridge config: the gripper unnormalised
    for block, key in (("action", "action"), ("proprio", "state")):
        x = np.concatenate([a if key == "action" else p for a, p in per_episode]).astype(np.float64)
        for stat in ("min", "max"):
            assert ours[block][stat] == ref[block][stat], (block, stat)
        # Octo's float32 pairwise sums err by at most eps * log2(n) of the largest magnitude, once for
        # the mean and once more for the squared deviations; ours are float64
        allowed = 2 * np.finfo(np.float32).eps * np.log2(len(x)) * np.abs(x).max(axis=0)
        for stat in ("mean", "std"):
            assert np.all(np.abs(np.subtract(ours[block][stat], ref[block][stat])) <= allowed), (block, stat)
        for stat, q in (("p01", 0.01), ("p99", 0.99)):
            lower, upper = (np.quantile(x, q, axis=0, method=m) for m in ("lower", "higher"))
            octo, got = np.asarray(ref[block][stat]), np.asarray(ours[block][stat])
            assert np.all((lower - 1e-7 <= octo) & (octo <= upper + 1e-7)), (block, stat)  # Octo's interpolation
            bound = np.where(np.abs(lower) > MIN_POSITIVE, ALPHA * np.abs(lower), MIN_POSITIVE) * (1 + 1e-9)
            assert np.all(np.abs(got - lower) <= bound), (block, stat)  # our documented bound
            assert np.all(np.abs(got - octo) <= bound + (upper - lower)), (block, stat)


def test_our_rlds_features_have_the_types_of_a_real_rlds_dataset(bridge):
    """The RLDS step keys Octo's and OpenVLA's loaders read: our features' classes and dtypes are Bridge's."""
    import tensorflow_datasets as tfds

    from tasks.modality_spec import load_modality_spec
    from tasks.paths import CONF_ROOT
    from tasks.rlds.builder import features_dict
    from tasks.rlds.spec import spec_from_modalities

    shapes = {"rgb_primary": (256, 256, 3), "rgb_wrist": (128, 128, 3), "depth_primary": (256, 256),
              "joint_positions": (7,), "gripper_width": (1,)}  # fmt: skip
    spec = spec_from_modalities(load_modality_spec(CONF_ROOT / "modalities.yaml"), shapes, name="ours", version="1.0.0")
    ours, theirs = features_dict(spec), bridge["builder"].info.features
    assert isinstance(ours["steps"], tfds.features.Dataset) and isinstance(theirs["steps"], tfds.features.Dataset)
    assert isinstance(ours["episode_metadata"], tfds.features.FeaturesDict)
    step, real = ours["steps"].feature, theirs["steps"].feature
    for key in ("is_first", "is_last", "is_terminal", "reward", "discount", "action", "language_instruction"):
        assert type(step[key]) is type(real[key]), key
        assert (step[key].shape, step[key].np_dtype) == (real[key].shape, real[key].np_dtype), key
    assert isinstance(step["observation"], tfds.features.FeaturesDict)
    image, real_image = step["observation"]["rgb_primary"], real["observation"]["image_0"]
    assert type(image) is type(real_image) and image.np_dtype == real_image.np_dtype == np.uint8
    assert image.shape[-1] == real_image.shape[-1] == 3


# --- the RealSense D435 recording --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def d435() -> dict:
    """The bag's colour frame (rgb8), its two depth frames (mono16), the depth units and the colour intrinsics."""
    if not D435.is_file():
        pytest.skip(f"the real RealSense D435 recording is not at {D435}")
    from rosbags.highlevel import AnyReader

    out: dict = {"depth": []}
    with AnyReader([D435]) as reader:
        for conn, _, raw in reader.messages():
            if not (conn.topic.endswith(("/image/data", "Color_0/info/camera_info", "Depth Units/value"))):
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic.endswith("camera_info"):
                out["K"], out["dist"] = np.asarray(msg.K, dtype=np.float64).reshape(3, 3), [float(d) for d in msg.D]
            elif conn.topic.endswith("value"):
                out["depth_units"] = float(msg.data)  # the device's float32, as a float
            elif msg.encoding == "rgb8":
                out["color"] = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
            else:
                assert (msg.encoding, msg.is_bigendian) == ("mono16", 0)
                out["depth"].append(np.frombuffer(msg.data, "<u2").reshape(msg.height, msg.width))
    out["depth"] = np.stack(out["depth"])
    return out


def _replace_frames(f: h5py.File, name: str, frames: np.ndarray, n: int, **attrs) -> None:
    """``/observations/<name>/data`` as ``n`` frames cycling through ``frames``, one gzip chunk per frame."""
    group = f[f"observations/{name}"]
    del group["data"]
    ds = group.create_dataset("data", (n, *frames.shape[1:]), frames.dtype, chunks=(1, *frames.shape[1:]),
                              compression="gzip", compression_opts=1)  # fmt: skip
    # zlib, as a rig's h5py filter writes them (not tasks.deflate's writer: the reader under test inflates
    # with libdeflate); each distinct frame compressed once
    chunks = [zlib.compress(np.ascontiguousarray(fr).tobytes(), 1) for fr in frames]
    for t in range(n):
        ds.id.write_direct_chunk((t, *(0,) * (frames.ndim - 1)), chunks[t % len(frames)])
    group.attrs.update(attrs)


def test_real_d435_frames_through_every_per_episode_stage_and_the_export(reference_rig, d435, tmp_path):
    """The reference rig's episode with its static camera's frames the D435's: validated, aligned, exported.

    Holes are counted as they are in the sensor's frames; depth in metres is the sensor's units times
    the calibrated scale, holes exactly 0; the 640x480 frames leave the export at its 256x256 with
    every depth value one the sensor measured and the holes kept, the colour's channels in order.
    The bag's depth is not registered to its colour camera (the contract's rigs write it aligned),
    so what the consistency checks find on this scene is not checked here.
    """
    import yaml

    from flows import episode_stages
    from flows.context import load_context
    from flows.fanout import run_episode
    from tasks.export_hdf5 import dataset_shapes, write_export_episode
    from tasks.modality_spec import load_modality_spec
    from tasks.paths import CONF_ROOT
    from tasks.stats import depth_partial

    root = tmp_path / "rig"
    shutil.copytree(reference_rig, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    raw = next(root.glob("raw/sess-*/ref7-e0016.h5"))
    color, depth, units = d435["color"], d435["depth"], d435["depth_units"]
    with h5py.File(raw, "r+") as f:
        n = f["observations/rgb_primary/timestamps_ns"].shape[0]
        _replace_frames(f, "rgb_primary", color[None], n, color_order="rgb")
        _replace_frames(f, "depth_primary", depth, n, depth_scale=units)
    (calib_file,) = root.glob("calib/rig-ref/*.yaml")
    calib = yaml.safe_load(calib_file.read_text())
    cam = calib["cameras"]["rgb_primary"]
    cam.update(width=640, height=480, K=d435["K"].tolist(), dist=d435["dist"])
    calib["cameras"]["depth_primary"]["depth_scale"] = units
    calib_file.write_text(yaml.safe_dump(calib))

    ctx = load_context(root / "raw", root / "calib", tmp_path / "out", TEST_PIPELINE)
    rec = run_episode(episode_stages.new_record(ctx.raw_root, raw), ctx)
    assert rec["status"] in ("ok", "flagged"), rec.get("reasons")
    holes = [float(np.count_nonzero(d)) / d.size for d in depth]
    assert holes == [0.9326822916666667, 0.9329524739583334]  # the two frames' returns, counted from the file
    completion = rec["metrics"]["depth_completion"]["depth_primary"]
    assert completion["frames"] == n and completion["min"] == min(holes)
    assert completion["mean"] == pytest.approx(np.mean([holes[t % 2] for t in range(n)]), rel=1e-12)

    metres = (depth.astype(np.float32) * np.float32(units)).astype(np.float32)
    processed = Path(rec["paths"]["processed"])
    with h5py.File(processed, "r") as p:
        rgb, dep = p["streams/rgb_primary/data"][()], p["streams/depth_primary/data"][()]
    assert rgb.shape[1:] == (480, 640, 3) and (rgb == color).all()
    assert dep.shape[1:] == (480, 640) and dep.dtype == np.float32
    for frame in dep:  # each step's frame is one of the sensor's two, scaled, bit for bit
        assert any(np.array_equal(frame, m) for m in metres)
    assert {np.array_equal(dep[i], metres[0]) for i in range(len(dep))} == {True, False}

    spec = load_modality_spec(CONF_ROOT / "modalities.yaml")
    shapes = dataset_shapes([processed], spec)
    assert shapes["rgb_primary"] == (256, 256, 3) and shapes["depth_primary"] == (256, 256)
    out = tmp_path / "export.h5"
    extra = {"calibration_id": calib["calibration_id"], "calibration_revision": 1, "urdf_sha256": "ab" * 32}
    write_export_episode(out, processed, spec, shapes, extra_metadata=extra, gzip_level=4)
    with h5py.File(out, "r") as x:
        rgb_x, dep_x = x["observations/rgb_primary"][()], x["observations/depth_primary"][()]
    measured = set(np.unique(metres).tolist())
    for frame, src in zip(dep_x, dep, strict=True):
        assert set(np.unique(frame).tolist()) <= measured  # nearest neighbour: no depth that was not measured
        assert abs(np.count_nonzero(frame == 0) / frame.size - np.count_nonzero(src == 0) / src.size) < 0.01
    # Lanczos keeps each channel's mean; the sensor's are 122.1, 114.7, 101.6, so a swap would show
    np.testing.assert_allclose(rgb_x.reshape(-1, 3).mean(axis=0), color.reshape(-1, 3).mean(axis=0), atol=0.5)
    partial = depth_partial(dep_x, every=1, key="depth_primary")
    assert partial.invalid == int(np.count_nonzero(dep_x == 0))  # holes are counted, not averaged in
    assert partial.values.count[0] == int(np.count_nonzero(dep_x))


def test_verify_reads_the_real_bridge_set_as_octo_would(bridge, tmp_path):
    """Our tf.data loader check on an RLDS dataset we did not write: every episode of both splits counted.

    Bridge's JPEG frames are decoded and resized to Octo's 256x256, its state and action checked on
    every step. Its ``episode_metadata/episode_id`` is the episode's index in its source file, so the
    50 episodes share 8 ids; each is still counted once, ``max_episodes`` counts episodes, and no
    finding kept from an earlier read is matched to an episode by such an id.
    """
    from tasks.targets import load_target
    from tasks.verify_rlds import verify_rlds

    path = tmp_path / "bridge_octo.yaml"
    path.write_text(
        "name: bridge_octo\ndoc: Octo reading BridgeData.\n"
        "cameras:\n  - {name: image_0, height: 256, width: 256, required: true}\n"
        "  - {name: image_1, height: 128, width: 128, required: false}\n"
        "proprio:\n  - {key: state, dim: 7}\naction: {key: action, dim: 7}\nlanguage: true\nloaders: [rlds]\n"
        "ranges:\n  - {key: image_0, min: 0, max: 255}\n  - {key: action, index: 6, min: 0.0, max: 1.0}\n"
    )
    target = load_target(path)
    ids = [
        int(ep["episode_metadata"]["episode_id"]) for s in ("train", "val") for ep in bridge["builder"].as_dataset(s)
    ]
    assert len(ids) == 50 and len(set(ids)) == 8
    result = verify_rlds(BRIDGE, [target])
    (t,) = result["targets"]
    assert result["passed"] and t["passed"], t["problems"]
    assert (t["episodes"], t["steps"], t["splits"]) == (50, 500, {"train": 25, "val": 25})
    assert t["frame_steps"] == t["forward"]["steps"] == 150  # steps 0, 4, 8 of ten: Bridge never sets is_last
    assert len(result["episodes"]) == 50
    # findings kept from that read cannot be matched to episodes by an id that repeats: all are read again
    again = verify_rlds(BRIDGE, [target], known=result["episodes"])
    assert again["targets"] == result["targets"] and len(again["episodes"]) == 50
    (some,) = verify_rlds(BRIDGE, [target], max_episodes=30)["targets"]
    assert (some["episodes"], some["steps"], some["splits"]) == (30, 300, {"train": 25, "val": 5})
