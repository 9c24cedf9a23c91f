"""The per-episode fan-out: every per-episode stage of a batch of episodes, as Prefect task runs.

Its own module, apart from :mod:`flows.build`, because a task runner's worker process imports the
module of the task and flow it runs: this one and :mod:`flows.episode_stages` only, not the dataset
stages' (the exports, the dataset card and its plots), which only the build's own process needs.
"""

from __future__ import annotations

import itertools
import os
import socket
import threading
import traceback
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Self

from prefect import flow, get_run_logger, task, unmapped
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture, as_completed
from prefect.task_runners import (
    ProcessPoolTaskRunner,
    TaskRunner,
    ThreadPoolTaskRunner,
    _initialize_process_pool_worker,
)
from prefect.utilities.annotations import quote

from flows import episode_stages, worker_preload
from flows.cache import CacheMiss, lookup_only
from flows.context import BuildContext, load_context
from flows.progress import EpisodeProgress
from tasks.config import RunnerConfig
from tasks.disk_space import DiskFullError, disk_full
from tasks.vocab import Check

Record = dict[str, Any]


def discover(raw_root: Path) -> list[Path]:
    """Every ``<raw_root>/<session_id>/<episode>.h5``, sorted (annotations/ is not a session)."""
    return sorted(p for p in raw_root.glob("*/*.h5") if p.parent.name != "annotations" and p.is_file())


def _guarded(stage: str, rec: Record, ctx: BuildContext, memo: episode_stages.Memo) -> Record:
    """Run one stage; an unexpected error rejects this episode only, with the error named."""
    fn = getattr(episode_stages, stage)  # looked up at call time (tests substitute a stage)
    try:
        return fn(rec, ctx, memo)
    except CacheMiss:
        raise
    except Exception as exc:  # noqa: BLE001 - one bad episode never stops the build
        full = disk_full(exc, ctx.out_root)
        if full is not None:  # not this episode's fault: stop the build rather than publish without it
            raise full from exc
        get_run_logger().error("stage %s failed on %s:\n%s", stage, rec["file"], traceback.format_exc())
        return episode_stages.reject(
            rec, Check.INTERNAL, f"unexpected error in stage {stage}: {type(exc).__name__}: {exc}"
        )


def run_episode(rec: Record, ctx: BuildContext) -> Record:
    """Every per-episode stage in order, each cached on its own key; the decoded data passes in memory."""
    memo: episode_stages.Memo = {}
    for stage in episode_stages.STAGES:
        rec = _guarded(stage, rec, ctx, memo)
    return {**rec, "worker": {"host": socket.gethostname(), "pid": os.getpid()}}  # where it ran (scale-out)


def from_cache(rec: Record, ctx: BuildContext) -> Record | None:
    """The episode's final record if every stage it reaches is cached (looked up here, nothing computed), else None.

    A nightly rebuild sends only the episodes with work to do to the task runner: the others cost a
    few cache lookups in the flow's own process instead of a task run and a worker each.
    """
    with lookup_only():
        try:
            return run_episode(rec, ctx)
        except CacheMiss:
            return None


NO_CACHE_OPTS = {"cache_policy": NO_CACHE, "persist_result": False}


@task(name="episodes", **NO_CACHE_OPTS)
def episodes_task(recs: list[Record], ctx: BuildContext) -> list[Record]:
    """Ingest, validate, align, kinematics, consistency, language and process a batch of episodes."""
    return [run_episode(r, ctx) for r in recs]


def batches_of(items: list[Any], sizes: list[int]) -> list[list[Any]]:
    """``items`` in consecutive batches of ``sizes`` (which add up to ``len(items)``)."""
    if sum(sizes) != len(items):
        raise ValueError(f"batch sizes add up to {sum(sizes)}, not the {len(items)} items")
    starts = [0, *itertools.accumulate(sizes)]
    return [items[a:b] for a, b in itertools.pairwise(starts)]


def _settle(future: PrefectFuture, batch: list[Record]) -> list[Record]:
    """The records a batch ended with; a crashed task run (a worker killed) rejects only its episodes."""
    future.wait()
    state = future.state
    if state.is_completed():
        return future.result()
    exc = future.result(raise_on_failure=False) if state.is_failed() else None
    if isinstance(exc, BaseException) and isinstance(exc, DiskFullError):
        raise exc
    why = f"task run ended {state.name}: {state.message}"
    return [episode_stages.reject(r, Check.INTERNAL, why) for r in batch]


@flow(name="databuild-episodes", log_prints=False)
def episodes_flow(
    raw_root: str,
    calib_root: str,
    out_root: str,
    config_path: str,
    files: list[list[str]],
    progress_bars: bool = False,
) -> quote[list[Record]]:
    """The per-episode fan-out, on the task runner ``conf/pipeline.yaml`` names (set by :func:`build_dataset`).

    A subflow, so that its runner's workers (processes, or a Dask cluster's) serve only this phase
    and are gone before the dataset stages start theirs. ``files``: the raw files (relative to the
    raw root) of each task run's batch; its parameters stay small, as Prefect sends them to its API.
    """
    ctx = load_context(Path(raw_root), Path(calib_root), Path(out_root), Path(config_path))
    batches = [[episode_stages.new_record(ctx.raw_root, ctx.raw_root / f) for f in b] for b in files]
    futures = episodes_task.map(batches, ctx=unmapped(ctx)) if batches else []
    batch_of = {f.task_run_id: (i, b) for i, (f, b) in enumerate(zip(futures, batches, strict=True))}
    settled: dict[int, list[Record]] = {}
    with EpisodeProgress(episode_stages.STAGES, sum(len(b) for b in batches), terminal=progress_bars) as progress:
        for f in as_completed(list(futures)):
            i, batch = batch_of[f.task_run_id]
            settled[i] = _settle(f, batch)
            progress.finished(settled[i])
    # quoted: Prefect would walk every record (thousands of small dicts) looking for futures
    return quote([r for i in range(len(batches)) for r in settled[i]])


class PreloadedProcessPoolTaskRunner(ProcessPoolTaskRunner):
    """Prefect's process pool, its workers forked from the forkserver of :mod:`flows.worker_preload`.

    Prefect's own ``__enter__`` with the forkserver's context in place of spawn (Prefect 3.9.4's,
    pinned: its message forwarding, its initializer), and nothing else changed: a worker still
    gets each task run's environment and settings from Prefect.
    """

    def __enter__(self) -> Self:
        TaskRunner.__enter__(self)  # not ProcessPoolTaskRunner's, which would make a spawning pool
        # started by the first worker's fork, unless the CLI started it: not here, as Prefect also
        # enters a task run's runner inside a worker, where nothing is forked
        ctx = worker_preload.context()
        self._subprocess_message_queue = ctx.Queue()
        self._message_forwarding_thread = threading.Thread(
            target=self._forward_subprocess_messages, name="ProcessPoolTaskRunnerMessageForwarder", daemon=True
        )
        self._message_forwarding_thread.start()
        try:
            self._executor = ProcessPoolExecutor(
                max_workers=self._max_workers,
                mp_context=ctx,
                initializer=_initialize_process_pool_worker,
                initargs=(self._subprocess_message_queue, self._initializer, self._initargs),
            )
            self._resolver_executor = ThreadPoolExecutor(max_workers=self._max_workers)
        except Exception:
            if self._executor is not None:
                self._executor.shutdown(cancel_futures=True, wait=True)
                self._executor = None
            self._stop_message_forwarding()
            raise
        return self


def task_runner(runner: RunnerConfig) -> TaskRunner:
    """The Prefect task runner ``conf/pipeline.yaml``'s ``runner`` names, for the per-episode fan-out.

    ``dask``: the scheduler at ``runner.address``, or a ``LocalCluster`` of ``max_workers`` single-threaded
    worker processes (no dashboard: nothing listens beyond what the build needs) for the subflow's lifetime.
    Hand Dask batches (``episodes_per_task``): each task costs it ~0.1 s.
    """
    if runner.kind == "processes":
        return PreloadedProcessPoolTaskRunner(max_workers=runner.max_workers)
    if runner.kind == "dask":
        from prefect_dask import DaskTaskRunner

        if runner.address:
            return DaskTaskRunner(address=runner.address)
        return DaskTaskRunner(
            cluster_class="distributed.LocalCluster",
            cluster_kwargs={
                "n_workers": runner.max_workers,
                "threads_per_worker": 1,
                "processes": True,
                "dashboard_address": None,
                "host": "127.0.0.1",
            },
        )
    return ThreadPoolTaskRunner(max_workers=runner.max_workers)
