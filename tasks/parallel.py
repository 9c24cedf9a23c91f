"""An ordered, bounded process-pool map: every core busy, only a window of results in memory.

``concurrent.futures``' ``Executor.map`` submits every item at once, so results pile up when the
consumer is slower than the workers; this keeps at most ``window`` items in flight. Workers are
spawned (not forked): the parent may hold threads (Prefect, TensorFlow) that a fork would copy
mid-lock.
"""

from __future__ import annotations

import multiprocessing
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


def in_subprocess(fn: Callable[..., R], *args: Any) -> R:
    """``fn(*args)`` in one spawned process that exits when it returns: what it imports and holds goes with it.

    For a heavy one-off (TensorFlow's hundreds of MB for the RLDS writer) that the long-lived build
    process should never carry. An exception in ``fn`` is raised here.
    """
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()
