"""hetero_il_ros.msg_schemas: the rosbags typestore and the rclpy-generated classes are one schema.

Bags are written with rosbags and read by ROS nodes (and the other way round), so the bytes one
side writes must be what the other side reads. These tests cross the two implementations.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from hetero_il_ros import msg_schemas
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, INGEST_SUMMARY, REPO_MSG_DIR, typestore


def _repo_msg_files() -> list[Path]:
    files = sorted(REPO_MSG_DIR.glob("*.msg"))
    assert files, f"no .msg files in {REPO_MSG_DIR}"
    return files


def _ros_msg_module():
    """The generated hetero_il_msgs.msg module (built and installed by scripts/setup.sh)."""
    try:
        import hetero_il_msgs.msg
    except ImportError as exc:  # a clear pointer instead of a bare ImportError
        pytest.fail(f"hetero_il_msgs is not installed ({exc}): run scripts/setup.sh")
    return hetero_il_msgs.msg


def test_every_msg_file_is_registered() -> None:
    store = typestore()
    names = {f"hetero_il_msgs/msg/{path.stem}" for path in _repo_msg_files()}
    missing = sorted(name for name in names if name not in store.fielddefs)
    assert not missing, f"not registered in the typestore: {missing}"
    # Every message has its constant, and every constant names a message.
    assert set(msg_schemas.MESSAGE_TYPES) == names


def test_typestore_is_cached() -> None:
    assert typestore() is typestore()


def test_installed_msg_files_match_repo() -> None:
    """The installed definitions (what rclpy was built from) are the repository's current ones."""
    used = msg_schemas.msg_dir()
    if used == REPO_MSG_DIR:
        pytest.skip("no installed hetero_il_msgs: the typestore uses the repository's files")
    stale = [
        p.name
        for p in _repo_msg_files()
        if not (used / p.name).is_file() or (used / p.name).read_bytes() != p.read_bytes()
    ]
    assert not stale, f"{used} is out of date for {stale}: run scripts/setup.sh"


def test_type_hashes_match_rosidl() -> None:
    """rosbags' RIHS01 hash of each type equals the one rosidl generated for the ROS graph."""
    used = msg_schemas.msg_dir()
    store = typestore()
    checked = 0
    for name in msg_schemas.MESSAGE_TYPES:
        description = used / f"{name.rsplit('/', 1)[1]}.json"
        if not description.is_file():
            continue
        hashes = json.loads(description.read_text())["type_hashes"]
        expected = next(h["hash_string"] for h in hashes if h["type_name"] == name)
        assert store.hash_rihs01(name) == expected, name
        checked += 1
    if not checked:
        pytest.skip(f"no rosidl type descriptions (*.json) in {used}")


def _demo_sample_rosbags():
    store = typestore()
    header_cls = store.types["std_msgs/msg/Header"]
    time_cls = store.types["builtin_interfaces/msg/Time"]
    sample_cls = store.types[DEMO_SAMPLE]
    return sample_cls(
        header=header_cls(stamp=time_cls(sec=1_700_000_123, nanosec=456_789), frame_id="world"),
        demonstrator_id="operator-7",
        episode=3,
        step=4_000_000_001,  # above int32 range: catches a signedness mismatch
        state=np.array([0.1, -2.5, 3.25e-8, 1e30, 0.0], dtype=np.float32),
        action=np.array([-1.0, 0.75, 1.0 / 3.0], dtype=np.float32),
    )


def test_demo_sample_rosbags_to_rclpy() -> None:
    from rclpy.serialization import deserialize_message

    ros_msg = _ros_msg_module()
    sent = _demo_sample_rosbags()
    data = bytes(typestore().serialize_cdr(sent, DEMO_SAMPLE))

    got = deserialize_message(data, ros_msg.DemoSample)

    assert got.header.stamp.sec == sent.header.stamp.sec
    assert got.header.stamp.nanosec == sent.header.stamp.nanosec
    assert got.header.frame_id == sent.header.frame_id
    assert got.demonstrator_id == sent.demonstrator_id
    assert got.episode == sent.episode
    assert got.step == sent.step
    np.testing.assert_array_equal(np.asarray(got.state, dtype=np.float32), sent.state)
    np.testing.assert_array_equal(np.asarray(got.action, dtype=np.float32), sent.action)


def test_demo_sample_rclpy_to_rosbags() -> None:
    from rclpy.serialization import serialize_message

    ros_msg = _ros_msg_module()
    sent = _demo_sample_rosbags()
    msg = ros_msg.DemoSample()
    msg.header.stamp.sec = sent.header.stamp.sec
    msg.header.stamp.nanosec = sent.header.stamp.nanosec
    msg.header.frame_id = sent.header.frame_id
    msg.demonstrator_id = sent.demonstrator_id
    msg.episode = sent.episode
    msg.step = sent.step
    msg.state = sent.state.tolist()
    msg.action = sent.action.tolist()

    # No byte-for-byte comparison: Fast CDR leaves alignment padding uninitialised.
    got = typestore().deserialize_cdr(serialize_message(msg), DEMO_SAMPLE)

    assert got.header == sent.header
    assert (got.demonstrator_id, got.episode, got.step) == (
        sent.demonstrator_id,
        sent.episode,
        sent.step,
    )
    np.testing.assert_array_equal(got.state, sent.state)
    np.testing.assert_array_equal(got.action, sent.action)


def test_nested_ingest_summary_rosbags_to_rclpy() -> None:
    """A message with a sequence of another hetero_il_msgs message (IngestReport[])."""
    from rclpy.serialization import deserialize_message

    ros_msg = _ros_msg_module()
    store = typestore()
    header = store.types["std_msgs/msg/Header"](
        stamp=store.types["builtin_interfaces/msg/Time"](sec=5, nanosec=6), frame_id=""
    )
    report_cls = store.types[msg_schemas.INGEST_REPORT]
    reports = [
        report_cls(demonstrator_id="a", bag_path="/bags/a", status="ok", accepted=10, rejected=0, reasons=[]),
        report_cls(
            demonstrator_id="b",
            bag_path="/bags/b",
            status="partial",
            accepted=2**40,
            rejected=3,
            reasons=["non-finite state", "wrong action_dim"],
        ),
    ]
    sent = store.types[INGEST_SUMMARY](header=header, source_id="ingest_0", reports=reports, finished=True)

    got = deserialize_message(bytes(store.serialize_cdr(sent, INGEST_SUMMARY)), ros_msg.IngestSummary)

    assert got.source_id == "ingest_0" and got.finished is True
    assert [r.demonstrator_id for r in got.reports] == ["a", "b"]
    assert got.reports[1].accepted == 2**40
    assert list(got.reports[1].reasons) == ["non-finite state", "wrong action_dim"]


def test_missing_definitions_raise_with_guidance(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(msg_schemas.sys, "prefix", str(tmp_path / "venv"))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "ros"))
    monkeypatch.setattr(msg_schemas, "REPO_MSG_DIR", tmp_path / "repo" / "msg")

    with pytest.raises(FileNotFoundError) as info:
        msg_schemas.msg_dir()

    text = str(info.value)
    assert "scripts/setup.sh" in text
    for where in ("venv", "ros", "repo"):
        assert str(tmp_path / where) in text


def test_ament_prefix_path_is_searched(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    installed = tmp_path / "ros" / "share" / "hetero_il_msgs" / "msg"
    installed.mkdir(parents=True)
    (installed / "DemoSample.msg").write_text("uint8 x\n")
    monkeypatch.setattr(msg_schemas.sys, "prefix", str(tmp_path / "venv"))
    monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join([str(tmp_path / "other"), str(tmp_path / "ros")]))

    assert msg_schemas.msg_dir() == installed
