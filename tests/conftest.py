"""Shared fixtures: offline quiet Prefect in a temporary home, simulated datasets, small episodes."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest

_PREFECT_HOME = Path(tempfile.mkdtemp(prefix="databuild-prefect-home-"))
atexit.register(shutil.rmtree, _PREFECT_HOME, True)  # the suite leaves nothing in /tmp
os.environ["PREFECT_HOME"] = str(_PREFECT_HOME)
os.environ.pop("PREFECT_API_URL", None)
from flows.prefect_env import configure  # noqa: E402

configure()
# Prefect sets up logging on its first full import: `logging.config.dictConfig`, which closes every
# handler there is. Done here, before any test imports tensorflow: absl's handler keeps the stream
# that was sys.stderr then (pytest's capture file), and closing it broke every later test's capture
# (`pytest tests/test_verify.py tests/test_cli.py` failed test_cli's first capsys test that way).
import prefect.main  # noqa: E402, F401


def _test_pipeline() -> Path:
    """conf/pipeline.yaml for the many small builds of the suite: threads, and TF/torch in this process.

    Spawning workers and importing tensorflow afresh for every 14-episode build would cost more than
    the builds; the build that checks the shipped defaults (processes, isolation) uses conf/ itself.
    """
    import yaml

    from tasks.paths import DEFAULT_PIPELINE

    cfg = yaml.safe_load(DEFAULT_PIPELINE.read_text())
    cfg["runner"] = {**cfg["runner"], "kind": "threads", "isolate": False}
    path = Path(tempfile.mkdtemp(prefix="databuild-test-conf-")) / "pipeline.yaml"
    atexit.register(shutil.rmtree, path.parent, True)
    path.write_text(yaml.safe_dump(cfg))
    return path


#: The suite's pipeline.yaml (see ``_test_pipeline``); only pipeline.yaml: everything else from conf/.
TEST_PIPELINE = _test_pipeline()

# shared/ sits beside the checkout (here and in CI); DATABUILD_SHARED points elsewhere.
SHARED = Path(os.environ.get("DATABUILD_SHARED", Path(__file__).resolve().parents[2] / "shared"))
REFERENCE = SHARED / "data" / "reference-rig-sample"


@pytest.fixture(scope="session")
def prefect_harness():
    """One real local Prefect (ephemeral SQLite server on 127.0.0.1) for every flow test."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def reference_rig() -> Path:
    """The independent rig's two raw episodes (read-only)."""
    if not REFERENCE.is_dir():
        pytest.skip(f"reference rig sample not found at {REFERENCE}")
    return REFERENCE


def new_revision(sim: Path, tmp_path: Path, rig: str, change: Callable[[dict], None]) -> tuple[Path, dict]:
    """A copy of ``sim``'s calibration root where ``rig`` has a new revision, edited by ``change(data)``."""
    import yaml

    calib = tmp_path / "calib"
    shutil.copytree(sim / "calib", calib)
    src = sorted((calib / rig).glob("*.yaml"))[0]
    data = yaml.safe_load(src.read_text())
    data["revision"] = int(data["revision"]) + 1
    change(data)
    (calib / rig / f"{src.stem}-r2.yaml").write_text(yaml.safe_dump(data))
    return calib, data
