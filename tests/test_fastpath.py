"""The hand parsers of bag_io/fastpath.py against the libraries they stand in for, on every kind of
bag the tests use: the MCAP record walk against the mcap package's readers, each CDR decoder against
rosbags' deserialiser. The bags: the generic robot bags of the fleet tests (every message type, both
storages, with and without stored definitions), our DemoSample bags (mcap and sqlite3), the shipped
fleet, and bags written by rosbag2 itself (one file and split over five; MCAP and sqlite3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bag_fixtures import drop_stored_types, float64_arrays, header, joint_states, write_bag
from mcap.reader import NonSeekingReader, make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from test_bag_io import write_bag as write_demo_bag
from test_generic_fleets import ACTION_KINDS, CASES, JOINTS, STATE_KINDS, messages, times

from hetero_il_ros.bag_io import fastpath
from hetero_il_ros.bag_io.fields import JOINT_FIELDS, JOINT_STATE
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, typestore

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "../shared/data/rosbag2-samples"  # rosbag2-written bags beside the repository
MULTIARRAY_ITEM = {"std_msgs/msg/Float64MultiArray": 8, "std_msgs/msg/Float32MultiArray": 4}
N = 60


def labelled_multiarrays(t, values):
    """Float64MultiArray with a two-dimension layout (labels of odd lengths) and a data offset."""
    T = get_typestore(Stores.ROS2_JAZZY).types
    dims = [T["std_msgs/msg/MultiArrayDimension"](label=label, size=s, stride=s) for label, s in (("row", 1), ("c", 4))]
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0)
    return [
        (int(ti), T["std_msgs/msg/Float64MultiArray"](layout=layout, data=v)) for ti, v in zip(t, values, strict=True)
    ]


def varied_joint_states(t, values):
    """JointState whose frame ids differ in length and whose joints sometimes lack one: no two
    messages need share a layout, so the decoders go message by message."""
    out = joint_states(t, values, JOINTS, shuffle_seed=3)
    for i, (_, msg) in enumerate(out):
        msg.header = header(int(t[i]))
        msg.header.frame_id = "base" + "_" * (i % 5)
        if i % 7 == 0:
            msg.name, msg.position = msg.name[:2], msg.position[:2]
    return out


def fixture_bags(root: Path) -> dict[str, Path]:
    rng = np.random.default_rng(0)
    bags = {}
    for state, action, storage, stored_types in CASES:  # the fleet tests' robot bags
        s_dim, _, s_build = STATE_KINDS[state]
        a_dim, _, a_build = ACTION_KINDS[action]
        t = times()
        bag = write_bag(
            root / f"{state}-{action}-{storage}",
            {
                "/state": messages(state, s_dim, s_build, t, rng.normal(size=(N, s_dim))),
                "/action": messages(action, a_dim, a_build, t + 2_000_000, rng.normal(size=(N, a_dim))),
            },
            storage,
        )
        if not stored_types:
            drop_stored_types(bag)
        bags[bag.name] = bag
    t = times()
    for storage in ("mcap", "sqlite3"):
        bags[f"robot-{storage}"] = write_bag(
            root / f"robot-{storage}",
            {
                "/joint_states": joint_states(t, rng.normal(size=(N, 3)), JOINTS, rng.normal(size=(N, 3)), 5),
                "/fixed_order": joint_states(t, rng.normal(size=(N, 3)), JOINTS),
                "/varied": varied_joint_states(t, rng.normal(size=(N, 3))),
                "/cmd": float64_arrays(t + 1_000_000, rng.normal(size=(N, 2))),
                "/cmd32": float64_arrays(t, rng.normal(size=(N, 3)), "std_msgs/msg/Float32MultiArray"),
                "/labelled": labelled_multiarrays(t, rng.normal(size=(N, 4))),
            },
            storage,
        )
        write_demo_bag(root / f"demo-{storage}", demo_id="op_7", n=300, storage=storage)
        bags[f"demo-{storage}"] = root / f"demo-{storage}"
    for bag in sorted((REPO / "bags" / "default_fleet").iterdir()):
        if bag.is_dir():
            bags[f"shipped-{bag.name}"] = bag
    for bag in sorted(SAMPLES.glob("*/*")):
        bags[f"rosbag2-{bag.parent.name}-{bag.name}"] = bag
    return bags


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    found = fixture_bags(tmp_path_factory.mktemp("fastpath"))
    assert {"rosbag2-mcap-talker", "rosbag2-mcap-wbag", "rosbag2-sqlite3-wbag"} <= set(found)  # samples present
    return found


def mcap_files(bag: Path) -> list[Path]:
    return sorted(bag.glob("*.mcap"))


def test_every_kind_of_bag_is_covered(bags):
    assert len([b for b in bags.values() if mcap_files(b)]) >= 12
    assert len([b for b in bags.values() if list(b.glob("*.db3"))]) >= 7


def test_the_mcap_walk_delivers_what_the_mcap_reader_reads(bags):
    """scan_mcap (file order) against mcap's streaming reader, read_indexed_mcap (log-time order)
    against its indexed reader: the same topics, types, log times and bytes, in every MCAP file."""
    checked = 0
    for name, bag in bags.items():
        for file in mcap_files(bag):
            with open(file, "rb") as fh:
                streamed = [(c.topic, s.name, m.log_time, m.data) for s, c, m in NonSeekingReader(fh).iter_messages()]
            topics = tuple(dict.fromkeys(t for t, *_ in streamed))
            scan = fastpath.scan_mcap(file, topics)
            assert scan is not None and scan.losses == [] and scan.data_crc_ok is not False, name
            assert {(t, s) for t, s, *_ in streamed} == {(t, s) for t, s in scan.channels.values() if t in topics}
            for topic in topics:
                raws, stamps, _ = scan.found[topic]
                expected = [(m, d) for t, _, m, d in streamed if t == topic]
                assert list(zip(stamps, raws, strict=True)) == expected, (name, file.name, topic)
            indexed = fastpath.read_indexed_mcap(file, topics)
            with open(file, "rb") as fh:
                ordered = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages()]
            for topic in topics:
                raws, stamps = indexed[topic]
                assert list(zip(stamps, raws, strict=True)) == [(m, d) for t, m, d in ordered if t == topic]
            checked += 1
    assert checked >= 16


def raw_topics(bag: Path) -> dict[str, tuple[str, list[bytes]]]:
    """topic -> (type, raw messages in storage order), by rosbags' Reader."""
    out: dict[str, tuple[str, list[bytes]]] = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, (conn.msgtype, []))[1].append(bytes(raw))
    return out


def store_for(bag: Path):
    """rosbags' Jazzy typestore with our types and whatever else the bag defines."""
    store = typestore()
    with Reader(bag) as reader:
        for c in reader.connections:
            if c.msgtype not in store.types and c.msgdef.data and c.msgdef.format.name == "MSG":
                store.register(get_types_from_msg(c.msgdef.data.split("\n=====")[0], c.msgtype))
    return store


def check_demo_samples(raws, msgs) -> None:
    decoded = fastpath.demo_samples(raws)
    assert decoded is not None  # every DemoSample bag we write has one layout: the matrix path is taken
    ids, states, actions, episodes, steps, index = decoded
    assert ids == [m.demonstrator_id for m in msgs] and (index == np.arange(len(msgs))).all()
    np.testing.assert_array_equal(states, np.array([m.state for m in msgs], np.float32))
    np.testing.assert_array_equal(actions, np.array([m.action for m in msgs], np.float32))
    assert (episodes == [m.episode for m in msgs]).all() and (steps == [m.step for m in msgs]).all()


def check_joint_states(raws, msgs) -> None:
    last: list = []
    for raw, m in zip(raws, msgs, strict=True):  # one message at a time
        stamp, names, (position, velocity, effort) = fastpath.joint_state(raw, last)
        assert stamp == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec and names == list(m.name)
        for got, want in ((position, m.position), (velocity, m.velocity), (effort, m.effort)):
            np.testing.assert_array_equal(got, want)
    fields = tuple(f for f in JOINT_FIELDS if len(getattr(msgs[0], f)))
    whole = fastpath.joint_states(raws, (), fields)
    uniform = len({len(r) for r in raws}) == 1 and len({len(m.name) for m in msgs}) == 1
    assert (whole is not None) == uniform  # the matrix when the layout allows it, else message by message
    if whole is not None:
        stamps, rows, kept, used = whole
        first = list(msgs[0].name)
        expected = [
            np.concatenate([[dict(zip(m.name, getattr(m, f), strict=True))[j] for j in first] for f in fields])
            for m in msgs
        ]
        assert list(used) == first and (kept == np.arange(len(msgs))).all()
        np.testing.assert_array_equal(rows, np.array(expected))
        assert (stamps == [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]).all()


def check_multiarrays(raws, msgs, item: int) -> None:
    want = np.array([m.data for m in msgs], np.float64)
    np.testing.assert_array_equal(fastpath.multiarrays(raws, item), want)
    for raw, m in zip(raws, msgs, strict=True):
        np.testing.assert_array_equal(fastpath.multiarray(raw, item), m.data)


def test_the_cdr_decoders_give_what_rosbags_deserialises(bags):
    decoded: dict[str, int] = {}
    for name, bag in bags.items():
        store = store_for(bag)
        for topic, (msgtype, raws) in raw_topics(bag).items():
            if msgtype not in store.types:
                continue
            msgs = [store.deserialize_cdr(r, msgtype) for r in raws]
            if msgtype == DEMO_SAMPLE:
                check_demo_samples(raws, msgs)
            elif msgtype == JOINT_STATE:
                check_joint_states(raws, msgs)
            elif msgtype in MULTIARRAY_ITEM:
                check_multiarrays(raws, msgs, MULTIARRAY_ITEM[msgtype])
            elif msgtype == "std_msgs/msg/String":
                assert [fastpath.strings(r, 4, 1)[0][0] for r in raws] == [m.data for m in msgs], (name, topic)
            else:
                continue
            decoded[msgtype] = decoded.get(msgtype, 0) + len(raws)
    assert set(decoded) == {DEMO_SAMPLE, JOINT_STATE, *MULTIARRAY_ITEM, "std_msgs/msg/String"}, decoded


def test_what_is_not_the_plain_layout_is_left_to_rosbags(bags):
    """Big-endian or cut messages: every decoder says None (the caller then uses rosbags), none guesses."""
    robot = raw_topics(bags["robot-mcap"])
    cases = {
        "DemoSample": (raw_topics(bags["demo-mcap"])["/demo/sample"][1], lambda raws: [fastpath.demo_samples(raws)]),
        "JointState": (
            robot["/joint_states"][1],
            lambda raws: [fastpath.joint_states(raws, (), ("position",)), fastpath.joint_state(raws[0], [])],
        ),
        "Float64MultiArray": (
            robot["/cmd"][1],
            lambda raws: [fastpath.multiarrays(raws, 8), fastpath.multiarray(raws[0], 8)],
        ),
    }
    for name, (raws, decode) in cases.items():
        assert all(d is not None for d in decode(raws)), name  # intact, they decode
        for bad in ([b"\x00\x00" + r[2:] for r in raws], [r[: len(r) // 2] for r in raws]):
            assert all(d is None for d in decode(bad)), name
