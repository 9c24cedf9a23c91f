"""Injected defects: which exist, which episode gets which, and how each one is applied.

Hard faults must make the build reject the episode under the named check. Soft faults
leave it buildable today; a later consistency check (named in the labels) should catch
them, and the labels carry the magnitude injected.

Assignment: faults are taken in ``FAULTS`` order (those needing a depth camera first) and
each goes on the last still-clean episode that can carry it, so the first episodes of a
run stay clean. More faults than episodes is an error.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks.episode import Stream
from tasks.vocab import Check

FAULTS: dict[str, str] = {
    "nan": "a run of NaN in joint_positions (encoder driver glitch)",
    "black_frames": "10 or more consecutive all-black rgb_primary frames (exposure failure)",
    "ft_saturation": "a collision while lowering: 2% or more of force-torque samples clipped at the range",
    "missing_stream": "the gripper_width stream was not recorded",
    "truncated_file": "the episode file is cut to half its bytes (interrupted copy)",
    "timestamp_gap": "a hole of more than 1 s in joint_positions/joint_velocities (logger stall)",
    "bad_id": "metadata episode_id breaks the id pattern; the file name is valid",
    "extrinsic_drift": "camera bumped: rgb_primary/depth rendered from a pose a few cm and degrees off",
    "ft_lag": "force-torque samples lag the true events by 60 ms",
    "depth_bias": "depth_primary reads 3 cm too far",
    "joint_offset": "a 0.05 rad encoder offset on one joint of the recorded joint_positions",
    "camera_clock": "the RGB-D camera's device clock was reset after calibration: its stamps map 80 ms late",
}
#: Hard fault -> the report check expected to reject it.
HARD_FAULTS: dict[str, str] = {
    "nan": Check.FINITE.value,
    "black_frames": Check.BLACK_FRAMES.value,
    "ft_saturation": Check.FT_SATURATION.value,
    "missing_stream": Check.REQUIRED_MODALITIES.value,
    "truncated_file": Check.READABLE.value,
    "timestamp_gap": Check.LONGEST_GAP.value,
    "bad_id": Check.EPISODE_ID.value,
}
#: Soft fault -> the check that should flag it (consistency checks, and validation's causality).
SOFT_FAULTS: dict[str, str] = {
    "extrinsic_drift": Check.EE_PROJECTION.value,
    "ft_lag": Check.FORCE_CONTACT_LAG.value,
    "depth_bias": Check.DEPTH_FK.value,
    "joint_offset": Check.JOINT_OFFSET.value,
    "camera_clock": Check.CAUSALITY.value,
}
#: Faults that need an RGB-D rig (depth, and an rgb_primary with a device clock: rig-a and rig-b).
NEEDS_DEPTH = ("depth_bias", "camera_clock")
BAD_ID = "../../etc/bad id"
WORKSPACE_POINT = (0.5, 0.0, 0.05)  # where drift is measured: the middle of the pick-and-place area


def parse_faults(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"none"``, ``"all"``, ``"a,b"`` or a list -> fault names in ``FAULTS`` order.

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s).strip() for s in spec]
    names = [n for n in names if n and n != "none"]
    if "all" in names:
        return tuple(FAULTS)
    unknown = sorted(set(names) - set(FAULTS))
    if unknown:
        raise ValueError(f"unknown fault(s) {unknown}; known: none, all, {', '.join(FAULTS)}")
    return tuple(n for n in FAULTS if n in names)


def assign_faults(names: Sequence[str], has_depth: Sequence[bool]) -> dict[int, str]:
    """Episode index -> fault, one fault per episode, from the end of the run."""
    if len(names) > len(has_depth):
        raise ValueError(f"{len(names)} faults need at least {len(names)} episodes, got {len(has_depth)}")
    order = sorted(names, key=lambda n: n not in NEEDS_DEPTH)  # constrained ones pick first
    free = list(range(len(has_depth)))[::-1]
    out: dict[int, str] = {}
    for name in order:
        pick = next((i for i in free if has_depth[i] or name not in NEEDS_DEPTH), None)
        if pick is None:
            raise ValueError(f"fault '{name}' needs an episode from a rig with a depth camera; add episodes")
        free.remove(pick)
        out[pick] = name
    return dict(sorted(out.items()))


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def pre_params(name: str | None, rng: np.random.Generator, T_base_cam: np.ndarray | None = None) -> dict[str, Any]:
    """What a fault changes before the episode is generated (camera pose, FT lag, length).

    ``T_base_cam`` (4, 4) is the calibrated pose of rgb_primary (needed by extrinsic_drift).
    """
    if name == "extrinsic_drift":
        if T_base_cam is None:
            raise ValueError("extrinsic_drift needs the calibrated camera pose")
        # A bump that visibly moves the image: translation and rotation must not cancel out.
        while True:
            shift = rng.normal(size=3)
            shift *= rng.uniform(0.02, 0.04) / np.linalg.norm(shift)
            angle = np.radians(rng.uniform(2.0, 3.5))
            delta = np.eye(4)  # (4, 4) true camera pose in the calibrated camera frame
            delta[:3, :3], delta[:3, 3] = _rotation(rng.normal(size=3), angle), shift
            seen = view_angle_deg(T_base_cam, delta)
            if seen >= 2.0:
                break
        label = {
            "camera": "rgb_primary",
            "translation_m": round(float(np.linalg.norm(shift)), 4),
            "rotation_deg": round(float(np.degrees(angle)), 3),
            "workspace_view_angle_deg": round(seen, 3),
        }
        return {"camera_delta": delta, "label": label}
    if name == "ft_lag":
        return {"ft_lag_s": 0.06, "label": {"stream": "force_torque", "lag_ms": 60.0}}
    if name == "timestamp_gap":
        # A long enough episode keeps the hole well under the 20% drop limit: only the gap fails.
        return {"min_duration_s": 7.5}
    return {}


def view_angle_deg(
    T_base_cam: np.ndarray, delta: np.ndarray, point: tuple[float, float, float] = WORKSPACE_POINT
) -> float:
    """Angle between the rays to a workspace point from the calibrated and the bumped camera."""
    rays = []
    for T in (T_base_cam, T_base_cam @ delta):
        Tcb = np.linalg.inv(T)
        pc = Tcb[:3, :3] @ np.asarray(point) + Tcb[:3, 3]
        rays.append(pc / np.linalg.norm(pc))
    return float(np.degrees(np.arccos(np.clip(rays[0] @ rays[1], -1.0, 1.0))))


def reprojection_shift_px(
    K: np.ndarray,
    T_base_cam: np.ndarray,
    delta: np.ndarray,
    point: tuple[float, float, float] = WORKSPACE_POINT,
) -> float:
    """How far a workspace point moves in the image when the camera is off by ``delta``, pixels."""
    out = []
    for T in (T_base_cam, T_base_cam @ delta):
        Tcb = np.linalg.inv(T)
        pc = Tcb[:3, :3] @ np.asarray(point) + Tcb[:3, 3]
        out.append((K @ (pc / pc[2]))[:2])
    return float(np.linalg.norm(out[0] - out[1]))


def _replace(streams: dict[str, Stream], name: str, **changes: Any) -> None:
    streams[name] = dataclasses.replace(streams[name], **changes)


def apply_fault(
    name: str, obs: dict[str, Stream], meta: dict[str, Any], rng: np.random.Generator, ctx: dict[str, Any]
) -> dict[str, Any]:
    """Inject ``name`` into the episode's observation streams / metadata, in place.

    ``ctx`` carries what some faults need: ``t0_ns``, ``phases`` (s from t0), ``ft_range``.

    Returns:
        The injected magnitudes for the labels.
    """
    if name == "nan":
        data = obs["joint_positions"].data.copy()
        n = int(rng.integers(15, 40))
        i0 = int(rng.integers(int(0.3 * len(data)), int(0.7 * len(data))))
        data[i0 : i0 + n] = np.nan
        _replace(obs, "joint_positions", data=data)
        return {"stream": "joint_positions", "first_sample": i0, "samples": n}
    if name == "black_frames":
        data = obs["rgb_primary"].data.copy()
        n = int(rng.integers(12, 21))
        k0 = int(rng.integers(int(0.25 * len(data)), int(0.6 * len(data))))
        data[k0 : k0 + n] = 0
        _replace(obs, "rgb_primary", data=data)
        return {"stream": "rgb_primary", "first_frame": k0, "frames": n}
    if name == "ft_saturation":
        return _collide(obs, rng, ctx)
    if name == "missing_stream":
        del obs["gripper_width"]
        return {"missing": "gripper_width"}
    if name == "timestamp_gap":
        ts = obs["joint_positions"].timestamps_ns
        span = int(ts[-1] - ts[0])
        g0 = int(ts[0] + rng.uniform(0.35, 0.5) * span)
        g1 = g0 + int(rng.uniform(1.05, 1.2) * 1e9)
        for key in ("joint_positions", "joint_velocities"):
            s = obs[key]
            keep = (s.timestamps_ns < g0) | (s.timestamps_ns >= g1)
            _replace(obs, key, data=s.data[keep], timestamps_ns=s.timestamps_ns[keep])
        kept = obs["joint_positions"].timestamps_ns
        gap_s = round(float(np.diff(kept).max()) / 1e9, 4)
        # Camera frames inside the hole are far from any joint sample, so discrepancy fails too.
        return {"stream": "joint_positions", "gap_s": gap_s, "also_fails": [Check.DISCREPANCY.value]}
    if name == "bad_id":
        meta["episode_id"] = BAD_ID
        return {"metadata_episode_id": BAD_ID}
    if name == "depth_bias":
        s = obs["depth_primary"]
        bias_units = int(round(0.03 / float(s.attrs["depth_scale"])))
        data = np.where(s.data > 0, np.minimum(s.data.astype(np.int64) + bias_units, 65535), 0).astype(np.uint16)
        _replace(obs, "depth_primary", data=data)
        return {"bias_m": 0.03}
    if name == "camera_clock":
        for key in ("rgb_primary", "depth_primary"):
            s = obs[key]
            _replace(obs, key, device_timestamps_ns=s.device_timestamps_ns + 80_000_000)
        return {"streams": ["rgb_primary", "depth_primary"], "clock_error_ms": 80.0}
    if name == "joint_offset":
        joint = int(rng.choice([0, 1, 3]))
        data = obs["joint_positions"].data.copy()
        data[:, joint] += 0.05
        _replace(obs, "joint_positions", data=data)
        return {"joint": f"panda_joint{joint + 1}", "offset_rad": 0.05}
    return {}  # faults applied elsewhere (truncated_file after writing; extrinsic_drift, ft_lag before)


def _collide(obs: dict[str, Stream], rng: np.random.Generator, ctx: dict[str, Any]) -> dict[str, Any]:
    # The arm drives the object into the pad: fz goes far past the range for a good quarter second.
    s = obs["force_torque"]
    rng_lim = np.asarray(ctx["ft_range"])
    t = (s.timestamps_ns - ctx["t0_ns"]) / 1e9  # (N,)
    n_sat = max(int(0.03 * len(t)), 250)
    t_hit = ctx["phases"]["lower"][1] - 0.1
    i0 = int(np.searchsorted(t, t_hit))
    data = s.data.copy()
    ramp = np.clip(np.arange(n_sat + 40) / 20.0, 0, 1) * np.clip((n_sat + 40 - np.arange(n_sat + 40)) / 20.0, 0, 1)
    seg = slice(i0, min(i0 + n_sat + 40, len(t)))
    data[seg, 2] -= rng.uniform(1.6, 2.2) * rng_lim[2] * ramp[: seg.stop - seg.start]
    data = np.clip(data, -rng_lim, rng_lim)
    frac = float(np.mean((np.abs(data) >= rng_lim).any(axis=1)))
    _replace(obs, "force_torque", data=data)
    return {"stream": "force_torque", "saturated_fraction": round(frac, 4)}


def truncate(path: Path) -> dict[str, Any]:
    """Cut a written file to half its bytes, as an interrupted copy leaves it."""
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.truncate(size // 2)
    return {"bytes_before": size, "bytes_after": size // 2}
