"""Generic robot bags: the state on one topic, the action on another, paired by time.

States: sensor_msgs/JointState (positions, optionally velocities, reordered by joint name, since
the order may change between messages) or std_msgs Float32/Float64MultiArray. Actions: std_msgs
Float32/Float64MultiArray, geometry_msgs/Twist, or sensor_msgs/JointState (positions). Each action
is paired with the state before it ("previous": what the operator saw) or the nearest one, within
a tolerance; the message header stamp is used where there is one, else the bag's receive time.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from hetero_il_ros.bag_io.reader import BagReadError, DemoRecording, read_indexed_mcap, single_mcap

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


# Fast decoders of the two commonest types, straight from little-endian CDR: rosbags' generic
# deserialiser costs ~20 us a message, 2/3 of the read (bench/ingest_speed.py). Anything they do not
# recognise as the plain layout (other endianness, odd lengths, bad strings) returns None or falls
# through to rosbags, so results and errors are rosbags' own.
JOINT_STATE = "sensor_msgs/msg/JointState"
ITEM_SIZE = {"std_msgs/msg/Float64MultiArray": 8, "std_msgs/msg/Float32MultiArray": 4}
_U32 = struct.Struct("<I")
_TIME_AND_LENGTH = struct.Struct("<iII")


def _joint_state(raw: bytes, last: list) -> tuple[int, list[str], np.ndarray, np.ndarray] | None:
    """(header stamp ns, names, position, velocity), or None for rosbags to decode.

    `last` holds the previous message's name block and names: a robot sends the same names in the
    same order every time, and identical bytes at a 4-aligned offset decode to the same names.
    """
    try:
        if raw[:2] != b"\x00\x01":
            return None
        sec, nanosec, n = _TIME_AND_LENGTH.unpack_from(raw, 4)  # stamp, then the frame_id's length
        if not n or raw[15 + n]:
            return None
        raw[16 : 15 + n].decode()  # frame_id, unused: only checked, as rosbags does
        pos = (19 + n) & ~3
        if last and raw.startswith(last[0], pos):
            names, pos = last[1], pos + len(last[0])
        else:
            names, end = _strings(raw, pos)
            if names is None:
                return None
            last[:] = raw[pos:end], names
            pos = end
        position, pos = _sequence(raw, pos, 8)
        velocity, pos = _sequence(raw, pos, 8)
        _, pos = _sequence(raw, pos, 8)  # effort
    except (struct.error, ValueError, IndexError):  # UnicodeDecodeError is a ValueError
        return None
    if not 0 <= len(raw) - pos <= 3:  # rosbags tolerates up to 3 bytes of end padding
        return None
    return sec * 1_000_000_000 + nanosec, names, position, velocity


def _joint_state_slow(reader: AnyReader, raw: bytes) -> tuple[int, list[str], np.ndarray, np.ndarray]:
    msg = reader.deserialize(raw, JOINT_STATE)
    return _stamp(msg, 0), list(msg.name), msg.position, msg.velocity


def _multiarray(raw: bytes, msgtype: str, reader: AnyReader) -> np.ndarray:
    """`data` of a Float32/64MultiArray; the layout (dims, offset) is skipped, as before."""
    try:
        if raw[:2] == b"\x00\x01":
            (dims,) = _U32.unpack_from(raw, 4)
            pos = 8
            for _ in range(dims):  # MultiArrayDimension: label, size, stride
                labels, pos = _strings(raw, pos, 1)
                if labels is None:
                    raise ValueError
                pos += 8
            data, pos = _sequence(raw, pos + 4, ITEM_SIZE[msgtype])  # after data_offset
            if 0 <= len(raw) - pos <= 3:
                return data
    except (struct.error, ValueError, IndexError):
        pass
    return reader.deserialize(raw, msgtype).data


def _strings(raw: bytes, pos: int, count: int | None = None) -> tuple[list[str] | None, int]:
    """A string sequence (or `count` strings) at `pos` (4-aligned); None when a string is malformed."""
    if count is None:
        (count,) = _U32.unpack_from(raw, pos)
        pos += 4
    out = []
    for _ in range(count):
        (n,) = _U32.unpack_from(raw, pos)
        if not n or raw[pos + 3 + n]:  # the length counts a terminating NUL
            return None, pos
        out.append(raw[pos + 4 : pos + 3 + n].decode())
        pos = (pos + 7 + n) & ~3
    return out, pos


def _sequence(raw: bytes, pos: int, size: int) -> tuple[np.ndarray, int]:
    """A float sequence at `pos`: a 4-aligned count, then the values aligned to their size (CDR
    alignment counts from the end of the 4-byte encapsulation header; an empty one has no padding)."""
    pos = (pos + 3) & ~3
    (count,) = _U32.unpack_from(raw, pos)
    dtype = "<f8" if size == 8 else "<f4"
    if not count:
        return np.zeros(0, dtype), pos + 4
    pos = 4 + ((pos + size - 1) & -size)  # pos + 4 (after the count) aligned, relative to offset 4
    return np.frombuffer(raw, dtype, count, pos), pos + size * count


def _raw_by_topic(reader: AnyReader, path: Path, conns: list) -> dict[str, tuple[list[bytes], list[int]]]:
    """Raw messages and log times per topic, in log-time order; the fast MCAP path when it applies."""
    topics = tuple(dict.fromkeys(c.topic for c in conns))
    mcap_file = single_mcap(path)
    fast = read_indexed_mcap(mcap_file, topics) if mcap_file else None
    if fast is not None:
        return fast
    out: dict[str, tuple[list[bytes], list[int]]] = {t: ([], []) for t in topics}
    for conn, log_time, data in reader.messages(connections=conns):
        out[conn.topic][0].append(data)
        out[conn.topic][1].append(log_time)
    return out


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
            s_type, a_type = by_topic[state_topic].msgtype, by_topic[action_topic].msgtype
            raw = _raw_by_topic(reader, path, [by_topic[state_topic], by_topic[action_topic]])
            last: list = []  # the previous name block (see _joint_state)
            seen, order = None, None  # the names `order` was computed for (the same object while they repeat)
            for data, log_time in zip(*raw[state_topic], strict=True):
                if s_type == JOINT_STATE:
                    stamp, msg_names, position, velocity = _joint_state(data, last) or _joint_state_slow(reader, data)
                    if msg_names is not seen:
                        if not names:
                            names = list(msg_names)
                        index = {n: i for i, n in enumerate(msg_names)}
                        seen = msg_names
                        missing = any(n not in index for n in names)
                        order = None if missing else np.array([index[n] for n in names], np.intp)
                    if order is None:
                        bad_state += 1
                        continue
                    vec = np.asarray(position, np.float64)[order]
                    if with_velocity:
                        vec = np.concatenate([vec, np.asarray(velocity, np.float64)[order]])
                else:  # a multi-array: no header, the bag's receive time
                    stamp, vec = log_time, np.asarray(_multiarray(data, s_type, reader), np.float64)
                states.append(vec)
                state_t.append(stamp)
            # one topic for both: every message is a state, as when each message went to the first match
            action_raw = raw[action_topic] if action_topic != state_topic else ([], [])
            for data, log_time in zip(*action_raw, strict=True):
                if a_type in ITEM_SIZE:
                    actions.append(np.asarray(_multiarray(data, a_type, reader), np.float64))
                    action_t.append(log_time)
                else:
                    msg = reader.deserialize(data, a_type)
                    actions.append(_action_vector(msg, a_type))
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
