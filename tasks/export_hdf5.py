"""The contract's HDF5 export (contract 2.2): one aligned episode per file, generated from the spec.

Images and depth are resized to the spec's ``export_size`` here, once, so the RLDS export (built
from these files) carries bit-identical frames. One modality is in memory at a time. A stack
already at its export size, dtype and gzip level (a rig that records at the export's resolution:
the processed file's chunks are ``tasks.deflate.compress(frame, 4)``, :mod:`tasks.processed_io`) is copied
chunk by chunk, not deflated again; its frames are inflated only for the statistics and the
RLDS record.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tasks.atomic import atomic_path
from tasks.conventions import ACTION_LAYOUT, POSE_LAYOUT
from tasks.deflate import (
    FrameStreams,
    create_frames,
    decompress,
    get_chunk,
    put_chunk,
    read_array,
    stored_as_streams,
    write_frames,
)
from tasks.modality_spec import ModalitySpec
from tasks.processed_io import get_json
from tasks.resize import resize_frames
from tasks.vocab import EXPORT_FORMAT, ModalityKind

STAGE_VERSION = 5  # 3: frames resized to the export_size; 4: every stack by write_frames; 5: libdeflate chunks


def dataset_shapes(processed: list[Path], spec: ModalitySpec) -> dict[str, tuple[int, ...]]:
    """Exported per-sample shape of every modality some episode has, so a missing one can be zero-filled.

    An image or depth modality with an ``export_size`` has that size whatever its native one;
    the others keep their native shape, which every episode must share.

    Raises:
        ValueError: when two episodes disagree on a modality's shape (name both).
    """
    shapes: dict[str, tuple[int, ...]] = {}
    seen_in: dict[str, str] = {}
    for path in processed:
        with h5py.File(path, "r") as f:
            for m in spec.modalities:
                key = f"streams/{m.name}/data"
                if key in f:
                    shape = tuple(int(s) for s in f[key].shape[1:])
                    if m.export_size is not None:
                        shape = (*m.export_size, *shape[2:])
                    if m.name in shapes and shapes[m.name] != shape:
                        raise ValueError(
                            f"{m.name}: {path.name} has shape {shape} but {seen_in[m.name]} has {shapes[m.name]}; "
                            "an export needs one shape per modality (resize at ingest or split the dataset)"
                        )
                    shapes.setdefault(m.name, shape)
                    seen_in.setdefault(m.name, path.name)
    return shapes


def _dtype(kind: ModalityKind, declared: str) -> np.dtype:
    return np.dtype(np.float32 if kind == ModalityKind.DEPTH else declared)


#: The per-step language arrays an export always carries, and what a step without any holds.
LANGUAGE_EMPTY: dict[str, tuple[Any, Any]] = {
    "narration": ("", h5py.string_dtype()),
    "narration_sources": ("", h5py.string_dtype()),
    "narration_mask": (False, bool),
    "caption": ("", h5py.string_dtype()),
    "caption_model": ("", h5py.string_dtype()),
    "caption_mask": (False, bool),
    "relevance": (np.nan, np.float32),
}


def _copy_language(src: h5py.File, dst: h5py.Group, T: int) -> None:
    """``/language/*`` from the processed episode; empty strings with a False mask where it has none."""
    have = src["language"] if "language" in src else {}
    for name in have:
        src.copy(have[name], dst, name=name)
    for name, (fill, dtype) in LANGUAGE_EMPTY.items():
        if name not in dst:
            dst.create_dataset(name, data=np.full(T, fill, dtype=object if fill == "" else dtype), dtype=dtype)


def write_export_episode(
    out: Path,
    processed: Path,
    spec: ModalitySpec,
    shapes: dict[str, tuple[int, ...]],
    *,
    extra_metadata: dict[str, Any],
    gzip_level: int,
    on_array: Callable[[str, np.ndarray, bool], None] | None = None,
    depth_streams: FrameStreams | None = None,
) -> None:
    """Write one export episode from its processed file, atomically.

    ``on_array(name, array, present)`` sees every numeric array as written (each observation
    modality, ``state``, ``actions``, ``action_joint``), e.g. for normalization statistics.
    Depth frames are deflated here (one gzip chunk each, written as it is) and kept in
    ``depth_streams`` when given, in frame order (its level must be ``gzip_level``): the RLDS
    record of the same frames reuses those streams (:mod:`tasks.rlds.record`).
    """
    see = on_array or (lambda name, array, present: None)
    comp = {"compression": "gzip", "compression_opts": gzip_level}
    if depth_streams is not None and depth_streams.level != gzip_level:
        raise ValueError(f"depth streams at level {depth_streams.level}, the export's gzip level is {gzip_level}")
    with h5py.File(processed, "r") as src, atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        T = int(src["timestamps_ns"].shape[0])
        f.attrs["format"] = EXPORT_FORMAT
        f.attrs["language_instruction"] = src.attrs["language_instruction"]
        f.create_dataset("timestamps_ns", data=src["timestamps_ns"][()])
        obs = f.create_group("observations")
        names, mask = [], []
        for m in spec.modalities:
            key = f"streams/{m.name}/data"
            present = key in src
            if m.name not in shapes:
                continue  # no episode of the dataset has it: nothing to zero-fill against
            shape, dtype = (T, *shapes[m.name]), _dtype(m.kind, m.dtype)
            framed = len(shape) >= 3 and T > 0  # one frame per chunk
            keep = depth_streams.stack(m.name) if depth_streams is not None and m.kind == ModalityKind.DEPTH else None
            if present and framed and stored_as_streams(src[key], shape, dtype, gzip_level):
                ds = create_frames(obs, m.name, shape, dtype, gzip_level)
                data = _copy_frames(src[key], ds, keep)
            else:
                if present:
                    data = resize_frames(read_array(src[key]), m.export_size, depth=m.kind == ModalityKind.DEPTH)
                else:
                    data = np.zeros(shape, dtype)
                data = data.astype(dtype, copy=False)
                if data.shape != shape:
                    raise ValueError(f"{processed.name}: {m.name} exports as {data.shape}, the dataset as {shape}")
                if framed:
                    ds = create_frames(obs, m.name, shape, dtype, gzip_level)
                    write_frames(ds, data, gzip_level, keep)
                else:
                    ds = obs.create_dataset(m.name, data=data, **comp)
            see(m.name, data, present)
            del data
            ds.attrs["units"] = m.units
            ds.attrs["frame"] = m.frame
            names.append(m.name)
            mask.append(present)
        kin = src["kinematics"]
        arrays = {"state": kin["ee_pose"][()], "actions": kin["action"][()], "action_joint": kin["action_joint"][()]}
        obs.create_dataset("state", data=arrays["state"], **comp)
        obs["state"].attrs["names"] = np.array(POSE_LAYOUT, dtype=h5py.string_dtype())
        f.create_dataset("actions", data=arrays["actions"], **comp)
        f["actions"].attrs["names"] = np.array(ACTION_LAYOUT, dtype=h5py.string_dtype())
        f.create_dataset("action_joint", data=arrays["action_joint"], **comp)
        for name, array in arrays.items():
            see(name, array, True)
        f.create_dataset("modality_mask", data=np.array(mask, dtype=bool))
        f["modality_mask"].attrs["names"] = np.array(names, dtype=h5py.string_dtype())
        _copy_language(src, f.create_group("language"), T)
        meta = {**get_json(src, "metadata"), **extra_metadata}
        f.create_dataset("metadata", data=json.dumps(meta, sort_keys=True), dtype=h5py.string_dtype())


def _copy_frames(src: h5py.Dataset, dst: h5py.Dataset, keep: list[bytes] | None) -> np.ndarray:
    """Copy ``src``'s gzip chunks into ``dst`` as they are; returns the frames, inflated from those chunks.

    ``keep`` gets each chunk appended, in frame order (the RLDS record's depth tensors). The
    processed stacks are written by :func:`tasks.deflate.write_frames`, so every chunk is deflated.
    """
    frames = np.empty(src.shape, src.dtype)
    for t in range(src.shape[0]):
        mask, chunk = get_chunk(src, t)
        if mask:
            raise ValueError(f"{src.file.filename}: {src.name} chunk {t} is stored unfiltered; rebuild the episode")
        try:
            data = decompress(chunk, frames[t].nbytes)
        except ValueError as exc:
            where = f"{src.file.filename}: {src.name} chunk {t}"
            raise ValueError(f"{where} is not one frame: {exc}; rebuild the episode") from None
        frames[t] = np.frombuffer(data, src.dtype).reshape(src.shape[1:])
        if keep is not None:
            keep.append(chunk)
        put_chunk(dst, t, chunk)
    return frames


def present_modalities(processed: Path) -> tuple[str, ...]:
    """The modalities a processed episode recorded (its ``/modality_mask`` True names), in mask order."""
    with h5py.File(processed, "r") as f:
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["modality_mask"].attrs["names"]]
        mask = np.asarray(f["modality_mask"][()], dtype=bool).reshape(-1)
    return tuple(n for n, m in zip(names, mask, strict=True) if m)
