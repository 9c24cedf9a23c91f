"""One raw episode through reading, calibration and alignment, outside the flow and its cache.

For benchmarks and tests that measure a stage on real files; the build itself goes through
``flows/episode_stages.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from tasks import align as align_mod
from tasks import consistency as consistency_mod
from tasks import derive as derive_mod
from tasks.calibration import Calibration, index_calibrations, resolve_urdf
from tasks.config import PipelineConfig, load_yaml
from tasks.episode import AlignedEpisode, RawEpisode
from tasks.kinematics import RobotModel, load_robot
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT
from tasks.raw_format import read_raw_episode
from tasks.validate import validate
from tasks.validate_timing import CheckResult
from tasks.vocab import Check


@dataclass(frozen=True)
class Prepared:
    """A raw episode with its calibration in force, aligned, and its robot model."""

    raw: RawEpisode
    calib: Calibration
    aligned: AlignedEpisode
    robot: RobotModel


def align_with(raw: RawEpisode, calib: Calibration, cfg: PipelineConfig) -> AlignedEpisode:
    """Align as the build does: the calibration's clock offsets, depth scales and FT zero offset."""
    return align_mod.align(
        raw,
        calib.clock_offsets(),
        control_hz=cfg.alignment.control_hz,
        required=load_modality_spec(CONF_ROOT / cfg.modalities).required,
        max_staleness_periods=cfg.alignment.max_staleness_periods,
        depth_scales=calib.depth_scales(),
        ft_zero_offset=calib.force_torque.zero_offset if calib.force_torque else None,
    )


def prepare(path: Path, calib_root: Path, cfg: PipelineConfig | None = None) -> Prepared:
    """Read, resolve the calibration by rig and recorded_at, align with the shipped settings."""
    cfg = cfg or PipelineConfig()
    raw = read_raw_episode(path)
    when = datetime.fromisoformat(str(raw.metadata["recorded_at"]).replace("Z", "+00:00"))
    c = index_calibrations(calib_root).resolve(str(raw.metadata["rig_id"]), when).calib
    aligned = align_with(raw, c, cfg)
    robot = load_robot(resolve_urdf(calib_root, CONF_ROOT, c.robot.urdf), c.robot.ee_frame)
    return Prepared(raw=raw, calib=c, aligned=aligned, robot=robot)


def check_consistency(p: Prepared, cfg: PipelineConfig | None = None) -> consistency_mod.ConsistencyResult:
    """The consistency stage's checks on a prepared episode, on the grasp events the kinematics stage would find."""
    cfg = cfg or PipelineConfig()
    robot_yaml = CONF_ROOT / cfg.robots_dir / str(p.raw.metadata["robot"]) / "robot.yaml"
    max_width = float(load_yaml(robot_yaml).get("gripper", {}).get("max_width", 0.08))
    derived = derive_mod.derive(
        p.aligned, p.robot, kin=cfg.kinematics, features=cfg.features, max_gripper_width=max_width
    )
    params = consistency_mod.params(cfg.consistency)
    close_ns = derived.groups["features"]["grasp_close_ns"]
    return consistency_mod.consistency_checks(p.aligned, p.robot, p.calib, params, grasp_close_ns=close_ns)


def soft_fault_checks(path: Path, calib_root: Path, cfg: PipelineConfig | None = None) -> dict[str, CheckResult]:
    """Every check a soft fault should trip: the consistency checks and validation's causality."""
    cfg = cfg or PipelineConfig()
    p = prepare(path, calib_root, cfg)
    checks = dict(check_consistency(p, cfg).checks)
    val = validate(
        p.raw,
        load_modality_spec(CONF_ROOT / cfg.modalities),
        cfg.validation,
        p.calib.clock_offsets(),
        ft_range=p.calib.force_torque.range if p.calib.force_torque else None,
    )
    checks[Check.CAUSALITY.value] = val.get(Check.CAUSALITY)
    return checks
