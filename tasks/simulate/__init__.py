"""Rig simulator: the project's embedded default dataset and main test fixture.

``simulate(out, episodes=..., seed=...)`` writes a raw root, a calibration root and the
truth (``labels.json``) to the data contract: a Franka Panda picking a box up and placing
it on a pad, recorded by two or three differently messy rigs, with optional injected
faults (``FAULTS``; ``HARD_FAULTS`` must be rejected, ``SOFT_FAULTS`` are for later
consistency checks).
"""

from tasks.simulate.faults import FAULTS, HARD_FAULTS, SOFT_FAULTS
from tasks.simulate.writer import simulate

__all__ = ["FAULTS", "HARD_FAULTS", "SOFT_FAULTS", "simulate"]
