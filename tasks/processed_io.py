"""HDF5 layout of aligned and processed episodes (documented in data/README.md).

An aligned file holds ``/timestamps_ns``, ``/streams/<name>/{data,staleness_ns,valid,source_index}``
(attrs: ``kind``, units, frame, rate_hz, names), ``/native/<name>/{data,timestamps_ns}`` and
``/force_torque_window/{mean,max_norm}``. A processed file is the aligned layout plus
``/kinematics``, ``/modality_mask``, per-step extras such as ``/streams/<depth>/completion``,
and the JSON records ``/metadata``, ``/validation``, ``/provenance``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tasks.atomic import atomic_path
from tasks.deflate import create_frames, read_array, write_frames
from tasks.episode import AlignedEpisode, AlignedStream, NativeStream
from tasks.vocab import PROCESSED_FORMAT, StreamKind

ALIGNED_FORMAT = "aligned-episode/1"
#: gzip level of a camera or depth stack recorded at its export size: the HDF5 export's default
#: (``export.gzip_level``), so its chunks go into the export as they are (not deflated again)
EXPORT_SIZE_GZIP_LEVEL = 4
#: gzip level of any other frame stack (the export resizes it, then deflates it anyway): the cheapest
FRAME_GZIP_LEVEL = 1


def frame_level(name: str, shape: tuple[int, ...], export_sizes: Mapping[str, Sequence[int] | None]) -> int:
    """The gzip level a (T, H, W[, C]) stack is stored at: 4 when it is at its modality's export size, else 1.

    ``export_sizes``: each camera and depth modality's ``export_size`` (None: exported at its own size).
    """
    if name not in export_sizes:
        return FRAME_GZIP_LEVEL
    size = export_sizes[name]
    return EXPORT_SIZE_GZIP_LEVEL if size is None or tuple(shape[1:3]) == tuple(size) else FRAME_GZIP_LEVEL


def _put_attrs(obj: h5py.HLObject, attrs: dict[str, Any]) -> None:
    for k, v in attrs.items():
        if isinstance(v, (list, tuple)) and v and all(isinstance(x, str) for x in v):
            obj.attrs[k] = np.array(v, dtype=h5py.string_dtype())
        elif isinstance(v, (dict, list, tuple)):
            obj.attrs[k] = json.dumps(v)
        elif v is not None:
            obj.attrs[k] = v


def put_array(group: h5py.Group, name: str, data: np.ndarray, level: int = FRAME_GZIP_LEVEL) -> h5py.Dataset:
    """Create a dataset; an image stack one frame per chunk, each ``tasks.deflate.compress(frame, level)``."""
    if data.ndim >= 3 and data.shape[0] > 0:
        ds = create_frames(group, name, data.shape, data.dtype, level)
        write_frames(ds, data, level)
        return ds
    return group.create_dataset(name, data=data)


def put_json(f: h5py.File, name: str, obj: Any) -> None:
    """Store a JSON record as a scalar UTF-8 string dataset."""
    if name in f:
        del f[name]
    f.create_dataset(name, data=json.dumps(obj, sort_keys=True), dtype=h5py.string_dtype())


def get_json(f: h5py.File, name: str) -> Any:
    """Read a JSON record written by ``put_json``."""
    raw = f[name][()]
    return json.loads(raw.decode("utf-8") if isinstance(raw, bytes) else raw)


def write_aligned(
    path: Path,
    aligned: AlignedEpisode,
    stream_attrs: dict[str, dict[str, Any]],
    export_sizes: Mapping[str, Sequence[int] | None] | None = None,
) -> None:
    """Write an aligned episode atomically; ``stream_attrs`` carries each stream's raw attributes.

    ``export_sizes`` (the camera and depth modalities' ``export_size``) sets each frame stack's gzip
    level (:func:`frame_level`); without it every stack is stored at level 1.
    """
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = ALIGNED_FORMAT
        f.attrs["episode_id"] = aligned.episode_id
        f.attrs["control_hz"] = aligned.control_hz
        f.create_dataset("timestamps_ns", data=aligned.timestamps_ns)
        streams = f.create_group("streams")
        for kind, group in ((StreamKind.OBSERVATION, aligned.observations), (StreamKind.ACTION, aligned.actions)):
            for name, s in group.items():
                g = streams.create_group(name)
                _put_attrs(g, {**stream_attrs.get(name, {}), "kind": kind.value})
                put_array(g, "data", s.data, frame_level(name, s.data.shape, export_sizes or {}))
                g.create_dataset("staleness_ns", data=s.staleness_ns)
                g.create_dataset("valid", data=s.valid)
                g.create_dataset("source_index", data=s.source_index)
        native = f.create_group("native")
        for name, n in aligned.native.items():
            g = native.create_group(name)
            g.create_dataset("data", data=n.data, compression="gzip", compression_opts=1)
            g.create_dataset("timestamps_ns", data=n.timestamps_ns, compression="gzip", compression_opts=1)
        if aligned.ft_window_mean is not None:
            w = f.create_group("force_torque_window")
            w.create_dataset("mean", data=aligned.ft_window_mean)
            w.create_dataset("max_norm", data=aligned.ft_window_max_norm)


def _stream_attrs(g: h5py.Group) -> dict[str, Any]:
    a = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in a.items()}


def aligned_as_read(path: Path, aligned: AlignedEpisode) -> tuple[AlignedEpisode, dict[str, dict[str, Any]]]:
    """What :func:`read_aligned` of ``path`` gives, for the ``aligned`` just written there, without its arrays' read.

    The streams in the file's (name) order, ``control_hz`` a float, the attributes read back (the
    file's form: JSON strings, lists); the arrays are ``aligned``'s own, made read-only so that a
    later stage cannot change what the next one sees.
    """

    def frozen(*arrays: np.ndarray | None) -> None:
        for a in arrays:
            if a is not None:
                a.setflags(write=False)

    for s in (*aligned.observations.values(), *aligned.actions.values()):
        frozen(s.data, s.source_index, s.staleness_ns, s.valid)
    for n in aligned.native.values():
        frozen(n.data, n.timestamps_ns)
    frozen(aligned.timestamps_ns, aligned.ft_window_mean, aligned.ft_window_max_norm)
    with h5py.File(path, "r") as f:
        attrs = {name: _stream_attrs(g) for name, g in f["streams"].items()}
        episode_id, control_hz = str(f.attrs["episode_id"]), float(f.attrs["control_hz"])
    as_read = AlignedEpisode(
        episode_id=episode_id,
        timestamps_ns=aligned.timestamps_ns,
        control_hz=control_hz,
        observations={n: aligned.observations[n] for n in attrs if n in aligned.observations},
        actions={n: aligned.actions[n] for n in attrs if n in aligned.actions},
        native={n: aligned.native[n] for n in sorted(aligned.native)},
        ft_window_mean=aligned.ft_window_mean,
        ft_window_max_norm=aligned.ft_window_max_norm,
    )
    return as_read, attrs


def read_aligned(path: Path) -> tuple[AlignedEpisode, dict[str, dict[str, Any]]]:
    """Read an aligned (or processed) episode back into containers plus per-stream attributes."""
    with h5py.File(path, "r") as f:
        obs: dict[str, AlignedStream] = {}
        act: dict[str, AlignedStream] = {}
        attrs: dict[str, dict[str, Any]] = {}
        for name, g in f["streams"].items():
            a = _stream_attrs(g)
            attrs[name] = a
            s = AlignedStream(
                data=read_array(g["data"]),  # frames: libdeflate
                source_index=g["source_index"][()],
                staleness_ns=g["staleness_ns"][()],
                valid=g["valid"][()],
            )
            (obs if a.get("kind") == StreamKind.OBSERVATION.value else act)[name] = s
        native = {n: NativeStream(g["data"][()], g["timestamps_ns"][()]) for n, g in f["native"].items()}
        win = f.get("force_torque_window")
        aligned = AlignedEpisode(
            episode_id=str(f.attrs["episode_id"]),
            timestamps_ns=f["timestamps_ns"][()],
            control_hz=float(f.attrs["control_hz"]),
            observations=obs,
            actions=act,
            native=native,
            ft_window_mean=None if win is None else win["mean"][()],
            ft_window_max_norm=None if win is None else win["max_norm"][()],
        )
    return aligned, attrs


def write_processed(
    path: Path,
    aligned_path: Path,
    *,
    language_instruction: str,
    metadata: dict[str, Any],
    validation: dict[str, Any],
    provenance: dict[str, Any],
    groups: dict[str, dict[str, np.ndarray]],
    modality_names: tuple[str, ...],
    modality_mask: np.ndarray,
    stream_extras: dict[str, dict[str, np.ndarray]] | None = None,
) -> None:
    """Assemble the processed episode: the aligned arrays (copied chunk-for-chunk) plus records."""
    with atomic_path(path) as tmp, h5py.File(aligned_path, "r") as src, h5py.File(tmp, "w") as f:
        f.attrs["format"] = PROCESSED_FORMAT
        for key in ("episode_id", "control_hz"):
            f.attrs[key] = src.attrs[key]
        f.attrs["language_instruction"] = language_instruction
        for name in src:
            src.copy(src[name], f, name=name)
        for stream, arrays in (stream_extras or {}).items():
            for name, arr in arrays.items():
                f["streams"][stream].create_dataset(name, data=arr)
        write_groups(f, groups)
        f.create_dataset("modality_mask", data=modality_mask.astype(bool))
        f["modality_mask"].attrs["names"] = np.array(modality_names, dtype=h5py.string_dtype())
        put_json(f, "metadata", metadata)
        put_json(f, "validation", validation)
        put_json(f, "provenance", provenance)


def write_groups(f: h5py.File, groups: dict[str, dict[str, np.ndarray]]) -> None:
    """Write ``{group: {name: array}}`` (the kinematics stage's output layout)."""
    for gname, arrays in groups.items():
        g = f.require_group(gname)
        for name, arr in arrays.items():
            g.create_dataset(name, data=arr)


def read_groups(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Read back what ``write_groups`` wrote."""
    with h5py.File(path, "r") as f:
        return {g: {n: f[g][n][()] for n in f[g]} for g in f}


def depth_completion(depth: np.ndarray) -> np.ndarray:
    """Fraction of pixels with a depth return (non-zero) per frame: (T, H, W) -> (T,) float32."""
    if depth.shape[0] == 0:
        return np.zeros(0, np.float32)
    return (depth.reshape(depth.shape[0], -1) > 0).mean(axis=1).astype(np.float32)  # (T,)
