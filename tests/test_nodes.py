"""The node suite across processes: ingest -> scorer -> oracle, alignment services, bad bags, shutdown."""

from __future__ import annotations

import json
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from ros_harness import Client, isolate_ros

from hetero_il_ros.pipeline import NodeProcess

isolate_ros()

from hetero_il_msgs.msg import FleetExpertise, IngestSummary, ScoreChunk, ScorerStatus  # noqa: E402
from hetero_il_msgs.srv import GetAlignmentQuery, GetScores, SubmitAlignmentVerdict  # noqa: E402

from hetero_il_ros.bag_io.reader import read_demo_bag  # noqa: E402
from hetero_il_ros.bag_io.writer import DemoBagWriter  # noqa: E402
from hetero_il_ros.core.samples import Samples  # noqa: E402
from hetero_il_ros.core.synthetic import synthetic_fleet  # noqa: E402
from hetero_il_ros.fleet_transport import FleetAssembler, make_chunks  # noqa: E402
from hetero_il_ros.nodes.common import LATCHED, LATCHED_FROM_MANY, REPLAYED_STREAM, STATUS  # noqa: E402

ALPHAS = [0.15, 0.5, 0.85]
SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "rosbag2-samples"
# the paper's model: the node tests are about the node, and it is the quicker fit (auto fits two models)
FAST = {"model": "paper", "lr": 0.001, "restarts": 2, "epochs": 15, "batch_size": 500, "expected_demonstrators": 3}


def write_fleet(root, alphas=ALPHAS, samples=1000, seed=0, nan_rows=()):
    dataset, truth, _ = synthetic_fleet(alphas, samples=samples, separation=6.0, seed=seed, episode_length=50)
    for d, labels in zip(dataset, truth.aligned(dataset), strict=True):
        with DemoBagWriter(root / d.demonstrator_id, d.demonstrator_id) as w:
            for i in range(len(d)):
                state = d.states[i].copy()
                if d.demonstrator_id == "demo_0" and i in nan_rows:
                    state[0] = np.nan
                w.write(d.episodes[i], i % 50, 1_000_000_000 + 10_000_000 * i, state, d.actions[i], bool(labels[i]))
    return dataset, truth


def local_checksum(dataset) -> str:
    """What the scorer should assemble: the same samples, chunked and reassembled here."""
    asm = FleetAssembler()
    for d in dataset:
        record = Samples.of(d.states, d.actions, np.zeros(len(d)), np.zeros(len(d)))
        for c in make_chunks("local", d.demonstrator_id, "", record, 300):
            asm.add(c)
    return f"{asm.checksum():08x}"


@pytest.fixture
def procs(tmp_path):
    started: list[NodeProcess] = []

    def start(name, params, node_name=None):
        p = NodeProcess(name, params, tmp_path, node_name)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()
        print(f"--- {p.name} (exit {p.proc.returncode}), last lines of {p.log} ---\n{p.tail(30)}")  # shown on failure


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def wait_for_expertise(client, expertise, status) -> None:
    """Until the scorer publishes its expertise; fail fast with its reason if Stage 1 fails."""

    def done() -> bool:
        if status.last is not None and status.last.phase == "failed":
            raise AssertionError(f"the scorer failed: {status.last.message}")
        return expertise.last is not None

    client.spin_until(done, what="the expertise")


class Watch:
    """Keeps every message a topic delivers."""

    def __init__(self, client, msg_type, topic, qos):
        self.msgs = []
        client.node.create_subscription(msg_type, topic, self.msgs.append, qos)

    @property
    def last(self):
        return self.msgs[-1] if self.msgs else None


def assert_trust_published(msg: FleetExpertise, out: Path) -> None:
    """The topic carries the verdict and intervals that trust.json holds, each interval around its α̂."""
    trust = json.loads((out / "trust.json").read_text())
    assert (msg.trusted, list(msg.trust_reasons)) == (trust["trusted"], trust["reasons"])
    assert list(msg.trust_cautions) == trust["cautions"]
    assert msg.trusted == (not msg.trust_reasons) and msg.interval_level == trust["level"] == 0.9
    assert msg.model == trust["model"] == json.loads((out / "model" / "model.json").read_text())["model"]
    for d in msg.demonstrators:
        assert [d.alpha_low, d.alpha_high] == trust["intervals"][d.demonstrator_id]
        assert 0.0 <= d.alpha_low <= d.alpha <= d.alpha_high <= 1.0


def test_late_scorer_gets_every_sample_once_and_the_oracle_aligns_it(tmp_path, procs, client):
    dataset, _ = write_fleet(tmp_path / "fleet")
    summary = Watch(client, IngestSummary, "/fleet/ingest_summary", LATCHED_FROM_MANY)
    # two ingest nodes with overlapping demonstrators: demo_1 arrives twice and must count once
    procs(
        "ingest",
        {"fleet": tmp_path / "fleet", "demonstrators": ["demo_0", "demo_1"], "chunk_size": 300},
        node_name="ingest_a",
    )
    procs(
        "ingest",
        {"fleet": tmp_path / "fleet", "demonstrators": ["demo_1", "demo_2"], "chunk_size": 300},
        node_name="ingest_b",
    )
    client.spin_until(
        lambda: {"/ingest_a", "/ingest_b"} <= {m.source_id for m in summary.msgs if m.finished},
        what="both ingests to finish",
    )
    # the scorer starts only now: transient-local replay must still deliver everything
    procs("scorer", {"output_dir": tmp_path / "out", **FAST})
    procs("oracle", {"fleet": tmp_path / "fleet"})
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    wait_for_expertise(client, expertise, Watch(client, ScorerStatus, "/scorer/status", STATUS))
    msg = expertise.last
    assert msg.run_id.startswith(local_checksum(dataset))  # every sample, exactly once, unaltered
    assert [d.num_samples for d in msg.demonstrators] == [1000, 1000, 1000]
    assert msg.alignment in ("verified", "flipped")
    alpha = np.array([d.alpha for d in msg.demonstrators])
    assert np.abs(alpha - np.array(ALPHAS)).mean() < 0.03
    assert msg.pool == "episode" and msg.homogeneity > 0  # the ingest carried every sample's episode
    assert_trust_published(msg, tmp_path / "out")
    # a late subscriber still gets the latched expertise and every score chunk
    late = Client("late_subscriber")
    try:
        late_expertise = Watch(late, FleetExpertise, "/scorer/expertise", LATCHED)
        scores = Watch(late, ScoreChunk, "/scorer/scores", REPLAYED_STREAM)
        late.spin_until(
            lambda: (
                late_expertise.last is not None
                and sum(len(c.scores) for c in scores.msgs if c.run_id == msg.run_id) == 3000
            ),
            what="latched expertise and scores",
        )
        assert late_expertise.last.run_id == msg.run_id
    finally:
        late.close()
    response = client.call(
        GetScores, "/scorer/get_scores", GetScores.Request(demonstrator_id="demo_2", start=10, stop=20)
    )
    assert response.ok and len(response.scores) == 10
    bad = client.call(GetScores, "/scorer/get_scores", GetScores.Request(demonstrator_id="nobody"))
    assert not bad.ok and "unknown demonstrator 'nobody'" in bad.message
    assert (tmp_path / "out" / "model" / "model.json").is_file()


def test_expert_inverts_and_bad_verdicts_change_nothing(tmp_path, procs, client):
    write_fleet(tmp_path / "fleet", seed=1)
    procs("ingest", {"fleet": tmp_path / "fleet"})
    # training must outlast discovery (up to ~2.5 s here) so the probes below see it: 60 epochs took
    # 1.0 s with bfloat16 on an AVX512-BF16 EPYC, and the test once saw no `training` status at all
    epochs = 300
    scorer = procs("scorer", {"output_dir": tmp_path / "out", **FAST, "epochs": epochs, "verdict_timeout_s": 300.0})
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    latencies = []

    def probe():
        t0 = time.monotonic()
        r = client.call(GetAlignmentQuery, "/scorer/alignment_query", GetAlignmentQuery.Request())
        latencies.append(time.monotonic() - t0)
        return r

    client.spin_until(lambda: status.last is not None and status.last.phase == "training", what="training")
    early, seen = [], []
    while status.last.phase == "training":
        early.append(probe())
        seen.append(status.last)
        client.executor.spin_once(timeout_sec=0.05)
    # each status names the model and its unit: restart k of the paper's 2, epoch e of `epochs`
    units = {(m.model, m.restart, m.restarts_total, m.epochs_total) for m in seen if m.epoch > 0}
    assert units and units <= {("paper", 0, 2, epochs), ("paper", 1, 2, epochs)}, units
    assert any(not r.ok and "no model yet" in r.message for r in early)  # it says so at once
    assert latencies and sorted(latencies)[len(latencies) // 2] < 0.1, latencies  # answers while EM trains
    client.spin_until(lambda: status.last.phase == "awaiting_verdict", what="awaiting_verdict")
    held = status.last  # the fit held, not the last unit trained (with auto, that can be a rival fit)
    assert (held.model, held.epoch, held.eta_s) == ("paper", 0, 0.0) and held.dispersion > 0
    query = probe()
    n = len(query.samples)
    assert query.ok and n == 5 + 2 * 5  # the orientation's 5 and 5 label checks of each label
    wrong_len = client.call(
        SubmitAlignmentVerdict,
        "/scorer/alignment_verdict",
        SubmitAlignmentVerdict.Request(query_id=query.query_id, label_correct=[False] * (n - 1)),
    )
    assert not wrong_len.accepted and "14 answers for 15 samples" in wrong_len.message
    unknown = client.call(
        SubmitAlignmentVerdict,
        "/scorer/alignment_verdict",
        SubmitAlignmentVerdict.Request(query_id="nope", label_correct=[False] * n),
    )
    assert not unknown.accepted and "unknown query_id 'nope'" in unknown.message
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    client.executor.spin_once(timeout_sec=0.5)
    assert expertise.last is None  # still held back: nothing was accepted
    before = client.call(GetScores, "/scorer/get_scores", GetScores.Request(demonstrator_id="demo_0")).scores
    verdict = client.call(
        SubmitAlignmentVerdict,
        "/scorer/alignment_verdict",
        SubmitAlignmentVerdict.Request(query_id=query.query_id, label_correct=[False] * n),
    )
    assert verdict.accepted and verdict.flipped
    client.spin_until(lambda: expertise.last is not None, what="the flipped expertise")
    assert expertise.last.alignment == "flipped"
    assert_trust_published(expertise.last, tmp_path / "out")  # assessed again on the flipped α̂
    after = client.call(GetScores, "/scorer/get_scores", GetScores.Request(demonstrator_id="demo_0")).scores
    np.testing.assert_allclose(np.asarray(after), 1 - np.asarray(before), atol=1e-6)
    stale = client.call(
        SubmitAlignmentVerdict,
        "/scorer/alignment_verdict",
        SubmitAlignmentVerdict.Request(query_id=query.query_id, label_correct=[True] * n),
    )
    assert not stale.accepted
    assert scorer.stop(signal.SIGTERM) == 0  # clean shutdown


def garble_a_chunk(bag):
    """Overwrite bytes in the middle of the second chunk's compressed data (a rosbags MCAP has no CRCs)."""
    from mcap.reader import make_reader

    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "rb") as fh:
        chunk = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    data = bytearray(mcap.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 16] = b"\xff" * 16
    mcap.write_bytes(bytes(data))


def write_wrong_type_bag(path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/demo/sample", "std_msgs/msg/String", typestore=store)
        w.write(conn, 1, store.serialize_cdr(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))


def test_bad_bags_are_reported_and_the_rest_flow(tmp_path, procs, client):
    fleet = tmp_path / "fleet"
    write_fleet(fleet, alphas=[0.15, 0.5, 0.85, 0.3, 0.6], samples=20_000, nan_rows=(5, 6, 7))
    mcap = next((fleet / "demo_3").glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])  # truncated
    garble_a_chunk(fleet / "demo_4")
    write_wrong_type_bag(fleet / "wrong_type")
    shutil.copytree(SAMPLES / "mcap" / "talker", fleet / "no_such_topic")  # written by rosbag2 itself
    before = {p: p.read_bytes() for p in fleet.rglob("*") if p.is_file()}
    ingest = procs("ingest", {"fleet": fleet})
    summary = Watch(client, IngestSummary, "/fleet/ingest_summary", LATCHED_FROM_MANY)
    client.spin_until(lambda: summary.last is not None and summary.last.finished, what="ingest to finish")
    reports = {r.demonstrator_id: r for r in summary.last.reports}
    assert reports["demo_0"].status == "partial" and reports["demo_0"].accepted == 19_997
    assert any("3 samples with NaN/inf rejected (first at sample 5" in r for r in reports["demo_0"].reasons)
    assert reports["demo_1"].status == reports["demo_2"].status == "ok"
    assert reports["demo_3"].status == "partial" and 0 < reports["demo_3"].accepted < 20_000
    assert "salvaged" in reports["demo_3"].reasons[0]
    assert reports["demo_4"].status == "partial" and 0 < reports["demo_4"].accepted < 20_000
    assert "damaged chunk" in " ".join(reports["demo_4"].reasons)
    assert reports["wrong_type"].status == "failed"
    assert "carries std_msgs/msg/String, expected hetero_il_msgs/msg/DemoSample" in reports["wrong_type"].reasons[0]
    assert (
        reports["no_such_topic"].status == "failed" and "no topic /demo/sample" in reports["no_such_topic"].reasons[0]
    )
    assert ingest.proc.poll() is None  # bad bags do not stop the node
    assert {p: p.read_bytes() for p in fleet.rglob("*") if p.is_file()} == before  # inputs untouched
    # and what was accepted reaches the scorer
    scorer_params = {**FAST, "batch_size": 2000, "epochs": 10, "expected_demonstrators": 5, "wait_for_verdict": False}
    procs("scorer", {"output_dir": tmp_path / "out", **scorer_params})
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    wait_for_expertise(client, expertise, Watch(client, ScorerStatus, "/scorer/status", STATUS))
    counts = {d.demonstrator_id: d.num_samples for d in expertise.last.demonstrators}
    assert counts == {k: reports[k].accepted for k in ("demo_0", "demo_1", "demo_2", "demo_3", "demo_4")}
    assert expertise.last.alignment == "not_requested"


def test_restarted_scorer_resumes_from_its_finished_restarts(tmp_path, procs, client):
    write_fleet(tmp_path / "fleet", seed=2)
    procs("ingest", {"fleet": tmp_path / "fleet"})
    params = {"output_dir": tmp_path / "out", **FAST, "wait_for_verdict": False}
    first = procs("scorer", params, node_name="scorer")
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    wait_for_expertise(client, expertise, status)
    alpha = [d.alpha for d in expertise.last.demonstrators]
    restarts = sorted((tmp_path / "out" / "restarts").glob("restart_*.json"))
    assert len(restarts) == FAST["restarts"]
    stamps = [p.stat().st_mtime_ns for p in restarts]
    assert first.stop(signal.SIGINT) == 0
    expertise.msgs.clear()
    procs("scorer", params, node_name="scorer")
    client.spin_until(
        lambda: (
            expertise.last is not None
            and expertise.last.run_id.endswith("-r1")
            and "Stage 1 finished" in (tmp_path / "scorer.log").read_text()
        ),
        what="the resumed expertise",
    )
    second_log = tmp_path / "scorer.2.log"  # the first run's log is kept: the second writes a new one
    client.spin_until(lambda: "Stage 1 finished" in second_log.read_text(), what="the second scorer's log")
    assert [d.alpha for d in expertise.last.demonstrators] == alpha
    assert [p.stat().st_mtime_ns for p in restarts] == stamps  # loaded, not trained again


def test_the_scorer_streams_its_fit_to_a_rerun_recording(tmp_path, procs, client):
    from test_viewer import read_recording, series

    write_fleet(tmp_path / "fleet", samples=400)
    procs("ingest", {"fleet": tmp_path / "fleet"})
    params = {"output_dir": tmp_path / "out", **FAST, "wait_for_verdict": False, "viewer": "rerun"}
    scorer = procs("scorer", params)
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    wait_for_expertise(client, expertise, Watch(client, ScorerStatus, "/scorer/status", STATUS))
    assert scorer.stop() == 0  # the recording is finished when the node stops
    (_, recording_id), rows = read_recording(tmp_path / "out" / "stage1.rrd")
    msg = expertise.last
    assert msg.run_id == f"{recording_id}-r1"
    for d in msg.demonstrators:
        for name, value in (("alpha", d.alpha), ("low", d.alpha_low), ("high", d.alpha_high)):
            assert series(rows[f"/expertise/{d.demonstrator_id}/{name}"], "revision") == ([1], [value])
        scored = [r for k, v in rows.items() if k.startswith(f"/scores/{d.demonstrator_id}/") for r in v]
        assert sorted(r["sample"] for r in scored) == list(range(d.num_samples))
        bag = read_demo_bag(tmp_path / "fleet" / d.demonstrator_id)
        finite = np.isfinite(bag.states).all(axis=1) & np.isfinite(bag.actions).all(axis=1)
        # the bag's own stamps, carried by the chunks: the node path keeps each sample's bag time
        assert [r["stamp"] for r in sorted(scored, key=lambda r: r["sample"])] == bag.stamps_ns[finite].tolist()
    epochs = [k for k in rows if k.startswith("/stage1/log_likelihood/paper/restart_")]
    assert len(epochs) == FAST["restarts"] and all(len(rows[k]) == FAST["epochs"] for k in epochs)
