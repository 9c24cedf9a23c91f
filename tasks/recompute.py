"""Why a stage ran again: the difference between what its old and its new cache key were made from.

A stage key is made from the stage's version, the config slice it reads and its inputs
(:func:`flows.cache.stage_key`). Comparing the parts of the key an episode had in the previous
build with the parts of its key now names the cause of a cache miss, in the report's words:
a new input, the raw file, a calibration revision, a config slice, a stage version, an
annotation file, a conf file, or an upstream stage that ran again.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum
from typing import Any


class Why(str, Enum):
    """The causes of a recomputation the report counts."""

    NEW_INPUT = "new input"  # the episode was not in the previous build
    RAW = "raw file changed"
    CALIBRATION = "calibration changed"
    CONFIG = "config changed"
    STAGE_VERSION = "stage version changed"
    ANNOTATIONS = "annotations changed"
    CONF_FILES = "conf file changed"
    UPSTREAM = "upstream stage re-ran"
    CACHE_MISSING = "cache entry missing"  # same key as before, its outputs gone (cache/ deleted)
    UNKNOWN = "unknown"  # the previous key's parts are not on record


#: Which cause each stage input stands for (inputs not listed count as ``UPSTREAM`` when they name
#: a stage, else as a conf file).
INPUT_CAUSE: dict[str, Why] = {
    "raw_sha256": Why.RAW,
    "instruction": Why.RAW,
    "metadata": Why.RAW,
    "clock_offsets": Why.CALIBRATION,
    "ft_range": Why.CALIBRATION,
    "depth_scales": Why.CALIBRATION,
    "ft_zero_offset": Why.CALIBRATION,
    "urdf_sha256": Why.CALIBRATION,
    "ee_frame": Why.CALIBRATION,
    "calib": Why.CALIBRATION,
    "calibration": Why.CALIBRATION,
    "narrations": Why.ANNOTATIONS,
    "captions": Why.ANNOTATIONS,
}


def changed_leaves(old: Any, new: Any, prefix: str = "", limit: int = 3) -> list[str]:
    """Dotted paths of the leaves that differ between two JSON values (at most ``limit``)."""
    out: list[str] = []

    def walk(a: Any, b: Any, path: str) -> None:
        if len(out) >= limit or a == b:
            return
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            for k in sorted(set(a) | set(b), key=str):
                walk(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))
            return
        out.append(path or "(value)")

    walk(old, new, prefix)
    return out


def explain(
    previous: Mapping[str, Any] | None,
    current: Mapping[str, Any] | None,
    stages: frozenset[str] | set[str] = frozenset(),
    *,
    same_key: bool = False,
) -> list[tuple[Why, str]]:
    """The causes of one recomputation, each with a short detail.

    Args:
        previous: the parts (``stage``, ``version``, ``config``, ``inputs``) of the key the previous
            build used, or None when the episode had no such stage before.
        current: the parts of the key this build used (None when not on record).
        stages: the stage names, so that an input naming one reads as an upstream re-run.
        same_key: the two keys are equal (the entry's outputs vanished from the cache).
    """
    if same_key:
        return [(Why.CACHE_MISSING, "same inputs as the previous build; its cache entry is gone")]
    if previous is None:
        return [(Why.NEW_INPUT, "not in the previous build")]
    if current is None or "inputs" not in previous:
        return [(Why.UNKNOWN, "the previous key's parts are not on record")]
    out: list[tuple[Why, str]] = []
    if previous.get("version") != current.get("version"):
        out.append((Why.STAGE_VERSION, f"{current.get('stage')} {previous.get('version')} -> {current.get('version')}"))
    if previous.get("config") != current.get("config"):
        out.append((Why.CONFIG, ", ".join(changed_leaves(previous.get("config"), current.get("config")))))
    old_in, new_in = previous.get("inputs", {}), current.get("inputs", {})
    by_cause: dict[Why, list[str]] = {}
    for name in sorted(set(old_in) | set(new_in)):
        if old_in.get(name) == new_in.get(name):
            continue
        cause = INPUT_CAUSE.get(name, Why.UPSTREAM if name in stages else Why.CONF_FILES)
        if cause is Why.CALIBRATION and isinstance(new_in.get(name), Mapping):
            detail = ", ".join(changed_leaves(old_in.get(name), new_in.get(name), name))
        else:
            detail = name
        by_cause.setdefault(cause, []).append(detail)
    out += [(cause, ", ".join(details)) for cause, details in by_cause.items()]
    return out or [(Why.UNKNOWN, "the key's parts are equal")]


def summarize(per_stage: Mapping[str, list[list[tuple[Why, str]]]]) -> dict[str, dict[str, int]]:
    """``{stage: {cause: episodes}}`` over every recomputation of every stage (an episode counts once per cause)."""
    out: dict[str, dict[str, int]] = {}
    for stage, runs in per_stage.items():
        counts: dict[str, int] = {}
        for causes in runs:
            for cause in dict.fromkeys(c for c, _ in causes):
                counts[cause.value] = counts.get(cause.value, 0) + 1
        if counts:
            out[stage] = counts
    return out
