"""One raw episode through reading, calibration and alignment, outside the flow and its cache.

For benchmarks and tests that measure a stage on real files; the build itself goes through
``flows/episode_stages.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from tasks import align as align_mod
from tasks.calibration import Calibration, index_calibrations, resolve_urdf
from tasks.config import PipelineConfig
from tasks.episode import AlignedEpisode, RawEpisode
from tasks.kinematics import RobotModel, load_robot
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT
from tasks.raw_format import read_raw_episode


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
