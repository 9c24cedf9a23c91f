"""Worker processes: an ordered, bounded process-pool map, and one-off calls in a process of their own.

``concurrent.futures``' ``Executor.map`` submits every item at once, so results pile up when the
consumer is slower than the workers; :func:`bounded_map` keeps at most ``window`` items in flight.
:class:`Spawned` runs one heavy call (a dataloader check, the TFDS assembly) in a process that leaves
as soon as it sent its result. Workers are spawned (not forked): the parent may hold threads
(Prefect, TensorFlow) that a fork would copy mid-lock.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import sys
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def bounded_map(
    fn: Callable[..., R], items: Iterable[T], *, workers: int, window: int | None = None, args: tuple[Any, ...] = ()
) -> Iterator[R]:
    """``fn(item, *args)`` for every item, in input order, on ``workers`` processes.

    Args:
        fn: a module-level function (it is pickled by reference).
        items: the inputs; consumed lazily.
        workers: processes; 1 runs everything in this process (no pool).
        window: items in flight at most; default ``2 * workers``.
        args: extra arguments passed to every call.

    Yields:
        The results, in the order of ``items``.

    Raises:
        Exception: the first exception a call raised (the remaining calls are cancelled).
    """
    if workers <= 1:
        for item in items:
            yield fn(item, *args)
        return
    window = window or 2 * workers
    pending: deque[Future[R]] = deque()
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        try:
            for item in items:
                pending.append(pool.submit(fn, item, *args))
                if len(pending) >= window:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


class RemoteTraceback(Exception):
    """The traceback of an exception raised in a :class:`Spawned` process (its ``__cause__`` here)."""

    def __str__(self) -> str:
        return f"\n\nin the spawned process:\n{self.args[0]}"


class Spawned:
    """``fn(*args)`` in a spawned process of its own, started at once; :meth:`result` waits for it.

    The process sends its result down a pipe, runs the exit handlers the call registered (after the
    result is sent: the parent does not wait for them) and leaves with ``os._exit``: what it imported
    and holds goes with it, without the rest of the interpreter's teardown (TensorFlow's takes ~2 s,
    torch's ~1 s, time the caller would otherwise wait in ``ProcessPoolExecutor.shutdown``). So
    ``fn`` must leave nothing to flush: it returns its result and closes its files before returning.
    """

    def __init__(
        self,
        fn: Callable[..., R],
        *args: Any,
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
    ) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._recv, send = ctx.Pipe(duplex=False)
        self.name = getattr(fn, "__name__", repr(fn))
        # not a daemon: the call may start processes of its own (a DataLoader's workers)
        self.process = ctx.Process(target=_run_and_exit, args=(send, fn, args, initializer, initargs))
        self.process.start()
        send.close()  # the child holds the only write end: its death ends the parent's recv

    def result(self) -> Any:
        """The call's return value, once the process sent it and exited; its exception is raised here."""
        try:
            status, value = self._recv.recv()
        except EOFError:
            self.process.join()
            raise RuntimeError(
                f"{self.name} died in its process (exit code {self.process.exitcode}) before returning a result"
            ) from None
        finally:
            self._recv.close()
        self.process.join()
        if status == "error":
            exc, where = value
            raise exc from RemoteTraceback(where)
        return value

    @property
    def connection(self) -> Any:
        """The end :meth:`result` reads from: ready (``multiprocessing.connection.wait``) once the result is sent."""
        return self._recv

    def stop(self) -> None:
        """End the process if it still runs (after an error elsewhere: nothing is left behind)."""
        if self.process.is_alive():
            self.process.terminate()
        self.process.join()


def results_as_sent(running: list[Spawned]) -> list[Any]:
    """Every call's result, in ``running``'s order, each taken as soon as its process sends it.

    So each process leaves as soon as it is done (one that sent a large result would otherwise
    wait, memory and all, until the ones before it in the list are done). The first exception is
    raised at once; the caller stops the others.
    """
    from multiprocessing.connection import wait

    out: list[Any] = [None] * len(running)
    pending = {r.connection: i for i, r in enumerate(running)}
    while pending:
        for conn in wait(list(pending)):
            i = pending.pop(conn)
            out[i] = running[i].result()
    return out


def _run_and_exit(
    send: Any, fn: Callable[..., Any], args: tuple[Any, ...], initializer: Callable[..., None] | None, initargs: tuple
) -> None:
    """A :class:`Spawned` process's body: run, send ("ok", result) or ("error", exception), ``os._exit``."""
    code = 0
    try:
        if initializer is not None:
            initializer(*initargs)
        out: tuple[str, Any] = ("ok", fn(*args))
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, which raises it
        out, code = ("error", (exc, traceback.format_exc())), 1
    try:
        send.send(out)
    except (BrokenPipeError, ConnectionError):  # the parent is gone: nobody to tell
        code = 1
    except Exception as exc:  # noqa: BLE001 - an unpicklable result or exception: say what it was
        what = "result" if out[0] == "ok" else f"exception ({out[1][1].strip().splitlines()[-1]})"
        failed = RuntimeError(f"{getattr(fn, '__name__', fn)}: its {what} could not be sent: {exc!r}")
        try:
            send.send(("error", (failed, "")))
        except OSError:
            pass
        code = 1
    send.close()
    atexit._run_exitfuncs()  # what the call registered (tensorflow's autograph removes its temporary files)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def in_subprocess(fn: Callable[..., R], *args: Any) -> R:
    """``fn(*args)`` in one spawned process that exits when it returns: what it imports and holds goes with it.

    For a heavy one-off (TensorFlow's hundreds of MB for the RLDS writer) that the long-lived build
    process should never carry. An exception in ``fn`` is raised here. See :class:`Spawned`.
    """
    job = Spawned(fn, *args)
    try:
        return job.result()
    finally:
        job.stop()
