"""The recorded streams of an episode: each sensor's clock, sampling of the truth, and attrs.

Host timestamps are receive times (ns since the Unix epoch, near ``recorded_at``); camera
streams on rigs with a device clock also carry the camera's own capture stamps, which map
to host time with the calibration's ``clock_offset_ns`` and land 5-40 ms before receipt.
"""

from __future__ import annotations

import numpy as np

from tasks.calibration import Calibration, ForceTorqueCalib
from tasks.episode import Stream
from tasks.kinematics import RobotModel
from tasks.simulate import sensors, world
from tasks.simulate.rigs import ARM_JOINTS, DEPTH_MAX_RANGE_M, DEPTH_SCALE, RigSpec
from tasks.simulate.scene import CameraView
from tasks.simulate.trajectory import DT, Plan, sample
from tasks.vocab import NS_PER_S, StreamKind

OBS, ACT = StreamKind.OBSERVATION, StreamKind.ACTION
FT_NAMES = ("fx", "fy", "fz", "tx", "ty", "tz")


def robot_streams(rng: np.random.Generator, plan: Plan, t0: int, dur_ns: int) -> dict[str, Stream]:
    """Joint positions / velocities and gripper width at 100 Hz, host-stamped on receipt."""
    ts = sensors.periodic_ns(rng, t0 + 300_000, t0 + dur_ns, 100.0, 350_000, 1_000_000)  # (N,)
    keep = sensors.drop_mask(rng, ts.shape[0], int(rng.integers(2, 6)), pair=bool(rng.random() < 0.4))
    ts = ts[keep][sensors.arrival_order(rng, int(keep.sum()), bool(rng.random() < 0.5), False)]
    s = (ts - t0) / NS_PER_S - 0.0003  # the state message is sampled just before it arrives
    q = sample(plan.t, plan.q, s) + rng.normal(0.0, 2e-5, (s.shape[0], 7))  # (N, 7)
    qd = sample(plan.t, plan.qd, s) + rng.normal(0.0, 2e-3, q.shape)  # (N, 7)
    ts_g = sensors.periodic_ns(rng, t0 + 550_000, t0 + dur_ns, 100.0, 350_000, 1_000_000)
    keep_g = sensors.drop_mask(rng, ts_g.shape[0], int(rng.integers(1, 4)))
    ts_g = ts_g[keep_g]
    w = sample(plan.t, plan.width[:, None], (ts_g - t0) / NS_PER_S) + rng.normal(0.0, 2e-5, (ts_g.shape[0], 1))
    joint = {"units": "rad", "frame": "joint", "rate_hz": 100.0, "names": list(ARM_JOINTS)}
    return {
        "joint_positions": Stream("joint_positions", OBS, q, ts, attrs=joint),
        "joint_velocities": Stream("joint_velocities", OBS, qd, ts.copy(), attrs={**joint, "units": "rad/s"}),
        "gripper_width": Stream(
            "gripper_width",
            OBS,
            np.clip(w, 0.0, 0.0805),
            ts_g,
            attrs={"units": "m", "frame": "gripper", "rate_hz": 100.0},
        ),
    }


def ft_stream(
    rng: np.random.Generator,
    robot: RobotModel,
    plan: Plan,
    mass: float,
    ft: ForceTorqueCalib,
    t0: int,
    dur_ns: int,
    lag_s: float,
) -> tuple[Stream, np.ndarray]:
    """Force-torque at 1 kHz: raw (zero offset included), host-stamped; ``lag_s`` delays the events.

    Returns:
        The stream and the noise-free wrench on the plan's dense grid (N, 6), the contact truth.
    """
    sub = plan.q[::10]  # (M, 7) 100 Hz is plenty for the sensor's orientation and the load's motion
    T = robot.frame_poses(sub, "panda_link8")  # (M, 4, 4) flange = sensor
    p_tcp = robot.frame_poses(sub)[:, :3, 3]  # (M, 3)
    dense = sensors.ft_truth(plan, T, p_tcp, mass, rng)  # (N, 6)
    ts = sensors.periodic_ns(
        rng, t0 + 600_000, t0 + dur_ns + int(rng.integers(0, 30_000_000)), 1000.0, 200_000, 450_000
    )
    keep = sensors.drop_mask(rng, ts.shape[0], int(rng.integers(3, 12)), pair=True)
    ts = ts[keep][sensors.arrival_order(rng, int(keep.sum()), bool(rng.random() < 0.3), bool(rng.random() < 0.5))]
    s = (ts - t0) / NS_PER_S - 0.0002
    raw = sensors.ft_measure(rng, sample(plan.t, dense, s - lag_s), s, np.asarray(ft.zero_offset), np.asarray(ft.range))
    stream = Stream(
        "force_torque",
        OBS,
        raw,
        ts,
        attrs={
            "units": "N,N,N,N*m,N*m,N*m",
            "frame": "ft_sensor",
            "rate_hz": 1000.0,
            "names": list(FT_NAMES),
        },
    )
    return stream, dense


def _latency(rng: np.random.Generator, n: int, lo_ms: float, hi_ms: float, steady: bool = False) -> np.ndarray:
    """Receive minus capture per frame: a per-episode base plus one-sided transfer jitter, (n,) ns."""
    base = rng.uniform(lo_ms, hi_ms) * 1e6
    sd, cap = (1.0e6, 3.0e6) if steady else (2.5e6, 10.0e6)
    return np.round(base + np.minimum(np.abs(rng.normal(0.0, sd, n)), cap)).astype(np.int64)


def camera_streams(
    rng: np.random.Generator,
    robot: RobotModel,
    plan: Plan,
    scene: world.SceneSpec,
    rig: RigSpec,
    calib: Calibration,
    has_wrist: bool,
    t0: int,
    dur_ns: int,
    delta: np.ndarray | None,
) -> dict[str, Stream]:
    """rgb_primary (+ depth_primary, rgb_wrist): capture on the camera clock, rendered, finished.

    ``delta`` (4, 4), when given, is where the camera really is in its calibrated frame.
    """
    start = t0 + int(rng.uniform(0.10, 0.30) * NS_PER_S)  # cameras come up late
    stop = t0 + dur_ns - int(rng.uniform(0.05, 0.2) * NS_PER_S)  # and are stopped before the robot log
    capture = sensors.periodic_ns(rng, start, stop, 30.0, 60_000, 200_000)  # (F,) true host-clock capture
    keep = sensors.drop_mask(rng, capture.shape[0], int(rng.integers(1, 3)), margin=4)
    dark = int(rng.integers(1, 3)) if rng.random() < 0.3 else 0
    cap = capture[keep]
    cam = calib.cameras["rgb_primary"]
    K, side = np.asarray(cam.K), cam.width
    T_cam = np.asarray(cam.T_base_camera) if delta is None else np.asarray(cam.T_base_camera) @ delta
    poses = world.poses_at(robot, plan, (cap - t0) / NS_PER_S)
    color, depth = world.render_static(CameraView(K, side), T_cam, poses, scene, rig)
    spec = rig.primary
    dev = (cap - spec.clock_offset_ns) if spec.device_clock else None
    host = cap + _latency(rng, cap.shape[0], *spec.latency_ms, steady=not spec.device_clock)
    out = {
        "rgb_primary": Stream(
            "rgb_primary",
            OBS,
            sensors.finish_rgb(rng, color, rig.tint, 0.25, dark),
            host,
            dev,
            {
                "units": "intensity",
                "frame": "rgb_primary",
                "rate_hz": 30.0,
                "color_order": spec.color_order.value,
                "encoding": spec.encoding.value,
            },
        )
    }
    if rig.has_depth:
        dhost = cap + _latency(rng, cap.shape[0], spec.latency_ms[0] + 1.0, spec.latency_ms[1] + 2.0)
        data = sensors.finish_depth(rng, depth, rig.depth_hole_fraction, DEPTH_SCALE, DEPTH_MAX_RANGE_M)
        out["depth_primary"] = Stream(
            "depth_primary",
            OBS,
            data,
            dhost,
            None if dev is None else dev.copy(),
            {
                "units": "m",
                "frame": "rgb_primary",
                "rate_hz": 30.0,
                "depth_scale": DEPTH_SCALE,
                "aligned_to": "rgb_primary",
                "encoding": "raw",
            },
        )
    if has_wrist and rig.wrist is not None:
        ws = rig.wrist
        period = NS_PER_S / 30.0
        # Triggered with the primary camera a few ms later; one frame either side so it covers it.
        wcap = np.concatenate([cap[:1] - round(period), cap, cap[-1:] + round(period)])
        wcap = wcap + int(rng.uniform(1e6, 4e6)) + np.round(rng.normal(0, 1e5, wcap.shape[0])).astype(np.int64)
        wcal = calib.cameras["rgb_wrist"]
        wposes = world.poses_at(robot, plan, (wcap - t0) / NS_PER_S)
        wcolor, _ = world.render_wrist(
            CameraView(np.asarray(wcal.K), wcal.width), np.asarray(wcal.T_ee_camera), wposes, scene, rig
        )
        wdev = (wcap - ws.clock_offset_ns) if ws.device_clock else None
        out["rgb_wrist"] = Stream(
            "rgb_wrist",
            OBS,
            sensors.finish_rgb(rng, wcolor, (1.0, 1.0, 1.0), 0.35),
            wcap + _latency(rng, wcap.shape[0], *ws.latency_ms, steady=not ws.device_clock),
            wdev,
            {
                "units": "intensity",
                "frame": "rgb_wrist",
                "rate_hz": 30.0,
                "color_order": ws.color_order.value,
                "encoding": ws.encoding.value,
            },
        )
    return out


def action_streams(rng: np.random.Generator, plan: Plan, t0: int, dur_ns: int, hz: int) -> dict[str, Stream]:
    """Controller commands: the next tick's joint target and the gripper state, send-stamped."""
    ts = sensors.periodic_ns(rng, t0 + 150_000, t0 + dur_ns, float(hz), 200_000, 1_000_000)
    s = (ts - t0) / NS_PER_S
    q_cmd = sample(plan.t, plan.q_plan, s + 1.0 / hz)  # (N, 7)
    g = plan.gripper_cmd[np.clip(np.round(s / DT).astype(int), 0, plan.t.shape[0] - 1)][:, None]  # (N, 1)
    attrs = {"units": "rad", "frame": "joint", "rate_hz": float(hz), "names": list(ARM_JOINTS)}
    return {
        "joint_positions_cmd": Stream("joint_positions_cmd", ACT, q_cmd, ts, attrs=attrs),
        "gripper_cmd": Stream(
            "gripper_cmd",
            ACT,
            g.astype(np.float64),
            ts.copy(),
            attrs={"units": "1", "frame": "gripper", "rate_hz": float(hz), "polarity": "0=open,1=closed"},
        ),
    }
