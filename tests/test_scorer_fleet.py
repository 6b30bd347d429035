"""The scorer on a recorded fleet by itself: `-p fleet:=DIR` reads it in-process through ingest's code."""

from __future__ import annotations

import shutil

import pytest
from ros_harness import Client, isolate_ros

from hetero_il_ros.pipeline import NodeProcess

isolate_ros()

from hetero_il_msgs.msg import FleetExpertise, ScorerStatus  # noqa: E402
from test_generic_fleets import SAMPLES, labelled_fleet  # noqa: E402
from test_nodes import FAST, Watch, local_checksum, wait_for_expertise, write_fleet  # noqa: E402

from hetero_il_ros.nodes.common import LATCHED, STATUS  # noqa: E402


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def bag_bytes(root):
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_one_scorer_scores_a_recorded_fleet_without_ingest(tmp_path, client):
    dataset, _ = write_fleet(tmp_path / "fleet")
    before = bag_bytes(tmp_path / "fleet")
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    params = {**FAST, "fleet": tmp_path / "fleet", "output_dir": tmp_path / "out", "wait_for_verdict": False}
    scorer = NodeProcess("scorer", params, tmp_path)
    try:
        wait_for_expertise(client, expertise, status)
        msg = expertise.last
        assert msg.run_id.startswith(local_checksum(dataset))  # every sample, once, as ingest would send it
        assert [d.num_samples for d in msg.demonstrators] == dataset.sizes.tolist()
        assert (tmp_path / "out" / "model" / "model.json").is_file()
        assert f"waiting for the fleet (reading '{tmp_path / 'fleet'}' in-process)" in scorer.output()
    finally:
        assert scorer.stop() == 0, scorer.tail()
    assert bag_bytes(tmp_path / "fleet") == before  # bags are only read


def test_the_scorer_takes_the_generic_topic_parameters_and_reports_a_bag_it_cannot_read(tmp_path, client):
    fleet = tmp_path / "fleet"
    labelled_fleet(fleet, n=100)
    shutil.copytree(SAMPLES / "sqlite3" / "talker", fleet / "talker")
    params = {"fleet": fleet, "state_topic": ["/js"], "action_topic": "/cmd", "episode_gap_s": 0.5}
    scorer = NodeProcess("scorer", {**FAST, **params, "output_dir": tmp_path / "out"}, tmp_path)
    try:
        client.spin_until(lambda: "Stage 1 starts" in scorer.output(), what="the scorer to start")
        log = scorer.output()
        assert "Stage 1 starts: 3 demonstrators, 300 samples" in log  # op-0..2 by the parameters' topics
        assert all(f"op-{i}: 100 samples sent, 0 rejected" in log for i in range(3))
        assert "no topic /js; the bag has" in log  # talker: reported and skipped
    finally:
        scorer.stop()


def test_a_scorer_given_a_fleet_that_is_not_there_fails_and_says_so(tmp_path, client):
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    scorer = NodeProcess("scorer", {"fleet": tmp_path / "nowhere", "output_dir": tmp_path / "out"}, tmp_path)
    client.spin_until(lambda: status.last and status.last.phase == "failed", what="the failure")
    assert status.last.message == f"cannot read the fleet {str(tmp_path / 'nowhere')!r} (see the log above)"
    assert scorer.wait(30) == 1
    assert "cannot ingest:" in scorer.output() and str(tmp_path / "nowhere") in scorer.output()
