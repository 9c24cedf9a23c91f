"""CLI exit codes and one-line reasons (these fail before Prefect starts)."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows.cli import main


def test_bad_config_exits_2_with_key(tmp_path: Path, capsys):
    (tmp_path / "raw").mkdir()
    (tmp_path / "calib").mkdir()
    conf = tmp_path / "pipeline.yaml"
    conf.write_text("validation:\n  max_gap_periods: -1\n")
    rc = main(
        [
            "build",
            "--raw",
            str(tmp_path / "raw"),
            "--calib",
            str(tmp_path / "calib"),
            "--out",
            str(tmp_path / "out"),
            "--config",
            str(conf),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1
    assert err.startswith("databuild: error: ") and "key 'validation.max_gap_periods'" in err


def test_missing_raw_root(tmp_path: Path, capsys):
    rc = main(["build", "--raw", str(tmp_path / "nope"), "--calib", str(tmp_path), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (
        f"databuild: error: raw root {tmp_path / 'nope'} does not exist or is not a directory; pass --raw"
    )


def test_unusable_output_root(tmp_path: Path, capsys):
    (tmp_path / "raw").mkdir()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["build", "--raw", str(tmp_path / "raw"), "--calib", str(tmp_path), "--out", str(blocker / "out")])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"databuild: error: output root {blocker / 'out'} is not writable")


def test_output_inside_raw_refused(tmp_path: Path, capsys):
    (tmp_path / "raw").mkdir()
    rc = main(["build", "--raw", str(tmp_path / "raw"), "--calib", str(tmp_path), "--out", str(tmp_path / "raw" / "o")])
    assert rc == 2
    assert "is inside the raw root" in capsys.readouterr().err


def test_unknown_fault_exits_2(tmp_path: Path, capsys):
    rc = main(["simulate", "--out", str(tmp_path), "--episodes", "2", "--faults", "nan,frobnicate"])
    assert rc == 2
    assert "frobnicate" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["build"], ["simulate"]])
def test_required_args(argv):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
