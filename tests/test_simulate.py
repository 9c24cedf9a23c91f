"""The rig simulator writes exactly the data contract, deterministically, with the defects it claims.

The geometry tests are independent of the renderer: they project FK through the calibration
with their own pinhole maths and intersect rays with the marker sphere and the table plane
analytically, so a renderer, calibration or clock bug shows up as a disagreement.
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from tasks.calibration import Calibration, index_calibrations, load_calibration
from tasks.episode import RawEpisode
from tasks.kinematics import load_robot
from tasks.paths import CONF_ROOT
from tasks.raw_format import RawEpisodeError, read_raw_episode
from tasks.simulate import FAULTS, HARD_FAULTS, SOFT_FAULTS, simulate
from tasks.timebase import backwards_steps, clean_order
from tasks.vocab import ID_PATTERN, META_REQUIRED, RAW_FORMAT

SEED = 11
SIZE = 64
NARRATION_VOCAB = (
    "reach toward the {object}",
    "close gripper on {object}",
    "lift {object} to height",
    "transport {object} toward {target}",
    "lower {object} onto {target}",
    "open gripper",
)


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("clean")
    return out, simulate(out, episodes=5, seed=SEED, image_size=SIZE)


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("faulty")
    return out, simulate(out, episodes=len(FAULTS) + 1, seed=5, faults="all", image_size=48)


@pytest.fixture(scope="module")
def soft(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    # Same seed and size as ``clean``: every episode is the clean one's twin plus one soft fault.
    out = tmp_path_factory.mktemp("soft")
    return out, simulate(out, episodes=5, seed=SEED, faults=list(SOFT_FAULTS), image_size=SIZE)


@pytest.fixture(scope="module")
def robot():
    return load_robot(CONF_ROOT / "robots" / "panda" / "panda.urdf", "panda_hand_tcp")


# ---------------------------------------------------------------- helpers


def _path(out: Path, stem: str, label: dict[str, Any]) -> Path:
    return out / "raw" / label["session_id"] / f"{stem}.h5"


def _read(out: Path, stem: str, labels: dict[str, Any]) -> RawEpisode:
    return read_raw_episode(_path(out, stem, labels["episodes"][stem]))


def _when(label: dict[str, Any]) -> datetime:
    return datetime.fromisoformat(label["recorded_at"].replace("Z", "+00:00"))


def _calib(out: Path, label: dict[str, Any]) -> Calibration:
    return index_calibrations(out / "calib").resolve(label["rig_id"], _when(label)).calib


def _host(stream, offset_ns: int) -> np.ndarray:
    if stream.device_timestamps_ns is not None:
        return stream.device_timestamps_ns + np.int64(offset_ns)
    return stream.timestamps_ns


def hsv_cv(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 -> HSV on OpenCV's 8-bit scale (H 0-179, S and V 0-255)."""
    x = rgb.astype(np.float64)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    v, lo = x.max(-1), x.min(-1)
    d = v - lo
    s = np.where(v > 0, 255.0 * d / np.maximum(v, 1e-9), 0.0)
    dd = np.maximum(d, 1e-9)
    h = np.where(v == r, 60 * (g - b) / dd, np.where(v == g, 120 + 60 * (b - r) / dd, 240 + 60 * (r - g) / dd))
    h = np.where(d == 0, 0.0, h) % 360.0
    return np.stack([h / 2.0, s, v], axis=-1)


def _joints_at(ep: RawEpisode, t_ns: np.ndarray) -> np.ndarray:
    js = ep.observations["joint_positions"]
    order = clean_order(js.timestamps_ns)
    ts, q = js.timestamps_ns[order], js.data[order]
    return np.stack([np.interp(t_ns, ts, q[:, j]) for j in range(q.shape[1])], axis=1)  # (F, 7)


def _marker_view(ep: RawEpisode, cal: Calibration, robot) -> dict[str, np.ndarray]:
    """Project the FK marker centre of every rgb_primary frame through the calibration."""
    cam = cal.cameras["rgb_primary"]
    K, T = np.asarray(cam.K), np.asarray(cam.T_base_camera)
    rgb = ep.observations["rgb_primary"]
    t = _host(rgb, cam.clock_offset_ns)
    T_ee = robot.frame_poses(_joints_at(ep, t))  # (F, 4, 4)
    centre = T_ee[:, :3, :3] @ np.asarray(cal.gripper_marker.center_in_ee_frame) + T_ee[:, :3, 3]
    T_cb = np.linalg.inv(T)
    pc = centre @ T_cb[:3, :3].T + T_cb[:3, 3]  # (F, 3) camera frame
    u = np.rint(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(int)
    side = rgb.data.shape[1]
    inside = (u >= 0) & (u < side) & (v >= 0) & (v < side)
    lit = rgb.data.reshape(len(rgb), -1).mean(axis=1) > 10  # skip the sensor's warm-up dark frames
    speed = np.r_[0.0, np.linalg.norm(np.diff(T_ee[:, :3, 3], axis=0), axis=1) / np.diff(t / 1e9)]
    return {"u": u, "v": v, "pc": pc, "K": K, "ok": inside & lit, "t": t, "speed": speed}


def _in_range(pix: np.ndarray, cal: Calibration) -> np.ndarray:
    marker = cal.gripper_marker
    hsv = hsv_cv(pix)
    return ((hsv >= np.asarray(marker.hsv_low)) & (hsv <= np.asarray(marker.hsv_high))).all(-1)


def _table_pixels(cal: Calibration, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels whose ray meets the table far from anything that moves; their analytic depth."""
    cam = cal.cameras["rgb_primary"]
    K, T = np.asarray(cam.K), np.asarray(cam.T_base_camera)
    v, u = np.mgrid[0:side, 0:side]
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)  # z = 1
    d = d_cam @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -T[2, 3] / d[..., 2]  # camera z where the ray meets the plane z = 0 (d_cam has unit z)
    p = T[:3, 3] + z[..., None] * d
    free = (d[..., 2] < 0) & (p[..., 0] > 0.8) & (p[..., 0] < 0.98) & (np.abs(p[..., 1]) < 0.55)
    return v[free], u[free], z[free]


# ---------------------------------------------------------------- API and faults list


def test_unknown_fault_raises_listing_known(tmp_path: Path) -> None:
    with pytest.raises(ValueError) as err:
        simulate(tmp_path, episodes=2, seed=0, faults="nan,cosmic_ray")
    assert "cosmic_ray" in str(err.value)
    for name in FAULTS:
        assert name in str(err.value)
    assert not (tmp_path / "raw").exists(), "a bad request must fail before writing anything"


def test_more_faults_than_episodes_raises(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="episodes"):
        simulate(tmp_path, episodes=2, seed=0, faults=["nan", "bad_id", "ft_lag"])


def test_fault_tables_are_consistent() -> None:
    assert set(HARD_FAULTS) | set(SOFT_FAULTS) == set(FAULTS)
    assert not set(HARD_FAULTS) & set(SOFT_FAULTS)
    assert set(HARD_FAULTS.values()) <= {
        "finite_values", "black_frames", "ft_saturation", "required_modalities", "readable", "longest_gap",
        "episode_id",
    }  # fmt: skip


# ---------------------------------------------------------------- determinism


def _arrays(out: Path, labels: dict[str, Any]) -> dict[str, np.ndarray]:
    arrays = {}
    for stem in labels["episodes"]:
        ep = _read(out, stem, labels)
        for name, s in {**ep.observations, **ep.actions}.items():
            arrays[f"{stem}/{name}/data"] = s.data
            arrays[f"{stem}/{name}/ts"] = s.timestamps_ns
    return arrays


def test_same_seed_same_content_different_seed_different(tmp_path: Path, clean) -> None:
    out, labels = clean
    again = simulate(tmp_path / "again", episodes=5, seed=SEED, image_size=SIZE)
    assert again == labels
    a, b = _arrays(out, labels), _arrays(tmp_path / "again", again)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for label in labels["episodes"].values():  # no wall-clock anywhere: the files are byte-identical
        for rel in label["files"]:
            assert (out / rel).read_bytes() == (tmp_path / "again" / rel).read_bytes(), rel
    other = simulate(tmp_path / "other", episodes=1, seed=SEED + 1, image_size=SIZE)
    stem = "sim-e0000"
    assert other["episodes"][stem] != labels["episodes"][stem]
    x, y = _read(out, stem, labels), _read(tmp_path / "other", stem, other)
    assert not np.array_equal(x.observations["rgb_primary"].data[:5], y.observations["rgb_primary"].data[:5])
    assert (
        x.language_instruction != y.language_instruction
        or x.metadata["slots"] != y.metadata["slots"]
        or (not np.allclose(x.observations["joint_positions"].data[-1], y.observations["joint_positions"].data[-1]))
    )


# ---------------------------------------------------------------- contract


def test_layout_ids_and_labels(clean) -> None:
    out, labels = clean
    assert labels["seed"] == SEED and labels == json.loads((out / "labels.json").read_text())
    assert len(labels["episodes"]) == 5 and len({e["rig_id"] for e in labels["episodes"].values()}) == 3
    for stem, label in labels["episodes"].items():
        assert ID_PATTERN.match(stem) and ID_PATTERN.match(label["session_id"])
        assert _path(out, stem, label).is_file()
        assert (out / "raw" / "annotations" / "narrations" / f"{stem}.jsonl").is_file()
        assert (out / "raw" / "annotations" / "captions" / f"{stem}.jsonl").is_file()
        assert label["faults"] == [] and label["expected_status"] == "ok" and label["expected_check"] is None


def test_clean_episodes_follow_the_contract(clean) -> None:
    out, labels = clean
    seen_wrist = False
    for stem, label in labels["episodes"].items():
        ep = _read(out, stem, labels)
        with h5py.File(_path(out, stem, label)) as f:
            assert f.attrs["format"] == RAW_FORMAT
        assert ep.episode_id == stem and ep.language_instruction
        meta = ep.metadata
        assert set(META_REQUIRED) <= set(meta) and meta["robot"] == "panda" and meta["rig_id"] == label["rig_id"]
        assert {"template_id", "slots", "task_variant", "session_id"} <= set(meta)
        assert all(w in ep.language_instruction for w in meta["slots"].values())
        assert meta["recorded_at"].endswith("Z") and isinstance(meta["success"], bool)
        obs = ep.observations
        assert {"rgb_primary", "joint_positions", "joint_velocities", "gripper_width", "force_torque"} <= set(obs)
        assert set(ep.actions) == {"joint_positions_cmd", "gripper_cmd"}
        cal = _calib(out, label)
        side = cal.cameras["rgb_primary"].width
        assert obs["rgb_primary"].data.dtype == np.uint8 and obs["rgb_primary"].data.shape[1:] == (
            side,
            side,
            3,
        )
        for name, s in {**obs, **ep.actions}.items():
            assert s.timestamps_ns.dtype == np.int64 and {"units", "frame", "rate_hz"} <= set(s.attrs), name
        for name in ("joint_positions", "joint_velocities", "joint_positions_cmd"):
            s = obs.get(name) or ep.actions[name]
            assert s.data.dtype == np.float64 and s.data.shape[1:] == (7,)
            assert s.attrs["names"] == [f"panda_joint{i}" for i in range(1, 8)]
        assert obs["joint_positions"].attrs["units"] == "rad" and obs["joint_velocities"].attrs["units"] == "rad/s"
        assert obs["gripper_width"].data.shape[1:] == (1,) and obs["force_torque"].data.shape[1:] == (6,)
        assert obs["force_torque"].attrs["rate_hz"] == 1000.0 and obs["joint_positions"].attrs["rate_hz"] == 100.0
        assert set(np.unique(ep.actions["gripper_cmd"].data)) == {0.0, 1.0}
        assert ep.actions["gripper_cmd"].attrs["rate_hz"] == 10.0
        for cam in ("rgb_primary", "rgb_wrist"):
            if cam in obs:
                assert obs[cam].attrs["color_order"] in ("rgb", "bgr")
                assert obs[cam].attrs["encoding"] in ("raw", "png", "jpeg")
                assert obs[cam].attrs["frame"] == cam and obs[cam].attrs["rate_hz"] == 30.0
        if "rgb_wrist" in obs:
            seen_wrist = True
            assert obs["rgb_wrist"].data.shape[1:] == (side // 2, side // 2, 3)
            assert obs["rgb_wrist"].attrs["encoding"] == "jpeg"
        if "depth_primary" in obs:
            d = obs["depth_primary"]
            assert d.data.dtype == np.uint16 and d.data.shape == (len(obs["rgb_primary"]), side, side)
            assert d.attrs["depth_scale"] == 0.001 and d.attrs["aligned_to"] == "rgb_primary"
            assert d.attrs["units"] == "m" and 0.01 < np.mean(d.data == 0) < 0.10  # a few % holes
        # Host timestamps are ns since the epoch just after recorded_at (annotations count from it).
        rec_ns = int(_when(label).timestamp()) * 10**9
        first = min(int(s.timestamps_ns.min()) for s in obs.values())
        assert 0 <= first - rec_ns < 10**9
    assert seen_wrist, "the fixture should include an episode with a wrist camera"
    encodings = {_read(out, s, labels).observations["rgb_primary"].attrs["encoding"] for s in labels["episodes"]}
    assert {"raw", "png"} <= encodings


def test_bgr_rig_reads_back_rgb(clean, robot) -> None:
    out, labels = clean
    stem = next(s for s, e in labels["episodes"].items() if e["rig_id"] == "rig-a")
    label = labels["episodes"][stem]
    ep, cal = _read(out, stem, labels), _calib(out, label)
    assert ep.observations["rgb_primary"].attrs["color_order"] == "bgr"
    view = _marker_view(ep, cal, robot)
    idx = np.flatnonzero(view["ok"])
    pix = ep.observations["rgb_primary"].data[idx, view["v"][idx], view["u"][idx]].astype(int)  # (M, 3) RGB
    assert np.mean(_in_range(pix, cal)) > 0.95
    assert np.mean(pix[:, 0] > pix[:, 2] + 10) > 0.95, "the marker is red-leaning magenta in RGB order"
    with h5py.File(_path(out, stem, label)) as f:
        stored = f["observations/rgb_primary/data"][idx[0], view["v"][idx[0]], view["u"][idx[0]]]
    np.testing.assert_array_equal(stored, pix[0][::-1])  # on disk it is BGR


# ---------------------------------------------------------------- geometry and clocks


def test_marker_pixels_and_depth_agree_with_kinematics(clean, robot) -> None:
    out, labels = clean
    for stem, label in labels["episodes"].items():
        ep, cal = _read(out, stem, labels), _calib(out, label)
        view = _marker_view(ep, cal, robot)
        rgb = ep.observations["rgb_primary"]
        host_stamped = rgb.device_timestamps_ns is None
        # A host-stamped camera is late by its transfer latency: judge it where the hand is slow.
        ok = view["ok"] & ((view["speed"] < 0.05) if host_stamped else True)
        idx = np.flatnonzero(ok)
        assert len(idx) > 20, stem
        pix = rgb.data[idx, view["v"][idx], view["u"][idx]]
        assert np.mean(_in_range(pix, cal)) > 0.95, stem
        if "depth_primary" not in ep.observations:
            continue
        K, c = view["K"], view["pc"][idx]
        ray = np.stack([(view["u"][idx] - K[0, 2]) / K[0, 0], (view["v"][idx] - K[1, 2]) / K[1, 1]], 1)
        ray = np.concatenate([ray, np.ones((len(idx), 1))], 1)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        radius = cal.gripper_marker.shape["sphere_radius_m"]
        b = (ray * c).sum(1)
        hit = b - np.sqrt(np.maximum(b * b - (c * c).sum(1) + radius**2, 0.0))
        expected = hit * ray[:, 2]  # camera-frame z of the sphere surface the pixel sees
        got = ep.observations["depth_primary"].data[idx, view["v"][idx], view["u"][idx]] * 0.001
        err = np.abs(got - expected)[got > 0]
        assert np.median(err) < 0.003 and np.percentile(err, 90) < 0.008, (stem, np.median(err))


def test_table_depth_is_the_plane_distance(clean) -> None:
    out, labels = clean
    checked = 0
    for stem, label in labels["episodes"].items():
        ep = _read(out, stem, labels)
        if "depth_primary" not in ep.observations:
            continue
        cal = _calib(out, label)
        v, u, z = _table_pixels(cal, cal.cameras["rgb_primary"].width)
        assert len(z) > 20
        depth = ep.observations["depth_primary"].data[:, v, u].astype(np.float64) * 0.001  # (F, P)
        median = np.array([np.median(col[col > 0]) for col in depth.T])
        assert np.max(np.abs(median - z)) < 0.003, stem
        checked += 1
    assert checked >= 2


def test_device_clocks_map_just_before_host_time(clean) -> None:
    out, labels = clean
    mapped_streams = 0
    for stem, label in labels["episodes"].items():
        ep, cal = _read(out, stem, labels), _calib(out, label)
        offsets = cal.clock_offsets()
        for name, s in ep.observations.items():
            if s.device_timestamps_ns is None:
                continue
            latency_ms = (s.timestamps_ns - (s.device_timestamps_ns + offsets[name])) / 1e6
            assert latency_ms.min() >= 0 and latency_ms.max() < 100, (stem, name)
            assert abs(offsets[name]) > 10**9, "the device clock is on its own (seconds-away) time base"
            mapped_streams += 1
    assert mapped_streams >= 3


def test_clean_messiness_stays_inside_default_thresholds(clean) -> None:
    out, labels = clean
    for stem, label in labels["episodes"].items():
        ep, cal = _read(out, stem, labels), _calib(out, label)
        offsets = cal.clock_offsets()
        host = {n: _host(s, offsets.get(n, 0)) for n, s in ep.observations.items()}
        messy = 0
        for name, s in ep.observations.items():
            assert np.isfinite(s.data).all(), (stem, name)
            ts = host[name]
            assert backwards_steps(ts) <= 0.01 * len(ts)
            uniq = np.unique(ts)
            period = 1e9 / s.rate_hz
            gaps = np.diff(uniq) / period
            assert gaps.max() <= 4.0, (stem, name, gaps.max())
            assert len(uniq) / ((uniq[-1] - uniq[0]) / period + 1) > 0.8
            messy += int(gaps.max() > 1.5) + int(len(uniq) < len(ts)) + int(backwards_steps(ts) > 0)
        assert messy >= 2, "a clean episode still has dropped, duplicated or reordered samples"
        req = ("rgb_primary", "joint_positions", "gripper_width")
        lo, hi = max(host[n].min() for n in req), min(host[n].max() for n in req)
        frames = np.sort(host["rgb_primary"])
        frames = frames[(frames >= lo) & (frames <= hi)]
        for name, ts in host.items():
            if name == "rgb_primary":
                continue
            ts = np.unique(ts)
            i = np.clip(np.searchsorted(ts, frames), 1, len(ts) - 1)
            nearest = np.minimum(np.abs(frames - ts[i - 1]), np.abs(ts[i] - frames))
            assert nearest.max() <= 20e6, (stem, name, nearest.max() / 1e6)
        starts = {n: t.min() for n, t in host.items()}
        assert starts["rgb_primary"] - starts["joint_positions"] > 0.05e9, "the camera comes up late"
        rgb = ep.observations["rgb_primary"].data
        dark = rgb.reshape(len(rgb), -1).mean(axis=1) <= 4.0  # the validator's black-frame level
        assert max((len(r) for r in "".join("1" if d else "0" for d in dark).split("0")), default=0) <= 3
        ft = ep.observations["force_torque"].data
        assert not (np.abs(ft) >= np.asarray(cal.force_torque.range)).any()


def test_motion_is_plausible(clean, robot) -> None:
    out, labels = clean
    vmax = robot.model.velocityLimit[:7]
    lo, hi = robot.model.lowerPositionLimit[:7], robot.model.upperPositionLimit[:7]
    for stem, label in labels["episodes"].items():
        ep = _read(out, stem, labels)
        q, qd = ep.observations["joint_positions"].data, ep.observations["joint_velocities"].data
        assert (q >= lo).all() and (q <= hi).all() and (np.abs(qd) < vmax).all(), stem
        assert 5.0 <= label["duration_s"] <= 8.5
        width = ep.observations["gripper_width"].data[:, 0]
        size = label["object"]["size_m"]
        assert width.max() == pytest.approx(0.08, abs=5e-4) and width.min() == pytest.approx(size[1], abs=2e-3)
        # The object is placed at FK of the grasp: its bottom rests on the table there.
        tcp = robot.frame_poses(np.asarray(label["q_grasp"])[None])[0]
        assert tcp[2, 3] == pytest.approx(size[2] / 2, abs=1e-3)
        np.testing.assert_allclose(tcp[:2, 3], label["object"]["start_xy"], atol=1e-3)
        assert tcp[:3, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999  # top-down grasp


def test_force_torque_feels_the_load(clean) -> None:
    out, labels = clean
    for stem, label in labels["episodes"].items():
        ep, cal = _read(out, stem, labels), _calib(out, label)
        ft = ep.observations["force_torque"]
        f = ft.data - np.asarray(cal.force_torque.zero_offset)
        t = (ft.timestamps_ns - int(_when(label).timestamp()) * 10**9) / 1e9  # s from recorded_at
        a, b = label["phases_s"]["transport"]
        carry = np.linalg.norm(f[(t > a + 0.2) & (t < b - 0.2), :3], axis=1)
        reach = np.linalg.norm(f[t < label["phases_s"]["reach"][1] - 0.2, :3], axis=1)
        weight = label["object"]["mass_kg"] * 9.81
        assert np.median(carry) == pytest.approx(weight, rel=0.15) and np.median(reach) < 0.5, stem


def test_calibrations_load_and_resolve(clean) -> None:
    out, labels = clean
    files = sorted((out / "calib").glob("*/*.yaml"))
    assert [p.parent.name for p in files] == ["rig-a", "rig-b", "rig-c"]
    index = index_calibrations(out / "calib")
    assert not index.errors
    for path in files:
        cal = load_calibration(path).calib
        assert cal.rig_id == path.parent.name and cal.revision == 1 and cal.robot.ee_frame == "panda_hand_tcp"
        assert cal.gripper_marker.type == "color" and cal.cameras["rgb_primary"].width == SIZE
        assert cal.force_torque is not None and cal.cameras["rgb_primary"].T_base_camera is not None
    for label in labels["episodes"].values():
        found = index.resolve(label["rig_id"], _when(label))
        assert found.calib.rig_id == label["rig_id"] and found.calib.valid_from <= _when(label)
        assert found.calib.calibration_id == label["calibration_id"]


def test_annotations(clean) -> None:
    out, labels = clean
    for stem, label in labels["episodes"].items():
        slots = label["slots"]
        vocab = {t.format(**slots) for t in NARRATION_VOCAB}
        rows = [json.loads(x) for x in (out / "raw/annotations/narrations" / f"{stem}.jsonl").read_text().splitlines()]
        assert rows and {r["text"] for r in rows} == vocab
        assert 1 <= len({r["annotator_id"] for r in rows}) <= 2
        for r in rows:
            assert set(r) == {"annotator_id", "start_s", "end_s", "text"} and 0 <= r["start_s"] < r["end_s"]
            assert r["end_s"] < label["duration_s"] + 1.0
        reach = [r for r in rows if r["text"] == NARRATION_VOCAB[0].format(**slots)]
        assert all(abs(r["start_s"] - label["phases_s"]["reach"][0]) < 0.5 for r in reach)
        caps = [json.loads(x) for x in (out / "raw/annotations/captions" / f"{stem}.jsonl").read_text().splitlines()]
        assert len(caps) >= 5 and np.allclose(np.diff([c["t_s"] for c in caps]), 1.0)
        assert all({"model", "t_s", "text"} <= set(c) and 0 < c["confidence"] <= 1 for c in caps)


# ---------------------------------------------------------------- faults


def test_every_fault_produces_its_defect(faulty) -> None:
    out, labels = faulty
    by_fault = {e["faults"][0]: (s, e) for s, e in labels["episodes"].items() if e["faults"]}
    assert set(by_fault) == set(FAULTS)
    assert sum(not e["faults"] for e in labels["episodes"].values()) == 1
    assert labels["episodes"]["sim-e0000"]["faults"] == [], "faults go on the last episodes"
    for name, (_, label) in by_fault.items():
        assert label["expected_status"] == ("rejected" if name in HARD_FAULTS else "ok")
        assert label["expected_check"] == HARD_FAULTS.get(name)
        assert (name in label["soft"]) == (name in SOFT_FAULTS)
    stem, label = by_fault["truncated_file"]
    path = _path(out, stem, label)
    assert label["fault_detail"]["bytes_after"] == label["fault_detail"]["bytes_before"] // 2
    with pytest.raises(OSError):
        h5py.File(path, "r")
    with pytest.raises(RawEpisodeError) as err:
        read_raw_episode(path)
    assert err.value.check.value == "readable"
    stem, label = by_fault["bad_id"]
    with h5py.File(_path(out, stem, label)) as f:
        meta_id = json.loads(f["metadata"][()])["episode_id"]
    assert ID_PATTERN.match(stem) and not ID_PATTERN.match(meta_id) and label["episode_id"] == meta_id
    with pytest.raises(RawEpisodeError) as err:
        read_raw_episode(_path(out, stem, label))
    assert err.value.check.value == "episode_id"

    def ep(name: str) -> RawEpisode:
        return _read(out, by_fault[name][0], labels)

    assert np.isnan(ep("nan").observations["joint_positions"].data).any(axis=1).sum() >= 10
    frames = ep("black_frames").observations["rgb_primary"].data
    black = "".join("1" if f.max() == 0 else "0" for f in frames)
    assert max(len(r) for r in black.split("0")) >= 10
    ft = ep("ft_saturation").observations["force_torque"].data
    cal = _calib(out, by_fault["ft_saturation"][1])
    assert np.mean((np.abs(ft) >= np.asarray(cal.force_torque.range)).any(axis=1)) >= 0.02
    missing = ep("missing_stream").observations
    assert "gripper_width" not in missing and "joint_positions" in missing
    gap = ep("timestamp_gap").observations["joint_positions"].timestamps_ns
    uniq = np.unique(gap)
    assert np.diff(uniq).max() >= 1e9
    assert 1 - len(uniq) / ((uniq[-1] - uniq[0]) / 1e7 + 1) < 0.19, "only the gap should fail, not drops"


def _twins(clean, soft, fault: str) -> tuple[RawEpisode, RawEpisode, dict[str, Any], dict[str, Any]]:
    """The clean episode and its soft-faulted twin (same seed and index), with both labels."""
    (c_out, c_labels), (s_out, s_labels) = clean, soft
    stem = next(s for s, e in s_labels["episodes"].items() if e["faults"] == [fault])
    c_label, s_label = c_labels["episodes"][stem], s_labels["episodes"][stem]
    return _read(c_out, stem, c_labels), _read(s_out, stem, s_labels), c_label, s_label


def test_soft_faults_are_what_the_labels_say(clean, soft, robot) -> None:
    ref, bad, _, label = _twins(clean, soft, "joint_offset")
    diff = bad.observations["joint_positions"].data - ref.observations["joint_positions"].data
    joint = int(label["soft"]["joint_offset"]["joint"][-1]) - 1
    np.testing.assert_allclose(diff[:, joint], label["soft"]["joint_offset"]["offset_rad"], atol=1e-12)
    assert np.abs(np.delete(diff, joint, axis=1)).max() == 0
    np.testing.assert_array_equal(bad.observations["rgb_primary"].data, ref.observations["rgb_primary"].data)

    ref, bad, _, label = _twins(clean, soft, "depth_bias")
    a, b = (
        ref.observations["depth_primary"].data.astype(int),
        bad.observations["depth_primary"].data.astype(int),
    )
    assert np.all((b - a)[a > 0] == 30) and np.all(b[a == 0] == 0)

    ref, bad, _, label = _twins(clean, soft, "ft_lag")
    fz_ref, fz_bad = ref.observations["force_torque"].data[:, 2], bad.observations["force_torque"].data[:, 2]
    errs = [np.abs(fz_bad[k:] - fz_ref[: len(fz_ref) - k]).mean() for k in range(120)]
    assert abs(int(np.argmin(errs)) - label["soft"]["ft_lag"]["lag_ms"]) <= 2  # 1 kHz: samples = ms

    ref, bad, c_label, label = _twins(clean, soft, "extrinsic_drift")
    np.testing.assert_array_equal(bad.observations["joint_positions"].data, ref.observations["joint_positions"].data)
    cal = _calib(clean[0], c_label)

    def centroids(ep: RawEpisode) -> np.ndarray:
        mask = _in_range(ep.observations["rgb_primary"].data, cal)  # (F, H, W)
        v, u = np.mgrid[0 : mask.shape[1], 0 : mask.shape[2]]
        n = np.maximum(mask.sum(axis=(1, 2)), 1)
        return np.stack([(mask * u).sum(axis=(1, 2)) / n, (mask * v).sum(axis=(1, 2)) / n], 1), mask.any(axis=(1, 2))

    (c_ref, seen_ref), (c_bad, seen_bad) = centroids(ref), centroids(bad)
    both = seen_ref & seen_bad
    shift = np.median(np.linalg.norm(c_bad[both] - c_ref[both], axis=1))
    assert shift > 1.0 and label["soft"]["extrinsic_drift"]["workspace_view_angle_deg"] >= 2.0
    assert shift == pytest.approx(label["soft"]["extrinsic_drift"]["workspace_shift_px"], rel=0.6)


def test_camera_clock_fault_shifts_only_the_rgbd_device_clock(clean, soft) -> None:
    ref, bad, _, label = _twins(clean, soft, "camera_clock")
    for key in ("rgb_primary", "depth_primary"):
        np.testing.assert_array_equal(
            bad.observations[key].device_timestamps_ns - ref.observations[key].device_timestamps_ns, 80_000_000
        )
        np.testing.assert_array_equal(bad.observations[key].timestamps_ns, ref.observations[key].timestamps_ns)
    np.testing.assert_array_equal(bad.observations["joint_positions"].data, ref.observations["joint_positions"].data)
    assert label["soft"]["camera_clock"]["future_check"] == "causality"
