"""Crash points for the crash-safety tests: ``DATABUILD_CRASH_AT=<point>`` kills the build there.

At a named point (``stage:<name>``: a stage's outputs are written but not yet committed to the
cache; ``rlds``: every RLDS episode record committed, the shards not yet assembled; ``stats``:
halfway through writing the statistics files), a process that finds the point
in ``DATABUILD_CRASH_AT`` sends SIGKILL to its whole process group: the build, its worker
processes and its Prefect server die at once, as under ``kill -9`` of the job or the OOM killer.
Unset (always, outside those tests), a crash point costs one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

ENV = "DATABUILD_CRASH_AT"


def crash_point(name: str) -> None:
    """SIGKILL this process group if ``DATABUILD_CRASH_AT`` names ``name``."""
    if os.environ.get(ENV) == name:
        os.killpg(os.getpgrp(), signal.SIGKILL)
