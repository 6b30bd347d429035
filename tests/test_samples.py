"""The one sample record: each sample's episode, step and bag stamp travel with it from the bag,
through ingest's chunks and their messages, into the fleet, the scores and the curated export."""

from __future__ import annotations

import numpy as np
import pytest
from ros_harness import isolate_ros

isolate_ros()

from test_generic_fleets import FAST, UNTRUSTED, labelled_fleet  # noqa: E402

from hetero_il_ros.app.fleet_ingest import ingest_fleet  # noqa: E402
from hetero_il_ros.bag_io.fleet import load_fleet  # noqa: E402
from hetero_il_ros.cli import main  # noqa: E402
from hetero_il_ros.core.dataset import FleetDataset  # noqa: E402
from hetero_il_ros.core.errors import FleetError  # noqa: E402
from hetero_il_ros.core.samples import PER_ROW, Samples  # noqa: E402
from hetero_il_ros.fleet_transport import FleetAssembler, make_chunks  # noqa: E402
from hetero_il_ros.nodes.common import chunk_from_msg, chunk_to_msg  # noqa: E402

GENERIC = {"state_topic": ["/js"], "action_topic": "/cmd", "episode_gap_s": 0.5}
FIELDS = ("states", "actions", *PER_ROW)


class Quiet:
    def info(self, _: str) -> None: ...

    warning = error = info


def record(n=6, stamps=True):
    return Samples.of(
        np.arange(n * 2).reshape(n, 2),
        np.arange(n).reshape(n, 1),
        np.arange(n) // 3,
        np.arange(n) % 3,
        1_000 + 10 * np.arange(n) if stamps else None,
    )


def test_a_record_whose_fields_disagree_cannot_be_made():
    with pytest.raises(FleetError, match=r"\(5,\) stamps for 6 samples"):
        Samples.of(np.zeros((6, 2)), np.zeros((6, 1)), np.zeros(6), np.zeros(6), np.zeros(5))
    with pytest.raises(FleetError, match="6 states but 5 actions"):
        Samples.of(np.zeros((6, 2)), np.zeros((5, 1)))
    with pytest.raises(FleetError, match="give episodes with them"):
        Samples.of(np.zeros((6, 2)), np.zeros((6, 1)), steps=np.zeros(6))


def test_take_and_concat_move_every_per_row_field_with_its_sample():
    r = record()
    back = Samples.concat([r.take(slice(0, 2)), r.take(np.array([2, 3])), r.take(np.arange(6) >= 4)])
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    # a part without stamps: the joined run has none (a partial column would put stamps on the wrong samples)
    mixed = Samples.concat([r.take(slice(0, 3)), record(stamps=False).take(slice(3, 6))])
    assert mixed.stamps_ns is None and mixed.episodes is not None


def test_the_fleet_drops_a_nan_row_with_its_episode_step_and_stamp():
    r = record()
    states = r.states.copy()
    states[2, 0] = np.nan
    damaged = Samples(**{**r.record(), "states": states})
    d = FleetDataset.from_samples({"a": damaged, "b": r}).demonstrations[0]
    kept = [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(d.source_index, kept)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(d, name), getattr(damaged, name)[kept])


def test_the_node_path_delivers_the_same_records_as_reading_the_bags(tmp_path):
    """bags -> ingest's chunks -> DemonstrationChunk messages -> the scorer's assembler: field for
    field the fleet `hetero-il score --fleet` reads directly, bag stamps included."""
    labelled_fleet(tmp_path / "fleet", n=120)
    direct, _, _ = load_fleet(tmp_path / "fleet", GENERIC)
    assembler = FleetAssembler()
    verdicts = []
    chunked = lambda chunk: verdicts.append(assembler.add(chunk_from_msg(chunk_to_msg(chunk))))  # noqa: E731
    ingest_fleet(str(tmp_path / "fleet"), GENERIC, [], "ingest", 50, Quiet(), chunked)
    assert set(verdicts) == {"new"}
    via_nodes = assembler.dataset(direct.ids)
    for a, b in zip(direct, via_nodes, strict=True):
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{a.demonstrator_id} {name}")
        assert np.all(np.diff(a.stamps_ns) > 0)  # real bag times, in recording order


def test_the_curated_export_writes_each_kept_sample_at_its_own_bag_time(tmp_path):
    from hetero_il_ros.bag_io.reader import read_demo_bag

    labelled_fleet(tmp_path / "fleet", n=120)
    direct, _, _ = load_fleet(tmp_path / "fleet", GENERIC)
    args = [
        "--fleet",
        str(tmp_path / "fleet"),
        "--state-topic",
        "/js",
        "--action-topic",
        "/cmd",
        "--episode-gap-s",
        "0.5",
    ]
    run, out = tmp_path / "run", tmp_path / "curated"
    assert main(["score", *args, "--out", str(run), *FAST, *UNTRUSTED]) == 0
    assert main(["export", *args, "--run", str(run), "--out", str(out), "--top-k", "0.5"]) == 0
    for d in direct:
        kept = read_demo_bag(out / "bags" / d.demonstrator_id)
        by_stamp = dict(zip(d.stamps_ns.tolist(), range(len(d)), strict=True))
        rows = [by_stamp[t] for t in kept.stamps_ns.tolist()]  # every kept sample sits at a stamp of the source
        np.testing.assert_array_equal(kept.states, d.states[rows])
        np.testing.assert_array_equal(kept.episodes, d.episodes[rows])
        np.testing.assert_array_equal(kept.steps, d.steps[rows])


def test_a_chunk_whose_stamps_do_not_match_its_samples_is_rejected_whole():
    from hetero_il_msgs.msg import DemonstrationChunk

    from hetero_il_ros.nodes.common import MalformedChunkError

    good = chunk_to_msg(next(make_chunks("ingest", "op", "bag", record(), 10)))
    assert chunk_from_msg(good).stamps_ns.tolist() == record().stamps_ns.tolist()
    bad = DemonstrationChunk(**{k: getattr(good, k) for k in good.get_fields_and_field_types()})
    bad.stamps_ns = bad.stamps_ns[:-1]
    with pytest.raises(MalformedChunkError, match=r"chunk 0 of 'op' from 'ingest': 5 stamps for 6 samples"):
        chunk_from_msg(bad)
    bad.stamps_ns = []  # a sender that records no stamps: accepted, the samples have none
    assert chunk_from_msg(bad).stamps_ns is None
