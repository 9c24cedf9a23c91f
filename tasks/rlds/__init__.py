"""RLDS export (TFDS) of the HDF5 export episodes, for Octo/OpenVLA-style loaders.

The builder is in ``tasks.rlds.builder`` (importing it loads tensorflow_datasets, not tensorflow:
the records are framed by ``tasks.rlds.tfrecord``); this package module holds only what a build
needs without it, so a cached rebuild never pays for the import.
"""

from __future__ import annotations

#: Bumped when what the RLDS export writes changes (its cache key includes it).
STAGE_VERSION = 4  # 2: depth as a ZLIB tensor, metadata.json with the mask's names; 3: per-episode records;
# 4: PNGs at zlib's run-length strategy, depth streams by libdeflate

__all__ = ["STAGE_VERSION"]
