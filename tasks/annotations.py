"""Reading the language annotation files of the raw root (contract 1.3), line by line.

``annotations/narrations/<episode_id>.jsonl`` (Tier 2) and ``annotations/captions/<episode_id>.jsonl``
(Tier 3) are JSON lines with times in seconds from the episode's ``recorded_at``. A line that is
not UTF-8, not JSON, or lacks a key, or has a value of the wrong type, is skipped and reported with
its file and line number and what to fix; the others are kept (the language stage puts the reports
in the episode's warnings in report.json; the episode keeps its status). A missing file is no
annotation, not an error. Lines are split at line feeds only, as JSON lines are, so a U+2028 inside a
string stays in its line.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Narration:
    """One annotator's segment: what the robot does between two times."""

    annotator_id: str
    start_s: float
    end_s: float
    text: str
    line: int  # 1-based line in its file


@dataclass(frozen=True)
class Caption:
    """One captioning model's description of a keyframe."""

    model: str
    t_s: float
    text: str
    confidence: float | None
    line: int


@dataclass(frozen=True)
class AnnotationFile:
    """What one annotation file held: the usable records and what was wrong with the others."""

    path: str | None  # None when the file does not exist
    records: tuple[Narration, ...] | tuple[Caption, ...]
    problems: tuple[str, ...]


def narrations_path(raw_root: Path, episode_id: str) -> Path:
    """``<raw_root>/annotations/narrations/<episode_id>.jsonl``."""
    return raw_root / "annotations" / "narrations" / f"{episode_id}.jsonl"


def captions_path(raw_root: Path, episode_id: str) -> Path:
    """``<raw_root>/annotations/captions/<episode_id>.jsonl``."""
    return raw_root / "annotations" / "captions" / f"{episode_id}.jsonl"


def _number(obj: dict[str, Any], key: str) -> float:
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise TypeError(f"'{key}' must be a finite number of seconds, got {v!r}")
    return float(v)


def _text(obj: dict[str, Any], key: str) -> str:
    v = obj[key]
    if not isinstance(v, str):
        raise TypeError(f"'{key}' must be a string, got {v!r}")
    return v


def _narration(obj: dict[str, Any], line: int) -> Narration:
    start, end = _number(obj, "start_s"), _number(obj, "end_s")
    return Narration(_text(obj, "annotator_id"), start, end, _text(obj, "text"), line)


def _caption(obj: dict[str, Any], line: int) -> Caption:
    conf = obj.get("confidence")
    if conf is not None and (isinstance(conf, bool) or not isinstance(conf, int | float) or not 0 <= conf <= 1):
        raise TypeError(f"'confidence' must be a number in [0, 1] when given, got {conf!r}")
    return Caption(_text(obj, "model"), _number(obj, "t_s"), _text(obj, "text"), conf, line)


def _read(path: Path, parse: Any, example: str, name: str | None) -> AnnotationFile:
    if not path.is_file():
        return AnnotationFile(None, (), ())
    shown = name or str(path)
    records: list[Any] = []
    problems: list[str] = []
    try:
        data = path.read_bytes()
    except OSError as exc:
        return AnnotationFile(str(path), (), (f"{shown}: cannot read ({exc.strerror}); check its permissions",))
    for i, raw in enumerate(data.split(b"\n"), start=1):
        try:
            text = raw.decode("utf-8-sig" if i == 1 else "utf-8")
        except UnicodeDecodeError as exc:
            problems.append(f"{shown}:{i}: not UTF-8 ({exc.reason} at byte {exc.start}); rewrite the line as UTF-8")
            continue
        if not text.strip():
            continue
        try:
            obj = json.loads(text)
            if not isinstance(obj, dict):
                raise TypeError("a line must be a JSON object")
            records.append(parse(obj, i))
        except json.JSONDecodeError as exc:
            problems.append(f"{shown}:{i}: not JSON ({exc.msg}); fix or delete the line")
        except RecursionError:
            problems.append(f"{shown}:{i}: not JSON (nested too deeply); fix or delete the line")
        except KeyError as exc:
            problems.append(f"{shown}:{i}: missing key {exc}; a line looks like {example}")
        except TypeError as exc:
            problems.append(f"{shown}:{i}: {exc}")
    return AnnotationFile(str(path), tuple(records), tuple(problems))


def read_narrations(path: Path, name: str | None = None) -> AnnotationFile:
    """Tier 2 segments of one episode (records are ``Narration``); ``name`` is the file in messages (default: path)."""
    example = '{"annotator_id": "ann-1", "start_s": 0.0, "end_s": 1.2, "text": "reach toward the red cup"}'
    return _read(path, _narration, example, name)


def read_captions(path: Path, name: str | None = None) -> AnnotationFile:
    """Tier 3 keyframe captions of one episode (records are ``Caption``); ``name`` as for narrations."""
    example = '{"model": "vlm-1", "t_s": 3.0, "text": "the arm lifts the cup", "confidence": 0.8}'
    return _read(path, _caption, example, name)
