"""``review.html``: one static page of an export's flagged and rejected episodes, to decide them in a browser.

The page is self-contained (inline CSS and JS, nothing fetched) and sits in the export's root, so the preview
PNGs (``previews/<episode_id>/<check>.png``) and any plots are linked by relative path. It shows:

- a summary: episodes by status, the flag rate (flagged / not rejected, as ``flag_rate_warnings`` counts it) and
  per check with severity ``flag`` how many of the episodes it ran on it flagged;
- each flagged episode: its failing checks (value, threshold, detail), its previews, and the exact
  ``reviews.jsonl`` lines that accept or reject it (``tasks.reviews.review_line``, the same lines as
  ``review_queue.csv``), each with a copy button;
- each rejected episode: the checks that rejected it, with value and threshold, and why it cannot be accepted.

Ok episodes are not listed. Every value from the data is HTML-escaped; the output depends only on the inputs
(episodes sorted by id, checks by name), so the same build writes the same bytes.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

from tasks.atomic import write_bytes_atomic
from tasks.reviews import review_line
from tasks.vocab import Check, Severity, Status

#: Failing checks are listed in this order of severity, then by name.
_SEVERITY_ORDER = {Severity.REJECT.value: 0, Severity.FLAG.value: 1, Severity.WARN.value: 2}

_CSS = """
body { font-family: system-ui, sans-serif; margin: 0; color: #1d2430; background: #fff; }
header { background: #1f3a5f; color: #fff; padding: 16px 24px; }
header h1 { margin: 0; font-size: 22px; }
main { padding: 8px 24px 32px; }
h2 { border-bottom: 2px solid #c9d3e0; padding-bottom: 4px; }
table { border-collapse: collapse; margin: 8px 0 12px; }
th, td { border: 1px solid #c9d3e0; padding: 4px 8px; text-align: left; vertical-align: top; }
th { background: #eef2f7; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
td.detail { white-space: pre-wrap; max-width: 640px; }
article.episode { border: 1px solid #c9d3e0; border-left: 6px solid #d08c00; border-radius: 4px;
  margin: 12px 0; padding: 4px 16px 12px; }
article.episode.rejected { border-left-color: #b3261e; }
article.episode h3 { margin: 8px 0 2px; font-family: ui-monospace, monospace; }
p.file { margin: 0; color: #5a6678; font-family: ui-monospace, monospace; }
tr.severity-reject td.severity { color: #b3261e; font-weight: bold; }
tr.severity-flag td.severity { color: #9a6700; font-weight: bold; }
.previews { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0; }
figure img { display: block; max-width: 480px; border: 1px solid #c9d3e0; }
figure.missing img { display: none; }
figure .missing-note { display: none; color: #b3261e; }
figure.missing .missing-note { display: block; }
figcaption { font-family: ui-monospace, monospace; font-size: 12px; }
.decision { display: flex; align-items: center; gap: 8px; margin: 4px 0; }
.decision .label { width: 56px; font-weight: bold; }
code.review-line { background: #f4f6f9; border: 1px solid #c9d3e0; padding: 3px 6px; font-size: 13px; }
button.copy { cursor: pointer; }
p.review-state { font-weight: bold; }
p.cannot-accept { color: #b3261e; font-weight: bold; }
"""

# Copies a review line: the async clipboard API where the browser allows it, else a selection and execCommand.
_JS = """
(function () {
  function mark(fig) { fig.classList.add("missing"); }
  document.querySelectorAll("figure.preview img").forEach(function (img) {
    img.addEventListener("error", function () { mark(img.closest("figure")); });
    if (img.complete && img.naturalWidth === 0) { mark(img.closest("figure")); }
  });
  function shown(button, ok) {
    button.textContent = ok ? "Copied" : "Selected: press Ctrl+C";
    setTimeout(function () { button.textContent = "Copy"; }, 2000);
  }
  function bySelection(button, el) {
    var range = document.createRange();
    range.selectNodeContents(el);
    var sel = window.getSelection();
    sel.removeAllRanges();
    sel.addRange(range);
    var ok = false;
    try { ok = document.execCommand("copy"); } catch (e) { ok = false; }
    shown(button, ok);
  }
  document.addEventListener("click", function (ev) {
    var button = ev.target.closest("button.copy");
    if (!button) { return; }
    var el = document.getElementById(button.getAttribute("data-target"));
    if (!el) { return; }
    if (navigator.clipboard && window.isSecureContext) {
      navigator.clipboard.writeText(el.textContent).then(
        function () { shown(button, true); }, function () { bySelection(button, el); });
    } else {
      bySelection(button, el);
    }
  });
})();
"""


def _e(value: Any) -> str:
    """HTML-escape any value (quotes too, so it is safe in attributes)."""
    return html.escape(str(value), quote=True)


def _href(path: str) -> str:
    """A relative path as an escaped URL: percent-encoded, so a ``scheme:`` can never make it absolute."""
    return _e(quote(path, safe="/"))


def format_value(value: Any) -> str:
    """A check's value or threshold as shown on the page: floats to 6 significant digits, None as a dash.

    Args:
        value: A ``value`` or ``threshold`` of a report check (a number, None, or anything JSON).

    Returns:
        The text shown (not yet escaped).
    """
    if value is None:
        return "\u2014"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, str):
        return value
    return json.dumps(value, sort_keys=True, ensure_ascii=False)


def failing_checks(episode: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """The episode's failed checks, rejecting ones first, then flagging, then warnings; by name within each.

    Args:
        episode: An episode entry of report.json.

    Returns:
        ``(check name, check entry)`` pairs.
    """
    failed = [(name, c) for name, c in episode.get("checks", {}).items() if not c.get("passed", True)]
    return sorted(failed, key=lambda nc: (_SEVERITY_ORDER.get(nc[1].get("severity", ""), 3), nc[0]))


def flag_rates(episodes: Sequence[Mapping[str, Any]]) -> dict[str, tuple[int, int]]:
    """Per check of severity ``flag``: how many not-rejected episodes it flagged, of those it ran on.

    Args:
        episodes: Episode entries of report.json.

    Returns:
        ``{check name: (flagged, checked)}``, sorted by name.
    """
    counts: dict[str, list[int]] = {}
    for ep in episodes:
        if ep["status"] == Status.REJECTED.value:
            continue
        for name, c in ep.get("checks", {}).items():
            if c.get("severity") != Severity.FLAG.value:
                continue
            n = counts.setdefault(name, [0, 0])
            n[1] += 1
            n[0] += 0 if c.get("passed", True) else 1
    return {name: (n[0], n[1]) for name, n in sorted(counts.items())}


def _rate(part: int, whole: int) -> str:
    return f"{part / whole:.1%}" if whole else "\u2014"


def _sort_key(ep: Mapping[str, Any]) -> tuple[str, str]:
    return (str(ep.get("episode_id", "")), str(ep.get("file", "")))


def _review_rejected(ep: Mapping[str, Any]) -> bool:
    c = ep.get("checks", {}).get(Check.REVIEW.value)
    return c is not None and not c.get("passed", True)


def _summary(episodes: Sequence[Mapping[str, Any]], plots: Sequence[tuple[str, str]]) -> list[str]:
    by_status = {s.value: sum(ep["status"] == s.value for ep in episodes) for s in Status}
    accepted = sum(
        ep["status"] == Status.FLAGGED.value and ep.get("review", {}).get("decision") == "accept" for ep in episodes
    )
    by_review = sum(ep["status"] == Status.REJECTED.value and _review_rejected(ep) for ep in episodes)
    checked = len(episodes) - by_status[Status.REJECTED.value]
    out = [
        '<section id="summary">',
        "<h2>Summary</h2>",
        '<table class="counts"><tr><th>status</th><th>episodes</th></tr>',
    ]
    for s in Status:
        out.append(f'<tr data-status="{s.value}"><td>{s.value}</td><td class="num">{by_status[s.value]}</td></tr>')
    out += [
        f'<tr data-status="total"><td>total</td><td class="num">{len(episodes)}</td></tr>',
        "</table>",
        f'<p class="flag-rate">Flag rate: {_rate(by_status[Status.FLAGGED.value], checked)} '
        f"({by_status[Status.FLAGGED.value]} flagged of {checked} not rejected). "
        f"Accepted by review (exported): {accepted}. Rejected by review: {by_review}.</p>",
    ]
    rates = flag_rates(episodes)
    if rates:
        out.append('<table class="flag-rates"><tr><th>check</th><th>flagged</th><th>checked</th><th>rate</th></tr>')
        for name, (flagged, n) in rates.items():
            out.append(
                f'<tr data-check="{_e(name)}"><td>{_e(name)}</td><td class="num">{flagged}</td>'
                f'<td class="num">{n}</td><td class="num">{_rate(flagged, n)}</td></tr>'
            )
        out.append("</table>")
    if plots:
        out.append('<h3>Plots</h3><ul class="plots">')
        out += [f'<li><a href="{_href(path)}">{_e(label)}</a></li>' for label, path in plots]
        out.append("</ul>")
    out.append("</section>")
    return out


def _checks_table(ep: Mapping[str, Any]) -> list[str]:
    failed = failing_checks(ep)
    if not failed:
        return ['<p class="no-checks">No failed check recorded.</p>']
    out = [
        '<table class="checks"><tr><th>check</th><th>severity</th><th>value</th><th>threshold</th><th>detail</th></tr>'
    ]
    for name, c in failed:
        sev = str(c.get("severity", ""))
        out.append(
            f'<tr class="check severity-{_e(sev)}" data-check="{_e(name)}"><td class="name">{_e(name)}</td>'
            f'<td class="severity">{_e(sev)}</td><td class="num value">{_e(format_value(c.get("value")))}</td>'
            f'<td class="num threshold">{_e(format_value(c.get("threshold")))}</td>'
            f'<td class="detail">{_e(c.get("detail", ""))}</td></tr>'
        )
    out.append("</table>")
    return out


def _previews(eid: str, previews: Mapping[str, Mapping[str, str]]) -> list[str]:
    mine = previews.get(eid, {})
    if not mine:
        return []
    out = ['<div class="previews">']
    for check, path in sorted(mine.items()):
        out.append(
            f'<figure class="preview" data-check="{_e(check)}"><img src="{_href(path)}" alt="preview of {_e(check)}">'
            f'<span class="missing-note">preview not found: {_e(path)}</span>'
            f"<figcaption>{_e(check)}</figcaption></figure>"
        )
    out.append("</div>")
    return out


def _decision_lines(eid: str, n: int) -> list[str]:
    out = ['<div class="decisions">']
    for decision in ("accept", "reject"):
        line_id = f"line-{n}-{decision}"
        out.append(
            f'<div class="decision" data-decision="{decision}"><span class="label">{decision}</span>'
            f'<code class="review-line" id="{line_id}">{_e(review_line(eid, decision))}</code>'
            f'<button type="button" class="copy" data-target="{line_id}">Copy</button></div>'
        )
    out.append("</div>")
    return out


def _episode(ep: Mapping[str, Any], n: int, previews: Mapping[str, Mapping[str, str]]) -> list[str]:
    eid = str(ep.get("episode_id", ""))
    status = str(ep["status"])
    out = [
        f'<article class="episode {_e(status)}" id="ep-{n}" data-episode-id="{_e(eid)}" data-status="{_e(status)}">',
        f"<h3>{_e(eid)}</h3>",
        f'<p class="file">{_e(ep.get("file", ""))}</p>',
    ]
    review = ep.get("review") or {}
    if status == Status.REJECTED.value:
        rejecting = [
            name
            for name, c in failing_checks(ep)
            if c.get("severity") == Severity.REJECT.value and name != Check.REVIEW.value
        ]
        if rejecting:
            out.append(
                f'<p class="cannot-accept">Rejected by {_e(", ".join(rejecting))}: a hard check, so it cannot be '
                "accepted by review. Fix the recording or its calibration and rebuild.</p>"
            )
        else:
            out.append(
                f'<p class="cannot-accept">Rejected by review ({_e(review.get("reviewer", "") or "?")}: '
                f"{_e(review.get('note', ''))}): it is not exported; the decision is the last line for "
                f"{_e(eid)} in reviews.jsonl.</p>"
            )
    elif review.get("decision") == "accept":
        out.append(
            f'<p class="review-state">Accepted by {_e(review.get("reviewer", "") or "?")}: '
            f"{_e(review.get('note', ''))} (exported in this build; a later reject line overrides it).</p>"
        )
    out += _checks_table(ep)
    out += _previews(eid, previews)
    if status == Status.FLAGGED.value:
        out += _decision_lines(eid, n)
    out.append("</article>")
    return out


def review_html(
    episodes: Sequence[Mapping[str, Any]],
    *,
    dataset: str,
    version: str,
    previews: Mapping[str, Mapping[str, str]],
    plots: Sequence[tuple[str, str]] = (),
) -> str:
    """The review page of one export.

    Args:
        episodes: Episode entries of report.json (``build_report(...)["episodes"]``); ok ones are counted, not listed.
        dataset: Dataset name.
        version: Export version.
        previews: Per episode id, check name to the preview's path relative to the page (what ``_copy_previews``
            returns: ``previews/<episode_id>/<check>.png``).
        plots: ``(label, path relative to the page)`` of plots to link from the summary.

    Returns:
        The whole HTML document.
    """
    flagged = sorted((ep for ep in episodes if ep["status"] == Status.FLAGGED.value), key=_sort_key)
    rejected = sorted((ep for ep in episodes if ep["status"] == Status.REJECTED.value), key=_sort_key)
    title = f"Review: {dataset} {version}"
    out = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        '<head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        f"<header><h1>{_e(title)}</h1></header>",
        "<main>",
        *_summary(episodes, plots),
        f'<section id="flagged"><h2>Flagged ({len(flagged)}): not exported until accepted</h2>',
        '<p class="how">To decide an episode, append its accept or reject line to '
        "<code>&lt;raw_root&gt;/reviews.jsonl</code> (put your name in <code>reviewer</code> and why in "
        "<code>note</code>). Decisions apply on the next build; the last line per episode wins.</p>",
    ]
    if not flagged:
        out.append('<p class="none">No flagged episodes.</p>')
    for n, ep in enumerate(flagged):
        out += _episode(ep, n, previews)
    out += ["</section>", f'<section id="rejected"><h2>Rejected ({len(rejected)}): never exported</h2>']
    if not rejected:
        out.append('<p class="none">No rejected episodes.</p>')
    for n, ep in enumerate(rejected, start=len(flagged)):
        out += _episode(ep, n, previews)
    out += ["</section>", "</main>", f"<script>{_JS}</script>", "</body>", "</html>", ""]
    return "\n".join(out)


def write_review_page(
    path: Path,
    episodes: Sequence[Mapping[str, Any]],
    *,
    dataset: str,
    version: str,
    previews: Mapping[str, Mapping[str, str]],
    plots: Sequence[tuple[str, str]] = (),
) -> None:
    """Write :func:`review_html` to ``path`` atomically (UTF-8); arguments as there.

    Args:
        path: Where the page goes (the export's ``review.html``, so relative paths resolve).
        episodes: Episode entries of report.json.
        dataset: Dataset name.
        version: Export version.
        previews: Per episode id, check name to the preview's path relative to ``path``'s folder.
        plots: ``(label, relative path)`` of plots to link.
    """
    page = review_html(episodes, dataset=dataset, version=version, previews=previews, plots=plots)
    write_bytes_atomic(path, page.encode("utf-8"))
