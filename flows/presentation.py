"""What a person reads and looks at in an export: preview sheets of flagged episodes, the card, the review page.

The card and the page read the report, so they are written once it is assembled, before it is
written. The preview sheets and the card's plots do not depend on the verify loaders' verdict:
:class:`EarlyDrawing` draws them on a background thread while the loaders run (this process only
waits for them then), from a draft of the report. The contact sheet of each flagged episode is
cached on its processed episode's key, so a rebuild that changes nothing renders nothing; the
card, its plots and the page are rewritten every build (they read the whole dataset).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flows.cache import run_cached, stage_key
from flows.context import BuildContext
from tasks import card_facts, dataset_card, episode_view, render, review_page
from tasks.vocab import Stage, Status

SHEET = "sheet.png"
#: Bumped when the preview sheet's drawing changes.
PREVIEW_VERSION = 1


def preview_sheets(records: list[dict[str, Any]], ctx: BuildContext, staging: Path) -> dict[str, Any]:
    """A contact sheet (every camera over the episode, traces, events) per flagged episode, into ``previews/<id>/``.

    Returns:
        computed/cached counts, seconds and ``paths``: episode id -> export-relative sheet path.
    """
    t0 = time.perf_counter()
    out: dict[str, Any] = {"computed": 0, "cached": 0, "paths": {}}
    for r in records:
        if r["status"] != Status.FLAGGED.value or not r.get("paths", {}).get("processed"):
            continue
        processed = Path(r["paths"]["processed"])
        key = stage_key(Stage.PREVIEW.value, PREVIEW_VERSION, {}, {"process": r["stages"]["process"]["key"]})

        def compute(d: Path, processed: Path = processed) -> tuple[dict[str, str], dict[str, Any]]:
            view = episode_view.read_episode(processed, calib_root=ctx.calib_root)
            info = render.contact_sheet(view, d / SHEET)
            return {"sheet": SHEET}, {"width": info["width"], "height": info["height"], "notes": list(view.notes)}

        _, cached = run_cached(ctx.cache, Stage.PREVIEW.value, key, compute)
        out["cached" if cached else "computed"] += 1
        rel = Path("previews") / r["episode_id"] / SHEET
        (staging / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ctx.cache.dir(Stage.PREVIEW.value, key) / SHEET, staging / rel)
        out["paths"][r["episode_id"]] = rel.as_posix()
    out["seconds"] = round(time.perf_counter() - t0, 4)
    return out


def processed_files(records: list[dict[str, Any]]) -> dict[str, Path]:
    """The processed file of every non-rejected episode that has one, by episode id (what the card reads)."""
    return {
        r["episode_id"]: Path(r["paths"]["processed"])
        for r in records
        if r["status"] != Status.REJECTED.value and r.get("paths", {}).get("processed")
    }


@dataclass(frozen=True)
class Drawn:
    """What :class:`EarlyDrawing` drew: :func:`preview_sheets`' result, the plots' inputs, the episodes' card facts."""

    sheets: dict[str, Any]
    plot_inputs: dict[str, Any]
    episodes: dict[str, card_facts.EpisodeFacts]  # by episode id: the card does not read their files again


class EarlyDrawing:
    """The preview sheets and the card's plots, drawn on one background thread while the verify loaders run.

    ``draft``: the report as it stands before verification (its episodes, summary, language and
    stats: what the plots are drawn from). The card is written after verification from the final
    report; :func:`card_and_review_page` draws the plots again if its facts give other plot data.
    Matplotlib and OpenCV are used on this one thread only while it runs.
    """

    def __init__(self, draft: dict[str, Any], records: list[dict[str, Any]], ctx: BuildContext, staging: Path) -> None:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="card-drawing")
        self._job = self._pool.submit(self._draw, draft, records, ctx, staging)

    @staticmethod
    def _draw(draft: dict[str, Any], records: list[dict[str, Any]], ctx: BuildContext, staging: Path) -> Drawn:
        sheets = preview_sheets(records, ctx, staging)
        facts = card_facts.card_facts(draft, processed_files(records), staging)
        inputs = card_facts.plot_inputs(facts)
        dataset_card.draw_plots(inputs, staging)
        return Drawn(sheets, inputs, {e.episode_id: e for e in facts.episodes})

    def result(self) -> Drawn:
        """Wait for the drawing; re-raises its error."""
        try:
            return self._job.result()
        finally:
            self._pool.shutdown()

    def cancel(self) -> None:
        """Wait for the drawing to end, its result or error dropped (the staged version is being discarded)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


def _same_plot_data(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Equal plot inputs (NaN equal to NaN: both spelled the same in JSON)."""
    return json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def card_and_review_page(
    report: dict[str, Any],
    records: list[dict[str, Any]],
    staging: Path,
    previews: dict[str, dict[str, str]],
    drawn: Drawn | None = None,
) -> dict[str, Any]:
    """``dataset_card.md`` + ``plots/*.png`` and ``review.html`` into the staged export.

    ``drawn``: what :class:`EarlyDrawing` drew; the plots are drawn (again) unless the report's
    facts give the same plot inputs, and the episodes' facts it gathered are not read again.

    Returns:
        The files written (export-relative).
    """
    read = drawn.episodes if drawn is not None else None
    facts = card_facts.card_facts(report, processed_files(records), staging, read=read)
    early = drawn is not None and _same_plot_data(drawn.plot_inputs, card_facts.plot_inputs(facts))
    if drawn is not None and not early:  # drawn from other data: none of those plots stays
        for rel in card_facts.PLOT_FILES.values():
            (staging / rel).unlink(missing_ok=True)
    card = dataset_card.write_card(facts, staging, plots_drawn=early)
    plots = [(name.replace("_", " "), rel) for name, rel in card_facts.PLOT_FILES.items() if (staging / rel).is_file()]
    review_page.write_review_page(
        staging / "review.html",
        report["episodes"],
        dataset=report["dataset"],
        version=report["version"],
        previews=previews,
        plots=plots,
    )
    return {"files": [card.name, "review.html", *(rel for _, rel in plots)]}


def card_summary(export_dir: Path) -> str | None:
    """The card's opening: its title and first section (what the dataset is), or None without a card."""
    path = export_dir / card_facts.CARD_FILE
    if not path.is_file():
        return None
    return "\n## ".join(path.read_text().split("\n## ", 2)[:2]).strip()
