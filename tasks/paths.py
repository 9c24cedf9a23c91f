"""Where the project's own files are (conf/ ships the modality spec, robots and defaults)."""

from __future__ import annotations

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
CONF_ROOT = PROJECT_ROOT / "conf"
DEFAULT_PIPELINE = CONF_ROOT / "pipeline.yaml"
