"""The build flow: fan out per-episode stages over raw episodes (:mod:`flows.fanout`), reduce to the dataset stages."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.utilities.annotations import quote

from flows import dataset_stages, episode_stages, worker_preload
from flows.context import BuildContext, load_context
from flows.fanout import NO_CACHE_OPTS, batches_of, discover, episodes_flow, from_cache, task_runner
from flows.prefect_env import local_api
from flows.presentation import card_summary
from flows.progress import publish_outcomes
from flows.publish import clean_leftovers
from tasks.build_lock import BuildLock
from tasks.config import load_pipeline_config
from tasks.disk_space import disk_full

Record = dict[str, Any]


@task(name="assemble_dataset", **NO_CACHE_OPTS)
def assemble_task(
    records: list[Record], ctx: BuildContext, dataset: str, version: str, explicit: bool, started: float
) -> Record:
    """Splits, export, report and publishing."""
    return dataset_stages.assemble_dataset(
        records, ctx, dataset=dataset, version=version, started=started, explicit_version=explicit
    )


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
) -> quote[Record]:
    """Build the dataset from raw: every parameter of the build is a flow parameter.

    Returns the report, quoted (``.unquote()`` it; :func:`run_build` does): Prefect would otherwise
    walk all of it, one entry per episode, looking for futures when the flow run ends.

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
        batches = batches_of(todo, runner.batch_sizes(len(todo)))
        log.info("%d raw episodes, %d from cache; %d to %s in %d task runs", len(records), len(done), len(todo),
                 runner.kind, len(batches))  # fmt: skip
        try:
            if batches:
                fan_out = episodes_flow.with_options(task_runner=task_runner(runner))
                ran = fan_out(raw_root, calib_root, out_root, config_path, batches, progress_bars)
                done.update((r["file"], r) for r in (ran.unquote() if isinstance(ran, quote) else ran))
        finally:
            worker_preload.stop()  # the workers' forkserver (the CLI's, or the pool's): no longer needed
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
    return quote(report)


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
    """Run the flow (the per-episode fan-out on the task runner the config asks for), on one Prefect API.

    The configured server's, or one local server for the whole build and its workers (:func:`local_api`).
    """
    with local_api():
        roots = (str(raw_root), str(calib_root), str(out_root), str(config_path))
        return build_dataset(*roots, dataset, version, progress_bars, lock_wait_s).unquote()
