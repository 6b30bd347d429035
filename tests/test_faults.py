"""The fault catalogue: damaged, hostile or missing input, and failing processes, each with its outcome.

Every case asserts what the user is told, what survives (exactly which samples are lost), and that
the input is byte-identical afterwards. The table in README.md (Reliability) lists these cases.
"""

import io
import os
import pickle
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from test_stage2_trainer import fleet, tiny, trainer  # noqa: F401 - `fleet` is a fixture

from hetero_il_ros.bag_io.reader import read_demo_bag
from hetero_il_ros.bag_io.topics import SAMPLE_TOPIC
from hetero_il_ros.bag_io.writer import DemoBagWriter
from hetero_il_ros.core.demonstrators import DemonstratorPolicy
from hetero_il_ros.core.folder_lock import FolderInUseError, FolderLock
from hetero_il_ros.core.stage2 import Stage2Trainer
from hetero_il_ros.core.stage2.sac_state import CheckpointError
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, typestore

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
