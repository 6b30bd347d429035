"""Generic robot bags: the state on one topic, the action on another, paired by time.

States: sensor_msgs/JointState (positions, optionally velocities, reordered by joint name, since
the order may change between messages) or std_msgs Float32/Float64MultiArray. Actions: std_msgs
Float32/Float64MultiArray, geometry_msgs/Twist, or sensor_msgs/JointState (positions). Each action
is paired with the state before it ("previous": what the operator saw) or the nearest one, within
a tolerance; the message header stamp is used where there is one, else the bag's receive time.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from hetero_il_ros.bag_io.reader import BagReadError, DemoRecording

STATE_TYPES = ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
ACTION_TYPES = (
    "std_msgs/msg/Float64MultiArray",
    "std_msgs/msg/Float32MultiArray",
    "geometry_msgs/msg/Twist",
    "sensor_msgs/msg/JointState",
)


def _stamp(msg, log_time: int) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        return log_time
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _action_vector(msg, msgtype: str) -> np.ndarray:
    if msgtype == "geometry_msgs/msg/Twist":
        return np.array([msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z])
    if msgtype == "sensor_msgs/msg/JointState":
        return np.asarray(msg.position, np.float64)
    return np.asarray(msg.data, np.float64)


def read_generic_bag(
    path: str | Path,
    state_topic: str,
    action_topic: str,
    demonstrator_id: str,
    joint_names: Sequence[str] = (),
    with_velocity: bool = False,
    pairing: str = "previous",
    tolerance_s: float = 0.05,
) -> DemoRecording:
    if pairing not in ("previous", "nearest"):
        raise ValueError(f"pairing must be 'previous' or 'nearest', got {pairing!r}")
    path = Path(path)
    if not path.exists():
        raise BagReadError(f"{path}: no such bag")
    problems: list[str] = []
    states: list[np.ndarray] = []
    state_t: list[int] = []
    actions: list[np.ndarray] = []
    action_t: list[int] = []
    names = list(joint_names)
    bad_state = 0
    try:
        with AnyReader([path]) as reader:
            by_topic = {c.topic: c for c in reader.connections}
            for topic, kinds in ((state_topic, STATE_TYPES), (action_topic, ACTION_TYPES)):
                if topic not in by_topic:
                    raise BagReadError(f"{path}: no topic {topic}; the bag has {', '.join(sorted(by_topic))}")
                if by_topic[topic].msgtype not in kinds:
                    raise BagReadError(
                        f"{path}: topic {topic} carries {by_topic[topic].msgtype}; supported here: {', '.join(kinds)}"
                    )
            conns = [by_topic[state_topic], by_topic[action_topic]]
            for conn, log_time, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == state_topic:
                    if conn.msgtype == "sensor_msgs/msg/JointState":
                        if not names:
                            names = list(msg.name)
                        index = {n: i for i, n in enumerate(msg.name)}
                        if any(n not in index for n in names):
                            bad_state += 1
                            continue
                        order = [index[n] for n in names]
                        vec = np.asarray(msg.position, np.float64)[order]
                        if with_velocity:
                            vec = np.concatenate([vec, np.asarray(msg.velocity, np.float64)[order]])
                    else:
                        vec = np.asarray(msg.data, np.float64)
                    states.append(vec)
                    state_t.append(_stamp(msg, log_time))
                else:
                    actions.append(_action_vector(msg, conn.msgtype))
                    action_t.append(_stamp(msg, log_time))
    except BagReadError:
        raise
    except Exception as err:
        raise BagReadError(f"{path}: unreadable ({type(err).__name__}: {err})") from None
    if bad_state:
        problems.append(f"{bad_state} state messages lack some of the joints {names}")
    if not states or not actions:
        raise BagReadError(f"{path}: {len(states)} state and {len(actions)} action messages: nothing to pair")
    s_dim = max(set(map(len, states)), key=[len(s) for s in states].count)
    a_dim = max(set(map(len, actions)), key=[len(a) for a in actions].count)
    s_ok = np.array([len(s) == s_dim for s in states])
    a_ok = np.array([len(a) == a_dim for a in actions])
    if not s_ok.all() or not a_ok.all():
        problems.append(f"{(~s_ok).sum()} states and {(~a_ok).sum()} actions of an odd length dropped")
    st = np.array([s for s, ok in zip(states, s_ok, strict=True) if ok])
    stt = np.array(state_t, np.int64)[s_ok]
    order = np.argsort(stt, kind="stable")
    st, stt = st[order], stt[order]
    at = np.array([a for a, ok in zip(actions, a_ok, strict=True) if ok])
    att = np.array(action_t, np.int64)[a_ok]
    idx = pair_by_time(stt, att, pairing, int(tolerance_s * 1e9))
    paired = idx >= 0
    if (~paired).any():
        problems.append(f"{(~paired).sum()} actions had no state within {tolerance_s} s ({pairing}) and were dropped")
    n = int(paired.sum())
    return DemoRecording(
        path,
        demonstrator_id,
        st[idx[paired]].astype(np.float32),
        at[paired].astype(np.float32),
        np.zeros(n, np.uint32),
        np.arange(n, dtype=np.uint32),
        att[paired],
        rejected=int((~paired).sum() + (~a_ok).sum()),
        problems=problems,
    )


def pair_by_time(state_t: np.ndarray, action_t: np.ndarray, pairing: str, tolerance_ns: int) -> np.ndarray:
    """For each action, the index of its state (sorted `state_t`), or -1 when none is close enough."""
    prev = np.searchsorted(state_t, action_t, side="right") - 1
    if pairing == "previous":
        idx = prev
    else:
        nxt = np.minimum(prev + 1, len(state_t) - 1)
        prev_c = np.maximum(prev, 0)
        use_next = np.abs(state_t[nxt] - action_t) < np.abs(action_t - state_t[prev_c])
        idx = np.where((prev < 0) | use_next, nxt, prev_c)
    ok = (idx >= 0) & (np.abs(action_t - state_t[np.maximum(idx, 0)]) <= tolerance_ns)
    return np.where(ok, idx, -1)
