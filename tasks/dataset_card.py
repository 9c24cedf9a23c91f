"""``dataset_card.md`` of an export, rendered by a pure function from ``tasks.card_facts.CardFacts``.

Every number is computed from the facts (nothing is written by hand, so the card cannot drift from the
data); ``write_card`` writes the plots and the card into the export, ``draw_plots`` the plots alone.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks import plots
from tasks.atomic import write_bytes_atomic
from tasks.card_facts import (
    CARD_FILE,
    CHANNEL_NAMES,
    CHECK_UNITS,
    PLOT_FILES,
    SPLIT_ORDER,
    CardFacts,
    EpisodeFacts,
    availability_of,
    check_outcomes,
    lag_steps,
    lag_values_ms,
    plot_inputs,
    rejections,
    unmeasured_reasons,
)
from tasks.vocab import Check, Status


def _pct(n: float, total: float) -> str:
    return f"{100.0 * n / total:.1f}%"


def _num(x: float | None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    x = float(x)
    return "0" if x == 0 else f"{x:.4g}"


def _cell(text: Any) -> str:
    """A markdown table cell: pipes escaped, newlines flattened."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _row(cells: Iterable[Any]) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    return [_row(header), "|" + "---|" * len(header), *(_row(r) for r in rows)]


def _counts(counter: Mapping[Any, int], sep: str = " ") -> str:
    return ", ".join(f"{k}{sep}{v}" for k, v in counter.items())


def _split_counts(counts: Mapping[str, int]) -> str:
    order = [*SPLIT_ORDER, *sorted(set(counts) - set(SPLIT_ORDER))]
    return ", ".join(f"{k} {counts[k]}" for k in order if k in counts)


def _range(values: Sequence[float | None], fmt: Any = None) -> str:
    fmt = fmt or _num
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return "-"
    lo, hi = min(vals), max(vals)
    return fmt(lo) if lo == hi else f"{fmt(lo)} .. {fmt(hi)}"


def _sorted_counts(values: Iterable[Any]) -> dict[Any, int]:
    c = Counter(values)
    return dict(sorted(c.items(), key=lambda kv: (-kv[1], str(kv[0]))))


# --- sections --------------------------------------------------------------------------------------------------------


def _overview(f: CardFacts) -> list[str]:
    s = f.summary
    exported = [e for e in f.episodes if e.split]
    split_counts = f.splits.get("counts", {})
    lines = [
        f"# {f.dataset} {f.version}: dataset card",
        "",
        f"{f.dataset} {f.version} was built from {s.get('episodes', len(f.report_episodes))} raw episodes: "
        f"{s.get('ok', 0)} ok, {s.get('flagged', 0)} flagged for review and {s.get('rejected', 0)} rejected. "
        f"{len(exported)} episodes are exported ({_split_counts(split_counts)}).",
    ]
    held = [e for e in f.episodes if not e.split]
    if held:
        lines.append(
            f"{len(held)} processed episode(s) are not exported ({_counts(_sorted_counts(e.status for e in held))}): "
            "a flagged episode is exported once `reviews.jsonl` accepts it."
        )
    rej = rejections(f)
    if rej:
        n_rej = sum(e["status"] == Status.REJECTED.value for e in f.report_episodes)
        lines.append(
            f"Checks that rejected the {n_rej} rejected episodes (episodes per check; an episode can fail several): "
            f"{_counts(rej)}. Every reason is in report.json."
        )
    if f.episodes:
        steps = [e.steps for e in f.episodes]
        rates = sorted({e.control_hz for e in f.episodes})
        rate_text = f"{_num(rates[0])} Hz" if len(rates) == 1 else "rates " + ", ".join(f"{_num(r)} Hz" for r in rates)
        seconds = sum(e.steps / e.control_hz for e in f.episodes)
        lines.append(
            f"The {len(steps)} processed episodes hold {sum(steps)} control steps ({seconds:.1f} s) at {rate_text}, "
            f"{min(steps)} to {max(steps)} steps each (median {_num(float(np.median(steps)))})"
            + (f"; the exported ones hold {sum(e.steps for e in exported)} steps." if exported else ".")
        )
        succ = [e.success for e in f.episodes if e.success is not None]
        if succ:
            lines.append(
                f"The metadata marks {sum(bool(x) for x in succ)} of {len(succ)} processed episodes successful."
            )
    else:
        lines.append("No episode survived validation, so nothing is processed or exported.")
    links = [
        n for n in ("report.json", "splits.json", "stats.json", "conventions.json", "modality_spec.md", "tasks.md")
    ]
    shipped = [n for n in links if n == "report.json" or n in f.export_files]
    lines += ["", "Files beside this card: " + ", ".join(f"[{n}]({n})" for n in shipped) + "."]
    return lines


def _robots(f: CardFacts) -> list[str]:
    lines = ["## Robots and rigs", ""]
    if not f.episodes:
        return [*lines, "No processed episode names a robot or rig."]
    robots: dict[tuple[Any, ...], list[EpisodeFacts]] = {}
    for e in f.episodes:
        key = (e.robot, e.urdf.get("urdf"), e.urdf.get("ee_frame"), e.urdf.get("urdf_sha256"))
        robots.setdefault(key, []).append(e)
    rows = []
    for (robot, urdf, ee, sha), eps in sorted(robots.items(), key=lambda kv: tuple(str(x) for x in kv[0])):
        name = Path(str(urdf)).name
        shipped = f"robots/{name}" if f"robots/{name}" in f.robot_files else "not shipped"
        rows.append([robot, urdf, ee, str(sha)[:12], len(eps), shipped])
    lines += _table(["robot", "URDF", "ee frame", "URDF sha256", "episodes", "in this export"], rows)
    lines.append("")
    rigs: dict[str, list[EpisodeFacts]] = {}
    for e in f.episodes:
        rigs.setdefault(e.rig_id or "?", []).append(e)
    rows = []
    for rig, eps in sorted(rigs.items()):
        seen = Counter(m for e in eps for m in e.modalities)
        mods = ", ".join(
            m if seen[m] == len(eps) else f"{m} ({seen[m]} of {len(eps)})" for m in f.modality_names if seen[m]
        )
        operators = ", ".join(sorted({str(e.operator_id) for e in eps}))
        robots_of = ", ".join(sorted({str(e.robot) for e in eps}))
        rows.append([rig, robots_of, len(eps), sum(bool(e.split) for e in eps), operators, mods])
    lines += _table(["rig", "robot", "episodes", "exported", "operators", "modalities recorded"], rows)
    return lines


def _tasks(f: CardFacts) -> list[str]:
    lines = ["## Tasks", ""]
    if not f.episodes:
        return [*lines, "No processed episode, so no task."]
    tasks: dict[str, list[EpisodeFacts]] = {}
    for e in f.episodes:
        tasks.setdefault(e.task_id or "?", []).append(e)
    rows = []
    for task, eps in sorted(tasks.items()):
        variants = _counts(_sorted_counts(e.task_variant or "-" for e in eps))
        templates = _counts(_sorted_counts(e.template_id or "-" for e in eps))
        succ = [e.success for e in eps if e.success is not None]
        success = f"{sum(bool(x) for x in succ)} of {len(succ)}" if succ else "-"
        rows.append([task, len(eps), sum(bool(e.split) for e in eps), variants, templates, success])
    lines += _table(["task", "episodes", "exported", "variants", "instruction templates", "successful"], rows)
    lines += [
        "",
        "Task x modality: the share of each task's processed episodes that record each modality.",
        "",
    ]
    rows = []
    for task, eps in sorted(tasks.items()):
        seen = Counter(m for e in eps for m in e.modalities)
        rows.append([task, len(eps), *(_pct(seen[m], len(eps)) for m in f.modality_names)])
    lines += _table(["task", "episodes", *f.modality_names], rows)
    if "tasks.md" in f.export_files:
        lines += ["", "Each task's templates and required and optional modalities: [tasks.md](tasks.md)."]
    return lines


def _modality_quality(f: CardFacts, name: str, eps: list[EpisodeFacts]) -> str:
    notes = []
    valid = [e.valid_fraction[name] for e in eps if name in e.valid_fraction]
    if valid:
        notes.append(
            f"fresh aligned sample at {100 * float(np.mean(valid)):.1f}% of steps "
            f"(lowest episode {100 * min(valid):.1f}%)"
        )
    depth = [e.depth[name] for e in eps if name in e.depth]
    if depth:
        means = [d.mean for d in depth]
        poor = sum(d.mean < f.completion_floor for d in depth)
        frames, below = sum(d.frames for d in depth), sum(d.frames_below for d in depth)
        floor = f"{100 * f.completion_floor:g}%"
        notes.append(
            f"completion (pixels with a return) per episode {100 * min(means):.1f}% to {100 * max(means):.1f}% "
            f"(median {100 * float(np.median(means)):.1f}%), lowest step {100 * min(d.lowest for d in depth):.1f}%; "
            f"episode mean below {floor} in {poor} of {len(depth)} episodes ({_pct(poor, len(depth))}); "
            f"{below} of {frames} steps ({_pct(below, frames)}) below {floor}"
        )
    return "; ".join(notes) or "-"


def _availability(f: CardFacts) -> list[str]:
    lines = ["## Modality availability", ""]
    if not f.episodes:
        return [*lines, "No processed episode, so no modality is available."]
    n = len(f.episodes)
    matrix = availability_of({e.episode_id: e.modalities for e in f.episodes}, f.modality_names)
    lines += [
        f"The {n} processed episodes record {len(matrix)} modality combination(s); x = recorded. A modality an "
        "episode lacks is zeros in the export with its `modality_mask` entry False.",
        "",
    ]
    header = ["episodes", "% of episodes", *f.modality_names]
    rows = [
        [row["episodes"], f"{row['percent']:.1f}%", *("x" if m in row["modalities"] else "" for m in f.modality_names)]
        for row in matrix.values()
    ]
    lines += [*_table(header, rows), ""]
    rows = []
    for m in f.modality_names:
        eps = [e for e in f.episodes if m in e.modalities]
        rows.append([m, len(eps), _pct(len(eps), n), _modality_quality(f, m, eps) if eps else "never recorded"])
    lines += _table(["modality", "episodes", "present", "quality (computed from the processed files)"], rows)
    return lines


def _splits(f: CardFacts) -> list[str]:
    s = f.splits
    fractions = "/".join(_num(x) for x in s.get("fractions", []))
    keys = ", ".join(s.get("grouping_keys", [])) or "none"
    counts = s.get("counts", {})
    lines = [
        "## Splits",
        "",
        f"Method {s.get('method', '?')}: train/val/test fractions {fractions} per stratum (task variant x modality "
        f"combination), grouping keys {keys}; {_split_counts(counts)} episodes.",
        "",
    ]
    small = {x["stratum"]: x for x in s.get("small_strata", [])}
    rows = []
    for label, c in s.get("strata", {}).items():
        total = sum(c.values())
        rows.append(
            [label, c.get("train", 0), c.get("val", 0), c.get("test", 0), total, small.get(label, {}).get("reason", "")]
        )
    lines += _table(["stratum", "train", "val", "test", "total", "too small for every split"], rows)
    if small:
        lines += ["", f"{len(small)} of {len(s.get('strata', {}))} strata are balanced together in one pool."]
    if s.get("warnings"):
        lines += ["", *(f"- {w}" for w in s["warnings"])]
    return lines


def _normalised(key: str, mask: Sequence[bool], f: CardFacts) -> str:
    n, on = len(mask), sum(bool(m) for m in mask)
    if on == n:
        return f"all {n}"
    layout = list(CHANNEL_NAMES.get(key, ()))
    names = layout if len(layout) == n else [key] if n == 1 else [f"{key}[{i}]" for i in range(n)]
    off = [names[i] for i, m in enumerate(mask) if not m]
    return f"{on} of {n} (not {', '.join(off)})"


def _statistics(f: CardFacts) -> list[str]:
    lines = ["## Normalization statistics", ""]
    st = f.stats
    if st is None:
        return [*lines, "No episode is in the train split, so the build wrote no stats.json."]
    lines += [
        f"[stats.json](stats.json): the {st.get('split', 'train')} split, {st.get('num_trajectories')} trajectories, "
        f"{st.get('num_transitions')} transitions; quantiles by {st.get('quantile_method')} within "
        f"{_num(100 * float(st.get('quantile_relative_accuracy', 0)))}% relative, images by "
        f"{st.get('image_quantile_method')}. Ranges are over a key's dimensions; `normalised` lists the channels "
        "the mask normalises.",
        "",
    ]
    rows = []
    for key, s in st.get("keys", {}).items():
        dims = len(s.get("mean", []))
        count = _range(s.get("count", []), lambda x: str(int(x)))
        mask = _normalised(key, s.get("mask", [True] * dims), f)
        q01 = _num(min((v for v in s.get("q01", []) if v is not None), default=None))
        q99 = _num(max((v for v in s.get("q99", []) if v is not None), default=None))
        rows.append([key, s.get("kind", "vector"), dims, count, _range(s["mean"]), _range(s["std"]), q01, q99, mask])
    lines += _table(["key", "kind", "dims", "count", "mean", "std", "min q01", "max q99", "normalised"], rows)
    other = [x for x in f.stats_files if x != "stats.json"]
    if other:
        lines += ["", "The same statistics in Octo's and LeRobot's forms: " + ", ".join(f"`{x}`" for x in other) + "."]
    return lines


def _checks(f: CardFacts) -> list[str]:
    lines = ["## Consistency checks", ""]
    outcomes = check_outcomes(f)
    n = len(f.episodes)
    if not outcomes:
        return [*lines, "No processed episode carries a flagging check."]
    flagged = sum(e.status == Status.FLAGGED.value for e in f.episodes)
    lines += [
        f"{flagged} of {n} processed episodes ({_pct(flagged, n)}) are flagged. Per check (severity flag), over the "
        "processed episodes that carry it: measured = the check produced a value.",
        "",
    ]
    rows = [
        [
            k,
            o["episodes"],
            o["measured"],
            o["flagged"],
            _pct(o["flagged"], o["episodes"]),
            _range(o["thresholds"]),
            CHECK_UNITS.get(k.split(".")[0], "-"),
        ]
        for k, o in outcomes.items()
    ]
    lines += [*_table(["check", "episodes", "measured", "flagged", "flag rate", "threshold", "unit"], rows), ""]
    lags, steps = lag_values_ms(f), lag_steps(f)
    if lags:
        lines += [
            "Lag distributions (ms; camera_action_lag is the camera's own delay, force_contact_lag the force "
            "onset behind finger contact):",
            "",
        ]
        rows = []
        for k, vals in lags.items():
            o = outcomes[k]
            limit = f"{_num(1000 * max(o['thresholds']))}" if o["thresholds"] else "-"
            why = unmeasured_reasons(f, k)
            if vals:
                a = np.asarray(vals)
                cells = [_num(float(np.median(a))), _num(float(np.percentile(a, 90))), _num(float(np.max(np.abs(a))))]
            else:
                cells = ["-", "-", "-"]
            rows.append(
                [
                    k,
                    f"{len(vals)} of {o['episodes']}",
                    *cells,
                    limit,
                    _counts(steps.get(k, {}), ": ") or "-",
                    _counts(why, ": ") or "-",
                ]
            )
        header = [
            "check",
            "measured",
            "median",
            "p90",
            "max abs",
            "limit abs",
            "lag in control steps: episodes",
            "not measured",
        ]
        lines += _table(header, rows)
    return lines


def _language(f: CardFacts) -> list[str]:
    lang = f.language
    n = int(lang.get("episodes", 0))
    lines = ["## Language", ""]
    if not n:
        return [*lines, "No processed episode carries a language record."]

    def steps_cov(attr: str) -> str:
        vals = [getattr(e, attr) for e in f.episodes if getattr(e, attr) is not None]
        return f"{100 * float(np.mean(vals)):.1f}% of steps on average" if vals else "-"

    instr = check_outcomes(f).get(Check.INSTRUCTION.value)
    instr_flags = f"{instr['flagged']} flagged by the instruction check" if instr else "no instruction check"
    oov = lang.get("out_of_vocabulary", {})
    rows = [
        [
            "1: instruction",
            lang.get("with_instruction", 0),
            _pct(lang.get("with_instruction", 0), n),
            "-",
            instr_flags,
        ],
        [
            "2: narration",
            lang.get("with_narrations", 0),
            _pct(lang.get("with_narrations", 0), n),
            steps_cov("narration_coverage"),
            f"{lang.get('multi_annotator', 0)} with several annotators, {len(lang.get('low_agreement', []))} with low "
            f"agreement, {len(oov)} out-of-vocabulary narration(s) in {sum(oov.values())} place(s)",
        ],
        [
            "3: caption",
            lang.get("with_captions", 0),
            _pct(lang.get("with_captions", 0), n),
            steps_cov("caption_coverage"),
            "-",
        ],
    ]
    lines += [f"Coverage over the {n} episodes with a language record:", ""]
    lines += [*_table(["tier", "episodes", "share", "steps covered", "notes"], rows), ""]
    shares = lang.get("template_shares", {})
    if shares:
        rows = [
            [task, tid, v["count"], _pct(v["share"], 1), _pct(v["expected"], 1), "yes" if v["skewed"] else "no"]
            for task, per in sorted(shares.items())
            for tid, v in sorted(per.items())
        ]
        lines += ["Instruction templates used per task:", ""]
        lines += _table(["task", "template", "episodes", "share", "expected", "skewed"], rows)
    if lang.get("low_agreement"):
        lines += ["", "Low narration agreement: " + ", ".join(lang["low_agreement"]) + "."]
    return lines


def _conventions(f: CardFacts) -> list[str]:
    c = f.conventions
    lines = ["## Conventions", ""]
    units = c.get("units", {})
    if units:
        lines.append("- Units: " + ", ".join(f"{k} {v}" for k, v in units.items()) + ".")
    if "control_hz" in c:
        lines.append(f"- Control rate: {_num(c['control_hz'])} Hz; every stream is aligned to this timeline.")
    if "quaternion_order" in c:
        lines.append(f"- Quaternion order: {c['quaternion_order']}.")
    for k, v in c.get("frames", {}).items():
        lines.append(f"- Frame `{k}`: {v}.")
    state = c.get("state")
    if state:
        lines.append(f"- `{state['key']}` = [{', '.join(state['layout'])}]: {state['meaning']}.")
    for key, a in c.get("actions", {}).items():
        parts = [f"{a.get('kind')} in {a.get('space')} space"]
        if a.get("layout"):
            parts.append("[" + ", ".join(a["layout"]) + "]")
        if a.get("units"):
            parts.append(f"in {a['units']}")
        text = f"- `{key}`: " + ", ".join(parts) + "."
        for label, field in (
            ("Translation", "translation"),
            ("Rotation delta", "rotation"),
            ("Source", "source"),
            ("Last step", "last_step"),
        ):
            if a.get(field):
                text += f" {label}: {a[field]}."
        g = a.get("gripper")
        if g:
            rng = "-".join(_num(x) for x in g.get("range", []))
            text += f" Gripper (index {g.get('index')}): {g.get('kind')}, range {rng}, {g.get('polarity')}."
        lines.append(text)
    if c.get("images"):
        lines.append("- Images: " + ", ".join(f"{k} {v}" for k, v in c["images"].items()) + ".")
    if c.get("depth"):
        lines.append("- Depth: " + ", ".join(f"{k} {v}" for k, v in c["depth"].items()) + ".")
    lines += ["", f"Machine-readable: [conventions.json](conventions.json) (version {c.get('conventions_version')})."]
    return lines


def _calibration(f: CardFacts) -> list[str]:
    lines = ["## Calibration", ""]
    if not f.episodes:
        return [*lines, "No processed episode used a calibration."]
    used: dict[tuple[str, ...], list[EpisodeFacts]] = {}
    for e in f.episodes:
        c = e.calibration
        key = tuple(
            str(c.get(k, "?")) for k in ("rig_id", "calibration_id", "revision", "valid_from", "file", "sha256")
        )
        used.setdefault(key, []).append(e)
    rows = []
    for (rig, cid, rev, valid_from, file, sha), eps in sorted(used.items()):
        rel = f"calibration/{rig}/{file}"
        rows.append(
            [rig, cid, rev, valid_from, sha[:12], len(eps), rel if rel in f.calibration_files else "not shipped"]
        )
    lines += _table(["rig", "calibration id", "revision", "valid from", "sha256", "episodes", "in this export"], rows)
    return lines


def _loading(f: CardFacts) -> list[str]:
    sn = f.snippets
    return [
        "## Loading",
        "",
        "Run `python load_example.py` inside this folder (offline); these parts are quoted from "
        "[load_example.py](load_example.py).",
        "",
        "```python",
        sn["preamble"],
        "",
        "",
        sn["normalize"],
        "```",
        "",
        "With tfds (RLDS):",
        "",
        "```python",
        sn["with_tfds"],
        "```",
        "",
        "With h5py:",
        "",
        "```python",
        sn["with_h5py"],
        "```",
    ]


_PLOT_TITLES = {
    "episode_length": "Episode length",
    "lag_per_check": "Lag per check",
    "flag_rate_per_task": "Flag rate per task",
    "action_statistics": "Action statistics",
}


def _plots(f: CardFacts) -> list[str]:
    available = plot_inputs(f)
    lines = ["## Plots", ""]
    for name, rel in PLOT_FILES.items():
        if name in available:
            lines.append(f"- [{_PLOT_TITLES[name]}]({rel})")
    return lines if len(lines) > 2 else [*lines, "No data to plot."]


def _notes(f: CardFacts) -> list[str]:
    lines = ["## Build notes", ""]
    return [*lines, *(f"- {n}" for n in f.notes)] if f.notes else [*lines, "The build left no notes."]


SECTIONS = (
    _overview,
    _robots,
    _tasks,
    _availability,
    _splits,
    _statistics,
    _checks,
    _language,
    _conventions,
    _calibration,
    _loading,
    _plots,
    _notes,
)


def card_markdown(facts: CardFacts) -> str:
    """The dataset card: every number computed from ``facts``; the same facts give the same bytes."""
    lines: list[str] = []
    for section in SECTIONS:
        lines += [*section(facts), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def draw_plots(inputs: Mapping[str, Mapping[str, Any]], export_dir: Path) -> dict[str, Path]:
    """Write the plots of ``inputs`` (:func:`tasks.card_facts.plot_inputs`) under ``export_dir``; name -> path."""
    writers = {
        "episode_length": plots.episode_lengths,
        "lag_per_check": plots.lag_per_check,
        "flag_rate_per_task": plots.flag_rate_per_task,
        "action_statistics": plots.action_statistics,
    }
    return {name: writers[name](out=Path(export_dir) / PLOT_FILES[name], **kwargs) for name, kwargs in inputs.items()}


def write_plots(facts: CardFacts, export_dir: Path) -> dict[str, Path]:
    """Write every plot that has data under ``export_dir`` (paths as in ``PLOT_FILES``); returns name -> path."""
    return draw_plots(plot_inputs(facts), export_dir)


def write_card(facts: CardFacts, export_dir: Path, *, plots_drawn: bool = False) -> Path:
    """Write the plots and ``dataset_card.md`` into the export folder (each atomically); returns the card's path.

    ``plots_drawn``: the plots of these facts are there already (drawn while the loaders ran), only the text is written.
    """
    if not plots_drawn:
        write_plots(facts, export_dir)
    path = Path(export_dir) / CARD_FILE
    write_bytes_atomic(path, card_markdown(facts).encode("utf-8"))
    return path
