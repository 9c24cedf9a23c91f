"""Calibration files (contract 1.2): typed model, loading, and resolution per episode.

A file under ``<calib_root>/<rig_id>/`` that cannot be used (bad YAML, a missing or wrong key) never
stops the build: the index keeps it as a :class:`BrokenCalibration` of its folder's rig, and only the
episodes it may be the calibration in force for fail to resolve, with its problem in the reason.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from tasks.config import ConfigError, load_yaml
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

    @model_validator(mode="after")
    def _mounted(self) -> CameraCalib:
        if self.mount == Mount.STATIC and self.T_base_camera is None:
            raise ValueError("a static camera needs T_base_camera (4x4, the camera's pose in the robot base frame)")
        if self.mount == Mount.WRIST and self.T_ee_camera is None:
            raise ValueError("a wrist camera needs T_ee_camera (4x4, the camera's pose in the ee frame)")
        return self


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


def _camera_kind(v: Any) -> str:
    """``depth`` for an entry with ``aligned_to`` (contract 1.2), else ``color``: one model's errors, not both."""
    has = v.get("aligned_to") if isinstance(v, dict) else getattr(v, "aligned_to", None)
    return "depth" if has is not None else "color"


#: A ``cameras`` entry: a depth stream (it has ``aligned_to``) or a color camera.
CameraEntry = Annotated[
    Annotated[CameraCalib, Tag("color")] | Annotated[DepthCalib, Tag("depth")], Discriminator(_camera_kind)
]


class Calibration(_Model):
    """One calibration revision of one rig."""

    rig_id: str
    calibration_id: str
    valid_from: datetime
    revision: int = Field(ge=0)
    robot: RobotCalib
    cameras: dict[str, CameraEntry] = Field(description="required: the streams' intrinsics, mounts, clock offsets")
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


def _dotted(loc: tuple[Any, ...]) -> str:
    """The dotted key of a pydantic error, without the tag of the ``cameras`` union (color / depth)."""
    parts = [str(p) for p in loc]
    if len(parts) > 2 and parts[0] == "cameras" and parts[2] in ("color", "depth"):
        del parts[2]
    return ".".join(parts)


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def calibration_errors(path: Path, err: ValidationError) -> str:
    """One line per problem: the file, the dotted key, what is wrong and the fix (contract 1.2)."""
    lines = []
    for e in err.errors():
        key = _dotted(e["loc"])
        if e["type"] == "missing":
            lines.append(f"{path}: key '{key}' is missing; add it to {path.name} (contract 1.2 lists the keys)")
        else:
            msg = str(e["msg"]).removeprefix("Value error, ")
            lines.append(f"{path}: key '{key}': {msg} (got {_short(e.get('input'))}); fix it in {path.name}")
    return "; ".join(lines)


def _parse(path: Path) -> tuple[bytes, Any]:
    """The file's bytes and its parsed YAML; CalibrationError (file, line and column, fix) if it has none."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read ({exc.strerror}); check its permissions") from exc
    try:
        return raw, load_yaml(path)
    except ConfigError as exc:
        if isinstance(exc.__cause__, yaml.YAMLError):
            raise CalibrationError(f"{exc}; correct the YAML syntax in {path.name}") from exc
        raise CalibrationError(str(exc)) from exc


def _model(path: Path, raw: bytes, data: Any) -> CalibrationFile:
    if not isinstance(data, dict):
        got = "an empty file" if data is None else f"a {type(data).__name__}"
        raise CalibrationError(
            f"{path}: expected a mapping of calibration keys at the top level, got {got}; "
            "write it as contract 1.2 shows"
        )
    try:
        calib = Calibration.model_validate(data)
    except ValidationError as exc:
        raise CalibrationError(calibration_errors(path, exc)) from exc
    return CalibrationFile(path=path, sha256=hashlib.sha256(raw).hexdigest(), calib=calib)


def load_calibration(path: Path) -> CalibrationFile:
    """Load one calibration YAML; raise CalibrationError naming the file, the key (or line) and the fix."""
    raw, data = _parse(path)
    return _model(path, raw, data)


@dataclass(frozen=True)
class BrokenCalibration:
    """A calibration file of a rig that cannot be used, and what could still be read of it.

    ``valid_from`` / ``revision`` are None when they cannot be read (a YAML syntax error, the key
    missing or malformed): then the file may be the calibration in force for any episode of the rig.
    """

    path: Path
    reason: str
    valid_from: datetime | None = None
    revision: int | None = None

    def may_apply(self, recorded_at: datetime, chosen: CalibrationFile | None) -> bool:
        """Whether this file, were it usable, could be the one in force at ``recorded_at`` instead of ``chosen``."""
        if self.valid_from is None:
            return True
        if self.valid_from > recorded_at:
            return False
        if chosen is None:
            return True
        if self.valid_from != chosen.calib.valid_from:
            return self.valid_from > chosen.calib.valid_from
        return self.revision is None or self.revision >= chosen.calib.revision  # a tie is ambiguous: may apply

    def blocks(self, rig_id: str, recorded_at: datetime) -> str:
        """The resolution error for an episode this file may apply to: its problem, why it matters, the fix."""
        if self.valid_from is None:
            scope = "its valid_from cannot be read, so it may be the one in force for any episode of the rig"
        elif self.revision is None:
            scope = f"its valid_from {self.valid_from.isoformat()} (revision unreadable) may make it the one in force"
        else:
            scope = f"with valid_from {self.valid_from.isoformat()} and revision {self.revision} it is the one in force"
        return (
            f"{self.reason}; so rig '{rig_id}' has no usable calibration for an episode recorded at "
            f"{recorded_at.isoformat()}: {scope}; once the file loads, rebuild (or move it out of "
            f"{self.path.parent}/ if it is not a calibration)"
        )


_WHEN = TypeAdapter(datetime)


def _salvage(path: Path, data: Any, reason: str) -> BrokenCalibration:
    """What an unusable calibration still says about when it applies (nothing when it cannot be read)."""
    if not isinstance(data, dict):
        return BrokenCalibration(path, reason)
    when: datetime | None
    try:
        when = _WHEN.validate_python(data.get("valid_from"))
    except ValidationError:
        when = None
    if when is not None and when.tzinfo is None:
        when = None
    rev = data.get("revision")
    revision = rev if isinstance(rev, int) and not isinstance(rev, bool) and rev >= 0 else None
    return BrokenCalibration(path, reason, when, revision)


@dataclass(frozen=True)
class CalibrationIndex:
    """Every usable calibration under a calib root, plus the files that could not be used.

    ``errors`` holds every unusable file (path -> reason); ``broken`` those of them that may be a
    calibration of their folder's rig (all but a file whose readable ``rig_id`` names another rig,
    which the contract does not count as this rig's calibration).
    """

    by_rig: dict[str, tuple[CalibrationFile, ...]]
    errors: dict[str, str]  # file path -> reason; affects only that rig's episodes
    broken: dict[str, tuple[BrokenCalibration, ...]] = field(default_factory=dict)  # rig (folder) -> files

    def by_path(self, path: str | Path) -> CalibrationFile:
        """The indexed calibration loaded from ``path``."""
        for files in self.by_rig.values():
            for f in files:
                if str(f.path) == str(path):
                    return f
        raise CalibrationError(f"{path}: not an indexed calibration")

    def resolve(self, rig_id: str, recorded_at: datetime) -> CalibrationFile:
        """The calibration in force: latest ``valid_from`` <= t, then the highest revision.

        Which episodes depend on a broken file of the rig: those it could be in force for were it
        usable -- recorded at or after its ``valid_from`` and not superseded by a later ``valid_from``
        or a higher revision of a usable file. When its ``valid_from`` cannot be read (a YAML syntax
        error, the key missing) that is every episode of the rig: building them with an older file
        could silently use a calibration the rig's owner has replaced, so they fail to resolve,
        naming the file and its problem, until it is fixed. Other rigs are never affected.
        """
        files = self.by_rig.get(rig_id, ())
        usable = [f for f in files if f.calib.valid_from <= recorded_at]
        chosen = max(usable, key=lambda f: (f.calib.valid_from, f.calib.revision)) if usable else None
        blocking = [b for b in self.broken.get(rig_id, ()) if b.may_apply(recorded_at, chosen)]
        if blocking:
            raise CalibrationError("; ".join(b.blocks(rig_id, recorded_at) for b in blocking))
        if chosen is None:
            broken = [p for p in self.errors if Path(p).parent.name == rig_id]
            why = f"; unusable calibration files for this rig: {broken}" if broken else ""
            raise CalibrationError(
                f"no calibration for rig '{rig_id}' valid at {recorded_at.isoformat()}{why}; "
                f"add <calib_root>/{rig_id}/<calibration_id>.yaml with valid_from <= that time"
            )
        return chosen

    def ignored(self, rig_id: str) -> list[str]:
        """The rig's folder's unusable files (path: reason), for the warnings of its episodes."""
        return [r for p, r in self.errors.items() if Path(p).parent.name == rig_id]


def index_calibrations(calib_root: Path) -> CalibrationIndex:
    """Scan ``<calib_root>/<rig_id>/*.yaml``; never raises for a file: each bad one is recorded for its rig.

    A file that does not load (YAML syntax, missing or wrong keys) is in ``errors`` and in ``broken``
    under its folder's rig; one whose ``rig_id`` names another rig is in ``errors`` only.
    """
    by_rig: dict[str, list[CalibrationFile]] = {}
    errors: dict[str, str] = {}
    broken: dict[str, list[BrokenCalibration]] = {}
    for path in sorted(calib_root.glob("*/*.yaml")):
        folder = path.parent.name
        data: Any = None
        try:
            raw, data = _parse(path)
            cf = _model(path, raw, data)
        except CalibrationError as exc:
            errors[str(path)] = str(exc)
            rig = data.get("rig_id") if isinstance(data, dict) else None
            if not isinstance(rig, str) or rig == folder:
                broken.setdefault(folder, []).append(_salvage(path, data, str(exc)))
            continue
        if cf.calib.rig_id != folder:
            errors[str(path)] = (
                f"{path}: rig_id '{cf.calib.rig_id}' does not match its folder '{folder}'; move the file or fix rig_id"
            )
            continue
        by_rig.setdefault(cf.calib.rig_id, []).append(cf)
    return CalibrationIndex(
        by_rig={k: tuple(v) for k, v in by_rig.items()},
        errors=errors,
        broken={k: tuple(v) for k, v in broken.items()},
    )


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
