"""One episode as the renderer sees it: every modality on the control-rate timeline, from either file layout.

``read_episode`` loads a processed episode (``<out>/processed/<id>.h5``) or an export episode
(``<export>/hdf5/<split>/<id>.h5``) into an ``EpisodeView``; a modality the episode lacks (modality
mask False) is left out. The end-effector marker is the calibration's gripper marker
(``gripper_marker.center_in_ee_frame``, the EE frame origin when the calibration has none) placed by
the episode's FK pose at each step and projected with ``tasks.check_projection``; it is computed only
when the calibration the episode was built with is found (see ``find_calibration``). Pure: files in,
arrays out.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from tasks.calibration import CalibrationFile, CameraCalib, load_calibration
from tasks.check_projection import camera_poses, marker_points_in_camera, project_points
from tasks.config import ConfigError
from tasks.vocab import EXPORT_FORMAT, ID_PATTERN, PROCESSED_FORMAT


class RenderError(ValueError):
    """An episode file that cannot be rendered (names the file, the key and the fix)."""


@dataclass(frozen=True)
class EpisodeView:
    """What the renderer draws of one episode, every per-step array on the control-rate timeline.

    Attributes:
        episode_id: The episode's id.
        source: The file it was read from.
        layout: ``processed`` or ``export``.
        timestamps_ns: (T,) int64 control step times.
        cameras: Camera name -> (T, H, W, 3) uint8 RGB, present cameras only.
        depth: Depth name -> (T, H, W) float32 metres (0 is no return), present depth maps only.
        joint_positions: (T, n) rad, or None when the episode lacks them.
        joint_names: One name per joint column.
        force_torque: (T, 6) N and N·m, or None.
        gripper_width: (T,) m, or None.
        gripper_closed: (T,) bool grasp state (``features/grasp_closed``), or None when the file has none.
        grasp_close_steps: (K,) int64 steps where a grasp closes.
        grasp_open_steps: (K,) int64 steps where a grasp opens.
        contact_steps: (K, 2) int64 contact intervals ``[first step, last step + 1)``.
        has_events: Whether the file carries the event features at all (export files do not).
        instruction: Tier 1 instruction.
        narration: (T,) Tier 2 narration per step, ``""`` where there is none.
        caption: (T,) Tier 3 caption per step, ``""`` where there is none.
        ee_pixels: Camera name -> (T, 2) float64 projected EE marker pixel (u, v) in that camera's
            frames, NaN where it does not project; only cameras whose calibration was found.
        calibration: The calibration used for the projection, or None.
        notes: Why something is not drawn (e.g. no calibration found), one sentence each.
    """

    episode_id: str
    source: Path
    layout: str
    timestamps_ns: np.ndarray
    cameras: dict[str, np.ndarray]
    depth: dict[str, np.ndarray]
    joint_positions: np.ndarray | None
    joint_names: tuple[str, ...]
    force_torque: np.ndarray | None
    gripper_width: np.ndarray | None
    gripper_closed: np.ndarray | None
    grasp_close_steps: np.ndarray
    grasp_open_steps: np.ndarray
    contact_steps: np.ndarray
    has_events: bool
    instruction: str
    narration: tuple[str, ...]
    caption: tuple[str, ...]
    ee_pixels: dict[str, np.ndarray] = field(default_factory=dict)
    calibration: CalibrationFile | None = None
    notes: tuple[str, ...] = ()

    @property
    def steps(self) -> int:
        """Number of control steps."""
        return int(self.timestamps_ns.shape[0])


# --- reading ------------------------------------------------------------------------------------


def _str(v: Any) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def _strings(ds: h5py.Dataset | None, T: int, mask: h5py.Dataset | None = None) -> tuple[str, ...]:
    if ds is None:
        return ("",) * T
    out = [_str(v) for v in ds[()]]
    if mask is not None:
        out = [s if m else "" for s, m in zip(out, mask[()], strict=True)]
    return tuple(out)


def _json(f: h5py.File, name: str, path: Path) -> dict[str, Any]:
    if name not in f:
        return {}
    raw = f[name][()]
    try:
        out = json.loads(_str(raw))
    except json.JSONDecodeError as exc:
        raise RenderError(f"{path}: /{name} is not JSON ({exc}); rebuild the episode") from exc
    return out if isinstance(out, dict) else {}


def _present(f: h5py.File, path: Path) -> dict[str, bool]:
    """The modality mask as name -> recorded."""
    if "modality_mask" not in f:
        raise RenderError(f"{path}: no /modality_mask; pass a processed or export episode file")
    names = [_str(n) for n in f["modality_mask"].attrs.get("names", [])]
    mask = np.asarray(f["modality_mask"][()], dtype=bool).reshape(-1)
    if len(names) != mask.shape[0]:
        raise RenderError(f"{path}: /modality_mask has {mask.shape[0]} entries but {len(names)} names; rebuild it")
    return dict(zip(names, mask.tolist(), strict=True))


def _split_images(arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Cameras are (T, H, W, 3) uint8 stacks, depth maps (T, H, W) stacks."""
    cams = {n: a for n, a in arrays.items() if a.ndim == 4 and a.shape[-1] == 3}
    depth = {n: a.astype(np.float32, copy=False) for n, a in arrays.items() if a.ndim == 3}
    return cams, depth


def _vector(arrays: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    a = arrays.get(name)
    return None if a is None else np.asarray(a, dtype=np.float64).reshape(a.shape[0], -1)


def read_episode(path: Path, *, calib_root: Path | None = None) -> EpisodeView:
    """Read a processed or export episode file into an ``EpisodeView``.

    Args:
        path: ``<out>/processed/<id>.h5`` or ``<export>/hdf5/<split>/<id>.h5``.
        calib_root: Calibration root to look in first for the episode's calibration (see
            ``find_calibration``); None looks only where the build leaves copies.

    Raises:
        RenderError: the file is not a processed or export episode, or lacks a key it needs.
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise RenderError(f"{path}: not a readable HDF5 file ({exc}); pass a processed or export episode .h5") from exc
    with f:
        fmt = _str(f.attrs.get("format", ""))
        if fmt not in (PROCESSED_FORMAT, EXPORT_FORMAT):
            raise RenderError(
                f"{path}: attr 'format' is '{fmt}', not '{PROCESSED_FORMAT}' or '{EXPORT_FORMAT}'; "
                "pass a processed episode (<out>/processed/<id>.h5) or an export episode "
                "(<export>/hdf5/<split>/<id>.h5)"
            )
        if "timestamps_ns" not in f:
            raise RenderError(f"{path}: no /timestamps_ns; rebuild the episode")
        timestamps = np.asarray(f["timestamps_ns"][()], dtype=np.int64)
        T = int(timestamps.shape[0])
        present = _present(f, path)
        metadata = _json(f, "metadata", path)
        if fmt == PROCESSED_FORMAT:
            base = "streams/{}/data"
            ee_key = "kinematics/ee_pose"
        else:
            base = "observations/{}"
            ee_key = "observations/state"
        arrays = {n: f[base.format(n)][()] for n, ok in present.items() if ok and base.format(n) in f}
        for n, a in arrays.items():
            if a.shape[0] != T:
                raise RenderError(f"{path}: /{base.format(n)} has {a.shape[0]} steps, /timestamps_ns {T}; rebuild it")
        cams, depth = _split_images(arrays)
        joints = _vector(arrays, "joint_positions")
        names: tuple[str, ...] = ()
        if joints is not None:
            group = "streams/joint_positions" if fmt == PROCESSED_FORMAT else "observations/joint_positions"
            stored = f[group].attrs.get("names")
            names = tuple(_str(n) for n in stored) if stored is not None else ()
            if len(names) != joints.shape[1]:
                names = tuple(f"j{i + 1}" for i in range(joints.shape[1]))
        ft = _vector(arrays, "force_torque")
        width = _vector(arrays, "gripper_width")
        feats = f["features"] if "features" in f else None

        def feature(name: str, width: int) -> np.ndarray:
            if feats is None or name not in feats:
                return np.zeros((0, width), np.int64)
            return np.asarray(feats[name][()], dtype=np.int64).reshape(-1, width)

        closed = None
        if feats is not None and "grasp_closed" in feats:
            closed = np.asarray(feats["grasp_closed"][()], dtype=bool)
        lang = f["language"] if "language" in f else {}
        narration = _strings(lang.get("narration"), T, lang.get("narration_mask"))
        caption = _strings(lang.get("caption"), T, lang.get("caption_mask"))
        ee_pose = np.asarray(f[ee_key][()], dtype=np.float64) if ee_key in f else None
        if fmt == PROCESSED_FORMAT:
            ref = _json(f, "provenance", path).get("calibration") or {}
            eid = _str(f.attrs.get("episode_id", metadata.get("episode_id", path.stem)))
        else:
            ref = {
                "rig_id": metadata.get("rig_id"),
                "calibration_id": metadata.get("calibration_id"),
                "revision": metadata.get("calibration_revision"),
            }
            eid = str(metadata.get("episode_id", path.stem))
        view = EpisodeView(
            episode_id=eid,
            source=path,
            layout="processed" if fmt == PROCESSED_FORMAT else "export",
            timestamps_ns=timestamps,
            cameras=cams,
            depth=depth,
            joint_positions=joints,
            joint_names=names,
            force_torque=ft,
            gripper_width=None if width is None else width[:, 0],
            gripper_closed=closed,
            grasp_close_steps=feature("grasp_close_steps", 1)[:, 0],
            grasp_open_steps=feature("grasp_open_steps", 1)[:, 0],
            contact_steps=feature("contact_intervals_steps", 2),
            has_events=feats is not None,
            instruction=_str(f.attrs.get("language_instruction", "")),
            narration=narration,
            caption=caption,
        )
    notes: list[str] = []
    calib, why = find_calibration(path, ref, calib_root=calib_root)
    if why:
        notes.append(why)
    pixels: dict[str, np.ndarray] = {}
    if calib is not None and ee_pose is not None and view.cameras:
        pixels, skipped = project_ee(ee_pose, calib, {n: a.shape[1:3] for n, a in view.cameras.items()})
        notes.extend(skipped)
    elif calib is not None and view.cameras:
        notes.append(f"{path}: no /{ee_key} (the FK end-effector pose): the EE marker is not drawn")
    return EpisodeView(**{**view.__dict__, "ee_pixels": pixels, "calibration": calib, "notes": tuple(notes)})


def _candidates(path: Path, rig: str, calib_root: Path | None, export_layout: bool) -> list[Path]:
    """Calibration roots to search: the one given, then where a build leaves copies of it."""
    roots = [calib_root] if calib_root is not None else []
    if export_layout and path.parent.parent.name == "hdf5":
        roots.append(path.parents[2] / "calibration")  # <export>/calibration/<rig>/<file>
    if not export_layout and path.parent.name == "processed":
        out_root = path.parent.parent
        roots.append(out_root.parent / "calib")  # simulate/demo layout: DIR/calib beside DIR/out
        roots.extend(sorted(out_root.glob("export/*/*/calibration"), reverse=True))
    return [r / rig for r in roots if (r / rig).is_dir()]


def find_calibration(
    path: Path, ref: dict[str, Any], *, calib_root: Path | None = None
) -> tuple[CalibrationFile | None, str | None]:
    """The calibration the episode was built with, or None and the reason.

    A processed episode's ``/provenance`` names its calibration file and sha256; only a file with
    that content is used. An export episode's metadata names ``calibration_id`` and
    ``calibration_revision``; the file with both is used. Looked for under ``calib_root`` when
    given, then beside the build: ``<export>/calibration/`` for an export file, and for
    ``<out>/processed/<id>.h5`` the sibling ``calib/`` of ``<out>`` and the calibrations
    ``<out>/export/*/*/calibration/`` ship.

    Args:
        path: The episode file.
        ref: ``rig_id`` and ``file`` + ``sha256`` (processed) or ``calibration_id`` + ``revision`` (export).
        calib_root: A calibration root to search first.

    Returns:
        (the calibration or None, None or one sentence saying why none is used).
    """
    rig = ref.get("rig_id")
    if not isinstance(rig, str) or not ID_PATTERN.match(rig):
        return None, f"{path}: no calibration reference (rig_id) in the file: the EE marker is not drawn"
    export_layout = "sha256" not in ref
    dirs = _candidates(path, rig, calib_root, export_layout)
    want = (
        f"calibration '{ref.get('calibration_id')}' revision {ref.get('revision')}"
        if export_layout
        else f"{ref.get('file')} with sha256 {str(ref.get('sha256'))[:12]}"
    )
    mismatched: list[str] = []
    for d in dirs:
        files = [d / Path(str(ref.get("file"))).name] if not export_layout else sorted(d.glob("*.yaml"))
        for cand in files:
            if not cand.is_file():
                continue
            try:
                cf = load_calibration(cand)
            except ConfigError:
                mismatched.append(str(cand))
                continue
            if export_layout:
                ok = cf.calib.calibration_id == ref.get("calibration_id") and cf.calib.revision == ref.get("revision")
            else:
                ok = cf.sha256 == ref.get("sha256")
            if ok:
                return cf, None
            if not export_layout:
                mismatched.append(str(cand))
    looked = ", ".join(str(d) for d in dirs) or "nowhere (no calibration root beside the file)"
    differ = f"; {', '.join(mismatched)} differ(s) from it" if mismatched else ""
    return None, (
        f"{path}: {want} of rig '{rig}' not found (looked in {looked}){differ}: the EE marker is not drawn; "
        "pass the calibration root the episode was built with (--calib)"
    )


def pose_matrices(pose: np.ndarray) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` poses to homogeneous transforms.

    Args:
        pose: (T, 7) positions and xyzw quaternions.

    Returns:
        (T, 4, 4) float64.
    """
    pose = np.asarray(pose, dtype=np.float64).reshape(-1, 7)
    out = np.tile(np.eye(4), (pose.shape[0], 1, 1))  # (T, 4, 4)
    if pose.shape[0]:
        out[:, :3, :3] = Rotation.from_quat(pose[:, 3:7]).as_matrix()
        out[:, :3, 3] = pose[:, :3]
    return out


def project_ee(
    ee_pose: np.ndarray, calib: CalibrationFile, sizes: dict[str, tuple[int, int]]
) -> tuple[dict[str, np.ndarray], list[str]]:
    """Project the gripper marker (EE origin without one) into every calibrated camera, per step.

    A camera whose frames are not at the calibrated size (an export resizes them) gets its pixels
    scaled to the frames: ``u' = (u + 0.5) * W' / W - 0.5``.

    Args:
        ee_pose: (T, 7) FK end-effector poses, base frame, xyzw.
        calib: The episode's calibration.
        sizes: Camera name -> (H, W) of the frames drawn.

    Returns:
        (camera -> (T, 2) float64 pixels with NaN where the point does not project, notes on
        cameras the calibration does not describe).
    """
    T_base_ee = pose_matrices(ee_pose)  # (T, 4, 4)
    marker = calib.calib.gripper_marker
    center = np.asarray(marker.center_in_ee_frame if marker is not None else (0.0, 0.0, 0.0), dtype=np.float64)
    point = T_base_ee[:, :3, :3] @ center + T_base_ee[:, :3, 3]  # (T, 3)
    out: dict[str, np.ndarray] = {}
    notes: list[str] = []
    for name, (h, w) in sizes.items():
        cam = calib.calib.cameras.get(name)
        if not isinstance(cam, CameraCalib):
            notes.append(f"{calib.path}: no camera '{name}' (K, mount) in the calibration: its EE marker is not drawn")
            continue
        fixed = cam.T_base_camera if cam.mount.value == "static" else cam.T_ee_camera
        if fixed is None:
            key = "T_base_camera" if cam.mount.value == "static" else "T_ee_camera"
            notes.append(f"{calib.path}: cameras.{name} has no {key}: its EE marker is not drawn")
            continue
        T_base_cam = camera_poses(cam.mount, T_base_ee, np.asarray(fixed, dtype=np.float64))  # (T, 4, 4)
        uv = project_points(marker_points_in_camera(point, T_base_cam), np.asarray(cam.K), np.asarray(cam.dist))
        scale = np.array([w / cam.width, h / cam.height])  # (2,)
        out[name] = (uv + 0.5) * scale - 0.5  # (T, 2)
    return out, notes


# --- drawing helpers ------------------------------------------------------------------------------
