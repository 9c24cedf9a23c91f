from pathlib import Path

import pytest

from tasks.config import ConfigError, load_pipeline_config
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT, DEFAULT_PIPELINE


def test_shipped_config_and_spec_load():
    cfg = load_pipeline_config(DEFAULT_PIPELINE)
    assert cfg.alignment.control_hz == 10
    assert cfg.validation.discrepancy_warn_ms == 20.0
    assert cfg.validation.discrepancy_reject_ms == 50.0
    assert cfg.validation.max_gap_periods == 4.0
    assert cfg.validation.max_latency_ms == 100.0
    spec = load_modality_spec(CONF_ROOT / cfg.modalities)
    assert spec.required == ("rgb_primary", "joint_positions", "gripper_width")
    assert spec.names == (
        "rgb_primary",
        "rgb_wrist",
        "depth_primary",
        "joint_positions",
        "joint_velocities",
        "gripper_width",
        "force_torque",
    )


def test_unknown_key_names_key_and_file(tmp_path: Path):
    p = tmp_path / "pipeline.yaml"
    p.write_text("validation:\n  max_gap_period: 3\n")
    with pytest.raises(ConfigError) as e:
        load_pipeline_config(p)
    assert "key 'validation.max_gap_period': Extra inputs are not permitted" in str(e.value)
    assert str(p) in str(e.value)


def test_control_rate_only_10_or_20(tmp_path: Path):
    p = tmp_path / "pipeline.yaml"
    p.write_text("alignment:\n  control_hz: 15\n")
    with pytest.raises(ConfigError, match="key 'alignment.control_hz'"):
        load_pipeline_config(p)
    p.write_text("alignment:\n  control_hz: 20\n")
    assert load_pipeline_config(p).alignment.control_hz == 20


def test_yaml_syntax_error_names_line(tmp_path: Path):
    p = tmp_path / "pipeline.yaml"
    p.write_text("validation:\n  max_gap_periods: [4\n")
    with pytest.raises(ConfigError, match=r"not valid YAML at line 3"):
        load_pipeline_config(p)


def test_slice_is_what_the_stage_reads():
    cfg = load_pipeline_config(DEFAULT_PIPELINE)
    s = cfg.slice("alignment", "export.gzip_level")
    assert s == {"alignment": {"control_hz": 10, "max_staleness_periods": 4.0}, "export.gzip_level": 4}


def test_auto_batches_shrink_so_no_worker_waits_at_the_end():
    """Guided self-scheduling: each task run half the remaining episodes' share per worker, large first, single
    episodes last; a fixed ``episodes_per_task`` cuts equal batches; the batches cover every episode in order."""
    from flows.fanout import batches_of
    from tasks.config import RunnerConfig

    auto = RunnerConfig(max_workers=2)
    assert auto.batch_sizes(100) == [25, 19, 14, 11, 8, 6, 5, 3, 3, 2, 1, 1, 1, 1]
    assert auto.batch_sizes(16) == [4, 3, 3, 2, 1, 1, 1, 1]
    assert (auto.batch_sizes(2), auto.batch_sizes(1), auto.batch_sizes(0)) == ([1, 1], [1], [])
    assert RunnerConfig(max_workers=8).batch_sizes(100)[:3] == [7, 6, 6] and sum(auto.batch_sizes(1000)) == 1000
    assert RunnerConfig(max_workers=2, episodes_per_task=3).batch_sizes(10) == [3, 3, 3, 1]
    items = [f"e{i}" for i in range(16)]
    batches = batches_of(items, auto.batch_sizes(16))
    assert [len(b) for b in batches] == [4, 3, 3, 2, 1, 1, 1, 1] and sum(batches, []) == items
    with pytest.raises(ValueError, match="add up to 15, not the 16 items"):
        batches_of(items, [4, 3, 3, 2, 1, 1, 1])


def test_robot_conf_is_parsed_once_per_content(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Every episode's kinematics stage (a cached one too) asks for robot.yaml: parsed once, again when it changes."""
    import hashlib
    import shutil

    import yaml

    from flows import context

    conf = tmp_path / "conf"
    (conf / "robots" / "panda").mkdir(parents=True)
    shutil.copy(DEFAULT_PIPELINE, conf / "pipeline.yaml")
    robot_yaml = conf / "robots" / "panda" / "robot.yaml"
    shutil.copy(CONF_ROOT / "robots" / "panda" / "robot.yaml", robot_yaml)
    for d in ("raw", "calib"):
        (tmp_path / d).mkdir()
    ctx = context.load_context(tmp_path / "raw", tmp_path / "calib", tmp_path / "out", conf / "pipeline.yaml")
    parses = []
    real = yaml.safe_load
    monkeypatch.setattr(yaml, "safe_load", lambda text: parses.append(text) or real(text))

    first = [ctx.robot_conf("panda") for _ in range(3)]
    assert len(parses) == 1
    assert first[0][0]["gripper"]["max_width"] == 0.08
    assert {sha for _, sha in first} == {hashlib.sha256(robot_yaml.read_bytes()).hexdigest()}
    first[0][0]["gripper"]["max_width"] = 1.0  # a caller's change never reaches the next caller
    assert ctx.robot_conf("panda")[0]["gripper"]["max_width"] == 0.08

    robot_yaml.write_text(robot_yaml.read_text().replace("max_width: 0.08", "max_width: 0.085"))
    conf_after, sha_after = ctx.robot_conf("panda")
    assert len(parses) == 2
    assert conf_after["gripper"]["max_width"] == 0.085
    assert sha_after == hashlib.sha256(robot_yaml.read_bytes()).hexdigest() != first[0][1]
