"""``simulate()``: a raw root, a calibration root and the truth (``labels.json``) for a run.

Layout written under ``out``::

    raw/<session_id>/<episode_id>.h5
    raw/annotations/narrations/<episode_id>.jsonl
    raw/annotations/captions/<episode_id>.jsonl
    calib/<rig_id>/<calibration_id>.yaml
    labels.json

Episodes go round-robin over the rigs; each rig records two episodes per session and one
session per day, so ids, sessions and days are a pure function of the episode index.

``labels.json`` (the truth; keys sorted)::

    {"format": "sim-labels/1", "seed": int, "params": {...}, "rigs": {rig_id: {...}},
     "episodes": {<file stem>: {
         "rig_id", "session_id", "episode_id" (what the metadata says), "calibration_id",
         "recorded_at", "t0_ns", "faults": [name] or [],
         "expected_status": "ok" | "rejected", "expected_check": check name or null,
         "fault_detail": {...hard-fault magnitudes...}, "soft": {name: {...magnitudes, "future_check"}},
         "success", "duration_s", "streams", "has_wrist", "slots", "object", "target",
         "phases_s": {phase: [start_s, end_s]} (seconds from recorded_at), "q_grasp", "files"}}}
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np

from tasks.atomic import write_bytes_atomic, write_json_atomic
from tasks.config import load_yaml
from tasks.kinematics import load_robot
from tasks.paths import CONF_ROOT
from tasks.raw_format import write_raw_episode
from tasks.simulate import faults as faultlib
from tasks.simulate.episode import EpisodeJob, build_episode
from tasks.simulate.rigs import ARM_JOINTS, EE_FRAME, FIRST_DAY, RIGS, URDF, write_calibration

SCHEDULE_KEY = 2
EPISODES_PER_SESSION = 2
LABELS_FORMAT = "sim-labels/1"


def _jsonl(rows: list[dict[str, Any]]) -> bytes:
    return "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode("utf-8")


def _schedule(
    seed: int, episodes: int, calibs: dict[str, Any], faults: dict[int, str], image_size: int, control_hz: int
) -> list[EpisodeJob]:
    jobs = []
    for k in range(episodes):
        rig = RIGS[k % len(RIGS)]
        j = k // len(RIGS)  # this rig's j-th episode
        day = j // EPISODES_PER_SESSION
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SCHEDULE_KEY, k)))
        date = FIRST_DAY + timedelta(days=day)
        at = date + timedelta(
            hours=rig.start_hour,
            minutes=12 * (j % EPISODES_PER_SESSION) + int(rng.integers(0, 8)),
            seconds=int(rng.integers(0, 60)),
        )
        jobs.append(
            EpisodeJob(
                index=k,
                seed=seed,
                rig=rig,
                calib=calibs[rig.rig_id],
                episode_id=f"sim-e{k:04d}",
                session_id=f"sess-{date:%Y%m%d}-{rig.letter}",
                recorded_at=at,
                operator_id=rig.operators[day % len(rig.operators)],
                # The wrist camera is plugged in on alternate days, so some episodes lack it.
                has_wrist=rig.wrist is not None and day % 2 == rig.wrist_day_parity,
                fault=faults.get(k),
                image_size=image_size,
                control_hz=control_hz,
            )
        )
    return jobs


def _remove_stale(out: Path) -> None:
    """Delete the episode and annotation files a previous run listed (never anything else)."""
    old = out / "labels.json"
    if not old.is_file():
        return
    try:
        entries = json.loads(old.read_text(encoding="utf-8")).get("episodes", {})
    except (OSError, ValueError, AttributeError):
        return
    for label in entries.values():
        for rel in label.get("files", []) if isinstance(label, dict) else []:
            path = (out / rel).resolve()
            if path.is_file() and (out / "raw").resolve() in path.parents:
                path.unlink()
                if not any(path.parent.iterdir()):
                    path.parent.rmdir()  # a session folder nothing else lives in


def simulate(
    out: Path,
    *,
    episodes: int,
    seed: int,
    faults: str | Sequence[str] = "none",
    image_size: int = 96,
    control_hz: int = 10,
) -> dict[str, Any]:
    """Write a simulated raw root, calibration root and ``labels.json`` under ``out``.

    Args:
        out: output folder (created).
        episodes: number of episodes (at least the number of faults).
        seed: everything written is a pure function of the arguments.
        faults: ``"none"``, ``"all"``, comma-separated names or a list (see ``FAULTS``).
        image_size: side of rgb_primary/depth_primary in pixels (the wrist camera is half).
        control_hz: rate of the commanded actions.

    Returns:
        The labels (the same object as ``labels.json``).

    Raises:
        ValueError: unknown fault names, more faults than episodes, bad sizes.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if image_size < 16:
        raise ValueError(f"image_size must be >= 16, got {image_size}")
    if control_hz < 1:
        raise ValueError(f"control_hz must be >= 1, got {control_hz}")
    names = faultlib.parse_faults(faults)
    assignment = faultlib.assign_faults(names, [RIGS[k % len(RIGS)].has_depth for k in range(episodes)])
    out = Path(out)
    raw, calib_root = out / "raw", out / "calib"
    calib_files = {rig.rig_id: write_calibration(calib_root, rig, image_size) for rig in RIGS}
    robot = load_robot(CONF_ROOT / URDF, EE_FRAME, ARM_JOINTS)
    q_home = np.asarray(load_yaml(CONF_ROOT / "robots" / "panda" / "robot.yaml")["home"], dtype=np.float64)
    jobs = _schedule(seed, episodes, {k: v.calib for k, v in calib_files.items()}, assignment, image_size, control_hz)
    _remove_stale(out)
    labels: dict[str, Any] = {
        "format": LABELS_FORMAT,
        "seed": int(seed),
        "params": {
            "episodes": episodes,
            "faults": list(names),
            "image_size": image_size,
            "control_hz": control_hz,
        },
        "rigs": {
            rig.rig_id: {
                "calibration": str(calib_files[rig.rig_id].path.relative_to(out)),
                "has_depth": rig.has_depth,
                "wrist_camera": rig.wrist is not None,
                "rgb_primary": {
                    "encoding": rig.primary.encoding.value,
                    "color_order": rig.primary.color_order.value,
                    "device_clock": rig.primary.device_clock,
                },
            }
            for rig in RIGS
        },
        "episodes": {},
    }
    for job in jobs:
        result = build_episode(job, robot, q_home)
        path = raw / job.session_id / f"{job.episode_id}.h5"
        write_raw_episode(path, result.episode)
        label = result.label
        if job.fault == "truncated_file":
            label["fault_detail"] = faultlib.truncate(path)
        narr = raw / "annotations" / "narrations" / f"{job.episode_id}.jsonl"
        caps = raw / "annotations" / "captions" / f"{job.episode_id}.jsonl"
        write_bytes_atomic(narr, _jsonl(result.narrations))
        write_bytes_atomic(caps, _jsonl(result.captions))
        label["files"] = [str(p.relative_to(out)) for p in (path, narr, caps)]
        labels["episodes"][job.episode_id] = label
    labels = json.loads(json.dumps(labels, sort_keys=True))  # exactly what the file holds
    write_json_atomic(out / "labels.json", labels)
    return labels
