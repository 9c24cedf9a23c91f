"""CLI exit codes and one-line reasons (these fail before Prefect starts)."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows.cli import main
from tasks.paths import CONF_ROOT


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


def test_templates_draw_is_seeded_and_fills_slots(capsys):
    from flows.cli import main
    from tasks.instructions import draw_template
    from tasks.paths import CONF_ROOT
    from tasks.task_catalogue import load_catalogue

    task = load_catalogue(CONF_ROOT / "language" / "tasks.yaml").task("pick_place_block")
    argv = ["templates", "draw", "--task", "pick_place_block", "--episode", "e-17", "--seed", "3"]
    assert main([*argv, "--slot", "object=red cup", "--slot", "target=coaster"]) == 0
    tid = draw_template(task, "e-17", 3)
    assert capsys.readouterr().out == f"{tid}\t{task.templates[tid].format(object='red cup', target='coaster')}\n"
    assert main(argv) == 0  # the same draw again, slots left as placeholders
    out = capsys.readouterr()
    assert out.out.startswith(f"{tid}\t") and "{object}" in out.out and "fill object, target" in out.err
    assert main(["templates", "draw", "--task", "nope", "--episode", "e"]) == 2
    assert "task 'nope' is not in" in capsys.readouterr().err


def test_templates_shares_counts_every_episode(tmp_path: Path, capsys):
    import json
    from collections import Counter

    import h5py

    from flows.cli import main
    from tasks.simulate import simulate

    simulate(tmp_path, episodes=6, seed=4, image_size=16)
    counts = Counter()
    for p in (tmp_path / "raw").glob("*/*.h5"):
        with h5py.File(p, "r") as f:
            counts[json.loads(f["metadata"][()])["template_id"]] += 1
    assert main(["templates", "shares", "--raw", str(tmp_path / "raw")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "pick_place_block (6 episodes)"
    for tid in ("pick_place/0", "pick_place/1", "pick_place/2", "pick_place/3"):
        row = next(r for r in out if r.strip().startswith(tid))
        assert int(row.split()[1]) == counts[tid]


def _recording_verify(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """``tasks.verify.verify_export`` replaced by a recorder: what the CLI asks the loaders to do."""
    import tasks.verify

    calls: list[dict] = []

    def record(export_dir, targets, **kw):
        calls.append({"export": export_dir, "targets": [t.name for t in targets], **kw})
        return {"passed": True, "targets": [], "not_verified": []}

    monkeypatch.setattr(tasks.verify, "verify_export", record)
    return calls


def _pipeline_beside_a_target(tmp_path: Path, export: dict) -> Path:
    """A pipeline.yaml with its own targets/mine.yaml (Octo's view renamed) beside it."""
    import yaml

    conf = tmp_path / "conf"
    (conf / "targets").mkdir(parents=True)
    octo = (CONF_ROOT / "targets" / "octo.yaml").read_text()
    (conf / "targets" / "mine.yaml").write_text(octo.replace("name: octo", "name: mine"))
    (conf / "pipeline.yaml").write_text(yaml.safe_dump({"export": export}))
    return conf / "pipeline.yaml"


def test_verify_defaults_to_a_thorough_check(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    calls = _recording_verify(monkeypatch)
    (tmp_path / "hdf5").mkdir()
    assert main(["verify", str(tmp_path)]) == 0
    assert calls == [
        {
            "export": tmp_path,
            "targets": ["diffusion_policy", "octo", "openvla", "rt2"],  # every conf/targets/*.yaml
            "rlds_dir": None,
            "max_episodes": 100,
            "frame_stride": 1,
            "workers": 2,
        }
    ]


def test_verify_with_config_checks_as_its_build_does_and_flags_override(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
):
    calls = _recording_verify(monkeypatch)
    export = tmp_path / "export"
    (export / "hdf5").mkdir(parents=True)
    rlds = export / "rlds" / "demo" / "0.1.0"
    rlds.mkdir(parents=True)
    (rlds / "dataset_info.json").write_text("{}")
    config = _pipeline_beside_a_target(
        tmp_path,
        {"targets": ["mine", "rt2"], "verify_max_episodes": 7, "verify_frame_stride": 3, "verify_side_by_side": False},
    )
    assert main(["verify", str(export), "--config", str(config)]) == 0
    assert main(["verify", str(export), "--config", str(config), "--max-episodes", "5", "--frame-stride", "2"]) == 0
    assert main(["verify", str(export), "--config", str(config), "--targets", "octo"]) == 0
    common = {"export": export, "rlds_dir": rlds}
    assert calls == [
        {**common, "targets": ["mine", "rt2"], "max_episodes": 7, "frame_stride": 3, "workers": 1},
        {**common, "targets": ["mine", "rt2"], "max_episodes": 5, "frame_stride": 2, "workers": 1},
        {**common, "targets": ["octo"], "max_episodes": 7, "frame_stride": 3, "workers": 1},
    ]
    side = _pipeline_beside_a_target(tmp_path / "side", {"verify_side_by_side": True})
    in_process = tmp_path / "side" / "conf" / "in-process.yaml"
    in_process.write_text("runner:\n  isolate: false\n")
    assert main(["verify", str(export), "--config", str(side)]) == 0
    assert main(["verify", str(export), "--config", str(in_process)]) == 0
    shipped = ["rt2", "octo", "openvla", "diffusion_policy"]  # export.targets' default, in its order
    assert [(c["targets"], c["max_episodes"], c["frame_stride"], c["workers"]) for c in calls[3:]] == [
        (shipped, 100, 4, 2),
        (shipped, 100, 4, 0),
    ]
    capsys.readouterr()

    bad = _pipeline_beside_a_target(tmp_path / "bad", {"targets": ["nope"]})
    assert main(["verify", str(export), "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "databuild: error: export.targets names 'nope' but there is no targets/nope.yaml under "
        f"{bad.parent.resolve()}, {CONF_ROOT}; add it or remove the name"
    )
    assert main(["verify", str(export), "--config", str(config), "--targets", "octo", "typo"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "databuild: error: --targets names 'typo' but there is no targets/typo.yaml under "
        f"{config.parent.resolve()}, {CONF_ROOT}; add it or remove the name"
    )
    assert len(calls) == 5
