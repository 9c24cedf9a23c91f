"""The output root's build lock: a second build refuses naming the holder, or waits for it; kill -9 frees it."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tasks.build_lock import LOCK_NAME, BuildLock, BuildLockedError

ROOT = Path(__file__).resolve().parents[1]
# holds the lock until its stdin closes (or it is killed); writes "finishing" half a second later, still holding it
_HOLD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from tasks.build_lock import BuildLock
    with BuildLock(Path(sys.argv[1])):
        print("held", flush=True)
        sys.stdin.read()
        time.sleep(0.5)
        (Path(sys.argv[1]) / "finishing").write_text("x")
    """
)


def _holder(root: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(root)], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_refuses_naming_the_holder_then_waits_for_it(tmp_path: Path):
    holder = _holder(tmp_path)
    try:
        with pytest.raises(BuildLockedError, match=rf"in use by another build: pid {holder.pid} on .*{LOCK_NAME}"):
            with BuildLock(tmp_path, wait_s=0.3, poll_s=0.05):
                pass
        # a waiting build gets the lock once the holder is done, and only then
        holder.stdin.close()
        with BuildLock(tmp_path, wait_s=60, poll_s=0.05):
            assert (tmp_path / "finishing").is_file()  # written by the holder while it still held the lock
        assert holder.wait(timeout=60) == 0
    finally:
        holder.kill()
        holder.wait()


def test_kill_9_of_the_holder_frees_the_lock(tmp_path: Path):
    holder = _holder(tmp_path)
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=60)
    with BuildLock(tmp_path):  # no wait: the kernel released it with its holder
        assert (tmp_path / LOCK_NAME).is_file()
