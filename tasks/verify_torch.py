"""Verify the HDF5 export the way a PyTorch loader reads it (Diffusion Policy, LeRobot-style).

A ``torch.utils.data.Dataset`` indexes every step of the ``hdf5/<split>/*.h5`` episodes; it reads
each file's small metadata (step count, mask) once up front and closes it, and opens the files for
data lazily in ``__getitem__``, per process, so no h5py handle crosses into a DataLoader worker.
Each step is mapped to the target's inputs (cameras resized to the model's input size with
``torch.nn.functional.interpolate``, bilinear with antialias, back to uint8) and batched by a
``DataLoader``; the checks and the result are :mod:`tasks.verify`'s, the tiny policy is a
``torch.nn.Module``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset, default_collate

from tasks.targets import ACTION_HDF5_PATHS, STATE_KEY, Loader, Target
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
    frame_steps,
    plan_target,
    rows,
    skipped,
)
from tasks.vocab import Split


def _text(value: Any) -> str:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def export_files(export_dir: Path) -> list[tuple[str, Path]]:
    """``(split, path)`` of every episode file, splits in train, val, test order, files sorted."""
    root = Path(export_dir) / "hdf5"
    return [(s.value, p) for s in Split for p in sorted((root / s.value).glob("*.h5"))]


def hdf5_schema(path: Path) -> ExportSchema:
    """Per-step keys, shapes and dtypes of one export episode (``/observations/*``, ``/actions``...)."""
    with h5py.File(path, "r") as f:
        shapes = {k: tuple(int(n) for n in f["observations"][k].shape[1:]) for k in f["observations"]}
        dtypes = {k: f["observations"][k].dtype.name for k in f["observations"]}
        for key, where in ACTION_HDF5_PATHS.items():
            if where in f:
                shapes[key], dtypes[key] = tuple(int(n) for n in f[where].shape[1:]), f[where].dtype.name
        names = tuple(_text(n) for n in f["modality_mask"].attrs["names"]) if "modality_mask" in f else ()
        has_language = "language_instruction" in f.attrs
    return ExportSchema(shapes, dtypes, names, has_language, f"/observations of {path}")


@dataclass(frozen=True)
class Episode:
    """What the dataset keeps of one file in the parent process: no handle, only small values."""

    path: Path
    steps: int
    mask: tuple[bool, ...]  # over the target's modalities
    instruction: str
    frames: tuple[bool, ...] = ()  # per step: its frames are read (all when empty)


def resize_batch(frames: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(F, H, W, 3) uint8 -> (F, height, width, 3) uint8: bilinear with antialias, on the batch at once.

    Torch's uint8 kernel (the one torchvision's ``resize`` uses) on a channels-last view of the
    frames: no float copy of the batch; it rounds each pixel as a float resize would within 1.
    Frames already at the size pass through as they are.
    """
    if tuple(frames.shape[1:3]) == (height, width):
        return frames
    if frames.shape[0] == 0:
        return torch.zeros((0, height, width, 3), dtype=torch.uint8)
    y = F.interpolate(frames.permute(0, 3, 1, 2), (height, width), mode="bilinear", antialias=True)
    return y.permute(0, 2, 3, 1).contiguous()


def step_inputs(
    t: Target,
    plan: Plan,
    ep: Episode,
    f: h5py.File,
    s: int,
    read: dict[Any, Any],
    cache: dict[Any, Any] | None = None,
) -> dict:
    """Step ``s`` of an open episode file as one target's inputs, cameras at the file's size.

    ``read`` shares the step's frames between targets; ``cache`` is the episode's, across its
    steps: its whole (T, d) vector arrays by path, read once (a per-step h5py read costs more than
    the row), and its frames' h5py datasets by ``("dataset", path)`` (a path lookup costs as much
    as a small read). Frames are
    read only on the steps ``ep.frames`` picks; elsewhere a camera is None, which
    :func:`collate_steps` leaves out of the batch (no zeros are made and stacked). The batch's
    frames are resized to the target's sizes after collation (:func:`resize_cameras`).
    """
    cache = {} if cache is None else cache

    def frame(path: str) -> torch.Tensor:
        if path not in read:
            if ("dataset", path) not in cache:
                cache["dataset", path] = f[path]
            read[path] = torch.from_numpy(cache["dataset", path][s])
        return read[path]

    def vector(path: str) -> np.ndarray:
        if path not in cache:
            cache[path] = f[path][()]
        return cache[path][s]

    framed = not ep.frames or ep.frames[s]
    out: dict[str, Any] = {}
    for cam in t.cameras:
        if not framed:
            out[cam.name] = None
        elif cam.name in plan.absent:
            out[cam.name] = torch.zeros((cam.height, cam.width, 3), dtype=torch.uint8)
        else:
            out[cam.name] = frame(f"observations/{cam.name}")
    for p in t.proprio:
        out[p.key] = torch.from_numpy(np.asarray(vector(f"observations/{p.key}"), dtype=np.float32))
    out[t.action.key] = torch.from_numpy(np.asarray(vector(ACTION_HDF5_PATHS[t.action.key]), np.float32))
    out[MASK] = torch.tensor(ep.mask, dtype=torch.bool)
    out[INSTRUCTION], out[EPISODE], out[STEP], out[FRAMES] = ep.instruction, ep.path.stem, s, framed
    return out


def collate_steps(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A ``DataLoader`` ``collate_fn``: torch's default collation, cameras stacked on their framed steps only.

    A camera is None on the steps whose frames are not read; its batch tensor is ``(F, h, w, 3)``
    of the others (None when there are none). Nested dicts (one per target) are collated key by key.
    """
    first = items[0]
    out: dict[str, Any] = {}
    for key, value in first.items():
        column = [item[key] for item in items]
        if isinstance(value, Mapping):
            out[key] = collate_steps(column)
        elif value is None or any(v is None for v in column):
            frames = [v for v in column if v is not None]
            out[key] = torch.stack(frames) if frames else None
        else:
            out[key] = default_collate(column)
    return out


class ExportSteps(Dataset):
    """Every step of the export's episode files as one target's inputs."""

    def __init__(self, episodes: Sequence[Episode], t: Target, plan: Plan) -> None:
        self.episodes, self.t, self.plan = list(episodes), t, plan
        self.index = [(e, s) for e, ep in enumerate(self.episodes) for s in range(ep.steps)]
        # the episode being read: its index, its file (the only one open) and its vector arrays and datasets
        self._current: tuple[int, h5py.File, dict[Any, Any]] | None = None
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.index)

    def _open(self, e: int) -> tuple[h5py.File, dict[Any, Any]]:
        """Episode ``e``'s open file and cache; the one open before is closed.

        Steps are read in order, so the episode before is done: an open file keeps its metadata and
        chunk caches (100 left open held ~80 MB more than 10).
        """
        if self._pid != os.getpid():  # a forked worker: never use the parent's handle
            self._current, self._pid = None, os.getpid()
        if self._current is None or self._current[0] != e:
            self.close()
            self._current = (e, h5py.File(self.episodes[e].path, "r"), {})
        return self._current[1], self._current[2]

    def __getitem__(self, i: int) -> dict[str, Any]:
        e, s = self.index[i]
        f, cache = self._open(e)
        return step_inputs(self.t, self.plan, self.episodes[e], f, s, {}, cache)

    def close(self) -> None:
        """Close this process's open file (its cached datasets go with it)."""
        if self._current is not None:
            self._current[1].close()
        self._current = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_current": None}  # a spawned worker opens its own


class SharedSteps(ExportSteps):
    """Every step as the inputs of several targets at once: each array is read from the file once.

    Items are ``{target name: that target's inputs}``; the targets must read the same episodes.
    """

    def __init__(self, members: Sequence[tuple[Target, Plan, Sequence[Episode]]]) -> None:
        super().__init__(members[0][2], members[0][0], members[0][1])
        self.members = [(t, plan, list(eps)) for t, plan, eps in members]

    def __getitem__(self, i: int) -> dict[str, Any]:
        e, s = self.index[i]
        (f, cache), read = self._open(e), {}
        return {t.name: step_inputs(t, plan, eps[e], f, s, read, cache) for t, plan, eps in self.members}


def scan_episodes(
    files: Sequence[Path], t: Target, plan: Plan, frame_stride: int = FRAME_STRIDE
) -> tuple[list[Episode], list[tuple[Path, str]]]:
    """Step count, the target's mask bits and the instruction of each file; files that cannot be read are problems.

    Each episode's frames are read on the steps :func:`tasks.verify.frame_steps` picks.

    A file is left out (with a problem naming it and the key) when it lacks a key the target reads or a key's
    row count is not the file's step count.
    """
    episodes, problems = [], []
    keys = [c.name for c in t.cameras if c.name not in plan.absent] + [p.key for p in t.proprio]
    for path in files:
        with h5py.File(path, "r") as f:
            steps = int(f["timestamps_ns"].shape[0])
            datasets = {k: f["observations"].get(k) for k in keys}
            datasets[t.action.key] = f.get(ACTION_HDF5_PATHS[t.action.key])
            bad = {k: "missing" if d is None else f"{d.shape[0]} rows" for k, d in datasets.items()}
            bad = {k: v for k, v in bad.items() if v != f"{steps} rows"}
            if bad:
                problems.append((path, f"{t.name}: {path.name} cannot be read for {bad} (T={steps})"))
                continue
            full = np.asarray(f["modality_mask"][()], bool) if "modality_mask" in f else np.ones(0, bool)
            names = [_text(n) for n in f["modality_mask"].attrs["names"]] if "modality_mask" in f else []
            mask = tuple(
                False if m in plan.absent else bool(full[names.index(m)]) if m in names else True for m in t.modalities
            )
            picked = tuple(bool(b) for b in frame_steps(steps, frame_stride))
            episodes.append(Episode(path, steps, mask, _text(f.attrs.get("language_instruction", "")), picked))
    return episodes, problems


class TinyPolicy(nn.Module):
    """A tiny randomly initialised policy (fixed seed) consuming every input of a target.

    Each camera: every 4th pixel (as :class:`tasks.verify_rlds.NumpyPolicy` reads it) -> 3x3 conv ->
    relu -> 2x2 average pool; each proprio vector: linear -> tanh; the instruction: a mean byte
    embedding. Each modality's features are multiplied by its mask, so a masked-out modality
    contributes zeros; a tanh MLP maps them to an action-sized vector.
    """

    def __init__(self, t: Target, seed: int = SEED) -> None:
        super().__init__()
        self.t = t
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.cams = nn.ModuleDict(
                {
                    c.name: nn.Sequential(
                        nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(2), nn.Flatten()
                    )
                    for c in t.cameras
                }
            )
            self.props = nn.ModuleDict({p.key: nn.Linear(p.dim, 8) for p in t.proprio})
            self.lang = nn.EmbeddingBag(256, 8, mode="mean") if t.language else None
            n = 32 * len(t.cameras) + 8 * (len(t.proprio) + int(t.language))
            self.head = nn.Sequential(nn.Linear(n, 32), nn.Tanh(), nn.Linear(32, t.action.dim))

    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        """(B, action dim) for one collated batch of :class:`ExportSteps` items."""
        mask = batch[MASK].float()  # (B, M)
        col = {m: j for j, m in enumerate(self.t.modalities)}
        feats = []
        for c in self.t.cameras:
            x = batch[c.name][:, ::4, ::4].permute(0, 3, 1, 2).float() / 255.0  # (B, 3, h/4, w/4)
            feats.append(self.cams[c.name](x) * mask[:, col[c.name], None])
        for p in self.t.proprio:
            m = mask[:, col[p.key], None] if p.key != STATE_KEY else 1.0
            feats.append(torch.tanh(self.props[p.key](batch[p.key])) * m)
        if self.lang is not None:
            texts = list(batch[INSTRUCTION])  # a batch holds few distinct instructions: each encoded once
            byte_codes = {s: np.frombuffer(s.encode("utf-8"), dtype=np.uint8) for s in dict.fromkeys(texts)}
            codes = [byte_codes[s] for s in texts]
            offsets = torch.tensor([0, *np.cumsum([len(c) for c in codes])[:-1].tolist()], dtype=torch.long)
            flat = np.concatenate(codes) if codes else np.zeros(0, np.uint8)
            feats.append(self.lang(torch.from_numpy(flat.astype(np.int64)), offsets))
        return self.head(torch.cat(feats, dim=1))


def _select(batch: dict[str, Any], picked: np.ndarray, cameras: Sequence[str]) -> dict[str, Any]:
    """The rows ``picked`` of a collated batch (tensors indexed, lists of strings filtered).

    The ``cameras`` are kept as they are: their tensors hold the picked (framed) steps only.
    """
    out = {}
    index = torch.from_numpy(picked)
    for k, v in batch.items():
        if k in cameras:
            out[k] = v
        elif isinstance(v, torch.Tensor):
            out[k] = v[index]
        else:
            out[k] = [x for x, p in zip(v, picked, strict=True) if p]
    return out


def _numpy(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v, dtype=object) for k, v in batch.items()}


def resize_cameras(t: Target, batch: dict[str, Any], memo: dict[tuple[str, int, int], torch.Tensor]) -> dict[str, Any]:
    """The collated batch with each of the target's cameras resized to its input size, batch-wise.

    ``memo`` shares the resizes of one DataLoader batch between the targets that read it (their
    cameras are the same frames of the same steps); a camera with no framed step becomes
    ``(0, h, w, 3)``.
    """
    out = dict(batch)
    for c in t.cameras:
        frames = batch[c.name]
        if frames is None:
            out[c.name] = torch.zeros((0, c.height, c.width, 3), dtype=torch.uint8)
            continue
        key = (c.name, c.height, c.width)
        if key not in memo:
            memo[key] = resize_batch(frames, c.height, c.width)
        out[c.name] = memo[key]
    return out


def _check_steps(t: Target, batch: dict[str, Any], policy: TinyPolicy, states: dict[str, dict[str, Tally]]) -> None:
    """One DataLoader batch of the target's inputs (cameras resized), checked episode by episode into ``states``.

    The batch's cameras hold its framed steps only (:func:`collate_steps`), in step order. The tiny
    policy runs once on all of the batch's framed steps (each row's output depends on its row only).
    """
    cams = [c.name for c in t.cameras]
    framed = np.asarray(batch[FRAMES], dtype=bool)
    arrays = _numpy(batch)
    episodes = arrays[EPISODE]
    out_rows = np.flatnonzero(framed)  # the batch row of each output row of the policy
    out = policy(_select(batch, framed, cams)).numpy() if framed.any() else None
    for eid in dict.fromkeys(episodes.tolist()):
        here = episodes == eid
        rows_here = here[framed]  # which of the batch's camera rows are this episode's
        part = {k: v[rows_here] if k in cams else v[here] for k, v in arrays.items()}
        tally = states[eid][t.name]
        check_batch(tally, part)
        if part[FRAMES].any():
            check_forward(tally, out[here[out_rows]], rows(part, part[FRAMES], cams))


def _read_groups(
    groups: Mapping[Any, list[tuple[Target, Plan, list[Episode]]]],
    batch_size: int,
    num_workers: int,
    states: dict[str, dict[str, Tally]],
) -> None:
    """One DataLoader pass per group of targets that read the same episodes, checked into ``states``."""
    for members in groups.values():
        data = SharedSteps(members)
        loader = DataLoader(
            data, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate_steps
        )
        policies = {t.name: TinyPolicy(t).eval() for t, _, _ in members}
        try:
            with torch.no_grad():
                for batch in loader:
                    memo: dict[tuple[str, int, int], torch.Tensor] = {}
                    for t, _, _ in members:
                        _check_steps(t, resize_cameras(t, batch[t.name], memo), policies[t.name], states)
        finally:
            data.close()


def verify_hdf5(
    export_dir: Path,
    targets: Sequence[Target],
    *,
    max_episodes: int = 100,
    batch_size: int = 32,
    num_workers: int = 0,
    frame_stride: int = FRAME_STRIDE,
    known: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
) -> dict[str, Any]:
    """Read the HDF5 export through a torch DataLoader per target and check every step it yields.

    With ``known`` (episode id -> target name -> :meth:`Tally.state`, from an earlier verification
    of the same episode file), those files are not read again: their findings are merged in read
    order, so the result is the one a full pass would give. The findings of the episodes read now
    are returned per episode (``episodes``), for the caller to keep.

    Args:
        export_dir: the export root (holds ``hdf5/<split>/*.h5``).
        targets: the targets (those without ``hdf5`` in their ``loaders`` are reported skipped).
        max_episodes: episodes read per target, over the splits in train, val, test order.
        batch_size: steps per batch.
        num_workers: DataLoader worker processes (0: in this process, the cheap default).
        frame_stride: frames are read on every ``frame_stride``-th step and the last (1: every step).
        known: findings of episodes verified before (see above); an episode is known only when
            every target that reads HDF5 has a state for it.

    Returns:
        ``{"loader": "hdf5", "passed", "export_dir", "splits", "targets": [per-target result],
        "episodes": {episode id: {target name: state}}}`` (the episodes read now).
    """
    files = export_files(export_dir)
    chosen = files[:max_episodes]
    schema = hdf5_schema(files[0][1]) if files else None
    plans = {t.name: plan_target(t, schema) for t in targets if schema is not None and Loader.HDF5 in t.loaders}
    readers = [name for name, plan in plans.items() if not plan.problems]
    reuse = {e: s for e, s in (known or {}).items() if all(n in s for n in readers)}
    unread = [p for _, p in chosen if p.stem not in reuse]
    done: dict[str, dict[str, Any]] = {}  # targets with a result already (skipped, or nothing to read)
    tallies: dict[str, Tally] = {}
    states: dict[str, dict[str, Tally]] = {}  # episode id -> target name -> what it found (read now)
    active: list[tuple[Target, Plan, list[Episode]]] = []
    for t in targets:
        if Loader.HDF5 not in t.loaders:
            done[t.name] = skipped(t, "hdf5")
            continue
        if not files:
            plan = Plan((), {}, (f"{t.name}: no episode files under {Path(export_dir) / 'hdf5'}/{{train,val,test}}/",))
            done[t.name] = Tally(t, "hdf5", plan).result()
            continue
        plan = plans[t.name]
        tallies[t.name] = Tally(t, "hdf5", plan)
        if plan.problems:
            continue
        episodes, problems = scan_episodes(unread, t, plan, frame_stride)
        for path in unread:
            states.setdefault(path.stem, {})[t.name] = Tally(t, "hdf5", plan)
        for path, problem in problems:
            states[path.stem][t.name].file_problems.append(problem)
        if episodes:
            active.append((t, plan, episodes))
    # targets that read the same episodes share one DataLoader pass: every frame is read and decompressed once
    groups: dict[tuple[tuple[str, int], ...], list[tuple[Target, Plan, list[Episode]]]] = {}
    for member in active:
        groups.setdefault(tuple((str(e.path), e.steps) for e in member[2]), []).append(member)
    _read_groups(groups, batch_size, num_workers, states)
    for _, path in chosen:  # every episode's findings, in read order
        for name, tally in tallies.items():
            if tally.plan.problems:
                continue
            state = reuse[path.stem][name] if path.stem in reuse else states[path.stem][name].state()
            tally.absorb(path.stem, state)
    split_of = {p.stem: s for s, p in chosen}
    results = []
    for t in targets:
        if t.name in done:
            results.append(done[t.name])
            continue
        tally = tallies[t.name]
        per_split = {s: sum(split_of.get(e) == s for e in tally.episodes) for s in dict.fromkeys(split_of.values())}
        results.append(tally.result(splits=per_split))
    return {
        "loader": "hdf5",
        "passed": all(r["passed"] for r in results),
        "export_dir": str(export_dir),
        "splits": sorted({s for s, _ in files}, key=[x.value for x in Split].index),
        "targets": results,
        "episodes": {e: {n: tally.state() for n, tally in by.items()} for e, by in states.items()},
    }
