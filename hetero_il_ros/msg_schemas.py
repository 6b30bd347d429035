"""Type definitions of the hetero_il_msgs messages for the bag code (rosbags), from one source.

The bag reader/writer (rosbags) and the ROS nodes (rclpy) must agree on the wire format. rclpy
uses the generated hetero_il_msgs package; rosbags needs the same definitions as text. Both are
taken from the same .msg files: the installed copy when there is one (the one rclpy was built
from), else the repository's msg_schemas/hetero_il_msgs/msg. Pure Python: no rclpy import, so the
offline tools work without a ROS runtime.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

PACKAGE = "hetero_il_msgs"

DEMO_SAMPLE = "hetero_il_msgs/msg/DemoSample"
OPTIMALITY_LABEL = "hetero_il_msgs/msg/OptimalityLabel"
SAMPLE_SCORE = "hetero_il_msgs/msg/SampleScore"
DEMONSTRATION_CHUNK = "hetero_il_msgs/msg/DemonstrationChunk"
INGEST_REPORT = "hetero_il_msgs/msg/IngestReport"
INGEST_SUMMARY = "hetero_il_msgs/msg/IngestSummary"
DEMONSTRATOR_EXPERTISE = "hetero_il_msgs/msg/DemonstratorExpertise"
FLEET_EXPERTISE = "hetero_il_msgs/msg/FleetExpertise"
SCORE_CHUNK = "hetero_il_msgs/msg/ScoreChunk"
SCORER_STATUS = "hetero_il_msgs/msg/ScorerStatus"
ALIGNMENT_SAMPLE = "hetero_il_msgs/msg/AlignmentSample"
TRAINER_PROGRESS = "hetero_il_msgs/msg/TrainerProgress"

MESSAGE_TYPES: tuple[str, ...] = (
    DEMO_SAMPLE,
    OPTIMALITY_LABEL,
    SAMPLE_SCORE,
    DEMONSTRATION_CHUNK,
    INGEST_REPORT,
    INGEST_SUMMARY,
    DEMONSTRATOR_EXPERTISE,
    FLEET_EXPERTISE,
    SCORE_CHUNK,
    SCORER_STATUS,
    ALIGNMENT_SAMPLE,
    TRAINER_PROGRESS,
)

# The repository copy, next to the hetero_il_ros package (only exists in a source checkout).
REPO_MSG_DIR = Path(__file__).resolve().parent.parent / "msg_schemas" / PACKAGE / "msg"


def candidate_msg_dirs() -> list[Path]:
    """Where the .msg files are looked for, in order of preference.

    Installed copies come first because they are what rclpy's generated classes were built from:
    the venv prefix (scripts/setup.sh installs there), then every AMENT_PREFIX_PATH entry (where
    colcon installs on a real ROS install), then the repository's sources as a fallback.
    """
    prefixes = [sys.prefix]
    prefixes += [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    dirs: list[Path] = []
    for prefix in prefixes:
        d = Path(prefix) / "share" / PACKAGE / "msg"
        if d not in dirs:
            dirs.append(d)
    if REPO_MSG_DIR not in dirs:
        dirs.append(REPO_MSG_DIR)
    return dirs


def msg_dir() -> Path:
    """The first directory of candidate_msg_dirs() that holds .msg files.

    Raises FileNotFoundError naming every place looked at, so a missing build is obvious.
    """
    dirs = candidate_msg_dirs()
    for d in dirs:
        if d.is_dir() and any(d.glob("*.msg")):
            return d
    looked = "\n  ".join(str(d) for d in dirs)
    raise FileNotFoundError(
        f"no {PACKAGE} .msg files found; looked in:\n  {looked}\n"
        "run scripts/setup.sh to build and install the interfaces into the venv"
    )


@functools.cache
def typestore() -> Typestore:
    """A ROS 2 Jazzy rosbags typestore with every hetero_il_msgs message registered.

    All definitions are registered in one call so that nested types (IngestReport inside
    IngestSummary, ...) resolve whatever the file order. Cached: parsing is done once per process.
    """
    types = {}
    for path in sorted(msg_dir().glob("*.msg")):
        text = path.read_text(encoding="utf-8")
        types.update(get_types_from_msg(text, f"{PACKAGE}/msg/{path.stem}"))
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(types)
    return store
