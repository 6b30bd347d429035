"""Generic robot bags: JointState states and command actions on separate topics, paired by time."""

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from hetero_il_ros.bag_io.generic import pair_by_time, read_generic_bag
from hetero_il_ros.bag_io.reader import BagReadError

JOINTS = ["hip", "knee", "ankle"]


def write_robot_bag(path, n=200, seed=0):
    """100 Hz JointState (joint order shuffled per message) and commands 2 ms after each state."""
    store = get_typestore(Stores.ROS2_JAZZY)
    js, arr = store.types["sensor_msgs/msg/JointState"], store.types["std_msgs/msg/Float64MultiArray"]
    hdr, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    layout = store.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    rng = np.random.default_rng(seed)
    positions = rng.normal(size=(n, 3))
    commands = rng.normal(size=(n, 2))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cs = w.add_connection("/joint_states", js.__msgtype__, typestore=store)
        ca = w.add_connection("/command", arr.__msgtype__, typestore=store)
        for i in range(n):
            t = 1_000_000_000 + i * 10_000_000
            order = rng.permutation(3)
            msg = js(
                header=hdr(stamp=stamp(sec=t // 10**9, nanosec=t % 10**9), frame_id=""),
                name=[JOINTS[k] for k in order],
                position=positions[i, order],
                velocity=np.zeros(3),
                effort=np.zeros(0),
            )
            w.write(cs, t, store.serialize_cdr(msg, js.__msgtype__))
            w.write(ca, t + 2_000_000, store.serialize_cdr(arr(layout=layout, data=commands[i]), arr.__msgtype__))
    return positions, commands


def test_joint_states_are_reordered_by_name_and_paired_with_the_next_command(tmp_path):
    positions, commands = write_robot_bag(tmp_path / "robot")
    rec = read_generic_bag(tmp_path / "robot", "/joint_states", "/command", "robot_1", joint_names=JOINTS)
    assert len(rec) == 200 and rec.problems == []
    np.testing.assert_allclose(rec.states, positions, rtol=1e-6)
    np.testing.assert_allclose(rec.actions, commands, rtol=1e-6)


def test_commands_without_a_recent_state_are_dropped_and_reported(tmp_path):
    write_robot_bag(tmp_path / "robot")
    rec = read_generic_bag(tmp_path / "robot", "/joint_states", "/command", "r", tolerance_s=0.001)
    assert len(rec) == 0 or rec.rejected == 200
    assert "no state within 0.001 s" in rec.problems[-1]


def test_wrong_topic_names_what_the_bag_has(tmp_path):
    write_robot_bag(tmp_path / "robot", n=3)
    with pytest.raises(BagReadError, match="no topic /cmd_vel; the bag has /command, /joint_states"):
        read_generic_bag(tmp_path / "robot", "/joint_states", "/cmd_vel", "r")


def test_pairing_rules_on_crafted_times():
    states = np.array([0, 100, 200])
    actions = np.array([-5, 5, 96, 160, 400])
    np.testing.assert_array_equal(pair_by_time(states, actions, "previous", 70), [-1, 0, -1, 1, -1])
    np.testing.assert_array_equal(pair_by_time(states, actions, "nearest", 70), [0, 0, 1, 2, -1])
