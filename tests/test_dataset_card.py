"""The dataset card and its plots, against the processed files read independently with h5py.

One simulated run (18 episodes, every fault, 32 px) goes through the per-episode stages without Prefect; the
export folder is filled as ``assemble_dataset`` leaves it before the card (splits.json, stats.json from the real
export of the exportable episodes, conventions.json, load_example.py, modality_spec.md, tasks.md, calibration/,
robots/), and the report dict comes from ``build_report``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shutil
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
from PIL import Image

from flows import dataset_stages, export_stage, presentation
from flows.context import load_context
from flows.episode_stages import new_record
from flows.fanout import discover, run_episode
from tasks import card_facts as card_facts_mod
from tasks import dataset_card, plots
from tasks import language as language_mod
from tasks.atomic import write_bytes_atomic, write_json_atomic
from tasks.card_facts import PLOT_FILES, availability, card_facts, load_snippets
from tasks.conventions import conventions
from tasks.dataset_card import card_markdown, write_card, write_plots
from tasks.load_example import load_example_py
from tasks.paths import DEFAULT_PIPELINE
from tasks.report import build_report, modality_spec_markdown, stage_totals
from tasks.simulate import HARD_FAULTS, simulate
from tasks.task_catalogue import load_catalogue

DATASET, VERSION = "simcard", "0.3.0"
EPISODES, SEED = 18, 7
SECTIONS = (
    "Robots and rigs",
    "Tasks",
    "Modality availability",
    "Splits",
    "Normalization statistics",
    "Consistency checks",
    "Language",
    "Conventions",
    "Calibration",
    "Loading",
    "Plots",
    "Build notes",
)
ALL7 = (
    "rgb_primary",
    "rgb_wrist",
    "depth_primary",
    "joint_positions",
    "joint_velocities",
    "gripper_width",
    "force_torque",
)


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> SimpleNamespace:
    root = tmp_path_factory.mktemp("card")
    labels = simulate(root, episodes=EPISODES, seed=SEED, faults="all", image_size=32)
    ctx = load_context(root / "raw", root / "calib", root / "out", DEFAULT_PIPELINE)
    records = [run_episode(new_record(ctx.raw_root, p), ctx) for p in discover(ctx.raw_root)]
    result = dataset_stages.assign_splits(records, ctx, {}, {})
    splits = result.assignments
    export_dir = root / "out" / "export" / DATASET / VERSION
    consistency = {
        r["episode_id"]: dataset_stages.consistency_metadata(r) for r in records if r["episode_id"] in splits
    }
    exp = export_stage.export_episodes(records, splits, consistency, ctx, export_dir)
    stats = export_stage.write_stats(exp["episodes"], export_dir, ctx.cfg.export.stats.model_dump())
    write_json_atomic(export_dir / "splits.json", result.to_json({}))
    write_json_atomic(export_dir / "conventions.json", conventions(ctx.cfg))
    write_bytes_atomic(export_dir / "load_example.py", load_example_py(DATASET, VERSION).encode())
    write_bytes_atomic(export_dir / "modality_spec.md", modality_spec_markdown(ctx.spec).encode())
    catalogue = load_catalogue(ctx.language_conf("tasks.yaml"), ctx.spec.names)
    write_bytes_atomic(export_dir / "tasks.md", dataset_stages.tasks_markdown(catalogue, ctx.spec.names).encode())
    dataset_stages._copy_assets(records, ctx, export_dir)
    language, notes = language_mod.dataset_summary(records, catalogue)
    report = build_report(DATASET, VERSION, records, splits, stage_totals(records, {}), notes, wall_seconds=1.0)
    report["language"] = language
    report["splits"] = {"method": "stratified-stable/1", "counts": result.counts(), "newcomers": len(result.newcomers)}
    report["stats"] = {k: v for k, v in stats.items() if k != "seconds"}
    report = json.loads(json.dumps(report))  # what report.json holds
    processed = {r["episode_id"]: Path(r["paths"]["processed"]) for r in records if r["status"] != "rejected"}
    facts = card_facts(report, processed, export_dir)
    card_path = write_card(facts, export_dir)
    return SimpleNamespace(
        root=root,
        labels=labels,
        report=report,
        processed=processed,
        export_dir=export_dir,
        facts=facts,
        card=card_path.read_text(encoding="utf-8"),
        card_path=card_path,
        ctx=ctx,
        records=records,
    )


# --- reading the files and the card independently ------------------------------------------------------------------


def _names(f: h5py.File) -> list[str]:
    return [n.decode() if isinstance(n, bytes) else str(n) for n in f["modality_mask"].attrs["names"]]


def _present(path: Path) -> tuple[str, ...]:
    with h5py.File(path, "r") as f:
        return tuple(n for n, m in zip(_names(f), f["modality_mask"][()], strict=True) if m)


def _completion(path: Path) -> np.ndarray | None:
    with h5py.File(path, "r") as f:
        return f["streams/depth_primary/completion"][()] if "streams/depth_primary/completion" in f else None


def _section(card: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", card, flags=re.S | re.M)
    assert m, f"section {title!r} missing"
    return m.group(1)


def _tables(text: str) -> list[list[list[str]]]:
    """Every markdown table in ``text``: rows (header first, the --- line left out) of unescaped cells."""
    tables, current = [], []
    for line in text.splitlines():
        if line.startswith("|"):
            if not re.fullmatch(r"\|(---\|)+", line):
                cells = re.split(r"(?<!\\)\|", line)[1:-1]
                current.append([c.strip().replace("\\|", "|") for c in cells])
        elif current:
            tables.append(current)
            current = []
    if current:
        tables.append(current)
    return tables


def _rows(table: list[list[str]]) -> list[dict[str, str]]:
    header, *rows = table
    return [dict(zip(header, r, strict=True)) for r in rows]


def _g(x: float) -> str:
    return "0" if x == 0 else f"{x:.4g}"


def _without_code(card: str) -> str:
    return re.sub(r"```.*?```", "", card, flags=re.S)


# --- the fixture is what the tests need -----------------------------------------------------------------------------


def test_fixture_has_every_status_and_several_combinations(built):
    s = built.report["summary"]
    assert s["episodes"] == EPISODES
    assert s["rejected"] == len(HARD_FAULTS) == 7
    assert s["flagged"] >= 1 and s["ok"] >= 1
    assert s["ok"] + s["flagged"] == len(built.processed) == 11


# --- availability matrix --------------------------------------------------------------------------------------------


def test_availability_data_equals_counts_from_the_files(built):
    counts = Counter(_present(p) for p in built.processed.values())
    n = sum(counts.values())
    no_wrist = tuple(m for m in ALL7 if m != "rgb_wrist")
    rgb_only = tuple(m for m in no_wrist if m != "depth_primary")
    # rig-a and rig-b have the wrist camera on alternate days, rig-c has neither wrist camera nor depth
    assert counts == {ALL7: 4, no_wrist: 4, rgb_only: 3}
    data = availability(built.processed)
    assert {tuple(v["modalities"]): v["episodes"] for v in data.values()} == counts
    assert list(data) == ["+".join(no_wrist), "+".join(ALL7), "+".join(rgb_only)]  # most first, ties by key
    for v in data.values():
        assert v["percent"] == pytest.approx(100.0 * counts[tuple(v["modalities"])] / n, abs=1e-12)


def test_availability_table_in_the_card_equals_counts_from_the_files(built):
    counts = Counter(_present(p) for p in built.processed.values())
    n = sum(counts.values())
    table = _tables(_section(built.card, "Modality availability"))[0]
    header, *rows = table
    assert header[:2] == ["episodes", "% of episodes"] and tuple(header[2:]) == ALL7
    seen = {}
    for row in rows:
        combo = tuple(m for m, cell in zip(ALL7, row[2:], strict=True) if cell == "x")
        assert all(cell in ("x", "") for cell in row[2:])
        seen[combo] = (int(row[0]), row[1])
    assert seen == {c: (k, f"{100 * k / n:.1f}%") for c, k in counts.items()}
    assert seen[ALL7] == (4, "36.4%")


def test_presence_rate_per_modality_equals_the_files(built):
    n = len(built.processed)
    have = Counter(m for p in built.processed.values() for m in _present(p))
    rows = {r["modality"]: r for r in _rows(_tables(_section(built.card, "Modality availability"))[1])}
    assert list(rows) == list(ALL7)
    for m in ALL7:
        assert rows[m]["episodes"] == str(have[m])
        assert rows[m]["present"] == f"{100 * have[m] / n:.1f}%"
    assert rows["rgb_wrist"]["present"] == "36.4%" and rows["depth_primary"]["present"] == "72.7%"


@pytest.mark.parametrize("floor", [0.9, 0.94])
def test_depth_quality_note_agrees_with_completion_from_the_files(built, floor):
    completions = [c for c in map(_completion, built.processed.values()) if c is not None]
    means = np.array([c.mean() for c in completions])
    poor = int(np.count_nonzero(means < floor))
    frames = sum(c.size for c in completions)
    below = sum(int(np.count_nonzero(c < floor)) for c in completions)
    if floor == 0.94:
        assert 0 < poor < len(completions)  # this floor splits the episodes, so the count is tested
    else:
        assert poor == 0 and 0 < below < frames  # no episode mean under 90%, yet a few steps are
    facts = (
        built.facts
        if floor == 0.9
        else card_facts(built.report, built.processed, built.export_dir, completion_floor=floor)
    )
    card = card_markdown(facts)
    rows = {r["modality"]: r for r in _rows(_tables(_section(card, "Modality availability"))[1])}
    note = rows["depth_primary"]["quality (computed from the processed files)"]
    pct = f"{100 * floor:g}%"
    assert len(completions) == 8
    assert f"episode mean below {pct} in {poor} of 8 episodes ({100 * poor / 8:.1f}%)" in note
    assert f"{below} of {frames} steps ({100 * below / frames:.1f}%) below {pct}" in note
    assert f"per episode {100 * means.min():.1f}% to {100 * means.max():.1f}%" in note
    assert f"(median {100 * np.median(means):.1f}%)" in note
    assert f"lowest step {100 * min(c.min() for c in completions):.1f}%" in note
    assert "completion" not in rows["rgb_primary"]["quality (computed from the processed files)"]


def test_fresh_sample_share_agrees_with_the_files(built, tmp_path):
    # every simulated step has a fresh sample, so stale some steps of one episode's wrist camera in a copy
    processed = {}
    for eid, p in built.processed.items():
        processed[eid] = tmp_path / p.name
        shutil.copyfile(p, processed[eid])  # a new file: the cache's copy stays untouched
    wrist = sorted(eid for eid, p in processed.items() if "rgb_wrist" in _present(p))
    with h5py.File(processed[wrist[0]], "r+") as f:
        valid = f["streams/rgb_wrist/valid"]
        valid[:7] = False
    card = card_markdown(card_facts(built.report, processed, built.export_dir))
    rows = {r["modality"]: r for r in _rows(_tables(_section(card, "Modality availability"))[1])}
    for m in ("rgb_wrist", "force_torque"):
        shares = []
        for p in processed.values():
            if m in _present(p):
                with h5py.File(p, "r") as f:
                    shares.append(float(np.mean(f[f"streams/{m}/valid"][()])))
        note = rows[m]["quality (computed from the processed files)"]
        mean, low = 100 * np.mean(shares), 100 * min(shares)
        assert note == f"fresh aligned sample at {mean:.1f}% of steps (lowest episode {low:.1f}%)"
    assert rows["rgb_wrist"]["quality (computed from the processed files)"] != (
        "fresh aligned sample at 100.0% of steps (lowest episode 100.0%)"
    )


# --- the other sections carry this dataset's values ----------------------------------------------------------------


def test_every_section_is_present_in_order(built):
    titles = re.findall(r"^## (.+)$", built.card, flags=re.M)
    assert titles == list(SECTIONS)
    assert built.card.startswith(f"# {DATASET} {VERSION}: dataset card\n")


def test_no_placeholders_outside_the_code(built):
    text = _without_code(built.card)
    for bad in ("{", "}", "None", "nan", "TODO", "TBD", "lorem", "placeholder", "?", "n/a"):
        assert bad not in text, bad


def test_overview_counts_come_from_the_report_and_the_files(built):
    s, card = built.report["summary"], built.card
    splits = json.loads((built.export_dir / "splits.json").read_text())
    c = splits["counts"]
    assert (
        f"{DATASET} {VERSION} was built from 18 raw episodes: {s['ok']} ok, {s['flagged']} flagged for review and "
        f"7 rejected. {len(splits['episodes'])} episodes are exported (train {c['train']}, val {c['val']}, "
        f"test {c['test']})." in card
    )
    steps = {}
    for eid, p in built.processed.items():
        with h5py.File(p, "r") as f:
            steps[eid] = f["timestamps_ns"].shape[0]
            assert f.attrs["control_hz"] == 10.0
    total, median = sum(steps.values()), _g(float(np.median(list(steps.values()))))
    exported = sum(v for k, v in steps.items() if k in splits["episodes"])
    assert (
        f"The 11 processed episodes hold {total} control steps ({total / 10:.1f} s) at 10 Hz, "
        f"{min(steps.values())} to {max(steps.values())} steps each (median {median}); "
        f"the exported ones hold {exported} steps." in card
    )
    rejected_by = Counter(
        n
        for e in built.report["episodes"]
        if e["status"] == "rejected"
        for n, ch in e["checks"].items()
        if not ch["passed"] and ch["severity"] == "reject"
    )
    # the timestamp_gap episode fails both longest_gap and cross_modal_discrepancy
    assert sum(rejected_by.values()) == 8 and rejected_by["longest_gap"] == rejected_by["cross_modal_discrepancy"] == 1
    line = card.split(
        "Checks that rejected the 7 rejected episodes (episodes per check; an episode can fail several): "
    )
    listed = line[1].split(". Every reason", 1)[0]
    assert listed == ", ".join(f"{c} {k}" for c, k in sorted(rejected_by.items(), key=lambda kv: (-kv[1], kv[0])))


def test_robots_rigs_and_tasks(built):
    meta = {}
    for eid, p in built.processed.items():
        with h5py.File(p, "r") as f:
            meta[eid] = json.loads(f["metadata"][()])
    rigs = {r["rig"]: r for r in _rows(_tables(_section(built.card, "Robots and rigs"))[1])}
    assert sorted(rigs) == ["rig-a", "rig-b", "rig-c"]
    for rig, row in rigs.items():
        mine = [e for e, m in meta.items() if m["rig_id"] == rig]
        assert row["episodes"] == str(len(mine))
        assert row["operators"] == ", ".join(sorted({meta[e]["operator_id"] for e in mine}))
    assert "rgb_wrist" not in rigs["rig-c"]["modalities recorded"]
    assert "depth_primary" not in rigs["rig-c"]["modalities recorded"]
    robot = _rows(_tables(_section(built.card, "Robots and rigs"))[0])
    assert [(r["robot"], r["ee frame"], r["episodes"], r["in this export"]) for r in robot] == [
        ("panda", "panda_hand_tcp", "11", "robots/panda.urdf")
    ]
    tasks_text = _section(built.card, "Tasks")
    task_rows = _rows(_tables(tasks_text)[0])
    assert [r["task"] for r in task_rows] == sorted({m["task_id"] for m in meta.values()})
    templates = Counter(m["template_id"] for m in meta.values())
    for tid, k in templates.items():
        assert f"{tid} {k}" in task_rows[0]["instruction templates"]
    matrix = _rows(_tables(tasks_text)[1])
    have = Counter(m for p in built.processed.values() for m in _present(p))
    assert [matrix[0][m] for m in ALL7] == [f"{100 * have[m] / 11:.1f}%" for m in ALL7]


def test_splits_per_stratum_from_splits_json(built):
    splits = json.loads((built.export_dir / "splits.json").read_text())
    rows = {r["stratum"]: r for r in _rows(_tables(_section(built.card, "Splits"))[0])}
    assert set(rows) == set(splits["strata"])
    assert any("|" in label for label in rows)  # a stratum label's pipe survives the table
    for label, c in splits["strata"].items():
        assert [rows[label][k] for k in ("train", "val", "test", "total")] == [
            str(c["train"]),
            str(c["val"]),
            str(c["test"]),
            str(sum(c.values())),
        ]
    small = {s["stratum"]: s["reason"] for s in splits["small_strata"]}
    assert {k: r["too small for every split"] for k, r in rows.items() if r["too small for every split"]} == small


def test_statistics_summary_from_stats_json(built):
    st = json.loads((built.export_dir / "stats.json").read_text())
    text = _section(built.card, "Normalization statistics")
    assert f"{st['num_trajectories']} trajectories, {st['num_transitions']} transitions" in text
    rows = {r["key"]: r for r in _rows(_tables(text)[0])}
    assert set(rows) == set(st["keys"])
    a = st["keys"]["action"]
    assert rows["action"]["dims"] == "7"
    assert rows["action"]["mean"] == f"{_g(min(a['mean']))} .. {_g(max(a['mean']))}"
    assert rows["action"]["std"] == f"{_g(min(a['std']))} .. {_g(max(a['std']))}"
    assert rows["action"]["min q01"] == _g(min(a["q01"])) and rows["action"]["max q99"] == _g(max(a["q99"]))
    assert rows["action"]["normalised"] == "6 of 7 (not gripper)"
    assert rows["state"]["normalised"] == "3 of 7 (not qx, qy, qz, qw)"
    assert rows["gripper_width"]["normalised"] == "0 of 1 (not gripper_width)"
    assert rows["joint_positions"]["normalised"] == "all 7"


def test_check_outcomes_and_lag_distribution_from_the_report(built):
    kept = [e for e in built.report["episodes"] if e["status"] != "rejected"]
    text = _section(built.card, "Consistency checks")
    rows = {r["check"]: r for r in _rows(_tables(text)[0])}
    names = sorted({n for e in kept for n, c in e["checks"].items() if c["severity"] == "flag"})
    assert list(rows) == names
    for name in names:
        carried = [e["checks"][name] for e in kept if name in e["checks"]]
        flagged = sum(not c["passed"] for c in carried)
        assert rows[name]["episodes"] == str(len(carried))
        assert rows[name]["measured"] == str(sum(c["value"] is not None for c in carried))
        assert rows[name]["flagged"] == str(flagged)
        assert rows[name]["flag rate"] == f"{100 * flagged / len(carried):.1f}%"
    assert sum(int(r["flagged"]) for r in rows.values()) >= built.report["summary"]["flagged"]
    lags = {r["check"]: r for r in _rows(_tables(text)[1])}
    wrist = [
        1000 * e["checks"]["camera_action_lag.rgb_wrist"]["value"]
        for e in kept
        if "camera_action_lag.rgb_wrist" in e["checks"]
    ]
    assert len(wrist) == 4
    row = lags["camera_action_lag.rgb_wrist"]
    assert row["measured"] == "4 of 4"
    assert (row["median"], row["p90"], row["max abs"], row["limit abs"]) == (
        _g(float(np.median(wrist))),
        _g(float(np.percentile(wrist, 90))),
        _g(float(np.max(np.abs(wrist)))),
        "50",
    )
    steps = Counter(
        e["consistency"]["camera_action_lag.rgb_wrist"]["lag_steps"]
        for e in kept
        if "camera_action_lag.rgb_wrist" in e["checks"]
    )
    assert row["lag in control steps: episodes"] == ", ".join(f"{k}: {v}" for k, v in sorted(steps.items()))
    force = [1000 * e["checks"]["force_contact_lag"]["value"] for e in kept]
    assert lags["force_contact_lag"]["median"] == _g(float(np.median(force)))
    assert lags["camera_action_lag.rgb_primary"]["measured"] == "0 of 11"  # the marker is too small at 32 px


def test_language_coverage_from_the_report_and_the_files(built):
    lang = built.report["language"]
    rows = {r["tier"]: r for r in _rows(_tables(_section(built.card, "Language"))[0])}
    n = lang["episodes"]
    assert n == 11
    assert rows["1: instruction"]["episodes"] == str(lang["with_instruction"])
    assert rows["2: narration"]["share"] == f"{100 * lang['with_narrations'] / n:.1f}%"
    assert rows["3: caption"]["episodes"] == str(lang["with_captions"])
    cover = []
    for p in built.processed.values():
        with h5py.File(p, "r") as f:
            cover.append(float(np.mean(f["language/narration_mask"][()])))
    assert rows["2: narration"]["steps covered"] == f"{100 * np.mean(cover):.1f}% of steps on average"
    assert f"{lang['multi_annotator']} with several annotators" in rows["2: narration"]["notes"]


def test_conventions_in_words_from_conventions_json(built):
    c = json.loads((built.export_dir / "conventions.json").read_text())
    text = _section(built.card, "Conventions")
    assert f"- Quaternion order: {c['quaternion_order']}." in text
    action = c["actions"]["action"]
    assert f"Rotation delta: {action['rotation']}." in text
    assert f"Gripper (index 6): absolute, range 0-1, {action['gripper']['polarity']}." in text
    assert "1 = open, 0 = closed" in text
    assert "- Units: " + ", ".join(f"{k} {v}" for k, v in c["units"].items()) + "." in text
    for k, v in c["frames"].items():
        assert f"- Frame `{k}`: {v}." in text
    assert f"- `observation/state` = [{', '.join(c['state']['layout'])}]" in text


def test_calibration_ids_revisions_and_hashes_from_the_calibration_files(built):
    rows = {r["rig"]: r for r in _rows(_tables(_section(built.card, "Calibration"))[0])}
    assert sorted(rows) == ["rig-a", "rig-b", "rig-c"]
    for rig, row in rows.items():
        src = built.root / "calib" / rig / "2026-12-01.yaml"
        assert row["calibration id"] == "2026-12-01" and row["revision"] == "1"
        assert row["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()[:12]
        assert row["in this export"] == f"calibration/{rig}/2026-12-01.yaml"
        assert (built.export_dir / row["in this export"]).read_bytes() == src.read_bytes()


def test_loading_snippets_are_quoted_verbatim_from_load_example(built):
    script = (built.export_dir / "load_example.py").read_text()
    text = _section(built.card, "Loading")
    for name in ("normalize", "with_tfds", "with_h5py"):
        body = re.search(rf"^def {name}\(.*?(?=\n\n\n|\n\nif __name__)", script, flags=re.S | re.M).group(0)
        assert body in text
    assert f'"rlds" / "{DATASET}" / "{VERSION}"' in text
    assert 'STATS = json.loads((HERE / "stats.json").read_text())  # train split only' in text


def test_snippets_need_the_functions_the_card_quotes():
    with pytest.raises(ValueError, match=r"lacks function\(s\) \['with_h5py'\]"):
        load_snippets("def normalize(k, x):\n    return x\n\n\ndef with_tfds():\n    pass\n")
    with pytest.raises(ValueError, match="not valid Python"):
        load_snippets("def (:\n")


# --- plots ----------------------------------------------------------------------------------------------------------


def test_plots_are_linked_written_and_the_expected_size(built):
    text = _section(built.card, "Plots")
    for rel in PLOT_FILES.values():
        assert f"]({rel})" in text
        path = built.export_dir / rel
        assert path.stat().st_size > 5000
        with Image.open(path) as im:
            assert im.format == "PNG" and im.size == plots.SIZE_PX == (960, 540)
            assert "Software" not in im.info and "Creation Time" not in im.info
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 16) or range(1 << 16)) > 10  # not blank


def test_plots_are_byte_identical_when_written_again(built, tmp_path):
    again = write_plots(built.facts, tmp_path)
    assert sorted(again) == sorted(PLOT_FILES)
    for name, path in again.items():
        assert path.read_bytes() == (built.export_dir / PLOT_FILES[name]).read_bytes(), name


def _staged_without_card(built, dest: Path) -> Path:
    """The export folder as ``assemble_dataset`` has it before the card: no card, no plots."""
    shutil.copytree(built.export_dir, dest, ignore=shutil.ignore_patterns("plots", "dataset_card.md", "review.html"))
    return dest


def test_early_drawing_draws_the_plots_and_sheets_the_card_would(built, tmp_path, monkeypatch):
    staging = _staged_without_card(built, tmp_path / "staging")
    drawn = presentation.EarlyDrawing(built.report, built.records, built.ctx, staging).result()
    for rel in PLOT_FILES.values():
        assert (staging / rel).read_bytes() == (built.export_dir / rel).read_bytes(), rel
    flagged = sorted(r["episode_id"] for r in built.records if r["status"] == "flagged")
    assert flagged and sorted(drawn.sheets["paths"]) == flagged
    for eid, rel in drawn.sheets["paths"].items():
        assert rel == f"previews/{eid}/sheet.png" and (staging / rel).stat().st_size > 1000
    assert drawn.episodes == {e.episode_id: e for e in built.facts.episodes}
    stamps = {rel: (staging / rel).stat().st_mtime_ns for rel in PLOT_FILES.values()}

    def unread(path, **kw):
        raise AssertionError(f"{path} read again")

    monkeypatch.setattr(card_facts_mod, "read_episode", unread)  # the card takes the episodes' facts drawn
    shown = presentation.card_and_review_page(built.report, built.records, staging, {}, drawn)
    assert {rel: (staging / rel).stat().st_mtime_ns for rel in PLOT_FILES.values()} == stamps  # not drawn again
    assert (staging / "dataset_card.md").read_text(encoding="utf-8") == built.card
    assert shown["files"] == ["dataset_card.md", "review.html", *PLOT_FILES.values()]


def test_plots_drawn_from_other_data_are_drawn_again_and_none_of_them_stays(built, tmp_path):
    staging = _staged_without_card(built, tmp_path / "staging")
    (staging / "stats.json").unlink()  # no statistics in the final facts: no action statistics plot
    report = {k: v for k, v in built.report.items() if k != "stats"}
    stale = {"episode_length": {"lengths": {"ok": [3, 4, 5]}, "control_hz": 10.0}}
    (staging / "plots").mkdir()
    drawn = dataset_card.draw_plots(stale, staging)["episode_length"]
    assert drawn.read_bytes() != (built.export_dir / PLOT_FILES["episode_length"]).read_bytes()
    stray = staging / PLOT_FILES["action_statistics"]
    stray.write_bytes(b"drawn from a draft that had statistics")
    shown = presentation.card_and_review_page(report, built.records, staging, {}, presentation.Drawn({}, stale, {}))
    assert not stray.exists()
    assert PLOT_FILES["action_statistics"] not in shown["files"]
    for name in ("episode_length", "lag_per_check", "flag_rate_per_task"):
        rel = PLOT_FILES[name]
        assert rel in shown["files"] and (staging / rel).read_bytes() == (built.export_dir / rel).read_bytes(), rel


def test_episode_facts_read_before_are_taken_only_for_the_same_status_and_split(built):
    eid = built.facts.episodes[0].episode_id
    other = dataclasses.replace(built.facts.episodes[0], status="flagged", split="elsewhere", steps=-1)
    fake = dataclasses.replace(built.facts.episodes[1], steps=-2)
    read = {eid: other, fake.episode_id: fake}
    facts = card_facts(built.report, built.processed, built.export_dir, read=read)
    by_id = {e.episode_id: e for e in facts.episodes}
    assert by_id[eid] == built.facts.episodes[0]  # another status and split: its file read again
    assert by_id[fake.episode_id].steps == -2  # the same: taken as given, its file not read


def test_plot_functions_refuse_empty_data(tmp_path):
    with pytest.raises(ValueError, match="no episode lengths"):
        plots.episode_lengths({"ok": []}, tmp_path / "a.png", control_hz=10)
    with pytest.raises(ValueError, match="no measured lag"):
        plots.lag_per_check({"force_contact_lag": [float("nan")]}, tmp_path / "b.png")
    with pytest.raises(ValueError, match="no task with a checked episode"):
        plots.flag_rate_per_task({"t": (0, 0)}, tmp_path / "c.png")
    with pytest.raises(ValueError, match="3 names for 2 dimensions"):
        plots.action_statistics(
            {"action": {"mean": [0, 1], "std": [1, 1], "q01": [0, 0], "q99": [1, 1]}},
            tmp_path / "d.png",
            names={"action": ["a", "b", "c"]},
        )
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_lag_plot_values_are_the_lag_checks(built):
    from tasks.card_facts import plot_inputs

    kept = [e for e in built.report["episodes"] if e["status"] != "rejected"]
    got = plot_inputs(built.facts)["lag_per_check"]
    expect = {}
    for e in kept:
        for n, c in e["checks"].items():
            if n.split(".")[0] in ("camera_action_lag", "force_contact_lag") and c["value"] is not None:
                expect.setdefault(n, []).append(1000 * c["value"])
    assert got["values_ms"] == {k: pytest.approx(v) for k, v in expect.items()}
    assert got["thresholds_ms"] == {"camera_action_lag.rgb_wrist": 50.0, "force_contact_lag": 30.0}


# --- determinism and errors -----------------------------------------------------------------------------------------


def test_card_is_byte_identical_across_calls(built):
    again = card_facts(built.report, built.processed, built.export_dir)
    assert card_markdown(again) == card_markdown(built.facts) == built.card
    assert built.card_path.read_bytes() == built.card.encode("utf-8")


def test_card_facts_names_what_is_missing(built, tmp_path):
    some = dict(list(built.processed.items())[1:])
    missing = next(iter(built.processed))
    with pytest.raises(ValueError, match=rf"no processed file given for non-rejected episode\(s\) \['{missing}'\]"):
        card_facts(built.report, some, built.export_dir)
    with pytest.raises(ValueError, match=r"report lacks key\(s\) \['language'\]"):
        card_facts({k: v for k, v in built.report.items() if k != "language"}, built.processed, built.export_dir)
    with pytest.raises(ValueError, match=r"lacks \['splits.json', 'conventions.json', 'load_example.py'\]"):
        card_facts(built.report, built.processed, tmp_path)
