"""The kinematics stage as one pure function: FK state, both action spaces, derived features.

Composes ``tasks.actions`` (state and actions), ``tasks.kinematics`` (FK, disagreement with
a recorded ee_pose) and ``tasks.features`` (velocities, grasp, contact, curation metrics).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tasks import actions as actions_mod
from tasks import features as feat
from tasks import kinematics as kin_mod
from tasks.config import FeaturesConfig, KinematicsConfig
from tasks.episode import AlignedEpisode
from tasks.kinematics import RobotModel

STAGE_VERSION = 1000 * kin_mod.STAGE_VERSION + 100 * actions_mod.STAGE_VERSION + feat.STAGE_VERSION
RECORDED_EE = "ee_pose"  # a rig's own end-effector pose stream, when it records one


@dataclass(frozen=True)
class Derived:
    """Arrays by processed-file group (``kinematics``, ``features``) plus a JSON summary."""

    groups: dict[str, dict[str, np.ndarray]]
    info: dict[str, Any]


def _summary(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "max": float(np.max(x))} if x.size else {"median": 0.0, "max": 0.0}


def derive(
    aligned: AlignedEpisode,
    robot: RobotModel,
    *,
    kin: KinematicsConfig,
    features: FeaturesConfig,
    max_gripper_width: float,
) -> Derived:
    """Everything the kinematics stage adds to a processed episode."""
    dt = 1.0 / aligned.control_hz
    sg = {"window": features.savgol_window, "order": features.savgol_order}
    state, used = actions_mod.state_and_actions(
        aligned, robot, max_gripper_width=max_gripper_width, source=kin.action_source, polarity=kin.gripper_polarity
    )
    ee = state["ee_pose"]  # (T, 7)
    kinematics = dict(state)
    info: dict[str, Any] = {"sources": used}
    if RECORDED_EE in aligned.observations:
        pos, ang = kin_mod.pose_disagreement(ee, aligned.observations[RECORDED_EE].data)
        kinematics["fk_vs_recorded_position_m"] = pos
        kinematics["fk_vs_recorded_angle_rad"] = ang
        info["fk_vs_recorded"] = {"position_m": _summary(pos), "angle_rad": _summary(ang)}

    lin, ang_vel = feat.ee_velocity(ee, dt, **sg)  # (T, 3), (T, 3)
    out: dict[str, np.ndarray] = {"ee_linear_velocity": lin, "ee_angular_velocity": ang_vel}
    if "joint_velocities" not in aligned.observations:
        out["joint_velocities"] = feat.joint_velocities(aligned.observations["joint_positions"].data, dt, **sg)
    width = aligned.native["gripper_width"]
    grasps = feat.grasp_events_native(
        width.timestamps_ns,
        width.data[:, 0],
        aligned.timestamps_ns,
        max_width=max_gripper_width,
        close_fraction=features.grasp_close_fraction,
        open_fraction=features.grasp_open_fraction,
        min_travel_m=features.grasp_min_travel_m,
    )
    out.update(
        grasp_closed=grasps.closed,
        grasp_close_steps=grasps.close_steps,
        grasp_open_steps=grasps.open_steps,
        grasp_close_ns=grasps.close_ns,
        grasp_open_ns=grasps.open_ns,
    )
    force_norm = None
    ft = aligned.native.get("force_torque")
    if ft is not None:
        contact = feat.contact_events(
            ft.timestamps_ns,
            ft.data,
            aligned.timestamps_ns,
            on_n=features.contact_on_n,
            off_n=features.contact_off_n,
            min_duration_s=features.contact_min_duration_s,
            min_gap_s=features.contact_min_gap_s,
        )
        force_norm = contact.force_norm
        out.update(
            contact=contact.contact,
            contact_intervals_ns=contact.intervals_ns,
            contact_intervals_steps=contact.intervals_steps,
        )
        info["contact_intervals"] = int(contact.intervals_ns.shape[0])
    quality = feat.quality_metrics(
        ee,
        dt,
        linear_velocity=lin,
        angular_velocity=ang_vel,
        grasps=grasps,
        force_norm=force_norm,
        idle_speed_mps=features.idle_speed_mps,
        idle_angular_radps=features.idle_angular_radps,
        **sg,
    )
    info["quality"] = quality.to_json()
    info["grasp_close_steps"] = grasps.close_steps.tolist()
    info["grasp_open_steps"] = grasps.open_steps.tolist()
    return Derived(groups={"kinematics": kinematics, "features": out}, info=info)
