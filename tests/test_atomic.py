"""Write-then-rename JSON: the bytes, the memory a large document costs, and a failure half-way."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import pytest

from tasks.atomic import write_json_atomic


def _report_like(episodes: int) -> dict:
    """A document shaped like report.json: one nested entry per episode, non-ASCII text included."""
    return {
        "dataset": "démo",
        "episodes": [
            {
                "episode_id": f"ep_{i:05d}",
                "checks": {
                    f"check_{k}": {"passed": k % 3 > 0, "value": i * 0.001 + k, "threshold": None} for k in range(12)
                },
                "language": {
                    "instruction": "pick up the red cup → place it",
                    "captions": [f"caption {j}" for j in range(3)],
                },
                "stages": {s: {"key": f"{i:064x}", "cached": False, "seconds": 0.01} for s in ("ingest", "align")},
            }
            for i in range(episodes)
        ],
    }


@pytest.mark.parametrize("indent", [2, None])
def test_json_bytes_are_json_dumps_sorted_with_a_newline(tmp_path: Path, indent: int | None):
    doc = _report_like(3)
    path = tmp_path / "sub" / "doc.json"
    write_json_atomic(path, doc, indent=indent)
    expected = json.dumps(doc, sort_keys=True, indent=indent, ensure_ascii=False) + "\n"
    assert path.read_bytes() == expected.encode("utf-8")
    assert [p.name for p in path.parent.iterdir()] == ["doc.json"]  # no temporary file left


def test_an_indented_document_is_streamed_not_held_as_text(tmp_path: Path):
    """Peak Python memory while writing stays far below the file's size.

    ``json.dumps`` with an indent, then encoding, held ~5x the file (every chunk in a list, the
    string, the bytes): this measured 5.3x on a report of 150 episodes.
    """
    doc = _report_like(2000)
    path = tmp_path / "report.json"
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        write_json_atomic(path, doc)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    size = path.stat().st_size
    assert size > 3_000_000
    assert peak < size / 20, f"peak {peak} bytes while writing a {size}-byte document"
    assert json.loads(path.read_text(encoding="utf-8")) == doc


def test_a_failure_half_way_leaves_the_previous_file_and_no_temporary(tmp_path: Path):
    path = tmp_path / "report.json"
    write_json_atomic(path, {"version": "0.1.0"})
    before = path.read_bytes()
    doc = _report_like(500)
    doc["episodes"][400]["checks"]["check_0"]["value"] = object()  # not JSON: fails after ~80% is written
    with pytest.raises(TypeError, match="not JSON serializable"):
        write_json_atomic(path, doc)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]
