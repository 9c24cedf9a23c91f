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

import contextlib
import dataclasses
import tempfile
import types
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from tasks.parallel import bounded_map
from tasks.rlds.episode import read_episode
from tasks.rlds.spec import ACTION_DIM, METADATA_TEXT_KEYS, STATE_DIM, RldsSpec, episode_files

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
        # ZLIB: raw float32 bytes, compressed; the default float_list is built value by value in Python
        # (15 s for 800 frames of 256x256) and twice the size. Encoding exists since tfds 4.0.
        obs[depth] = f.Tensor(
            shape=(h, w),
            dtype=np.float32,
            encoding=f.Encoding.ZLIB,
            doc=f"{depth}: depth in metres, 0 = no return, {h}x{w}, nearest-resized.",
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
    WORKERS: int = 1
    PNG_LEVEL: int | None = None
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
            # metadata.json beside dataset_info.json: the mask's names, machine-readable (tfds 4.9.2 reads it too)
            metadata=tfds.core.MetadataDict(
                modality_names=list(spec.modality_names),
                image_sizes={k: list(v) for k, v in spec.image_sizes.items()},
            ),
        )

    def _split_generators(self, dl_manager: tfds.download.DownloadManager) -> dict[str, Any]:
        del dl_manager  # nothing to download: the export is local
        files = episode_files(self.EXPORT_DIR)
        if not files:
            raise FileNotFoundError(f"no episode files under {Path(self.EXPORT_DIR) / 'hdf5'}/{{train,val,test}}/")
        return {split: self._generate_examples(paths) for split, paths in files.items()}

    def _generate_examples(self, paths: list[Path]) -> Iterator[tuple[str, dict[str, Any]]]:
        """Episodes read and PNG-encoded on ``WORKERS`` processes, at most two per worker in memory."""
        yield from bounded_map(read_episode, paths, workers=self.WORKERS, args=(self.SPEC, self.PNG_LEVEL))


def make_builder(
    spec: RldsSpec,
    export_dir: Path | str,
    data_dir: Path | str,
    *,
    release_notes: Mapping[str, str] | None = None,
    workers: int = 1,
    png_level: int | None = None,
) -> DatabuildRlds:
    """A builder for ``spec`` over ``export_dir`` that prepares into ``<data_dir>/<name>/<version>/``.

    Args:
        spec: the dataset spec (its ``name`` and ``version`` become the class's).
        export_dir: the export root (the folder that contains ``hdf5/``).
        data_dir: the TFDS data dir.
        release_notes: version -> note; default one note for ``spec.version``.
        workers: processes reading and PNG-encoding episodes (1: this process only).
        png_level: PNG zlib level of the camera frames when encoded in the workers; None lets
            TFDS encode them (in this process).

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
        "WORKERS": int(workers),
        "PNG_LEVEL": png_level,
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
    workers: int = 1,
    png_level: int | None = None,
    buffer_mb: int = 64,
    zlib_level: int | None = None,
) -> Path:
    """Prepare the RLDS dataset offline; returns ``<data_dir>/<name>/<version>/``.

    Sharding is TFDS's: by serialized size (64 MiB to 1 GiB a shard, up to 1024 shards), so a
    large export is split into many ``<name>-<split>.tfrecord-NNNNN-of-MMMMM`` files on its own.
    ``num_shards`` forces a count for every split (each split then needs that many episodes).
    An existing dataset of the same name and version is reused unless ``overwrite``.

    Args:
        export_dir: the export root (the folder that contains ``hdf5/``).
        data_dir: the TFDS data dir.
        spec: the dataset spec, from ``spec_from_modalities`` or ``spec_from_export``.
        num_shards: shards per split; None lets TFDS choose.
        overwrite: regenerate even when the version already exists.
        workers: processes reading and PNG-encoding episodes (see :func:`make_builder`).
        png_level: PNG zlib level when the workers encode (see :func:`make_builder`).
        buffer_mb: TFDS's in-memory shuffle buffer; beyond it examples spill to disk.
        zlib_level: zlib level of the depth tensors (``Encoding.ZLIB``); None keeps TFDS's (6).
            Any level reads back the same bytes; 3 costs half of 6's time for ~30% more bytes.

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
    builder = make_builder(spec, export_dir, data_dir, workers=workers, png_level=png_level)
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
    with (
        tempfile.TemporaryDirectory(prefix="databuild-rlds-downloads-") as download_dir,
        _shuffle_buffer(buffer_mb),
        _zlib_level(zlib_level),
        _deterministic_examples(),
    ):
        builder.download_and_prepare(download_dir=download_dir, download_config=tfds.download.DownloadConfig(**config))
    return Path(builder.data_dir)


@contextlib.contextmanager
def _deterministic_examples() -> Iterator[None]:
    """Serialize each ``tf.train.Example`` with its feature map in key order while the dataset is written.

    TFDS calls ``SerializeToString()``, whose map order is protobuf's hash order: the same episodes
    gave other bytes in another process, so two builds of the same inputs could not be compared
    by checksum. ``deterministic=True`` writes the same message (every reader parses it alike).
    """
    from tensorflow_datasets.core import example_serializer

    cls = example_serializer.ExampleSerializer
    before = cls.serialize_example

    def serialize_example(self: Any, example: Any) -> Any:
        return self.get_tf_example(example).SerializeToString(deterministic=True)

    cls.serialize_example = serialize_example
    try:
        yield
    finally:
        cls.serialize_example = before


@contextlib.contextmanager
def _zlib_level(level: int | None) -> Iterator[None]:
    """Compress ``Encoding.ZLIB`` tensors at ``level`` while the dataset is written (None: TFDS's default).

    TFDS calls ``zlib.compress(bytes)`` (level 6) in its writer's one process, the serial part of the
    RLDS export; the stream format does not depend on the level, so every reader is unaffected.
    """
    if level is None:
        yield
        return
    import zlib

    from tensorflow_datasets.core.features import tensor_feature

    before = tensor_feature.zlib
    tensor_feature.zlib = types.SimpleNamespace(
        compress=lambda data: zlib.compress(data, level), decompress=zlib.decompress
    )
    try:
        yield
    finally:
        tensor_feature.zlib = before


@contextlib.contextmanager
def _shuffle_buffer(megabytes: int) -> Iterator[None]:
    """Cap TFDS's in-memory shuffle buffer (1 GB in 4.9.2 and 4.9.10) at ``megabytes``.

    TFDS holds every serialized example of a split in memory until the buffer is full and only
    then spills to bucket files on disk; the cap keeps the writer's memory bounded whatever the
    dataset size. The buffer size is a module constant, read when examples are added.
    """
    from tensorflow_datasets.core import shuffle

    before = shuffle.MAX_MEM_BUFFER_SIZE
    shuffle.MAX_MEM_BUFFER_SIZE = int(megabytes) << 20
    try:
        yield
    finally:
        shuffle.MAX_MEM_BUFFER_SIZE = before


def read_back(dataset_dir: Path | str, split: str = "train") -> Any:
    """The prepared dataset's ``split`` as a ``tf.data.Dataset``, without the builder code.

    Args:
        dataset_dir: ``<data_dir>/<name>/<version>/``.
        split: a TFDS split expression (``"train"``, ``"val"``, ``"train[:2]"``...).

    Returns:
        The ``tf.data.Dataset`` of episodes.
    """
    return tfds.builder_from_directory(str(dataset_dir)).as_dataset(split=split)
