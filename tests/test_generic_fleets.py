"""Fleets of robot bags on every path: message types, episodes from the data, oracle labels, fleet.yaml
checks, skipped bags, foreign rosbag2 bags, and the README's generic example end to end."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bag_fixtures import (
    T,
    drop_stored_types,
    float64_arrays,
    header,
    joint_states,
    pose,
    twist,
    write_bag,
)

from hetero_il_ros.app.contracts import EXIT_OK, EXIT_UNTRUSTED
from hetero_il_ros.bag_io.fleet import read_fleet
from hetero_il_ros.bag_io.fleet_options import FleetOptions
from hetero_il_ros.bag_io.generic import read_bag
from hetero_il_ros.bag_io.reader import BagReadError
from hetero_il_ros.cli import main

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT.parent / "shared" / "data" / "rosbag2-samples"
POLICIES = ROOT / "bags" / "policies" / "Hopper-v5"
FAST = ["--restarts", "2", "--epochs", "15", "--lr", "1e-3", "--batch-size", "300"]
UNTRUSTED = ["--accept-untrusted"]  # FAST settings on small fleets give wide intervals: exit 3 otherwise
STAGE2 = ["--trainer-iterations", "1", "--env-steps", "150", "--learning-starts", "100", "--eval-episodes", "1"]
N = 60
PERIOD = 10_000_000


def times(n=N, start=1_000_000_000, gaps=()):
    """n stamps PERIOD apart; after each index in `gaps` a 1 s pause."""
    t = start + PERIOD * np.arange(n, dtype=np.int64)
    for g in gaps:
        t[g:] += 1_000_000_000
    return t


def snapshot(root: Path) -> dict:
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}


# -- message types -----------------------------------------------------------------------------------
JOINTS = ["hip", "knee", "ankle"]


def odometry(t, v):
    cov = np.zeros(36)
    return T["nav_msgs/msg/Odometry"](
        header=header(t),
        child_frame_id="base",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(v[:7]), covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(v[7:13]), covariance=cov),
    )


def trajectory(t, v):
    point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.asarray(v, np.float64),
        velocities=np.zeros(0),
        accelerations=np.zeros(0),
        effort=np.zeros(0),
        time_from_start=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
    )
    return T["trajectory_msgs/msg/JointTrajectory"](header=header(t), joint_names=JOINTS, points=[point])


def joy(t, v):
    return T["sensor_msgs/msg/Joy"](header=header(t), axes=np.asarray(v, np.float32), buttons=np.zeros(2, np.int32))


STATE_KINDS = {  # name -> (dims, topic spec suffix, message builder (t, row) or None for the JointState helper)
    "joint_state_shuffled_with_velocity": (6, "", None),
    "odometry": (13, "", odometry),
    "pose_stamped": (7, "", lambda t, v: T["geometry_msgs/msg/PoseStamped"](header=header(t), pose=pose(v))),
    "float64_array": (4, "", "array"),
    "trajectory_first_point": (3, "", trajectory),
}
ACTION_KINDS = {
    "float32_array": (2, "", "array32"),
    "twist": (6, "", lambda t, v: twist(v)),
    "twist_stamped": (6, "", lambda t, v: T["geometry_msgs/msg/TwistStamped"](header=header(t), twist=twist(v))),
    "joy": (3, "", joy),
    "twist_by_path": (2, ":linear.x,angular.z", lambda t, v: twist([v[0], 0, 0, 0, 0, v[1]])),
}
CASES = [  # state, action, storage, stored types
    ("joint_state_shuffled_with_velocity", "float32_array", "mcap", True),
    ("odometry", "twist", "sqlite3", True),
    ("pose_stamped", "twist_stamped", "sqlite3", False),
    ("float64_array", "joy", "mcap", True),
    ("trajectory_first_point", "twist_by_path", "sqlite3", False),
]


def messages(kind, dims, build, t, values):
    if build is None:
        return joint_states(t, values[:, :3], JOINTS, velocities=values[:, 3:], shuffle_seed=1)
    if build in ("array", "array32"):
        type_name = "std_msgs/msg/Float32MultiArray" if build == "array32" else "std_msgs/msg/Float64MultiArray"
        return float64_arrays(t, values, type_name)
    return [(int(ti), build(int(ti), v)) for ti, v in zip(t, values, strict=True)]


@pytest.mark.parametrize(("state", "action", "storage", "stored_types"), CASES)
def test_state_and_action_of_common_message_types(tmp_path, state, action, storage, stored_types):
    rng = np.random.default_rng(0)
    s_dim, _, s_build = STATE_KINDS[state]
    a_dim, a_fields, a_build = ACTION_KINDS[action]
    s_values, a_values = rng.normal(size=(N, s_dim)), rng.normal(size=(N, a_dim))
    t = times()
    bag = tmp_path / "bag"
    write_bag(
        bag,
        {
            "/state": messages(state, s_dim, s_build, t, s_values),
            "/action": messages(action, a_dim, a_build, t + 2_000_000, a_values),
        },
        storage,
    )
    if not stored_types:
        drop_stored_types(bag)
    options = FleetOptions(
        state_topic=("/state",),
        action_topic="/action" + a_fields,
        joint_names=tuple(JOINTS) if s_build is None else (),
        with_velocity=s_build is None,
    )
    rec = read_bag(bag, options, "robot")
    assert len(rec) == N and rec.problems == []
    expected_state = s_values
    if s_build is None:  # joints put back in the asked order, velocities after the positions
        expected_state = np.hstack([s_values[:, :3], s_values[:, 3:]])
    np.testing.assert_allclose(rec.states, expected_state, rtol=1e-6)
    np.testing.assert_allclose(rec.actions, a_values, rtol=1e-6)
    assert (rec.episodes == 0).all() and (rec.steps == np.arange(N)).all()


def test_several_state_topics_are_concatenated(tmp_path):
    rng = np.random.default_rng(1)
    js, p, cmd = rng.normal(size=(N, 3)), rng.normal(size=(N, 7)), rng.normal(size=(N, 2))
    t = times()
    write_bag(
        tmp_path / "bag",
        {
            "/joint_states": joint_states(t, js, JOINTS, shuffle_seed=2),
            "/pose": [(int(ti) + 500_000, pose(v)) for ti, v in zip(t, p, strict=True)],  # 0.5 ms later, no header
            "/cmd": float64_arrays(t + 2_000_000, cmd),
        },
        "sqlite3",
    )
    options = FleetOptions(
        state_topic=("/joint_states", "/pose"), action_topic="/cmd", joint_names=tuple(JOINTS), pairing="nearest"
    )
    rec = read_bag(tmp_path / "bag", options, "robot")
    assert rec.states.shape == (N, 10)
    np.testing.assert_allclose(rec.states, np.hstack([js, p]), rtol=1e-6)


def test_a_field_that_does_not_exist_is_named(tmp_path):
    write_bag(tmp_path / "bag", {"/cmd": [(1, twist(np.ones(6)))], "/s": float64_arrays([1], [np.ones(2)])})
    options = FleetOptions(state_topic=("/s",), action_topic="/cmd:linear.w")
    with pytest.raises(BagReadError, match=r"field 'linear.w': no 'w' in geometry_msgs__msg__Vector3"):
        read_bag(tmp_path / "bag", options, "robot")


# -- episodes ----------------------------------------------------------------------------------------
def robot_bag(path, gaps=(), n=N, seed=0, storage="mcap", extra=None):
    rng = np.random.default_rng(seed)
    t = times(n, gaps=gaps)
    topics = {
        "/joint_states": joint_states(t, rng.normal(size=(n, 3)), JOINTS, shuffle_seed=seed),
        "/cmd": float64_arrays(t + 2_000_000, rng.normal(size=(n, 2))),
        **(extra or {}),
    }
    return write_bag(path, topics, storage)


def test_episodes_begin_at_pauses_in_the_state_stream(tmp_path):
    robot_bag(tmp_path / "bag", gaps=(20, 45))
    options = FleetOptions(state_topic=("/joint_states",), action_topic="/cmd")
    rec = read_bag(tmp_path / "bag", options, "robot")
    np.testing.assert_array_equal(rec.episodes, [0] * 20 + [1] * 25 + [2] * 15)
    np.testing.assert_array_equal(rec.steps, [*range(20), *range(25), *range(15)])
    one = read_bag(tmp_path / "bag", options.replace(episode_gap_s=2.0), "robot")  # a 1 s pause is not enough
    assert (one.episodes == 0).all()


def test_episodes_from_a_marker_topic_or_one_per_bag(tmp_path):
    marker = T["std_msgs/msg/String"]
    robot_bag(
        tmp_path / "bag", extra={"/episode": [(1_000_000_000, marker(data="a")), (1_300_000_000, marker(data="b"))]}
    )
    options = FleetOptions(
        state_topic=("/joint_states",), action_topic="/cmd", episode_rule="topic", episode_topic="/episode"
    )
    rec = read_bag(tmp_path / "bag", options, "robot")
    np.testing.assert_array_equal(rec.episodes, [0] * 30 + [1] * 30)
    # one bag per episode: a demonstrator with a list of bags, each read whole
    fleet = tmp_path / "fleet"
    for name, gaps in (("a1", (10,)), ("a2", ()), ("b1", ())):
        robot_bag(fleet / name, gaps=gaps, seed=len(name))
    (fleet / "fleet.yaml").write_text(
        "version: 1\ndemonstrators:\n  alice: [a1, a2]\n  bob: b1\n"
        "state_topic: /joint_states\naction_topic: /cmd\nepisode_rule: bag\n"
    )
    read = read_fleet(fleet)
    np.testing.assert_array_equal(read.recordings["alice"].episodes, [0] * N + [1] * N)
    assert [p.bag.name for p in read.recordings["alice"].parts] == ["a1", "a2"]
    by_gap = read_fleet(fleet, {"episode_rule": "gap"})  # the flag overrides the file
    np.testing.assert_array_equal(by_gap.recordings["alice"].episodes, [0] * 10 + [1] * 50 + [2] * N)


# -- a generic fleet through score, with labels ------------------------------------------------------
def labelled_fleet(root: Path, alphas=(0.2, 0.5, 0.8), n=400, storage="mcap") -> dict[str, np.ndarray]:
    """Demonstrators whose optimal samples have action = +state[:2], the others -state[:2]; labels beside."""
    rng = np.random.default_rng(3)
    labels = {}
    for i, alpha in enumerate(alphas):
        demo = f"op-{i}"
        states = rng.normal(size=(n, 3))
        episodes = np.repeat(np.arange(n // 20), 20)
        optimal = np.repeat(rng.random(n // 20) < alpha, 20)
        actions = np.where(optimal[:, None], states[:, :2], -states[:, :2]) + 0.05 * rng.normal(size=(n, 2))
        t = times(n, gaps=[k * 20 for k in range(1, n // 20)])
        write_bag(
            root / demo,
            {"/js": joint_states(t, states, JOINTS, shuffle_seed=i), "/cmd": float64_arrays(t + 1_000_000, actions)},
            storage,
        )
        labels[demo] = optimal
        (root / "truth").mkdir(exist_ok=True)
        np.save(root / "truth" / f"{demo}.npy", optimal)
        assert len(np.unique(episodes)) == n // 20
    return labels


def test_generic_fleet_scores_with_oracle_labels_and_keeps_episodes(tmp_path, capsys):
    labels = labelled_fleet(tmp_path / "fleet")
    run = tmp_path / "run"
    args = ["score", "--fleet", str(tmp_path / "fleet"), "--state-topic", "/js", "--action-topic", "/cmd"]
    labelled = ["--oracle-labels", str(tmp_path / "fleet" / "truth")]
    assert main([*args, *labelled, "--out", str(run), *FAST, *UNTRUSTED]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("op-")}
    for demo, optimal in labels.items():
        assert float(rows[demo][3]) == pytest.approx(optimal.mean(), abs=1e-4)  # alpha_true from the labels
    with np.load(run / "scores.npz") as npz:
        np.testing.assert_array_equal(npz["episodes/op-1"], np.repeat(np.arange(20), 20))
        assert len(npz["scores/op-1"]) == 400
    fleet_json = json.loads((run / "fleet.json").read_text())
    assert fleet_json["skipped"] == [] and fleet_json["options"]["state_topic"] == ["/js"]


def test_oracle_labels_of_the_wrong_length_are_refused(tmp_path, capsys):
    labelled_fleet(tmp_path / "fleet")
    np.save(tmp_path / "fleet" / "truth" / "op-2.npy", np.zeros(399, bool))
    before = snapshot(tmp_path / "fleet")
    args = ["score", "--fleet", str(tmp_path / "fleet"), "--state-topic", "/js", "--action-topic", "/cmd"]
    assert main([*args, "--oracle-labels", str(tmp_path / "fleet" / "truth"), *FAST]) == 2
    err = capsys.readouterr().err
    assert "op-2.npy: 399 labels, but demonstrator 'op-2' has 400 samples in its bags" in err
    assert snapshot(tmp_path / "fleet") == before


# -- skipped and foreign bags ------------------------------------------------------------------------
def test_a_foreign_bag_is_skipped_and_named_and_the_rest_is_scored(tmp_path, capsys):
    fleet = tmp_path / "fleet"
    labelled_fleet(fleet)
    shutil.copytree(SAMPLES / "mcap" / "talker", fleet / "talker")  # written by rosbag2 itself
    shutil.rmtree(fleet / "truth")
    before = snapshot(fleet)
    run = tmp_path / "run"
    args = ["score", "--fleet", str(fleet), "--state-topic", "/js", "--action-topic", "/cmd", "--out", str(run)]
    assert main([*args, *FAST, *UNTRUSTED]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if "'talker'" in x)
    assert "skipped: no topic /js; the bag has /parameter_events, /rosout, /topic" in line
    skipped = json.loads((run / "fleet.json").read_text())["skipped"]
    assert [s["demonstrator"] for s in skipped] == ["talker"] and "no topic /js" in skipped[0]["reason"]
    report = tmp_path / "report.html"
    assert main(["report", "--fleet", str(fleet), "--run", str(run), "--out", str(report), *args[3:7]]) == 0
    html = report.read_text()
    assert "Skipped bags" in html and "no topic /js" in html
    assert snapshot(fleet) == before


def service_event_bag(path: Path) -> Path:
    """An MCAP with a service-event topic as rosbag2 records it (its .srv text as the schema), plus a String."""
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start("ros2", "test")
        srv = w.register_schema("example_interfaces/srv/AddTwoInts_Event", "ros2msg", b"int64 a\n---\nint64 sum\n")
        chatter = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        w.add_message(w.register_channel("/add_two_ints/_service_event", "cdr", srv), 2, b"\x00\x01\x00\x00", 2)
        w.add_message(
            w.register_channel("/chatter", "cdr", chatter), 1, b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00\x00", 1
        )
        w.finish()
    return path


@pytest.mark.parametrize("generic", [False, True])
def test_a_fleet_of_only_foreign_bags_is_refused_naming_every_bag_and_its_topics(tmp_path, capsys, generic):
    fleet = tmp_path / "fleet"
    fleet.mkdir()
    for storage in ("mcap", "sqlite3"):
        for bag in ("talker", "wbag"):  # wbag: split over 5 files; sqlite3/wbag stores no type definitions
            shutil.copytree(SAMPLES / storage / bag, fleet / f"{bag}_{storage}")
    service_event_bag(fleet / "services.mcap")
    before = snapshot(fleet)
    flags = ["--state-topic", "/js", "--action-topic", "/cmd"] if generic else []
    assert main(["score", "--fleet", str(fleet), *flags, *FAST]) == 2
    err = capsys.readouterr().err
    topic = "/js" if generic else "/demo/sample"
    warnings = [x for x in err.splitlines() if x.startswith("warning:")]
    assert len(warnings) == 5  # one line per bag, before the refusal
    for name, has in [
        ("talker_mcap", "/parameter_events, /rosout, /topic"),
        ("talker_sqlite3", "/parameter_events, /rosout, /topic"),
        ("wbag_mcap", "AAA, BBB, CCC"),
        ("wbag_sqlite3", "AAA, BBB, CCC"),
        ("services", "/add_two_ints/_service_event, /chatter"),
    ]:
        assert any(f"'{name}'" in w and f"no topic {topic}; the bag has {has}" in w for w in warnings), name
    refusal = err[err.index("hetero-il score:") :]
    assert "0 usable demonstrator(s)" in refusal and refusal.count("  - demonstrator") == 5
    assert "Could not parse" not in err
    assert snapshot(fleet) == before


# -- fleet.yaml --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("manifest", "message"),
    [
        ("demonstrators: {a: a, b: b}\nstate_topics: /js\n", "unknown key(s) state_topics; known keys: version"),
        ("demonstrators: {a: a, b: b}\ntolerance_s: fast\n", "tolerance_s must be a number >= 0, got 'fast'"),
        ("demonstrators: {a: a, b: b}\npairing: closest\n", "pairing must be one of previous, nearest"),
        ("demonstrators: {a: a, b: nope}\n", "demonstrators.b: nope does not exist"),
        ("demonstrators: {a: a, ../../x: b}\n", "demonstrator id '../../x' is not a plain name"),
        ("demonstrators: {a: a, b: ../outside}\n", "demonstrators.b: ../outside lies outside the manifest's folder"),
        ("version: 2\ndemonstrators: {a: a, b: b}\n", "version 2 is not supported"),
        ("demonstrators: {a: a, b: [b, 3]}\n", "demonstrators.b must be a bag path, a folder of bags or a list"),
    ],
)
def test_fleet_yaml_mistakes_are_errors_naming_the_key(tmp_path, capsys, manifest, message):
    fleet = tmp_path / "fleet"
    for name in ("a", "b"):
        robot_bag(fleet / name, n=5)
    robot_bag(tmp_path / "outside", n=5)
    (fleet / "fleet.yaml").write_text(manifest)
    before = snapshot(tmp_path)
    assert main(["score", "--fleet", str(fleet), *FAST]) == 2
    err = capsys.readouterr().err
    assert str(fleet / "fleet.yaml") in err and message in err
    assert snapshot(tmp_path) == before


def test_paths_outside_the_manifest_folder_need_the_explicit_flag(tmp_path):
    fleet = tmp_path / "fleet"
    for name in ("a", "b"):
        robot_bag(tmp_path / name, seed=ord(name))
    fleet.mkdir()
    (fleet / "fleet.yaml").write_text(
        "demonstrators: {a: ../a, b: ../b}\nstate_topic: /joint_states\naction_topic: /cmd\n"
    )
    with pytest.raises(ValueError, match="lies outside the manifest's folder"):
        read_fleet(fleet)
    assert sorted(read_fleet(fleet, {"allow_outside_paths": True}).recordings) == ["a", "b"]
    (fleet / "fleet.yaml").write_text("demonstrators: {a: ../a}\nallow_outside_paths: true\n")  # not the file's call
    with pytest.raises(ValueError, match="unknown key"):
        read_fleet(fleet)


# -- the node suite on generic bags ------------------------------------------------------------------
def test_the_ingest_node_takes_the_fleet_settings_as_parameters(tmp_path):
    from ros_harness import Client, isolate_ros

    from hetero_il_ros.pipeline import NodeProcess

    isolate_ros()
    from hetero_il_msgs.msg import DemonstrationChunk, IngestSummary

    from hetero_il_ros.nodes.common import LATCHED_FROM_MANY, REPLAYED_STREAM, chunk_from_msg

    fleet = tmp_path / "fleet"
    labelled_fleet(fleet, n=100)
    shutil.copytree(SAMPLES / "sqlite3" / "talker", fleet / "talker")
    client = Client()
    summaries, chunks = [], []
    client.node.create_subscription(IngestSummary, "/fleet/ingest_summary", summaries.append, LATCHED_FROM_MANY)
    client.node.create_subscription(DemonstrationChunk, "/fleet/demonstrations", chunks.append, REPLAYED_STREAM)
    params = {"fleet": fleet, "state_topic": ["/js"], "action_topic": "/cmd", "episode_gap_s": 0.5}
    ingest = NodeProcess("ingest", params, tmp_path)
    try:
        client.spin_until(lambda: summaries and summaries[-1].finished, what="ingest to finish")
        reports = {r.demonstrator_id: r for r in summaries[-1].reports}
        assert {k: r.accepted for k, r in reports.items() if r.accepted} == {"op-0": 100, "op-1": 100, "op-2": 100}
        assert reports["talker"].status == "failed" and "no topic /js; the bag has" in reports["talker"].reasons[0]
        client.spin_until(lambda: len(chunks) >= 3, what="the chunks")
        episodes = {c.demonstrator_id: chunk_from_msg(c).episodes for c in chunks}
        np.testing.assert_array_equal(episodes["op-1"], np.repeat(np.arange(5), 20))  # 1 s pauses > 0.5 s
    finally:
        assert ingest.stop() == 0, ingest.output()
        client.close()


def test_the_oracle_node_stays_up_on_a_fleet_without_labels(tmp_path):
    from ros_harness import isolate_ros

    from hetero_il_ros.pipeline import NodeProcess

    isolate_ros()
    labelled_fleet(tmp_path / "fleet", n=100)
    params = {"fleet": tmp_path / "fleet", "state_topic": ["/js"], "action_topic": "/cmd"}
    oracle = NodeProcess("oracle", params, tmp_path)
    try:
        deadline = time.monotonic() + 60
        while "no ground truth" not in oracle.output() and time.monotonic() < deadline:
            assert oracle.proc.poll() is None, oracle.output()
            time.sleep(0.2)
        assert "no ground truth to answer alignment queries from" in oracle.output()
        assert oracle.proc.poll() is None
    finally:
        assert oracle.stop() in (0, -15), oracle.output()
    assert "Traceback" not in oracle.output()


# -- the README's generic example --------------------------------------------------------------------
def readme_generic_example() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- generic-example -->", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    return [shlex.split(c) for c in block.replace("\\\n", " ").strip().splitlines()]


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    """The README's commands as written, on a small fleet (3 x 1500 samples) with quick Stage 1/2 settings,
    and the same fleet recorded in our native format."""
    tmp = tmp_path_factory.mktemp("readme")
    commands = [[a.replace("/tmp/", f"{tmp}/") for a in c] for c in readme_generic_example()]
    assert [c[1] for c in commands] == ["record", "score", "export", "report", "pipeline"]
    small = ["--alphas", "0.2,0.5,0.8", "--samples", "1500"]
    record, score, export, report, pipeline = commands
    assert main([*record[1:], *small]) == 0
    native = tmp / "native"
    assert main([*record[1:], *small, "--bag-format", "schema", "--out", str(native)]) == 0
    assert main([*score[1:], *FAST, *UNTRUSTED]) == 0
    assert main(["score", "--fleet", str(native), "--out", str(tmp / "native_run"), *FAST, *UNTRUSTED]) == 0
    return tmp, commands, export, report, pipeline


def test_readme_generic_example_matches_the_native_format(readme_run):
    tmp, _, export, report, _ = readme_run
    generic = json.loads((tmp / "robots_run" / "expertise.json").read_text())["alpha"]
    native = json.loads((tmp / "native_run" / "expertise.json").read_text())["alpha"]
    assert generic == native and len(generic) == 3
    with np.load(tmp / "robots_run" / "scores.npz") as g, np.load(tmp / "native_run" / "scores.npz") as n:
        for demo in generic:
            np.testing.assert_array_equal(g[f"episodes/{demo}"], n[f"episodes/{demo}"])
            np.testing.assert_allclose(g[f"scores/{demo}"], n[f"scores/{demo}"], atol=1e-6)
    assert main(export[1:]) == 0
    with np.load(tmp / "robots_best" / "curated.npz") as curated:
        assert len(curated["scores"]) == 1350 and curated["episode"].max() > 0  # the episodes kept
    assert main(report[1:]) == 0
    assert "Estimated expertise" in (tmp / "robots_report.html").read_text()


def test_readme_generic_example_runs_the_node_suite(readme_run):
    tmp, _, _, _, pipeline = readme_run
    command = [sys.executable, "-m", "hetero_il_ros.cli", *pipeline[1:], *FAST, *STAGE2, "--timeout", "240"]
    run = subprocess.run(command, capture_output=True, text=True, timeout=300)
    trusted = re.search(r"^TRUSTED$", run.stdout, re.MULTILINE) is not None
    assert run.returncode == (EXIT_OK if trusted else EXIT_UNTRUSTED), run.stderr  # as `score` would exit
    assert trusted or "the Stage 1 result is UNTRUSTED (reasons above): exit 3; --accept-untrusted" in run.stderr
    assert "alignment by oracle" in run.stderr and "ingest: 3 demonstrators, 4500 samples" in run.stderr
    rows = [line.split() for line in run.stdout.splitlines() if line.startswith("demonstrator_")]
    native = json.loads((tmp / "native_run" / "expertise.json").read_text())["alpha"]
    assert all(abs(float(alpha) - native[demo]) < 0.15 for demo, _, alpha, *_ in rows) and len(rows) == 3
    assert re.search(r"trainer: iteration 1, \d+ env steps", run.stdout)
    assert json.loads((tmp / "robots_pipeline" / "scorer" / "fleet.json").read_text())["skipped"] == []


@pytest.mark.parametrize("renamed", [False, True])
def test_joint_states_missing_a_joint_are_dropped_and_counted(tmp_path, monkeypatch, renamed):
    """Renamed joint (same byte length: the whole-topic decoder) or a joint left out (message by message);
    both give what rosbags' deserialiser gives."""
    from hetero_il_ros.bag_io import generic

    rng = np.random.default_rng(4)
    t, values = times(), rng.normal(size=(N, 3))
    msgs = joint_states(t, values, JOINTS, shuffle_seed=5)
    for i in (7, 8, 30):
        m = msgs[i][1]
        if renamed:
            m.name = [("kneX" if n == "knee" else n) for n in m.name]
        else:
            keep = [k for k, n in enumerate(m.name) if n != "knee"]
            m.name, m.position = [m.name[k] for k in keep], m.position[keep]
    write_bag(tmp_path / "bag", {"/js": msgs, "/cmd": float64_arrays(t + 1_000_000, values[:, :2])})
    options = FleetOptions(state_topic=("/js",), action_topic="/cmd", joint_names=tuple(JOINTS))
    rec = read_bag(tmp_path / "bag", options, "robot")
    assert rec.problems[0] == "3 state messages lack the position of some of the joints ['hip', 'knee', 'ankle']"
    monkeypatch.setattr(generic, "FAST_DECODE", False)
    slow = read_bag(tmp_path / "bag", options, "robot")
    np.testing.assert_array_equal(rec.states, slow.states)
    np.testing.assert_array_equal(rec.actions, slow.actions)
    assert rec.problems == slow.problems


def test_pipeline_passes_the_fleet_flags_to_ingest_and_oracle(tmp_path):
    """A folder of robot bags without fleet.yaml: the topics and the labels come from the flags alone.
    (This toy robot is not Hopper, so Stage 2 then fails on the dimensions, and the pipeline says so.)"""
    labels = labelled_fleet(tmp_path / "fleet")
    flags = ["--state-topic", "/js", "--action-topic", "/cmd", "--oracle-labels", str(tmp_path / "fleet" / "truth")]
    command = [sys.executable, "-m", "hetero_il_ros.cli", "pipeline", "--fleet", str(tmp_path / "fleet"), *flags]
    command += ["--out", str(tmp_path / "run"), "--env", "Hopper-v5", *FAST, "--timeout", "240"]
    run = subprocess.run([*command, *STAGE2], capture_output=True, text=True, timeout=300)
    failed = "hetero-il pipeline: the trainer failed: FleetError: the fleet has state dim 3 and action dim 2, but "
    assert run.returncode == 1 and failed + "Hopper-v5 observes 11 and acts with 3" in run.stderr, run.stderr
    assert "alignment by oracle" in run.stderr and "ingest: 3 demonstrators, 1200 samples" in run.stderr
    assert re.search(r"expertise \S+-r1 \(alignment (verified|flipped),", run.stdout), run.stderr
    rows = {line.split()[0]: line.split() for line in run.stdout.splitlines() if line.startswith("op-")}
    assert {k: float(r[3]) for k, r in rows.items()} == pytest.approx({k: v.mean() for k, v in labels.items()})


def test_read_bag_checks_its_options(tmp_path):
    robot_bag(tmp_path / "bag", n=5)
    options = FleetOptions(state_topic=("/joint_states",), action_topic="/cmd")
    with pytest.raises(ValueError, match="episode_rule must be one of gap, topic, bag, got 'pause'"):
        read_bag(tmp_path / "bag", options.replace(episode_rule="pause"), "robot")
    with pytest.raises(ValueError, match="episode_rule 'topic' needs an episode_topic"):
        read_bag(tmp_path / "bag", options.replace(episode_rule="topic"), "robot")
    with pytest.raises(ValueError, match="need both a state topic and an action topic"):
        read_bag(tmp_path / "bag", options.replace(action_topic=""), "robot")
