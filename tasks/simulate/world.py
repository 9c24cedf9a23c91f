"""The episode's physical world: what is on the table, the robot as primitives, and camera passes.

Everything visible is placed from FK of the same joint trajectory the joint streams
record, so an image, its depth and the kinematics agree to the pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.kinematics import RobotModel
from tasks.simulate import language
from tasks.simulate.rigs import MARKER_CENTER_IN_EE, MARKER_RADIUS, MARKER_RGB, RigSpec
from tasks.simulate.scene import Box, CameraView, Capsule, Layer, Primitive, Sphere, TableLook, apply_shadows
from tasks.simulate.trajectory import DT, Plan, fk_frames, rot_z, sample

#: Frames read per rendered frame, in this order.
RENDER_FRAMES = (
    "panda_link1",
    "panda_link3",
    "panda_link4",
    "panda_link5",
    "panda_link7",
    "panda_hand_tcp",
    "panda_leftfinger",
    "panda_rightfinger",
)
ARM_GRAY, WRIST_GRAY, FINGER_GRAY = (214.0, 214.0, 219.0), (70.0, 70.0, 76.0), (52.0, 52.0, 58.0)
FINGER_HALF = np.array([0.011, 0.0095, 0.026])


@dataclass(frozen=True)
class SceneSpec:
    """What one episode's table holds and what the operator does with it."""

    slots: dict[str, str]
    object_albedo: tuple[float, float, float]
    object_size: np.ndarray  # (3,) x, y (between the fingers), z; m
    object_mass: float
    start_xy: np.ndarray  # (2,)
    start_yaw: float
    pad_xy: np.ndarray  # (2,)
    pad_yaw: float
    pad_half: float
    pad_thickness: float
    pad_albedo: tuple[float, float, float]
    success: bool
    place_xy: np.ndarray  # (2,) where the object is actually set down
    place_yaw: float
    place_z: float  # height of the surface it is set on
    duration_s: float


def sample_scene(rng: np.random.Generator) -> SceneSpec:
    """Random object, target pad, placement, outcome and pace."""
    slots = language.pick_slots(rng)
    albedo, cube = language.OBJECTS[slots["object"]]
    if cube:
        size = np.full(3, rng.uniform(0.04, 0.055))
    else:
        size = np.array([rng.uniform(0.04, 0.065), rng.uniform(0.035, 0.055), rng.uniform(0.035, 0.07)])
    while True:
        start = np.array([rng.uniform(0.42, 0.64), rng.uniform(-0.22, 0.22)])
        pad = np.array([rng.uniform(0.40, 0.64), rng.uniform(-0.24, 0.24)])
        if np.linalg.norm(start - pad) >= 0.2:
            break
    pad_half, thick = rng.uniform(0.05, 0.07), rng.uniform(0.004, 0.008)
    start_yaw, pad_yaw = rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4)
    success = bool(rng.random() > 0.1)
    place, place_z = pad.copy(), thick
    if not success:  # the operator sets it down clear of the pad
        reach = pad_half * np.sqrt(2) + np.linalg.norm(size[:2]) / 2 + rng.uniform(0.01, 0.03)
        for _ in range(100):
            a = rng.uniform(0, 2 * np.pi)
            place = pad + reach * np.array([np.cos(a), np.sin(a)])
            if 0.36 < place[0] < 0.68 and abs(place[1]) < 0.3 and np.linalg.norm(place - start) > 0.08:
                break
        place_z = 0.0
    return SceneSpec(
        slots=slots,
        object_albedo=albedo,
        object_size=size,
        # light blocks weigh well under the 1.5-2 N contact hysteresis band, heavy ones well over
        # it, so "carrying is contact" is a clear yes or no rather than a coin flip on sensor noise
        object_mass=float(rng.uniform(0.05, 0.1) if rng.random() < 0.5 else rng.uniform(0.32, 0.45)),
        start_xy=start,
        start_yaw=float(start_yaw),
        pad_xy=pad,
        pad_yaw=float(pad_yaw),
        pad_half=float(pad_half),
        pad_thickness=float(thick),
        pad_albedo=language.TARGETS[slots["target"]],
        success=success,
        place_xy=place,
        place_yaw=float(start_yaw + rng.uniform(-0.35, 0.35)),
        place_z=float(place_z),
        duration_s=float(rng.uniform(5.0, 8.0)),
    )


def static_primitives(scene: SceneSpec) -> list[Primitive]:
    """Robot base column and the target pad (never move during an episode)."""
    T_pad = np.eye(4)
    T_pad[:3, :3] = rot_z(scene.pad_yaw)
    T_pad[:3, 3] = [scene.pad_xy[0], scene.pad_xy[1], scene.pad_thickness / 2]
    return [
        Capsule(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.333]), 0.075, ARM_GRAY),
        Box(T_pad, np.array([scene.pad_half, scene.pad_half, scene.pad_thickness / 2]), scene.pad_albedo),
    ]


@dataclass(frozen=True)
class Poses:
    """Per-frame poses needed to draw the moving parts at a set of times."""

    frames: np.ndarray  # (F, len(RENDER_FRAMES), 4, 4)
    object: np.ndarray  # (F, 4, 4)

    @property
    def ee(self) -> np.ndarray:
        """(F, 4, 4) TCP poses."""
        return self.frames[:, 5]

    def marker(self) -> np.ndarray:
        """(F, 3) gripper marker centres in the base frame."""
        return self.ee[:, :3, :3] @ np.asarray(MARKER_CENTER_IN_EE) + self.ee[:, :3, 3]


def poses_at(robot: RobotModel, plan: Plan, s: np.ndarray) -> Poses:
    """Link, TCP and object poses at times ``s`` (F,) seconds from the episode start."""
    q = sample(plan.t, plan.q, s)  # (F, 7)
    width = sample(plan.t, plan.width, s)  # (F,)
    frames = fk_frames(robot, q, width, RENDER_FRAMES)  # (F, 8, 4, 4)
    ends = robot.frame_poses(plan.q[[plan.grasp_index, plan.release_index]]) @ plan.T_ee_obj  # (2, 4, 4)
    idx = np.clip(np.round(s / DT).astype(int), 0, plan.t.shape[0] - 1)
    attached = (idx >= plan.grasp_index) & (idx < plan.release_index)
    obj = np.where((idx < plan.grasp_index)[:, None, None], ends[0], ends[1])  # (F, 4, 4)
    obj[attached] = frames[attached, 5] @ plan.T_ee_obj
    return Poses(frames=frames, object=obj)


def moving_primitives(fr: np.ndarray, T_obj: np.ndarray, scene: SceneSpec, arm: bool = True) -> list[Primitive]:
    """Object, fingers, marker and (optionally) arm links of one frame; ``fr`` (8, 4, 4)."""
    ee = fr[5]
    prims: list[Primitive] = [Box(T_obj, scene.object_size / 2, scene.object_albedo)]
    for side, T_f in ((1.0, fr[6]), (-1.0, fr[7])):
        T_box = T_f.copy()
        T_box[:3, 3] = T_f[:3, :3] @ np.array([0.0, side * FINGER_HALF[1], 0.027]) + T_f[:3, 3]
        prims.append(Box(T_box, FINGER_HALF, FINGER_GRAY))
    prims.append(Sphere(ee[:3, :3] @ np.asarray(MARKER_CENTER_IN_EE) + ee[:3, 3], MARKER_RADIUS, MARKER_RGB))
    if arm:
        pts = [fr[i, :3, 3] for i in range(5)] + [ee[:3, 3] - 0.15 * ee[:3, 2]]
        radii = (0.06, 0.055, 0.05, 0.045, 0.04)
        for i, r in enumerate(radii):
            prims.append(Capsule(pts[i], pts[i + 1], r, WRIST_GRAY if i == 4 else ARM_GRAY))
    return prims


def _blobs(T_obj: np.ndarray, marker: np.ndarray, scene: SceneSpec) -> list[tuple[np.ndarray, float, float]]:
    p = T_obj[:3, 3]
    height = max(0.0, p[2] - scene.object_size[2] / 2)
    obj = (p, 0.45 * float(scene.object_size[:2].max()) + 0.25 * height, 0.5 * np.exp(-height / 0.3))
    hand = (marker, 0.04 + 0.15 * marker[2], 0.35 * np.exp(-marker[2] / 0.5))
    return [obj, hand]


def render_static(
    view: CameraView, T_base_cam: np.ndarray, poses: Poses, scene: SceneSpec, rig: RigSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Render a static camera over all frames; the background is cast once.

    Returns:
        (color (F, H, W, 3) float32 linear 0..255, depth (F, H, W) float32 m, inf = nothing).
    """
    rays = view.rays(T_base_cam)
    bg = view.background(rays, TableLook(rig.table_colors, rig.checker_m), static_primitives(scene))
    markers = poses.marker()  # (F, 3)
    return _loop(view, poses, scene, lambda f: (rays, bg.copy()), markers, arm=True)


def render_wrist(
    view: CameraView, T_ee_cam: np.ndarray, poses: Poses, scene: SceneSpec, rig: RigSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Render a wrist camera; it moves, so the background is cast every frame.

    Arm links stay behind a wrist camera, so only the hand, object and scenery are drawn.
    """
    table, statics = TableLook(rig.table_colors, rig.checker_m), static_primitives(scene)
    markers = poses.marker()

    def frame_bg(f: int):
        rays = view.rays(poses.ee[f] @ T_ee_cam)
        return rays, view.background(rays, table, statics)

    return _loop(view, poses, scene, frame_bg, markers, arm=False)


def _loop(
    view: CameraView, poses: Poses, scene: SceneSpec, start, markers: np.ndarray, arm: bool
) -> tuple[np.ndarray, np.ndarray]:
    n, side = poses.frames.shape[0], view.side
    color = np.empty((n, side, side, 3), np.float32)  # (F, H, W, 3)
    rng_m = np.empty((n, side, side), np.float32)  # (F, H, W) range along unit rays
    for f in range(n):
        rays, layer = start(f)
        layer: Layer
        apply_shadows(layer, _blobs(poses.object[f], markers[f], scene))
        for prim in moving_primitives(poses.frames[f], poses.object[f], scene, arm=arm):
            view.draw(layer, rays, prim)
        color[f], rng_m[f] = layer.color, layer.rng
    return color, rng_m * view.zfac[None].astype(np.float32)
