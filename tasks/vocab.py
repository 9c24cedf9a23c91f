"""One vocabulary for keys, enums and fixed names (like ``rlds_types``): no scattered literals."""

from __future__ import annotations

import re
from enum import Enum

RAW_FORMAT = "raw-episode/1"
PROCESSED_FORMAT = "processed-episode/1"
EXPORT_FORMAT = "export-episode/1"

#: Pattern every ``episode_id`` and ``session_id`` must match (contract 1).
ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")

NS_PER_S = 1_000_000_000


class StreamKind(str, Enum):
    """Where a stream lives in a raw episode file."""

    OBSERVATION = "observations"
    ACTION = "actions"


class Encoding(str, Enum):
    """Image storage encodings of the raw contract."""

    RAW = "raw"
    PNG = "png"
    JPEG = "jpeg"


class ColorOrder(str, Enum):
    """Channel order of stored color images (OpenCV rigs write BGR)."""

    RGB = "rgb"
    BGR = "bgr"


class ModalityKind(str, Enum):
    """What kind of signal a modality is; decides decoding, alignment and export."""

    RGB = "rgb"
    DEPTH = "depth"
    VECTOR = "vector"


class Mount(str, Enum):
    """Camera mounting: static cameras carry ``T_base_camera``, wrist cameras ``T_ee_camera``."""

    STATIC = "static"
    WRIST = "wrist"


class Status(str, Enum):
    """Episode outcome in ``report.json``."""

    OK = "ok"
    FLAGGED = "flagged"
    REJECTED = "rejected"


class Severity(str, Enum):
    """What a failed check does to its episode."""

    REJECT = "reject"  # hard defect: never exported
    FLAG = "flag"  # goes to the review queue
    WARN = "warn"  # carried in the report only


class Check(str, Enum):
    """Names of validation checks as they appear in ``report.json``."""

    READABLE = "readable"
    EPISODE_ID = "episode_id"
    METADATA = "metadata"
    CALIBRATION = "calibration"
    ROBOT = "robot"
    REQUIRED_MODALITIES = "required_modalities"
    FINITE = "finite_values"
    BLACK_FRAMES = "black_frames"
    FT_SATURATION = "ft_saturation"
    SAMPLE_COUNT = "sample_count"
    MONOTONIC = "timestamps_monotonic"
    DISCREPANCY = "cross_modal_discrepancy"
    LONGEST_GAP = "longest_gap"
    CAUSALITY = "causality"
    TIMELINE = "timeline"
    INTERNAL = "internal_error"
    REVIEW = "review"
    # cross-modal consistency (flag, never reject)
    EE_PROJECTION = "ee_projection"
    FORCE_CONTACT_LAG = "force_contact_lag"
    JOINT_EE_VELOCITY = "joint_ee_velocity"
    DEPTH_FK = "depth_fk"
    CAMERA_ACTION_LAG = "camera_action_lag"
    JOINT_OFFSET = "joint_offset"
    # language
    INSTRUCTION = "instruction"
    TASK_MODALITIES = "task_modalities"


#: The cross-modal consistency checks (they flag for review, never reject).
CONSISTENCY_CHECKS = frozenset(
    c.value
    for c in (
        Check.EE_PROJECTION,
        Check.JOINT_OFFSET,
        Check.DEPTH_FK,
        Check.FORCE_CONTACT_LAG,
        Check.JOINT_EE_VELOCITY,
        Check.CAMERA_ACTION_LAG,
    )
)


class Stage(str, Enum):
    """Pipeline stages, in order. Cache folders and report keys use these names."""

    INGEST = "ingest"
    VALIDATE = "validate"
    ALIGN = "align"
    KINEMATICS = "kinematics"
    CONSISTENCY = "consistency"
    LANGUAGE = "language"
    PROCESS = "process"
    SPLITS = "splits"
    EXPORT_HDF5 = "export_hdf5"
    STATS = "stats"
    EXPORT_RLDS_EPISODE = "export_rlds_episode"
    EXPORT_RLDS = "export_rlds"
    EXPORT_LAYOUTS = "export_layouts"
    VERIFY_EPISODE = "verify_episode"
    VERIFY = "verify"
    PREVIEW = "preview"
    REPORT = "report"


class GripperPolarity(str, Enum):
    """Meaning of the gripper channel of ``action`` (Octo and Open X-Embodiment use 1 = open)."""

    OPEN_IS_1 = "open_is_1"
    CLOSED_IS_1 = "closed_is_1"


class ActionSource(str, Enum):
    """What the 7-D delta EE action is computed from."""

    MEASURED = "measured"  # FK of consecutive measured joint positions
    COMMANDED = "commanded"  # FK of the commanded joint target relative to the measured pose


class Split(str, Enum):
    """Dataset splits."""

    TRAIN = "train"
    VAL = "val"
    TEST = "test"


# Metadata keys (contract 1.1).
META_REQUIRED = ("episode_id", "task_id", "robot", "rig_id", "operator_id", "success", "recorded_at")
