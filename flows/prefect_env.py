"""Keep Prefect local, offline and quiet. Call ``configure`` before ``import prefect``."""

from __future__ import annotations

import os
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
