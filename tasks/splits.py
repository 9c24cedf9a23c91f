"""Split assignment. PLACEHOLDER until stratified splits land (issue 6): a stable hash per episode."""

from __future__ import annotations

import hashlib

from tasks.vocab import Split

STAGE_VERSION = 1
METHOD = "placeholder-hash"  # named in report.json and splits.json so nobody mistakes it for stratified


def hash_split(episode_id: str, fractions: tuple[float, float, float]) -> Split:
    """Train/val/test by a uniform hash of the episode id: stable as the dataset grows."""
    u = int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "big") / 2**64
    if u < fractions[0]:
        return Split.TRAIN
    if u < fractions[0] + fractions[1]:
        return Split.VAL
    return Split.TEST
