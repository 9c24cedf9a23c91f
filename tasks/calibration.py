"""Calibration files (contract 1.2): typed model, loading, and resolution per episode."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasks.config import ConfigError, format_validation_errors, load_yaml
from tasks.vocab import Mount

Matrix4 = tuple[tuple[float, float, float, float], ...]


class CalibrationError(ConfigError):
    """A calibration file or lookup that cannot be used (names the file, key and fix)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="allow", frozen=True)


class RobotCalib(_Model):
    """Which kinematic model and end-effector frame the rig's robot uses."""

    urdf: str = Field(description="relative to <calib_root>, else to the project's conf/")
    ee_frame: str = Field(description="frame FK reports as the end effector")


class CameraCalib(_Model):
    """A color camera: intrinsics, distortion, mounting and clock offset."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    K: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    mount: Mount
    T_base_camera: Matrix4 | None = None
    T_ee_camera: Matrix4 | None = None
    clock_offset_ns: int = 0

    @field_validator("T_base_camera", "T_ee_camera")
    @classmethod
    def _four_by_four(cls, v: Matrix4 | None) -> Matrix4 | None:
        if v is not None and (len(v) != 4 or any(len(r) != 4 for r in v)):
            raise ValueError("must be a 4x4 matrix")
        return v


class DepthCalib(_Model):
    """A depth stream aligned to a color camera."""

    aligned_to: str
    depth_scale: float = Field(gt=0, description="metres per depth unit")
    clock_offset_ns: int = 0


class ForceTorqueCalib(_Model):
    """Force-torque sensor: zero offset, saturation range, mounting, clock offset."""

    zero_offset: tuple[float, float, float, float, float, float]
    range: tuple[float, float, float, float, float, float]
    T_flange_sensor: Matrix4 | None = None
    clock_offset_ns: int = 0


class MarkerCalib(_Model):
    """How the gripper is seen in images."""

    type: Literal["color", "aruco"]
    center_in_ee_frame: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hsv_low: tuple[int, int, int] | None = Field(None, description="color marker, OpenCV 8-bit HSV")
    hsv_high: tuple[int, int, int] | None = None
    dictionary: str | None = Field(None, description="aruco marker, e.g. DICT_4X4_50")
    id: int | None = None

    @model_validator(mode="after")
    def _complete(self) -> MarkerCalib:
        if self.type == "color" and (self.hsv_low is None or self.hsv_high is None):
            raise ValueError("a color gripper_marker needs hsv_low and hsv_high")
        if self.type == "aruco" and (self.dictionary is None or self.id is None):
            raise ValueError("an aruco gripper_marker needs dictionary and id")
        return self


class Calibration(_Model):
    """One calibration revision of one rig."""

    rig_id: str
    calibration_id: str
    valid_from: datetime
    revision: int = Field(ge=0)
    robot: RobotCalib
    cameras: dict[str, CameraCalib | DepthCalib] = Field(default_factory=dict)
    force_torque: ForceTorqueCalib | None = None
    gripper_marker: MarkerCalib | None = None

    @field_validator("valid_from")
    @classmethod
    def _aware(cls, v: datetime) -> datetime:
        if v.tzinfo is None:
            raise ValueError("valid_from needs a timezone, e.g. '2026-12-01T00:00:00Z'")
        return v

    def clock_offsets(self) -> dict[str, int]:
        """Per-stream clock offsets (ns); streams not named here map with offset 0."""
        out = {name: cam.clock_offset_ns for name, cam in self.cameras.items()}
        if self.force_torque is not None:
            out["force_torque"] = self.force_torque.clock_offset_ns
        return out

    def depth_scales(self) -> dict[str, float]:
        """Depth stream name -> metres per unit, for the depth streams calibrated here."""
        return {n: c.depth_scale for n, c in self.cameras.items() if isinstance(c, DepthCalib)}


@dataclass(frozen=True)
class CalibrationFile:
    """A loaded calibration with where it came from and its content hash."""

    path: Path
    sha256: str
    calib: Calibration

    @property
    def ref(self) -> dict[str, Any]:
        """The JSON-able provenance record of this calibration."""
        return {
            "rig_id": self.calib.rig_id,
            "calibration_id": self.calib.calibration_id,
            "revision": self.calib.revision,
            "valid_from": self.calib.valid_from.isoformat(),
            "file": self.path.name,
            "sha256": self.sha256,
        }


def load_calibration(path: Path) -> CalibrationFile:
    """Load one calibration YAML; raise CalibrationError naming the file and key."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read ({exc.strerror})") from exc
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a mapping at the top level")
    try:
        calib = Calibration.model_validate(data)
    except ValidationError as exc:
        raise CalibrationError(format_validation_errors(path, exc)) from exc
    return CalibrationFile(path=path, sha256=hashlib.sha256(raw).hexdigest(), calib=calib)


@dataclass(frozen=True)
class CalibrationIndex:
    """Every usable calibration under a calib root, plus the files that could not be used."""

    by_rig: dict[str, tuple[CalibrationFile, ...]]
    errors: dict[str, str]  # file path -> reason; affects only that rig's episodes

    def by_path(self, path: str | Path) -> CalibrationFile:
        """The indexed calibration loaded from ``path``."""
        for files in self.by_rig.values():
            for f in files:
                if str(f.path) == str(path):
                    return f
        raise CalibrationError(f"{path}: not an indexed calibration")

    def resolve(self, rig_id: str, recorded_at: datetime) -> CalibrationFile:
        """The calibration in force: latest ``valid_from`` <= t, then the highest revision."""
        files = self.by_rig.get(rig_id, ())
        usable = [f for f in files if f.calib.valid_from <= recorded_at]
        if not usable:
            broken = [p for p in self.errors if Path(p).parent.name == rig_id]
            why = f"; unusable calibration files for this rig: {broken}" if broken else ""
            raise CalibrationError(
                f"no calibration for rig '{rig_id}' valid at {recorded_at.isoformat()}{why}; "
                f"add <calib_root>/{rig_id}/<calibration_id>.yaml with valid_from <= that time"
            )
        return max(usable, key=lambda f: (f.calib.valid_from, f.calib.revision))


def index_calibrations(calib_root: Path) -> CalibrationIndex:
    """Scan ``<calib_root>/<rig_id>/*.yaml``; a file whose ``rig_id`` disagrees is an error."""
    by_rig: dict[str, list[CalibrationFile]] = {}
    errors: dict[str, str] = {}
    for path in sorted(calib_root.glob("*/*.yaml")):
        try:
            cf = load_calibration(path)
        except ConfigError as exc:
            errors[str(path)] = str(exc)
            continue
        if cf.calib.rig_id != path.parent.name:
            errors[str(path)] = (
                f"{path}: rig_id '{cf.calib.rig_id}' does not match its folder '{path.parent.name}'; "
                "move the file or fix rig_id"
            )
            continue
        by_rig.setdefault(cf.calib.rig_id, []).append(cf)
    return CalibrationIndex(by_rig={k: tuple(v) for k, v in by_rig.items()}, errors=errors)


def resolve_urdf(calib_root: Path, conf_root: Path, urdf: str) -> Path:
    """URDF path: relative to <calib_root> first, else to the project's conf/ (contract 1.2)."""
    rel = Path(urdf)
    if rel.is_absolute() or ".." in rel.parts:
        raise CalibrationError(f"robot.urdf '{urdf}' must be a relative path without '..'")
    for base in (calib_root, conf_root):
        cand = base / rel
        if cand.is_file():
            return cand
    raise CalibrationError(f"robot.urdf '{urdf}' found neither under {calib_root} nor under {conf_root}; fix the path")
