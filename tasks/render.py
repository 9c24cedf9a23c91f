"""Episode video and contact sheet: every modality of one episode on one synchronized timeline.

``render_video`` draws one frame per control step of an ``EpisodeView`` (``tasks.episode_view``) as a
grid of panels (cameras with the projected end-effector marker, colorized depth with a legend in
metres, force and joint traces with a moving cursor, the gripper, contact and grasp events, the
Tier 1/2/3 language) and writes an H.264 MP4; ``contact_sheet`` writes a PNG of evenly spaced frames
and the traces. Pure: files in, files out, no Prefect.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import imageio.v3 as iio
import numpy as np

from tasks.atomic import atomic_path, write_bytes_atomic
from tasks.episode_view import EpisodeView, RenderError
from tasks.vocab import NS_PER_S

Rect = tuple[int, int, int, int]  # x, y, w, h in pixels

CELL = 240  # height of a camera / depth panel, px
PAD = 8
TITLE_H = 18
HEADER_H = 24
LEGEND_W = 72
GRIPPER_W = 96
FT_H = 110
JOINTS_H = 140
EVENTS_H = 50
LANGUAGE_H = 112
MIN_WIDTH = 800
FONT = cv2.FONT_HERSHEY_SIMPLEX
CRF = 18  # x264 constant rate factor: visually lossless for these flat panels

BG = (22, 22, 26)
PANEL_BG = (40, 40, 46)
TEXT = (232, 232, 232)
DIM = (150, 150, 160)
GRID = (78, 78, 88)
CURSOR = (255, 255, 255)
MARKER = (255, 230, 0)
CONTACT = (240, 150, 60)
GRASP = (90, 210, 120)
RELEASE = (230, 90, 200)
JOINT_COLORS = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)


def _ascii(text: str) -> str:
    return text.encode("ascii", "replace").decode("ascii")


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.42, color=TEXT, thick: int = 1) -> None:
    cv2.putText(img, _ascii(text), (int(org[0]), int(org[1])), FONT, scale, color, thick, cv2.LINE_AA)


def _text_width(text: str, scale: float = 0.42) -> int:
    return int(cv2.getTextSize(_ascii(text), FONT, scale, 1)[0][0])


def wrap_text(text: str, width_px: int, *, scale: float = 0.42, max_lines: int = 2) -> list[str]:
    """Greedy word wrap to ``width_px`` at the renderer's font; the last line ends in ``...`` when cut."""
    words, lines, line = text.split(), [], ""
    for word in words:
        cand = f"{line} {word}".strip()
        if _text_width(cand, scale) <= width_px or not line:
            line = cand
        else:
            lines.append(line)
            line = word
    if line:
        lines.append(line)
    if len(lines) > max_lines:
        lines = lines[:max_lines]
        while lines[-1] and _text_width(lines[-1] + " ...", scale) > width_px:
            lines[-1] = lines[-1].rsplit(" ", 1)[0] if " " in lines[-1] else lines[-1][:-1]
        lines[-1] += " ..."
    return lines


def _even(n: float) -> int:
    return max(2, int(round(n / 2.0)) * 2)


def fit_frame(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a frame to a panel's (w, h): nearest when enlarging (pixels stay visible), area when shrinking."""
    h, w = image.shape[:2]
    if (w, h) == tuple(size):
        return np.ascontiguousarray(image)
    interp = cv2.INTER_NEAREST if size[0] >= w and size[1] >= h else cv2.INTER_AREA
    return cv2.resize(np.ascontiguousarray(image), size, interpolation=interp)


def depth_range(depth: np.ndarray) -> tuple[float, float]:
    """Colour range of a depth stack: 1st to 99th percentile of its returns (> 0), metres."""
    sample = depth[:: max(1, depth.shape[0] // 32)]
    valid = sample[np.isfinite(sample) & (sample > 0)]
    if valid.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(valid, [1, 99]))
    return lo, max(hi, lo + 1e-3)


def colorize_depth(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB with OpenCV's turbo map (near blue, far red); holes black."""
    norm = np.clip((np.nan_to_num(depth) - lo) / (hi - lo), 0.0, 1.0)
    rgb = cv2.cvtColor(cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~(np.isfinite(depth) & (depth > 0))] = 0
    return rgb


def _legend(h: int, w: int, lo: float, hi: float) -> np.ndarray:
    """A vertical colour bar, far at the top, with 5 ticks labelled in metres."""
    img = np.full((h, w, 3), PANEL_BG, np.uint8)
    top, bottom, bar_w = 8, h - 8, 12
    ramp = np.linspace(1.0, 0.0, bottom - top)[:, None].repeat(bar_w, axis=1)  # far at the top
    img[top:bottom, 4 : 4 + bar_w] = colorize_depth(lo + ramp * (hi - lo) + 1e-9, lo, hi)
    for k in range(5):
        frac = k / 4
        y = int(round(bottom - 1 - frac * (bottom - top - 1)))
        cv2.line(img, (4 + bar_w, y), (8 + bar_w, y), TEXT, 1)
        _text(img, f"{lo + frac * (hi - lo):.2f} m", (10 + bar_w, y + 4), 0.35)
    return img


@dataclass
class _Trace:
    """A static plot of per-step series plus how to place the cursor on it."""

    rect: Rect
    background: np.ndarray  # (h, w, 3)
    series: np.ndarray  # (T, k)
    y_lo: float
    y_hi: float
    colors: tuple[tuple[int, int, int], ...]
    label: str
    unit: str
    left: int = 52
    top: int = 16
    bottom: int = 6

    def x(self, step: np.ndarray | float, T: int) -> np.ndarray:
        """Panel-relative x of a step."""
        w = self.rect[2] - self.left - 6
        return self.left + (np.asarray(step, dtype=np.float64) * (w - 1) / max(T - 1, 1) if T > 1 else w / 2)

    def y(self, value: np.ndarray) -> np.ndarray:
        """Panel-relative y of a value."""
        h = self.rect[3] - self.top - self.bottom
        return self.top + (self.y_hi - np.asarray(value, dtype=np.float64)) / (self.y_hi - self.y_lo) * (h - 1)


def _make_trace(
    rect: Rect, series: np.ndarray, label: str, unit: str, colors: Sequence[tuple[int, int, int]], view: EpisodeView
) -> _Trace:
    """Axes, the full series, contact bands and grasp lines, drawn once per episode."""
    _, _, w, h = rect
    finite = series[np.isfinite(series)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    margin = max(1e-6, 0.08 * (hi - lo))
    bg = np.full((h, w, 3), PANEL_BG, np.uint8)
    tr = _Trace(rect, bg, series, lo - margin, hi + margin, tuple(colors), label, unit)
    img, T = tr.background, view.steps
    x0, x1 = int(tr.left), int(tr.x(T - 1, T))
    y0, y1 = tr.top, h - tr.bottom - 1
    for a, b in view.contact_steps:
        if b > a:
            cv2.rectangle(img, (int(tr.x(a, T)), y0), (int(tr.x(b - 1, T)), y1), (70, 52, 38), -1)
    cv2.rectangle(img, (x0, y0), (x1, y1), GRID, 1)
    if tr.y_lo < 0 < tr.y_hi:
        yz = int(round(float(tr.y(0.0))))
        cv2.line(img, (x0, yz), (x1, yz), GRID, 1)
    for steps, color in ((view.grasp_close_steps, GRASP), (view.grasp_open_steps, RELEASE)):
        for s in steps:
            xs = int(round(float(tr.x(s, T))))
            cv2.line(img, (xs, y0), (xs, y1), color, 1)
    _text(img, f"{hi:.2f}", (4, y0 + 10), 0.35, DIM)
    _text(img, f"{lo:.2f}", (4, y1), 0.35, DIM)
    _text(img, f"{label} [{unit}]", (x0 + 4, 12), 0.4)
    xs = tr.x(np.arange(T), T)
    for k in range(series.shape[1]):
        ys = tr.y(series[:, k])
        ok = np.isfinite(ys)
        pts = np.stack([xs[ok], ys[ok]], axis=1).round().astype(np.int32).reshape(-1, 1, 2)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, colors[k % len(colors)], 1, cv2.LINE_AA)
    return tr


def _draw_cursor(canvas: np.ndarray, tr: _Trace, step: int, T: int, value_text: str) -> None:
    x, y, _, h = tr.rect
    xs = x + int(round(float(tr.x(step, T))))
    cv2.line(canvas, (xs, y + tr.top), (xs, y + h - tr.bottom - 1), CURSOR, 1)
    for k in range(tr.series.shape[1]):
        v = tr.series[step, k]
        if np.isfinite(v):
            cv2.circle(canvas, (xs, y + int(round(float(tr.y(v))))), 3, tr.colors[k % len(tr.colors)], -1, cv2.LINE_AA)
    _text(canvas, value_text, (x + tr.rect[2] - 8 - _text_width(value_text, 0.4), y + 12), 0.4)


# --- layout ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Frame size and where every panel goes.

    Attributes:
        width: Frame width, px (even).
        height: Frame height, px (even).
        panels: Panel name -> (x, y, w, h): ``header``, ``camera:<name>``, ``depth:<name>``,
            ``legend:<name>``, ``force_torque``, ``joint_positions``, ``events``, ``gripper``, ``language``.
    """

    width: int
    height: int
    panels: dict[str, Rect]


def panel_layout(view: EpisodeView) -> Layout:
    """The video frame's grid for this episode: only the modalities it has get a panel."""
    panels: dict[str, Rect] = {}
    y = HEADER_H + TITLE_H
    x = PAD
    for name, frames in view.cameras.items():
        w = _even(CELL * frames.shape[2] / frames.shape[1])
        panels[f"camera:{name}"] = (x, y, w, CELL)
        x += w + PAD
    for name, depth in view.depth.items():
        w = _even(CELL * depth.shape[2] / depth.shape[1])
        panels[f"depth:{name}"] = (x, y, w, CELL)
        panels[f"legend:{name}"] = (x + w + 4, y, LEGEND_W, CELL)
        x += w + 4 + LEGEND_W + PAD
    width = _even(max(x, MIN_WIDTH))
    panels["header"] = (PAD, 2, width - 2 * PAD, HEADER_H - 4)
    y = (y + CELL + PAD) if (view.cameras or view.depth) else HEADER_H
    grip = view.gripper_width is not None
    tw = width - 2 * PAD - (GRIPPER_W + PAD if grip else 0)
    y_traces = y
    if view.force_torque is not None:
        panels["force_torque"] = (PAD, y, tw, FT_H)
        y += FT_H + PAD
    if view.joint_positions is not None:
        panels["joint_positions"] = (PAD, y, tw, JOINTS_H)
        y += JOINTS_H + PAD
    panels["events"] = (PAD, y, tw, EVENTS_H)
    y += EVENTS_H + PAD
    if grip:
        panels["gripper"] = (PAD + tw + PAD, y_traces, GRIPPER_W, y - PAD - y_traces)
    panels["language"] = (PAD, y, width - 2 * PAD, LANGUAGE_H)
    y += LANGUAGE_H + PAD
    return Layout(width=width, height=_even(y), panels=panels)


def _sub(canvas: np.ndarray, rect: Rect) -> np.ndarray:
    x, y, w, h = rect
    return canvas[y : y + h, x : x + w]


class _Painter:
    """Everything drawn once per episode, and the per-step drawing on top of it."""

    def __init__(self, view: EpisodeView, layout: Layout) -> None:
        if view.steps == 0:
            raise RenderError(f"{view.source}: the episode has no steps (/timestamps_ns is empty); nothing to render")
        self.view, self.layout, self.T = view, layout, view.steps
        self.t_s = (view.timestamps_ns - view.timestamps_ns[0]).astype(np.float64) / NS_PER_S  # (T,)
        self.base = np.full((layout.height, layout.width, 3), BG, np.uint8)
        self.depth_ranges = {n: depth_range(d) for n, d in view.depth.items()}
        self.traces: dict[str, _Trace] = {}
        self._wrapped: dict[tuple[str, int], list[str]] = {}
        p = layout.panels
        for name, rect in p.items():
            if name.startswith(("camera:", "depth:")):
                _text(self.base, name.split(":", 1)[1], (rect[0], rect[1] - 5), 0.42)
            if name.startswith("legend:"):
                _sub(self.base, rect)[:] = _legend(rect[3], rect[2], *self.depth_ranges[name.split(":", 1)[1]])
        if view.force_torque is not None:
            force = np.linalg.norm(view.force_torque[:, :3], axis=1)[:, None]  # (T, 1)
            self.traces["force_torque"] = _make_trace(p["force_torque"], force, "|F|", "N", [CONTACT], view)
        if view.joint_positions is not None:
            self.traces["joint_positions"] = _make_trace(
                p["joint_positions"], view.joint_positions, "joint positions", "rad", JOINT_COLORS, view
            )
            tr = self.traces["joint_positions"]
            x = tr.left + 150
            for k, n in enumerate(view.joint_names):
                _text(tr.background, n.removeprefix("panda_"), (x, 12), 0.35, JOINT_COLORS[k % len(JOINT_COLORS)])
                x += _text_width(n.removeprefix("panda_"), 0.35) + 8
        for name, tr in self.traces.items():
            _sub(self.base, p[name])[:] = tr.background
        self._events_background(p["events"])
        if "gripper" in p:
            _sub(self.base, p["gripper"])[:] = PANEL_BG
            _text(self.base, "gripper", (p["gripper"][0] + 6, p["gripper"][1] + 14), 0.4)
        _sub(self.base, p["language"])[:] = PANEL_BG
        finite = view.gripper_width[np.isfinite(view.gripper_width)] if view.gripper_width is not None else None
        self.max_width = max(float(finite.max()), 1e-3) if finite is not None and finite.size else 1e-3

    def _events_background(self, rect: Rect) -> None:
        img, T, view = _sub(self.base, rect), self.T, self.view
        img[:] = PANEL_BG
        ref = _Trace(rect, img, np.zeros((T, 0)), 0.0, 1.0, (), "", "")
        self.events = ref
        x0, x1 = int(ref.left), int(ref.x(T - 1, T))
        yb = rect[3] - 12
        _text(img, "events", (4, 14), 0.4)
        cv2.line(img, (x0, yb), (x1, yb), GRID, 1)
        duration = float(self.t_s[-1]) if T > 1 else 0.0
        every = max(1, int(np.ceil(duration / 10)))
        for sec in range(0, int(duration) + 1, every):
            xs = int(round(float(ref.x(np.interp(sec, self.t_s, np.arange(T)), T))))
            cv2.line(img, (xs, yb), (xs, yb + 3), DIM, 1)
            _text(img, f"{sec}s", (xs + 2, rect[3] - 1), 0.3, DIM)
        if not view.has_events:
            _text(img, "no grasp/contact features in this file", (x0 + 6, yb - 8), 0.38, DIM)
            return
        for a, b in view.contact_steps:
            if b > a:
                cv2.rectangle(img, (int(ref.x(a, T)), yb - 14), (int(ref.x(b - 1, T)), yb - 7), CONTACT, -1)
        for steps, color, up in ((view.grasp_close_steps, GRASP, False), (view.grasp_open_steps, RELEASE, True)):
            for s in steps:
                xs = int(round(float(ref.x(s, T))))
                tip, base_y = (yb - 11, yb - 2) if up else (yb - 2, yb - 11)
                tri = np.array([[xs, tip], [xs - 5, base_y], [xs + 5, base_y]], np.int32)
                cv2.fillPoly(img, [tri], color, cv2.LINE_AA)
        legend = [("contact", CONTACT), ("grasp", GRASP), ("release", RELEASE)]
        x = x1 - 200
        for label, color in legend:
            cv2.rectangle(img, (x, 6), (x + 8, 14), color, -1)
            _text(img, label, (x + 11, 14), 0.35, DIM)
            x += 14 + _text_width(label, 0.35) + 8

    def _wrap(self, text: str, width: int) -> list[str]:
        key = (text, width)
        if key not in self._wrapped:
            self._wrapped[key] = wrap_text(text, width)
        return self._wrapped[key]

    def frame(self, i: int) -> np.ndarray:
        """The full frame at step ``i``: (height, width, 3) uint8 RGB."""
        view, p, T = self.view, self.layout.panels, self.T
        canvas = self.base.copy()
        hx, hy, _, _ = p["header"]
        head = f"{view.episode_id}   step {i + 1}/{T}   t = {self.t_s[i]:.2f} s   ({view.layout} file)"
        _text(canvas, head, (hx, hy + 14), 0.5)
        for name, frames in view.cameras.items():
            rect = p[f"camera:{name}"]
            _sub(canvas, rect)[:] = fit_frame(frames[i], (rect[2], rect[3]))
            uv = view.ee_pixels.get(name)
            if uv is not None and np.isfinite(uv[i]).all():
                sx, sy = rect[2] / frames.shape[2], rect[3] / frames.shape[1]
                px, py = (uv[i, 0] + 0.5) * sx - 0.5, (uv[i, 1] + 0.5) * sy - 0.5
                if 0 <= px < rect[2] and 0 <= py < rect[3]:
                    c = (rect[0] + int(round(px)), rect[1] + int(round(py)))
                    cv2.circle(canvas, c, 8, (0, 0, 0), 3, cv2.LINE_AA)
                    cv2.circle(canvas, c, 8, MARKER, 1, cv2.LINE_AA)
                    cv2.drawMarker(canvas, c, MARKER, cv2.MARKER_CROSS, 6, 1)
        for name, depth in view.depth.items():
            rect = p[f"depth:{name}"]
            _sub(canvas, rect)[:] = colorize_depth(fit_frame(depth[i], (rect[2], rect[3])), *self.depth_ranges[name])
        if "force_torque" in self.traces:
            f = float(self.traces["force_torque"].series[i, 0])
            _draw_cursor(canvas, self.traces["force_torque"], i, T, f"{f:.1f} N")
        if "joint_positions" in self.traces:
            _draw_cursor(canvas, self.traces["joint_positions"], i, T, "")
        self._events_cursor(canvas, i)
        if "gripper" in p:
            self._gripper(canvas, p["gripper"], i)
        self._language(canvas, p["language"], i)
        return canvas

    def _events_cursor(self, canvas: np.ndarray, i: int) -> None:
        rect, T, view = self.layout.panels["events"], self.T, self.view
        xs = rect[0] + int(round(float(self.events.x(i, T))))
        cv2.line(canvas, (xs, rect[1] + 18), (xs, rect[1] + rect[3] - 9), CURSOR, 1)
        state = []
        if any(a <= i < b for a, b in view.contact_steps):
            state.append(("IN CONTACT", CONTACT))
        if view.gripper_closed is not None and view.gripper_closed[i]:
            state.append(("GRASPING", GRASP))
        x = rect[0] + 70
        for label, color in state:
            _text(canvas, label, (x, rect[1] + 14), 0.4, color)
            x += _text_width(label, 0.4) + 12

    def _gripper(self, canvas: np.ndarray, rect: Rect, i: int) -> None:
        x, y, w, h = rect
        width = float(self.view.gripper_width[i])
        top, bottom = y + 24, y + h - 40
        bx0, bx1 = x + w // 2 - 14, x + w // 2 + 14
        cv2.rectangle(canvas, (bx0, top), (bx1, bottom), GRID, 1)
        closed = self.view.gripper_closed[i] if self.view.gripper_closed is not None else None
        color = GRASP if closed else (120, 170, 230)
        if np.isfinite(width):
            frac = float(np.clip(width / self.max_width, 0.0, 1.0))
            fill_top = int(round(bottom - frac * (bottom - top)))
            cv2.rectangle(canvas, (bx0 + 2, fill_top), (bx1 - 2, bottom - 1), color, -1)
            _text(canvas, f"{width * 1000:.1f} mm", (x + 6, y + h - 22), 0.4)
        state = "n/a" if closed is None else ("closed" if closed else "open")
        _text(canvas, state, (x + 6, y + h - 6), 0.42, color if closed is not None else DIM)

    def _language(self, canvas: np.ndarray, rect: Rect, i: int) -> None:
        x, y, w, _ = rect
        view = self.view
        rows = (
            ("T1 instruction", view.instruction),
            ("T2 narration", view.narration[i]),
            ("T3 caption", view.caption[i]),
        )
        yy = y + 16
        for label, text in rows:
            _text(canvas, label, (x + 6, yy), 0.42, DIM)
            lines = self._wrap(text, w - 140) if text else ["-"]
            for line in lines:
                _text(canvas, line, (x + 130, yy), 0.42)
                yy += 17
            yy += 2


# --- outputs ---------------------------------------------------------------------------------------


def control_rate_hz(timestamps_ns: np.ndarray) -> float:
    """The control rate from the step times: 1 / median step interval, Hz (rounded to 1e-6).

    Raises:
        ValueError: fewer than two steps, or steps not increasing.
    """
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if ts.shape[0] < 2:
        raise ValueError(f"{ts.shape[0]} step(s): the control rate needs two; pass fps")
    dt = float(np.median(np.diff(ts)))
    if dt <= 0:
        raise ValueError("timestamps_ns do not increase: no control rate; pass fps")
    return round(NS_PER_S / dt, 6)


def render_frames(view: EpisodeView, steps: Iterable[int] | None = None) -> Iterable[np.ndarray]:
    """The video's frames, one (height, width, 3) uint8 RGB per step (all steps by default), lazily."""
    painter = _Painter(view, panel_layout(view))
    for i in range(view.steps) if steps is None else steps:
        yield painter.frame(int(i))


def render_video(view: EpisodeView, out_path: Path, *, fps: float | None = None, crf: int = CRF) -> dict[str, Any]:
    """Write the episode as an H.264 MP4 (libx264, yuv420p), one frame per control step, atomically.

    Args:
        view: The episode.
        out_path: Where the MP4 goes (written under a temporary name, then renamed).
        fps: Frames per second; default the control rate (``control_rate_hz``), so the video runs in real time.
        crf: x264 constant rate factor (lower is better quality).

    Returns:
        ``path``, ``frames``, ``fps``, ``duration_s`` (frames / fps), ``width``, ``height`` and
        ``panels`` (name -> (x, y, w, h), see ``Layout``).

    Raises:
        RenderError: the episode has no steps, or its rate cannot be found and ``fps`` is not given.
    """
    out_path = Path(out_path)
    if fps is None:
        try:
            fps = control_rate_hz(view.timestamps_ns)
        except ValueError as exc:
            raise RenderError(f"{view.source}: /timestamps_ns: {exc}") from exc
    if not fps > 0:
        raise RenderError(f"fps must be positive, got {fps}")
    layout = panel_layout(view)
    painter = _Painter(view, layout)
    with atomic_path(out_path) as tmp, iio.imopen(tmp, "w", plugin="FFMPEG", extension=".mp4") as f:
        writer = f.legacy_get_writer(
            fps=float(fps),
            codec="libx264",
            pixelformat="yuv420p",
            quality=None,
            macro_block_size=2,
            ffmpeg_log_level="error",
            output_params=["-crf", str(int(crf)), "-preset", "veryfast", "-f", "mp4"],
        )
        with writer:
            for i in range(view.steps):
                writer.append_data(painter.frame(i))
    return {
        "path": str(out_path),
        "frames": view.steps,
        "fps": float(fps),
        "duration_s": view.steps / float(fps),
        "width": layout.width,
        "height": layout.height,
        "panels": dict(layout.panels),
    }


def sheet_steps(T: int, frames: int) -> list[int]:
    """``frames`` evenly spaced steps from the first to the last (fewer when the episode is shorter)."""
    if T <= 0 or frames <= 0:
        return []
    return sorted({int(round(s)) for s in np.linspace(0, T - 1, min(frames, T))})


def contact_sheet(view: EpisodeView, out_path: Path, *, frames: int = 6, thumb_h: int = 120) -> dict[str, Any]:
    """One PNG: ``frames`` evenly spaced frames of every camera and depth map, then the traces, atomically.

    Args:
        view: The episode.
        out_path: Where the PNG goes.
        frames: How many steps to show.
        thumb_h: Thumbnail height, px.

    Returns:
        ``path``, ``width``, ``height``, ``steps`` (the steps shown) and ``panels`` (name -> rect):
        ``camera:<name>`` / ``depth:<name>`` (one row of thumbnails each), ``force_torque``, ``joint_positions``.
    """
    if view.steps == 0:
        raise RenderError(f"{view.source}: the episode has no steps (/timestamps_ns is empty); nothing to render")
    steps = sheet_steps(view.steps, frames)
    label_w = 120
    rows = [(f"camera:{n}", a) for n, a in view.cameras.items()] + [(f"depth:{n}", a) for n, a in view.depth.items()]
    widths = {n: _even(thumb_h * a.shape[2] / a.shape[1]) for n, a in rows}
    col_w = max(widths.values(), default=thumb_h)
    width = _even(max(label_w + len(steps) * (col_w + PAD) + PAD, MIN_WIDTH))
    panels: dict[str, Rect] = {}
    y = HEADER_H + TITLE_H
    for name, _ in rows:
        panels[name] = (label_w, y, len(steps) * (col_w + PAD) - PAD, thumb_h)
        y += thumb_h + PAD
    tw = width - 2 * PAD
    for name, present, h in (
        ("force_torque", view.force_torque is not None, FT_H),
        ("joint_positions", view.joint_positions is not None, JOINTS_H),
    ):
        if present:
            panels[name] = (PAD, y, tw, h)
            y += h + PAD
    height = _even(y + PAD)
    img = np.full((height, width, 3), BG, np.uint8)
    _text(img, f"{view.episode_id}: {view.instruction}"[:160], (PAD, 16), 0.5)
    t_s = (view.timestamps_ns - view.timestamps_ns[0]).astype(np.float64) / NS_PER_S
    for k, s in enumerate(steps):
        _text(img, f"step {s} / {t_s[s]:.1f} s", (label_w + k * (col_w + PAD), HEADER_H + TITLE_H - 5), 0.38, DIM)
    for name, arr in rows:
        x, y0, _, _ = panels[name]
        _text(img, name.split(":", 1)[1], (PAD, y0 + thumb_h // 2), 0.42)
        lo_hi = depth_range(arr) if name.startswith("depth:") else None
        for k, s in enumerate(steps):
            size = (widths[name], thumb_h)
            tile = fit_frame(arr[s], size)
            if lo_hi is not None:
                tile = colorize_depth(tile, *lo_hi)
            else:
                uv = view.ee_pixels.get(name.split(":", 1)[1])
                if uv is not None and np.isfinite(uv[s]).all():
                    sx, sy = size[0] / arr.shape[2], size[1] / arr.shape[1]
                    c = (int(round((uv[s, 0] + 0.5) * sx - 0.5)), int(round((uv[s, 1] + 0.5) * sy - 0.5)))
                    tile = np.ascontiguousarray(tile)
                    cv2.circle(tile, c, 6, MARKER, 1, cv2.LINE_AA)
            xk = x + k * (col_w + PAD)
            img[y0 : y0 + thumb_h, xk : xk + size[0]] = tile
    for name, series, label, unit, colors in (
        ("force_torque", None, "|F|", "N", [CONTACT]),
        ("joint_positions", view.joint_positions, "joint positions", "rad", JOINT_COLORS),
    ):
        if name not in panels:
            continue
        if name == "force_torque":
            series = np.linalg.norm(view.force_torque[:, :3], axis=1)[:, None]
        tr = _make_trace(panels[name], series, label, unit, colors, view)
        for s in steps:
            xs = int(round(float(tr.x(s, view.steps))))
            cv2.line(tr.background, (xs, tr.top), (xs, tr.rect[3] - tr.bottom - 1), DIM, 1)
        _sub(img, panels[name])[:] = tr.background
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RenderError(f"{out_path}: PNG encoding failed")
    write_bytes_atomic(Path(out_path), png.tobytes())
    return {"path": str(out_path), "width": width, "height": height, "steps": steps, "panels": panels}
