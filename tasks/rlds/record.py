"""One export episode's RLDS record, written to its file piece by piece: TFDS's bytes without its copies.

:class:`tasks.rlds.builder.EpisodeSerializer` (TFDS's feature connectors and ``ExampleSerializer``)
builds the whole episode as one ``tf.train.Example`` message, every PNG and depth stream copied
into it, then serializes it (a second copy) and the framing copied it a third time: about five
times the record in memory at its peak (a 60 s episode at 256 px makes a 129 MB record), and a
per-step Python loop over every feature (~40 ms an episode).

Here each feature of the episode is serialized on its own, from whole-episode arrays: the small
ones (vectors, flags, text: a few KB) by TFDS's own ``ExampleSerializer``, the frame lists as
protobuf's wire format around the bytes already in memory (the PNGs the HDF5 writer encoded, the
depth chunks it deflated). The record then goes to its file in those pieces, its CRC computed as
they are written. The bytes are ``EpisodeSerializer``'s (``SerializeToString(deterministic=True)``:
the feature map in upb's key order, :func:`map_order`), pinned by ``tests/test_rlds.py``.

Wire format (``tensorflow/core/example/{example,feature}.proto``): ``Example{1: Features}``,
``Features{1: map<string, Feature>}`` (each entry ``{1: key, 2: value}``), ``Feature{1: BytesList |
2: FloatList | 3: Int64List}``, ``BytesList{1: repeated bytes}``; every field here is
length-delimited (wire type 2).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tasks.deflate import FrameStreams, compress, get_chunk, stored_as_streams
from tasks.resize import resize_depth, resize_rgb
from tasks.rlds.episode import EpisodeArrays, encode_png, episode_arrays
from tasks.rlds.spec import RldsSpec
from tasks.rlds.tfrecord import write_record_pieces


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _len_field(number: int, size: int) -> bytes:
    """The tag and length of a length-delimited field ``number`` of ``size`` bytes."""
    return _varint(number << 3 | 2) + _varint(size)


def map_order(key: str) -> tuple[int, ...]:
    """The place of a map key in protobuf's deterministic serialization (upb, the pinned protobuf's runtime).

    Keys in byte order, except that a key comes after the longer keys it is a prefix of
    (``steps/action_joint`` before ``steps/action``): upb sorts the entries and writes its buffer
    from the end. A sentinel above every byte value ends each key to give that order.
    """
    return (*key.encode(), 256)


def _bytes_feature(values: Sequence[bytes]) -> tuple[int, list[bytes]]:
    """``Feature{bytes_list: BytesList{value: values}}`` as (size, pieces); the values are not copied."""
    pieces: list[bytes] = []
    body = 0
    for v in values:
        head = _len_field(1, len(v))
        pieces += (head, v)
        body += len(head) + len(v)
    head = _len_field(1, body)
    return len(head) + body, [head, *pieces]


def step_items(ep: EpisodeArrays, spec: RldsSpec, images: Mapping[str, Sequence[bytes]]) -> dict[str, Any]:
    """Every flattened feature of the episode (``steps/...``, ``episode_metadata/...``) as TFDS encodes it.

    ``images``: each camera's PNGs and each depth map's zlib streams, one per step. The other values
    are whole-episode arrays, the stacks of TFDS's per-step encodings (text as str, flags as bool).
    """
    T, lang, success = ep.T, ep.language, bool(ep.fields["success"])
    last = np.arange(T) == T - 1
    obs = {name: images[name] for name in (*spec.camera_names, *spec.depth_names)}
    obs |= ep.vectors
    obs["state"] = ep.state
    obs["modality_mask"] = np.broadcast_to(ep.mask, (T, ep.mask.shape[0]))
    steps: dict[str, Any] = {f"observation/{k}": v for k, v in obs.items()}
    steps |= {
        "action": ep.actions,
        "action_joint": ep.action_joint,
        "language_instruction": [ep.instruction] * T,
        "language_narration": lang["narration"],
        "language_narration_sources": lang["narration_sources"],
        "language_narration_mask": lang["narration_mask"],
        "language_caption": lang["caption"],
        "language_caption_model": lang["caption_model"],
        "language_caption_mask": lang["caption_mask"],
        "language_relevance": lang["relevance"],
        "timestamp_ns": ep.timestamps,
        "is_first": np.arange(T) == 0,
        "is_last": last,
        "is_terminal": last & success,
        "reward": np.where(last & success, 1.0, 0.0).astype(np.float32),
        "discount": np.ones(T, np.float32),
    }
    meta = {**ep.fields, "metadata_json": ep.metadata_json}
    return {f"steps/{k}": v for k, v in steps.items()} | {f"episode_metadata/{k}": v for k, v in meta.items()}


def _depth_streams(ds: h5py.Dataset, size: tuple[int, int], level: int | None) -> list[bytes]:
    """Each depth frame's zlib stream: the file's gzip chunk as stored when it is one (at ``level``), else made."""
    as_stored = stored_as_streams(ds, (ds.shape[0], *size), np.float32, level)
    out = []
    for t in range(ds.shape[0]):
        if as_stored:
            mask, chunk = get_chunk(ds, t)
            if mask == 0:
                out.append(chunk)
                continue
        data = np.ascontiguousarray(resize_depth(ds[t], size), "<f4").tobytes()
        out.append(zlib.compress(data) if level is None else compress(data, level))  # TFDS: zlib.compress
    return out


class RecordWriter:
    """Writes episodes' RLDS records (one-record TFRecord files) for one spec, PNG level and zlib level.

    ``png_level``: the PNGs' zlib level (frames not handed in are encoded here); ``zlib_level``: the
    depth tensors' (None: TFDS's default, ``zlib.compress``).
    """

    def __init__(self, spec: RldsSpec, png_level: int, zlib_level: int | None) -> None:
        from tensorflow_datasets.core import example_serializer
        from tensorflow_datasets.core.utils import py_utils

        from tasks.rlds.builder import features_dict

        self.spec, self.png_level, self.zlib_level = spec, int(png_level), zlib_level
        self._info = py_utils.flatten_nest_dict(features_dict(spec).get_serialized_info())
        self._framed = {f"steps/observation/{name}" for name in (*spec.camera_names, *spec.depth_names)}
        # TFDS's serializer of every feature but the frame lists: its Example's entries are EpisodeSerializer's
        small = {k: v for k, v in self._info.items() if k not in self._framed}
        self._small = example_serializer.ExampleSerializer(small)

    def pieces(
        self,
        path: Path | str,
        frames: Mapping[str, Sequence[bytes]] | None = None,
        depth: FrameStreams | None = None,
    ) -> tuple[str, int, list[bytes]]:
        """``(episode_id, size, pieces)`` of one export episode's serialized example.

        ``frames``: camera name -> its PNGs at ``png_level`` (the HDF5 writer's, see
        :func:`tasks.rlds.episode.export_frames`); ``depth``: the depth frames' zlib streams (the HDF5
        writer's chunks) at ``zlib_level``. What is not handed in is read from the file.

        Raises:
            ValueError: when the episode does not match the spec, a stream count differs from the
                steps, or ``depth`` is at another level.
        """
        path, spec = Path(path), self.spec
        if depth is not None and depth.level != self.zlib_level:
            raise ValueError(f"depth streams at level {depth.level}, the record's zlib level is {self.zlib_level}")
        handed = {**(frames or {}), **(depth.streams if depth is not None else {})}
        for name, values in handed.items():
            for t, v in enumerate(values):
                if not isinstance(v, bytes):
                    raise ValueError(f"{path}: {name}: frame {t} is a {type(v).__name__}, not its encoded bytes")
        with h5py.File(path, "r") as f:
            ep = episode_arrays(f, path, spec, handed)
            images: dict[str, Sequence[bytes]] = {}  # what was not handed in
            for cam in (c for c in spec.camera_names if c not in ep.images):
                size = spec.image_sizes[cam]
                images[cam] = [encode_png(resize_rgb(ep.obs[cam][t], size), self.png_level) for t in range(ep.T)]
            for d in (d for d in spec.depth_names if d not in ep.images):
                images[d] = _depth_streams(ep.obs[d], spec.image_sizes[d], self.zlib_level)
            images = {**ep.images, **images}
            items = step_items(ep, spec, images)
        if items.keys() != self._info.keys():
            raise ValueError(f"the record's features {sorted(items)} are not the spec's {sorted(self._info)}")
        framed = self._framed
        small = self._small.get_tf_example({k: v for k, v in items.items() if k not in framed}).features.feature
        entries: list[bytes] = []
        size = 0
        for key in sorted(items, key=map_order):
            if key in framed:  # the frames' bytes as they are
                fsize, fpieces = _bytes_feature(items[key])
            else:
                one = small[key].SerializeToString(deterministic=True)
                fsize, fpieces = len(one), [one]
            name = key.encode()
            body = len(_len_field(1, len(name))) + len(name) + len(_len_field(2, fsize)) + fsize
            head = _len_field(1, body) + _len_field(1, len(name)) + name + _len_field(2, fsize)
            entries += (head, *fpieces)
            size += len(head) + fsize
        head = _len_field(1, size)  # Example.features
        return ep.episode_id, len(head) + size, [head, *entries]

    def write(
        self,
        dest: Path | str,
        path: Path | str,
        frames: Mapping[str, Sequence[bytes]] | None = None,
        depth: FrameStreams | None = None,
    ) -> int:
        """Write the episode's record to ``dest`` (a one-record TFRecord file, atomically); returns its size."""
        _, size, pieces = self.pieces(path, frames, depth)
        write_record_pieces(dest, size, pieces)
        return size

    def serialize(
        self,
        path: Path | str,
        frames: Mapping[str, Sequence[bytes]] | None = None,
        depth: FrameStreams | None = None,
    ) -> bytes:
        """The serialized example itself (joined pieces): for tests and callers that want the bytes."""
        return b"".join(self.pieces(path, frames, depth)[2])
