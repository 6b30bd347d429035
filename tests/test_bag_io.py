"""Recordings on disk: round trips, storage formats, and every kind of bad bag we know of."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.reader import BagReadError, read_demo_bag, read_labels
from hetero_il_ros.bag_io.topics import LABEL_TOPIC, SAMPLE_TOPIC
from hetero_il_ros.bag_io.writer import BagExistsError, DemoBagWriter

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "rosbag2-samples"


def write_bag(path, demo_id="op", n=300, seed=0, storage="mcap", state_dim=5, corrupt=None):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, state_dim)).astype(np.float32)
    actions = rng.normal(size=(n, 2)).astype(np.float32)
    optimal = rng.random(n) < 0.4
    with DemoBagWriter(path, demo_id, storage=storage) as w:
        for i in range(n):
            s = states[i] if corrupt is None else corrupt(i, states[i])
            w.write(i // 100, i % 100, 1_000_000_000 + i * 8_000_000, s, actions[i], bool(optimal[i]))
    return states, actions, optimal


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_is_exact_and_labels_stay_on_their_own_topic(tmp_path, storage):
    states, actions, optimal = write_bag(tmp_path / "op", storage=storage)
    rec = read_demo_bag(tmp_path / "op")
    np.testing.assert_array_equal(rec.states, states)
    np.testing.assert_array_equal(rec.actions, actions)
    np.testing.assert_array_equal(rec.episodes, np.arange(300) // 100)
    np.testing.assert_array_equal(rec.steps, np.arange(300) % 100)
    assert rec.demonstrator_id == "op" and rec.problems == [] and rec.rejected == 0
    _, _, labels = read_labels(tmp_path / "op")
    np.testing.assert_array_equal(labels, optimal)
    # any rosbag2 reader decodes it with no type registration: the definitions travel in the bag
    with AnyReader([tmp_path / "op"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {
            SAMPLE_TOPIC: "hetero_il_msgs/msg/DemoSample",
            LABEL_TOPIC: "hetero_il_msgs/msg/OptimalityLabel",
        }
        conn = next(c for c in reader.connections if c.topic == SAMPLE_TOPIC)
        _, _, raw = next(reader.messages(connections=[conn]))
        msg = reader.deserialize(raw, conn.msgtype)
        assert not hasattr(msg, "optimal")  # the scoring path cannot read the label by accident
        np.testing.assert_array_equal(msg.state, states[0])


def test_existing_bag_is_never_overwritten(tmp_path):
    write_bag(tmp_path / "op", n=5)
    before = sorted(p.read_bytes() for p in (tmp_path / "op").iterdir())
    with pytest.raises(BagExistsError, match="refusing to write over a recording"):
        DemoBagWriter(tmp_path / "op", "op")
    assert sorted(p.read_bytes() for p in (tmp_path / "op").iterdir()) == before


def test_failed_recording_leaves_no_bag(tmp_path):
    with pytest.raises(RuntimeError, match="boom"), DemoBagWriter(tmp_path / "op", "op") as w:
        w.write(0, 0, 1, np.zeros(3), np.zeros(1))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_missing_topic_lists_what_the_bag_has(tmp_path):
    write_bag(tmp_path / "op", n=5)
    with pytest.raises(BagReadError, match=r"no topic /robot/state; the bag has /demo/sample"):
        read_demo_bag(tmp_path / "op", topic="/robot/state")


@pytest.mark.skipif(not SAMPLES.is_dir(), reason="shared rosbag2 samples not present")
def test_a_bag_written_by_rosbag2_with_the_wrong_type_is_refused():
    with pytest.raises(BagReadError, match="carries std_msgs/msg/String, expected hetero_il_msgs/msg/DemoSample"):
        read_demo_bag(SAMPLES / "mcap" / "talker", topic="/topic")


def test_truncated_mcap_salvages_the_intact_prefix_and_says_so(tmp_path):
    write_bag(tmp_path / "op", n=30_000, state_dim=11)  # several chunks, so the cut lands past the first
    damaged = tmp_path / "damaged"
    shutil.copytree(tmp_path / "op", damaged)
    mcap = next(damaged.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.5)])
    rec = read_demo_bag(damaged)
    full = read_demo_bag(tmp_path / "op")
    assert 0 < len(rec) < 30_000
    np.testing.assert_array_equal(rec.states, full.states[: len(rec)])
    assert any("salvaged" in p for p in rec.problems)


def test_malformed_samples_are_rejected_with_a_reason_and_the_rest_kept(tmp_path):
    states, _, _ = write_bag(tmp_path / "op", n=50, corrupt=lambda i, s: s[:3] if i == 7 else s)
    rec = read_demo_bag(tmp_path / "op")
    assert len(rec) == 49 and rec.rejected == 1
    assert "sample 7 (episode 0 step 7): state/action have 3/2 values, the bag's others 5/2" in rec.problems[0]
    np.testing.assert_array_equal(rec.states, np.delete(states, 7, axis=0))


def test_fleet_folder_with_a_bad_bag_still_loads_the_others(tmp_path):
    write_bag(tmp_path / "fleet" / "alice", "alice", seed=1)
    write_bag(tmp_path / "fleet" / "bob", "bob", seed=2, corrupt=lambda i, s: np.full_like(s, np.nan) if i < 10 else s)
    (tmp_path / "fleet" / "carol").mkdir()
    (tmp_path / "fleet" / "carol" / "carol.mcap").write_bytes(b"not a bag at all")
    dataset, recordings, failures = load_fleet(tmp_path / "fleet")
    assert dataset.ids == ["alice", "bob"] and list(failures) == ["carol"]
    assert "carol" in failures["carol"] or "salvaged 0" in failures["carol"]
    assert dataset.dropped == {"alice": 0, "bob": 10}
    truth = load_ground_truth(tmp_path / "fleet", recordings)
    assert truth.aligned(dataset)[1].shape == (290,)
