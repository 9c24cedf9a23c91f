"""One Prefect API per build: process-pool workers use the build's server rather than starting their own."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest
from factories import run_script

from flows import prefect_env
from flows.prefect_env import LocalServer

pytestmark = [pytest.mark.flow]

# Outside the suite's harness (a process of its own, no PREFECT_API_URL): what `databuild build` meets.
_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    from pathlib import Path
    from flows.prefect_env import configure
    configure(prefect_home=Path(sys.argv[1]))
    from prefect import flow, task
    from prefect.settings import PREFECT_API_URL
    from prefect.task_runners import ProcessPoolTaskRunner
    from flows.prefect_env import local_api

    @task
    def where(i):
        return {"pid": os.getpid(), "api": PREFECT_API_URL.value()}

    @flow(task_runner=ProcessPoolTaskRunner(max_workers=2))
    def fan_out():
        return [f.result() for f in where.map(range(2))]

    def main():
        early = None
        if sys.argv[2] == "early":  # as the CLI: launched first, waited for by local_api
            from flows.prefect_env import start_server
            early = start_server()
            launched = {"pid": early.process.pid, "url": early.url, "answered": early._ready}
        with local_api() as url:
            seen = fan_out()
        with local_api() as again:  # a second build of the process: the same server, not a new one
            pass
        out = {"url": url, "again": again, "pid": os.getpid(), "seen": seen}
        if early is not None:
            out["early"] = {**launched, "same_process": early.process.pid == launched["pid"]}
        out["server_imported"] = "prefect.server.api.server" in sys.modules
        print(json.dumps(out))

    if __name__ == "__main__":
        main()
    """
)


def _run(tmp_path: Path, mode: str = "late") -> dict:
    return run_script(_SCRIPT, tmp_path, mode)


def test_process_pool_workers_use_the_builds_one_server(tmp_path: Path):
    out = _run(tmp_path)  # without local_api (Prefect's own ephemeral mode) each worker sees None, starts its own
    assert out["url"].startswith("http://127.0.0.1:") and out["url"].endswith("/api")
    assert out["again"] == out["url"]
    assert [s["api"] for s in out["seen"]] == [out["url"], out["url"]]
    assert out["pid"] not in {s["pid"] for s in out["seen"]}  # they ran in the pool's processes
    assert out["server_imported"] is False  # the server is launched by its command line only


def test_a_server_launched_early_is_the_one_the_build_uses(tmp_path: Path):
    out = _run(tmp_path, "early")
    assert out["early"]["answered"] is False  # start_server returned before the server answered
    assert out["early"]["same_process"] is True  # local_api waited for it rather than starting another
    assert out["url"] == out["again"] == out["early"]["url"]
    assert [s["api"] for s in out["seen"]] == [out["url"], out["url"]]
    assert out["server_imported"] is False


# Stand-ins for the server process, on the port given as their argument.
_ANSWERS = textwrap.dedent(
    """
    import http.server, sys
    class Health(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200 if self.path == "/api/health" else 404)
            self.end_headers()
            self.wfile.write(b"true")
        def log_message(self, *args):
            pass
    http.server.HTTPServer(("127.0.0.1", int(sys.argv[1])), Health).serve_forever()
    """
)
_PORT_TAKEN = "import sys; sys.exit(3)"  # uvicorn's status when it cannot bind
_BROKEN = "import sys; sys.exit(5)"
_SILENT = "import time; time.sleep(60)"


@pytest.fixture
def published(monkeypatch: pytest.MonkeyPatch) -> list:
    """The URLs the stand-ins make this process's API: recorded, in the environment till the test ends (not in
    Prefect's global settings, where the suite's harness keeps its own)."""
    urls: list = []

    def use(url: str | None) -> None:
        urls.append(url)
        if url is None:
            monkeypatch.delenv("PREFECT_API_URL", raising=False)
        else:
            monkeypatch.setenv("PREFECT_API_URL", url)

    monkeypatch.setattr(prefect_env, "_use_api", use)
    return urls


class _Stand(LocalServer):
    """A LocalServer whose n-th launch runs ``scripts[n]`` (the last one again after that)."""

    def __init__(self, *scripts: str) -> None:
        super().__init__()
        self.scripts = scripts
        self.ports: list[int | None] = []

    def command(self) -> list[str]:
        self.ports.append(self.port)
        return [sys.executable, "-c", self.scripts[min(self._launches, len(self.scripts) - 1)], str(self.port)]


def test_a_server_that_answers_its_health_check_is_ready(published: list):
    server = _Stand(_ANSWERS)
    server.launch()
    assert published == [server.url]  # this process's API from its launch, before it answers
    try:
        assert server.wait_ready(30) == f"http://127.0.0.1:{server.port}/api"
        assert server.alive() and server._launches == 1
    finally:
        server.stop()
    assert server.process is None and published == [server.url, None]  # withdrawn when it stops


def test_a_port_taken_meanwhile_launches_it_again_on_another(published: list):
    server = _Stand(_PORT_TAKEN, _ANSWERS)
    server.launch()
    try:
        assert server.wait_ready(30) == server.url
        assert server._launches == 2 and server.url.endswith(f":{server.ports[1]}/api")
        assert published == [f"http://127.0.0.1:{p}/api" for p in server.ports]  # the new port's URL replaced the old
    finally:
        server.stop()


def test_a_server_that_exits_is_an_error_naming_its_status_and_the_way_round(published: list):
    server = _Stand(_BROKEN)
    server.launch()
    with pytest.raises(RuntimeError, match=r"exited with status 5 .*set PREFECT_API_URL"):
        server.wait_ready(30)
    assert published == [server.url, None]  # its URL is no longer this process's API


def test_a_server_that_never_answers_times_out_naming_the_setting_and_is_stopped(published: list):
    server = _Stand(_SILENT)
    server.launch()
    process = server.process
    with pytest.raises(RuntimeError, match=r"did not answer .* within 1 s: raise PREFECT_SERVER_EPHEMERAL_STARTUP"):
        server.wait_ready(1)
    assert process.poll() is not None and server.process is None
    assert published == [server.url, None]


def test_a_configured_server_is_used_as_it_is():
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.prefect_env import local_api

    with temporary_settings({PREFECT_API_URL: "http://127.0.0.1:9/api"}), local_api() as url:
        assert url == "http://127.0.0.1:9/api" == PREFECT_API_URL.value()
