"""RLDS export: a TFDS ``GeneratorBasedBuilder`` over the HDF5 export episodes (contract 2.2).

One HDF5 episode (``<export>/hdf5/<split>/<episode_id>.h5``) becomes one RLDS episode: a
``steps`` sub-dataset (observation, action, language, ``is_first``/``is_last``/``is_terminal``,
reward, discount) and an ``episode_metadata`` dict, the layout the Octo and OpenVLA loaders
read. The prepared dataset lands at ``<data_dir>/<name>/<version>/``, the directory
``tfds.builder(name, data_dir=data_dir)`` and ``tfds.builder_from_directory`` expect.

The dataset is written the way TFDS documents for records made outside its own writer: every
episode is encoded by TFDS's feature connectors and serializer (:class:`EpisodeSerializer`)
into a one-record TFRecord file, shards are those files concatenated, and the builder's own
``DatasetInfo`` (features, description, metadata, split infos) is written beside them
(:func:`assemble`). The build caches the one-record files per episode, so a rebuild after a
calibration fix encodes only the episodes it changed. The builder also prepares the same
dataset through TFDS's ``download_and_prepare`` (a test compares the two).

Only TFDS API that tfds 4.9.2 already has is used (no ``optional=`` features, no
``nondeterministic_order``), and nothing here reaches the network: GCS lookups are disabled
and the builder downloads nothing (``_split_generators`` reads local files only).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import types
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from tasks.deflate import compress
from tasks.parallel import bounded_map
from tasks.rlds.episode import read_episode
from tasks.rlds.spec import ACTION_DIM, METADATA_TEXT_KEYS, STATE_DIM, RldsSpec, episode_files
from tasks.rlds.tfrecord import write_record_file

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

    With GCS off, ``DatasetInfo.initialize_from_bucket`` (what a builder's constructor calls for a
    version not prepared yet) finds nothing to fetch, but first makes a ``/tmp/tmp*tfds`` directory
    it never removes: one more per RLDS export, every night. It becomes a no-op here.
    """
    try:
        from tensorflow_datasets.core import dataset_info
        from tensorflow_datasets.core.utils import gcs_utils
    except ImportError:  # pragma: no cover - layout of some other TFDS release
        return
    if hasattr(gcs_utils, "_is_gcs_disabled"):
        gcs_utils._is_gcs_disabled = True
    if getattr(gcs_utils, "_is_gcs_disabled", False) and hasattr(dataset_info.DatasetInfo, "initialize_from_bucket"):
        dataset_info.DatasetInfo.initialize_from_bucket = _nothing_in_the_bucket


def _nothing_in_the_bucket(self: Any) -> None:
    """``DatasetInfo.initialize_from_bucket`` with GCS off: there is no bucket to read."""


class DatabuildRlds(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """RLDS episodes from a databuild HDF5 export.

    Use :func:`make_builder`: it makes a subclass per spec that carries the dataset ``name``,
    ``VERSION``, ``RELEASE_NOTES``, the spec and the export directory (TFDS reads the name and
    version from the class). The subclasses are not added to TFDS's global registry, so many
    specs (and one spec twice) can be built in one process.
    """

    SPEC: RldsSpec
    EXPORT_DIR: Path | None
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
        if self.EXPORT_DIR is None:
            raise ValueError("this builder was made without an export_dir: it has nothing to prepare")
        files = episode_files(self.EXPORT_DIR)
        if not files:
            raise FileNotFoundError(f"no episode files under {Path(self.EXPORT_DIR) / 'hdf5'}/{{train,val,test}}/")
        return {split: self._generate_examples(paths) for split, paths in files.items()}

    def _generate_examples(self, paths: list[Path]) -> Iterator[tuple[str, dict[str, Any]]]:
        """Episodes read and PNG-encoded on ``WORKERS`` processes, at most two per worker in memory."""
        yield from bounded_map(read_episode, paths, workers=self.WORKERS, args=(self.SPEC, self.PNG_LEVEL))


def make_builder(
    spec: RldsSpec,
    export_dir: Path | str | None,
    data_dir: Path | str,
    *,
    release_notes: Mapping[str, str] | None = None,
    workers: int = 1,
    png_level: int | None = None,
) -> DatabuildRlds:
    """A builder for ``spec`` over ``export_dir`` that prepares into ``<data_dir>/<name>/<version>/``.

    Args:
        spec: the dataset spec (its ``name`` and ``version`` become the class's).
        export_dir: the export root (the folder that contains ``hdf5/``); None for a builder
            whose ``info`` only is wanted (:func:`assemble`).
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
        "EXPORT_DIR": None if export_dir is None else Path(export_dir),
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


#: Bytes a TFRecord file adds around each record (length, its CRC, the data's CRC).
RECORD_OVERHEAD = 16
_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"  # TFDS's default file names


class EpisodeSerializer:
    """Episodes (:func:`read_episode`'s examples) as ``tf.train.Example`` bytes of the RLDS features.

    TFDS's own encoding (``FeaturesDict.encode_example``: PNG of arrays, ZLIB of depth) and its
    example serializer, with the feature map written in key order (``deterministic=True``): the
    same episode gives the same bytes in any process, so records can be cached and builds compared
    by checksum (protobuf's default map order is its hash order, which differs between processes).
    """

    def __init__(self, spec: RldsSpec, zlib_level: int | None = None):
        from tensorflow_datasets.core import example_serializer

        self.features = features_dict(spec)
        self._serializer = example_serializer.ExampleSerializer(self.features.get_serialized_info())
        self._zlib_level = zlib_level

    def __call__(self, example: Mapping[str, Any]) -> bytes:
        """The serialized ``tf.train.Example`` of one episode."""
        with _zlib_level(self._zlib_level):
            encoded = self.features.encode_example(example)
        return self._serializer.get_tf_example(encoded).SerializeToString(deterministic=True)


def serialize_episodes(
    paths: list[Path], spec: RldsSpec, *, workers: int = 1, png_level: int | None = None, zlib_level: int | None = None
) -> Iterator[tuple[Path, str, bytes]]:
    """``(path, episode_id, serialized example)`` of every export episode, in order.

    Episodes are read (and with ``png_level`` PNG-encoded) on ``workers`` processes, at most two
    per worker in memory; TFDS encodes the rest and serializes in this process.
    """
    encode = EpisodeSerializer(spec, zlib_level)
    examples = bounded_map(read_episode, paths, workers=workers, args=(spec, png_level))
    for path, (eid, example) in zip(paths, examples, strict=True):
        yield path, eid, encode(example)


def episode_order(episode_id: str) -> str:
    """Examples sit in their split's shards in the order of a hash of their id (TFDS shuffles by key hash)."""
    return hashlib.sha256(episode_id.encode()).hexdigest()


def shard_ranges(sizes: list[int], num_shards: int | None = None) -> list[tuple[int, int]]:
    """``(start, stop)`` of the records in each shard, in order: as many shards as TFDS's own writer makes.

    TFDS's rule (``ShardConfig.calculate_number_shards``: shards of 64 MiB to 1 GiB, a power of two
    up to 512 or a multiple of 1024, never more than the examples) on the split's serialized size,
    and its even split by example count (``get_shard_boundaries``); ``num_shards`` overrides the count.
    """
    from tensorflow_datasets.core.utils import shard_utils

    payload = sum(sizes) - RECORD_OVERHEAD * len(sizes)  # TFDS counts the serialized examples, then adds its own
    n = num_shards or shard_utils.ShardConfig.calculate_number_shards(payload, len(sizes))
    bounds = [0, *shard_utils.get_shard_boundaries(len(sizes), n)]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _write_shard(dest: Path, sources: list[Path]) -> None:
    """One shard from one-record files: a hard link of a lone file, else their bytes concatenated."""
    if len(sources) == 1:
        try:
            os.link(sources[0], dest)
            return
        except OSError:
            pass
    with open(dest, "wb") as out:
        for src in sources:
            with open(src, "rb") as fh:
                shutil.copyfileobj(fh, out, 8 << 20)


def _check_shards(counts: Mapping[str, int], num_shards: int | None) -> None:
    if num_shards is None:
        return
    small = {s: n for s, n in counts.items() if n < num_shards}
    if num_shards < 1 or small:
        raise ValueError(f"num_shards={num_shards} needs >= that many episodes in every split; have {small}")


def assemble(
    data_dir: Path | str,
    spec: RldsSpec,
    records: Mapping[str, Mapping[str, Path]],
    *,
    num_shards: int | None = None,
    overwrite: bool = False,
    per_episode: bool = False,
) -> Path:
    """The TFDS dataset ``<data_dir>/<name>/<version>/`` from one-record files; it appears complete or not at all.

    Each split's records are ordered by a hash of the episode id and split into as many shards as
    TFDS's own writer would make (:func:`shard_ranges`; ``<name>-<split>.tfrecord-NNNNN-of-MMMMM``,
    TFDS's names), or with ``per_episode`` one shard per episode, each a hard link to its record
    (nothing is copied; two versions share the files of the episodes they share). ``dataset_info.json``,
    ``features.json`` and ``metadata.json`` are TFDS's own, from the builder's ``DatasetInfo`` with
    the split infos set. An existing dataset of the same name and version is kept unless ``overwrite``.

    Args:
        data_dir: the TFDS data dir.
        spec: the dataset spec.
        records: split -> episode id -> its one-record TFRecord file (:func:`write_record_file`).
        num_shards: shards per split, instead of TFDS's count (each split needs that many episodes).
        overwrite: replace an existing dataset of this name and version.
        per_episode: one shard per episode (``num_shards`` must be None).

    Returns:
        The dataset directory.

    Raises:
        FileNotFoundError: when no split has a record.
        ValueError: when a split has fewer episodes than ``num_shards``.
    """
    from tensorflow_datasets.core import naming

    splits = {s: dict(r) for s, r in records.items() if r}
    if not splits:
        raise FileNotFoundError("no episode records to assemble")
    if per_episode and num_shards is not None:
        raise ValueError("per_episode shards and num_shards exclude each other")
    _check_shards({s: len(r) for s, r in splits.items()}, num_shards)
    final = Path(data_dir) / spec.name / spec.version
    if (final / "dataset_info.json").is_file() and not overwrite:
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".tmp-{spec.version}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        infos = []
        for split, by_id in splits.items():
            ids = sorted(by_id, key=episode_order)
            sizes = [by_id[e].stat().st_size for e in ids]
            ranges = [(i, i + 1) for i in range(len(ids))] if per_episode else shard_ranges(sizes, num_shards)
            template = naming.ShardedFileTemplate(
                data_dir=final, template=_TEMPLATE, dataset_name=spec.name, split=split, filetype_suffix="tfrecord"
            )
            for i, (a, b) in enumerate(ranges):
                name = template.sharded_filepath(shard_index=i, num_shards=len(ranges)).name
                _write_shard(tmp / name, [by_id[e] for e in ids[a:b]])
            lengths = [b - a for a, b in ranges]
            infos.append(
                tfds.core.SplitInfo(name=split, shard_lengths=lengths, num_bytes=sum(sizes), filename_template=template)
            )
        info = make_builder(spec, None, data_dir).info
        info.set_splits(tfds.core.SplitDict(infos))
        info.write_to_directory(tmp)
        if final.exists():  # overwrite: the old version goes only once the new one is complete
            old = final.parent / f".old-{spec.version}-{uuid.uuid4().hex[:8]}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def write_rlds(
    export_dir: Path | str,
    data_dir: Path | str,
    spec: RldsSpec,
    *,
    num_shards: int | None = None,
    overwrite: bool = False,
    workers: int = 1,
    png_level: int | None = None,
    zlib_level: int | None = None,
) -> Path:
    """Prepare the RLDS dataset of an HDF5 export offline; returns ``<data_dir>/<name>/<version>/``.

    Every episode is serialized once (:func:`serialize_episodes`) to a one-record file in a
    temporary folder, then the shards are assembled (:func:`assemble`). The build's export stage
    does the same with the one-record files cached per episode, so a rebuild encodes only the
    episodes that changed.

    Args:
        export_dir: the export root (the folder that contains ``hdf5/``).
        data_dir: the TFDS data dir.
        spec: the dataset spec, from ``spec_from_modalities`` or ``spec_from_export``.
        num_shards: shards per split; None: as many as TFDS's own writer makes.
        overwrite: regenerate even when the version already exists.
        workers: processes reading and PNG-encoding episodes (1: this process only).
        png_level: PNG zlib level when the workers encode; None lets TFDS encode (in this process).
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
    _check_shards({s: len(p) for s, p in files.items()}, num_shards)
    final = Path(data_dir) / spec.name / spec.version
    if (final / "dataset_info.json").is_file() and not overwrite:
        return final
    _disable_gcs()
    with tempfile.TemporaryDirectory(prefix="databuild-rlds-records-") as tmp:
        records: dict[str, dict[str, Path]] = {}
        for split, paths in files.items():
            (Path(tmp) / split).mkdir()
            kw = {"workers": workers, "png_level": png_level, "zlib_level": zlib_level}
            for path, eid, data in serialize_episodes(paths, spec, **kw):
                dest = Path(tmp) / split / f"{path.stem}.tfrecord"
                write_record_file(dest, data)
                records.setdefault(split, {})[eid] = dest
        return assemble(data_dir, spec, records, num_shards=num_shards, overwrite=overwrite)


@contextlib.contextmanager
def _zlib_level(level: int | None) -> Iterator[None]:
    """Compress ``Encoding.ZLIB`` tensors at ``level`` while the dataset is written (None: TFDS's default).

    TFDS calls ``zlib.compress(bytes)`` (level 6); at ``level`` they are made by
    :func:`tasks.deflate.compress` instead, as the export's records are (:mod:`tasks.rlds.record`,
    whose depth tensors are the HDF5 file's chunks). The stream format does not depend on the
    level or the compressor, so every reader is unaffected.
    """
    if level is None:
        yield
        return
    import zlib

    from tensorflow_datasets.core.features import tensor_feature

    before = tensor_feature.zlib
    tensor_feature.zlib = types.SimpleNamespace(compress=lambda data: compress(data, level), decompress=zlib.decompress)
    try:
        yield
    finally:
        tensor_feature.zlib = before


def read_back(dataset_dir: Path | str, split: str = "train") -> Any:
    """The prepared dataset's ``split`` as a ``tf.data.Dataset``, without the builder code.

    Args:
        dataset_dir: ``<data_dir>/<name>/<version>/``.
        split: a TFDS split expression (``"train"``, ``"val"``, ``"train[:2]"``...).

    Returns:
        The ``tf.data.Dataset`` of episodes.
    """
    return tfds.builder_from_directory(str(dataset_dir)).as_dataset(split=split)
