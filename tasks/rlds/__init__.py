"""RLDS export (TFDS) of the HDF5 export episodes, for Octo/OpenVLA-style loaders."""

from __future__ import annotations

from tasks.rlds.builder import (
    DEFAULT_IMAGE_SIZE,
    STAGE_VERSION,
    WRIST_IMAGE_SIZE,
    DatabuildRlds,
    RldsSpec,
    episode_files,
    features_dict,
    make_builder,
    read_back,
    read_episode,
    resize_depth,
    resize_rgb,
    spec_from_export,
    write_rlds,
)

__all__ = [
    "DEFAULT_IMAGE_SIZE",
    "STAGE_VERSION",
    "WRIST_IMAGE_SIZE",
    "DatabuildRlds",
    "RldsSpec",
    "episode_files",
    "features_dict",
    "make_builder",
    "read_back",
    "read_episode",
    "resize_depth",
    "resize_rgb",
    "spec_from_export",
    "write_rlds",
]
