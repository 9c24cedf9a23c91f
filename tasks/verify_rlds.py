"""Verify the RLDS export the way Octo/OpenVLA/RT-2 loaders read it: tfds + a tf.data pipeline per target.

The dataset is opened with ``tfds.builder_from_directory`` (no builder code), every split present is
read with ``as_dataset``, episodes are flattened to steps, and each step is mapped to the target's
inputs: cameras resized to the model's input size with ``tf.image.resize`` (bilinear, antialiased,
rounded back to uint8 as those loaders do), the proprio and action keys selected, the modality mask
kept. The checks and the result are :mod:`tasks.verify`'s; the tiny policy here is numpy.
"""

from __future__ import annotations

import functools
import itertools
import operator
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

from tasks.rlds.spec import text
from tasks.targets import Loader, Target
from tasks.verify import (
    EPISODE,
    FRAME_STRIDE,
    FRAMES,
    INSTRUCTION,
    MASK,
    SEED,
    STEP,
    ExportSchema,
    Plan,
    Tally,
    check_batch,
    check_forward,
    plan_target,
    rows,
    skipped,
)
from tasks.vocab import Split

MASK_ORDER_MARK = "order: "  # the mask's names in its feature doc (exports without metadata.json)


def _mask_names(feature: Any) -> tuple[str, ...]:
    doc = getattr(getattr(feature, "doc", None), "desc", "") or ""
    if MASK_ORDER_MARK not in doc:
        return ()
    return tuple(n.strip() for n in doc.split(MASK_ORDER_MARK, 1)[1].split(",") if n.strip())


def rlds_schema(builder: tfds.core.DatasetBuilder, dataset_dir: Path) -> ExportSchema:
    """The per-step keys, shapes and dtypes of an RLDS dataset's ``steps`` features."""
    step = builder.info.features["steps"].feature
    obs = step["observation"]
    shapes: dict[str, tuple[int, ...]] = {}
    dtypes: dict[str, str] = {}
    for key in obs.keys():
        shapes[key] = tuple(obs[key].shape)
        dtypes[key] = np.dtype(obs[key].np_dtype).name
    for key in ("action", "action_joint"):
        if key in step:
            shapes[key] = tuple(step[key].shape)
            dtypes[key] = np.dtype(step[key].np_dtype).name
    meta = builder.info.metadata or {}
    if "modality_names" in meta:  # metadata.json of a databuild RLDS export
        names = tuple(str(n) for n in meta["modality_names"])
    else:  # an older export: the names are only in the feature's doc
        names = _mask_names(obs["modality_mask"]) if "modality_mask" in obs else ()
    return ExportSchema(shapes, dtypes, names, "language_instruction" in step, f"the RLDS features of {dataset_dir}")


def resize_uint8(image: tf.Tensor, height: int, width: int) -> tf.Tensor:
    """(..., H, W, 3) uint8 -> (..., height, width, 3) uint8: bilinear with antialias, rounded and clipped.

    Antialiasing acts only when an axis shrinks (TensorFlow's ``antialias`` widens the kernel by
    the downscale factor, and for an enlargement the kernel is the plain bilinear one), yet it
    always takes the slow ``ScaleAndTranslate`` kernel: an enlargement on both axes takes
    ``ResizeBilinear`` instead, the same values ~2.5x faster.
    """
    shape = image.shape
    shrinks = shape[-3] is None or shape[-2] is None or height < shape[-3] or width < shape[-2]
    resized = tf.image.resize(image, (height, width), method="bilinear", antialias=shrinks)
    return tf.cast(tf.clip_by_value(tf.round(resized), 0.0, 255.0), tf.uint8)


def _skip_frames(builder: tfds.core.DatasetBuilder) -> dict[str, Any]:
    """``as_dataset`` decoders that leave every image and encoded tensor of a step undecoded."""
    obs = builder.info.features["steps"].feature["observation"]
    skip = {
        k: tfds.decode.SkipDecoding()
        for k in obs.keys()
        if isinstance(obs[k], tfds.features.Image) or getattr(obs[k], "_encoded_to_bytes", False)  # depth: zlib
    }
    return {"steps": {"observation": skip}}


def _frame_sizes(active: Sequence[tuple[Target, Plan, Tally]]) -> list[tuple[str, int, int]]:
    """Every (camera, height, width) the active targets read: each is decoded and resized once for all."""
    sizes = {(c.name, c.height, c.width) for t, plan, _ in active for c in t.cameras if c.name not in plan.absent}
    return sorted(sizes)


def episode_pipeline(
    builder: tfds.core.DatasetBuilder,
    split: str | tfds.core.ReadInstruction,
    sizes: Sequence[tuple[str, int, int]],
    *,
    take: int,
    frame_stride: int = FRAME_STRIDE,
) -> tf.data.Dataset:
    """The split's first ``take`` episodes, one element per episode, as the targets' loaders read them.

    ``split``: a split's name, or slices of splits (:func:`fresh_reads`).

    Each element holds the episode's steps batched: every vector, the modality mask and the
    instruction for all T steps, ``framed`` (T,) bool (every ``frame_stride``-th step and the last, as
    :func:`tasks.verify.frame_steps`), and for each (camera, height, width) in ``sizes`` the framed
    steps' PNGs decoded and resized, ``(F, height, width, 3)`` uint8 (the only frames decoded).
    """
    # one shard open at a time: TFDS's default interleave keeps 16 shard readers (and their buffered
    # episodes) in flight, ~270 MB more at 8+ shards; verification reads in order anyway
    read = tfds.ReadConfig(interleave_cycle_length=1)
    episodes = builder.as_dataset(
        split=split, shuffle_files=False, decoders=_skip_frames(builder), read_config=read
    ).take(take)
    stride = tf.constant(max(frame_stride, 1), tf.int32)

    # the mapped functions hold no tensor-dependent Python control flow: autograph's source conversion
    # of them (~0.1 s each, for every pipeline made) would change nothing
    @tf.autograph.experimental.do_not_convert
    def one(episode: dict[str, Any]) -> dict[str, Any]:
        steps = episode["steps"].batch(2**31 - 1).get_single_element()  # (T, ...) of every step
        obs = steps["observation"]
        last = tf.cast(steps["is_last"], tf.bool)
        framed = tf.logical_or(tf.equal(tf.range(tf.shape(last)[0]) % stride, 0), last)
        out: dict[str, Any] = {"framed": framed, "action": steps["action"]}
        if "action_joint" in steps:
            out["action_joint"] = steps["action_joint"]
        out["observation"] = {k: v for k, v in obs.items() if v.dtype != tf.string}  # the vectors and the mask
        if "language_instruction" in steps:
            out["language_instruction"] = steps["language_instruction"]
        meta = episode.get("episode_metadata", {})
        out["episode_id"] = meta["episode_id"] if "episode_id" in meta else tf.constant(str(split))
        for cam in dict.fromkeys(c for c, _, _ in sizes):
            H, W, _ = builder.info.features["steps"].feature["observation"][cam].shape
            wanted = [(h, w) for c, h, w in sizes if c == cam]

            @tf.autograph.experimental.do_not_convert
            def frame(png: tf.Tensor, H: int = H, W: int = W, wanted: list = wanted) -> tuple[tf.Tensor, ...]:
                decoded = tf.ensure_shape(tf.io.decode_png(png, channels=3), (H, W, 3))  # once for every size
                return tuple(decoded if (h, w) == (H, W) else resize_uint8(decoded, h, w) for h, w in wanted)

            # frame by frame: a whole episode's float32 resizes at once took GBs for a long episode
            frames = tf.map_fn(
                frame,
                tf.boolean_mask(obs[cam], framed),
                fn_output_signature=tuple(tf.TensorSpec((h, w, 3), tf.uint8) for h, w in wanted),
            )
            for (h, w), resized in zip(wanted, frames, strict=True):
                out[f"{cam}@{h}x{w}"] = resized
        return out

    return without_autotune(episodes.map(one).prefetch(2))


def without_autotune(ds: tf.data.Dataset) -> tf.data.Dataset:
    """``ds`` with tf.data's autotuning off: an iterator's end no longer waits out the tuner's sleep.

    The tuner's thread sleeps between passes, its period doubling as the iterator lives, and deleting
    the iterator waits for that sleep to end: 0.4-0.7 s per split reading 100 exported episodes
    alone, 2.5-3.5 s once in a cold build (the CPU idle meanwhile; measured with strace and a CPU
    timeline). Reading one episode at a time in order leaves nothing to tune: the same reads took
    the same time without it (4.5-4.7 s for the train split).
    """
    options = tf.data.Options()
    options.autotune.enabled = False
    return ds.with_options(options)


def episode_ids(builder: tfds.core.DatasetBuilder, split: str, *, take: int) -> list[str]:
    """The ``episode_metadata/episode_id`` of the split's first ``take`` episodes, in read order.

    A text id is parsed alone from each serialized record (:func:`_id_records`: no step, frame or
    other feature decoded, but each record is still read whole: ~1 s for 110 records of ~6 MB);
    another kind (Bridge's is an integer) through TFDS's decoding of each record, frames left encoded.
    """
    meta = builder.info.features["episode_metadata"] if "episode_metadata" in builder.info.features else {}
    if "episode_id" not in meta:
        return []
    if isinstance(meta["episode_id"], tfds.features.Text):
        return [text(e) for e in _id_records(builder, split).take(take).as_numpy_iterator()]
    read = tfds.ReadConfig(interleave_cycle_length=1)
    ds = builder.as_dataset(split=split, shuffle_files=False, decoders=_skip_frames(builder), read_config=read)
    ids = ds.take(take).map(tf.autograph.experimental.do_not_convert(lambda ep: ep["episode_metadata"]["episode_id"]))
    return [text(e) for e in without_autotune(ids).as_numpy_iterator()]


def _id_records(builder: tfds.core.DatasetBuilder, split: str) -> tf.data.Dataset:
    """Each record's ``episode_metadata/episode_id`` (a text feature), in the order ``as_dataset`` reads them.

    The split's shard files in its file instructions' order, each instruction's skip and take as
    TFDS applies them (``shuffle_files=False``, one shard at a time), all through one reader: one
    made for each shard traced a function each, ~13 ms apiece (1.3 s over a nightly's 100 shards).
    """
    key = "episode_metadata/episode_id"  # TFDS's flat key of the nested feature
    spec = {key: tf.io.FixedLenFeature([], tf.string)}
    instructions = builder.info.splits[split].file_instructions
    shards = tf.data.Dataset.from_tensor_slices(
        (
            tf.constant([fi.filename for fi in instructions], tf.string, shape=(len(instructions),)),
            tf.constant([fi.skip for fi in instructions], tf.int64, shape=(len(instructions),)),
            tf.constant([fi.take for fi in instructions], tf.int64, shape=(len(instructions),)),  # -1: to the end
        )
    )

    @tf.autograph.experimental.do_not_convert
    def shard(name: tf.Tensor, skip: tf.Tensor, take: tf.Tensor) -> tf.data.Dataset:
        return tf.data.TFRecordDataset(name).skip(skip).take(take)

    @tf.autograph.experimental.do_not_convert
    def episode_id(record: tf.Tensor) -> tf.Tensor:
        return tf.io.parse_single_example(record, spec)[key]

    return without_autotune(shards.flat_map(shard).map(episode_id))


def fresh_reads(orders: Mapping[str, Sequence[str]], known: Mapping[str, Any]) -> tfds.core.ReadInstruction | None:
    """One read instruction for the episodes of ``orders`` (split -> ids in read order) not in ``known``.

    Each run of consecutive unknown records is one slice (``train[3:5]``); the slices are read in
    the order given, so the records come in the order a whole pass meets them. None: all are known.
    """
    slices = []
    for split, order in orders.items():
        start = 0
        for unknown, run in itertools.groupby(order, key=lambda e: e not in known):
            stop = start + len(list(run))
            if unknown:
                slices.append(tfds.core.ReadInstruction(split, from_=start, to=stop, unit="abs"))
            start = stop
    return functools.reduce(operator.add, slices) if slices else None


def read_orders(builder: tfds.core.DatasetBuilder, splits: Sequence[str], take: int) -> dict[str, list[str]] | None:
    """Split -> the episode ids of its records in read order, over ``splits`` up to ``take`` in all.

    None when the records cannot name their episodes: no ``episode_metadata/episode_id``, or ids
    that repeat (Bridge's is the episode's index in its source file) and so name no one episode.
    """
    meta = builder.info.features["episode_metadata"] if "episode_metadata" in builder.info.features else {}
    if "episode_id" not in meta:
        return None
    orders: dict[str, list[str]] = {}
    left = take
    for split in splits:
        if left <= 0:
            break
        orders[split] = episode_ids(builder, split, take=left)
        left -= len(orders[split])
    ids = [e for order in orders.values() for e in order]
    return orders if len(set(ids)) == len(ids) else None


def target_batch(t: Target, plan: Plan, ep: dict[str, Any], has_language: bool) -> dict[str, Any]:
    """One episode element of :func:`episode_pipeline` as the target's inputs (keys as :func:`check_batch`)."""
    framed = np.asarray(ep["framed"], dtype=bool)
    T, F = framed.shape[0], int(framed.sum())
    obs = ep["observation"]
    out: dict[str, Any] = {}
    for cam in t.cameras:
        absent = cam.name in plan.absent
        out[cam.name] = (
            np.zeros((F, cam.height, cam.width, 3), np.uint8) if absent else ep[f"{cam.name}@{cam.height}x{cam.width}"]
        )
    for p in t.proprio:
        out[p.key] = np.asarray(obs[p.key])
    out[t.action.key] = np.asarray(ep[t.action.key])
    full = np.asarray(obs["modality_mask"], dtype=bool) if "modality_mask" in obs else np.ones((T, 0), bool)
    cols = [
        np.zeros(T, bool)
        if m in plan.absent
        else full[:, plan.mask_cols[m]]
        if m in plan.mask_cols
        else np.ones(T, bool)
        for m in t.modalities
    ]
    out[MASK] = np.stack(cols, axis=1) if cols else np.zeros((T, 0), bool)
    out[INSTRUCTION] = np.asarray(ep["language_instruction"]) if has_language else np.array([b""] * T, dtype=object)
    out[EPISODE] = np.array([ep["episode_id"]] * T, dtype=object)
    out[STEP] = np.arange(T)
    out[FRAMES] = framed
    return out


def _bins(n: int, k: int) -> list[tuple[int, int]]:
    """``k`` non-empty [start, stop) ranges covering ``range(n)`` (they overlap when n < k)."""
    edges = np.linspace(0, n, k + 1).astype(int)
    return [(min(a, n - 1), max(b, min(a, n - 1) + 1)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


class NumpyPolicy:
    """A tiny random policy (fixed seed) over every input of a target; a masked modality contributes zeros.

    Cameras: 4x4 average pool of the [0, 1] image -> linear -> relu; proprio: linear -> tanh; language:
    a byte histogram -> linear; each modality's features times its mask; then tanh MLP -> action.
    """

    POOL, CAM, VEC, HIDDEN = 4, 16, 8, 32

    def __init__(self, t: Target, seed: int = SEED) -> None:
        rng = np.random.default_rng(seed)
        self.t = t
        cam_in = self.POOL * self.POOL * 3
        self.w = {c.name: rng.normal(0, cam_in**-0.5, (cam_in, self.CAM)) for c in t.cameras}
        self.w |= {p.key: rng.normal(0, p.dim**-0.5, (p.dim, self.VEC)) for p in t.proprio}
        if t.language:
            self.w[INSTRUCTION] = rng.normal(0, 1.0, (256, self.VEC))
        n = self.CAM * len(t.cameras) + self.VEC * (len(t.proprio) + int(t.language))
        self.w1 = rng.normal(0, n**-0.5, (n, self.HIDDEN))
        self.w2 = rng.normal(0, self.HIDDEN**-0.5, (self.HIDDEN, t.action.dim))

    def _pool(self, images: np.ndarray) -> np.ndarray:
        """(B, h, w, 3) uint8 -> (B, POOL*POOL*3): each POOL x POOL grid cell's mean, in [0, 1].

        The grid is over the every-4th-pixel image (a tiny network's input), cell-major then channel.
        """
        x = images[:, ::4, ::4]  # (B, H/4, W/4, 3)
        rows_, cols = _bins(x.shape[1], self.POOL), _bins(x.shape[2], self.POOL)
        if x.shape[1] >= self.POOL and x.shape[2] >= self.POOL:  # disjoint cells: two reduceat sums, no float copy
            sums = np.add.reduceat(x, [a for a, _ in rows_], axis=1, dtype=np.float32)
            sums = np.add.reduceat(sums, [a for a, _ in cols], axis=2)  # (B, POOL, POOL, 3)
            counts = np.outer([b - a for a, b in rows_], [b - a for a, b in cols]).astype(np.float32)
            return (sums / (counts[None, :, :, None] * 255.0)).reshape(x.shape[0], -1)
        x = x.astype(np.float32) / 255.0  # a tiny image: cells overlap
        cells = [x[:, r0:r1, c0:c1].mean(axis=(1, 2)) for r0, r1 in rows_ for c0, c1 in cols]
        return np.concatenate(cells, axis=1)

    def __call__(self, batch: dict[str, Any]) -> np.ndarray:
        """(B, action dim) float64 for one batch of the target's inputs."""
        mask = np.asarray(batch[MASK], dtype=np.float64)
        col = {m: j for j, m in enumerate(self.t.modalities)}
        ones = np.ones(mask.shape[0])
        feats = []
        for c in self.t.cameras:
            m = mask[:, col[c.name]]
            feats.append(np.maximum(self._pool(np.asarray(batch[c.name])) @ self.w[c.name], 0) * m[:, None])
        for p in self.t.proprio:
            m = mask[:, col[p.key]] if p.key in col else ones
            feats.append(np.tanh(np.asarray(batch[p.key], np.float64) @ self.w[p.key]) * m[:, None])
        if self.t.language:
            hist = np.zeros((mask.shape[0], 256))
            for i, s in enumerate(batch[INSTRUCTION]):
                b = np.frombuffer(s if isinstance(s, bytes) else str(s).encode(), dtype=np.uint8)
                hist[i] = np.bincount(b, minlength=256) / max(b.size, 1)
            feats.append(hist @ self.w[INSTRUCTION])
        return np.tanh(np.concatenate(feats, axis=1) @ self.w1) @ self.w2


def _splits(builder: tfds.core.DatasetBuilder) -> list[str]:
    known = [s.value for s in Split]
    have = list(builder.info.splits)
    return [s for s in known if s in have] + sorted(s for s in have if s not in known)


def verify_rlds(
    dataset_dir: Path,
    targets: Sequence[Target],
    *,
    max_episodes: int = 100,
    mask_names: Sequence[str] | None = None,
    frame_stride: int = FRAME_STRIDE,
    known: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
    ready: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Read the RLDS dataset as each target's loader would and check every step it yields.

    With ``known`` (episode id -> target name -> :meth:`Tally.state`, from an earlier verification
    of the same episode record), those episodes are not decoded or checked again, and their records
    not parsed but for their ids (:func:`read_orders`): one pipeline reads the other episodes' records
    (:func:`fresh_reads`), and the known findings are merged where their episodes stand in the read
    order, so the result is the one a full pass would give. The
    findings of the episodes read now are returned per episode (``episodes``), for the caller to keep.

    Args:
        dataset_dir: ``<data_dir>/<name>/<version>/`` (holds ``dataset_info.json``).
        targets: the targets (those without ``rlds`` in their ``loaders`` are reported skipped).
        max_episodes: episodes read per target, over the splits in train, val, test order.
        mask_names: the modality mask's names, when the dataset's ``modality_mask`` doc does not list them.
        frame_stride: frames are decoded on every ``frame_stride``-th step and the last (1: every step).
        known: findings of episodes verified before (see above); an episode is known only when
            every active target has a state for it.
        ready: called once everything is set up (the dataset opened, the first split's pipeline
            made; with ``known``, every record's id read and the others' pipeline made), before any
            episode is decoded: a caller that staggers the loaders blocks in it.

    Returns:
        ``{"loader": "rlds", "passed", "dataset_dir", "splits", "targets": [per-target result],
        "episodes": {episode id: {target name: state}}}`` (the episodes read now, by their
        ``episode_metadata/episode_id``).
    """
    builder = tfds.builder_from_directory(str(dataset_dir))
    schema = rlds_schema(builder, dataset_dir)
    if mask_names is not None:
        schema = ExportSchema(schema.shapes, schema.dtypes, tuple(mask_names), schema.has_language, schema.where)
    splits = _splits(builder)
    by_name: dict[str, dict[str, Any]] = {}
    active: list[tuple[Target, Plan, Tally]] = []
    for t in targets:
        if Loader.RLDS not in t.loaders:
            by_name[t.name] = skipped(t, "rlds")
            continue
        plan = plan_target(t, schema)
        unnamed = [m for m in t.modalities if m in schema.shapes and m not in plan.mask_cols]
        if unnamed and "modality_mask" in schema.shapes:
            extra = (f"{t.name}: modality_mask of {dataset_dir} does not name {unnamed}; pass mask_names",)
            plan = replace(plan, problems=plan.problems + extra)
        if plan.problems:
            by_name[t.name] = Tally(t, "rlds", plan).result(splits={})
        else:
            active.append((t, plan, Tally(t, "rlds", plan)))
    # one tf.data pass for every target: each frame is decoded once, resized once per size a target reads
    per_split: dict[str, int] = {}
    states: dict[str, dict[str, Any]] = {}
    if active:
        sizes = _frame_sizes(active)
        policies = {t.name: NumpyPolicy(t) for t, _, _ in active}
        names = [t.name for t, _, _ in active]
        reuse = {e: s for e, s in (known or {}).items() if all(n in s for n in names)}
        seen: Counter[str] = Counter()  # ids read so far

        def check(ep: dict[str, Any]) -> None:
            eid = text(ep["episode_id"])
            seen[eid] += 1
            if seen[eid] > 1:  # an id the dataset repeats (Bridge's is the episode's index in its source file)
                eid = f"{eid}#{seen[eid]}"
            for t, plan, tally in active:
                one = Tally(t, "rlds", plan)
                batch = target_batch(t, plan, ep, schema.has_language)
                check_batch(one, batch)
                framed = rows(batch, batch[FRAMES], cameras=[c.name for c in t.cameras])
                if len(framed[FRAMES]):
                    check_forward(one, policies[t.name](framed), framed)
                states.setdefault(eid, {})[t.name] = one.state()
                tally.absorb(eid, one.state())

        lead = active[0][2]  # every active tally sees the same episodes
        orders = read_orders(builder, splits, max_episodes) if reuse else None
        if orders is not None:  # only the records of episodes not known are read, in one pipeline
            wanted = fresh_reads(orders, reuse)
            pipeline = None
            if wanted is not None:  # traced before ``ready``, as the ids were read: only reading is left after it
                pipeline = episode_pipeline(builder, wanted, sizes, take=max_episodes, frame_stride=frame_stride)
            if ready is not None:
                ready()
            fresh = iter(()) if pipeline is None else pipeline.as_numpy_iterator()
            for split, order in orders.items():
                before = len(lead.episodes)
                for eid in order:  # known episodes merged where they stand in the read order
                    if eid in reuse:
                        for t, _, tally in active:
                            tally.absorb(eid, reuse[eid][t.name])
                        continue
                    ep = next(fresh)
                    if text(ep["episode_id"]) != eid:  # the slices did not read what the ids said: TFDS's order
                        raise RuntimeError(
                            f"{dataset_dir}: {split} read episode {text(ep['episode_id'])!r} where its records "
                            f"hold {eid!r}; verify it without known findings"
                        )
                    check(ep)
                per_split[split] = len(lead.episodes) - before
        else:  # every episode, as it comes
            if splits:  # traced before ``ready``: only reading is left after it
                pipeline = episode_pipeline(builder, splits[0], sizes, take=max_episodes, frame_stride=frame_stride)
            if ready is not None:
                ready()
            for split in splits:
                left = max_episodes - len(lead.episodes)
                if left <= 0:
                    break
                before = len(lead.episodes)
                if split != splits[0]:
                    pipeline = episode_pipeline(builder, split, sizes, take=left, frame_stride=frame_stride)
                for ep in pipeline.as_numpy_iterator():
                    check(ep)
                per_split[split] = len(lead.episodes) - before
    for t, _, tally in active:
        by_name[t.name] = tally.result(splits=per_split)
    results = [by_name[t.name] for t in targets]
    return {
        "loader": "rlds",
        "passed": all(r["passed"] for r in results),
        "dataset_dir": str(dataset_dir),
        "splits": splits,
        "targets": results,
        "episodes": states,
    }
