"""The facts of one export that its dataset card states, gathered once (``card_facts``).

Read from the report dict, every processed episode's modality mask, metadata, provenance, aligned
validity, depth completion and language masks, and the export's ``splits.json``, ``stats.json``,
``conventions.json``, ``load_example.py``, ``calibration/`` and ``robots/``; plus what is derived from
them (the modality availability matrix as data, check outcomes, lag distributions, plot inputs), so a
test can compare each with the files. ``tasks.dataset_card`` renders the card from these facts.
"""

from __future__ import annotations

import ast
import json
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from tasks.conventions import ACTION_LAYOUT, POSE_LAYOUT
from tasks.processed_io import get_json
from tasks.vocab import Check, Severity, Split, Status

CARD_FILE = "dataset_card.md"
#: Plot name -> path inside the export (the card links these).
PLOT_FILES = {
    "episode_length": "plots/episode_length.png",
    "lag_per_check": "plots/lag_per_check.png",
    "flag_rate_per_task": "plots/flag_rate_per_task.png",
    "action_statistics": "plots/action_statistics.png",
}
#: Checks whose value is a lag in seconds (plotted and summarised as a distribution).
LAG_CHECKS = (Check.CAMERA_ACTION_LAG.value, Check.FORCE_CONTACT_LAG.value)
#: Unit of each flagging check's value and threshold (data/README.md, "Consistency checks").
CHECK_UNITS = {
    Check.CAMERA_ACTION_LAG.value: "s",
    Check.FORCE_CONTACT_LAG.value: "s",
    Check.CAUSALITY.value: "ms",
    Check.DEPTH_FK.value: "m",
    Check.EE_PROJECTION.value: "px",
    Check.JOINT_OFFSET.value: "share of image diagonal",
    Check.JOINT_EE_VELOCITY.value: "abs(gain - 1)",
    Check.INSTRUCTION.value: "problems",
}
#: Order splits are listed in.
SPLIT_ORDER = tuple(s.value for s in Split)
#: Statistics keys drawn in the action plot, and the channel names the conventions give them.
ACTION_KEYS = ("action", "action_joint")
CHANNEL_NAMES = {"action": ACTION_LAYOUT, "state": POSE_LAYOUT}
#: Functions of ``load_example.py`` the card quotes (with the script's imports and constants before them).
SNIPPET_FUNCTIONS = ("normalize", "with_tfds", "with_h5py")
REQUIRED_REPORT_KEYS = ("dataset", "version", "episodes", "summary", "language")
REQUIRED_EXPORT_FILES = ("splits.json", "conventions.json", "load_example.py")
DEFAULT_COMPLETION_FLOOR = 0.9


@dataclass(frozen=True)
class DepthFacts:
    """Depth completion (share of pixels with a return) of one depth stream of one episode."""

    mean: float  # mean over the episode's steps
    lowest: float  # its worst step
    frames: int
    frames_below: int  # steps below the card's completion floor


@dataclass(frozen=True)
class EpisodeFacts:
    """What the card uses of one processed episode (read from ``processed/<episode_id>.h5``)."""

    episode_id: str
    status: str
    split: str | None  # its split in splits.json, None when not exported
    mask_names: tuple[str, ...]  # the file's /modality_mask names
    steps: int
    control_hz: float
    task_id: str | None
    template_id: str | None
    task_variant: str | None
    robot: str | None
    rig_id: str | None
    operator_id: str | None
    success: bool | None
    modalities: tuple[str, ...]  # present, in modality-mask order
    valid_fraction: dict[str, float]  # per present stream: share of steps with a fresh aligned sample
    depth: dict[str, DepthFacts]
    narration_coverage: float | None  # share of steps with a Tier 2 narration (None: no language group)
    caption_coverage: float | None
    calibration: dict[str, Any]  # rig_id, calibration_id, revision, valid_from, file, sha256
    urdf: dict[str, Any]  # urdf, urdf_sha256, ee_frame


@dataclass(frozen=True)
class CardFacts:
    """Everything ``card_markdown`` renders: one export's facts, nothing else."""

    dataset: str
    version: str
    summary: dict[str, Any]  # report.json summary: episodes and counts by status
    report_episodes: tuple[dict[str, Any], ...]  # report.json episodes, every status
    notes: tuple[str, ...]
    language: dict[str, Any]  # report.json language
    modality_names: tuple[str, ...]  # the modality mask's names, in order
    episodes: tuple[EpisodeFacts, ...]  # every processed (non-rejected) episode, sorted by id
    splits: dict[str, Any]  # splits.json
    stats: dict[str, Any] | None  # stats.json (None: no train episode, so none was written)
    stats_files: tuple[str, ...]  # the statistics files the build wrote (report.json stats.files)
    conventions: dict[str, Any]  # conventions.json
    snippets: dict[str, str]  # load_example.py: "preamble" and each SNIPPET_FUNCTIONS source
    calibration_files: tuple[str, ...]  # export-relative paths under calibration/
    robot_files: tuple[str, ...]  # export-relative paths under robots/
    export_files: tuple[str, ...]  # top-level files of the export when the facts were gathered
    completion_floor: float


# --- gathering ---------------------------------------------------------------------------------------------------


def _strings(values: Iterable[Any]) -> tuple[str, ...]:
    return tuple(v.decode() if isinstance(v, bytes) else str(v) for v in values)


def _share(mask: np.ndarray) -> float | None:
    return float(np.mean(mask)) if mask.size else None


def read_episode(
    path: Path, *, status: str, split: str | None, completion_floor: float = DEFAULT_COMPLETION_FLOOR
) -> EpisodeFacts:
    """The card's facts of one processed episode.

    Args:
        path: ``processed/<episode_id>.h5``.
        status: Its status in the report.
        split: Its split in splits.json, or None.
        completion_floor: Depth completion below which a step counts as poor.

    Returns:
        The episode's facts.

    Raises:
        ValueError: Naming the file, when it is not a readable processed episode.
    """
    try:
        with h5py.File(path, "r") as f:
            names = _strings(f["modality_mask"].attrs["names"])
            mask = np.asarray(f["modality_mask"][()], dtype=bool).reshape(-1)
            if len(names) != mask.size:
                raise ValueError(f"/modality_mask has {mask.size} entries for {len(names)} names")
            present = tuple(n for n, m in zip(names, mask, strict=True) if m)
            meta, prov = get_json(f, "metadata"), get_json(f, "provenance")
            streams = f["streams"]
            valid = {n: _share(np.asarray(streams[n]["valid"][()], dtype=bool)) for n in present if n in streams}
            depth = {}
            for n in sorted(streams):
                if "completion" in streams[n]:
                    c = np.asarray(streams[n]["completion"][()], dtype=np.float64)
                    if c.size:
                        below = int(np.count_nonzero(c < completion_floor))
                        depth[n] = DepthFacts(float(c.mean()), float(c.min()), int(c.size), below)
            lang = f.get("language")
            narration = None if lang is None else _share(np.asarray(lang["narration_mask"][()], dtype=bool))
            caption = None if lang is None else _share(np.asarray(lang["caption_mask"][()], dtype=bool))
            steps, control_hz = int(f["timestamps_ns"].shape[0]), float(f.attrs["control_hz"])
    except (OSError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable processed episode ({exc}); rebuild it") from exc
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return EpisodeFacts(
        episode_id=str(meta.get("episode_id", path.stem)),
        status=status,
        split=split,
        mask_names=names,
        steps=steps,
        control_hz=control_hz,
        task_id=meta.get("task_id"),
        template_id=meta.get("template_id"),
        task_variant=meta.get("task_variant"),
        robot=meta.get("robot"),
        rig_id=meta.get("rig_id"),
        operator_id=meta.get("operator_id"),
        success=meta.get("success"),
        modalities=present,
        valid_fraction={k: v for k, v in valid.items() if v is not None},
        depth=depth,
        narration_coverage=narration,
        caption_coverage=caption,
        calibration=dict(prov.get("calibration", {})),
        urdf=dict(prov.get("robot", {})),
    )


def load_snippets(source: str, where: str = "load_example.py") -> dict[str, str]:
    """The parts of ``load_example.py`` the card quotes: its imports and constants, and each snippet function.

    Args:
        source: The script's text.
        where: Its name, for errors.

    Returns:
        ``{"preamble": ..., "normalize": ..., "with_tfds": ..., "with_h5py": ...}``, verbatim.

    Raises:
        ValueError: When the script does not parse or lacks one of ``SNIPPET_FUNCTIONS``.
    """
    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise ValueError(f"{where}: not valid Python ({exc.msg}, line {exc.lineno}); regenerate it") from exc
    functions = {n.name: ast.get_source_segment(source, n) for n in tree.body if isinstance(n, ast.FunctionDef)}
    missing = [n for n in SNIPPET_FUNCTIONS if n not in functions]
    if missing:
        raise ValueError(f"{where}: lacks function(s) {missing} the dataset card quotes; regenerate it")
    head = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef | ast.If):
            break
        if not (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)):  # the docstring is left out
            head.append(node)
    lines = source.splitlines()
    preamble = "\n".join(lines[head[0].lineno - 1 : head[-1].end_lineno]) if head else ""
    return {"preamble": preamble, **{n: functions[n] for n in SNIPPET_FUNCTIONS}}


def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it ({exc.strerror}); the export is incomplete") from exc
    except ValueError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); regenerate it") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def card_facts(
    report: Mapping[str, Any],
    processed: Mapping[str, Path],
    export_dir: Path,
    *,
    completion_floor: float = DEFAULT_COMPLETION_FLOOR,
    read: Mapping[str, EpisodeFacts] | None = None,
) -> CardFacts:
    """Gather the facts of one export for its card.

    Args:
        report: The report dict (report.json), with ``language`` and, when statistics were written, ``stats``.
        processed: episode_id -> ``processed/<episode_id>.h5`` for every non-rejected episode of the report.
        export_dir: The export version folder, already holding splits.json, conventions.json, load_example.py
            (and stats.json when there is a train split), calibration/ and robots/.
        completion_floor: Depth completion below which the card counts a step or an episode as poor.
        read: Episode id -> its facts gathered before from the same processed file with the same
            ``completion_floor`` (an earlier call's ``episodes``); taken when its status and split
            are the ones here, so that file is not read again.

    Returns:
        The facts.

    Raises:
        ValueError: On a report lacking a key, processed files that do not match the report's non-rejected
            episodes or disagree on the modality names, or a missing or broken export file.
    """
    missing = [k for k in REQUIRED_REPORT_KEYS if k not in report]
    if missing:
        raise ValueError(f"report lacks key(s) {missing}; pass the dict assemble_dataset writes as report.json")
    if not 0.0 < completion_floor <= 1.0:
        raise ValueError(f"completion_floor must be in (0, 1], got {completion_floor}")
    export_dir = Path(export_dir)
    absent = [name for name in REQUIRED_EXPORT_FILES if not (export_dir / name).is_file()]
    if absent:
        raise ValueError(f"{export_dir}: lacks {absent}; write them before the dataset card")
    entries = tuple(report["episodes"])
    kept = {e["episode_id"]: e for e in entries if e["status"] != Status.REJECTED.value}
    unknown, unread = sorted(set(processed) - set(kept)), sorted(set(kept) - set(processed))
    if unknown:
        raise ValueError(f"processed files for episodes the report does not list as kept: {unknown}")
    if unread:
        raise ValueError(f"no processed file given for non-rejected episode(s) {unread}; pass every one")
    splits = _read_json(export_dir / "splits.json")
    assigned = splits.get("episodes", {})
    episodes, names_seen = [], {}
    for eid in sorted(processed):
        status, split = kept[eid]["status"], assigned.get(eid)
        facts = (read or {}).get(eid)
        if facts is None or (facts.status, facts.split) != (status, split):
            facts = read_episode(Path(processed[eid]), status=status, split=split, completion_floor=completion_floor)
        names_seen.setdefault(facts.mask_names, eid)
        episodes.append(facts)
    if len(names_seen) > 1:
        raise ValueError(f"processed episodes disagree on the modality mask's names: {names_seen}; rebuild them")
    modality_names = next(iter(names_seen), ())
    stats_path = export_dir / "stats.json"
    load_example = export_dir / "load_example.py"
    return CardFacts(
        dataset=str(report["dataset"]),
        version=str(report["version"]),
        summary=dict(report["summary"]),
        report_episodes=entries,
        notes=tuple(report.get("notes", ())),
        language=dict(report["language"]),
        modality_names=modality_names,
        episodes=tuple(episodes),
        splits=splits,
        stats=_read_json(stats_path) if stats_path.is_file() else None,
        stats_files=tuple(report.get("stats", {}).get("files", ())),
        conventions=_read_json(export_dir / "conventions.json"),
        snippets=load_snippets(load_example.read_text(encoding="utf-8"), str(load_example)),
        calibration_files=tuple(
            sorted(p.relative_to(export_dir).as_posix() for p in export_dir.glob("calibration/*/*"))
        ),
        robot_files=tuple(sorted(p.relative_to(export_dir).as_posix() for p in export_dir.glob("robots/*"))),
        export_files=tuple(sorted(p.name for p in export_dir.iterdir() if p.is_file())),
        completion_floor=completion_floor,
    )


# --- numbers the card shows --------------------------------------------------------------------------------------


def combination_key(modalities: Sequence[str]) -> str:
    """The availability matrix's key of one modality combination: its names in mask order joined by ``+``."""
    return "+".join(modalities) if modalities else "none"


def availability_of(present: Mapping[str, Sequence[str]], names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Modality combinations over episodes, most common first (ties by key).

    Args:
        present: episode_id -> the modalities it recorded.
        names: The modality mask's names (fixes the order inside a combination).

    Returns:
        combination key -> ``{"modalities": [...], "episodes": n, "percent": 100 n / total}``.
    """
    order = {n: i for i, n in enumerate(names)}
    combos = Counter(tuple(sorted(set(p), key=lambda n: (order.get(n, len(order)), n))) for p in present.values())
    total = sum(combos.values())
    rows = sorted(combos.items(), key=lambda kv: (-kv[1], combination_key(kv[0])))
    return {combination_key(c): {"modalities": list(c), "episodes": n, "percent": 100.0 * n / total} for c, n in rows}


def availability(processed: Mapping[str, Path]) -> dict[str, dict[str, Any]]:
    """The modality availability matrix of processed episodes, read from their ``/modality_mask``.

    Args:
        processed: episode_id -> processed episode file.

    Returns:
        As ``availability_of``.

    Raises:
        ValueError: When the files disagree on the mask's names.
    """
    present, seen = {}, set()
    for eid, path in sorted(processed.items()):
        with h5py.File(path, "r") as f:
            names = _strings(f["modality_mask"].attrs["names"])
            mask = np.asarray(f["modality_mask"][()], dtype=bool).reshape(-1)
        seen.add(names)
        present[eid] = tuple(n for n, m in zip(names, mask, strict=True) if m)
    if len(seen) > 1:
        raise ValueError(f"processed episodes disagree on the modality mask's names: {sorted(seen)}")
    return availability_of(present, next(iter(seen), ()))


def _kept_entries(facts: CardFacts) -> list[dict[str, Any]]:
    return [e for e in facts.report_episodes if e["status"] != Status.REJECTED.value]


def check_outcomes(facts: CardFacts) -> dict[str, dict[str, Any]]:
    """Per check of severity flag, over the processed (non-rejected) episodes of the report.

    Returns:
        check name -> ``{"episodes", "measured", "flagged", "values", "thresholds"}``: episodes carrying the check,
        those with a value, those it failed, the values and the distinct thresholds.
    """
    out: dict[str, dict[str, Any]] = {}
    for e in _kept_entries(facts):
        for name, c in sorted(e["checks"].items()):
            if c.get("severity") != Severity.FLAG.value:
                continue
            o = out.setdefault(name, {"episodes": 0, "measured": 0, "flagged": 0, "values": [], "thresholds": set()})
            o["episodes"] += 1
            if c.get("value") is not None:
                o["measured"] += 1
                o["values"].append(float(c["value"]))
            o["flagged"] += not c["passed"]
            if c.get("threshold") is not None:
                o["thresholds"].add(float(c["threshold"]))
    return {k: {**v, "thresholds": sorted(v["thresholds"])} for k, v in sorted(out.items())}


def rejections(facts: CardFacts) -> dict[str, int]:
    """Rejected episodes per rejecting check (a check failed with severity reject), most first."""
    counts: Counter[str] = Counter()
    for e in facts.report_episodes:
        if e["status"] == Status.REJECTED.value:
            failed = [
                n for n, c in e["checks"].items() if not c["passed"] and c.get("severity") == Severity.REJECT.value
            ]
            counts.update(sorted(failed) or ["(no check named)"])
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def lag_values_ms(facts: CardFacts) -> dict[str, list[float]]:
    """Measured values of the lag-type checks (``LAG_CHECKS``), in ms, per check name."""
    outcomes = check_outcomes(facts)
    return {k: [v * 1000.0 for v in o["values"]] for k, o in outcomes.items() if k.split(".")[0] in LAG_CHECKS}


def lag_steps(facts: CardFacts) -> dict[str, dict[int, int]]:
    """Camera-action lag in whole control steps (the check's ``lag_steps`` metric): check -> steps -> episodes."""
    out: dict[str, Counter[int]] = {}
    for e in _kept_entries(facts):
        for name, m in sorted(e.get("consistency", {}).items()):
            if name.split(".")[0] == Check.CAMERA_ACTION_LAG.value and m.get("lag_steps") is not None:
                out.setdefault(name, Counter())[int(m["lag_steps"])] += 1
    return {k: dict(sorted(v.items())) for k, v in sorted(out.items())}


def unmeasured_reasons(facts: CardFacts, check: str) -> dict[str, int]:
    """Why a check had no value, per reason its metrics give (``reason``), over the processed episodes."""
    counts: Counter[str] = Counter()
    for e in _kept_entries(facts):
        c = e["checks"].get(check)
        if c is not None and c.get("value") is None:
            counts[str(e.get("consistency", {}).get(check, {}).get("reason") or "not given")] += 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def flag_rate_by_task(facts: CardFacts) -> dict[str, tuple[int, int]]:
    """task_id -> (flagged, processed) episodes."""
    out: dict[str, list[int]] = {}
    for e in facts.episodes:
        row = out.setdefault(e.task_id or "?", [0, 0])
        row[0] += e.status == Status.FLAGGED.value
        row[1] += 1
    return {k: (v[0], v[1]) for k, v in sorted(out.items())}


def plot_inputs(facts: CardFacts) -> dict[str, dict[str, Any]]:
    """The keyword arguments of each plot that has data (plot name as in ``PLOT_FILES``)."""
    out: dict[str, dict[str, Any]] = {}
    if facts.episodes:
        by_status: dict[str, list[int]] = {}
        for e in facts.episodes:
            by_status.setdefault(e.status, []).append(e.steps)
        out["episode_length"] = {
            "lengths": {s: by_status[s] for s in (Status.OK.value, Status.FLAGGED.value) if s in by_status},
            "control_hz": facts.episodes[0].control_hz,
        }
        out["flag_rate_per_task"] = {"counts": flag_rate_by_task(facts)}
    lags = {k: v for k, v in lag_values_ms(facts).items() if v}
    if lags:
        outcomes = check_outcomes(facts)
        limits = {k: 1000.0 * max(outcomes[k]["thresholds"]) for k in lags if outcomes[k]["thresholds"]}
        out["lag_per_check"] = {"values_ms": lags, "thresholds_ms": limits}
    keys = {k: facts.stats["keys"][k] for k in ACTION_KEYS if facts.stats and k in facts.stats.get("keys", {})}
    if keys:
        out["action_statistics"] = {"blocks": keys, "names": _channel_names(facts, keys)}
    return out


def _channel_names(facts: CardFacts, keys: Mapping[str, Any]) -> dict[str, list[str]]:
    layouts = {"action": facts.conventions.get("actions", {}).get("action", {}).get("layout")}
    names = {}
    for k, s in keys.items():
        layout = layouts.get(k)
        if layout and len(layout) == len(s["mean"]):
            names[k] = list(layout)
    return names


# --- formatting ----------------------------------------------------------------------------------------------------
