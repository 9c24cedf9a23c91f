"""The dataset card's PNG plots (matplotlib, Agg canvas only: never a display, never pyplot's global state).

Each function takes plain data and an output path, writes the PNG atomically and returns the path. Every figure
is ``SIZE_PX`` pixels and carries no timestamp or software tag, so the same data gives the same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from tasks.atomic import atomic_path

DPI = 100
FIGSIZE_IN = (9.6, 5.4)
#: (width, height) of every PNG in pixels.
SIZE_PX = (round(FIGSIZE_IN[0] * DPI), round(FIGSIZE_IN[1] * DPI))
#: No Software/Creation Time chunk: the bytes depend on the data only.
PNG_METADATA: dict[str, str | None] = {"Software": None}
#: Colours of the episode statuses (matplotlib's default cycle, fixed so a status keeps its colour).
STATUS_COLORS = {"ok": "#1f77b4", "flagged": "#ff7f0e", "rejected": "#7f7f7f"}
_FALLBACK_COLORS = ("#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _figure() -> Figure:
    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, out: Path) -> Path:
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, metadata=PNG_METADATA)
    return out


def episode_lengths(lengths: Mapping[str, Sequence[int]], out: Path, *, control_hz: float) -> Path:
    """Histogram of episode lengths in control steps, stacked by group (e.g. status).

    Args:
        lengths: Group label -> steps of each of its episodes (groups with no episode are left out).
        out: The PNG to write.
        control_hz: Control rate, for the seconds axis.

    Returns:
        ``out``.

    Raises:
        ValueError: When there is no episode at all, or the control rate is not positive.
    """
    groups = {k: [int(v) for v in vs] for k, vs in lengths.items() if len(vs)}
    if not groups:
        raise ValueError("episode_lengths: no episode lengths to plot")
    if control_hz <= 0:
        raise ValueError(f"episode_lengths: control_hz must be > 0, got {control_hz}")
    everything = [v for vs in groups.values() for v in vs]
    lo, hi = min(everything), max(everything)
    bins = np.linspace(lo - 0.5, hi + 0.5, min(30, hi - lo + 1) + 1)
    fig = _figure()
    ax = fig.add_subplot()
    colors = [STATUS_COLORS.get(k, _FALLBACK_COLORS[i % len(_FALLBACK_COLORS)]) for i, k in enumerate(groups)]
    labels = [f"{k} ({len(vs)})" for k, vs in groups.items()]
    ax.hist(list(groups.values()), bins=bins, stacked=True, color=colors, label=labels, edgecolor="white")
    ax.set_xlabel(f"episode length (control steps at {control_hz:g} Hz)")
    ax.set_ylabel("episodes")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"Episode length: {len(everything)} episodes, {lo}-{hi} steps, median {np.median(everything):g}")
    secondary = ax.secondary_xaxis("top", functions=(lambda s: s / control_hz, lambda t: t * control_hz))
    secondary.set_xlabel("seconds")
    ax.legend(loc="upper right")
    return _save(fig, out)


def lag_per_check(
    values_ms: Mapping[str, Sequence[float]], out: Path, *, thresholds_ms: Mapping[str, float] | None = None
) -> Path:
    """One row per lag-type check: each episode's value (ms) as a dot, the check's ``|lag|`` limit as red lines.

    Args:
        values_ms: Check name -> measured values in milliseconds (checks without a value are left out).
        out: The PNG to write.
        thresholds_ms: Check name -> the limit on ``|value|`` in ms (drawn at minus and plus it).

    Returns:
        ``out``.

    Raises:
        ValueError: When no check has a finite value.
    """
    rows = {k: [float(v) for v in vs if math.isfinite(float(v))] for k, vs in values_ms.items()}
    rows = {k: vs for k, vs in rows.items() if vs}
    if not rows:
        raise ValueError("lag_per_check: no measured lag values to plot")
    thresholds_ms = thresholds_ms or {}
    fig = _figure()
    ax = fig.add_subplot()
    names = sorted(rows)
    for i, name in enumerate(names):
        vs = np.asarray(rows[name])
        jitter = (np.arange(vs.size) % 5 - 2) * 0.06  # deterministic spread so equal values stay visible
        ax.scatter(vs, np.full(vs.size, i) + jitter, s=18, color="#1f77b4", zorder=3)
        ax.plot([np.median(vs)] * 2, [i - 0.3, i + 0.3], color="black", linewidth=2, zorder=4)
        limit = thresholds_ms.get(name)
        if limit is not None and math.isfinite(limit):
            for x in (-abs(limit), abs(limit)):
                ax.plot([x, x], [i - 0.4, i + 0.4], color="#d62728", linewidth=1.5, zorder=2)
    ax.set_yticks(range(len(names)), [f"{n} (n={len(rows[n])})" for n in names])
    ax.set_ylim(-0.6, len(names) - 0.4)
    ax.axvline(0.0, color="#bbbbbb", linewidth=1, zorder=1)
    ax.set_xlabel("value (ms); black: median, red: the check's |value| limit")
    ax.set_title("Lag per check, one dot per episode")
    return _save(fig, out)


def flag_rate_per_task(counts: Mapping[str, tuple[int, int]], out: Path) -> Path:
    """Bar per task: flagged episodes as a percentage of its checked (not rejected) episodes.

    Args:
        counts: Task id -> ``(flagged, checked)``.
        out: The PNG to write.

    Returns:
        ``out``.

    Raises:
        ValueError: When there is no task with a checked episode, or flagged exceeds checked.
    """
    rows = {k: (int(f), int(n)) for k, (f, n) in sorted(counts.items()) if n > 0}
    if not rows:
        raise ValueError("flag_rate_per_task: no task with a checked episode")
    bad = sorted(k for k, (f, n) in rows.items() if not 0 <= f <= n)
    if bad:
        raise ValueError(f"flag_rate_per_task: flagged must be between 0 and checked; not so for {bad}")
    fig = _figure()
    ax = fig.add_subplot()
    names = list(rows)
    rates = [100.0 * f / n for f, n in rows.values()]
    bars = ax.bar(range(len(names)), rates, width=0.6 if len(names) > 2 else 0.3, color=STATUS_COLORS["flagged"])
    for bar, (f, n) in zip(bars, rows.values(), strict=True):
        ax.annotate(f"{f}/{n}", (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom")
    ax.set_xticks(
        range(len(names)), names, rotation=20 if len(names) > 4 else 0, ha="right" if len(names) > 4 else "center"
    )
    ax.set_ylim(0, max(100.0, max(rates) * 1.1))
    ax.set_ylabel("flagged (% of checked episodes)")
    ax.set_title("Flag rate per task")
    return _save(fig, out)


def action_statistics(
    blocks: Mapping[str, Mapping[str, Sequence[float]]],
    out: Path,
    *,
    names: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """One row of panels per key, one panel per dimension: q01-q99 range, mean and mean +- std.

    Args:
        blocks: Key (e.g. ``action``) -> its ``stats.json`` fields ``mean``, ``std``, ``q01``, ``q99`` (per dimension).
        out: The PNG to write.
        names: Key -> dimension names (default ``0, 1, ...``).

    Returns:
        ``out``.

    Raises:
        ValueError: On no key, a missing field, fields of different lengths, or names of the wrong length.
    """
    if not blocks:
        raise ValueError("action_statistics: no statistics to plot")
    names = names or {}
    fields = ("mean", "std", "q01", "q99")
    arrays: dict[str, dict[str, np.ndarray]] = {}
    for key, block in blocks.items():
        missing = [f for f in fields if f not in block]
        if missing:
            raise ValueError(f"action_statistics: key {key!r} lacks {missing}")
        arr = {f: np.asarray([np.nan if v is None else v for v in block[f]], dtype=np.float64) for f in fields}
        if len({a.shape for a in arr.values()}) != 1 or arr["mean"].ndim != 1:
            raise ValueError(f"action_statistics: key {key!r} has fields of different lengths")
        if key in names and len(names[key]) != arr["mean"].size:
            raise ValueError(f"action_statistics: {len(names[key])} names for {arr['mean'].size} dimensions of {key!r}")
        arrays[key] = arr
    cols = max(a["mean"].size for a in arrays.values())
    fig = _figure()
    grid = fig.subplots(len(arrays), cols, squeeze=False)
    for r, (key, a) in enumerate(arrays.items()):
        labels = list(names.get(key, [str(j) for j in range(a["mean"].size)]))
        for j in range(cols):
            ax = grid[r][j]
            if j >= a["mean"].size:
                ax.set_axis_off()
                continue
            mean, std = a["mean"][j], a["std"][j]
            ax.plot([0, 0], [a["q01"][j], a["q99"][j]], color="#7f7f7f", linewidth=6, solid_capstyle="butt")
            ax.errorbar([0], [mean], yerr=[[std], [std]], fmt="o", color="#1f77b4", capsize=4)
            ax.set_xticks([])
            ax.set_xlim(-1, 1)
            ax.set_title(labels[j], fontsize=9)
            ax.tick_params(axis="y", labelsize=7)
            if j == 0:
                ax.set_ylabel(key)
    fig.suptitle("Per-dimension statistics (train): grey q01-q99, blue mean +- std")
    return _save(fig, out)
