"""What a person watching a build sees: a progress bar per stage in the terminal, Prefect artifacts in the UI.

The terminal bars (rich) appear only when the CLI asks for them (``databuild build`` on a terminal);
the Prefect artifacts are published on every run: a progress artifact while the episodes are
processed, a table of episode outcomes and a markdown summary when the build ends.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

Record = dict[str, Any]
ARTIFACT_EVERY_S = 2.0
ARTIFACT_PREFIX = "databuild"


def _key(name: str) -> str:
    """An artifact key (Prefect allows lowercase letters, digits and dashes)."""
    return "".join(c if c.isalnum() else "-" for c in f"{ARTIFACT_PREFIX}-{name}".lower())


class EpisodeProgress:
    """Counts episodes through the per-episode stages; drives the terminal bars and the Prefect artifact.

    The artifact is updated at most every ``ARTIFACT_EVERY_S`` seconds, and at the end: one API
    round trip per batch cost a cached rebuild ~25 ms per episode.
    """

    def __init__(self, stages: Sequence[str], total: int, *, terminal: bool) -> None:
        self.stages, self.total, self.done = tuple(stages), total, 0
        self._sent = time.monotonic()
        self.counts = {s: {"computed": 0, "cached": 0} for s in self.stages}
        self._artifact = create_progress_artifact(
            progress=0.0, key=_key("episodes"), description=f"episodes through every per-episode stage, of {total}"
        )
        self._bars: Any = None
        self._ids: dict[str, Any] = {}
        if terminal and total:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bars = Progress(
                TextColumn("{task.description:<12}"),
                TextColumn("{task.fields[computed]:>5} computed {task.fields[cached]:>5} cached"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                transient=False,
            )
            self._ids = {s: self._bars.add_task(s, total=total, computed=0, cached=0) for s in self.stages}

    def __enter__(self) -> EpisodeProgress:
        if self._bars is not None:
            self._bars.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bars is not None:
            self._bars.stop()

    def finished(self, records: Sequence[Record]) -> None:
        """A batch of episodes came back: every stage's bar advances by it, with its computed/cached counts."""
        self.done += len(records)
        for r in records:
            for s, entry in r.get("stages", {}).items():
                if s in self.counts:
                    self.counts[s]["cached" if entry.get("cached") else "computed"] += 1
        if self._bars is not None:
            for s in self.stages:  # an episode rejected earlier never reaches the later stages: nothing left to do
                c = self.counts[s]
                self._bars.update(self._ids[s], advance=len(records), computed=c["computed"], cached=c["cached"])
        now = time.monotonic()
        if self.done >= self.total or now - self._sent >= ARTIFACT_EVERY_S:  # each update is an API call
            update_progress_artifact(self._artifact, 100.0 * self.done / max(self.total, 1))
            self._sent = now


def publish_outcomes(report: Record, card_summary: str | None) -> None:
    """The episode-outcome table and the build's markdown summary as Prefect artifacts."""
    rows = [
        {
            "episode_id": e.get("episode_id") or e.get("file"),
            "status": e["status"],
            "split": e.get("split"),
            "reasons": "; ".join(e.get("reasons", []))[:500],
        }
        for e in report["episodes"]
    ]
    create_table_artifact(
        table=rows, key=_key("episode-outcomes"), description=f"{report['dataset']} {report['version']}"
    )
    lines = [f"# {report['dataset']} {report['version']}", "", _counts_line(report), ""]
    if card_summary:
        lines += [card_summary, ""]
    lines += [f"- {n}" for n in report.get("notes", [])[:20]]
    create_markdown_artifact(markdown="\n".join(lines), key=_key("summary"), description="the build's summary")


def _counts_line(report: Record) -> str:
    s = report.get("summary", {})
    return ", ".join(f"{k}: {v}" for k, v in s.items() if k != "wall_seconds")
