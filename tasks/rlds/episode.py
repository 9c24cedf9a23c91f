"""One HDF5 export episode's RLDS values, without tensorflow.

:func:`episode_arrays` reads and checks them as whole-episode arrays (what the export's record
writer, :mod:`tasks.rlds.record`, serializes); :func:`read_episode` makes them the per-step TFDS
example that TFDS's own builder path encodes. Worker processes run it with ``png_level`` set, so
the PNG encoding of the camera frames (the bulk of the work) happens on every core; TFDS takes
the bytes as they are.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from tasks.resize import resize_depth, resize_rgb
from tasks.rlds.spec import ACTION_DIM, METADATA_TEXT_KEYS, STATE_DIM, RldsSpec, text, texts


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
        out[key] = texts(lang[key]) if key in lang else [""] * T
    for key in ("narration_mask", "caption_mask"):
        out[key] = np.asarray(lang[key][()], dtype=bool) if key in lang else np.zeros(T, bool)
    out["relevance"] = (
        np.asarray(lang["relevance"][()], dtype=np.float32) if "relevance" in lang else np.full(T, np.nan, np.float32)
    )
    for key, value in out.items():
        if len(value) != T:
            raise ValueError(f"{f.filename}: /language/{key} has {len(value)} entries for {T} steps")
    return out


#: OpenCV's PNG settings besides the level: zlib's run-length strategy (OpenCV's own default when no
#: level is given). Against the default strategy at level 3 it encodes 1.5-1.8x faster and 2-11% smaller,
#: on the real D435 colour frame (at 640x480, 256x256, 128x128) and on simulated frames alike.
PNG_STRATEGY = cv2.IMWRITE_PNG_STRATEGY_RLE


def encode_png(rgb: np.ndarray, level: int) -> bytes:
    """Lossless PNG bytes of one (H, W, 3) uint8 RGB frame (decodes back bit-identical).

    Raises:
        ValueError: when OpenCV cannot encode the frame.
    """
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_STRATEGY, PNG_STRATEGY]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), params)
    if not ok:
        raise ValueError(f"PNG encoding failed for a frame of shape {rgb.shape}")
    return buf.tobytes()


def export_frames(name: str, array: np.ndarray, spec: RldsSpec, png_level: int | None) -> list[Any] | None:
    """Per-step RLDS values of one modality array as the HDF5 export writes it, or None if RLDS has no such image.

    Cameras become PNG bytes at ``png_level`` (arrays when None), depth maps stay float32 arrays.
    The export's writer hands a camera's PNGs to the record writer (:mod:`tasks.rlds.record`; its
    depth goes as the HDF5 file's chunks), so the frames it has in memory are not read back and
    decompressed from the file it just wrote; :func:`read_episode` takes these too.
    """
    if name in spec.camera_names:
        frames = [resize_rgb(frame, spec.image_sizes[name]) for frame in array]
        return frames if png_level is None else [encode_png(frame, png_level) for frame in frames]
    if name in spec.depth_names:
        return [resize_depth(frame, spec.image_sizes[name]) for frame in array]
    return None


@dataclass
class EpisodeArrays:
    """One export episode's RLDS values, whole-episode arrays (read by :func:`episode_arrays`).

    ``images``: each camera's and depth map's per-step values handed in (``frames``); the others
    are read frame by frame from ``obs`` (the file's ``/observations``, open while in use).
    """

    episode_id: str
    metadata_json: str
    fields: dict[str, Any]
    mask: np.ndarray
    T: int
    timestamps: np.ndarray
    vectors: dict[str, np.ndarray]
    state: np.ndarray
    actions: np.ndarray
    action_joint: np.ndarray
    instruction: str
    language: dict[str, Any]
    images: dict[str, list[Any]]
    obs: h5py.Group


def episode_arrays(
    f: h5py.File, path: Path, spec: RldsSpec, frames: Mapping[str, list[Any]] | None = None
) -> EpisodeArrays:
    """Every value of one open export episode file, checked against the spec.

    Raises:
        ValueError: when the episode does not match the spec or its file name.
    """
    metadata_json = text(f["metadata"][()])
    meta = json.loads(metadata_json)
    episode_id = str(meta.get("episode_id"))
    if episode_id != path.stem:
        raise ValueError(f"{path}: metadata episode_id {episode_id!r} is not the file name")
    names = tuple(text(n) for n in f["modality_mask"].attrs["names"])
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
    images = dict(frames or {})
    short = {n: obs[n].shape[0] for n in spec.image_sizes if obs[n].shape[0] != T}
    short |= {n: len(v) for n, v in images.items() if len(v) != T}
    if short:
        raise ValueError(f"{path}: images with a frame count other than T={T}: {short}")
    vectors = {n: np.asarray(obs[n][()], dtype=np.float32).reshape(T, -1) for n in spec.vector_dims}
    for n, dim in spec.vector_dims.items():
        if vectors[n].shape[1] != dim:
            raise ValueError(f"{path}: {n} has {vectors[n].shape[1]} dims, the spec {dim}")
    state = np.asarray(obs["state"][()], dtype=np.float32)
    actions = np.asarray(f["actions"][()], dtype=np.float32)
    action_joint = np.asarray(f["action_joint"][()], dtype=np.float32)
    if state.shape != (T, STATE_DIM) or actions.shape != (T, ACTION_DIM) or action_joint.shape != (T, spec.n_joints):
        raise ValueError(f"{path}: state {state.shape}, actions {actions.shape}, action_joint {action_joint.shape}")
    return EpisodeArrays(
        episode_id=episode_id,
        metadata_json=metadata_json,
        fields=_metadata_fields(meta, path),
        mask=mask,
        T=T,
        timestamps=timestamps,
        vectors=vectors,
        state=state,
        actions=actions,
        action_joint=action_joint,
        instruction=text(f.attrs.get("language_instruction", "")),
        language=_language(f, T),
        images=images,
        obs=obs,
    )


def read_episode(
    path: Path | str, spec: RldsSpec, png_level: int | None = None, frames: Mapping[str, list[Any]] | None = None
) -> tuple[str, dict[str, Any]]:
    """One export episode as a TFDS example of the RLDS features (images and depth resized).

    Args:
        path: the episode's ``.h5``.
        spec: the dataset spec (the episode must carry its modalities, in its mask order).
        png_level: when set, camera frames are returned PNG-encoded at this zlib level (0-9),
            which TFDS stores as they are; None returns arrays for TFDS to encode.
        frames: image or depth name -> its per-step values from :func:`export_frames` (of the
            arrays this file holds, with the same ``png_level``), used instead of reading them.

    Returns:
        ``(episode_id, example)``.

    Raises:
        ValueError: when the episode does not match the spec or its file name.
    """
    path = Path(path)
    with h5py.File(path, "r") as f:
        ep = episode_arrays(f, path, spec, frames)
        T, lang, success = ep.T, ep.language, ep.fields["success"]
        steps = []
        for t in range(T):
            last = t == T - 1
            observation: dict[str, Any] = {}
            for cam in spec.camera_names:
                if cam in ep.images:
                    observation[cam] = ep.images[cam][t]
                    continue
                frame = resize_rgb(ep.obs[cam][t], spec.image_sizes[cam])
                observation[cam] = frame if png_level is None else encode_png(frame, png_level)
            for d in spec.depth_names:
                observation[d] = ep.images[d][t] if d in ep.images else resize_depth(ep.obs[d][t], spec.image_sizes[d])
            observation.update({n: v[t] for n, v in ep.vectors.items()})
            observation["state"] = ep.state[t]
            observation["modality_mask"] = ep.mask
            steps.append(
                {
                    "observation": observation,
                    "action": ep.actions[t],
                    "action_joint": ep.action_joint[t],
                    "language_instruction": ep.instruction,
                    "language_narration": lang["narration"][t],
                    "language_narration_sources": lang["narration_sources"][t],
                    "language_narration_mask": bool(lang["narration_mask"][t]),
                    "language_caption": lang["caption"][t],
                    "language_caption_model": lang["caption_model"][t],
                    "language_caption_mask": bool(lang["caption_mask"][t]),
                    "language_relevance": np.float32(lang["relevance"][t]),
                    "timestamp_ns": np.int64(ep.timestamps[t]),
                    "is_first": t == 0,
                    "is_last": last,
                    "is_terminal": last and success,
                    "reward": np.float32(1.0 if last and success else 0.0),
                    "discount": np.float32(1.0),
                }
            )
    return ep.episode_id, {"steps": steps, "episode_metadata": {**ep.fields, "metadata_json": ep.metadata_json}}
