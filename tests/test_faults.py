"""The fault catalogue: damaged, hostile or missing input, and failing processes, each with its outcome.

Every case asserts what the user is told, what survives (exactly which samples are lost), and that
the input is byte-identical afterwards. The table in README.md (Reliability) lists these cases.
"""

import io
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from ros_harness import isolate_ros
from test_stage2_trainer import fleet, tiny, trainer  # noqa: F401 - `fleet` is a fixture

from hetero_il_ros.bag_io.reader import read_demo_bag
from hetero_il_ros.bag_io.topics import SAMPLE_TOPIC
from hetero_il_ros.bag_io.writer import DemoBagWriter
from hetero_il_ros.core.demonstrators import DemonstratorPolicy
from hetero_il_ros.core.folder_lock import FolderInUseError, FolderLock
from hetero_il_ros.core.stage2 import Stage2Trainer
from hetero_il_ros.core.stage2.sac_state import CheckpointError
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, typestore

isolate_ros()

from hetero_il_msgs.msg import DemonstrationChunk, FleetExpertise, ScorerStatus  # noqa: E402
from hetero_il_msgs.srv import GetAlignmentQuery, GetScores, SubmitAlignmentVerdict  # noqa: E402
from test_nodes import FAST, Watch, client, procs, write_fleet  # noqa: E402, F401 - `client` and `procs` are fixtures

from hetero_il_ros.app.contracts import FLEET_DEMONSTRATIONS  # noqa: E402
from hetero_il_ros.core.samples import Samples  # noqa: E402
from hetero_il_ros.core.synthetic import synthetic_fleet  # noqa: E402
from hetero_il_ros.fleet_transport import make_chunks  # noqa: E402
from hetero_il_ros.nodes.common import LATCHED, REPLAYED_STREAM, STATUS, chunk_to_msg  # noqa: E402
from hetero_il_ros.pipeline import NodeProcess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_FLEET = ROOT / "bags" / "default_fleet"

# -- nothing we load is unpickled -----------------------------------------------------------------

_PICKLE_EVENTS: list[str] = []
_WATCHING = [False]


def _audit(event: str, args) -> None:
    if _WATCHING[0] and event in ("pickle.find_class", "os.system"):
        _PICKLE_EVENTS.append(f"{event}{args}")


sys.addaudithook(_audit)  # audit hooks cannot be removed: this one records only while `_WATCHING`


class _Payload:
    """What an attacker plants: unpickling it creates `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant(folder: Path, marker: Path) -> dict[Path, bytes]:
    """SB3's pickle files, each one running code when unpickled; their bytes, to check they are left alone."""
    payload = pickle.dumps(_Payload(marker))
    (folder / "replay_buffer.pkl").write_bytes(payload)
    with zipfile.ZipFile(folder / "sac.zip", "w") as z:
        z.writestr("data", payload)
        z.writestr("policy.pth", payload)
    return {p: p.read_bytes() for p in (folder / "replay_buffer.pkl", folder / "sac.zip")}


def _watching_pickle(fn):
    _PICKLE_EVENTS.clear()
    _WATCHING[0] = True
    try:
        return fn()
    finally:
        _WATCHING[0] = False


def test_planted_pickles_in_a_checkpoint_are_never_loaded_and_resume_is_exact(fleet, tmp_path):  # noqa: F811
    config = tiny("scoring")
    straight = trainer(fleet, config, checkpoint_dir=tmp_path / "a")
    straight.run(2)
    first = trainer(fleet, config, checkpoint_dir=tmp_path / "b")
    first.run(1)
    marker = tmp_path / "PWNED"
    planted = _plant(tmp_path / "b" / "iter_0001", marker)
    resumed = _watching_pickle(lambda: Stage2Trainer.resume(tmp_path / "b", fleet[0]))
    assert _PICKLE_EVENTS == [] and not marker.exists()
    resumed.run(2)
    assert resumed.log[1].eval_return == straight.log[1].eval_return
    assert not marker.exists()
    assert all(p.read_bytes() == b for p, b in planted.items() if p.exists())  # read never, changed never


def test_a_checkpoint_of_pickles_only_is_refused_with_the_reason(fleet, tmp_path):  # noqa: F811
    trainer(fleet, tiny("scoring"), checkpoint_dir=tmp_path).step()
    ckpt = tmp_path / "iter_0001"
    for name in ("sac.safetensors", "sac.json", "replay.npz"):
        (ckpt / name).unlink()  # what an old (pickle-based) checkpoint looks like
    marker = tmp_path / "PWNED"
    planted = _plant(ckpt, marker)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(CheckpointError, match="sac.safetensors is missing.*never loaded"):
        _watching_pickle(lambda: Stage2Trainer.resume(tmp_path, fleet[0]))
    assert _PICKLE_EVENTS == [] and not marker.exists()
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    assert set(planted) <= set(before)


def test_a_damaged_checkpoint_is_refused_naming_the_file(fleet, tmp_path):  # noqa: F811
    trainer(fleet, tiny("scoring", actor_average=1e-3), checkpoint_dir=tmp_path).step()
    ckpt = tmp_path / "iter_0001"
    for name, match in (
        ("sac.safetensors", r"sac.safetensors or sac.json is damaged"),
        ("sac.json", r"sac.safetensors or sac.json is damaged"),
        ("replay.npz", r"replay.npz: the replay buffer cannot be read"),
        ("arrays.npz", r"f/ or arrays.npz is damaged"),
        ("f/model.safetensors", r"f/ or arrays.npz is damaged"),
        ("actor_average.safetensors", r"actor_average.safetensors cannot be read"),
    ):
        original = (ckpt / name).read_bytes()
        (ckpt / name).write_bytes(original[: len(original) // 2])  # truncated
        before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        with pytest.raises(CheckpointError, match=match):
            Stage2Trainer.resume(tmp_path, fleet[0])
        assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
        (ckpt / name).write_bytes(original)
    assert Stage2Trainer.resume(tmp_path, fleet[0]).iteration == 1  # whole again: resumes


def test_the_shipped_policies_load_without_pickle():
    files = sorted((ROOT / "bags" / "policies").glob("*/*.safetensors"))
    assert len(files) >= 6
    policies = _watching_pickle(lambda: [DemonstratorPolicy.load(f) for f in files])
    assert _PICKLE_EVENTS == [] and all(p.weights for p in policies)


# -- bit rot and truncation -----------------------------------------------------------------------


def _copy(bag: Path, to: Path) -> tuple[Path, Path]:
    shutil.copytree(bag, to)
    return to, next(to.glob("*.mcap"))


def test_the_shipped_fleet_carries_chunk_and_data_crcs():
    for bag in sorted(SHIPPED_FLEET.glob("demonstrator_*")):
        with open(next(bag.glob("*.mcap")), "rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            summary = reader.get_summary()
            assert sum(1 for _ in reader.iter_messages()) == 10_000  # every CRC checked, and it holds
        assert len(summary.chunk_indexes) > 1
        data = next(bag.glob("*.mcap")).read_bytes()
        assert all(_chunk_crc(data, c.chunk_start_offset) != 0 for c in summary.chunk_indexes)


def _chunk_crc(data: bytes, offset: int) -> int:
    return int.from_bytes(data[offset + 9 + 24 : offset + 9 + 28], "little")


def test_a_flipped_chunk_costs_exactly_its_own_samples_and_is_named(tmp_path):
    bag, mcap = _copy(SHIPPED_FLEET / "demonstrator_2", tmp_path / "bag")
    with open(mcap, "rb") as fh:
        chunk = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[3]
    data = bytearray(mcap.read_bytes())
    for k in range(4):  # 4 flipped bytes inside the compressed records
        data[chunk.chunk_start_offset + 100 + 997 * k] ^= 0x5A
    mcap.write_bytes(bytes(data))
    damaged = bytes(data)
    full = read_demo_bag(SHIPPED_FLEET / "demonstrator_2")
    rec = read_demo_bag(bag)
    inside = np.isin(full.stamps_ns, _sample_times_in(SHIPPED_FLEET / "demonstrator_2" / mcap.name, chunk))
    lost = np.flatnonzero(inside)
    assert len(lost) > 100
    np.testing.assert_array_equal(rec.stamps_ns, full.stamps_ns[~inside])  # only that chunk's samples are lost
    np.testing.assert_array_equal(rec.states, full.states[~inside])
    assert re.fullmatch(
        re.escape(f"{bag}: damaged chunk 3 at byte {chunk.chunk_start_offset}: ")
        + "(chunk CRC mismatch|decompression error: .*)"  # zstd or the CRC, whichever notices first
        + re.escape(f"; samples {lost[0]}..{lost[-1]} ({len(lost)}) lost, the other chunks salvaged"),
        rec.problems[0],
    )
    assert mcap.read_bytes() == damaged


def _sample_times_in(file: Path, chunk) -> list[int]:
    """Log times of the DemoSamples a chunk of an intact file holds, read by the mcap package."""
    with open(file, "rb") as fh:
        fh.seek(chunk.chunk_start_offset)
        records = StreamReader(io.BytesIO(fh.read(chunk.chunk_length)), skip_magic=True).records
        fh.seek(0)
        channels = {c.id: c.topic for c in make_reader(fh).get_summary().channels.values()}
        times = []
        try:
            for r in records:
                if isinstance(r, Message) and channels[r.channel_id] == SAMPLE_TOPIC:
                    times.append(r.log_time)
        except EndOfFile:  # the chunk's bytes end, and the reader with them
            pass
        return times


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_a_cut_bag_keeps_every_complete_chunk(tmp_path, fraction):
    """Salvaged fractions of a shipped bag cut at 10/50/90 % (README, Reliability)."""
    bag, mcap = _copy(SHIPPED_FLEET / "demonstrator_0", tmp_path / "bag")
    data = mcap.read_bytes()
    cut = data[: int(len(data) * fraction)]
    mcap.write_bytes(cut)
    full = read_demo_bag(SHIPPED_FLEET / "demonstrator_0")
    rec = read_demo_bag(bag)
    with open(SHIPPED_FLEET / "demonstrator_0" / mcap.name, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= len(cut)]
    expected = int(np.sum(full.stamps_ns <= max(c.message_end_time for c in whole)))
    assert len(rec) == expected  # every complete chunk, nothing of the cut one
    np.testing.assert_array_equal(rec.states, full.states[:expected])
    assert f"the {expected} samples before it were salvaged" in rec.problems[0]
    assert abs(expected / len(full) - fraction) < 0.1
    assert mcap.read_bytes() == cut


def _rosbags_bag(path: Path, n: int, plant) -> np.ndarray:
    """A CRC-less, uncompressed MCAP bag as rosbags writes it; `plant(i, state)` marks rows to damage later."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    cls, header, time = (store.types[t] for t in (DEMO_SAMPLE, "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    states = np.random.default_rng(0).normal(size=(n, 4)).astype(np.float32)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(SAMPLE_TOPIC, DEMO_SAMPLE, typestore=store)
        for i in range(n):
            stamp = 1_000_000_000 + i * 1_000_000
            msg = cls(
                header=header(stamp=time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="world"),
                demonstrator_id="old",
                episode=i // 50,
                step=i % 50,
                state=plant(i, states[i]),
                action=np.zeros(2, np.float32),
            )
            w.write(conn, stamp, store.serialize_cdr(msg, DEMO_SAMPLE))
    return states


def test_bit_rot_in_a_crc_less_bag_is_caught_by_validating_the_rows(tmp_path):
    """Garbage a CRC would have caught: a NaN state and an episode number gone wild (bytes
    overwritten in place, as bit rot does); the implausible rows, and only they, are rejected."""
    marks = {40: 1234.5, 130: 4321.5}

    def plant(i, s):
        return np.concatenate([[marks[i]], s[1:]]).astype(np.float32) if i in marks else s

    states = _rosbags_bag(tmp_path / "old", 200, plant)
    mcap = next((tmp_path / "old").glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    at = data.find(np.float32(1234.5).tobytes())
    data[at : at + 4] = np.float32(np.nan).tobytes()
    at = data.find(np.float32(4321.5).tobytes())
    data[at - 12 : at - 8] = (0xFFFF0000).to_bytes(4, "little")  # row 130's episode field
    mcap.write_bytes(bytes(data))
    damaged = bytes(data)
    rec = read_demo_bag(tmp_path / "old")
    lost = [40, 130, 131]  # 131 too: out of order after the garbled 130, and which of the two is wrong is unknown
    keep = np.setdiff1d(np.arange(200), lost)
    np.testing.assert_array_equal(rec.steps, keep % 50)
    np.testing.assert_array_equal(rec.states[:, 1:], states[keep, 1:])
    assert rec.rejected == 3
    assert "3 samples from chunks without a CRC rejected as damaged" in rec.problems[0]
    assert "first: sample 40 (episode 0 step 40)" in rec.problems[0]
    assert mcap.read_bytes() == damaged


def test_a_damaged_sqlite3_bag_gives_up_only_its_unreadable_rows(tmp_path):
    with DemoBagWriter(tmp_path / "old", "op", storage="sqlite3") as w:
        for i in range(3000):  # state[0] = i: says which sample survived
            w.write(i // 100, i % 100, 10**9 + i, np.full(11, i, np.float32), np.zeros(3, np.float32), i % 2 == 0)
    db = next((tmp_path / "old").glob("*.db3"))
    data = bytearray(db.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 4096] = b"\xaa" * 4096  # one page garbled
    db.write_bytes(bytes(data))
    damaged = bytes(data)
    rec = read_demo_bag(tmp_path / "old")
    kept = rec.states[:, 0].astype(int)
    lost = np.setdiff1d(np.arange(3000), kept)
    assert 0 < len(lost) < 100  # one page's rows, not the bag
    np.testing.assert_array_equal(rec.steps, kept % 100)  # the rest intact and in order
    assert "database disk image is malformed" in rec.problems[0]
    assert f"salvaged {len(kept)} messages by scanning the messages table; unreadable message ids: " in rec.problems[0]
    assert db.read_bytes() == damaged and sorted(p.name for p in (tmp_path / "old").iterdir()) == [
        "metadata.yaml",
        db.name,
    ]


def test_a_bag_we_write_is_crc_checked_end_to_end(tmp_path):
    with DemoBagWriter(tmp_path / "new", "op") as w:
        for i in range(3000):
            w.write(i // 100, i % 100, 10**9 + i, np.full(11, i, np.float32), np.zeros(3, np.float32), i % 2 == 0)
    with open(next((tmp_path / "new").glob("*.mcap")), "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == 6000
        assert len(reader.get_summary().chunk_indexes) > 1  # small chunks: a damaged one costs little
    assert read_demo_bag(tmp_path / "new").problems == []


# -- one writer per folder --------------------------------------------------------------------------

HOLD = (
    "import sys, time; from hetero_il_ros.core.folder_lock import FolderLock; "
    "FolderLock(sys.argv[1], 'holder').acquire(); print('held', flush=True); time.sleep(60)"
)


def _holder(folder: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_writer_is_refused_naming_the_holder_and_a_dead_holders_lock_is_taken_over(tmp_path):
    holder = _holder(tmp_path / "out")
    try:
        with pytest.raises(FolderInUseError, match=rf"in use by another writer \(pid {holder.pid}: holder"):
            FolderLock(tmp_path / "out", "second").acquire()
    finally:
        holder.kill()  # kill -9: no clean-up of its lock file
        holder.wait()
    assert (tmp_path / "out" / ".lock").is_file()  # left behind by the dead holder
    with FolderLock(tmp_path / "out", "third"):
        assert (tmp_path / "out" / ".lock").read_text().startswith(f"pid {os.getpid()}: third")
    assert not (tmp_path / "out" / ".lock").exists()


def test_a_pipeline_on_a_folder_in_use_is_refused_and_touches_nothing(tmp_path):
    (tmp_path / "out").mkdir()
    holder = _holder(tmp_path / "out")
    before = {p: p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file()}
    try:
        run = subprocess.run(
            [
                sys.executable,
                "-m",
                "hetero_il_ros.cli",
                "pipeline",
                "--fleet",
                str(SHIPPED_FLEET),
                "--out",
                str(tmp_path / "out"),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        holder.kill()
        holder.wait()
    assert run.returncode == 2
    assert f"is in use by another writer (pid {holder.pid}: holder" in run.stderr
    assert {p: p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file()} == before  # no logs/ either


def test_score_into_a_folder_in_use_is_refused_and_touches_nothing(tmp_path, capsys):
    from hetero_il_ros.cli import main

    holder = _holder(tmp_path / "run")
    before = {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()}
    try:
        assert main(["score", "--fleet", str(SHIPPED_FLEET), "--out", str(tmp_path / "run")]) == 2
    finally:
        holder.kill()
        holder.wait()
    assert f"is in use by another writer (pid {holder.pid}: holder" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("node, folder", [("trainer", "checkpoint_dir"), ("scorer", "output_dir")])
def test_a_node_on_a_folder_in_use_exits_naming_the_holder(tmp_path, node, folder):
    holder = _holder(tmp_path / "out")
    try:
        second = NodeProcess(node, {folder: tmp_path / "out"}, tmp_path)
        assert second.wait(60) == 1
    finally:
        holder.kill()
        holder.wait()
    log = second.output()
    assert f"error: {tmp_path / 'out'} is in use by another writer (pid {holder.pid}: holder" in log
    assert "Traceback" not in log


# -- a damaged restart cache ---------------------------------------------------------------------------


def test_a_damaged_restart_cache_entry_is_discarded_with_a_warning_and_recomputed(tmp_path, fast_config):
    from hetero_il_ros.core.em import fit_stage1
    from hetero_il_ros.core.synthetic import synthetic_fleet

    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=400, seed=0)
    first = fit_stage1(dataset, fast_config, cache_dir=tmp_path)
    entry = tmp_path / "restart_1.safetensors"
    entry.write_bytes(entry.read_bytes()[:100])  # truncated
    with pytest.warns(UserWarning, match=r"restart_1.safetensors is damaged .*: discarded, restart 1 is trained again"):
        again = fit_stage1(dataset, fast_config, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.alpha, first.alpha)  # recomputed, the same fit
    assert len(entry.read_bytes()) > 100  # stored whole again


# -- nodes under hostile input and failure ---------------------------------------------------------


def _publish_chunks(test_client, msgs) -> None:
    pub = test_client.node.create_publisher(DemonstrationChunk, FLEET_DEMONSTRATIONS.at(), REPLAYED_STREAM)
    test_client.spin_until(lambda: pub.get_subscription_count() > 0, what="the scorer to subscribe")
    for m in msgs:
        pub.publish(m)


def _fleet_chunks(alphas, samples, seed=0) -> tuple[list, object]:
    dataset, _, _ = synthetic_fleet(alphas, samples=samples, separation=6.0, seed=seed, episode_length=50)
    msgs = []
    for d in dataset:
        steps = np.arange(len(d)) % 50
        msgs += [
            chunk_to_msg(c)
            for c in make_chunks("test", d.demonstrator_id, "", Samples.of(d.states, d.actions, d.episodes, steps), 300)
        ]
    return msgs, dataset


def _demo(demo_id: str, states: np.ndarray, action_dim: int) -> list:
    n = len(states)
    actions = np.zeros((n, action_dim), np.float32)
    chunks = make_chunks("test", demo_id, "", Samples.of(states, actions, np.zeros(n), np.arange(n)), 300)
    return [chunk_to_msg(c) for c in chunks]


def _log_has(test_client, node, text: str) -> None:
    test_client.spin_until(lambda: text in node.output(), what=f"{node.name}'s log to say {text!r}")


def test_hostile_chunks_and_unusable_demonstrators_are_rejected_and_the_rest_scored(tmp_path, procs, client):  # noqa: F811
    good, dataset = _fleet_chunks([0.15, 0.85], 600)
    ds, da = dataset.state_dim, dataset.action_dim
    hostile = [
        DemonstrationChunk(),  # `{}`: no demonstrator, no samples
        DemonstrationChunk(demonstrator_id="ghost", last=True),  # empty, and claims to be complete
        DemonstrationChunk(demonstrator_id="liar", state_dim=ds, action_dim=da, episodes=[0, 0], steps=[0, 1]),
    ]
    unusable = (
        _demo("wrong_dims", np.ones((100, ds + 2)), da)
        + _demo("all_nan", np.full((100, ds), np.nan), da)
        + _demo("three", np.ones((3, ds)), da)
    )
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
    params = {
        **FAST,
        "expected_demonstrators": 5,
        "verdict_timeout_s": 300.0,
        "query_ttl_s": 4.0,
        "max_open_queries": 3,
    }
    scorer = procs("scorer", {"output_dir": tmp_path / "out", **params})
    _publish_chunks(client, hostile + good + unusable)
    for reason in (
        "rejected: chunk 0 of '' from '': it names no demonstrator",
        "rejected: chunk 0 of 'ghost' from '': it holds no samples",
        "rejected: chunk 0 of 'liar' from '': 2 episodes, 2 steps, 0 state and 0 action values do not make 2 samples",
        f"demonstrator skipped: 'wrong_dims': state/action dims {ds + 2}/{da}, the fleet's ({ds}, {da})",
        "demonstrator skipped: 'all_nan': 0 usable of 100 samples, min_samples 20",
        "demonstrator skipped: 'three': 3 usable of 3 samples, min_samples 20",
    ):
        _log_has(client, scorer, reason)
    client.spin_until(lambda: status.last is not None and status.last.phase == "awaiting_verdict", what="a model")

    def query(n=0):
        return client.call(GetAlignmentQuery, "/scorer/alignment_query", GetAlignmentQuery.Request(n=n))

    def verdict(query_id, answers, override=False):
        request = SubmitAlignmentVerdict.Request(query_id=query_id, label_correct=answers, override=override)
        return client.call(SubmitAlignmentVerdict, "/scorer/alignment_verdict", request)

    too_many = query(201)
    assert not too_many.ok and too_many.message == "n = 201: a query asks for 1 to 200 samples"
    dropped, expired, kept_1, kept_2 = query(), query(), query(), query()  # max_open_queries 3: `dropped` goes
    n = len(kept_2.samples)
    assert n == 5 + 2 * 5  # the orientation's 5 and 5 label checks of each label
    first = verdict(kept_2.query_id, [True] * n)
    checks = "label checks: about 100% of 5 samples called optimal truly are"
    assert first.accepted and first.message == f"expert verdict: verified (15/15 labels right; {checks})"
    again = verdict(kept_2.query_id, [False] * n)
    assert not again.accepted and again.message.startswith(f"query_id {kept_2.query_id!r} is already answered")
    late = verdict(kept_1.query_id, [False] * n)  # asked before the verdict: its labels are stale
    assert not late.accepted
    assert late.message.startswith(f"query_id {kept_1.query_id!r} was asked before the result now published (")
    assert "-r1, after a verdict or a timeout): its predicted labels may be stale" in late.message
    second = query()
    refused = verdict(second.query_id, [False] * 3 + [True] * (n - 3))
    assert not refused.accepted
    assert refused.message == (
        f"this model already has its verdict, verified (15/15 labels right; {checks}); "
        "to replace it, submit again with override: true"
    )
    assert expertise.last.alignment == "verified"  # the refused verdict changed nothing
    lost = verdict(dropped.query_id, [True] * n)
    assert not lost.accepted and "dropped unanswered when more than 3 queries were open" in lost.message
    time.sleep(4.0)
    gone = verdict(expired.query_id, [True] * n)
    assert not gone.accepted and "expired unanswered after 4 s (query_ttl_s)" in gone.message
    third = query()
    replaced = verdict(third.query_id, [False] * n, override=True)
    assert replaced.accepted and replaced.flipped
    _log_has(client, scorer, f"verdict override: expert verdict: flipped (0/15 labels right; {checks}) replaces the")
    client.spin_until(lambda: expertise.last.alignment == "flipped", what="the overridden expertise")
    assert [d.demonstrator_id for d in expertise.last.demonstrators] == dataset.ids  # only the scorable ones
    recorded = json.loads((Path(expertise.last.model_dir) / "model.json").read_text())["skipped_demonstrators"]
    assert recorded == {
        "wrong_dims": f"state/action dims {ds + 2}/{da}, the fleet's ({ds}, {da})",
        "all_nan": "0 usable of 100 samples, min_samples 20",
        "three": "3 usable of 3 samples, min_samples 20",
    }
    bad_range = client.call(
        GetScores, "/scorer/get_scores", GetScores.Request(demonstrator_id=dataset.ids[0], start=10, stop=5)
    )
    assert not bad_range.ok and bad_range.message == "start 10 > stop 5: give start <= stop (stop 0: to the end)"
    assert scorer.stop(signal.SIGTERM) == 0


def test_a_worker_exception_is_failed_published_and_exits_non_zero(tmp_path, procs, client):  # noqa: F811
    good, _ = _fleet_chunks([0.15, 0.85], 300)
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    scorer = procs("scorer", {"output_dir": tmp_path / "out", **FAST, "expected_demonstrators": 2, "device": "mps"})
    _publish_chunks(client, good)
    client.spin_until(lambda: status.last is not None and status.last.phase == "failed", what="the failure")
    assert status.last.message == "RuntimeError: PyTorch is not linked with support for mps devices"
    assert scorer.wait(10.0) == 1
    assert "Stage 1 failed: RuntimeError: PyTorch is not linked with support for mps devices" in scorer.output()


def test_too_few_usable_demonstrators_fail_the_scorer_with_the_reason(tmp_path, procs, client):  # noqa: F811
    chunks, dataset = _fleet_chunks([0.15, 0.85], 300)
    good = [c for c in chunks if c.demonstrator_id == "demo_0"]
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    scorer = procs("scorer", {"output_dir": tmp_path / "out", **FAST, "expected_demonstrators": 2})
    _publish_chunks(client, good + _demo("all_nan", np.full((50, dataset.state_dim), np.nan), dataset.action_dim))
    client.spin_until(lambda: status.last is not None and status.last.phase == "failed", what="the failure")
    assert status.last.message.startswith("1 scorable demonstrators (['demo_0']) after skipping 1")
    assert scorer.wait(10.0) == 1


def test_sigterm_mid_fit_stops_the_scorer_cleanly(tmp_path, procs, client):  # noqa: F811
    good, _ = _fleet_chunks([0.15, 0.5, 0.85], 3000)
    status = Watch(client, ScorerStatus, "/scorer/status", STATUS)
    scorer = procs("scorer", {"output_dir": tmp_path / "out", **FAST, "epochs": 5000, "batch_size": 100})
    _publish_chunks(client, good)
    client.spin_until(lambda: status.last is not None and status.last.epoch >= 2, what="training to be under way")
    t0 = time.monotonic()
    assert scorer.stop(signal.SIGTERM) == 0  # SIGABRT ("terminate called without an active exception") before
    assert time.monotonic() - t0 < 5.0
    assert "terminate called" not in scorer.output()
    assert "stopped before Stage 1 finished" in scorer.output()


# -- the pipeline: orphans, and how fast a failure reaches the user -------------------------------------


class _Pipeline:
    """`hetero-il pipeline` as a user runs it; every stderr line kept with the wall time it arrived."""

    def __init__(self, fleet_dir: Path, out: Path, *extra: str) -> None:
        args = ["pipeline", "--fleet", str(fleet_dir), "--out", str(out), "--env", "Hopper-v5", "--alignment", "none"]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hetero_il_ros.cli", *args, *extra],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[tuple[float, str]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append((time.time(), line.rstrip()))

    def wait_for(self, text: str, timeout: float = 120.0) -> tuple[float, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, line in list(self.lines):
                if text in line:
                    return t, line
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"the pipeline never said {text!r}; it said:\n" + "\n".join(x for _, x in self.lines))

    def children(self) -> dict[str, int]:
        started = (re.search(r"started (\w+) \(pid (\d+)", line) for _, line in self.lines)
        return {m[1]: int(m[2]) for m in started if m}


def _alive(pid: int) -> bool:
    """Running (a zombie nobody has reaped yet has exited)."""
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def test_kill_9_of_the_pipeline_takes_its_nodes_with_it(tmp_path):
    write_fleet(tmp_path / "fleet", samples=3000)
    run = _Pipeline(tmp_path / "fleet", tmp_path / "out", "--epochs", "5000", "--batch-size", "100")
    try:
        run.wait_for("scorer: training")
        children = run.children()
        assert set(children) == {"ingest", "trainer", "scorer"}
        assert all(_alive(pid) for pid in children.values())
        run.proc.kill()
        run.proc.wait()
        deadline = time.monotonic() + 5.0
        while any(_alive(pid) for pid in children.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [name for name, pid in children.items() if _alive(pid)]  # none orphaned
    finally:
        for pid in run.children().values():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    with FolderLock(tmp_path / "out", "the next run"):  # the dead pipeline's lock is taken over
        pass
    logs = sorted(p.name for p in (tmp_path / "out" / "logs").iterdir())
    assert logs == ["ingest.log", "scorer.log", "trainer.log"]
    rerun = _Pipeline(tmp_path / "fleet", tmp_path / "out", "--device", "mps")
    rerun.wait_for("started ingest")
    rerun.proc.kill()
    rerun.proc.wait()
    assert "ingest.2.log" in {p.name for p in (tmp_path / "out" / "logs").iterdir()}  # the first run's log kept


def test_a_node_failure_reaches_the_user_within_5_s(tmp_path):
    """The scorer's worker raises (a device this machine lacks); measured: its log's failure time to
    the pipeline's report (README, Reliability)."""
    write_fleet(tmp_path / "fleet")
    run = _Pipeline(tmp_path / "fleet", tmp_path / "out", "--device", "mps")
    reported, line = run.wait_for("the scorer failed")
    assert run.proc.wait(60) == 1
    assert "RuntimeError: PyTorch is not linked with support for mps devices" in line
    log = (tmp_path / "out" / "logs" / "scorer.log").read_text()
    # from the traceback the worker logs as it catches the error: the scorer's failed phase (which the
    # pipeline reports) is set after it, and its one-line "Stage 1 failed: <reason>" log after that
    # phase, so the report could be stamped a fraction of a millisecond before that second line
    failed = float(re.search(r"\[ERROR\] \[(\d+\.\d+)\] \[scorer\]: Stage 1 failed:\nTraceback", log)[1])
    delay = reported - failed
    print(f"failure to report: {delay:.3f} s")
    assert 0 <= delay < 5.0


def _fleet_with_unusable_demonstrators(folder: Path):
    """The test fleet plus a bag of NaN states and a bag of another robot's (wider) states."""
    dataset, _ = write_fleet(folder)
    bad = {"all_nan": np.full(dataset.state_dim, np.nan), "other_robot": np.zeros(dataset.state_dim + 3)}
    for name, state in bad.items():
        with DemoBagWriter(folder / name, name) as w:
            for i in range(200):
                w.write(i // 50, i % 50, 10**9 + i, state, np.zeros(dataset.action_dim))
    return dataset


def test_unusable_demonstrators_in_a_fleet_do_not_stop_the_pipeline(tmp_path):
    dataset = _fleet_with_unusable_demonstrators(tmp_path / "fleet")
    before = {p: p.read_bytes() for p in (tmp_path / "fleet").rglob("*") if p.is_file()}
    run = _Pipeline(tmp_path / "fleet", tmp_path / "out")
    try:
        run.wait_for("scorer: expertise")
    finally:
        run.proc.send_signal(signal.SIGTERM)
        run.proc.wait(60)
    log = (tmp_path / "out" / "logs" / "scorer.log").read_text()
    assert any("ingest: all_nan failed" in x for _, x in run.lines)  # ingest already refuses a bag of NaN
    assert f"demonstrator skipped: 'other_robot': state/action dims {dataset.state_dim + 3}/" in log
    assert {p: p.read_bytes() for p in (tmp_path / "fleet").rglob("*") if p.is_file()} == before


def test_unusable_demonstrators_are_skipped_by_score_with_their_reason(tmp_path, capsys):
    from hetero_il_ros.cli import main as cli

    dataset = _fleet_with_unusable_demonstrators(tmp_path / "fleet")
    before = {p: p.read_bytes() for p in (tmp_path / "fleet").rglob("*") if p.is_file()}
    args = ["score", "--fleet", str(tmp_path / "fleet"), "--model", "paper", "--restarts", "1", "--epochs", "5"]
    code = cli([*args, "--lr", "1e-3", "--out", str(tmp_path / "run"), "--accept-untrusted"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "all_nan" in err and "0 usable of 200 samples" in err
    assert f"state/action dims {dataset.state_dim + 3}/{dataset.action_dim}" in err
    scored = json.loads((tmp_path / "run" / "expertise.json").read_text())["alpha"]
    assert set(scored) == set(dataset.ids)  # the usable ones, scored; the others named, not scored
    assert {p: p.read_bytes() for p in (tmp_path / "fleet").rglob("*") if p.is_file()} == before


# -- an output among the recordings ----------------------------------------------------------------------


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("command", ["score", "export", "report", "pipeline"])
@pytest.mark.parametrize("where, kind", [("", "folder"), ("demo_1", "bag"), ("demo_1/run", "bag")])
def test_an_output_inside_the_fleet_is_refused_before_anything_is_written(tmp_path, capsys, command, where, kind):
    from hetero_il_ros.cli import main as cli

    bags = tmp_path / "bags"
    write_fleet(bags, samples=200)
    before = _tree(bags)
    out = bags / where if where else bags
    if command == "report":
        out = out / "report.html"
    extra = {
        "score": ["--model", "paper", "--restarts", "1", "--epochs", "1"],
        "export": ["--run", str(tmp_path / "no_run"), "--top-k", "0.5"],
        "report": ["--run", str(tmp_path / "no_run")],
        "pipeline": ["--env", "Hopper-v5", "--alignment", "none"],
    }[command]
    assert cli([command, "--fleet", str(bags), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    shown = bags / "demo_1" if kind == "bag" else bags
    assert f"--out {out} lies inside the fleet's {kind} {shown}: nothing is written among the recordings" in err
    assert f"choose a folder outside {bags}" in err
    assert _tree(bags) == before and not (bags / "demo_1" / "run").exists()  # not even a lock or a folder


def test_a_labels_folder_and_an_output_beside_the_fleet(tmp_path, capsys):
    from hetero_il_ros.bag_io.manifest import OutputInFleetError, refuse_output_in_fleet

    bags = tmp_path / "bags"
    write_fleet(bags, samples=200)
    (bags / "labels").mkdir()
    (bags / "fleet.yaml").write_text(
        "demonstrators: {demo_0: demo_0, demo_1: demo_1, demo_2: demo_2}\noracle_labels: labels\n"
    )
    with pytest.raises(OutputInFleetError, match=r"--out .*labels/x lies inside the fleet's labels folder"):
        refuse_output_in_fleet(bags / "labels" / "x", bags / "fleet.yaml", {}, "--out")
    with pytest.raises(OutputInFleetError, match=r"--out .*run lies inside the fleet's folder"):
        refuse_output_in_fleet(bags / "run", bags, {}, "--out")  # the folder named as the fleet
    refuse_output_in_fleet(bags / "run", bags / "fleet.yaml", {}, "--out")  # beside a manifest that names its bags
    refuse_output_in_fleet(tmp_path / "bags_run", bags, {}, "--out")  # a sibling whose name begins with the fleet's
    refuse_output_in_fleet(tmp_path, bags, {}, "--out")  # a folder that holds the fleet: nothing lands among it
    refuse_output_in_fleet(bags / "x", tmp_path / "missing", {}, "--out")  # not a fleet: the reader will say so


def test_a_scorer_writing_into_its_fleet_stops_before_reading_it(tmp_path):
    bags = tmp_path / "bags"
    write_fleet(bags, samples=200)
    before = _tree(bags)
    scorer = NodeProcess("scorer", {"fleet": bags, "output_dir": bags / "out", **FAST}, tmp_path)
    assert scorer.wait(60) == 1  # EXIT_FAILED, as for any setting that cannot work
    log = scorer.output()
    assert f"error: output_dir {bags / 'out'} lies inside the fleet's folder {bags}" in log
    assert "Traceback" not in log and "reading" not in log.split("error:")[0]
    assert _tree(bags) == before


def test_a_bag_named_twice_is_refused_naming_both_demonstrators(tmp_path, capsys):
    from hetero_il_ros.cli import main as cli

    bags = tmp_path / "bags"
    write_fleet(bags, samples=200)
    (bags / "demo_3").symlink_to("demo_1")  # a link: the same bag under a second name
    before = _tree(bags)
    assert cli(["score", "--fleet", str(bags), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert (
        f"both 'demo_1' and 'demo_3' name the bag {bags / 'demo_1'} (as {bags / 'demo_1'} and {bags / 'demo_3'})" in err
    )
    assert "fix the fleet so every bag appears once" in err
    (bags / "demo_3").unlink()
    manifest = tmp_path / "fleet.yaml"
    for demos, said in [
        ("{demo_0: bags/demo_0, demo_1: bags/demo_1, demo_2: bags/demo_1}", "both 'demo_1' and 'demo_2' name the bag"),
        ("{demo_0: bags/demo_0, demo_1: [bags/demo_1, bags/demo_1]}", "'demo_1' names twice the bag"),
    ]:
        manifest.write_text(f"demonstrators: {demos}\n")
        assert cli(["score", "--fleet", str(manifest), "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert f"{manifest}: demonstrators: {said} {bags / 'demo_1'}: each demonstrator is one" in err
    assert _tree(bags) == {k: v for k, v in before.items() if not k.startswith("demo_3")}
    assert not (tmp_path / "run").exists()


def test_a_copied_bag_is_skipped_as_the_same_recording_and_the_rest_scored(tmp_path, capsys):
    from hetero_il_ros.cli import main as cli

    bags = tmp_path / "bags"
    write_fleet(bags, samples=200)
    shutil.copytree(bags / "demo_1", bags / "demo_1_copy")
    before = _tree(bags)
    args = ["score", "--fleet", str(bags), "--model", "paper", "--restarts", "1", "--epochs", "5", "--lr", "1e-3"]
    code = cli([*args, "--out", str(tmp_path / "run"), "--accept-untrusted"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert (
        f"warning: demonstrator 'demo_1_copy': bag {bags / 'demo_1_copy'} skipped: its 200 samples are exactly "
        "those of 'demo_1' (one recording under two names?): scored once, as 'demo_1'"
    ) in err
    scored = json.loads((tmp_path / "run" / "expertise.json").read_text())["alpha"]
    assert sorted(scored) == ["demo_0", "demo_1", "demo_2"]
    skipped = json.loads((tmp_path / "run" / "fleet.json").read_text())["skipped"]
    assert [s["demonstrator"] for s in skipped] == ["demo_1_copy"]
    assert _tree(bags) == before


def test_score_refuses_a_file_for_out_and_a_bag_for_a_fleet_and_leaves_no_folder(tmp_path, capsys):
    from hetero_il_ros.cli import main as cli

    bags = tmp_path / "bags"
    write_fleet(bags, samples=200)
    before = _tree(bags)
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine\n")
    assert cli(["score", "--fleet", str(bags), "--out", str(a_file)]) == 2
    assert f"hetero-il score: {a_file} is a file, not a folder: choose a folder" in capsys.readouterr().err
    assert a_file.read_text() == "mine\n"
    one_bag = next((bags / "demo_0").glob("*.mcap"))
    assert cli(["score", "--fleet", str(one_bag), "--out", str(tmp_path / "run")]) == 2
    assert f"{one_bag} is one bag, and a fleet compares demonstrators: give the folder" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # the folder the lock made is gone with the failed job
    assert cli(["score", "--fleet", str(bags), "--out", str(a_file / "run")]) == 2
    err = capsys.readouterr().err
    assert f"hetero-il score: {a_file / 'run'} lies in a file: {a_file} is a file, not a folder" in err
    binary = tmp_path / "fleet.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    assert cli(["score", "--fleet", str(binary)]) == 2
    assert f"{binary}: not a text file, so not a fleet.yaml manifest" in capsys.readouterr().err
    assert _tree(bags) == before


def test_a_lock_removes_only_the_empty_folder_it_made(tmp_path):
    made = FolderLock(tmp_path / "new", "test").acquire()
    made.release()
    assert not (tmp_path / "new").exists()
    kept = FolderLock(tmp_path / "written", "test").acquire()
    (tmp_path / "written" / "result.json").write_text("{}")
    kept.release()
    assert [p.name for p in (tmp_path / "written").iterdir()] == ["result.json"]
    (tmp_path / "given").mkdir()
    FolderLock(tmp_path / "given", "test").acquire().release()
    assert (tmp_path / "given").is_dir()  # the user's folder stays, empty or not
