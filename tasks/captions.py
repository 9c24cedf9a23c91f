"""Tier 3: keyframe captions from a VLM onto the control timeline.

Per step: the most recent caption at or before it whose confidence reaches the floor (a caption
without a confidence counts as confident), its age in seconds and the model that wrote it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tasks.annotations import Caption


@dataclass(frozen=True)
class StepCaption:
    """Tier 3 per control step."""

    text: np.ndarray  # (T,) object array of str, "" before the first usable caption
    age_s: np.ndarray  # (T,) float32 step time minus caption time, NaN where none
    model: np.ndarray  # (T,) object array of str
    confidence: np.ndarray  # (T,) float32, NaN where none or not given
    mask: np.ndarray  # (T,) bool: a caption applies


def caption_per_step(
    captions: Sequence[Caption], step_s: np.ndarray, min_confidence: float
) -> tuple[StepCaption, dict]:
    """The latest usable caption at or before each step.

    Args:
        captions: The episode's captions, any order.
        step_s: (T,) step times in seconds from ``recorded_at``.
        min_confidence: Captions below this confidence are left out (and counted).

    Returns:
        The per-step caption and a summary: ``captions``, ``below_confidence``, ``models``, ``steps_covered``.
    """
    step_s = np.asarray(step_s, dtype=np.float64)  # (T,)
    usable = sorted(
        (c for c in captions if c.confidence is None or c.confidence >= min_confidence), key=lambda c: (c.t_s, c.line)
    )
    times = np.array([c.t_s for c in usable], dtype=np.float64)  # (K,)
    idx = np.searchsorted(times, step_s, side="right") - 1  # (T,) latest at or before
    have = idx >= 0
    pick = np.maximum(idx, 0)
    text = np.array([usable[i].text if h else "" for i, h in zip(pick, have, strict=True)], dtype=object)
    model = np.array([usable[i].model if h else "" for i, h in zip(pick, have, strict=True)], dtype=object)
    conf = np.array(
        [
            usable[i].confidence if h and usable[i].confidence is not None else np.nan
            for i, h in zip(pick, have, strict=True)
        ],
        dtype=np.float32,
    )
    age = np.where(have, step_s - (times[pick] if len(times) else 0.0), np.nan).astype(np.float32)
    summary = {
        "captions": len(captions),
        "below_confidence": len(captions) - len(usable),
        "min_confidence": min_confidence,
        "models": sorted({c.model for c in captions}),
        "steps_covered": int(have.sum()),
    }
    return StepCaption(text, age, model, conf, have), summary
