"""The build flow: fan out per-episode stages over raw episodes, reduce to the dataset stages."""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task, unmapped
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture
from prefect.task_runners import ThreadPoolTaskRunner

from flows import dataset_stages, episode_stages
from flows.context import BuildContext, load_context
from tasks.vocab import Check

Record = dict[str, Any]


def discover(raw_root: Path) -> list[Path]:
    """Every ``<raw_root>/<session_id>/<episode>.h5``, sorted (annotations/ is not a session)."""
    return sorted(p for p in raw_root.glob("*/*.h5") if p.parent.name != "annotations" and p.is_file())


def _guarded(stage: str, fn: Callable[[Record, BuildContext], Record], rec: Record, ctx: BuildContext) -> Record:
    """Run one stage; an unexpected error rejects this episode only, with the error named."""
    try:
        return fn(rec, ctx)
    except Exception as exc:  # noqa: BLE001 - one bad episode never stops the build
        get_run_logger().error("stage %s failed on %s:\n%s", stage, rec["file"], traceback.format_exc())
        return episode_stages.reject(
            rec, Check.INTERNAL, f"unexpected error in stage {stage}: {type(exc).__name__}: {exc}"
        )


_TASK_OPTS = {"cache_policy": NO_CACHE, "persist_result": False}


@task(name="ingest", **_TASK_OPTS)
def ingest_task(rec: Record, ctx: BuildContext) -> Record:
    """Read and decode one raw episode."""
    return _guarded("ingest", episode_stages.ingest, rec, ctx)


@task(name="validate", **_TASK_OPTS)
def validate_task(rec: Record, ctx: BuildContext) -> Record:
    """Hard checks of one episode."""
    return _guarded("validate", episode_stages.validate, rec, ctx)


@task(name="align", **_TASK_OPTS)
def align_task(rec: Record, ctx: BuildContext) -> Record:
    """Resample one episode to the control timeline."""
    return _guarded("align", episode_stages.align, rec, ctx)


@task(name="kinematics", **_TASK_OPTS)
def kinematics_task(rec: Record, ctx: BuildContext) -> Record:
    """FK, EE state and actions of one episode."""
    return _guarded("kinematics", episode_stages.kinematics, rec, ctx)


@task(name="consistency", **_TASK_OPTS)
def consistency_task(rec: Record, ctx: BuildContext) -> Record:
    """Cross-modal consistency checks of one episode."""
    return _guarded("consistency", episode_stages.consistency, rec, ctx)


@task(name="language", **_TASK_OPTS)
def language_task(rec: Record, ctx: BuildContext) -> Record:
    """Narrations and captions of one episode onto its timeline."""
    return _guarded("language", episode_stages.language, rec, ctx)


@task(name="process", **_TASK_OPTS)
def process_task(rec: Record, ctx: BuildContext) -> Record:
    """Assemble one processed episode."""
    return _guarded("process", episode_stages.process, rec, ctx)


@task(name="assemble_dataset", **_TASK_OPTS)
def assemble_task(records: list[Record], ctx: BuildContext, dataset: str, version: str, started: float) -> Record:
    """Splits, export, report and publishing."""
    return dataset_stages.assemble_dataset(records, ctx, dataset=dataset, version=version, started=started)


PIPELINE = (ingest_task, validate_task, align_task, kinematics_task, consistency_task, language_task, process_task)


def _settle(future: PrefectFuture, rec: Record) -> Record:
    """The record a future ended with; a crashed task run rejects only its episode."""
    future.wait()
    state = future.state
    if state.is_completed():
        return future.result()
    return episode_stages.reject(rec, Check.INTERNAL, f"task run ended {state.name}: {state.message}")


@flow(name="databuild-build", task_runner=ThreadPoolTaskRunner(max_workers=2), log_prints=False)
def build_dataset(
    raw_root: str,
    calib_root: str,
    out_root: str,
    config_path: str,
    dataset: str | None = None,
    version: str | None = None,
) -> Record:
    """Build the dataset from raw: every parameter of the build is a flow parameter."""
    started = time.perf_counter()
    ctx = load_context(Path(raw_root), Path(calib_root), Path(out_root), Path(config_path))
    records = [episode_stages.new_record(ctx.raw_root, p) for p in discover(ctx.raw_root)]
    futures: list[Any] = records
    for stage in PIPELINE:
        futures = stage.map(futures, ctx=unmapped(ctx))
    settled = [_settle(f, r) for f, r in zip(futures, records, strict=True)]
    report = assemble_task(settled, ctx, dataset or ctx.cfg.export.dataset, version or ctx.cfg.export.version, started)
    return report


def run_build(
    raw_root: Path,
    calib_root: Path,
    out_root: Path,
    config_path: Path,
    dataset: str | None = None,
    version: str | None = None,
) -> Record:
    """Run the flow with the task runner the config asks for."""
    ctx = load_context(raw_root, calib_root, out_root, config_path)
    task_runner = ThreadPoolTaskRunner(max_workers=ctx.cfg.runner.max_workers)
    return build_dataset.with_options(task_runner=task_runner)(
        str(raw_root), str(calib_root), str(out_root), str(config_path), dataset, version
    )
