"""Derived per-episode features: smoothed velocities, grasp and contact events, quality metrics.

Pure numpy/scipy on an already aligned episode. SI units, quaternions xyzw (scipy's order),
poses ``[x, y, z, qx, qy, qz, qw]`` in the base frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

STAGE_VERSION = 2


def savgol_derivative(x: np.ndarray, dt: float, *, window: int, order: int, deriv: int = 1) -> np.ndarray:
    """Savitzky-Golay derivative along axis 0.

    ``mode='interp'`` fits the polynomial to the first/last ``window`` samples and evaluates it at
    the end steps, so the ends carry no padding artefacts (a line or a polynomial of degree
    <= ``order`` is differentiated exactly at every step, ends included).

    A series shorter than ``window`` uses the largest odd window <= its length that is still
    > ``order``; if none exists (too few samples for that polynomial) the fallback is
    ``np.gradient`` for ``deriv == 1`` (second-order accurate edges from 3 samples on), the
    input itself for ``deriv == 0`` and zeros for higher derivatives or a single sample.

    Args:
        x: (T, ...) samples, first axis = time.
        dt: sample period in seconds.
        window: odd window length in samples, > ``order``.
        order: polynomial order.
        deriv: derivative order (0 = smoothing).

    Returns:
        (T, ...) float64 derivative in units of x per second**deriv.

    Raises:
        ValueError: a configuration error (non-positive dt, even window, window <= order,
            negative deriv). Short input never raises.
    """
    if dt <= 0 or window % 2 == 0 or window <= order or order < 0 or deriv < 0:
        raise ValueError(
            f"savgol_derivative needs dt > 0, an odd window > order >= 0 and deriv >= 0 "
            f"(got dt={dt}, window={window}, order={order}, deriv={deriv})"
        )
    x = np.asarray(x, dtype=np.float64)  # (T, ...)
    n = x.shape[0]
    w = min(window, n if n % 2 else n - 1)
    if w > order:
        return savgol_filter(x, w, order, deriv=deriv, delta=dt, axis=0, mode="interp")
    if deriv == 0:
        return x.copy()
    if deriv == 1 and n >= 2:
        return np.gradient(x, dt, axis=0, edge_order=2 if n >= 3 else 1)
    # One sample has no slope, and 2-3 samples cannot honestly give a 2nd+ derivative.
    return np.zeros_like(x)


def ee_velocity(ee_pose: np.ndarray, dt: float, *, window: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular end-effector velocity, both in the base frame.

    The angular rate comes from an unwrapped rotation trajectory ``phi[0] = 0``,
    ``phi[t+1] = phi[t] + rotvec(R[t+1] R[t]^T)``: each increment is taken from rotation
    matrices, which are identical for ``q`` and ``-q``, so quaternion sign flips never make
    spikes, and summing increments never wraps at pi. ``phi`` is then SG-differentiated.
    For a fixed axis ``phi`` is exactly the rotation angle times the axis; for a moving axis the
    sum differs from the integral of the space angular velocity only by the Magnus commutator
    term, O(dt^2 |w x dw/dt| / 12) per second. A true rotation of more than pi per step aliases
    (it is indistinguishable from the shorter one): sample faster.

    Args:
        ee_pose: (T, 7) ``[x, y, z, qx, qy, qz, qw]``.
        dt: control period in seconds.
        window: SG window (odd, samples).
        order: SG polynomial order.

    Returns:
        ``(v, w)``: (T, 3) m/s and (T, 3) rad/s, space (base-frame) angular velocity.
    """
    ee_pose = np.asarray(ee_pose, dtype=np.float64)  # (T, 7)
    v = savgol_derivative(ee_pose[:, :3], dt, window=window, order=order)  # (T, 3)
    phi = np.zeros((ee_pose.shape[0], 3))  # (T, 3)
    if ee_pose.shape[0] >= 2:
        mat = Rotation.from_quat(ee_pose[:, 3:7]).as_matrix()  # (T, 3, 3)
        rel = mat[1:] @ np.swapaxes(mat[:-1], 1, 2)  # (T-1, 3, 3) R[t+1] R[t]^T
        phi[1:] = np.cumsum(Rotation.from_matrix(rel).as_rotvec(), axis=0)
    w = savgol_derivative(phi, dt, window=window, order=order)  # (T, 3)
    return v, w


def joint_velocities(q: np.ndarray, dt: float, *, window: int, order: int) -> np.ndarray:
    """SG joint velocities of a (T, n) joint stream, in rad/s (or m/s for prismatic joints)."""
    return savgol_derivative(q, dt, window=window, order=order)  # (T, n)


def _hysteresis(enter: np.ndarray, leave: np.ndarray, initial: bool = False) -> np.ndarray:
    """State per sample: set by ``enter``, cleared by ``leave``, otherwise the previous state.

    ``enter`` and ``leave`` must be mutually exclusive (thresholds on opposite sides). Vectorised:
    each sample takes the state of the most recent decisive sample (a running max of indices).
    """
    idx = np.where(enter | leave, np.arange(enter.shape[0]), -1)  # (N,)
    np.maximum.accumulate(idx, out=idx)
    return np.where(idx >= 0, enter[np.maximum(idx, 0)], initial)  # (N,) bool


def _runs(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``[start, stop)`` of each run of True."""
    d = np.diff(state.astype(np.int8), prepend=0, append=0)  # (N+1,)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


@dataclass(frozen=True)
class GraspEvents:
    """Gripper state per control step and its transitions."""

    closed: np.ndarray  # (T,) bool per-step grasp state
    close_steps: np.ndarray  # (K,) int64 step indices of open->close transitions
    open_steps: np.ndarray  # (L,) int64 step indices of close->open transitions
    close_ns: np.ndarray | None = None  # (K,) int64 event times, when detected on the native stream
    open_ns: np.ndarray | None = None  # (L,) int64


def grasp_events(
    width: np.ndarray, *, max_width: float, close_fraction: float, open_fraction: float, min_travel_m: float
) -> GraspEvents:
    """Grasp state by hysteresis on the gripper's closedness.

    Closedness ``c = (w_open - w) / (w_open - w_min)`` with ``w_open = max_width`` and ``w_min`` the
    episode's smallest width. Why ``w_min`` and a ``close_fraction`` near 1 find the contact: the
    fingers close at constant speed until they touch the object and then stop, so the width is a
    ramp down to the object's width followed by a plateau there; ``w_min`` is that plateau and
    ``c`` reaches 1 exactly at contact. ``c >= close_fraction`` is therefore first met within
    ``(1 - close_fraction) * travel / speed`` seconds before contact, i.e. on the contact step
    when that is under one step. ``close_fraction`` must stay below ``1 - noise / travel``, or the
    plateau's noise will keep it from being met (the hysteresis then keeps the plateau closed).
    The same normalisation handles any object size, and closing on nothing (w_min = 0) too.

    The state becomes closed when ``c >= close_fraction`` and open again when
    ``c <= open_fraction``; between the two it keeps its previous value, which suppresses chatter.
    It starts closed only if step 0 is already closed (that is not an event: the closing was not
    recorded). A transition's step is the first step in the new state. If ``w_open - w_min`` is
    below ``min_travel_m`` the fingers never closed on anything: no events, all open.

    Args:
        width: (T,) measured finger opening, m.
        max_width: the gripper's fully open width, m.
        close_fraction: closedness at or above which the gripper is closed.
        open_fraction: closedness at or below which it is open again (< close_fraction).
        min_travel_m: smallest ``w_open - w_min`` that counts as closing.

    Raises:
        ValueError: ``open_fraction >= close_fraction``.
    """
    if open_fraction >= close_fraction:
        raise ValueError(f"open_fraction ({open_fraction}) must be below close_fraction ({close_fraction})")
    width = np.asarray(width, dtype=np.float64)  # (T,)
    none = np.zeros(0, dtype=np.int64)  # (0,)
    travel = max_width - float(width.min()) if width.size else 0.0
    if travel < min_travel_m or travel <= 0:
        return GraspEvents(closed=np.zeros(width.shape[0], dtype=bool), close_steps=none, open_steps=none)
    c = (max_width - width) / travel  # (T,)
    closed = _hysteresis(c >= close_fraction, c <= open_fraction, initial=False)  # (T,)
    step = np.diff(closed.astype(np.int8))  # (T-1,)
    return GraspEvents(
        closed=closed,
        close_steps=(np.flatnonzero(step == 1) + 1).astype(np.int64),
        open_steps=(np.flatnonzero(step == -1) + 1).astype(np.int64),
    )


def grasp_events_native(width_ns: np.ndarray, width: np.ndarray, grid_ns: np.ndarray, **kw: float) -> GraspEvents:
    """``grasp_events`` on the native-rate width (e.g. 100 Hz), mapped onto the control steps.

    Thresholding at the native rate times each transition to one native period instead of one
    control step. A step's state is that of the latest native sample at or before it; an event's
    step is the first step at or after the event time.

    Args:
        width_ns: (N,) int64 host times of the width samples, sorted.
        width: (N,) finger opening, m.
        grid_ns: (T,) int64 control step times.
        **kw: ``max_width``, ``close_fraction``, ``open_fraction``, ``min_travel_m`` as for ``grasp_events``.
    """
    native = grasp_events(width, **kw)
    idx = np.searchsorted(width_ns, grid_ns, side="right") - 1  # (T,) latest sample at or before
    closed = np.where(idx >= 0, native.closed[np.maximum(idx, 0)], False)  # (T,)
    close_ns, open_ns = width_ns[native.close_steps], width_ns[native.open_steps]  # (K,), (L,)
    return GraspEvents(
        closed=closed,
        close_steps=np.searchsorted(grid_ns, close_ns, side="left").astype(np.int64),
        open_steps=np.searchsorted(grid_ns, open_ns, side="left").astype(np.int64),
        close_ns=close_ns.astype(np.int64),
        open_ns=open_ns.astype(np.int64),
    )


@dataclass(frozen=True)
class ContactEvents:
    """Contact intervals from the native force-torque stream, and per control step."""

    contact: np.ndarray  # (T,) bool per control step: in contact at the step time
    intervals_ns: np.ndarray  # (K, 2) int64 [start, end) host times at native rate
    intervals_steps: np.ndarray  # (K, 2) int64 [first step, last step + 1)
    force_norm: np.ndarray  # (N,) |F| (first 3 columns) at native rate


def contact_events(
    ft_ns: np.ndarray,
    ft: np.ndarray,
    grid_ns: np.ndarray,
    *,
    on_n: float,
    off_n: float,
    min_duration_s: float,
    min_gap_s: float = 0.0,
) -> ContactEvents:
    """Contact intervals from zero-offset-compensated force-torque at its native rate.

    ``|F|`` (first three columns; torques are ignored) with hysteresis: contact starts at a sample
    with ``|F| > on_n`` and ends at a sample with ``|F| < off_n``. An interval runs from its first
    in-contact sample's time to the first sample out of contact (a run that lasts to the end of
    the data ends one median sample period after the last sample), so a run of n samples at a
    uniform rate lasts n periods. Contacts separated by less than ``min_gap_s`` are one contact
    (a load handed over between fingers and table dips the force for a few ms); then intervals
    shorter than ``min_duration_s`` are ringing or noise and are dropped. A control step is in
    contact when ``start <= t < end``; an interval shorter than a control period can cover no
    step (its step range is then empty, ``first == last + 1``).

    Args:
        ft_ns: (N,) int64 host times, sorted.
        ft: (N, 6) or (N, 3) force[-torque], N and N·m.
        grid_ns: (T,) int64 control step times, sorted.
        on_n: force above which contact starts, N.
        off_n: force below which contact ends, N (<= on_n).
        min_duration_s: shortest interval kept, s.
        min_gap_s: shorter gaps between intervals are bridged, s.

    Raises:
        ValueError: ``off_n > on_n``.
    """
    if off_n > on_n:
        raise ValueError(f"off_n ({off_n}) must not exceed on_n ({on_n})")
    ft_ns = np.asarray(ft_ns, dtype=np.int64)  # (N,)
    grid_ns = np.asarray(grid_ns, dtype=np.int64)  # (T,)
    force = np.linalg.norm(np.asarray(ft, dtype=np.float64)[:, :3], axis=1)  # (N,)
    state = _hysteresis(force > on_n, force < off_n)  # (N,)
    starts, stops = _runs(state)
    n = ft_ns.shape[0]
    period = int(round(float(np.median(np.diff(ft_ns))))) if n >= 2 else 1
    end_of_data = ft_ns[-1] + period if n else 0
    ends = np.where(stops < n, ft_ns[np.minimum(stops, n - 1)], end_of_data)  # (K,)
    intervals = np.stack([ft_ns[starts], ends], axis=1).astype(np.int64).reshape(-1, 2)  # (K, 2)
    if len(intervals) > 1:
        new_group = np.concatenate([[True], (intervals[1:, 0] - intervals[:-1, 1]) >= min_gap_s * 1e9])  # (K,)
        last = np.flatnonzero(np.concatenate([new_group[1:], [True]]))  # last member of each group
        intervals = np.stack([intervals[new_group, 0], intervals[last, 1]], axis=1)  # (G, 2)
    keep = (intervals[:, 1] - intervals[:, 0]) >= min_duration_s * 1e9
    intervals = intervals[keep]  # (K, 2)
    steps = np.searchsorted(grid_ns, intervals, side="left").astype(np.int64).reshape(-1, 2)  # (K, 2)
    # Intervals are disjoint and sorted: the last one starting at or before t is the only candidate.
    k = np.searchsorted(intervals[:, 0], grid_ns, side="right") - 1  # (T,)
    if len(intervals):
        contact = (k >= 0) & (grid_ns < intervals[np.maximum(k, 0), 1])  # (T,)
    else:
        contact = np.zeros(len(grid_ns), bool)
    return ContactEvents(contact=contact, intervals_ns=intervals, intervals_steps=steps, force_norm=force)


@dataclass(frozen=True)
class QualityMetrics:
    """Per-episode quality numbers for the report and for filtering."""

    duration_s: float
    path_length_m: float
    rms_jerk_mps3: float
    idle_fraction: float
    n_grasps: int
    max_force_n: float | None

    def to_json(self) -> dict:
        """Plain-python dict (floats, int, None) for JSON reports."""
        return asdict(self)


def quality_metrics(
    ee_pose: np.ndarray,
    dt: float,
    *,
    linear_velocity: np.ndarray,
    angular_velocity: np.ndarray,
    grasps: GraspEvents,
    force_norm: np.ndarray | None,
    window: int,
    order: int,
    idle_speed_mps: float,
    idle_angular_radps: float,
) -> QualityMetrics:
    """Duration, path length, RMS jerk, idle share, grasp count and peak force of one episode.

    Jerk is the third SG derivative of position, which needs a polynomial order >= 3: with
    ``order < 3`` it is computed with order 3 (and, if ``window`` is then too small, the smallest
    odd window above 3, i.e. 5), because a lower order would report zero jerk for any motion.

    Args:
        ee_pose: (T, 7) end-effector poses.
        dt: control period, s.
        linear_velocity: (T, 3) m/s (e.g. from :func:`ee_velocity`).
        angular_velocity: (T, 3) rad/s.
        grasps: the episode's grasp events.
        force_norm: (N,) native-rate ``|F|``, or None when the rig has no FT sensor.
        window: SG window for the jerk.
        order: SG order for the jerk (raised to 3 if lower).
        idle_speed_mps: a step is idle when ``|v|`` is below this ...
        idle_angular_radps: ... and ``|w|`` is below this.
    """
    pos = np.asarray(ee_pose, dtype=np.float64)[:, :3]  # (T, 3)
    n = pos.shape[0]
    jerk_order = max(order, 3)
    jerk_window = window if window > jerk_order else jerk_order + 1 + jerk_order % 2
    jerk = savgol_derivative(pos, dt, window=jerk_window, order=jerk_order, deriv=3)  # (T, 3)
    idle = (np.linalg.norm(linear_velocity, axis=1) < idle_speed_mps) & (
        np.linalg.norm(angular_velocity, axis=1) < idle_angular_radps
    )  # (T,)
    return QualityMetrics(
        duration_s=float(max(n - 1, 0) * dt),
        path_length_m=float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()),
        rms_jerk_mps3=float(np.sqrt(np.mean(np.sum(jerk**2, axis=1)))) if n else 0.0,
        idle_fraction=float(idle.mean()) if n else 0.0,
        n_grasps=int(grasps.close_steps.shape[0]),
        max_force_n=float(np.max(force_norm)) if force_norm is not None and np.size(force_norm) else None,
    )
