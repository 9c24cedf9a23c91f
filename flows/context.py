"""Everything a build needs besides per-episode records, loaded and checked before any work."""

from __future__ import annotations

import copy
import functools
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flows.cache import StageCache
from tasks.atomic import canonical_json
from tasks.calibration import CalibrationIndex, index_calibrations
from tasks.config import ConfigError, PipelineConfig, load_pipeline_config, parse_yaml, read_config_bytes
from tasks.modality_spec import ModalitySpec, load_modality_spec
from tasks.paths import CONF_ROOT

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class BuildError(RuntimeError):
    """A problem with the build as a whole (bad config, missing raw root, unusable output root)."""


@dataclass(frozen=True)
class BuildContext:
    """The inputs shared by every episode of one build."""

    raw_root: Path
    calib_root: Path
    out_root: Path
    conf_dirs: tuple[Path, ...]  # the config file's folder, then the project's conf/
    cfg: PipelineConfig
    spec: ModalitySpec
    spec_sha256: str
    calibs: CalibrationIndex

    @property
    def cache(self) -> StageCache:
        """The stage cache under the output root."""
        return StageCache(self.out_root / "cache", min_free_bytes=self.cfg.runner.min_free_mb * 2**20)

    @property
    def conf_root(self) -> Path:
        """The project's conf/, which calibrations may name URDFs relative to (contract 1.2)."""
        return self.conf_dirs[-1]

    def language_conf(self, name: str) -> Path:
        """``language/<name>`` from the config's folder, else the project's conf/."""
        rel = Path("language") / name
        found = conf_file(self.conf_dirs, rel)
        if found is None:
            raise ConfigError(f"no {rel} under {', '.join(map(str, self.conf_dirs))}; restore it from the project")
        return found

    def target_conf(self, name: str) -> Path:
        """``targets/<name>.yaml`` from the config's folder, else the project's conf/."""
        return target_conf(self.conf_dirs, name)

    def robot_conf(self, robot: str) -> tuple[dict[str, Any], str]:
        """``<robots_dir>/<robot>/robot.yaml`` (or ``<robots_dir>/<robot>.yaml``) and its sha256."""
        if not _SAFE_NAME.match(robot):  # a name from the data never becomes a path outside robots_dir
            raise ConfigError(
                f"metadata robot {robot!r} is not a plain name (letters, digits, '.', '_', '-'); "
                "write the embodiment id of conf/robots/<robot>"
            )
        rel = (Path(self.cfg.robots_dir) / robot / "robot.yaml", Path(self.cfg.robots_dir) / f"{robot}.yaml")
        found = conf_file(self.conf_dirs, *rel)
        if found is None:
            raise ConfigError(
                f"metadata robot '{robot}' has no {rel[0]} under {', '.join(map(str, self.conf_dirs))}; "
                "add the robot description"
            )
        data = read_config_bytes(found)
        # every episode's kinematics stage asks, a cached one too: parsed once per process and content
        return copy.deepcopy(_parsed(data, str(found))), hashlib.sha256(data).hexdigest()


@functools.lru_cache(maxsize=16)
def _parsed(data: bytes, path: str) -> Any:
    return parse_yaml(data, Path(path))


def conf_dirs_of(config_path: Path) -> tuple[Path, ...]:
    """Where a config's files are looked up: the config file's folder, then the project's conf/."""
    return tuple(dict.fromkeys((config_path.parent.resolve(), CONF_ROOT)))


def target_conf(conf_dirs: tuple[Path, ...], name: str, named_by: str = "export.targets") -> Path:
    """``targets/<name>.yaml`` from the first of ``conf_dirs`` that has it.

    ``named_by``: where the name came from, for the error (the config key, or a command-line flag).
    """
    rel = Path("targets") / f"{name}.yaml"
    found = conf_file(conf_dirs, rel)
    if found is None:
        raise ConfigError(
            f"{named_by} names '{name}' but there is no {rel} under {', '.join(map(str, conf_dirs))}; "
            "add it or remove the name"
        )
    return found


def conf_file(dirs: tuple[Path, ...], *candidates: Path) -> Path | None:
    """The first candidate that exists, looking in each conf folder in turn."""
    for base in dirs:
        for rel in candidates:
            if (base / rel).is_file():
                return base / rel
    return None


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
    conf_dirs = conf_dirs_of(config_path)
    spec_path = conf_file(conf_dirs, Path(cfg.modalities))
    if spec_path is None:
        raise ConfigError(f"{config_path}: key 'modalities': {cfg.modalities} not found beside it nor in {CONF_ROOT}")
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
        conf_dirs=conf_dirs,
        cfg=cfg,
        spec=spec,
        spec_sha256=hashlib.sha256(canonical_json(spec.model_dump(mode="json")).encode()).hexdigest(),
        calibs=index_calibrations(calib_root),
    )
