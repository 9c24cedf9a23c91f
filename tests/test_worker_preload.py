"""The fan-out's workers fork from a forkserver that imported their modules once (flows.worker_preload)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from factories import run_script

pytestmark = [pytest.mark.flow]

# A process of its own, started as `databuild build` starts: the server launched, then the forkserver,
# then the build (in main(): a worker runs the main module's top again, as a spawned one does, and
# its top imports nothing of the stages). The task is the script's own (pickled by value): a worker
# that has the stages' modules when it runs got them from the forkserver, not from unpickling the task.
_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    from pathlib import Path
    from flows.prefect_env import configure, start_server
    configure(prefect_home=Path(sys.argv[1]))
    from flows import worker_preload
    from multiprocessing import forkserver
    from prefect import flow, task
    from prefect.settings import PREFECT_API_URL
    from prefect.task_runners import ProcessPoolTaskRunner
    from flows.prefect_env import local_api

    STAGES = ("flows.episode_stages", "scipy.signal", "pinocchio", "open3d")

    @task
    def where(i):
        return {"pid": os.getpid(), "ppid": os.getppid(), "api": PREFECT_API_URL.value(),
                "had": [m in sys.modules for m in STAGES]}

    def fan_out():
        return [f.result() for f in where.map(range(4))]

    def main():
        start_server()
        runner = ProcessPoolTaskRunner
        if sys.argv[2] == "preloaded":
            worker_preload.preload()
            from flows.fanout import PreloadedProcessPoolTaskRunner as runner
        with local_api() as url:
            seen = flow(task_runner=runner(max_workers=2))(fan_out)()
        server = forkserver._forkserver
        pid = server._forkserver_pid
        worker_preload.stop()
        gone = True
        if pid is not None:
            try:
                os.kill(pid, 0)
                gone = False
            except ProcessLookupError:
                pass
        print(json.dumps({"url": url, "pid": os.getpid(), "seen": seen, "forkserver": pid, "gone": gone,
                          "after_stop": server._forkserver_pid}))

    if __name__ == "__main__":
        main()
    """
)


def _run(tmp_path: Path, mode: str) -> dict:
    return run_script(_SCRIPT, tmp_path, mode)


def test_workers_fork_from_the_forkserver_with_the_stages_modules_imported_and_it_stops_after(tmp_path: Path):
    out = _run(tmp_path, "preloaded")
    workers = {s["pid"] for s in out["seen"]}
    assert 1 <= len(workers) <= 2 and out["pid"] not in workers  # the pool's processes ran the four task runs
    assert out["forkserver"] is not None
    assert {s["ppid"] for s in out["seen"]} == {out["forkserver"]}  # forked by it
    assert [s["had"] for s in out["seen"]] == [[True] * 4] * 4  # its imports, before any task ran
    assert [s["api"] for s in out["seen"]] == [out["url"]] * 4  # the build's one server, as with Prefect's pool
    assert out["gone"] is True and out["after_stop"] is None


def test_prefects_own_pool_spawns_workers_that_import_nothing_of_the_stages(tmp_path: Path):
    """The contrast: what each worker of Prefect's pool would import again itself."""
    out = _run(tmp_path, "spawned")
    assert out["forkserver"] is None
    assert {s["ppid"] for s in out["seen"]} == {out["pid"]}
    assert [s["had"] for s in out["seen"]] == [[False] * 4] * 4
    assert [s["api"] for s in out["seen"]] == [out["url"]] * 4
