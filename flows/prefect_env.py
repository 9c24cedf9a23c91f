"""Keep Prefect local, offline and quiet: ``configure`` before ``import prefect``; ``local_api`` around a build.

``start_server`` launches the one local server early (the CLI, before it imports the build).
"""

from __future__ import annotations

import atexit
import http.client
import os
import socket
import subprocess
import sys
import time
import urllib.request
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
    """The Prefect API for one build: the configured server's, or this process's one local server.

    Without ``PREFECT_API_URL``, Prefect starts an ephemeral server for the process that first needs
    one, and a ProcessPoolTaskRunner's worker, not told its URL, starts one of its own (measured: a
    100-episode `databuild build` on 2 workers ran three servers at once, the workers' ~215 MB and
    ~5 CPU seconds each; the build peaked at 2159 MB against 1650 MB with one). Here the server is
    :func:`start_server`'s (launched earlier by the CLI, or now), and its URL is this process's
    ``PREFECT_API_URL`` from its launch on, which the task runners hand to their workers (the
    process pool's environment, Dask's serialized context). It stays up for the process's later
    builds and stops at exit, as Prefect's own.
    """
    from prefect.settings import PREFECT_API_URL, PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, temporary_settings

    server = start_server()
    if server is None:
        yield str(PREFECT_API_URL.value())
        return
    url = server.wait_ready(float(PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value()))
    with temporary_settings({PREFECT_API_URL: url}):  # also over a settings context someone entered before
        yield url


#: This process's local server (:func:`start_server`), once launched.
_SERVER: LocalServer | None = None


def start_server() -> LocalServer | None:
    """Launch this process's local Prefect server now, without waiting for it; None when an API URL is configured.

    Returns at once (~0.9 s: ``prefect.settings``' import): :func:`local_api` waits for the server to
    answer. The CLI calls it before it imports the build's modules, so that the server's own start
    (4-5 s on an existing database, ~15 s on a new one: its process imports Prefect's server and
    migrates the database) runs on the other core meanwhile, and this process never imports
    Prefect's server package (2.5 s). Call :func:`configure` first (the server's home and quiet
    settings come from the environment). A server launched before and still running is returned again.
    """
    global _SERVER
    from prefect.settings import PREFECT_API_URL

    if _SERVER is not None and _SERVER.alive():
        return _SERVER
    if _SERVER is not None:  # it stopped: its URL is no longer this process's API
        _SERVER.stop()
    if PREFECT_API_URL.value():
        return None
    _SERVER = LocalServer()
    _SERVER.launch()
    return _SERVER


def _use_api(url: str | None) -> None:
    """Make ``url`` (None: none) this process's ``PREFECT_API_URL``: its environment and Prefect's global settings.

    Every thread sees it then, also the ones Prefect starts without a settings context of theirs
    (which read the global one): the process pool's thread that forwards its workers' events would
    otherwise start Prefect's own ephemeral server, a second one.
    """
    from prefect.context import refresh_global_settings_context

    if url is None:
        os.environ.pop("PREFECT_API_URL", None)
    else:
        os.environ["PREFECT_API_URL"] = url
    refresh_global_settings_context()


class LocalServer:
    """Prefect's API server in a subprocess on 127.0.0.1, started as Prefect starts its ephemeral one.

    The same command and flags as Prefect's ``SubprocessASGIServer`` (uvicorn serving the
    ``create_app`` factory; ``PREFECT__SERVER_EPHEMERAL``: no UI, only the services an ephemeral
    server runs), launched without importing ``prefect.server``. From its launch to its stop its URL
    is this process's ``PREFECT_API_URL`` (:func:`_use_api`); stopped at this process's exit.
    """

    #: uvicorn's exit status when it cannot start (its port taken meanwhile): launched again on another.
    STARTUP_FAILURE = 3
    ATTEMPTS = 5

    def __init__(self) -> None:
        self.process: subprocess.Popen[bytes] | None = None
        self.port: int | None = None
        self.owner = os.getpid()
        self._launches = 0
        self._ready = False
        self._stop_registered = False

    @property
    def url(self) -> str:
        """Its API's URL (PREFECT_API_URL's form)."""
        return f"http://127.0.0.1:{self.port}/api"

    def alive(self) -> bool:
        """Its process is running."""
        return self.process is not None and self.process.poll() is None

    def command(self) -> list[str]:
        """The server process's command line: Prefect's own for its ephemeral server, on ``self.port``."""
        import prefect

        return [
            sys.executable, "-m", "uvicorn", "--app-dir", str(Path(prefect.__file__).parent.parent),
            "--factory", "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(self.port),
            "--log-level", "error", "--lifespan", "on",
        ]  # fmt: skip

    def launch(self) -> None:
        """Start the server's process on a free port (returns at once); its URL is this process's API from now."""
        from prefect.settings import get_current_settings

        self.port = _free_port()
        env = {
            **os.environ,
            "PREFECT_UI_ENABLED": "0",
            "PREFECT__SERVER_EPHEMERAL": "1",
            "PREFECT__SERVER_FINAL": "1",
            **get_current_settings().to_environment_variables(exclude_unset=True),
        }
        env.pop("PREFECT_API_URL", None)  # the server is no client (a relaunch's would be the old port's)
        self.process = subprocess.Popen(self.command(), env=env)
        self._launches += 1
        _use_api(self.url)
        if not self._stop_registered:
            atexit.register(self.stop)
            self._stop_registered = True

    def wait_ready(self, timeout_s: float) -> str:
        """The server's API URL once its health check answers.

        Raises:
            RuntimeError: it exited, or did not answer within ``timeout_s`` (the setting that sets it named).
        """
        deadline = time.monotonic() + timeout_s
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never through a proxy
        while not self._ready:
            assert self.process is not None
            code = self.process.poll()
            if code == self.STARTUP_FAILURE and self._launches < self.ATTEMPTS:
                self.launch()  # its port was taken between our check and its bind
                continue
            if code is not None:
                self.stop()  # its URL withdrawn
                raise RuntimeError(
                    f"the local Prefect server exited with status {code} before it answered (its output is above); "
                    "set PREFECT_API_URL to use a running server instead"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(
                    f"the local Prefect server did not answer on {self.url} within {timeout_s:.0f} s: raise "
                    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, or set PREFECT_API_URL to a running server"
                )
            try:
                with opener.open(f"{self.url}/health", timeout=2) as response:
                    self._ready = response.status == 200
            except (OSError, http.client.HTTPException):
                pass
            if not self._ready:
                time.sleep(0.1)
        return self.url

    def stop(self) -> None:
        """Terminate the server (this process's own only: never from a forked child)."""
        if self.process is None or os.getpid() != self.owner:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.process = None
        self._ready = False
        if os.environ.get("PREFECT_API_URL") == self.url:
            _use_api(None)


def _free_port() -> int:
    """A port on 127.0.0.1 nothing listens on now (the kernel's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
