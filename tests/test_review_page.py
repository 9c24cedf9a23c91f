"""review.html: built from report episode entries, rendered in headless Chromium (DOM and screenshot)."""

from __future__ import annotations

import random
import shutil
import subprocess
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from tasks.review_page import flag_rates, format_value, review_html, write_review_page
from tasks.reviews import parse_reviews, review_line

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
WINDOW = (1280, 2000)
PREVIEW_RGB = (230, 0, 230)  # a colour the page's own CSS never uses, so the screenshot shows the image loaded

# A detail with HTML special characters: escaped, shown verbatim, never executed or parsed as markup.
HOSTILE = 'marker <b>hidden</b> & "occluded" <script>document.body.setAttribute("data-pwned", "1")</script>'

FLAGGED = ("sess01.ep0003", "sess01.ep0007", "sess02.ep0001")
REJECTED = ("sess02.ep0004", "sess02.ep0005")
OK = ("sess01.ep0001", "sess01.ep0002", "sess02.ep0002")
PREVIEW = "previews/sess01.ep0003/ee_projection.rgb_primary.png"
MISSING_PREVIEW = "previews/sess01.ep0007/force_contact_lag.png"  # in the mapping, never written


def _check(value, threshold, *, passed=True, severity="flag", detail="within limits") -> dict:
    return {"passed": passed, "value": value, "threshold": threshold, "severity": severity, "detail": detail}


def _checks(**failing: dict) -> dict[str, dict]:
    """A full set of validation and consistency checks, all passing unless overridden."""
    checks = {
        "readable": _check(None, None, severity="reject", detail="readable raw-episode/1"),
        "sample_count": _check(0.0021, 0.05, severity="reject"),
        "black_frames": _check(0, 5, severity="reject"),
        "causality": _check(4.2, 50.0),
        "ee_projection.rgb_primary": _check(1.83452, 3.62039),
        "joint_offset.rgb_primary": _check(0.000812, 0.0014),
        "depth_fk.depth_primary": _check(0.0061, 0.02),
        "force_contact_lag": _check(-0.0042, 0.03),
        "camera_action_lag.rgb_primary": _check(0.0113, 0.05),
    }
    return {**checks, **failing}


def _episode(eid: str, status: str, checks: dict, **extra) -> dict:
    session = eid.split(".")[0]
    return {
        "episode_id": eid,
        "file": f"{session}/{eid}.h5",
        "status": status,
        "split": "train" if status == "ok" else None,
        "checks": checks,
        "reasons": [f"{n}: {c['detail']}" for n, c in checks.items() if not c["passed"]],
        "warnings": [],
        "stages": {"ingest": {"key": "ab12", "cached": False, "seconds": 0.12}},
        **extra,
    }


def _episodes() -> list[dict]:
    return [
        _episode("sess01.ep0001", "ok", _checks()),
        _episode("sess01.ep0002", "ok", _checks()),
        _episode("sess02.ep0002", "ok", _checks(causality=_check(31.0, 50.0, detail="latency high but allowed"))),
        _episode(
            "sess01.ep0003",
            "flagged",
            _checks(
                **{
                    "ee_projection.rgb_primary": _check(
                        7.4213, 3.62039, passed=False, detail="median 7.42 px; limit 3.62 px = 1% of the diagonal"
                    )
                }
            ),
        ),
        _episode(
            "sess01.ep0007",
            "flagged",
            _checks(
                **{
                    "ee_projection.rgb_primary": _check(4.0172, 3.62039, passed=False, detail=HOSTILE),
                    "force_contact_lag": _check(0.0612, 0.03, passed=False, detail="force onset 61.2 ms late"),
                    "camera_action_lag.rgb_primary": _check(
                        -0.0813, 0.05, passed=False, detail="camera leads the command by 81 ms"
                    ),
                }
            ),
        ),
        _episode(
            "sess02.ep0001",
            "flagged",
            _checks(**{"depth_fk.depth_primary": _check(0.0347, 0.02, passed=False, detail="median 3.47 cm")}),
            review={"decision": "accept", "reviewer": "ana", "note": "depth bias known, within task tolerance"},
        ),
        _episode(
            "sess02.ep0004",
            "rejected",
            {
                "readable": _check(None, None, severity="reject", detail="readable raw-episode/1"),
                "black_frames": _check(
                    14, 5, passed=False, severity="reject", detail="rgb_primary: 14 black frames in a row"
                ),
            },
        ),
        _episode(
            "sess02.ep0005",
            "rejected",
            _checks(
                **{
                    "joint_offset.rgb_primary": _check(0.0031, 0.0014, passed=False, detail="joint 4 offset 0.02 rad"),
                    "review": _check(
                        None, None, passed=False, severity="reject", detail="rejected by reviewer bo: marker occluded"
                    ),
                }
            ),
            review={"decision": "reject", "reviewer": "bo", "note": "marker occluded"},
        ),
    ]


# every failing check the page must list per episode: (check, severity, value, threshold) as shown
EXPECTED_ROWS = {
    "sess01.ep0003": [("ee_projection.rgb_primary", "flag", "7.4213", "3.62039")],
    "sess01.ep0007": [
        ("camera_action_lag.rgb_primary", "flag", "-0.0813", "0.05"),
        ("ee_projection.rgb_primary", "flag", "4.0172", "3.62039"),
        ("force_contact_lag", "flag", "0.0612", "0.03"),
    ],
    "sess02.ep0001": [("depth_fk.depth_primary", "flag", "0.0347", "0.02")],
    "sess02.ep0004": [("black_frames", "reject", "14", "5")],
    "sess02.ep0005": [
        ("review", "reject", "\u2014", "\u2014"),
        ("joint_offset.rgb_primary", "flag", "0.0031", "0.0014"),
    ],
}
PREVIEWS = {
    "sess01.ep0003": {"ee_projection.rgb_primary": PREVIEW},
    "sess01.ep0007": {"force_contact_lag": MISSING_PREVIEW},
}
PLOTS = (("flag rate per check", "plots/flag_rates.png"),)


# --- a small DOM of Chromium's serialized output ------------------------------------------------------------


@dataclass
class Node:
    tag: str
    attrs: dict[str, str]
    children: list[Node | str] = field(default_factory=list)

    def text(self) -> str:
        return "".join(c if isinstance(c, str) else c.text() for c in self.children)

    def find_all(self, tag: str | None = None, cls: str | None = None) -> list[Node]:
        out = []
        for c in self.children:
            if isinstance(c, Node):
                if (tag is None or c.tag == tag) and (cls is None or cls in c.attrs.get("class", "").split()):
                    out.append(c)
                out += c.find_all(tag, cls)
        return out


_VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


class _TreeBuilder(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.root = Node("#document", {})
        self.stack = [self.root]

    def handle_starttag(self, tag, attrs):
        node = Node(tag, {k: v or "" for k, v in attrs})
        self.stack[-1].children.append(node)
        if tag not in _VOID:
            self.stack.append(node)

    def handle_endtag(self, tag):
        if tag in _VOID:
            return
        while len(self.stack) > 1:
            if self.stack.pop().tag == tag:
                break

    def handle_data(self, data):
        self.stack[-1].children.append(data)


def parse_dom(text: str) -> Node:
    builder = _TreeBuilder()
    builder.feed(text)
    builder.close()
    return builder.root


# --- headless Chromium ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chromium() -> Path:
    path = CHROMIUM if CHROMIUM.exists() else Path(shutil.which("chromium") or CHROMIUM)
    if not path.exists():
        pytest.skip(
            f"headless Chromium not found at {CHROMIUM}: install Debian's package with "
            "`apt-get install chromium` (or `make browser-deps`) to run the review page's browser tests"
        )
    return path


def _run_chromium(binary: Path, *args: str) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory(prefix="review-page-chromium-") as profile:
        cmd = [str(binary), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
        except subprocess.TimeoutExpired:
            pytest.fail(f"headless Chromium did not finish in 60 s: {' '.join(cmd)}")
    assert proc.returncode == 0, f"chromium exited {proc.returncode}: {proc.stderr[-2000:]}"
    return proc


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    """The export folder's review.html with one preview PNG written beside it (one left missing on purpose)."""
    import imageio.v3 as iio

    root = tmp_path_factory.mktemp("export")
    img = np.zeros((120, 160, 3), np.uint8)
    img[:] = PREVIEW_RGB
    img[56:64, 40:120] = (0, 160, 0)  # the detected marker's cross
    (root / PREVIEW).parent.mkdir(parents=True)
    iio.imwrite(root / PREVIEW, img)
    path = root / "review.html"
    write_review_page(path, _episodes(), dataset="pick_place", version="v3", previews=PREVIEWS, plots=PLOTS)
    return path


@pytest.fixture(scope="module")
def dom(chromium, page) -> Node:
    proc = _run_chromium(chromium, "--dump-dom", page.as_uri())
    assert "<article" in proc.stdout, proc.stdout[:500]
    return parse_dom(proc.stdout)


def _articles(dom: Node) -> dict[str, Node]:
    return {a.attrs["data-episode-id"]: a for a in dom.find_all("article", "episode")}


def test_dom_lists_every_flagged_and_rejected_episode_and_no_ok_one(dom):
    arts = _articles(dom)
    assert list(arts) == [*FLAGGED, *REJECTED]  # flagged first, each section by id
    assert {eid: a.attrs["data-status"] for eid, a in arts.items()} == {
        **dict.fromkeys(FLAGGED, "flagged"),
        **dict.fromkeys(REJECTED, "rejected"),
    }
    body = dom.find_all("body")[0].text()
    for eid in OK:
        assert eid not in body


def test_dom_shows_each_failing_check_with_value_threshold_and_detail(dom):
    arts = _articles(dom)
    for eid, expected in EXPECTED_ROWS.items():
        rows = [
            (
                r.attrs["data-check"],
                r.find_all("td", "severity")[0].text(),
                r.find_all("td", "value")[0].text(),
                r.find_all("td", "threshold")[0].text(),
            )
            for r in arts[eid].find_all("tr", "check")
        ]
        assert rows == expected, eid
    details = {
        r.attrs["data-check"]: r.find_all("td", "detail")[0].text()
        for r in arts["sess01.ep0007"].find_all("tr")
        if "data-check" in r.attrs
    }
    assert details["force_contact_lag"] == "force onset 61.2 ms late"
    assert details["ee_projection.rgb_primary"] == HOSTILE  # shown verbatim


def test_html_special_characters_are_escaped_not_executed(dom, page):
    assert all("data-pwned" not in n.attrs for n in dom.find_all())  # the injected script never ran
    assert dom.find_all("b") == []  # the detail's <b> stayed text
    scripts = dom.find_all("script")
    assert len(scripts) == 1 and "data-pwned" not in scripts[0].text()  # only the page's own script
    source = page.read_text(encoding="utf-8")
    assert HOSTILE not in source
    assert "&lt;script&gt;document.body.setAttribute(&quot;data-pwned&quot;, &quot;1&quot;)&lt;/script&gt;" in source


def test_dom_review_lines_are_exact_and_parse_back(dom, tmp_path):
    arts = _articles(dom)
    lines: dict[str, dict[str, str]] = {}
    for eid in FLAGGED:
        codes = arts[eid].find_all("code", "review-line")
        buttons = arts[eid].find_all("button", "copy")
        assert [b.attrs["data-target"] for b in buttons] == [c.attrs["id"] for c in codes]
        assert all(b.text() == "Copy" for b in buttons)
        lines[eid] = {
            d.attrs["data-decision"]: d.find_all("code", "review-line")[0].text()
            for d in arts[eid].find_all("div", "decision")
        }
        assert lines[eid] == {"accept": review_line(eid, "accept"), "reject": review_line(eid, "reject")}
    assert lines["sess01.ep0003"]["accept"] == (
        '{"episode_id": "sess01.ep0003", "decision": "accept", "reviewer": "<you>", "note": "<why>"}'
    )
    for decision in ("accept", "reject"):
        path = tmp_path / f"{decision}.jsonl"
        path.write_text("".join(lines[eid][decision] + "\n" for eid in FLAGGED), encoding="utf-8")
        parsed = parse_reviews(path)
        assert parsed.problems == ()
        assert parsed.decisions == {
            eid: {"decision": decision, "reviewer": "<you>", "note": "<why>"} for eid in FLAGGED
        }
    for eid in REJECTED:  # rejected episodes offer no line to add
        assert arts[eid].find_all("code", "review-line") == []
        assert arts[eid].find_all("button") == []


def test_dom_rejected_episodes_say_why_and_that_they_cannot_be_accepted(dom):
    arts = _articles(dom)
    hard = arts["sess02.ep0004"].find_all("p", "cannot-accept")[0].text()
    assert hard == (
        "Rejected by black_frames: a hard check, so it cannot be accepted by review. "
        "Fix the recording or its calibration and rebuild."
    )
    by_review = arts["sess02.ep0005"].find_all("p", "cannot-accept")[0].text()
    assert by_review.startswith("Rejected by review (bo: marker occluded)")
    accepted = arts["sess02.ep0001"].find_all("p", "review-state")[0].text()
    assert accepted.startswith("Accepted by ana: depth bias known, within task tolerance (exported")
    assert arts["sess01.ep0003"].find_all("p", "review-state") == []


def test_dom_summary_counts_flag_rates_and_plot_links(dom):
    summary = [s for s in dom.find_all("section") if s.attrs.get("id") == "summary"][0]
    counts = {
        r.attrs["data-status"]: r.find_all("td")[1].text()
        for r in summary.find_all("table", "counts")[0].find_all("tr")
        if "data-status" in r.attrs
    }
    assert counts == {"ok": "3", "flagged": "3", "rejected": "2", "total": "8"}
    assert summary.find_all("p", "flag-rate")[0].text() == (
        "Flag rate: 50.0% (3 flagged of 6 not rejected). Accepted by review (exported): 1. Rejected by review: 1."
    )
    rates = {
        r.attrs["data-check"]: tuple(td.text() for td in r.find_all("td")[1:])
        for r in summary.find_all("table", "flag-rates")[0].find_all("tr")
        if "data-check" in r.attrs
    }
    assert rates == {
        "camera_action_lag.rgb_primary": ("1", "6", "16.7%"),
        "causality": ("0", "6", "0.0%"),
        "depth_fk.depth_primary": ("1", "6", "16.7%"),
        "ee_projection.rgb_primary": ("2", "6", "33.3%"),
        "force_contact_lag": ("1", "6", "16.7%"),
        "joint_offset.rgb_primary": ("0", "6", "0.0%"),
    }
    links = summary.find_all("ul", "plots")[0].find_all("a")
    assert [(a.text(), a.attrs["href"]) for a in links] == [("flag rate per check", "plots/flag_rates.png")]


def test_dom_previews_resolve_by_relative_path(dom):
    arts = _articles(dom)
    found = arts["sess01.ep0003"].find_all("figure", "preview")
    assert [f.find_all("img")[0].attrs["src"] for f in found] == [PREVIEW]
    assert "missing" not in found[0].attrs["class"].split()  # the PNG loaded
    missing = arts["sess01.ep0007"].find_all("figure", "preview")
    assert "missing" in missing[0].attrs["class"].split()  # the page's script marked the one that did not
    assert arts["sess02.ep0001"].find_all("figure") == []


def test_screenshot_has_the_window_size_and_shows_the_page_and_preview(chromium, page, tmp_path):
    import imageio.v3 as iio

    shot = tmp_path / "review.png"
    _run_chromium(chromium, f"--screenshot={shot}", f"--window-size={WINDOW[0]},{WINDOW[1]}", page.as_uri())
    assert shot.is_file()
    img = iio.imread(shot)[..., :3].astype(np.int16)
    assert img.shape == (WINDOW[1], WINDOW[0], 3)
    flat = img.reshape(-1, 3)
    background, _ = Counter(map(tuple, flat[::7].tolist())).most_common(1)[0]
    non_background = np.any(np.abs(flat - np.array(background)) > 24, axis=1).mean()
    assert 0.03 < non_background < 0.9, (background, non_background)  # text, tables, header: not blank
    preview = np.all(np.abs(flat - np.array(PREVIEW_RGB)) <= 8, axis=1).sum()
    assert preview >= 0.8 * (160 * 120 - 8 * 80), preview  # the preview PNG is drawn at its size


# --- the page as text -------------------------------------------------------------------------------------


def test_flag_rates_count_not_rejected_episodes_that_ran_each_check():
    assert flag_rates(_episodes()) == {
        "camera_action_lag.rgb_primary": (1, 6),
        "causality": (0, 6),
        "depth_fk.depth_primary": (1, 6),
        "ee_projection.rgb_primary": (2, 6),
        "force_contact_lag": (1, 6),
        "joint_offset.rgb_primary": (0, 6),
    }


def test_format_value():
    assert [format_value(v) for v in (None, 14, 0.0612, 7.42130001, 1e-7, True, "n/a")] == [
        "\u2014",
        "14",
        "0.0612",
        "7.4213",
        "1e-07",
        "true",
        "n/a",
    ]


def test_output_is_deterministic_whatever_the_input_order():
    page = review_html(_episodes(), dataset="pick_place", version="v3", previews=PREVIEWS, plots=PLOTS)
    shuffled = _episodes()
    random.Random(3).shuffle(shuffled)
    previews = dict(reversed(list(PREVIEWS.items())))
    assert review_html(shuffled, dataset="pick_place", version="v3", previews=previews, plots=PLOTS) == page


def test_page_references_nothing_outside_the_export():
    page = review_html(_episodes(), dataset="pick_place", version="v3", previews=PREVIEWS, plots=PLOTS)
    urls = [
        v
        for n in parse_dom(page).find_all()
        for k, v in n.attrs.items()
        if k in ("src", "href", "srcset", "action", "data")
    ]
    assert sorted(urls) == sorted([PREVIEW, MISSING_PREVIEW, "plots/flag_rates.png"])
    assert "http:" not in page and "https:" not in page and "<link" not in page
    # a plot path with a scheme stays a relative path
    hostile = review_html([], dataset="d", version="v", previews={}, plots=(("x", "javascript:alert(1)"),))
    assert 'href="javascript%3Aalert%281%29"' in hostile


def test_page_without_flagged_or_rejected_episodes():
    page = parse_dom(review_html(_episodes()[:3], dataset="d", version="v", previews={}))
    assert page.find_all("article") == []
    assert [p.text() for p in page.find_all("p", "none")] == ["No flagged episodes.", "No rejected episodes."]
    assert page.find_all("ul", "plots") == []


def test_write_review_page_is_atomic_and_overwrites(tmp_path):
    path = tmp_path / "export" / "review.html"
    path.parent.mkdir()
    path.write_text("old", encoding="utf-8")
    write_review_page(path, _episodes(), dataset="pick_place", version="v3", previews=PREVIEWS)
    assert path.read_text(encoding="utf-8") == review_html(
        _episodes(), dataset="pick_place", version="v3", previews=PREVIEWS
    )
    assert sorted(p.name for p in path.parent.iterdir()) == ["review.html"]  # no temporary left
    with pytest.raises(KeyError):
        write_review_page(path, [{"episode_id": "x"}], dataset="d", version="v", previews={})  # no status
    assert path.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")  # the previous page is intact
    assert sorted(p.name for p in path.parent.iterdir()) == ["review.html"]


def test_reviews_broken_lines_named_the_rest_applied(tmp_path: Path, monkeypatch):
    from tasks.reviews import ReviewsError

    path = tmp_path / "reviews.jsonl"
    lines = [review_line("sess01.ep0003", "accept"), "{broken", '{"episode_id": "../x", "decision": "reject"}']
    lines.append(review_line("sess02.ep0002", "reject"))
    path.write_bytes(b"\xef\xbb\xbf" + "\n".join(lines).encode())  # a BOM, and no newline at the end
    parsed = parse_reviews(path)
    assert {k: v["decision"] for k, v in parsed.decisions.items()} == {
        "sess01.ep0003": "accept",
        "sess02.ep0002": "reject",
    }
    assert parsed.problems == (
        f"{path}:2: not JSON (Expecting property name enclosed in double quotes); fix or delete the line",
        f"{path}:3: 'episode_id' missing or invalid; a line looks like {review_line('<id>', 'accept')}",
    )

    def unreadable(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_bytes", unreadable)
    with pytest.raises(ReviewsError, match=r"reviews.jsonl: cannot read \(Permission denied\); fix its permissions"):
        parse_reviews(path)
