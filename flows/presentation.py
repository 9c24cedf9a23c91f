"""What a person reads and looks at in an export: preview sheets of flagged episodes, the card, the review page.

Runs after the report is assembled (the card and the page read it) and before it is written. The
contact sheet of each flagged episode is cached on its processed episode's key, so a rebuild that
changes nothing renders nothing; the card, its plots and the page are rewritten every build (they
read the whole dataset, and cost milliseconds).
"""

from __future__ import annotations

import shutil
import time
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


def card_and_review_page(
    report: dict[str, Any],
    records: list[dict[str, Any]],
    staging: Path,
    previews: dict[str, dict[str, str]],
) -> dict[str, Any]:
    """``dataset_card.md`` + ``plots/*.png`` and ``review.html`` into the staged export.

    Returns:
        The files written (export-relative).
    """
    processed = {
        r["episode_id"]: Path(r["paths"]["processed"])
        for r in records
        if r["status"] != Status.REJECTED.value and r.get("paths", {}).get("processed")
    }
    facts = card_facts.card_facts(report, processed, staging)
    card = dataset_card.write_card(facts, staging)
    plots = [
        (name.replace("_", " "), rel) for name, rel in card_facts.PLOT_FILES.items() if (staging / rel).is_file()
    ]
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
