"""RLDS export: a TFDS ``GeneratorBasedBuilder`` over the HDF5 export episodes (contract 2.2).

One HDF5 episode (``<export>/hdf5/<split>/<episode_id>.h5``) becomes one RLDS episode: a
``steps`` sub-dataset (observation, action, language, ``is_first``/``is_last``/``is_terminal``,
reward, discount) and an ``episode_metadata`` dict, the layout the Octo and OpenVLA loaders
read. The prepared dataset lands at ``<data_dir>/<name>/<version>/``, the directory
``tfds.builder(name, data_dir=data_dir)`` and ``tfds.builder_from_directory`` expect.

Only TFDS API that tfds 4.9.2 already has is used (no ``optional=`` features, no
``nondeterministic_order``), and nothing here reaches the network: GCS lookups are disabled
and the builder downloads nothing (``_split_generators`` reads local files only).
"""

from __future__ import annotations

import dataclasses
import json
import re
import tempfile
import types
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import tensorflow_datasets as tfds
from PIL import Image

from tasks.vocab import Split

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
        tfds.core.Version(self.version)  # raises ValueError on anything but MAJOR.MINOR.PATCH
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


def _text(value: Any) -> str:
    """A str from an h5py string (which reads back as bytes or str depending on how it was written)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _text(value[()])
    return str(value)


def _texts(ds: h5py.Dataset) -> list[str]:
    return [_text(v) for v in np.asarray(ds[()], dtype=object).reshape(-1)]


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
        modality_names = tuple(_text(n) for n in f["modality_mask"].attrs["names"])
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


# --------------------------------------------------------------------------- features


def features_dict(spec: RldsSpec) -> tfds.features.FeaturesDict:
    """The RLDS features: ``steps`` (a nested ``tfds.features.Dataset``) and ``episode_metadata``.

    Images are PNG (lossless); depth, vectors and actions float32 tensors; text UTF-8.

    Args:
        spec: the dataset spec.

    Returns:
        The features dict.
    """
    f = tfds.features
    obs: dict[str, Any] = {}
    for cam in spec.camera_names:
        h, w = spec.image_sizes[cam]
        obs[cam] = f.Image(
            shape=(h, w, 3), dtype=np.uint8, encoding_format="png", doc=f"{cam}: RGB camera, {h}x{w}, lanczos-resized."
        )
    for depth in spec.depth_names:
        h, w = spec.image_sizes[depth]
        obs[depth] = f.Tensor(
            shape=(h, w), dtype=np.float32, doc=f"{depth}: depth in metres, 0 = no return, {h}x{w}, nearest-resized."
        )
    for vec, dim in spec.vector_dims.items():
        obs[vec] = f.Tensor(shape=(dim,), dtype=np.float32, doc=f"{vec}: ({dim},) vector observation.")
    obs["state"] = f.Tensor(
        shape=(STATE_DIM,), dtype=np.float32, doc="End-effector pose in the base frame [x, y, z, qx, qy, qz, qw]."
    )
    obs["modality_mask"] = f.Tensor(
        shape=(len(spec.modality_names),),
        dtype=np.bool_,
        doc="True where the episode recorded the modality (else it is zeros); order: " + ", ".join(spec.modality_names),
    )
    step = {
        "observation": f.FeaturesDict(obs),
        "action": f.Tensor(
            shape=(ACTION_DIM,), dtype=np.float32, doc="Delta EE action [dx, dy, dz, droll, dpitch, dyaw, gripper]."
        ),
        "action_joint": f.Tensor(shape=(spec.n_joints,), dtype=np.float32, doc="Joint-space action."),
        "language_instruction": f.Text(doc="Tier 1 task instruction (the same on every step)."),
        "language_narration": f.Text(doc="Tier 2 narration in force at this step; empty where none."),
        "language_narration_sources": f.Text(doc="Who/what the narration came from; empty where none."),
        "language_narration_mask": f.Scalar(dtype=np.bool_, doc="True where the step has a narration."),
        "language_caption": f.Text(doc="Tier 3 caption in force at this step; empty where none."),
        "language_caption_model": f.Text(doc="The model that wrote the caption; empty where none."),
        "language_caption_mask": f.Scalar(dtype=np.bool_, doc="True where the step has a caption."),
        "language_relevance": f.Scalar(dtype=np.float32, doc="Relevance of the language to the step; NaN where none."),
        "timestamp_ns": f.Scalar(dtype=np.int64, doc="Step time in nanoseconds."),
        "is_first": f.Scalar(dtype=np.bool_, doc="True on the first step."),
        "is_last": f.Scalar(dtype=np.bool_, doc="True on the last step."),
        "is_terminal": f.Scalar(dtype=np.bool_, doc="True on the last step of a successful episode."),
        "reward": f.Scalar(dtype=np.float32, doc="1.0 on the last step of a successful episode, else 0.0."),
        "discount": f.Scalar(dtype=np.float32, doc="Always 1.0."),
    }
    metadata = {key: f.Text(doc=f"Metadata {key}; empty if null.") for key in METADATA_TEXT_KEYS}
    metadata["calibration_revision"] = f.Scalar(dtype=np.int64, doc="Calibration revision; -1 if null.")
    metadata["success"] = f.Scalar(dtype=np.bool_, doc="Whether the episode succeeded.")
    metadata["metadata_json"] = f.Text(doc="The export's full /metadata JSON, verbatim.")
    return f.FeaturesDict({"steps": f.Dataset(step), "episode_metadata": f.FeaturesDict(metadata)})


# --------------------------------------------------------------------------- resizing


def resize_rgb(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize one (H, W, 3) uint8 RGB image to ``size`` = (H, W) with Lanczos (antialiased).

    An image already at ``size`` is returned unchanged (bit-exact).

    Args:
        image: (H, W, 3) uint8.
        size: target (H, W).

    Returns:
        (H', W', 3) uint8.
    """
    if image.shape[:2] == tuple(size):
        return np.ascontiguousarray(image, dtype=np.uint8)
    pil = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8), mode="RGB")
    return np.asarray(pil.resize((size[1], size[0]), Image.Resampling.LANCZOS), dtype=np.uint8)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize one (H, W) float32 depth map to ``size`` = (H, W) with nearest neighbour.

    Nearest, not an interpolating filter: a hole (0, no return) next to a real depth would
    otherwise be blended into it and yield depths that exist nowhere in the scene (a "flying
    pixel" halfway between the object and 0 m), and a hole's border would no longer be 0.
    Nearest keeps every output value one of the input values, holes exactly 0.

    Args:
        depth: (H, W) float32 metres.
        size: target (H, W).

    Returns:
        (H', W') float32.
    """
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if depth.shape == tuple(size):
        return depth
    pil = Image.fromarray(depth, mode="F")
    return np.asarray(pil.resize((size[1], size[0]), Image.Resampling.NEAREST), dtype=np.float32)


# --------------------------------------------------------------------------- episodes


def _metadata_fields(meta: Mapping[str, Any], path: Path) -> dict[str, Any]:
    missing = [k for k in (*METADATA_TEXT_KEYS, "calibration_revision", "success") if k not in meta]
    if missing:
        raise KeyError(f"{path}: /metadata lacks {missing}")
    out: dict[str, Any] = {}
    for key in METADATA_TEXT_KEYS:
        value = meta[key]
        out[key] = "" if value is None else value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    revision = meta["calibration_revision"]
    out["calibration_revision"] = -1 if revision is None else int(revision)
    out["success"] = bool(meta["success"])
    return out


def _language(f: h5py.File, T: int) -> dict[str, Any]:
    """The per-step language arrays; an export without ``/language`` gets empty strings and False masks."""
    lang = f["language"] if "language" in f else {}
    out: dict[str, Any] = {}
    for key in ("narration", "narration_sources", "caption", "caption_model"):
        out[key] = _texts(lang[key]) if key in lang else [""] * T
    for key in ("narration_mask", "caption_mask"):
        out[key] = np.asarray(lang[key][()], dtype=bool) if key in lang else np.zeros(T, bool)
    out["relevance"] = (
        np.asarray(lang["relevance"][()], dtype=np.float32) if "relevance" in lang else np.full(T, np.nan, np.float32)
    )
    for key, value in out.items():
        if len(value) != T:
            raise ValueError(f"{f.filename}: /language/{key} has {len(value)} entries for {T} steps")
    return out


def read_episode(path: Path | str, spec: RldsSpec) -> tuple[str, dict[str, Any]]:
    """One export episode as a TFDS example of :func:`features_dict` (images and depth resized).

    Args:
        path: the episode's ``.h5``.
        spec: the dataset spec (the episode must carry its modalities, in its mask order).

    Returns:
        ``(episode_id, example)``.

    Raises:
        ValueError: when the episode does not match the spec or its file name.
    """
    path = Path(path)
    with h5py.File(path, "r") as f:
        metadata_json = _text(f["metadata"][()])
        meta = json.loads(metadata_json)
        episode_id = str(meta.get("episode_id"))
        if episode_id != path.stem:
            raise ValueError(f"{path}: metadata episode_id {episode_id!r} is not the file name")
        names = tuple(_text(n) for n in f["modality_mask"].attrs["names"])
        if names != spec.modality_names:
            raise ValueError(f"{path}: modality_mask names {names} differ from the spec's {spec.modality_names}")
        mask = np.asarray(f["modality_mask"][()], dtype=bool).reshape(-1)
        if mask.shape != (len(names),):
            raise ValueError(f"{path}: modality_mask has {mask.shape[0]} entries for {len(names)} names")
        T = int(f["timestamps_ns"].shape[0])
        if T == 0:
            raise ValueError(f"{path}: episode has no steps")
        timestamps = np.asarray(f["timestamps_ns"][()], dtype=np.int64)
        obs = f["observations"]
        missing = [n for n in (*spec.image_sizes, *spec.vector_dims, "state") if n not in obs]
        if missing:
            raise ValueError(f"{path}: /observations lacks {missing}")
        short = {n: obs[n].shape[0] for n in spec.image_sizes if obs[n].shape[0] != T}
        if short:
            raise ValueError(f"{path}: images with a frame count other than T={T}: {short}")
        vectors = {n: np.asarray(obs[n][()], dtype=np.float32).reshape(T, -1) for n in spec.vector_dims}
        for n, dim in spec.vector_dims.items():
            if vectors[n].shape[1] != dim:
                raise ValueError(f"{path}: {n} has {vectors[n].shape[1]} dims, the spec {dim}")
        state = np.asarray(obs["state"][()], dtype=np.float32)
        actions = np.asarray(f["actions"][()], dtype=np.float32)
        action_joint = np.asarray(f["action_joint"][()], dtype=np.float32)
        if (
            state.shape != (T, STATE_DIM)
            or actions.shape != (T, ACTION_DIM)
            or action_joint.shape != (T, spec.n_joints)
        ):
            raise ValueError(f"{path}: state {state.shape}, actions {actions.shape}, action_joint {action_joint.shape}")
        instruction = _text(f.attrs.get("language_instruction", ""))
        lang = _language(f, T)
        fields = _metadata_fields(meta, path)
        success = fields["success"]
        steps = []
        for t in range(T):
            last = t == T - 1
            observation: dict[str, Any] = {
                cam: resize_rgb(obs[cam][t], spec.image_sizes[cam]) for cam in spec.camera_names
            }
            observation.update({d: resize_depth(obs[d][t], spec.image_sizes[d]) for d in spec.depth_names})
            observation.update({n: v[t] for n, v in vectors.items()})
            observation["state"] = state[t]
            observation["modality_mask"] = mask
            steps.append(
                {
                    "observation": observation,
                    "action": actions[t],
                    "action_joint": action_joint[t],
                    "language_instruction": instruction,
                    "language_narration": lang["narration"][t],
                    "language_narration_sources": lang["narration_sources"][t],
                    "language_narration_mask": bool(lang["narration_mask"][t]),
                    "language_caption": lang["caption"][t],
                    "language_caption_model": lang["caption_model"][t],
                    "language_caption_mask": bool(lang["caption_mask"][t]),
                    "language_relevance": np.float32(lang["relevance"][t]),
                    "timestamp_ns": np.int64(timestamps[t]),
                    "is_first": t == 0,
                    "is_last": last,
                    "is_terminal": last and success,
                    "reward": np.float32(1.0 if last and success else 0.0),
                    "discount": np.float32(1.0),
                }
            )
    return episode_id, {"steps": steps, "episode_metadata": {**fields, "metadata_json": metadata_json}}


# --------------------------------------------------------------------------- builder


def _disable_gcs() -> None:
    """Switch off TFDS's GCS lookups (dataset info and prepared data on gs://tfds-data).

    The installed tfds 4.9.10 ships with them off (``gcs_utils._is_gcs_disabled = True``); older
    releases had them on (off only on Windows), and a builder's constructor then probes
    ``gs://tfds-data/dataset_info/<name>``. There is no public switch, so the module flag is set.
    """
    try:
        from tensorflow_datasets.core.utils import gcs_utils
    except ImportError:  # pragma: no cover - layout of some other TFDS release
        return
    if hasattr(gcs_utils, "_is_gcs_disabled"):
        gcs_utils._is_gcs_disabled = True


class DatabuildRlds(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """RLDS episodes from a databuild HDF5 export.

    Use :func:`make_builder`: it makes a subclass per spec that carries the dataset ``name``,
    ``VERSION``, ``RELEASE_NOTES``, the spec and the export directory (TFDS reads the name and
    version from the class). The subclasses are not added to TFDS's global registry, so many
    specs (and one spec twice) can be built in one process.
    """

    SPEC: RldsSpec
    EXPORT_DIR: Path
    VERSION = tfds.core.Version("0.0.0")
    # No code files beside the builder, so no checksums.tsv is looked for (nothing is downloaded).
    # Also sidesteps tfds 4.9.10's ``code_path``, which for a builder in a regular package
    # evaluates ``importlib_resources.abc.Traversable`` and so needs the ``importlib_resources``
    # backport that TFDS only declares for Python < 3.9 (ModuleNotFoundError on 3.11).
    code_path = None

    def _info(self) -> tfds.core.DatasetInfo:
        spec = self.SPEC
        sizes = ", ".join(f"{k} {h}x{w}" for k, (h, w) in spec.image_sizes.items())
        return tfds.core.DatasetInfo(
            builder=self,
            description=(
                f"databuild RLDS export {spec.name} {spec.version}: one episode per export HDF5 file, "
                f"modalities {', '.join(spec.modality_names)} (images {sizes}; see modality_mask for what each "
                "episode recorded). Actions are 7-D delta EE, state the EE pose xyzw; reward 1 on the last step "
                "of a successful episode."
            ),
            features=features_dict(spec),
            supervised_keys=None,
        )

    def _split_generators(self, dl_manager: tfds.download.DownloadManager) -> dict[str, Any]:
        del dl_manager  # nothing to download: the export is local
        files = episode_files(self.EXPORT_DIR)
        if not files:
            raise FileNotFoundError(f"no episode files under {Path(self.EXPORT_DIR) / 'hdf5'}/{{train,val,test}}/")
        return {split: self._generate_examples(paths) for split, paths in files.items()}

    def _generate_examples(self, paths: list[Path]) -> Iterator[tuple[str, dict[str, Any]]]:
        """One episode at a time: only the episode being encoded is in memory."""
        for path in paths:
            yield read_episode(path, self.SPEC)


def make_builder(
    spec: RldsSpec,
    export_dir: Path | str,
    data_dir: Path | str,
    *,
    release_notes: Mapping[str, str] | None = None,
) -> DatabuildRlds:
    """A builder for ``spec`` over ``export_dir`` that prepares into ``<data_dir>/<name>/<version>/``.

    Args:
        spec: the dataset spec (its ``name`` and ``version`` become the class's).
        export_dir: the export root (the folder that contains ``hdf5/``).
        data_dir: the TFDS data dir.
        release_notes: version -> note; default one note for ``spec.version``.

    Returns:
        The builder (not yet prepared).
    """
    _disable_gcs()
    attrs = {
        "__module__": __name__,
        "__doc__": f"RLDS dataset {spec.name} from the databuild export {export_dir}.",
        "name": spec.name,
        "VERSION": tfds.core.Version(spec.version),
        "RELEASE_NOTES": dict(release_notes or {spec.version: "RLDS export of the databuild HDF5 episodes."}),
        "SPEC": spec,
        "EXPORT_DIR": Path(export_dir),
    }
    cls = types.new_class(
        f"DatabuildRlds_{spec.name}",
        (DatabuildRlds,),
        {"skip_registration": True},
        lambda ns: ns.update(attrs),
    )
    return cls(data_dir=str(data_dir))


def write_rlds(
    export_dir: Path | str,
    data_dir: Path | str,
    spec: RldsSpec,
    *,
    num_shards: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Prepare the RLDS dataset offline; returns ``<data_dir>/<name>/<version>/``.

    Sharding is TFDS's: by serialized size (64 MiB to 1 GiB a shard, up to 1024 shards), so a
    large export is split into many ``<name>-<split>.tfrecord-NNNNN-of-MMMMM`` files on its own.
    ``num_shards`` forces a count for every split (each split then needs that many episodes).
    An existing dataset of the same name and version is reused unless ``overwrite``.

    Args:
        export_dir: the export root (the folder that contains ``hdf5/``).
        data_dir: the TFDS data dir.
        spec: the dataset spec, e.g. from :func:`spec_from_export`.
        num_shards: shards per split; None lets TFDS choose.
        overwrite: regenerate even when the version already exists.

    Returns:
        The dataset directory.

    Raises:
        FileNotFoundError: when the export has no episode file.
        ValueError: when a split has fewer episodes than ``num_shards``.
    """
    files = episode_files(export_dir)
    if not files:
        raise FileNotFoundError(f"no episode files under {Path(export_dir) / 'hdf5'}/{{train,val,test}}/")
    if num_shards is not None:
        small = {s: len(p) for s, p in files.items() if len(p) < num_shards}
        if num_shards < 1 or small:
            raise ValueError(f"num_shards={num_shards} needs >= that many episodes in every split; have {small}")
    builder = make_builder(spec, export_dir, data_dir)
    config: dict[str, Any] = {
        "try_download_gcs": False,
        "compute_stats": tfds.download.ComputeStatsMode.SKIP,
        "download_mode": (
            tfds.download.GenerateMode.FORCE_REDOWNLOAD
            if overwrite
            else tfds.download.GenerateMode.REUSE_DATASET_IF_EXISTS
        ),
    }
    if num_shards is not None:
        if "num_shards" not in {fl.name for fl in dataclasses.fields(tfds.download.DownloadConfig)}:
            raise ValueError("this TFDS release's DownloadConfig has no num_shards")
        config["num_shards"] = num_shards
    # TFDS makes <download_dir>/extracted even when nothing is downloaded: keep it out of data_dir.
    with tempfile.TemporaryDirectory(prefix="databuild-rlds-downloads-") as download_dir:
        builder.download_and_prepare(download_dir=download_dir, download_config=tfds.download.DownloadConfig(**config))
    return Path(builder.data_dir)


def read_back(dataset_dir: Path | str, split: str = "train") -> Any:
    """The prepared dataset's ``split`` as a ``tf.data.Dataset``, without the builder code.

    Args:
        dataset_dir: ``<data_dir>/<name>/<version>/``.
        split: a TFDS split expression (``"train"``, ``"val"``, ``"train[:2]"``...).

    Returns:
        The ``tf.data.Dataset`` of episodes.
    """
    return tfds.builder_from_directory(str(dataset_dir)).as_dataset(split=split)
