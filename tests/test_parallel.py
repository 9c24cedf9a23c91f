"""Worker processes: one-off calls in a spawned process of their own, and the verify loaders run in them."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest
from factories import (
    loader_modules,
    loader_threads,
    malloc_heaps,
    note_threads,
    side_by_side_probe,
    spawned_after,
    spawned_autograph,
    spawned_big,
    spawned_die,
    spawned_raise,
    spawned_unpicklable,
    spawned_value,
    spawned_with_child,
)

from tasks.parallel import RemoteTraceback, Spawned, in_subprocess, results_as_sent
from tasks.verify import _side_by_side, limit_threads


def _within(seconds: float, fn: Any) -> dict[str, Any]:
    """``fn()``'s result or exception, or a failure if it has not returned within ``seconds``."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["result"] = fn()
        except Exception as exc:  # noqa: BLE001 - checked by the caller
            out["error"] = exc

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    assert not worker.is_alive(), f"did not return within {seconds} s"
    return out


def test_spawned_returns_and_its_process_leaves_without_the_interpreters_teardown():
    """The process sends its result and ends by ``os._exit``: a thread that would hold its teardown for a
    minute is not waited for, so the call returns (and the process is gone) at once."""
    job = Spawned(spawned_value, 21)
    t0 = time.monotonic()
    out = _within(30, job.result)
    assert out == {"result": 42}
    assert time.monotonic() - t0 < 30 and not job.process.is_alive() and job.process.exitcode == 0


def test_in_subprocess_raises_the_calls_exception_with_its_traceback():
    with pytest.raises(ValueError, match="^bad key 'x' in f.yaml$") as err:
        in_subprocess(spawned_raise, "bad key 'x' in f.yaml")
    assert isinstance(err.value.__cause__, RemoteTraceback)
    assert "in spawned_raise" in str(err.value.__cause__) and "ValueError: bad key" in str(err.value.__cause__)


def test_a_process_that_dies_without_a_result_is_named_with_its_exit_code():
    with pytest.raises(RuntimeError, match=r"^spawned_die died in its process \(exit code 3\) before returning"):
        Spawned(spawned_die, 3).result()


def test_a_result_that_cannot_be_sent_is_named_and_a_call_may_start_processes():
    with pytest.raises(RuntimeError, match=r"^spawned_unpicklable: its result could not be sent: "):
        in_subprocess(spawned_unpicklable)
    assert in_subprocess(spawned_with_child) == 0  # not a daemon: children allowed


def test_results_are_taken_as_each_process_sends_them(tmp_path):
    """The second call's 4 MB result is read while the first still runs, so its process leaves at once: the
    first returns only once that process is gone (taken in list order, both would wait on each other)."""
    pid_file = str(tmp_path / "pid")
    running = [Spawned(spawned_after, pid_file), Spawned(spawned_big, pid_file)]
    try:
        out = _within(90, lambda: results_as_sent(running))
    finally:
        for r in running:
            r.stop()
    assert out["result"][0] == "after" and out["result"][1] == b"x" * (4 << 20)


def test_loaders_side_by_side_start_together_each_on_its_share_of_the_cores(tmp_path):
    """Both loaders' processes read at once (each starts before the other is done), each told to compute on
    half the cores this process may use; the results come back in the jobs' order."""
    import os

    log = tmp_path / "log"
    out = _within(120, lambda: _side_by_side([("rlds", "r"), ("hdf5", "h")], (str(log),), side_by_side_probe,
                                             note_threads))  # fmt: skip
    share = max(1, len(os.sched_getaffinity(0)) // 2)
    assert out["result"] == [{"loader": "rlds", "threads": share, "targets": []},
                             {"loader": "hdf5", "threads": share, "targets": []}]  # fmt: skip
    when = {" ".join(line.split()[:2]): float(line.split()[2]) for line in log.read_text().splitlines()}
    assert when["rlds started"] < when["hdf5 done"] and when["hdf5 started"] < when["rlds done"]


@pytest.mark.parametrize(("loader", "expected"), [("rlds", 101), ("hdf5", 1)])
def test_limit_threads_sets_the_loaders_library_pools(loader, expected):
    """tensorflow's intra-op and inter-op pools (100 * intra + inter) and torch's intra-op threads: 1 each
    (unset, tensorflow reports 0, "one per core", and torch the cores)."""
    assert Spawned(loader_threads, loader, initializer=limit_threads, initargs=(loader, 1)).result() == expected


def test_the_rlds_loaders_process_imports_tensorflow_without_keras():
    """limit_threads("rlds") imports tensorflow with Keras marked absent: none of Keras' 521 modules load
    (~1300 fewer in all, ~1.9 CPU s), and the loader works without them (the verify tests read through it).
    Where tensorflow was imported before, the Keras it loaded is left in place, not replaced by the mark."""
    marked = Spawned(loader_modules, False, initializer=limit_threads, initargs=("rlds", 1)).result()
    assert marked == {"tensorflow": True, "keras": False, "keras_modules": 0}
    left = Spawned(loader_modules, True).result()
    assert left["tensorflow"] and left["keras"] and left["keras_modules"] > 100


def test_a_loader_process_caps_mallocs_arenas_at_its_threads():
    """Four threads allocating at once take an arena each (and the main one: 5); capped at 1 or 2, they
    share (tensorflow's many threads otherwise fragment ~150 MB more over 100 episodes)."""
    heaps = [Spawned(malloc_heaps, cap).result() for cap in (None, 1, 2)]
    if heaps[0] == -1:
        pytest.skip("not glibc: no malloc_info, and no arenas to cap")
    assert heaps == [5, 1, 2]


def test_a_spawned_process_runs_its_exit_handlers_before_it_leaves(tmp_path):
    """``os._exit`` skips the interpreter's teardown but not the exit handlers the call registered:
    tensorflow's autograph removes the module it wrote for a traced function (else one is left in /tmp
    per verify run)."""
    done = Spawned(spawned_autograph, str(tmp_path)).result()
    assert done > 0 and list(tmp_path.iterdir()) == []
