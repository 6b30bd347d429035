"""Which numbers of a message make the state or the action: default fields per type, or any field by path.

A topic is given as `TOPIC` (the type's default fields below) or `TOPIC:FIELD,FIELD` (ROS 2 topic
names cannot contain ':'). A field is a dotted path into the message, with numbers for sequence
items: `twist.linear.x`, `pose.pose.position`, `points.0.positions`. Whatever it names is flattened
into numbers in definition order (a Vector3 gives x, y, z; a header and strings are skipped).
JointState's `position`, `velocity` and `effort` are reordered by joint name.
"""

from __future__ import annotations

import numpy as np

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_FIELDS = ("position", "velocity", "effort")
DEFAULT_FIELDS = {
    JOINT_STATE: ("position",),
    "std_msgs/msg/Float64MultiArray": ("data",),
    "std_msgs/msg/Float32MultiArray": ("data",),
    "geometry_msgs/msg/Twist": ("linear", "angular"),
    "geometry_msgs/msg/TwistStamped": ("twist.linear", "twist.angular"),
    "nav_msgs/msg/Odometry": (
        "pose.pose.position",
        "pose.pose.orientation",
        "twist.twist.linear",
        "twist.twist.angular",
    ),
    "geometry_msgs/msg/Pose": ("position", "orientation"),
    "geometry_msgs/msg/PoseStamped": ("pose.position", "pose.orientation"),
    "sensor_msgs/msg/Joy": ("axes",),
    "trajectory_msgs/msg/JointTrajectory": ("points.0.positions",),
}
WHOLE = ""  # the whole message (header skipped): the default of any other type


def parse_topic(spec: str) -> tuple[str, tuple[str, ...]]:
    """`/odom:twist.twist.linear.x,pose.pose.position` -> ("/odom", ("twist.twist.linear.x", ...))."""
    topic, _, fields = spec.partition(":")
    return topic, tuple(f.strip() for f in fields.split(",") if f.strip())


def fields_of(msgtype: str, fields: tuple[str, ...], with_velocity: bool = False) -> tuple[str, ...]:
    if fields:
        return fields
    if msgtype == JOINT_STATE and with_velocity:
        return ("position", "velocity")
    return DEFAULT_FIELDS.get(msgtype, (WHOLE,))


def extract(msg, path: str) -> list[float]:
    """The numbers at `path` in `msg`; ValueError naming the part that does not exist."""
    value = msg
    for part in path.split(".") if path else ():
        if part.isdigit():
            try:
                value = value[int(part)]
            except (IndexError, TypeError):
                raise ValueError(f"field {path!r}: no item {part}") from None
        elif hasattr(value, part):
            value = getattr(value, part)
        else:
            raise ValueError(f"field {path!r}: no {part!r} in {type(value).__name__}")
    return _flatten(value)


def _flatten(value) -> list[float]:
    if isinstance(value, (bool, int, float, np.number, np.bool_)):
        return [float(value)]
    if isinstance(value, np.ndarray):
        return value.astype(np.float64).ravel().tolist() if value.dtype.kind in "biuf" else []
    if isinstance(value, (list, tuple)):
        return [x for v in value for x in _flatten(v)]
    if hasattr(value, "__dataclass_fields__"):  # a rosbags message
        return [x for name in value.__dataclass_fields__ if name != "header" for x in _flatten(getattr(value, name))]
    return []  # strings, times: not state


def header_stamp(msg) -> int:
    """The header stamp in ns, 0 when there is none (the caller then takes the bag's receive time)."""
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
