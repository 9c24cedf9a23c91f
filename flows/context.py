"""Everything a build needs besides per-episode records, loaded and checked before any work."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flows.cache import StageCache
from tasks.atomic import canonical_json
from tasks.calibration import CalibrationIndex, index_calibrations
from tasks.config import ConfigError, PipelineConfig, load_pipeline_config, load_yaml
from tasks.modality_spec import ModalitySpec, load_modality_spec
from tasks.paths import CONF_ROOT


class BuildError(RuntimeError):
    """A problem with the build as a whole (bad config, missing raw root, unusable output root)."""


@dataclass(frozen=True)
class BuildContext:
    """The inputs shared by every episode of one build."""

    raw_root: Path
    calib_root: Path
    out_root: Path
    conf_root: Path
    cfg: PipelineConfig
    spec: ModalitySpec
    spec_sha256: str
    calibs: CalibrationIndex

    @property
    def cache(self) -> StageCache:
        """The stage cache under the output root."""
        return StageCache(self.out_root / "cache")

    def robot_conf(self, robot: str) -> tuple[dict[str, Any], str]:
        """``conf/robots/<robot>/robot.yaml`` (or ``conf/robots/<robot>.yaml``) and its sha256."""
        for cand in (self.conf_root / "robots" / robot / "robot.yaml", self.conf_root / "robots" / f"{robot}.yaml"):
            if cand.is_file():
                return load_yaml(cand), hashlib.sha256(cand.read_bytes()).hexdigest()
        raise ConfigError(f"metadata robot '{robot}' has no conf/robots/{robot}/robot.yaml; add the robot description")


def _check_out_root(out_root: Path) -> None:
    try:
        out_root.mkdir(parents=True, exist_ok=True)
        probe = out_root / f".write-probe-{id(out_root)}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BuildError(f"output root {out_root} is not writable ({exc.strerror}); choose another --out") from exc


def load_context(raw_root: Path, calib_root: Path, out_root: Path, config_path: Path) -> BuildContext:
    """Load config, spec and calibrations and check the roots; raise BuildError/ConfigError first."""
    cfg = load_pipeline_config(config_path)
    conf_root = config_path.parent if (config_path.parent / cfg.modalities).is_file() else CONF_ROOT
    spec_path = conf_root / cfg.modalities
    spec = load_modality_spec(spec_path)
    if not raw_root.is_dir():
        raise BuildError(f"raw root {raw_root} does not exist or is not a directory; pass --raw")
    if not calib_root.is_dir():
        raise BuildError(f"calibration root {calib_root} does not exist or is not a directory; pass --calib")
    if out_root.resolve() == raw_root.resolve() or raw_root.resolve() in out_root.resolve().parents:
        raise BuildError(f"output root {out_root} is inside the raw root {raw_root}; raw data is read-only")
    _check_out_root(out_root)
    return BuildContext(
        raw_root=raw_root,
        calib_root=calib_root,
        out_root=out_root,
        conf_root=conf_root,
        cfg=cfg,
        spec=spec,
        spec_sha256=hashlib.sha256(canonical_json(spec.model_dump(mode="json")).encode()).hexdigest(),
        calibs=index_calibrations(calib_root),
    )
