"""How well two texts agree: the per-step language relevance of narration vs caption.

A ``Similarity`` is any callable ``(a, b) -> float in [0, 1]``. The default is lexical: the
Jaccard overlap of the two texts' content words (lower-cased, stop words dropped, a plural
``s`` stripped). A sentence-embedding model can be plugged in later as another ``Similarity``
(cosine of the two embeddings mapped to [0, 1]) without touching the callers.
"""

from __future__ import annotations

import re
from collections.abc import Callable

import numpy as np

Similarity = Callable[[str, str], float]

STOP_WORDS = frozenset(
    "a an the of on in onto into to toward towards at by for from with and or it its is are be "
    "this that then up down off over under next".split()
)


def content_words(text: str) -> frozenset[str]:
    """Lower-cased words without stop words, a trailing plural ``s`` stripped (``cubes`` -> ``cube``)."""
    words = re.findall(r"[a-z0-9]+", text.lower())
    return frozenset(
        w[:-1] if len(w) > 3 and w.endswith("s") and not w.endswith("ss") else w for w in words if w not in STOP_WORDS
    )


def lexical_similarity(a: str, b: str) -> float:
    """Jaccard overlap of content words; 0.0 when either text has none."""
    wa, wb = content_words(a), content_words(b)
    if not wa or not wb:
        return 0.0
    return len(wa & wb) / len(wa | wb)


def relevance_per_step(
    narration: np.ndarray, caption: np.ndarray, similarity: Similarity = lexical_similarity
) -> np.ndarray:
    """Per step, how well the current narration and the current caption agree.

    Args:
        narration: (T,) str, "" where none.
        caption: (T,) str, "" where none.
        similarity: The text similarity.

    Returns:
        (T,) float32 in [0, 1]; NaN where either text is missing.
    """
    out = np.full(len(narration), np.nan, dtype=np.float32)  # (T,)
    memo: dict[tuple[str, str], float] = {}
    for t, (a, b) in enumerate(zip(narration, caption, strict=True)):
        if a and b:
            if (a, b) not in memo:
                memo[(a, b)] = float(similarity(a, b))
            out[t] = memo[(a, b)]
    return out
