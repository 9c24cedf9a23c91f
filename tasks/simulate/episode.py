"""One simulated episode: scene, motion, sensor clocks, renders, faults -> a contract RawEpisode.

Randomness is split into independent child generators (scene, motion, robot clock, FT,
cameras, language, fault) of ``SeedSequence(seed, spawn_key=(1, index))``, so an episode's
content depends only on the seed and its index (not on how many episodes the run has),
and a fault perturbs an episode without reshuffling anything else in it.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np

from tasks.calibration import Calibration
from tasks.episode import RawEpisode, Stream
from tasks.kinematics import RobotModel
from tasks.simulate import faults as faultlib
from tasks.simulate import language, streams, world
from tasks.simulate.rigs import RigSpec
from tasks.simulate.trajectory import Plan, plan_episode
from tasks.vocab import NS_PER_S

EPISODE_KEY = 1


@dataclass(frozen=True)
class EpisodeJob:
    """Everything the run decides about an episode before it is generated."""

    index: int
    seed: int
    rig: RigSpec
    calib: Calibration
    episode_id: str
    session_id: str
    recorded_at: datetime
    operator_id: str
    has_wrist: bool
    fault: str | None
    image_size: int
    control_hz: int


@dataclass(frozen=True)
class EpisodeResult:
    """A generated episode, its annotations, and its truth for ``labels.json``."""

    episode: RawEpisode
    narrations: list[dict[str, Any]]
    captions: list[dict[str, Any]]
    label: dict[str, Any]


def _rngs(seed: int, index: int) -> dict[str, np.random.Generator]:
    names = ("scene", "motion", "robot", "ft", "camera", "language", "fault")
    children = np.random.SeedSequence(seed, spawn_key=(EPISODE_KEY, index)).spawn(len(names))
    return {n: np.random.default_rng(c) for n, c in zip(names, children, strict=True)}


def _iso(dt: datetime) -> str:
    return dt.strftime("%Y-%m-%dT%H:%M:%SZ")


def build_episode(job: EpisodeJob, robot: RobotModel, q_home: np.ndarray) -> EpisodeResult:
    """Generate one episode (in memory); the caller writes it."""
    r = _rngs(job.seed, job.index)
    scene = world.sample_scene(r["scene"])
    pre = faultlib.pre_params(job.fault, r["fault"], np.asarray(job.calib.cameras["rgb_primary"].T_base_camera))
    plan = plan_episode(
        robot,
        r["motion"],
        q_home,
        scene.start_xy,
        scene.start_yaw,
        scene.object_size,
        scene.place_xy,
        scene.place_yaw,
        scene.place_z,
        max(scene.duration_s, pre.get("min_duration_s", 0.0)),
    )
    rec_ns = int(job.recorded_at.timestamp()) * NS_PER_S
    t0 = rec_ns + int(r["robot"].integers(2_000_000, 40_000_000))
    dur_ns = int(round(plan.duration * NS_PER_S))
    obs = streams.robot_streams(r["robot"], plan, t0, dur_ns)
    obs["force_torque"], ft_clean = streams.ft_stream(
        r["ft"], robot, plan, scene.object_mass, job.calib.force_torque, t0, dur_ns, pre.get("ft_lag_s", 0.0)
    )
    obs.update(
        streams.camera_streams(
            r["camera"],
            robot,
            plan,
            scene,
            job.rig,
            job.calib,
            job.has_wrist,
            t0,
            dur_ns,
            pre.get("camera_delta"),
        )
    )
    obs = {k: obs[k] for k in sorted(obs)}
    actions = streams.action_streams(r["robot"], plan, t0, dur_ns, job.control_hz)
    template_id, sentence = language.instruction(r["language"], scene.slots)
    meta = {
        "episode_id": job.episode_id,
        "task_id": "pick_place_block",
        "robot": "panda",
        "rig_id": job.rig.rig_id,
        "operator_id": job.operator_id,
        "success": scene.success,
        "recorded_at": _iso(job.recorded_at),
        "template_id": template_id,
        "slots": dict(scene.slots),
        "task_variant": "cube_to_pad" if language.OBJECTS[scene.slots["object"]][1] else "block_to_pad",
        "session_id": job.session_id,
        "is_health_check": False,
        "generator": "databuild-sim/1",
        "sim": True,
    }
    offset_s = (t0 - rec_ns) / NS_PER_S
    phases = {k: (round(a + offset_s, 4), round(b + offset_s, 4)) for k, (a, b) in plan.phases.items()}
    detail: dict[str, Any] = {}
    if job.fault is not None:
        ctx = {"t0_ns": t0, "phases": plan.phases, "ft_range": job.calib.force_torque.range}
        detail = {**pre.get("label", {}), **faultlib.apply_fault(job.fault, obs, meta, r["fault"], ctx)}
        if "camera_delta" in pre:
            cam = job.calib.cameras["rgb_primary"]
            detail["workspace_shift_px"] = round(
                faultlib.reprojection_shift_px(np.asarray(cam.K), np.asarray(cam.T_base_camera), pre["camera_delta"]),
                2,
            )
    episode = RawEpisode(
        episode_id=job.episode_id,
        source="",
        metadata=meta,
        language_instruction=sentence,
        observations=obs,
        actions=actions,
    )
    label = _label(job, scene, plan, phases, obs, detail, t0)
    label["events_ns"] = event_truth(plan, ft_clean, t0)
    label["episode_id"] = meta["episode_id"]  # what the file claims (differs from the file stem for bad_id)
    return EpisodeResult(
        episode=episode,
        narrations=language.narrations(r["language"], phases, scene.slots),
        captions=language.captions(r["language"], phases, offset_s + plan.duration, scene.slots, scene.success),
        label=label,
    )


CONTACT_ON_N, CONTACT_OFF_N = 2.0, 1.5  # the pipeline's default contact hysteresis (conf features.contact_*)
AMBIGUOUS_N = 0.25  # FT noise, hum and drift reach about this far
CONTACT_MIN_S = 0.05  # minimum duration of a contact, and of a gap between two (shorter gaps merge)


def event_truth(plan: Plan, ft_clean: np.ndarray, t0: int) -> dict[str, Any]:
    """Ground-truth event times in host ns: finger contact, release, and force-contact intervals.

    Contact intervals come from the noise-free force magnitude with the pipeline's default
    hysteresis (in above ``CONTACT_ON_N``, out below ``CONTACT_OFF_N``), kept when at least
    ``CONTACT_MIN_S`` long after merging gaps shorter than that: the physical events the
    detector should find in the noisy stream.
    """
    force = np.linalg.norm(ft_clean[:, :3], axis=1)  # (N,) on the 1 kHz plan grid
    ns = t0 + np.round(plan.t * NS_PER_S).astype(np.int64)  # (N,)
    intervals, start = [], None
    for i, f in enumerate(force):  # a plain loop: independent of the pipeline's vectorised detector
        if start is None and f > CONTACT_ON_N:
            start = i
        elif start is not None and f < CONTACT_OFF_N:
            intervals.append((start, i))
            start = None
    if start is not None:
        intervals.append((start, len(force) - 1))
    merged: list[tuple[int, int]] = []
    for a, b in intervals:
        if merged and plan.t[a] - plan.t[merged[-1][1]] < CONTACT_MIN_S:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    intervals = merged
    # where the clean force sits within sensor noise of a threshold, noisy data may go either way
    near = (np.abs(force - CONTACT_ON_N) < AMBIGUOUS_N) | (np.abs(force - CONTACT_OFF_N) < AMBIGUOUS_N)  # (N,)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], near.astype(np.int8), [0]])))
    ambiguous = [[int(ns[a]), int(ns[min(b, len(ns) - 1)])] for a, b in zip(edges[::2], edges[1::2], strict=True)]
    return {
        "contact_ambiguous": ambiguous,
        "grasp": [int(ns[plan.grasp_index])],
        "release": [int(ns[plan.release_index])],
        "contact": [[int(ns[a]), int(ns[b])] for a, b in intervals if plan.t[b] - plan.t[a] >= CONTACT_MIN_S],
        "contact_hysteresis_n": [CONTACT_ON_N, CONTACT_OFF_N],
    }


def _label(
    job: EpisodeJob,
    scene: world.SceneSpec,
    plan: Plan,
    phases: dict[str, tuple[float, float]],
    obs: dict[str, Stream],
    detail: dict[str, Any],
    t0: int,
) -> dict[str, Any]:
    fault = job.fault
    hard = fault in faultlib.HARD_FAULTS
    soft: dict[str, Any] = {}
    if fault in faultlib.SOFT_FAULTS:
        soft[fault] = {**detail, "future_check": faultlib.SOFT_FAULTS[fault]}
    grasp = plan.q[plan.grasp_index]
    return {
        "rig_id": job.rig.rig_id,
        "session_id": job.session_id,
        "episode_id": job.episode_id,
        "calibration_id": job.calib.calibration_id,
        "recorded_at": _iso(job.recorded_at),
        "t0_ns": int(t0),
        "faults": [fault] if fault else [],
        "expected_status": "rejected" if hard else "ok",
        "expected_check": faultlib.HARD_FAULTS[fault] if hard else None,
        "fault_detail": detail if hard else {},
        "soft": soft,
        "success": scene.success,
        "duration_s": round(plan.duration, 3),
        "streams": sorted(obs),
        "has_wrist": "rgb_wrist" in obs,
        "slots": dict(scene.slots),
        "object": {
            "size_m": [round(float(v), 4) for v in scene.object_size],
            "mass_kg": round(scene.object_mass, 3),
            "start_xy": [round(float(v), 4) for v in scene.start_xy],
            "place_xy": [round(float(v), 4) for v in scene.place_xy],
        },
        "target": {"xy": [round(float(v), 4) for v in scene.pad_xy], "half_m": round(scene.pad_half, 4)},
        "phases_s": {k: [a, b] for k, (a, b) in phases.items()},
        "q_grasp": [round(float(v), 6) for v in grasp],
    }
