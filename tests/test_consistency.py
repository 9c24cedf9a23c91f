"""Consistency checks composed over an episode's cameras and sensors, on the reference rig and simulated faults."""

from __future__ import annotations

from pathlib import Path

import pytest

from tasks.offline import check_consistency, prepare, soft_fault_checks
from tasks.simulate import SOFT_FAULTS


def _checks(path: Path, calib_root: Path):
    return check_consistency(prepare(path, calib_root)).checks  # the shipped defaults


def test_reference_rig_is_consistent(reference_rig: Path):
    for path in sorted((reference_rig / "raw").glob("*/*.h5")):
        checks = _checks(path, reference_rig / "calib")
        expected = {
            "force_contact_lag",
            "camera_action_lag.rgb_primary",
            "ee_projection.rgb_primary",
            "joint_offset.rgb_primary",
            "depth_fk.depth_primary",
            "joint_ee_velocity.depth_primary",
        }
        assert expected <= set(checks), path.name
        assert all(c.passed for c in checks.values()), (path.name, {k: c.value for k, c in checks.items()})
        assert all(checks[k].value is not None for k in expected), path.name  # every check measured something
        assert checks["ee_projection.rgb_primary"].value < 5.0  # px, on 256x256 (measured ~3.4)
        assert checks["depth_fk.depth_primary"].value < 0.02  # m (measured ~0.016)
        assert abs(checks["force_contact_lag"].value) < 0.015  # s (measured -12 and -1 ms)
        assert checks["joint_offset.rgb_primary"].value < 0.0012  # share of the diagonal (measured 0.10%)
        assert checks["joint_ee_velocity.depth_primary"].value < 0.1  # |gain - 1|


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> tuple[Path, dict]:
    from tasks.simulate import simulate

    root = tmp_path_factory.mktemp("sim")
    return root, simulate(root, episodes=3, seed=5, faults="depth_bias", image_size=64)


def test_clean_simulated_episode_passes_and_depth_bias_is_flagged(sim):
    root, labels = sim
    seen = set()
    for stem, truth in labels["episodes"].items():
        checks = _checks(next((root / "raw").rglob(f"{stem}.h5")), root / "calib")
        if "depth_primary" not in truth["streams"]:
            continue
        depth = checks["depth_fk.depth_primary"]
        if truth["faults"] == ["depth_bias"]:
            assert not depth.passed and depth.value > 0.02, depth
            seen.add("depth_bias")
        else:
            assert all(c.passed for c in checks.values()), {k: c.value for k, c in checks.items()}
            assert checks["ee_projection.rgb_primary"].value < 1.0 and depth.value < 0.01
            seen.add("clean")
    assert seen == {"depth_bias", "clean"}


@pytest.fixture(scope="module")
def soft_faults(tmp_path_factory) -> list[tuple[list[str], dict]]:
    """Two rounds of every soft fault at the simulator's default magnitudes and image size, plus clean ones."""
    from tasks.simulate import simulate

    out = []
    for seed in (21, 22):
        root = tmp_path_factory.mktemp(f"soft{seed}")
        labels = simulate(root, episodes=len(SOFT_FAULTS) + 2, seed=seed, faults=",".join(SOFT_FAULTS))
        for stem, truth in labels["episodes"].items():
            checks = soft_fault_checks(next((root / "raw").rglob(f"{stem}.h5")), root / "calib")
            out.append((truth["faults"], checks))
    return out


def test_every_soft_fault_is_flagged_by_its_check_and_clean_episodes_are_not(soft_faults):
    caught: dict[str, int] = {}
    for faults, checks in soft_faults:
        failed = sorted(k for k, c in checks.items() if not c.passed)
        if not faults:
            assert failed == [], {k: checks[k].value for k in failed}
            caught["clean"] = caught.get("clean", 0) + 1
            continue
        (fault,) = faults
        named = SOFT_FAULTS[fault]
        assert any(k.split(".")[0] == named for k in failed), (fault, {k: c.value for k, c in checks.items()})
        caught[fault] = caught.get(fault, 0) + 1
    assert caught == {**{f: 2 for f in SOFT_FAULTS}, "clean": 4}


def test_check_values_on_faults_are_the_injected_sizes(soft_faults):
    for faults, checks in soft_faults:
        if faults == ["ft_lag"]:  # 60 ms injected; the fingers stop ~5 ms after first touch
            assert 0.050 < checks["force_contact_lag"].value < 0.062
        elif faults == ["joint_offset"]:
            assert checks["joint_offset.rgb_primary"].value > 0.0014
        elif not faults:
            assert abs(checks["force_contact_lag"].value) < 0.01


def test_image_motion_is_per_second_and_image_speed_tracks_pixels():
    import numpy as np

    from tasks.consistency import image_motion, image_speed

    t = np.array([0, 100, 300], dtype=np.int64) * 1_000_000  # a dropped frame between the 2nd and 3rd
    frames = np.zeros((3, 4, 4, 3), dtype=np.uint8)
    frames[1] += 10
    frames[2] += 30  # +10 grey levels per 100 ms throughout
    mid, motion = image_motion(frames, t)
    np.testing.assert_array_equal(mid, [50_000_000, 200_000_000])
    np.testing.assert_allclose(motion, [100.0, 100.0])  # grey levels per second, the gap does not double it
    mid, motion = image_motion(np.concatenate([frames[:1], frames]), t, rows=np.array([1, 2, 3]))
    np.testing.assert_allclose(motion, [100.0, 100.0])
    uv = np.array([[0.0, 0.0], [3.0, 4.0], [np.nan, np.nan]])
    mid, speed = image_speed(uv, t)
    assert speed[0] == pytest.approx(50.0) and np.isnan(speed[1])


def test_image_motion_made_a_few_frames_at_a_time_is_the_whole_stacks():
    """MOTION_FRAMES frames are turned grey at a time: every pair's value as over the whole stack at once."""
    import numpy as np

    from tasks.consistency import MOTION_FRAMES, image_motion
    from tasks.vocab import NS_PER_S

    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, (3 * MOTION_FRAMES + 5, 24, 32, 3), dtype=np.uint8)
    rows = np.sort(rng.choice(frames.shape[0], 2 * MOTION_FRAMES + 9, replace=False))
    t = np.cumsum(rng.integers(30, 40, rows.shape[0])) * 1_000_000
    grey = frames[rows].astype(np.float32).mean(axis=3)  # the stack at once, as before
    whole = np.abs(np.diff(grey, axis=0)).mean(axis=(1, 2)) / (np.diff(t).astype(np.float64) / NS_PER_S)
    mid, motion = image_motion(frames, t, rows)
    np.testing.assert_array_equal(motion, whole)
    assert motion.dtype == np.float64 and mid.shape == (rows.shape[0] - 1,)
