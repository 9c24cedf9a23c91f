"""Language of the simulated task: Tier 1 instructions, Tier 2 narrations, Tier 3 captions.

Names map to what is rendered (a "red block" is a red box), narrations use the project's
phase vocabulary with each annotator's own bias and jitter on the boundaries, and the
captioner is a model: mostly right, sometimes wrong with low confidence.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Object name -> (albedo RGB, cube?). No pink or purple: that is the gripper marker's hue.
OBJECTS: dict[str, tuple[tuple[float, float, float], bool]] = {
    "red block": ((196.0, 38.0, 34.0), False),
    "green block": ((46.0, 150.0, 64.0), False),
    "yellow cube": ((228.0, 196.0, 40.0), True),
    "orange block": ((232.0, 118.0, 30.0), False),
    "blue cube": ((40.0, 84.0, 200.0), True),
}
#: Target name -> albedo of the flat pad it names.
TARGETS: dict[str, tuple[float, float, float]] = {
    "blue coaster": (52.0, 92.0, 186.0),
    "green mat": (60.0, 140.0, 80.0),
    "yellow pad": (222.0, 200.0, 70.0),
    "black tray": (38.0, 38.0, 42.0),
}
TEMPLATES = {
    "pick_place/0": "pick up the {object} and place it on the {target}",
    "pick_place/1": "put the {object} on the {target}",
    "pick_place/2": "move the {object} onto the {target}",
    "pick_place/3": "place the {object} on top of the {target}",
}
#: Narration vocabulary per phase (retreat is not narrated).
NARRATION = {
    "reach": "reach toward the {object}",
    "close": "close gripper on {object}",
    "lift": "lift {object} to height",
    "transport": "transport {object} toward {target}",
    "lower": "lower {object} onto {target}",
    "open": "open gripper",
}
CAPTIONS = {
    "idle": "the robot arm waits above the table next to the {object}",
    "reach": "the arm moves toward the {object} on the table",
    "close": "the gripper closes around the {object}",
    "lift": "the arm lifts the {object} off the table",
    "transport": "the arm carries the {object} toward the {target}",
    "lower": "the arm lowers the {object} onto the {target}",
    "open": "the gripper opens and releases the {object}",
    "retreat": "the arm moves away from the {object} on the {target}",
    "missed": "the {object} lies next to the {target}, not on it",
}
ANNOTATORS = ("ann-kim", "ann-lee", "ann-ortiz")
CAPTION_MODEL = "sim-captioner-v0"


def pick_slots(rng: np.random.Generator) -> dict[str, str]:
    """An object and a target of different colors."""
    while True:
        obj = str(rng.choice(list(OBJECTS)))
        target = str(rng.choice(list(TARGETS)))
        if obj.split()[0] != target.split()[0]:
            return {"object": obj, "target": target}


def instruction(rng: np.random.Generator, slots: dict[str, str]) -> tuple[str, str]:
    """Tier 1: (template_id, sentence)."""
    tid = str(rng.choice(list(TEMPLATES)))
    return tid, TEMPLATES[tid].format(**slots)


def narrations(
    rng: np.random.Generator, phases: dict[str, tuple[float, float]], slots: dict[str, str]
) -> list[dict[str, Any]]:
    """Tier 2 from one or two annotators; ``phases`` in seconds from ``recorded_at``."""
    names = list(NARRATION)
    bounds = np.array([phases[n][0] for n in names] + [phases[names[-1]][1]])  # (7,) true boundaries
    who = rng.choice(ANNOTATORS, size=1 + int(rng.random() < 0.5), replace=False)
    out = []
    for annotator in who:
        # Each annotator presses the key early or late in their own way, plus per-boundary noise.
        b = bounds + rng.normal(0.0, 0.08) + rng.normal(0.0, 0.06, bounds.shape)
        b = np.maximum.accumulate(np.maximum(b, 0.0))
        for i, name in enumerate(names):
            start, end = float(b[i]), float(max(b[i + 1], b[i] + 0.05))
            out.append(
                {
                    "annotator_id": str(annotator),
                    "start_s": round(start, 3),
                    "end_s": round(end, 3),
                    "text": NARRATION[name].format(**slots),
                }
            )
    return out


def captions(
    rng: np.random.Generator,
    phases: dict[str, tuple[float, float]],
    end_s: float,
    slots: dict[str, str],
    success: bool,
) -> list[dict[str, Any]]:
    """Tier 3 at 1 Hz: the phase seen at each second, occasionally a confident-sounding error."""
    out = []
    for k in range(int(np.floor(end_s)) + 1):
        t = float(k)
        key = "idle"
        for name, (a, _) in phases.items():
            if t >= a:
                key = name
        if key == "retreat" and not success:
            key = "missed"
        fill = dict(slots)
        confidence = float(rng.uniform(0.6, 0.95))
        if rng.random() < 0.06:  # the captioner gets a color wrong, and is less sure about it
            others = [o for o in OBJECTS if o != slots["object"]]
            fill["object"] = str(rng.choice(others))
            confidence = float(rng.uniform(0.3, 0.5))
        out.append(
            {
                "model": CAPTION_MODEL,
                "t_s": t,
                "text": CAPTIONS[key].format(**fill),
                "confidence": round(confidence, 2),
            }
        )
    return out
