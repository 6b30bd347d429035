"""Robot-style bags written by rosbags' own writer, for the fleet tests: any topics, any Jazzy types."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types


def stamp(t_ns: int):
    return T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def header(t_ns: int):
    return T["std_msgs/msg/Header"](stamp=stamp(t_ns), frame_id="base")


def write_bag(path: Path, topics: dict[str, list[tuple[int, object]]], storage: str = "mcap") -> Path:
    """`topics`: topic -> [(log time ns, message), ...]; one bag (version 9)."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9 if storage == "mcap" else 8, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, msgs[0][1].__msgtype__, typestore=STORE) for t, msgs in topics.items()}
        for topic, msgs in topics.items():
            for t, msg in msgs:
                w.write(conns[topic], t, STORE.serialize_cdr(msg, msg.__msgtype__))
    return path


def drop_stored_types(bag: Path) -> None:
    """Make a sqlite3 bag look like one of an older rosbag2: no message definitions stored."""
    for db in bag.glob("*.db3"):
        con = sqlite3.connect(db)
        con.execute("DROP TABLE message_definitions")
        con.execute("UPDATE schema SET schema_version = 3")
        con.commit()
        con.close()


def joint_states(times, positions, names, velocities=None, shuffle_seed=None) -> list:
    """JointState messages (joint order shuffled per message when `shuffle_seed` is given)."""
    rng = np.random.default_rng(shuffle_seed)
    out = []
    for i, t in enumerate(times):
        order = rng.permutation(len(names)) if shuffle_seed is not None else np.arange(len(names))
        vel = velocities[i, order] if velocities is not None else np.zeros(0)
        msg = T["sensor_msgs/msg/JointState"](
            header=header(int(t)),
            name=[names[k] for k in order],
            position=np.asarray(positions[i, order], np.float64),
            velocity=np.asarray(vel, np.float64),
            effort=np.zeros(0),
        )
        out.append((int(t), msg))
    return out


def float64_arrays(times, values, type_name: str = "std_msgs/msg/Float64MultiArray") -> list:
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    dtype = np.float64 if "64" in type_name else np.float32
    return [
        (int(t), T[type_name](layout=layout, data=np.asarray(v, dtype))) for t, v in zip(times, values, strict=True)
    ]


def vector3(v):
    return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def twist(v):
    return T["geometry_msgs/msg/Twist"](linear=vector3(v[:3]), angular=vector3(v[3:6]))


def pose(v):
    point = T["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))
    q = T["geometry_msgs/msg/Quaternion"](x=float(v[3]), y=float(v[4]), z=float(v[5]), w=float(v[6]))
    return T["geometry_msgs/msg/Pose"](position=point, orientation=q)
