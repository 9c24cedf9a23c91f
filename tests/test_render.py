"""Episode video and contact sheet from a real processed episode (built without Prefect) and its export file."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import h5py
import imageio.v3 as iio
import numpy as np
import pytest

from flows.cli import main
from flows.context import load_context
from flows.episode_stages import new_record
from flows.fanout import discover, run_episode
from tasks.check_projection import detect_gripper_markers
from tasks.episode_view import RenderError, read_episode
from tasks.export_hdf5 import dataset_shapes, write_export_episode
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT, DEFAULT_PIPELINE
from tasks.render import (
    colorize_depth,
    contact_sheet,
    control_rate_hz,
    depth_range,
    fit_frame,
    panel_layout,
    render_frames,
    render_video,
    sheet_steps,
)

IMAGE = 48
CONTROL_HZ = 10.0  # the simulator's control rate (conf/pipeline.yaml)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("render")
    simulate(root, episodes=2, seed=11, faults="none", image_size=IMAGE)
    out = root / "out"
    ctx = load_context(root / "raw", root / "calib", out, DEFAULT_PIPELINE)
    recs = [run_episode(new_record(root / "raw", p), ctx) for p in discover(root / "raw")]
    assert [r["status"] for r in recs] == ["ok", "ok"], [r["reasons"] for r in recs]
    eid = recs[0]["episode_id"]
    processed = out / "processed" / f"{eid}.h5"
    view = read_episode(processed)
    renders = root / "renders"
    video = render_video(view, renders / "episode.mp4")
    sheet = contact_sheet(view, renders / "sheet.png")
    decoded = np.stack(list(iio.imiter(renders / "episode.mp4", plugin="FFMPEG")))
    return {"root": root, "out": out, "ids": [r["episode_id"] for r in recs], "processed": processed, "view": view,
            "video": video, "sheet": sheet, "decoded": decoded, "renders": renders}  # fmt: skip


def _steps(path: Path) -> int:
    with h5py.File(path, "r") as f:
        return int(f["timestamps_ns"].shape[0])


def _std(img: np.ndarray, rect: tuple[int, int, int, int]) -> float:
    x, y, w, h = rect
    return float(img[y : y + h, x : x + w].astype(np.float64).std())


def test_view_holds_the_processed_episode(world: dict):
    view, path = world["view"], world["processed"]
    with h5py.File(path, "r") as f:
        T = f["timestamps_ns"].shape[0]
        np.testing.assert_array_equal(view.cameras["rgb_primary"], f["streams/rgb_primary/data"][()])
        np.testing.assert_array_equal(view.depth["depth_primary"], f["streams/depth_primary/data"][()])
        np.testing.assert_array_equal(view.joint_positions, f["streams/joint_positions/data"][()])
        np.testing.assert_array_equal(view.gripper_width, f["streams/gripper_width/data"][:, 0])
        np.testing.assert_array_equal(view.grasp_close_steps, f["features/grasp_close_steps"][()])
        np.testing.assert_array_equal(view.contact_steps, f["features/contact_intervals_steps"][()])
        pairs = zip(f["language/narration"], f["language/narration_mask"], strict=True)
        narration = [s.decode() if m else "" for s, m in pairs]
        provenance = json.loads(f["provenance"][()])
        instruction = f.attrs["language_instruction"]
    assert view.steps == T and view.layout == "processed" and view.episode_id == world["ids"][0]
    assert set(view.cameras) == {"rgb_primary", "rgb_wrist"} and set(view.depth) == {"depth_primary"}
    assert view.force_torque.shape == (T, 6) and view.has_events
    assert list(view.narration) == narration and any(narration) and view.instruction == instruction
    assert view.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    # the calibration the episode was built with (found beside the out root), checked by content
    assert view.calibration is not None and view.calibration.sha256 == provenance["calibration"]["sha256"]
    assert view.notes == ()


def test_projected_ee_lands_on_the_seen_marker(world: dict):
    view = world["view"]
    frames = view.cameras["rgb_primary"]
    seen = detect_gripper_markers(frames, view.calibration.calib.gripper_marker, min_pixels=6)
    err = np.linalg.norm(seen - view.ee_pixels["rgb_primary"], axis=1)
    assert np.isfinite(err).sum() >= view.steps // 2
    assert np.nanmedian(err) < 0.5  # px, in a 48 px image: the FK pose, the calibration and the projection agree
    assert view.ee_pixels["rgb_wrist"].shape == (view.steps, 2)


def test_video_has_one_frame_per_step_at_the_control_rate(world: dict):
    video, decoded, T = world["video"], world["decoded"], world["view"].steps
    assert T == _steps(world["processed"]) and T > 20
    assert video["frames"] == T and decoded.shape[0] == T
    assert video["fps"] == CONTROL_HZ and video["duration_s"] == pytest.approx(T / CONTROL_HZ, abs=1e-12)
    meta = iio.immeta(world["renders"] / "episode.mp4", plugin="FFMPEG")
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["fps"] == CONTROL_HZ
    assert meta["duration"] == pytest.approx(T / CONTROL_HZ, abs=0.011)  # ffmpeg prints it to 0.01 s
    assert decoded.shape[1:] == (video["height"], video["width"], 3)
    assert video["width"] % 2 == 0 and video["height"] % 2 == 0
    # written atomically: nothing but the two outputs in the folder
    assert sorted(p.name for p in world["renders"].iterdir()) == ["episode.mp4", "sheet.png"]


def test_every_panel_is_drawn_inside_the_frame_and_none_is_blank(world: dict):
    video, decoded = world["video"], world["decoded"]
    panels = video["panels"]
    assert set(panels) == {
        "header", "camera:rgb_primary", "camera:rgb_wrist", "depth:depth_primary", "legend:depth_primary",
        "force_torque", "joint_positions", "events", "gripper", "language",
    }  # fmt: skip
    rects = list(panels.values())
    for x, y, w, h in rects:
        assert x >= 0 and y >= 0 and x + w <= video["width"] and y + h <= video["height"]
    for i, (ax, ay, aw, ah) in enumerate(rects):  # no two panels overlap
        for bx, by, bw, bh in rects[i + 1 :]:
            assert ax + aw <= bx or bx + bw <= ax or ay + ah <= by or by + bh <= ay
    mid = decoded[decoded.shape[0] // 2]
    for name, rect in panels.items():
        assert _std(mid, rect) > 5.0, name
    # what was encoded is what was drawn, within codec error
    drawn = next(iter(render_frames(world["view"], [decoded.shape[0] // 2])))
    assert np.abs(drawn.astype(np.int16) - mid.astype(np.int16)).mean() < 2.0


def test_camera_panel_is_the_camera_frame_with_the_ee_marker(world: dict):
    view, decoded, panels = world["view"], world["decoded"], world["video"]["panels"]
    i = view.steps // 2
    x, y, w, h = panels["camera:rgb_primary"]
    assert (w, h) == (240, 240)
    want = cv2.resize(view.cameras["rgb_primary"][i], (w, h), interpolation=cv2.INTER_NEAREST).astype(np.int16)
    u, v = (view.ee_pixels["rgb_primary"][i] + 0.5) * (w / IMAGE) - 0.5
    assert 0 <= u < w and 0 <= v < h
    yy, xx = np.mgrid[0:h, 0:w]
    near = np.hypot(xx - u, yy - v) <= 12  # the ring (radius 8, black outline) and cross
    # as drawn: exactly the frame, enlarged, except where the marker is, which it changes
    drawn = next(iter(render_frames(view, [i])))[y : y + h, x : x + w].astype(np.int16)
    np.testing.assert_array_equal(drawn[~near], want[~near])
    assert np.abs(drawn - want).max(axis=2)[near].max() > 100
    # as decoded: the same within the codec's error (4:2:0 chroma on the simulator's noisy texture)
    diff = np.abs(decoded[i, y : y + h, x : x + w].astype(np.int16) - want).mean(axis=2)
    assert diff[~near].mean() < 4.0 and np.percentile(diff[~near], 99) < 30
    assert diff[near].max() > 100  # the marker survives encoding
    # the depth panel: the episode's depth, colorized with its own range
    x, y, w, h = panels["depth:depth_primary"]
    depth = view.depth["depth_primary"][i]
    colored = colorize_depth(fit_frame(depth, (w, h)), *depth_range(view.depth["depth_primary"]))
    np.testing.assert_array_equal(next(iter(render_frames(view, [i])))[y : y + h, x : x + w], colored)
    assert np.abs(decoded[i, y : y + h, x : x + w].astype(np.int16) - colored).mean() < 5.0


def test_depth_colorization_and_range():
    lo, hi = 0.5, 2.5
    turbo = cv2.cvtColor(cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    out = colorize_depth(np.array([[0.0, lo, hi, 9.0]], np.float32), lo, hi)
    np.testing.assert_array_equal(out[0, 0], [0, 0, 0])  # a hole is black
    np.testing.assert_array_equal(out[0, 1], turbo[0, 0])
    np.testing.assert_array_equal(out[0, 2], turbo[0, 1])
    np.testing.assert_array_equal(out[0, 3], turbo[0, 1])  # beyond the range clips
    depth = np.zeros((2, 10, 10), np.float32)
    depth[:, :, 5:] = np.linspace(1.0, 2.0, 100, dtype=np.float32).reshape(2, 10, 5)
    valid = depth[depth > 0]
    assert depth_range(depth) == pytest.approx((np.percentile(valid, 1), np.percentile(valid, 99)))
    assert depth_range(np.zeros((3, 4, 4), np.float32)) == (0.0, 1.0)


def test_contact_sheet(world: dict):
    sheet, view = world["sheet"], world["view"]
    img = iio.imread(world["renders"] / "sheet.png")
    assert img.shape == (sheet["height"], sheet["width"], 3)
    assert sheet["steps"] == sheet_steps(view.steps, 6)
    assert set(sheet["panels"]) == {
        "camera:rgb_primary", "camera:rgb_wrist", "depth:depth_primary", "force_torque", "joint_positions"
    }  # fmt: skip
    for name, rect in sheet["panels"].items():
        assert _std(img, rect) > 5.0, name
    # PNG is lossless: the last depth thumbnail is exactly the colorized, resized depth map
    x, y, _, h = sheet["panels"]["depth:depth_primary"]
    k, s = len(sheet["steps"]) - 1, sheet["steps"][-1]
    xk = x + k * (h + 8)
    want = colorize_depth(fit_frame(view.depth["depth_primary"][s], (h, h)), *depth_range(view.depth["depth_primary"]))
    np.testing.assert_array_equal(img[y : y + h, xk : xk + h], want)


def test_sheet_steps_and_control_rate():
    assert sheet_steps(57, 6) == [0, 11, 22, 34, 45, 56]
    assert sheet_steps(3, 6) == [0, 1, 2]
    assert sheet_steps(0, 6) == []
    assert control_rate_hz(np.arange(5, dtype=np.int64) * 33_333_333) == 30.0
    assert control_rate_hz(np.array([0, 100_000_000, 200_000_000, 400_000_000])) == 10.0  # median interval
    with pytest.raises(ValueError, match="pass fps"):
        control_rate_hz(np.array([5]))


def _head(view, n: int):
    """The first ``n`` steps of a view (a short video for option tests)."""
    cut = {k: v[:n] for k, v in view.cameras.items()}
    return replace(
        view,
        timestamps_ns=view.timestamps_ns[:n],
        cameras=cut,
        depth={k: v[:n] for k, v in view.depth.items()},
        joint_positions=view.joint_positions[:n],
        force_torque=view.force_torque[:n],
        gripper_width=view.gripper_width[:n],
        gripper_closed=view.gripper_closed[:n],
        narration=view.narration[:n],
        caption=view.caption[:n],
        ee_pixels={k: v[:n] for k, v in view.ee_pixels.items()},
    )


def test_fps_override(world: dict, tmp_path: Path):
    short = _head(world["view"], 8)
    result = render_video(short, tmp_path / "fast.mp4", fps=20.0)
    meta = iio.immeta(tmp_path / "fast.mp4", plugin="FFMPEG")
    assert result["fps"] == 20.0 and result["duration_s"] == 0.4 and meta["fps"] == 20.0
    assert sum(1 for _ in iio.imiter(tmp_path / "fast.mp4", plugin="FFMPEG")) == 8


def test_masked_modalities_are_not_drawn(world: dict, tmp_path: Path):
    path = tmp_path / "masked.h5"
    shutil.copy2(world["processed"], path)
    with h5py.File(path, "r+") as f:
        names = [n.decode() if isinstance(n, bytes) else n for n in f["modality_mask"].attrs["names"]]
        mask = f["modality_mask"][()]
        mask[[names.index("rgb_wrist"), names.index("force_torque")]] = False
        f["modality_mask"][...] = mask
    view = read_episode(path, calib_root=world["root"] / "calib")
    assert set(view.cameras) == {"rgb_primary"} and view.force_torque is None
    assert set(view.ee_pixels) == {"rgb_primary"} and view.notes == ()
    assert set(panel_layout(view).panels) == {
        "header", "camera:rgb_primary", "depth:depth_primary", "legend:depth_primary",
        "joint_positions", "events", "gripper", "language",
    }  # fmt: skip


def test_export_episode_renders_with_its_shipped_calibration(world: dict, tmp_path: Path):
    spec = load_modality_spec(CONF_ROOT / "modalities.yaml")
    processed, view = world["processed"], world["view"]
    export = tmp_path / "export"
    path = export / "hdf5" / "train" / processed.name
    cal = view.calibration
    meta = {"calibration_id": cal.calib.calibration_id, "calibration_revision": cal.calib.revision, "split": "train"}
    write_export_episode(path, processed, spec, dataset_shapes([processed], spec), extra_metadata=meta, gzip_level=1)
    (export / "calibration" / cal.calib.rig_id).mkdir(parents=True)
    shutil.copy2(cal.path, export / "calibration" / cal.calib.rig_id / cal.path.name)

    ex = read_episode(path)
    assert ex.layout == "export" and ex.steps == view.steps and ex.episode_id == view.episode_id
    assert ex.cameras["rgb_primary"].shape[1:] == (256, 256, 3) and ex.cameras["rgb_wrist"].shape[1:] == (128, 128, 3)
    assert ex.depth["depth_primary"].shape[1:] == (256, 256)
    assert ex.narration == view.narration and ex.caption == view.caption and ex.instruction == view.instruction
    np.testing.assert_array_equal(ex.joint_positions, view.joint_positions)
    assert not ex.has_events and ex.gripper_closed is None and ex.grasp_close_steps.shape == (0,)
    assert ex.calibration is not None and ex.calibration.path.parent.parent == export / "calibration"
    # the same projection, scaled to the export's frame size (pixel centres kept)
    for cam, size in (("rgb_primary", 256), ("rgb_wrist", 128)):
        native = view.cameras[cam].shape[1]
        np.testing.assert_allclose(ex.ee_pixels[cam], (view.ee_pixels[cam] + 0.5) * size / native - 0.5, atol=1e-9)

    result = render_video(ex, tmp_path / "export.mp4")
    frames = np.stack(list(iio.imiter(tmp_path / "export.mp4", plugin="FFMPEG")))
    assert frames.shape == (view.steps, result["height"], result["width"], 3)
    assert "gripper" in result["panels"] and "force_torque" in result["panels"]
    for name, rect in result["panels"].items():
        assert _std(frames[view.steps // 2], rect) > 5.0, name

    # without the shipped calibration: drawn without the marker, and the note says what to pass
    alone = tmp_path / "alone" / processed.name
    alone.parent.mkdir()
    shutil.copy2(path, alone)
    bare = read_episode(alone)
    assert bare.ee_pixels == {} and bare.calibration is None
    assert len(bare.notes) == 1
    assert bare.notes[0].startswith(f"{alone}: calibration '{cal.calib.calibration_id}' revision {cal.calib.revision}")
    assert bare.notes[0].endswith("pass the calibration root the episode was built with (--calib)")
    assert read_episode(alone, calib_root=world["root"] / "calib").ee_pixels.keys() == {"rgb_primary", "rgb_wrist"}


def test_not_an_episode_file_names_the_file_key_and_fix(tmp_path: Path):
    path = tmp_path / "raw.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "raw-episode/1"
    with pytest.raises(RenderError) as e:
        read_episode(path)
    assert str(e.value).startswith(f"{path}: attr 'format' is 'raw-episode/1', not 'processed-episode/1'")
    assert "pass a processed episode (<out>/processed/<id>.h5)" in str(e.value)


def test_cli_unknown_id_exits_2_naming_the_path(world: dict, tmp_path: Path, capsys):
    out = world["out"]
    rc = main(["render", "no-such-episode", "--out", str(tmp_path / "x.mp4"), "--root", str(out)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"databuild: error: episode 'no-such-episode' not found: {out / 'processed' / 'no-such-episode.h5'} does not "
        f"exist; pass an id from {out / 'processed'} (it has {', '.join(world['ids'])}), --root OUT_ROOT for another "
        "build, or a path to a processed or export .h5"
    )
    assert not (tmp_path / "x.mp4").exists()


def test_cli_missing_file_exits_2(tmp_path: Path, capsys):
    rc = main(["render", str(tmp_path / "gone.h5"), "--out", str(tmp_path / "x.mp4")])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (
        f"databuild: error: {tmp_path / 'gone.h5'} does not exist; pass a processed or export episode .h5, "
        "or an episode id"
    )


def test_cli_renders_an_id_with_a_sheet(world: dict, tmp_path: Path, capsys):
    eid = world["ids"][1]
    argv = [
        "render",
        eid,
        "--root",
        str(world["out"]),
        "--out",
        str(tmp_path / "e.mp4"),
        "--sheet",
        str(tmp_path / "s.png"),
    ]
    assert main(argv) == 0
    T = _steps(world["out"] / "processed" / f"{eid}.h5")
    assert sum(1 for _ in iio.imiter(tmp_path / "e.mp4", plugin="FFMPEG")) == T
    assert iio.imread(tmp_path / "s.png").ndim == 3
    assert capsys.readouterr().out.startswith(f"rendered {eid}: {T} frames at 10 fps ({T / CONTROL_HZ:.2f} s, ")
