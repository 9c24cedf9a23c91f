"""Keep Prefect local, offline and quiet: ``configure`` before ``import prefect``; ``local_api`` around a build."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

QUIET_OFFLINE = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",  # else the ephemeral server looks up a remote host
    "DO_NOT_TRACK": "1",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_LOGGING_TO_API_ENABLED": "false",
    "PREFECT_RESULTS_PERSIST_BY_DEFAULT": "false",
    "PREFECT_SERVER_ALLOW_EPHEMERAL_MODE": "true",
    "DASK_LOGGING__DISTRIBUTED": "warning",  # a LocalCluster logs every worker's start and stop at INFO
    "TF_CPP_MIN_LOG_LEVEL": "2",
    "TF_ENABLE_ONEDNN_OPTS": "0",
}


def configure(prefect_home: Path | None = None) -> None:
    """Set the offline defaults (values already in the environment win)."""
    if prefect_home is not None:
        os.environ.setdefault("PREFECT_HOME", str(prefect_home))
    if "PREFECT_HOME" in os.environ:
        Path(os.environ["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)  # Prefect makes one level only
    for k, v in QUIET_OFFLINE.items():
        os.environ.setdefault(k, v)


@contextmanager
def local_api() -> Iterator[str]:
    """The Prefect API for one build: the configured server's, or one local server for all of it.

    Without ``PREFECT_API_URL``, Prefect starts an ephemeral server for the process that first needs
    one, and a ProcessPoolTaskRunner's worker, not told its URL, starts one of its own (measured: a
    100-episode `databuild build` on 2 workers ran three servers at once, the workers' ~215 MB and
    ~5 CPU seconds each; the build peaked at 2159 MB against 1650 MB with one). Here the server is
    Prefect's process-wide default instance (the one its client would start) and its URL a set
    setting, which the task runners hand to their workers (the process pool's environment, Dask's
    serialized context). It stays up for the process's later builds and stops at exit, as Prefect's own.
    """
    from prefect.settings import PREFECT_API_URL, PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, temporary_settings

    configured = PREFECT_API_URL.value()
    if configured:
        yield configured
        return
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()  # the default instance: started once per process (its stop is registered atexit)
    server.start(timeout=PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value())
    with temporary_settings({PREFECT_API_URL: server.api_url}):
        yield server.api_url
