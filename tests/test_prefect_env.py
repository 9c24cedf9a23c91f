"""One Prefect API per build: process-pool workers use the build's server rather than starting their own."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = [pytest.mark.flow]
ROOT = Path(__file__).resolve().parents[1]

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
        with local_api() as url:
            seen = fan_out()
        with local_api() as again:  # a second build of the process: the same server, not a new one
            pass
        print(json.dumps({"url": url, "again": again, "pid": os.getpid(), "seen": seen}))

    if __name__ == "__main__":
        main()
    """
)


def _run(tmp_path: Path) -> dict:
    script = tmp_path / "fan_out.py"
    script.write_text(_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PYTHONPATH"] = str(ROOT)
    run = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "home")],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_process_pool_workers_use_the_builds_one_server(tmp_path: Path):
    out = _run(tmp_path)  # without local_api (Prefect's own ephemeral mode) each worker sees None, starts its own
    assert out["url"].startswith("http://127.0.0.1:") and out["url"].endswith("/api")
    assert out["again"] == out["url"]
    assert [s["api"] for s in out["seen"]] == [out["url"], out["url"]]
    assert out["pid"] not in {s["pid"] for s in out["seen"]}  # they ran in the pool's processes


def test_a_configured_server_is_used_as_it_is():
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.prefect_env import local_api

    with temporary_settings({PREFECT_API_URL: "http://127.0.0.1:9/api"}), local_api() as url:
        assert url == "http://127.0.0.1:9/api" == PREFECT_API_URL.value()
