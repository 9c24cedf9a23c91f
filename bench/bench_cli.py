"""Benchmark: `databuild build` as a user runs it, the Prefect server's start included.

``bench_build`` and ``bench_operations`` time the build inside a process whose server is already
up; a user's command also starts Python, imports the build and starts the server (4-5 s on an
existing database, ~15 s on a new one), which a no-change nightly rebuild is mostly made of.

Prints, from one run, the command's wall time and CPU seconds (its process and its children) for
a cold build on a new output root (so a new Prefect database) and a no-change rebuild after it, two
ways, alternating, twice each:
- ``early``: as shipped, the server launched by the CLI before it imports the build
  (:func:`flows.prefect_env.start_server`) and waited for when the flow starts;
- ``prefect``: the baseline, session 14's way: Prefect's ``SubprocessASGIServer`` started when the
  build reaches it (``local_api`` as it was), after the imports, in a process that imports Prefect's server.
and their ratios. Never asserts.

Run: .venv/bin/python bench/bench_cli.py [--episodes 16] [--image-size 96]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The command in a child, the baseline's server start swapped in when asked (argv[1]: early | prefect).
_CHILD = """
import sys
from contextlib import contextmanager
mode, argv = sys.argv[1], sys.argv[2:]
if mode == "prefect":
    import flows.prefect_env as env

    @contextmanager
    def local_api():  # session 14's
        from prefect.settings import (PREFECT_API_URL, PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS,
                                      temporary_settings)
        from prefect.server.api.server import SubprocessASGIServer
        server = SubprocessASGIServer()
        server.start(timeout=PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value())
        with temporary_settings({PREFECT_API_URL: server.api_url}):
            yield server.api_url

    env.start_server = lambda: None
    env.local_api = local_api  # flows.build, imported after configure() as before, takes this one
from flows.cli import main
sys.exit(main(argv))
"""


def _run(mode: str, args: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds (the command and all its children, the server among them) of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("PREFECT_API_URL", None)
    run = subprocess.run([sys.executable, "-c", _CHILD, mode, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if run.returncode != 0:
        raise SystemExit(f"{mode} {args[0]} failed:\n{run.stderr[-3000:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    """Simulate once, then alternate the two ways (a cold build on a new root, then a no-change rebuild)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
    work = Path(tempfile.mkdtemp(prefix="databuild-bench-cli-"))
    try:
        sim = work / "sim"
        _run("early", ["simulate", "--out", str(sim), "--episodes", str(args.episodes), "--seed", "5",
                       "--image-size", str(args.image_size)])  # fmt: skip
        figures: dict[str, dict[str, list[tuple[float, float]]]] = {}
        for r in range(args.rounds):
            for mode in ("prefect", "early") if r % 2 == 0 else ("early", "prefect"):
                out = work / f"out-{mode}-{r}"
                build = ["build", "--raw", str(sim / "raw"), "--calib", str(sim / "calib"), "--out", str(out)]
                got = figures.setdefault(mode, {"cold": [], "no-change": []})
                got["cold"].append(_run(mode, build))
                got["no-change"].append(_run(mode, build))
                shutil.rmtree(out)
        print(f"`databuild build`, {args.episodes} episodes at {args.image_size} px; wall s / CPU s of each run")
        for kind in ("cold", "no-change"):
            for mode in ("prefect", "early"):
                runs = figures[mode][kind]
                shown = "  ".join(f"{w:6.1f} / {c:5.1f}" for w, c in runs)
                print(f"  {kind:<10} {mode:<8} {shown}   mean {sum(w for w, _ in runs) / len(runs):6.1f} s")
            mean = {m: sum(w for w, _ in figures[m][kind]) / len(figures[m][kind]) for m in figures}
            cpu = {m: sum(c for _, c in figures[m][kind]) / len(figures[m][kind]) for m in figures}
            print(f"  {kind:<10} early / prefect: wall {mean['early'] / mean['prefect']:.2f}, "
                  f"CPU {cpu['early'] / cpu['prefect']:.2f}")  # fmt: skip
        print(json.dumps(figures))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
