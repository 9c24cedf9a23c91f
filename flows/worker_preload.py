"""The fan-out's worker processes fork from one process that has imported their modules once.

Prefect's ``ProcessPoolTaskRunner`` spawns its workers: each starts a fresh interpreter and imports
Prefect and the per-episode stages' modules (scipy.signal, Pinocchio, Open3D, OpenCV, h5py: ~2.3 s
of one core each) before its first episode. Here they fork from multiprocessing's forkserver
instead, which imported :data:`WORKER_MODULES` once. The CLI starts it (:func:`preload`) as it
launches the Prefect server, so the import runs while the server starts (a core is idle then) and
the fan-out's workers start at once; elsewhere the pool starts it when it makes its first worker,
and the import is done once, not once per worker.

The forkserver is stopped when the fan-out ends (:func:`stop`): its memory would otherwise stay
through the export and verify stages. Nothing here imports Prefect (the CLI calls
:func:`preload` before it imports the build).
"""

from __future__ import annotations

import multiprocessing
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
    """Stop the forkserver, if it runs with the workers' modules (once its workers are gone; its memory freed).

    ``_stop`` is the stdlib's own (its tests'): there is no public way to stop it. A forkserver of
    other modules (someone else's) is left running.
    """
    server = forkserver._forkserver  # noqa: SLF001 - the stdlib's one instance
    if server._preload_modules == list(WORKER_MODULES):  # noqa: SLF001
        server._stop()  # noqa: SLF001 (returns at once when it is not running)
