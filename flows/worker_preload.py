"""The fan-out's worker processes fork from one process that has imported their modules once.

Prefect's ``ProcessPoolTaskRunner`` spawns its workers: each starts a fresh interpreter and imports
Prefect and the per-episode stages' modules (scipy.signal, Pinocchio, Open3D, OpenCV, h5py: ~2.3 s
of one core each) before its first episode. Here they fork from multiprocessing's forkserver
instead, which imported :data:`WORKER_MODULES` once. ``databuild build`` starts it
(:func:`preload`) once its own imports are done, while the Prefect server may still be starting
and the build looks up its cache, so the import runs beside them and the fan-out's workers start
at once (a cold build's new server takes ~15 s: all of it hidden); elsewhere the pool starts it
when it makes its first worker, and the import is done once, not once per worker.

The forkserver is stopped when the fan-out ends (:func:`stop`): its memory would otherwise stay
through the export and verify stages.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from multiprocessing import forkserver
from typing import Any

#: What a fan-out worker imports to run its first episode (measured: ``sys.modules`` of a worker).
WORKER_MODULES = ("flows.fanout", "open3d")


def context() -> Any:
    """The forkserver start method's multiprocessing context, the workers' modules set to preload.

    A pool made with it starts the forkserver (if :func:`preload` has not) when it makes its first worker.
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(WORKER_MODULES))
    return ctx


def preload() -> None:
    """Start the forkserver now, if it is not running: it imports :data:`WORKER_MODULES` in the background.

    Returns at once; the first worker forked waits for the imports to end. The forkserver's
    environment is this process's now: call it after :func:`flows.prefect_env.configure` and
    the server's launch (its ``PREFECT_API_URL``), as the CLI does.
    """
    context()
    forkserver.ensure_running()


def stop() -> None:
    """Stop the forkserver, if it runs with the workers' modules (its workers are gone by then).

    Terminated rather than asked to end (``_stop``, the stdlib's own, asks and waits): a
    forkserver that forked nothing (every episode from cache) may still be importing, and the
    build should not wait for an import it does not need. A forkserver of other modules
    (someone else's) is left running.
    """
    server = forkserver._forkserver  # noqa: SLF001 - the stdlib's one instance
    if server._preload_modules != list(WORKER_MODULES) or server._forkserver_pid is None:  # noqa: SLF001
        return
    try:
        os.kill(server._forkserver_pid, signal.SIGTERM)  # noqa: SLF001
    except ProcessLookupError:
        pass
    server._stop()  # noqa: SLF001 (its alive pipe closed, the process reaped, its socket removed)
