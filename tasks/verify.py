"""Verify that every target model's loader can consume the export (RLDS via tf.data, HDF5 via torch).

Per target and loader: the export must carry the target's required cameras, proprio vectors and
action (a schema check naming the target, the key and the yaml); then every step read is resized
to the model's input size and checked for shape, dtype, NaN/inf, the yaml's value ranges and
masked-out modalities being zeros; and a tiny randomly initialised policy (fixed seed) that
multiplies each modality's features by its mask must give a finite action on every step.

This module holds what both loaders share (the schema plan, the per-batch checks, the result);
``tasks.verify_rlds`` (tensorflow) and ``tasks.verify_torch`` (torch) are imported only when used.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasks.targets import Target

TORCH_MISSING = "torch not installed: pip install -e '.[verify]' (torch==2.13.0)"
SEED = 0  # the tiny policies' weights; fixed so a result never depends on the run
# Batch keys that are not model inputs (a target's cameras and proprio keys never start with "_").
MASK, INSTRUCTION, EPISODE, STEP = "_mask", "_instruction", "_episode", "_step"
#: (B,) bool: the steps whose camera frames the loader decoded and resized (a batch's cameras hold those rows only).
FRAMES = "_frames"
#: Every k-th step of an episode (and its last) goes through the image path and the forward pass.
FRAME_STRIDE = 4


def frame_steps(steps: int, stride: int) -> np.ndarray:
    """(steps,) bool: the steps whose frames are decoded: every ``stride``-th from the first, and the last.

    Every step's vectors, mask and language are checked; decoding, resizing and the forward pass
    cost nearly all of a loader's time, and one step in ``stride`` of every episode still reads
    frames from every episode file, split and shard.
    """
    picked = np.arange(steps) % max(stride, 1) == 0
    if steps:
        picked[-1] = True
    return picked


def rows(batch: Mapping[str, Any], which: np.ndarray, cameras: Sequence[str] = ()) -> dict[str, Any]:
    """The sub-batch of the rows ``which`` (a (B,) bool) of every key but ``cameras`` (already those rows)."""
    return {k: v if k in cameras else np.asarray(v)[which] for k, v in batch.items()}


@dataclass(frozen=True)
class ExportSchema:
    """What an export carries per step: key -> shape and dtype, the mask's names, and where it is."""

    shapes: dict[str, tuple[int, ...]]  # observation keys and action keys, per-step shape
    dtypes: dict[str, str]
    mask_names: tuple[str, ...]
    has_language: bool
    where: str  # "the RLDS features of <dir>", "/observations of <file>"


@dataclass(frozen=True)
class Plan:
    """How one target reads one export.

    Attributes:
        absent: optional cameras the export lacks: fed as zeros with mask False.
        mask_cols: target modality -> its column in the export's modality mask (others: always recorded).
        problems: schema problems; the target is not read when there are any.
        unavailable: the problems that say the export lacks an input the target reads (a
            dataset recorded without that camera): the target does not apply to this dataset,
            which the report says, rather than a broken export.
    """

    absent: tuple[str, ...]
    mask_cols: dict[str, int]
    problems: tuple[str, ...]
    unavailable: tuple[str, ...] = ()


def plan_target(t: Target, schema: ExportSchema) -> Plan:
    """Match the target's inputs against the export's keys; every mismatch is a problem naming key and yaml."""
    problems: list[str] = []
    unavailable: list[str] = []
    absent: list[str] = []
    for cam in t.cameras:
        shape, dtype = schema.shapes.get(cam.name), schema.dtypes.get(cam.name)
        if shape is None:
            if cam.required:
                unavailable.append(
                    f"{t.name}: required camera '{cam.name}' is not in the export ({schema.where}); "
                    f"export it, or set required: false for it in {t.where}"
                )
            else:
                absent.append(cam.name)
        elif len(shape) != 3 or shape[-1] != 3 or dtype != "uint8":
            problems.append(f"{t.name}: camera '{cam.name}' is {dtype} {shape}, expected uint8 (H, W, 3) RGB")
    present = len(t.cameras) - len(absent)
    if present < t.min_cameras:
        unavailable.append(
            f"{t.name}: the export carries {present} of its cameras {list(t.camera_names)}, "
            f"but {t.where} asks for min_cameras: {t.min_cameras}"
        )
    for key, dim, what in [*((p.key, p.dim, "proprio") for p in t.proprio), (t.action.key, t.action.dim, "action")]:
        shape = schema.shapes.get(key)
        if shape is None:
            unavailable.append(f"{t.name}: {what} '{key}' is not in the export ({schema.where}); needed by {t.where}")
        elif shape != (dim,) or not np.issubdtype(np.dtype(schema.dtypes[key]), np.floating):
            problems.append(
                f"{t.name}: {what} '{key}' is {schema.dtypes[key]} {shape}, {t.where} expects float ({dim},)"
            )
    if t.language and not schema.has_language:
        unavailable.append(f"{t.name}: the export has no language_instruction, which {t.where} reads")
    cols = {m: schema.mask_names.index(m) for m in t.modalities if m in schema.mask_names and m not in absent}
    return Plan(tuple(absent), cols, tuple(unavailable + problems), tuple(unavailable))


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


@dataclass
class Tally:
    """One target's findings over the batches of one loader; problems are collected, then reported once."""

    target: Target
    loader: str
    plan: Plan
    episodes: set[str] = field(default_factory=set)
    steps: int = 0
    frame_steps: int = 0  # steps whose frames were decoded and checked
    masked_steps: Counter = field(default_factory=Counter)
    forward_steps: int = 0
    forward_masked_steps: int = 0  # steps with a masked modality that went through the forward pass
    issues: dict[tuple[str, str], list] = field(default_factory=dict)  # (key, what) -> [steps, first place]
    file_problems: list[str] = field(default_factory=list)  # episode files the loader could not read

    def state(self) -> dict[str, Any]:
        """What this tally found, as JSON: for one episode, the cacheable part of a verification.

        :meth:`absorb` of the states of every episode, in read order, gives the tally one pass over
        them gives (counts summed, each issue's first place kept).
        """
        return {
            "steps": self.steps,
            "frame_steps": self.frame_steps,
            "masked_steps": {m: int(n) for m, n in sorted(self.masked_steps.items())},
            "forward_steps": self.forward_steps,
            "forward_masked_steps": self.forward_masked_steps,
            "issues": [[key, what, n, place] for (key, what), (n, place) in self.issues.items()],
            "file_problems": list(self.file_problems),
        }

    def absorb(self, episode_id: str, state: Mapping[str, Any]) -> None:
        """Add one episode's :meth:`state` (read earlier, or just now) to this tally."""
        if state["steps"]:
            self.episodes.add(episode_id)
        self.steps += int(state["steps"])
        self.frame_steps += int(state["frame_steps"])
        self.masked_steps.update({m: int(n) for m, n in state["masked_steps"].items()})
        self.forward_steps += int(state["forward_steps"])
        self.forward_masked_steps += int(state["forward_masked_steps"])
        for key, what, n, place in state["issues"]:
            self.issues.setdefault((key, what), [0, place])[0] += int(n)
        self.file_problems += list(state["file_problems"])

    def issue(self, key: str, what: str, rows: np.ndarray, batch: Mapping[str, Any]) -> None:
        """Record that ``rows`` (a (B,) bool) of the batch have problem ``what`` at ``key``."""
        idx = np.flatnonzero(rows)
        if idx.size == 0:
            return
        i = int(idx[0])
        place = f"episode {_text(batch[EPISODE][i])} step {int(batch[STEP][i])}"
        entry = self.issues.setdefault((key, what), [0, place])
        entry[0] += int(idx.size)

    def result(self, **extra: Any) -> dict[str, Any]:
        """The JSON-able result: passed only with steps read, no schema problem and no issue."""
        problems = list(self.plan.problems) + self.file_problems
        problems += [
            f"{self.target.name}: '{key}' {what} in {n} step(s), first at {place}"
            for (key, what), (n, place) in self.issues.items()
        ]
        if not self.plan.problems and not self.file_problems and self.steps == 0:
            problems.append(f"{self.target.name}: no steps read from the export")
        unavailable = list(self.plan.unavailable)
        if unavailable and problems == unavailable:  # only missing inputs: the target does not apply
            problems = []
        return {
            "target": self.target.name,
            "loader": self.loader,
            "passed": not problems,
            "applicable": not unavailable,
            "not_applicable": unavailable,
            "episodes": len(self.episodes),
            "steps": self.steps,
            "frame_steps": self.frame_steps,
            "problems": problems,
            "masked_steps": {m: int(self.masked_steps[m]) for m in self.target.modalities},
            "absent_optional": list(self.plan.absent),
            "forward": {"steps": self.forward_steps, "masked_steps": self.forward_masked_steps},
            "source": self.target.where,
            **extra,
        }


def _dtype_bounds(dtype: np.dtype) -> tuple[float, float]:
    """The least and greatest value an array of ``dtype`` can hold (infinite for floats)."""
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return float(info.min), float(info.max)
    if dtype == np.bool_:
        return 0.0, 1.0
    return -np.inf, np.inf


def _where(rows_: np.ndarray, flat: np.ndarray, test: Any) -> np.ndarray:
    """(B,) bool: ``test(flat[row], axis=1)`` on the rows ``rows_`` only (False elsewhere); frames are big."""
    out = np.zeros(rows_.shape[0], dtype=bool)
    if rows_.any():
        out[rows_] = test(flat[rows_], axis=1)
    return out


def check_batch(tally: Tally, batch: Mapping[str, Any]) -> None:
    """Shape, dtype, finiteness, value ranges and zeros-where-masked of one batch of the target's inputs.

    Args:
        tally: the target's running findings (updated in place: it is the accumulator of this check).
        batch: numpy arrays: each camera (F, h, w, 3) uint8, each proprio and the action (B, d) float32,
            ``_mask`` (B, M) bool over ``target.modalities``, ``_instruction``, ``_episode``, ``_step``,
            and ``_frames`` (B,) bool, the steps whose frames were decoded (all when absent): each
            camera holds those F rows only, (F, h, w, 3).
    """
    t = tally.target
    mask = np.asarray(batch[MASK], dtype=bool)  # (B, M)
    B = mask.shape[0]
    framed = np.asarray(batch[FRAMES], dtype=bool) if FRAMES in batch else np.ones(B, dtype=bool)
    tally.steps += B
    tally.frame_steps += int(framed.sum())
    tally.episodes.update(_text(e) for e in batch[EPISODE])
    recorded = {m: mask[:, j] for j, m in enumerate(t.modalities)}
    for m, rec in recorded.items():
        tally.masked_steps[m] += int((~rec).sum())
    everywhere = np.ones(B, dtype=bool)
    cameras = {c.name for c in t.cameras}
    F = int(framed.sum())
    expected = {c.name: ((F, c.height, c.width, 3), np.uint8) for c in t.cameras}
    expected |= {p.key: ((B, p.dim), np.float32) for p in t.proprio}
    expected[t.action.key] = ((B, t.action.dim), np.float32)
    usable, nan_allowed = set(), {r.key for r in t.ranges if not r.finite}

    def spread(key: str, local: np.ndarray) -> np.ndarray:  # a camera's (F,) rows -> the batch's (B,)
        if key not in cameras:
            return local
        out = np.zeros(B, dtype=bool)
        out[framed] = local
        return out

    for key, (shape, dtype) in expected.items():
        x = np.asarray(batch[key])
        if x.shape != shape or x.dtype != dtype:
            what = f"is {x.dtype} {x.shape[1:]} after the loader, expected {np.dtype(dtype)} {shape[1:]}"
            tally.issue(key, what, framed if key in cameras else everywhere, batch)
            continue
        usable.add(key)
        flat = x.reshape(x.shape[0], int(np.prod(x.shape[1:])))  # F may be 0: no framed step here
        if np.issubdtype(x.dtype, np.floating) and key not in nan_allowed:
            tally.issue(key, "has NaN/inf values", spread(key, ~np.isfinite(flat).all(axis=1)), batch)
        rec = recorded.get(key, everywhere)
        rec = rec[framed] if key in cameras else rec
        tally.issue(key, "is masked out (mask False) but not zeros", spread(key, _where(~rec, flat, np.any)), batch)
    for r in t.ranges:
        if r.key not in usable:
            continue
        x = np.asarray(batch[r.key])
        x = x.reshape(x.shape[0], int(np.prod(x.shape[1:])))
        v = x if r.index is None else x[:, r.index : r.index + 1]
        rec = recorded.get(r.key, everywhere)
        rec = rec[framed] if r.key in cameras else rec
        part = "" if r.index is None else f"[{r.index}]"
        lowest, highest = _dtype_bounds(v.dtype)
        if r.min is not None and r.min > lowest:  # else no value of this dtype is below (uint8 against 0)
            below = _where(rec, v, lambda a, axis, lo=r.min: (a < lo).any(axis=axis))
            tally.issue(f"{r.key}{part}", f"has values below {r.min}", spread(r.key, below), batch)
        if r.max is not None and r.max < highest:
            above = _where(rec, v, lambda a, axis, hi=r.max: (a > hi).any(axis=axis))
            tally.issue(f"{r.key}{part}", f"has values above {r.max}", spread(r.key, above), batch)
        if r.quat_norm is not None:
            s, tol = r.quat_norm.start, r.quat_norm.tol
            norm = np.linalg.norm(x[:, s : s + 4].astype(np.float64), axis=1)
            what = f"has a quaternion norm off 1 by more than {tol}"
            tally.issue(f"{r.key}[{s}:{s + 4}]", what, spread(r.key, rec & ~(np.abs(norm - 1.0) <= tol)), batch)
    if t.language:
        empty = np.array([not _text(s).strip() for s in batch[INSTRUCTION]], dtype=bool)
        tally.issue("language_instruction", "is empty", empty, batch)


def check_forward(tally: Tally, out: np.ndarray, batch: Mapping[str, Any]) -> None:
    """The tiny policy's output for the batch must be (B, action dim) and finite, masked steps included."""
    mask = np.asarray(batch[MASK], dtype=bool)
    B, dim = mask.shape[0], tally.target.action.dim
    if out.shape != (B, dim):
        tally.issue("forward", f"output is {out.shape[1:]}, expected ({dim},)", np.ones(B, dtype=bool), batch)
        return
    finite = np.isfinite(out).all(axis=1)
    tally.issue("forward", "output is not finite", ~finite, batch)
    tally.forward_steps += int(finite.sum())
    tally.forward_masked_steps += int((finite & ~mask.all(axis=1)).sum()) if mask.shape[1] else 0


def skipped(t: Target, loader: str) -> dict[str, Any]:
    """The result of a target that does not read the export through ``loader`` (its yaml's ``loaders``)."""
    return {"target": t.name, "loader": loader, "passed": True, "skipped": True, "problems": [], "source": t.where}


def failed(t: Target, loader: str, problem: str) -> dict[str, Any]:
    """The result of a target that could not be verified at all."""
    return Tally(t, loader, Plan((), {}, (problem,))).result()


def _torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def verify_rlds(dataset_dir: Path, targets: Sequence[Target], *, max_episodes: int = 100, **kw: Any) -> dict:
    """Every target through ``tfds.builder_from_directory`` + ``tf.data``; see :mod:`tasks.verify_rlds`."""
    from tasks import verify_rlds as impl

    return impl.verify_rlds(Path(dataset_dir), targets, max_episodes=max_episodes, **kw)


def verify_hdf5(export_dir: Path, targets: Sequence[Target], *, max_episodes: int = 100, **kw: Any) -> dict:
    """Every target through a torch ``DataLoader`` over ``hdf5/<split>/*.h5``; see :mod:`tasks.verify_torch`.

    Without torch every target fails with :data:`TORCH_MISSING` (nothing else is checked).
    """
    if not _torch_available():
        results = [failed(t, "hdf5", TORCH_MISSING) for t in targets]
        return {"loader": "hdf5", "passed": False, "export_dir": str(export_dir), "targets": results}
    from tasks import verify_torch as impl

    return impl.verify_hdf5(Path(export_dir), targets, max_episodes=max_episodes, **kw)


#: In a staggered RLDS loader's process: set by the parent once the HDF5 loader is done (see ``verify_export``).
_GATE: Any = None


def _install_gate(gate: Any) -> None:
    """The event a staggered RLDS loader waits on before it reads.

    An initializer's arguments are the only way to hand a spawned worker an event (a call's cannot be).
    """
    global _GATE
    _GATE = gate


def _staggered_rlds_setup(gate: Any, threads: int, initializer: Callable[[str, int], None]) -> None:
    """Process initializer of a staggered RLDS loader: its gate, then ``initializer("rlds", threads)``."""
    _install_gate(gate)
    initializer("rlds", threads)


def _await_gate() -> None:
    """Block until the parent opens the gate; leave if the parent is gone (never an orphan waiting forever)."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    while not _GATE.wait(0.5):
        if parent is not None and not parent.is_alive():
            raise SystemExit("verify: the build process is gone")


def _verify_loader(
    job: tuple[str, str], targets: list[Target], max_episodes: int, frame_stride: int, known: Mapping[str, Any]
) -> dict[str, Any]:
    """One loader's result (runs in a worker process; a staggered RLDS loader waits for the gate to read)."""
    loader, where = job
    kw: dict[str, Any] = {"max_episodes": max_episodes, "frame_stride": frame_stride, "known": known.get(loader)}
    if loader == "rlds":
        kw["ready"] = _await_gate if _GATE is not None else None
        return verify_rlds(Path(where), targets, **kw)
    return verify_hdf5(Path(where), targets, **kw)


def limit_threads(loader: str, threads: int) -> None:
    """Process initializer of a loader run side by side: its library computes on ``threads`` threads.

    TensorFlow's and torch's pools each size themselves to every core; two of them reading at once
    on 2 cores then spend more time contending than computing (100 episodes exported at 256 px:
    both at once 33 s, one after the other 31 s, side by side on one thread each 22-25 s). Called
    first in the loader's process, before any op has run (tensorflow's pools are fixed then).

    Read one after the other (:func:`_staggered`), each loader is also faster on its share of the
    cores than on all of them (100 episodes at 96 px, 2 cores: torch's reading 8.6-9.1 s and 9 CPU
    seconds on one thread against 9.7-10.7 s and 15-16 on two; tensorflow's 9.6-10.0 s against
    10.5-12.5 s): the tiny policies' ops are too small to split, and an idle pool spins.

    tensorflow is imported without Keras (:func:`import_tensorflow_without_keras`).

    Also caps glibc's malloc arenas at ``threads``: tensorflow's allocations from its many threads
    (tf.data's among them) otherwise spread over arenas that fragment and keep growing, ~150 MB
    more at the end of 100 episodes (peak 0.85 against 1.0 GB, no slower).
    """
    _cap_malloc_arenas(threads)
    if loader == "rlds":
        tf = import_tensorflow_without_keras()

        tf.config.threading.set_intra_op_parallelism_threads(threads)
        tf.config.threading.set_inter_op_parallelism_threads(threads)
    elif _torch_available():
        import torch

        torch.set_num_threads(threads)


#: What TensorFlow's import loads for ``tf.keras`` alone (Keras 3, and the legacy tf_keras where installed).
KERAS_PACKAGES = ("keras", "tf_keras")


def import_tensorflow_without_keras() -> Any:
    """``tensorflow``, imported in a verify loader's own process without Keras: ~1.9 s of CPU less, ~1300 modules fewer.

    TensorFlow's import loads Keras eagerly (``keras.src.optimizers``, for its SavedModel
    registrations) inside a ``try: ... except ImportError``; neither TFDS nor the RLDS loader uses
    ``tf.keras``. ``sys.modules[name] = None`` is Python's own mark of a module that cannot be
    imported, so that import fails at once and TensorFlow goes on without it (a use of ``tf.keras``
    then raises its "Keras cannot be imported"). The loader's process also holds ~100 MB less.
    Called by :func:`limit_threads`, the initializer of a loader's own process. A Keras already
    imported (as it is wherever tensorflow was imported before) is left as it is.
    """
    import sys

    for name in KERAS_PACKAGES:
        sys.modules.setdefault(name, None)  # type: ignore[arg-type]
    import tensorflow as tf

    return tf


def _thread_share(loaders: int) -> int:
    """Threads each of ``loaders`` verify loaders computes on: its share of this process's cores (at least 1)."""
    return max(1, len(os.sched_getaffinity(0)) // loaders)


def _cap_malloc_arenas(arenas: int) -> None:
    """``mallopt(M_ARENA_MAX, arenas)`` where the C library is glibc (elsewhere nothing happens)."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "mallopt"):
            libc.mallopt(-8, max(1, arenas))  # M_ARENA_MAX (malloc.h)
    except OSError:
        pass


def _side_by_side(
    jobs: list[tuple[str, str]],
    args: tuple[Any, ...],
    fn: Callable[..., dict[str, Any]] = _verify_loader,
    initializer: Callable[[str, int], None] = limit_threads,
) -> list[dict[str, Any]]:
    """Each loader in a process of its own, all reading at once, the cores shared out between them.

    ``fn`` and ``initializer``: the loader call and the thread limit (tests substitute them).
    """
    from tasks.parallel import Spawned, results_as_sent

    threads = _thread_share(len(jobs))
    running = [Spawned(fn, job, *args, initializer=initializer, initargs=(job[0], threads)) for job in jobs]
    try:
        return results_as_sent(running)
    finally:
        for r in running:
            r.stop()


def _staggered(
    jobs: list[tuple[str, str]],
    args: tuple[Any, ...],
    fn: Callable[..., dict[str, Any]] = _verify_loader,
    initializer: Callable[[str, int], None] = limit_threads,
) -> list[dict[str, Any]]:
    """Each loader in a process of its own; the RLDS one is set up while the HDF5 one reads, and reads after it.

    The memory-lean way (``export.verify_side_by_side: false``, the default): tensorflow's ~4 s
    start-up (import without Keras, dataset opened, pipeline traced) fills the core the torch loader leaves idle,
    and the two never read at once (both reading peak together ~0.14 GB higher). Each computes on
    its share of the cores, as side by side (:func:`limit_threads`: faster so, even alone).
    ``fn`` and ``initializer``: the loader call and the thread limit (tests substitute them).
    """
    import multiprocessing

    from tasks.parallel import Spawned

    gate = multiprocessing.get_context("spawn").Event()
    hdf5_job, rlds_job = (next(j for j in jobs if j[0] == name) for name in ("hdf5", "rlds"))
    threads = _thread_share(len(jobs))  # each its share, as side by side
    hdf5 = Spawned(fn, hdf5_job, *args, initializer=initializer, initargs=("hdf5", threads))
    rlds = Spawned(fn, rlds_job, *args, initializer=_staggered_rlds_setup, initargs=(gate, threads, initializer))
    try:
        try:
            hdf5_result = hdf5.result()  # its process (torch's memory) is gone once this returns
        finally:
            hdf5.stop()
            gate.set()  # also when the HDF5 loader failed: the RLDS one must not wait forever
        out = {"hdf5": hdf5_result, "rlds": rlds.result()}
    finally:
        rlds.stop()
    return [out[loader] for loader, _ in jobs]


def verify_export(
    export_dir: Path,
    targets: Sequence[Target],
    *,
    rlds_dir: Path | None,
    max_episodes: int = 100,
    workers: int = 2,
    frame_stride: int = FRAME_STRIDE,
    known: Mapping[str, Mapping[str, Mapping[str, Mapping[str, Any]]]] | None = None,
) -> dict:
    """Both loaders for every target: ``{"passed": all, "targets": [rlds results..., hdf5 results...]}``.

    Args:
        export_dir: the export root (holds ``hdf5/``).
        targets: from :func:`tasks.targets.load_targets`.
        rlds_dir: the RLDS dataset (``<export>/rlds/<name>/<version>``); None verifies HDF5 only
            (recorded under ``"not_verified"``).
        max_episodes: episodes read per target and loader, over the splits in train, val, test order.
        workers: 2 runs the two loaders side by side, each in a process of its own computing on its
            share of the cores (:func:`_side_by_side`; peak memory together ~1.1 GB: ~0.8 GB for
            tensorflow's, ~0.3 GB for torch's); 1 runs them one after the other, each in a process
            of its own, the RLDS one started (tensorflow imported, the dataset opened) while the
            HDF5 one reads (:func:`_staggered`; ~0.14 GB less at the peak, a little slower on 2 cores);
            0 runs both in this process.
        frame_stride: frames are decoded on every ``frame_stride``-th step and the last (1: every step);
            every step's vectors, mask and language are checked either way.
        known: loader (``rlds``, ``hdf5``) -> episode id -> target name -> :meth:`Tally.state` of
            episodes verified before, which are not read again (their findings are merged).

    Returns:
        The JSON-able combined result, with ``episodes``: loader -> episode id -> target name -> the
        state of each episode read now.
    """
    from tasks.parallel import in_subprocess

    jobs = [("hdf5", str(export_dir))]
    not_verified: list[str] = []
    if rlds_dir is not None:
        jobs.insert(0, ("rlds", str(rlds_dir)))
    else:
        not_verified = [f"{t.name}: rlds (no rlds_dir given)" for t in targets if "rlds" in t.loaders]
    args = (list(targets), max_episodes, frame_stride, dict(known or {}))
    if workers >= 2 and len(jobs) == 2:
        per_loader = _side_by_side(jobs, args)
    elif workers == 1 and len(jobs) == 2:
        per_loader = _staggered(jobs, args)
    elif workers >= 1:
        per_loader = [in_subprocess(_verify_loader, job, *args) for job in jobs]
    else:  # 0: both here
        per_loader = [_verify_loader(job, *args) for job in jobs]
    results = [r for out in per_loader for r in out["targets"]]
    return {
        "passed": all(r["passed"] for r in results),
        "export_dir": str(export_dir),
        "rlds_dir": None if rlds_dir is None else str(rlds_dir),
        "targets": results,
        "not_verified": not_verified,
        "episodes": {out["loader"]: out.get("episodes", {}) for out in per_loader},
    }
