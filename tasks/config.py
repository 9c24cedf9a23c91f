"""Typed pipeline configuration (``conf/pipeline.yaml``). A bad config fails before any work."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasks.vocab import ActionSource, GripperPolarity


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the file, key and fix."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PathsConfig(_Strict):
    """Default locations; the CLI's --raw/--calib/--out override them."""

    raw: str = Field("data/raw", description="raw root (contract section 1)")
    calib: str = Field("data/calib", description="calibration root")
    out: str = Field("data/out", description="output root (contract section 2)")


class ValidationConfig(_Strict):
    """Hard-check thresholds. A failed reject-check makes the episode ``rejected``."""

    max_nonfinite: int = Field(0, ge=0, description="NaN/inf values allowed per stream")
    black_frame_max_mean: float = Field(
        4.0, ge=0, description="a frame whose mean intensity (0-255) is at or below this is black"
    )
    max_black_run: int = Field(3, ge=0, description="longest allowed run of consecutive black frames")
    ft_saturation_max_fraction: float = Field(
        0.005, ge=0, le=1, description="fraction of force-torque samples allowed at or beyond the range"
    )
    max_drop_fraction: float = Field(0.2, ge=0, le=1, description="1 - actual/expected sample count allowed per stream")
    max_nonmonotonic_fraction: float = Field(
        0.01, ge=0, le=1, description="fraction of backwards timestamp steps (after de-duplication)"
    )
    discrepancy_warn_ms: float = Field(20.0, gt=0, description="cross-modal discrepancy warning level")
    discrepancy_reject_ms: float = Field(50.0, gt=0, description="cross-modal discrepancy hard limit")
    max_gap_periods: float = Field(4.0, gt=0, description="longest gap per stream, in nominal periods")
    max_latency_ms: float = Field(100.0, gt=0, description="device-to-host latency limit (causality)")
    min_duration_s: float = Field(1.0, gt=0, description="shortest usable common timeline")


class AlignConfig(_Strict):
    """Alignment settings."""

    control_hz: Literal[10, 20] = Field(10, description="control rate of the common timeline (10 or 20 Hz)")
    max_staleness_periods: float = Field(
        4.0, gt=0, description="a chosen sample older than this many native periods is marked invalid"
    )


class KinematicsConfig(_Strict):
    """How state and actions are derived (written into the export's conventions manifest)."""

    action_source: ActionSource = Field(
        ActionSource.MEASURED,
        description="measured: FK of consecutive measured steps; commanded: FK of joint_positions_cmd at each step "
        "relative to the measured pose (falls back to measured where no command covers the episode)",
    )
    gripper_polarity: GripperPolarity = Field(
        GripperPolarity.OPEN_IS_1, description="action[6]: open_is_1 (Octo / Open X-Embodiment) or closed_is_1"
    )


class FeaturesConfig(_Strict):
    """Derived features: Savitzky-Golay differentiation, grasp and contact detection, curation metrics."""

    savgol_window: int = Field(11, ge=3, description="Savitzky-Golay window in control steps (odd)")
    savgol_order: int = Field(3, ge=1, description="Savitzky-Golay polynomial order (< window)")
    grasp_close_fraction: float = Field(
        0.95, gt=0, le=1, description="closed when the fingers have covered this share of open -> tightest width"
    )
    grasp_open_fraction: float = Field(0.9, ge=0, lt=1, description="open again below this share (hysteresis)")
    grasp_min_travel_m: float = Field(0.005, gt=0, description="less finger travel than this is no grasp")
    contact_on_n: float = Field(2.0, gt=0, description="contact starts when |F| (zero-compensated) exceeds this")
    contact_off_n: float = Field(1.5, gt=0, description="contact ends when |F| falls below this (hysteresis)")
    contact_min_duration_s: float = Field(0.05, ge=0, description="shorter force bursts are ringing, not contact")
    contact_min_gap_s: float = Field(0.05, ge=0, description="shorter gaps between two contacts are bridged")
    idle_speed_mps: float = Field(0.01, gt=0, description="EE speed below which a step is idle")
    idle_angular_radps: float = Field(0.05, gt=0, description="EE angular speed below which a step is idle")

    @model_validator(mode="after")
    def _consistent(self) -> FeaturesConfig:
        if self.savgol_window % 2 == 0 or self.savgol_order >= self.savgol_window:
            raise ValueError("savgol_window must be odd and greater than savgol_order")
        if self.grasp_open_fraction >= self.grasp_close_fraction:
            raise ValueError("grasp_open_fraction must be below grasp_close_fraction (hysteresis)")
        if self.contact_off_n > self.contact_on_n:
            raise ValueError("contact_off_n must not exceed contact_on_n (hysteresis)")
        return self


class ConsistencyConfig(_Strict):
    """Cross-modal consistency thresholds. A failed check flags the episode for review (never rejects)."""

    projection_max_median_frac: float = Field(
        0.015, gt=0, description="EE projection: median marker error allowed, as a share of the image diagonal"
    )
    projection_within_tol_frac: float = Field(0.02, gt=0, description="a frame is within tolerance below this share")
    projection_min_visible_frames: int = Field(5, ge=1, description="fewer usable frames: the check does not run")
    marker_min_pixels: int = Field(6, ge=1, description="smallest marker blob that counts as seen")
    joint_offset_max_explained_frac: float = Field(
        0.0014, gt=0, description="joint offset: image motion one joint's offset may explain, share of the diagonal"
    )
    force_lag_max_s: float = Field(0.03, gt=0, description="force onset vs finger contact: largest |lag|, s")
    camera_delay_max_s: float = Field(
        0.05, gt=0, description="camera motion vs the arm's (commanded motion minus the arm's response): |delay|, s"
    )
    velocity_max_rel_error: float = Field(0.25, gt=0, description="J(q) qd vs the seen marker motion: median")
    velocity_min_speed_mps: float = Field(0.05, ge=0, description="slower steps are left out of the velocity check")
    depth_max_error_m: float = Field(0.02, gt=0, description="depth vs FK: median distance allowed, m")
    depth_radius_px: int = Field(2, ge=0, description="pixels around the projection that must mostly have depth")
    depth_min_frames: int = Field(5, ge=1, description="fewer usable depth frames: the check does not run")
    expected_flag_rate: tuple[float, float] = Field(
        (0.05, 0.15), description="the report warns when the dataset's flag rate falls outside this band"
    )


class StatsConfig(_Strict):
    """Normalization statistics (train split only; mergeable per-episode partials)."""

    image_every: int = Field(10, ge=1, description="RGB per-channel stats from every n-th frame")
    depth_every: int = Field(10, ge=1, description="depth stats from every n-th frame (valid pixels, > 0)")
    relative_accuracy: float = Field(0.005, gt=0, lt=0.5, description="quantile sketch's relative error bound")


class ExportConfig(_Strict):
    """Export settings."""

    dataset: str = Field("databuild_demo", pattern=r"^[a-z][a-z0-9_]{0,63}$", description="dataset name")
    version: str = Field("0.1.0", pattern=r"^\d+\.\d+\.\d+$", description="export version (semver)")
    gzip_level: int = Field(
        4,
        ge=0,
        le=9,
        description="HDF5 gzip level of exported arrays; also the RLDS depth tensors' zlib level (the "
        "same deflated bytes)",
    )
    split_fractions: tuple[float, float, float] = Field((0.8, 0.1, 0.1), description="train/val/test fractions")
    grouping_keys: tuple[str, ...] = Field(
        (), description="metadata keys whose episodes share one split (e.g. scene, operator): no leakage"
    )
    stats: StatsConfig = StatsConfig()
    png_compression: int = Field(3, ge=0, le=9, description="zlib level of the RLDS export's PNG frames")
    rlds_shards: Literal["episode", "tfds"] = Field(
        "episode",
        description="RLDS shards: episode (one per episode, hard links to the cached records: nothing is copied and "
        "versions share the files of unchanged episodes) or tfds (as many as TFDS's writer makes, 64 MiB-1 GiB each, "
        "the records concatenated: a copy of the dataset per version)",
    )
    hdf5_layouts: tuple[Literal["contract", "robomimic", "act"], ...] = Field(
        ("contract",), description="HDF5 layouts: contract (always), robomimic, act (ALOHA)"
    )
    act_pad_to: int | None = Field(None, ge=1, description="ACT layout: pad episodes to this length (None: longest)")
    targets: tuple[str, ...] = Field(
        ("rt2", "octo", "openvla", "diffusion_policy"), description="conf/targets/<name>.yaml the verify stage checks"
    )
    verify_max_episodes: int = Field(100, ge=1, description="episodes each dataloader check reads per export")
    verify_side_by_side: bool = Field(
        False,
        description="run the tf.data and torch checks at once, each on its share of the cores (~13% faster on 2 "
        "cores; the peak ~0.14 GB higher, both loaders' memory together)",
    )
    verify_frame_stride: int = Field(
        4, ge=1, description="verify decodes the frames of every k-th step and the last (1: every step)"
    )

    @field_validator("split_fractions")
    @classmethod
    def _sum_to_one(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if abs(sum(v) - 1.0) > 1e-9 or min(v) < 0:
            raise ValueError("split_fractions must be three non-negative numbers summing to 1")
        return v


class RunnerConfig(_Strict):
    """Where the flow's tasks run."""

    kind: Literal["threads", "processes", "dask"] = Field(
        "threads",
        description="task runner: threads (Prefect's thread pool), processes (its process pool, its "
        "workers forked from a forkserver that imported their modules once: real parallelism, since h5py "
        "serialises threads on one lock) or dask (prefect-dask's DaskTaskRunner: "
        "a distributed scheduler at `address`, or a LocalCluster of max_workers worker processes)",
    )
    address: str | None = Field(
        None,
        description="dask: the scheduler's address (tcp://host:8786); null starts a LocalCluster on this machine",
    )
    max_workers: int = Field(2, ge=1, description="task runs at once (threads or processes); also export workers")
    episodes_per_task: Annotated[int, Field(ge=1)] | Literal["auto"] = Field(
        "auto",
        description="episodes one task run carries through every per-episode stage; auto: shrinking batches, "
        "each half the remaining episodes' share per worker (each task run costs Prefect 5-100 ms, Dask ~0.1 s; "
        "the large first ones keep that small, the small last ones leave no worker idle at the end)",
    )
    min_free_mb: int = Field(
        1024,
        ge=0,
        description="a stage run refuses to start (the build stops, nothing published) when the output root's "
        "filesystem has less free space than this; HDF5 can crash on a write that meets a full disk",
    )
    isolate: bool = Field(
        True,
        description="the RLDS assembly and the verify loaders in processes of their own, so tensorflow_datasets, "
        "tensorflow and torch never load into the build process; false runs them in it (one interpreter serving "
        "many small builds)",
    )

    def batch_sizes(self, episodes: int) -> list[int]:
        """Episodes of each task run, in the order they are handed out, for a build of ``episodes``.

        ``auto``: guided self-scheduling. Each batch is half of the remaining episodes' share per
        worker, so the first are large (few task runs) and the last single episodes: a worker
        that finishes early takes the next small batch instead of waiting for a large one to end
        (100 episodes on 2 workers: 25, 19, 14, 11, 8, 6, ... 1 in 14 task runs).
        """
        sizes: list[int] = []
        left = episodes
        while left > 0:
            if self.episodes_per_task == "auto":
                n = max(1, math.ceil(left / (2 * self.max_workers)))
            else:
                n = min(self.episodes_per_task, left)
            sizes.append(n)
            left -= n
        return sizes


class PipelineConfig(_Strict):
    """The whole of ``conf/pipeline.yaml``."""

    paths: PathsConfig = PathsConfig()
    modalities: str = Field("modalities.yaml", description="modality spec, relative to this file")
    robots_dir: str = Field("robots", description="robot descriptions, relative to this file")
    validation: ValidationConfig = ValidationConfig()
    alignment: AlignConfig = AlignConfig()
    kinematics: KinematicsConfig = KinematicsConfig()
    features: FeaturesConfig = FeaturesConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    export: ExportConfig = ExportConfig()
    runner: RunnerConfig = RunnerConfig()

    def verify_workers(self) -> int:
        """``workers`` of :func:`tasks.verify.verify_export` for this config.

        2: the loaders side by side (``export.verify_side_by_side``); 1: one after the other, each in
        its own process; 0: both in the calling process (``runner.isolate`` false).
        """
        if not self.runner.isolate:
            return 0
        return 2 if self.export.verify_side_by_side else 1

    def slice(self, *dotted: str) -> dict[str, Any]:
        """The sub-dicts a stage reads, by dotted name; cache keys hash exactly this."""
        full = self.model_dump(mode="json")
        out: dict[str, Any] = {}
        for name in dotted:
            node: Any = full
            for part in name.split("."):
                node = node[part]
            out[name] = node
        return out


def format_validation_errors(path: Path, err: ValidationError) -> str:
    """One line per pydantic error: the file, the dotted key, what is wrong, where to fix it."""
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        lines.append(f"{path}: key '{key}': {e['msg']} (got {e.get('input')!r}); fix it in {path.name}")
    return "; ".join(lines)


def load_yaml(path: Path) -> Any:
    """Parse a YAML file, turning every failure into a ConfigError that names the file and line."""
    return parse_yaml(read_config_bytes(path), path)


def read_config_bytes(path: Path) -> bytes:
    """A config file's bytes; a file that cannot be read is a ConfigError naming it."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror}); check the path") from exc


def parse_yaml(data: bytes, path: Path) -> Any:
    """Parse the UTF-8 YAML read from ``path``; a failure is a ConfigError that names the file and line."""
    try:
        return yaml.safe_load(data.decode("utf-8"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', exc)}") from exc


def load_pipeline_config(path: Path) -> PipelineConfig:
    """Load and validate ``pipeline.yaml``; raise ConfigError naming the key and the fix."""
    data = load_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_errors(path, exc)) from exc
