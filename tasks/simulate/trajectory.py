"""Pick-and-place motion of the Panda: IK waypoints, smooth joint trajectories, gripper, grasp.

Every segment is a straight (or gently arched) Cartesian path sampled at a few knots, solved
by damped least-squares IK seeded from the previous knot, splined in joint space over a path
parameter, and timed with a minimum-jerk profile: joint velocity and acceleration are zero
at each waypoint, so the motion is C2 like a real planner's. The object is attached at the
FK of the configuration the gripper actually closes in, so images and kinematics agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline

from tasks.kinematics import RobotModel

DT = 0.001  # dense truth grid, 1 kHz (the fastest sensor)
OPEN_WIDTH = 0.08
GRIPPER_SPEED = 0.1  # m/s, the Franka hand's default
GRIPPER_DELAY = 0.05  # s from command to finger motion
PHASES = ("reach", "close", "lift", "transport", "lower", "open", "retreat")
R_DOWN = np.diag([1.0, -1.0, -1.0])  # ee pointing at the table, x along base x (the home pose)


@dataclass(frozen=True)
class Plan:
    """Truth of one episode on the dense 1 kHz grid, ``t`` seconds from the first sample."""

    t: np.ndarray  # (N,) s
    q: np.ndarray  # (N, 7) actual joint positions (the commanded plan delayed by tracking lag)
    qd: np.ndarray  # (N, 7) actual joint velocities
    q_plan: np.ndarray  # (N, 7) the planner's trajectory (what the controller commands)
    width: np.ndarray  # (N,) actual finger opening, m
    gripper_cmd: np.ndarray  # (N,) 0 open / 1 closed
    attached: np.ndarray  # (N,) bool object rides in the gripper
    load: np.ndarray  # (N,) 0..1 share of the object's weight the gripper carries
    phases: dict[str, tuple[float, float]]  # phase -> (start_s, end_s) of the actual motion
    T_ee_obj: np.ndarray  # (4, 4) object pose in the ee frame while grasped
    grasp_index: int  # grid index of finger contact (object attaches)
    release_index: int  # grid index where the fingers open off the object

    @property
    def duration(self) -> float:
        """Length of the episode in seconds."""
        return float(self.t[-1])


def rot_z(a: float) -> np.ndarray:
    """Rotation about z by ``a`` rad, (3, 3)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def min_jerk(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk profile on [0, 1] and its derivative ds/du."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def solve_ik(
    robot: RobotModel,
    T_target: np.ndarray,
    q_seed: np.ndarray,
    q_rest: np.ndarray,
    iters: int = 200,
    tol: float = 1e-7,
) -> np.ndarray:
    """Damped least-squares IK of the ee frame with a null-space pull toward ``q_rest``.

    Returns:
        (7,) joint positions; raises RuntimeError if the pose is unreachable.
    """
    model, data = robot.model, robot.model.createData()
    arm = list(robot.arm_q_index)
    lo, hi = model.lowerPositionLimit[arm] + 0.02, model.upperPositionLimit[arm] - 0.02
    target = pin.SE3(T_target[:3, :3], T_target[:3, 3])
    q = robot.q_full(q_seed, OPEN_WIDTH)
    err = np.inf
    for _ in range(iters):
        pin.framesForwardKinematics(model, data, q)
        iMd = data.oMf[robot.ee_frame_id].actInv(target)
        e = pin.log6(iMd).vector  # (6,) twist from current to target, local frame
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        J = pin.computeFrameJacobian(model, data, q, robot.ee_frame_id, pin.LOCAL)[:, arm]  # (6, 7)
        J = -pin.Jlog6(iMd.inverse()) @ J
        JJt = J @ J.T + 1e-8 * np.eye(6)
        dq = -J.T @ np.linalg.solve(JJt, e)
        null = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
        dq += null @ (0.2 * (q_rest - q[arm]))
        q[arm] = np.clip(q[arm] + np.clip(dq, -0.3, 0.3), lo, hi)
    if err > 1e-5:
        raise RuntimeError(f"IK did not converge (residual {err:.2e}) for target {T_target[:3, 3]}")
    return q[arm].copy()


def ee_pose(p: np.ndarray, yaw: float) -> np.ndarray:
    """Top-down ee pose at position ``p`` (3,) rotated ``yaw`` about the vertical, (4, 4)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot_z(yaw) @ R_DOWN, p
    return T


def cartesian_segment(
    robot: RobotModel,
    q0: np.ndarray,
    p0: np.ndarray,
    p1: np.ndarray,
    yaw0: float,
    yaw1: float,
    q_rest: np.ndarray,
    arch: float = 0.0,
    knots: int = 6,
) -> CubicSpline:
    """Joint-space spline over s in [0, 1] through IK solutions along a Cartesian line.

    ``arch`` lifts the middle of the path (m), as a carried object is moved in practice.
    """
    s = np.linspace(0.0, 1.0, knots)  # (K,)
    qs = [q0]
    for si in s[1:]:
        p = p0 + si * (p1 - p0) + np.array([0.0, 0.0, arch * np.sin(np.pi * si)])
        qs.append(solve_ik(robot, ee_pose(p, yaw0 + si * (yaw1 - yaw0)), qs[-1], q_rest))
    return CubicSpline(s, np.stack(qs), axis=0)  # knots (K, 7)


def _gripper(t: np.ndarray, t_close: float, t_open: float, w_obj: float) -> tuple[np.ndarray, int, int]:
    """Finger opening: closes at constant speed until it meets the object, reopens later."""
    closing = OPEN_WIDTH - GRIPPER_SPEED * np.clip(t - t_close - GRIPPER_DELAY, 0.0, None)
    squeeze = w_obj - 0.0006  # rubber pads give a little under the grasp force
    closed = np.maximum(closing, squeeze)
    opening = squeeze + GRIPPER_SPEED * np.clip(t - t_open - GRIPPER_DELAY, 0.0, None)
    width = np.where(t < t_open, closed, np.minimum(opening, OPEN_WIDTH))  # (N,)
    grasp = int(np.argmax(closing <= w_obj))
    release = int(np.argmax((t >= t_open) & (width > w_obj + 0.001)))
    return width, grasp, release


def _time_segments(
    segs: list[tuple[str, CubicSpline | np.ndarray, float]], vlim: np.ndarray, budget: float
) -> list[tuple[str, CubicSpline | np.ndarray, float]]:
    """Durations for the segments so the whole fits ``budget`` seconds at a plausible pace.

    A moving segment lasts long enough for its peak joint speed to be ``pace`` of the limit
    (never shorter than 60% of its drawn nominal duration); ``pace`` is solved for the budget
    and kept between 35% and 80% of the limits, so the budget is met only when that is sane.
    """
    need = []
    for _, seg, d in segs:
        if isinstance(seg, CubicSpline):
            dq_ds = np.abs(seg(np.linspace(0.0, 1.0, 101), 1)).max(axis=0)  # (7,) rad per unit path
            need.append((1.875 * float((dq_ds / vlim).max()), 0.6 * d))  # 1.875: peak of min-jerk ds/du
        else:
            need.append((0.0, d))  # gripper phases keep their own time

    def total(pace: float) -> float:
        return sum(max(c / pace, floor) for c, floor in need)

    lo, hi = 0.35, 0.8
    for _ in range(40):  # total() falls as pace rises: bisect for the budget
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if total(mid) > budget else (lo, mid)
    pace = 0.5 * (lo + hi)
    return [(name, seg, max(c / pace, floor)) for (name, seg, _), (c, floor) in zip(segs, need, strict=True)]


def _ramp(t: np.ndarray, t_on: float, rise: float) -> np.ndarray:
    return np.clip((t - t_on) / rise, 0.0, 1.0)


def plan_episode(
    robot: RobotModel,
    rng: np.random.Generator,
    q_home: np.ndarray,
    obj_xy: np.ndarray,
    obj_yaw: float,
    obj_size: np.ndarray,
    place_xy: np.ndarray,
    place_yaw: float,
    place_z: float,
    duration: float,
) -> Plan:
    """Plan and time a whole pick-and-place; ``obj_size`` is (x, y, z) with y between the fingers.

    Args:
        robot: the Panda model (ee = TCP between the fingertips).
        rng: phase-duration and tracking randomness.
        q_home: (7,) the rig's home pose.
        obj_xy: (2,) object centre on the table.
        obj_yaw: its heading (rad); the gripper grasps across its y side.
        obj_size: (3,) box size, m.
        place_xy: (2,) where the object is set down.
        place_yaw: its heading there.
        place_z: height of the surface it is set on (pad top), m.
        duration: wanted episode length, s (longer if the motion cannot be that quick).

    Returns:
        The dense truth.
    """
    h = float(obj_size[2])
    q_start = q_home + rng.uniform(-0.04, 0.04, 7)  # operators never park exactly at home
    p_start = robot.frame_poses(q_start[None])[0][:3, 3]
    yaw_start = 0.0
    grasp = np.array([obj_xy[0], obj_xy[1], h / 2.0])
    place = np.array([place_xy[0], place_xy[1], place_z + h / 2.0])
    up_pick, up_lift = rng.uniform(0.10, 0.14), rng.uniform(0.14, 0.20)
    up_retreat = rng.uniform(0.10, 0.15)
    above_grasp, lifted = grasp + [0, 0, up_pick], grasp + [0, 0, up_lift]
    above_place, retreat = place + [0, 0, up_lift], place + [0, 0, up_retreat]
    segs: list[tuple[str, CubicSpline | np.ndarray, float]] = []
    q = q_start
    legs = [
        ("reach", p_start, above_grasp, yaw_start, obj_yaw, 0.05, (1.0, 1.6)),
        ("reach", above_grasp, grasp, obj_yaw, obj_yaw, 0.0, (0.5, 0.8)),
        ("close", None, None, 0, 0, 0, (0.45, 0.6)),
        ("lift", grasp, lifted, obj_yaw, obj_yaw, 0.0, (0.6, 0.9)),
        ("transport", lifted, above_place, obj_yaw, place_yaw, rng.uniform(0.02, 0.05), (1.0, 1.8)),
        ("lower", above_place, place, place_yaw, place_yaw, 0.0, (0.6, 0.9)),
        ("open", None, None, 0, 0, 0, (0.4, 0.5)),
        ("retreat", place, retreat, place_yaw, place_yaw, 0.0, (0.5, 0.8)),
    ]
    for name, p0, p1, y0, y1, arch, (dlo, dhi) in legs:
        if p0 is None:
            segs.append((name, q, rng.uniform(dlo, dhi)))  # hold still while the fingers move
            continue
        spline = cartesian_segment(robot, q, p0, p1, y0, y1, q_home, arch)
        q = spline(1.0)
        segs.append((name, spline, rng.uniform(dlo, dhi)))
    idle0, idle1 = rng.uniform(0.25, 0.5), rng.uniform(0.15, 0.35)
    timed = _time_segments(segs, robot.model.velocityLimit[list(robot.arm_q_index)], duration - idle0 - idle1)
    n = int(round((idle0 + idle1 + sum(d for _, _, d in timed)) / DT)) + 1
    t = np.arange(n) * DT  # (N,)
    q_plan = np.tile(q_start, (n, 1))  # (N, 7)
    qd_plan = np.zeros((n, 7))
    starts: dict[str, float] = {}
    ends: dict[str, float] = {}
    tc = idle0
    for name, seg, d in timed:
        m = t >= tc
        if isinstance(seg, CubicSpline):
            s, ds = min_jerk((t[m] - tc) / d)
            q_plan[m], qd_plan[m] = seg(s), seg(s, 1) * (ds / d)[:, None]
            qd_plan[t >= tc + d] = 0.0
        else:
            q_plan[m], qd_plan[m] = seg, 0.0
        starts.setdefault(name, tc)
        ends[name] = tc + d
        tc += d
    lag = rng.uniform(0.012, 0.025)  # the impedance controller tracks a little behind
    shift = max(1, int(round(lag / DT)))
    q = np.concatenate([np.repeat(q_plan[:1], shift, 0), q_plan[:-shift]])  # (N, 7)
    qd = np.concatenate([np.zeros((shift, 7)), qd_plan[:-shift]])
    t_close, t_open = starts["close"], starts["open"]
    w_obj = float(obj_size[1])
    width, gi, ri = _gripper(t, t_close, t_open, w_obj)
    cmd = ((t >= t_close) & (t < t_open)).astype(np.float64)
    attached = np.zeros(n, dtype=bool)
    attached[gi:ri] = True
    t_lift, t_set = starts["lift"] + lag, ends["lower"] + lag
    load = _ramp(t, t_lift + 0.02, 0.08) * (1.0 - _ramp(t, t_set - 0.05, 0.06))  # (N,) weight off the table
    phases = {k: (round(starts[k] + lag, 4), round(ends[k] + lag, 4)) for k in PHASES}
    T_ee_obj = np.eye(4)
    T_ee_obj[:3, :3] = R_DOWN  # object z up while the ee z points down; centre at the TCP
    return Plan(
        t=t,
        q=q,
        qd=qd,
        q_plan=q_plan,
        width=width,
        gripper_cmd=cmd,
        attached=attached,
        load=load,
        phases=phases,
        T_ee_obj=T_ee_obj,
        grasp_index=gi,
        release_index=ri,
    )


def fk_frames(robot: RobotModel, q: np.ndarray, width: np.ndarray, frames: tuple[str, ...]) -> np.ndarray:
    """Poses of several frames per configuration in one FK pass each.

    Returns:
        (T, F, 4, 4) float64 ``T_base_frame``.
    """
    model = robot.model
    data = model.createData()
    ids = [robot.frame_id(f) for f in frames]
    out = np.empty((q.shape[0], len(frames), 4, 4))  # (T, F, 4, 4)
    for i in range(q.shape[0]):
        pin.framesForwardKinematics(model, data, robot.q_full(q[i], float(width[i])))
        for j, fid in enumerate(ids):
            out[i, j] = data.oMf[fid].homogeneous
    return out


def sample(t_grid: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of a dense truth signal at arbitrary times (held at the ends).

    Returns:
        (M, ...) values at ``t`` (M,), same trailing shape as ``values`` (N, ...).
    """
    flat = values.reshape(values.shape[0], -1)
    out = np.stack([np.interp(t, t_grid, flat[:, c]) for c in range(flat.shape[1])], axis=1)
    return out.reshape((t.shape[0],) + values.shape[1:])
