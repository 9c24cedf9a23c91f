"""What an RLDS dataset holds (its name, version, modalities and their shapes), without tensorflow.

The spec comes from ``conf/modalities.yaml`` (:func:`spec_from_modalities`, what a build uses)
or, for an export made elsewhere, from its first episode file (:func:`spec_from_export`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tasks.modality_spec import ModalitySpec
from tasks.vocab import ModalityKind, Split

#: Target (H, W) of a camera when the caller names none; cameras whose name contains "wrist" get
#: :data:`WRIST_IMAGE_SIZE` (the sizes Octo's primary and wrist tokenizers are trained at).
DEFAULT_IMAGE_SIZE: tuple[int, int] = (256, 256)
WRIST_IMAGE_SIZE: tuple[int, int] = (128, 128)

STATE_DIM = 7  # [x, y, z, qx, qy, qz, qw]
ACTION_DIM = 7  # [dx, dy, dz, droll, dpitch, dyaw, gripper]

#: Observation keys that are not modalities of the spec (a modality must not take these names).
RESERVED_OBSERVATION_KEYS = ("state", "modality_mask")

#: Metadata keys copied into ``episode_metadata`` (plus the full JSON as ``metadata_json``).
METADATA_TEXT_KEYS = ("episode_id", "task_id", "robot", "calibration_id", "urdf_sha256")

_NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_]*$")  # TFDS dataset names are snake_case
_VERSION_PATTERN = re.compile(r"^\d+\.\d+\.\d+$")  # what tfds.core.Version accepts


@dataclass(frozen=True)
class RldsSpec:
    """What the RLDS dataset holds: its name and version, and every modality's name and shape.

    Attributes:
        name: TFDS dataset name (snake_case), e.g. ``"databuild_demo"``.
        version: semantic version ``"MAJOR.MINOR.PATCH"``; a changed dataset needs a new one.
        image_sizes: target ``(H, W)`` of every image-like modality: each RGB camera and each
            depth map (the names in ``depth_names``); the other keys are the cameras.
        depth_names: the depth modalities, (H, W) float32 metres, 0 where there is no return.
        vector_dims: vector observation name -> its length (``joint_positions``: 7, ...).
        modality_names: the export's ``/modality_mask`` names, in mask order.
        n_joints: length of ``action_joint``.
    """

    name: str
    version: str
    image_sizes: dict[str, tuple[int, int]]
    depth_names: tuple[str, ...]
    vector_dims: dict[str, int]
    modality_names: tuple[str, ...]
    n_joints: int

    def __post_init__(self) -> None:
        """Reject what TFDS or the layout would refuse later with a less helpful message.

        Raises:
            ValueError: on a name that is not snake_case, an invalid version, a depth map without
                a size, a non-positive size or dimension, or a modality with a reserved name.
        """
        if not _NAME_PATTERN.match(self.name):
            raise ValueError(f"dataset name {self.name!r} must be snake_case ([a-z][a-z0-9_]*) for TFDS")
        if not _VERSION_PATTERN.match(self.version):
            raise ValueError(f"version {self.version!r} must be MAJOR.MINOR.PATCH")
        missing = [d for d in self.depth_names if d not in self.image_sizes]
        if missing:
            raise ValueError(f"depth maps {missing} have no target size in image_sizes")
        for key, (h, w) in self.image_sizes.items():
            if int(h) <= 0 or int(w) <= 0:
                raise ValueError(f"{key}: target size must be positive, got {(h, w)}")
        if any(d <= 0 for d in self.vector_dims.values()) or self.n_joints <= 0:
            raise ValueError(f"vector dims and n_joints must be positive: {self.vector_dims}, {self.n_joints}")
        clash = [n for n in (*self.image_sizes, *self.vector_dims) if n in RESERVED_OBSERVATION_KEYS]
        if clash:
            raise ValueError(f"modalities {clash} use reserved observation keys {RESERVED_OBSERVATION_KEYS}")

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The RGB cameras: the image-sized modalities that are not depth maps."""
        return tuple(n for n in self.image_sizes if n not in self.depth_names)


# --------------------------------------------------------------------------- export files


def episode_files(export_dir: Path | str) -> dict[str, list[Path]]:
    """The export's episode files per split, sorted, for every split folder that holds any.

    Args:
        export_dir: the export root (the folder that contains ``hdf5/``).

    Returns:
        split name -> sorted ``.h5`` paths, in train, val, test order; empty splits are left out.
    """
    root = Path(export_dir) / "hdf5"
    out: dict[str, list[Path]] = {}
    for split in Split:
        files = sorted((root / split.value).glob("*.h5")) if (root / split.value).is_dir() else []
        if files:
            out[split.value] = files
    return out


def text(value: Any) -> str:
    """A str from an h5py string (which reads back as bytes or str depending on how it was written)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return text(value[()])
    return str(value)


def texts(ds: h5py.Dataset) -> list[str]:
    """Every string of a 1-D h5py string dataset, as str."""
    return [text(v) for v in np.asarray(ds[()], dtype=object).reshape(-1)]


def _default_size(name: str, image_sizes: Mapping[str, tuple[int, int]]) -> tuple[int, int]:
    """Default target of one image: depth ``depth_X`` follows camera ``rgb_X`` (it is registered to it)."""
    if name.startswith("depth_") and f"rgb_{name[len('depth_') :]}" in image_sizes:
        return image_sizes[f"rgb_{name[len('depth_') :]}"]
    return WRIST_IMAGE_SIZE if "wrist" in name else DEFAULT_IMAGE_SIZE


def spec_from_export(
    export_dir: Path | str,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    *,
    name: str = "databuild",
    version: str = "1.0.0",
) -> RldsSpec:
    """Derive the spec from the export's first episode file (train, then val, then test).

    Modality names and order come from ``/modality_mask``'s ``names`` attribute; an observation
    (T, H, W, 3) is a camera, (T, H, W) a depth map, (T, d) a vector. Cameras default to 256x256,
    those with "wrist" in the name to 128x128; a depth map ``depth_X`` defaults to the size of
    camera ``rgb_X`` so the two stay pixel-registered.

    Args:
        export_dir: the export root (the folder that contains ``hdf5/``).
        image_sizes: target ``(H, W)`` per camera or depth name, overriding the defaults.
        name: the TFDS dataset name (snake_case).
        version: the dataset version.

    Returns:
        The spec.

    Raises:
        FileNotFoundError: when the export has no episode file.
        ValueError: on an observation whose shape is none of the above.
    """
    files = episode_files(export_dir)
    if not files:
        raise FileNotFoundError(f"no episode files under {Path(export_dir) / 'hdf5'}/{{train,val,test}}/")
    first = next(iter(files.values()))[0]
    overrides = {k: (int(v[0]), int(v[1])) for k, v in (image_sizes or {}).items()}
    with h5py.File(first, "r") as f:
        modality_names = tuple(text(n) for n in f["modality_mask"].attrs["names"])
        obs = f["observations"]
        order = [n for n in modality_names if n in obs] + sorted(
            n for n in obs if n not in modality_names and n not in RESERVED_OBSERVATION_KEYS
        )
        cameras: list[str] = []
        depths: list[str] = []
        vectors: dict[str, int] = {}
        for key in order:
            shape = obs[key].shape
            if len(shape) == 4 and shape[-1] == 3:
                cameras.append(key)
            elif len(shape) == 3:
                depths.append(key)
            elif len(shape) == 2:
                vectors[key] = int(shape[1])
            else:
                raise ValueError(
                    f"{first.name}: /observations/{key} has shape {shape}; expected (T,H,W,3), (T,H,W), (T,d)"
                )
        n_joints = int(f["action_joint"].shape[1])
    sizes: dict[str, tuple[int, int]] = {}
    for key in cameras:
        sizes[key] = overrides.get(key, _default_size(key, sizes))
    for key in depths:
        sizes[key] = overrides.get(key, _default_size(key, sizes))
    return RldsSpec(
        name=name,
        version=version,
        image_sizes=sizes,
        depth_names=tuple(depths),
        vector_dims=vectors,
        modality_names=modality_names,
        n_joints=n_joints,
    )


def spec_from_modalities(
    modalities: ModalitySpec, shapes: Mapping[str, tuple[int, ...]], *, name: str, version: str
) -> RldsSpec:
    """The RLDS spec generated from the modality spec, for the modalities the export carries.

    Args:
        modalities: the union modality spec (``conf/modalities.yaml``).
        shapes: exported per-sample shape of each modality some episode has (the HDF5 export's
            ``dataset_shapes``); images and depth are at their ``export_size`` there.
        name: the TFDS dataset name (snake_case).
        version: the dataset version.

    Returns:
        The spec; its modalities in spec order (the modality mask's order).

    Raises:
        ValueError: when ``joint_positions`` (which sizes ``action_joint``) is not exported.
    """
    sizes: dict[str, tuple[int, int]] = {}
    depths: list[str] = []
    vectors: dict[str, int] = {}
    names = tuple(m.name for m in modalities.modalities if m.name in shapes)
    for m in modalities.modalities:
        if m.name not in shapes:
            continue
        shape = tuple(int(s) for s in shapes[m.name])
        if m.kind == ModalityKind.VECTOR:
            vectors[m.name] = int(np.prod(shape))
        else:
            sizes[m.name] = (shape[0], shape[1])
            if m.kind == ModalityKind.DEPTH:
                depths.append(m.name)
    if "joint_positions" not in vectors:
        raise ValueError("the export has no joint_positions: it sizes action_joint; it is a required modality")
    return RldsSpec(
        name=name,
        version=version,
        image_sizes=sizes,
        depth_names=tuple(depths),
        vector_dims=vectors,
        modality_names=names,
        n_joints=vectors["joint_positions"],
    )
