"""The build flow: fan out per-episode stages over raw episodes, reduce to the dataset stages."""

from __future__ import annotations

import os
import socket
import time
import traceback
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task, unmapped
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture, as_completed
from prefect.task_runners import ProcessPoolTaskRunner, TaskRunner, ThreadPoolTaskRunner
from prefect.utilities.annotations import quote

from flows import dataset_stages, episode_stages
from flows.cache import CacheMiss, lookup_only
from flows.context import BuildContext, load_context
from flows.presentation import card_summary
from flows.progress import EpisodeProgress, publish_outcomes
from flows.publish import clean_leftovers
from tasks.build_lock import BuildLock
from tasks.config import RunnerConfig, load_pipeline_config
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


_TASK_OPTS = {"cache_policy": NO_CACHE, "persist_result": False}


@task(name="episodes", **_TASK_OPTS)
def episodes_task(recs: list[Record], ctx: BuildContext) -> list[Record]:
    """Ingest, validate, align, kinematics, consistency, language and process a batch of episodes."""
    return [run_episode(r, ctx) for r in recs]


@task(name="assemble_dataset", **_TASK_OPTS)
def assemble_task(
    records: list[Record], ctx: BuildContext, dataset: str, version: str, explicit: bool, started: float
) -> Record:
    """Splits, export, report and publishing."""
    return dataset_stages.assemble_dataset(
        records, ctx, dataset=dataset, version=version, started=started, explicit_version=explicit
    )


def _batches(items: list[Any], size: int) -> list[list[Any]]:
    return [items[i : i + size] for i in range(0, len(items), size)]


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


@flow(name="databuild-build", task_runner=ThreadPoolTaskRunner(max_workers=2), log_prints=False)
def build_dataset(
    raw_root: str | None = None,
    calib_root: str | None = None,
    out_root: str | None = None,
    config_path: str = "conf/pipeline.yaml",
    dataset: str | None = None,
    version: str | None = None,
    progress_bars: bool = False,
    lock_wait_s: float = 0.0,
) -> Record:
    """Build the dataset from raw: every parameter of the build is a flow parameter.

    One build at a time per output root (``lock_wait_s``: how long a second one waits for the
    first before refusing); what a killed build left half-done is cleared first. Roots not given
    are ``paths`` of the config (relative to the working directory), as the nightly deployment
    in ``prefect.yaml`` runs it.
    """
    started = time.perf_counter()
    log = get_run_logger()
    paths = load_pipeline_config(Path(config_path)).paths
    raw_root, calib_root, out_root = raw_root or paths.raw, calib_root or paths.calib, out_root or paths.out
    ctx = load_context(Path(raw_root), Path(calib_root), Path(out_root), Path(config_path))
    with BuildLock(ctx.out_root, wait_s=lock_wait_s):
        for p in clean_leftovers(ctx.out_root):
            log.warning("removed %s, left half-done by an interrupted build", p)
        t_fan = time.perf_counter()
        records = [episode_stages.new_record(ctx.raw_root, p) for p in discover(ctx.raw_root)]
        done = {r["file"]: r for r in (from_cache(rec, ctx) for rec in records) if r is not None}
        todo = [r["file"] for r in records if r["file"] not in done]
        runner = ctx.cfg.runner
        per_task = runner.batch_size(len(todo))
        batches = _batches(todo, per_task)
        log.info("%d raw episodes, %d from cache; %d to %s, %d per task", len(records), len(done), len(todo),
                 runner.kind, per_task)  # fmt: skip
        if batches:
            fan_out = episodes_flow.with_options(task_runner=task_runner(runner))
            ran = fan_out(raw_root, calib_root, out_root, config_path, batches, progress_bars)
            done.update((r["file"], r) for r in (ran.unquote() if isinstance(ran, quote) else ran))
        settled = [done[r["file"]] for r in records]
        t_fan = time.perf_counter() - t_fan
        name = dataset or ctx.cfg.export.dataset
        try:
            report = assemble_task(
                quote(settled), ctx, name, version or ctx.cfg.export.version, version is not None, started
            )
        except OSError as exc:
            full = disk_full(exc, ctx.out_root)
            if full is None:
                raise
            raise full from exc
    report["timing"] = {"episodes_s": round(t_fan, 3), "total_s": round(time.perf_counter() - started, 3)}
    published = Path(out_root) / "export" / report["dataset"] / report["version"]
    publish_outcomes(report, card_summary(published))
    log.info("%s %s: %s", report["dataset"], report["version"], report.get("summary"))
    return report


def task_runner(runner: RunnerConfig) -> TaskRunner:
    """The Prefect task runner ``conf/pipeline.yaml``'s ``runner`` names, for the per-episode fan-out.

    ``dask``: the scheduler at ``runner.address``, or a ``LocalCluster`` of ``max_workers`` single-threaded
    worker processes (no dashboard: nothing listens beyond what the build needs) for the subflow's lifetime.
    Hand Dask batches (``episodes_per_task``): each task costs it ~0.1 s.
    """
    if runner.kind == "processes":
        return ProcessPoolTaskRunner(max_workers=runner.max_workers)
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


def run_build(
    raw_root: Path,
    calib_root: Path,
    out_root: Path,
    config_path: Path,
    dataset: str | None = None,
    version: str | None = None,
    *,
    progress_bars: bool = False,
    lock_wait_s: float = 0.0,
) -> Record:
    """Run the flow (the per-episode fan-out on the task runner the config asks for)."""
    return build_dataset(
        str(raw_root), str(calib_root), str(out_root), str(config_path), dataset, version, progress_bars, lock_wait_s
    )
