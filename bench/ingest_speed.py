"""Ingest and scorer speed (issue 6): bag -> published chunks, the readers under it, generic bags,
ingest memory against fleet size, and scorer service latency while Stage 1 trains. One run, so the
paths compare side by side (ratios); absolute speeds drift by tens of percent on this machine.

    .venv/bin/python bench/ingest_speed.py        # --out FILE: every number as JSON too

1. Our schema: a fleet of --bags x --samples DemoSample bags (11 state + 3 action float32) is written
   untimed; the real ingest node (its own process) is timed from start until this process has
   received every chunk (assembled and checked), per chunk size, against the node's own "ingest
   finished" rate, the same node on rosbags' reader path (bench/ingest_rosbags_path.py), and the
   readers alone: rosbags Reader raw bytes, AnyReader + deserialize -> numpy, read_demo_bag.
2. Generic bags: JointState (shuffled joint order, header stamps) + Float64MultiArray at 100 Hz with
   jitter; read_generic_bag (previous, nearest) paired samples/s, pairing checked, vs rosbags' raw-bytes
   Reader on the same bags in the same run.
3. Memory: the ingest node's VmHWM for fleets of 2, 6 and 12 bags of the same size.
4. Scorer: /scorer/get_scores and /scorer/alignment_query latency while Stage 1 trains, and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from ros_harness import Client, isolate_ros

isolate_ros()

from hetero_il_msgs.msg import DemonstrationChunk, ScorerStatus  # noqa: E402
from hetero_il_msgs.srv import GetAlignmentQuery, GetScores  # noqa: E402
from ingest_fixtures import (  # noqa: E402
    ACTION_DIM,
    JOINTS,
    STATE_DIM,
    write_generic_bag,
    write_manifest,
    write_schema_fleet,
    write_synthetic_fleet,
)
from ingest_rosbags_path import rosbags_only  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402

from hetero_il_ros.bag_io import bag_source, generic, reader  # noqa: E402
from hetero_il_ros.bag_io.generic import read_generic_bag  # noqa: E402
from hetero_il_ros.bag_io.reader import read_demo_bag  # noqa: E402
from hetero_il_ros.bag_io.topics import SAMPLE_TOPIC  # noqa: E402
from hetero_il_ros.fleet_transport import FleetAssembler  # noqa: E402
from hetero_il_ros.nodes.common import REPLAYED_STREAM, STATUS, chunk_from_msg  # noqa: E402

BENCH = Path(__file__).resolve().parent
SLOW_S = 0.05  # scorer calls slower than this are listed one by one
STALL_S = 0.5  # last chunk this long after the node's end: discovery stalled (it takes 5-25 ms or ~2.5 s)
FINISHED = re.compile(r"\[(\d+\.\d+)\] \[[^\]]+\]: ingest finished: (\d+) samples from (\d+) bags in ([\d.]+) s")


# -- helpers ---------------------------------------------------------------------------------------
class Node:
    """A node in its own process (`python -m module` or a script), logging to a file."""

    def __init__(self, target: list[str], params: dict, log: Path):
        args = [sys.executable, *target, "--ros-args"]
        for k, v in params.items():
            args += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
        self.log, self._fh = log, open(log, "w")
        self.t0_wall, self.t0 = time.time(), time.monotonic()
        self.proc = subprocess.Popen(args, stdout=self._fh, stderr=subprocess.STDOUT, env=os.environ.copy())

    def output(self) -> str:
        self._fh.flush()
        return self.log.read_text()

    def memory_kb(self) -> dict[str, int]:
        """VmHWM (peak RSS) and VmRSS, from /proc."""
        out = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS"):
                out[key] = int(value.split()[0])
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._fh.close()


@contextmanager
def node(target: list[str], params: dict, log: Path):
    n = Node(target, params, log)
    try:
        yield n
    finally:
        n.stop()


def stats_ms(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e3
    if not len(a):
        return {"n": 0, "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"n": len(a), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def timed(fn, repeats: int) -> tuple[float, object]:
    """Median wall time of `repeats` calls, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.machine()


def training_jobs() -> str:
    out = subprocess.run(["pgrep", "-f", "train_demonstrators"], capture_output=True, text=True).stdout.split()
    return f"{len(out)} running" if out else "none"


# -- 1a. the readers alone -------------------------------------------------------------------------
def rosbags_raw(bag: Path) -> int:
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == SAMPLE_TOPIC]
        return sum(len(raw) > 0 for _, _, raw in r.messages(connections=conns))


def anyreader_raw(bag: Path) -> int:
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == SAMPLE_TOPIC]
        return sum(len(raw) > 0 for _, _, raw in r.messages(connections=conns))


def anyreader_numpy(bag: Path) -> int:
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == SAMPLE_TOPIC]
        msgs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]
    states = np.array([m.state for m in msgs], np.float32)
    np.array([m.action for m in msgs], np.float32)
    return len(states)


@contextmanager
def rosbags_path():
    """bag_io with its fast paths off (what bench/ingest_rosbags_path.py does to the node)."""
    saved = reader.single_mcap, bag_source.single_mcap, generic.FAST_DECODE
    rosbags_only()
    try:
        yield
    finally:
        reader.single_mcap, bag_source.single_mcap, generic.FAST_DECODE = saved


def read_demo_rosbags(bag: Path) -> int:
    with rosbags_path():
        return len(read_demo_bag(bag))


def bench_readers(bags: list[Path], repeats: int) -> list[dict]:
    methods = {
        "rosbags Reader, raw bytes only (no decode)": rosbags_raw,
        "rosbags AnyReader, raw bytes only": anyreader_raw,
        "rosbags AnyReader + deserialize per message -> numpy": anyreader_numpy,
        "read_demo_bag on rosbags' iterator (before)": read_demo_rosbags,
        "read_demo_bag (fast MCAP path)": lambda bag: len(read_demo_bag(bag)),
    }
    times: dict[str, list[float]] = {k: [] for k in methods}
    counts: dict[str, int] = {}
    for _ in range(repeats):  # interleaved: drift hits every method alike
        for name, fn in methods.items():
            t0 = time.perf_counter()
            counts[name] = sum(fn(b) for b in bags)
            times[name].append(time.perf_counter() - t0)
    ref = float(np.median(times["read_demo_bag (fast MCAP path)"]))
    rows = []
    for name in methods:
        t = float(np.median(times[name]))
        rows.append(
            {"path": name, "samples": counts[name], "s": t, "rate": counts[name] / t, "vs_read_demo_bag": ref / t}
        )
    return rows


# -- 1b. the ingest node end to end ------------------------------------------------------------------
def run_ingest(client: Client, target: list[str], fleet: Path, chunk_size: int, expected: int, log: Path) -> dict:
    """Node start -> every chunk received here; then the node's own line, memory, and the content check."""
    chunks: list = []
    got = {"samples": 0, "first": None, "last": None}

    def on_chunk(msg) -> None:
        now = time.monotonic()
        got["first"] = got["first"] or now
        got["last"] = now
        got["samples"] += len(msg.steps)
        chunks.append(msg)

    sub = client.node.create_subscription(DemonstrationChunk, "/fleet/demonstrations", on_chunk, REPLAYED_STREAM)
    try:
        with node(target, {"fleet": fleet, "chunk_size": chunk_size}, log) as n:
            client.spin_until(lambda: got["samples"] >= expected, timeout=300, what="every chunk")
            e2e = got["last"] - n.t0
            deadline = time.monotonic() + 30
            while not (m := FINISHED.search(n.output())) and time.monotonic() < deadline:
                client.executor.spin_once(timeout_sec=0.05)
            if m is None:
                raise RuntimeError(f"no 'ingest finished' line in {log}")
            mem = n.memory_kb()
    finally:
        client.node.destroy_subscription(sub)
    asm = FleetAssembler()
    verdicts = [asm.add(chunk_from_msg(c)) for c in chunks]
    assembled = sum(len(asm.samples(d)) for d in asm.complete())
    log_wall, node_n, node_dt = float(m.group(1)), int(m.group(2)), float(m.group(4))
    return {
        "chunk_size": chunk_size,
        "chunks": len(chunks),
        "e2e_s": e2e,
        "e2e_rate": expected / e2e,
        "first_chunk_s": got["first"] - n.t0,
        "startup_s": log_wall - node_dt - n.t0_wall,  # process start -> the ingest thread starts reading
        "lag_s": n.t0_wall + e2e - log_wall,  # the node's "finished" line -> the last chunk here
        "node_s": node_dt,
        "node_rate": node_n / node_dt,
        "assembled_ok": assembled == expected and not asm.incomplete() and set(verdicts) == {"new"},
        "vm_hwm_mb": mem["VmHWM"] / 1024,
        "vm_rss_mb": mem["VmRSS"] / 1024,
    }


def probe_replay(client: Client, fleet: Path, chunk_size: int, log: Path) -> dict:
    """A subscriber that joins after ingest finished: how many chunks does the transient-local history replay?"""
    with node(["-m", "hetero_il_ros.nodes.ingest"], {"fleet": fleet, "chunk_size": chunk_size}, log) as n:
        deadline = time.monotonic() + 120
        while not (m := FINISHED.search(n.output())) and time.monotonic() < deadline:
            time.sleep(0.1)
        if m is None:
            raise RuntimeError(f"no 'ingest finished' line in {log}")
        sent = int(m.group(2))
        got: list[tuple[int, int]] = []
        sub = client.node.create_subscription(
            DemonstrationChunk,
            "/fleet/demonstrations",
            lambda c: got.append((c.chunk_index, len(c.steps))),
            REPLAYED_STREAM,
        )
        quiet = time.monotonic() + 10  # until nothing new for 3 s (discovery can take 2.5 s)
        seen = 0
        while time.monotonic() < quiet and sum(k for _, k in got) < sent:
            client.executor.spin_once(timeout_sec=0.05)
            if len(got) != seen:
                seen, quiet = len(got), time.monotonic() + 3
        client.node.destroy_subscription(sub)
        mem = n.memory_kb()
    idx = sorted(i for i, _ in got)
    return {
        "chunk_size": chunk_size,
        "chunks_sent": -(-sent // chunk_size),
        "chunks_replayed": len(got),
        "samples_sent": sent,
        "samples_replayed": sum(k for _, k in got),
        "replayed_indices": [idx[0], idx[-1]] if idx else [],
        "vm_hwm_mb": mem["VmHWM"] / 1024,
    }


def bench_e2e(client, fleet: Path, expected: int, chunk_sizes: list[int], repeats: int, logs: Path) -> list[dict]:
    node_mod, before = ["-m", "hetero_il_ros.nodes.ingest"], [str(BENCH / "ingest_rosbags_path.py")]
    runs: dict[tuple[str, int], list[dict]] = {}
    variants = (("ingest node", node_mod, chunk_sizes), ("before: rosbags path", before, [10_000]))
    for rep in range(repeats):
        for variant, target, sizes in variants:
            for cs in sizes:
                r = run_ingest(client, target, fleet, cs, expected, logs / f"ingest_{variant[:6]}_{cs}_{rep}.log")
                runs.setdefault((variant, cs), []).append(r)
    rows = []
    for (variant, cs), rs in runs.items():
        clean = [r for r in rs if r["lag_s"] < STALL_S] or rs
        keys = ("e2e_s", "first_chunk_s", "startup_s", "lag_s", "node_rate", "vm_hwm_mb")
        rows.append(
            {
                "variant": variant,
                "chunk_size": cs,
                "chunks": rs[0]["chunks"],
                **{k: float(np.median([r[k] for r in rs])) for k in keys},
                "e2e_min_s": min(r["e2e_s"] for r in rs),
                "e2e_max_s": max(r["e2e_s"] for r in rs),
                "stalls": len(rs) - len([r for r in rs if r["lag_s"] < STALL_S]),
                "e2e_clean_s": float(np.median([r["e2e_s"] for r in clean])),
                "e2e_clean_rate": expected / float(np.median([r["e2e_s"] for r in clean])),
                "assembled_ok": all(r["assembled_ok"] for r in rs),
                "runs": rs,
            }
        )
    return rows


# -- 2. generic bags ---------------------------------------------------------------------------------
def bench_generic(shuffled: list[Path], fixed: list[Path], samples: int, repeats: int) -> tuple[list[dict], dict]:
    def raw_all() -> list:
        n = 0
        for b in shuffled:
            with Reader(b) as r:
                n += sum(len(raw) > 0 for _, _, raw in r.messages())
        return []

    def read(bags: list[Path], pairing: str, velocity: bool = False) -> list:
        return [read_generic_bag(b, "/joint_states", "/command", b.name, JOINTS, velocity, pairing) for b in bags]

    def read_before() -> list:
        with rosbags_path():
            return read(shuffled, "previous")

    methods = {
        "rosbags Reader, raw bytes only (both topics)": raw_all,
        "read_generic_bag, rosbags iterator + deserialiser (before), previous": read_before,
        "read_generic_bag, previous": lambda: read(shuffled, "previous"),
        "read_generic_bag, nearest": lambda: read(shuffled, "nearest"),
        "read_generic_bag, nearest + velocities": lambda: read(shuffled, "nearest", True),
        "read_generic_bag, previous, joint order fixed (the usual robot)": lambda: read(fixed, "previous"),
    }
    times: dict[str, list[float]] = {k: [] for k in methods}
    results: dict[str, list] = {}
    for _ in range(repeats):
        for name, fn in methods.items():
            t0 = time.perf_counter()
            results[name] = fn()
            times[name].append(time.perf_counter() - t0)
    pairs = len(shuffled) * samples  # the fixed-order bags are as many and as long
    ref = float(np.median(times["read_generic_bag, previous"]))
    raw = float(np.median(times["rosbags Reader, raw bytes only (both topics)"]))
    rows = []
    for name in methods:
        t = float(np.median(times[name]))
        rows.append(
            {
                "path": name,
                "s": t,
                "pairs_per_s": pairs / t,
                "messages_per_s": 2 * pairs / t,
                "vs_previous": ref / t,
                "vs_raw": raw / t,  # paired samples/s over the raw read's pairs/s: issue 13's measure
                "vs_raw_messages": pairs / t / (2 * pairs / raw),  # paired samples/s over its messages/s
            }
        )
    n_j = len(JOINTS)
    checks = {
        name: all(
            len(r) == samples
            and not r.problems
            and np.array_equal(r.states[:, :n_j], r.actions[:, :1] + np.arange(n_j))  # joints reordered, paired
            and np.array_equal(np.diff(r.actions[:, 0]), np.full(samples - 1, 8.0))  # every command, in order
            and (r.states.shape[1] == n_j or np.array_equal(r.states[:, n_j:], -r.states[:, :n_j]))  # velocities
            for r in recs
        )
        for name, recs in results.items()
        if recs
    }
    return rows, checks


# -- 4. scorer latency -------------------------------------------------------------------------------
def bench_scorer(client: Client, fleet: Path, demos: list[str], args, logs: Path, out_dir: Path) -> dict:
    params = {
        "output_dir": out_dir,
        "expected_demonstrators": len(demos),
        "restarts": args.scorer_restarts,
        "epochs": args.scorer_epochs,
        "lr": 0.001,
        "wait_for_verdict": True,
        "verdict_timeout_s": 600.0,
    }
    phase = {"now": "starting", "seen": [], "where": ""}

    def on_status(msg) -> None:
        phase["now"], phase["where"] = msg.phase, f"restart {msg.restart} epoch {msg.epoch}"
        if not phase["seen"] or phase["seen"][-1] != msg.phase:
            phase["seen"].append(msg.phase)

    status = client.node.create_subscription(ScorerStatus, "/scorer/status", on_status, STATUS)
    lat: dict[tuple[str, str], list[float]] = {}
    t_train: dict[str, float] = {}
    slow: list[str] = []
    with (
        node(["-m", "hetero_il_ros.nodes.scorer"], params, logs / "scorer.log") as scorer,
        node(["-m", "hetero_il_ros.nodes.ingest"], {"fleet": fleet}, logs / "scorer_ingest.log"),
    ):
        scores = client.node.create_client(GetScores, "/scorer/get_scores")
        query = client.node.create_client(GetAlignmentQuery, "/scorer/alignment_query")
        client.spin_until(lambda: scores.service_is_ready() and query.service_is_ready(), 60, "the scorer services")
        deadline, idle_until, k = time.monotonic() + args.scorer_timeout, None, 0
        while time.monotonic() < deadline:
            if phase["now"] == "failed":
                raise RuntimeError(f"the scorer failed; see {scorer.log}")
            if phase["now"] == "training":
                t_train.setdefault("start", time.monotonic())
            if phase["now"] in ("awaiting_verdict", "done"):
                t_train.setdefault("end", time.monotonic())
                idle_until = idle_until or time.monotonic() + args.scorer_idle_s
                if time.monotonic() > idle_until:
                    break
            name, cli, req = (
                ("get_scores", scores, GetScores.Request(demonstrator_id=demos[k % len(demos)]))
                if k % 2 == 0
                else ("alignment_query", query, GetAlignmentQuery.Request(n=5))
            )
            at = phase["now"]
            t0 = time.monotonic()
            future = cli.call_async(req)
            client.spin_until(future.done, 30, f"a response from {name}")
            dt = time.monotonic() - t0
            lat.setdefault((name, at), []).append(dt)
            if dt > SLOW_S:
                since = t0 - t_train["start"] if "start" in t_train else float("nan")
                slow.append(f"{name} {dt * 1e3:.0f} ms, {since:.1f} s into training ({at}, {phase['where']})")
            k += 1
            pause = time.monotonic() + args.scorer_period_s
            while time.monotonic() < pause:
                client.executor.spin_once(timeout_sec=max(0.0, pause - time.monotonic()))
        log = scorer.output()
    client.node.destroy_subscription(status)
    m = re.search(r"Stage 1 finished in ([\d.]+) s", log)
    return {
        "stage1_s": float(m.group(1)) if m else float("nan"),
        "training_seen_s": t_train.get("end", np.nan) - t_train.get("start", np.nan),
        "phases": phase["seen"],
        "latency": [{"service": s, "phase": p, **stats_ms(v)} for (s, p), v in sorted(lat.items())],
        "slow_calls": slow,
    }


# -- report ------------------------------------------------------------------------------------------
def markdown(res: dict) -> str:
    a, out = res["args"], []
    if "readers" in res:
        out += [
            f"Fleet: {a['bags']} bags x {a['samples']} DemoSample ({STATE_DIM}+{ACTION_DIM} float32), MCAP + zstd.",
            "",
        ]
        out += [f"| read path (whole fleet, in-process, median of {a['repeats']}) | s | samples/s | x read_demo_bag |"]
        out += ["|---|---|---|---|"]
        for r in res["readers"]:
            out.append(f"| {r['path']} | {r['s']:.3f} | {r['rate']:,.0f} | {r['vs_read_demo_bag']:.2f} |")
        out.append("")
    if "e2e" in res:
        out += [
            f"End to end: node process start -> every chunk received here (then assembled and checked), "
            f"{a['e2e_repeats']} runs each. A stall: discovery took ~2.5 s instead of ms, so the last chunk came "
            f"more than {STALL_S} s after the node's end.",
            "",
            "| node | chunk size | chunks | end to end s, median (min-max) | stalls | end to end s, median without "
            "stall | samples/s end to end, without stall | start-up s | node's own samples/s | VmHWM MB "
            "| assembled ok |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in res["e2e"]:
            out.append(
                f"| {r['variant']} | {r['chunk_size']} | {r['chunks']} | {r['e2e_s']:.2f} ({r['e2e_min_s']:.2f}-"
                f"{r['e2e_max_s']:.2f}) | {r['stalls']}/{len(r['runs'])} | {r['e2e_clean_s']:.2f} "
                f"| {r['e2e_clean_rate']:,.0f} | {r['startup_s']:.2f} | {r['node_rate']:,.0f} | {r['vm_hwm_mb']:.0f} "
                f"| {r['assembled_ok']} |"
            )
        out.append("")
    if "generic" in res:
        g = res["generic"]
        out += [
            f"Generic bags: {a['generic_bags']} x {a['samples']} JointState ({len(JOINTS)} joints, order shuffled "
            "per message unless fixed, header stamps) + Float64MultiArray commands, 100 Hz, +-1 ms jitter; "
            f"median of {a['repeats']}.",
            "",
            "| path | s | paired samples/s | messages/s | x previous | x raw read | paired samples/s over raw "
            "messages/s | pairing right |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in g["rows"]:
            ok = g["checks"].get(r["path"], "-")
            out.append(
                f"| {r['path']} | {r['s']:.3f} | {r['pairs_per_s']:,.0f} | {r['messages_per_s']:,.0f} "
                f"| {r['vs_previous']:.2f} | {r['vs_raw']:.2f} | {r['vs_raw_messages']:.2f} | {ok} |"
            )
        out += [
            "",
            "x raw read: the raw read's time over this path's, i.e. paired samples/s against the raw read's "
            "column (issue 13's targets: >= 0.6 shuffled, >= 0.9 fixed order). The column after it divides by "
            "the raw read's messages/s instead (two messages per pair).",
            "",
        ]
    if "memory" in res:
        out += [f"Ingest node memory, chunk size {a['memory_chunk_size']}, bags of {a['samples']} samples:", ""]
        out += [
            "| bags | samples | VmHWM MB | VmRSS at the end MB | chunk payload kept for late joiners MB |",
            "|---|---|---|---|---|",
        ]
        for r in res["memory"]:
            out.append(
                f"| {r['bags']} | {r['samples']:,} | {r['vm_hwm_mb']:.0f} | {r['vm_rss_mb']:.0f} "
                f"| {r['history_mb']:.1f} |"
            )
        out.append("")
    if "replay" in res:
        r = res["replay"]
        out += [
            f"Late joiner (subscribes after ingest finished), 1 bag of {r['samples_sent']:,} samples in chunks of "
            f"{r['chunk_size']}: {r['chunks_replayed']:,} of {r['chunks_sent']:,} chunks replayed "
            f"({r['samples_replayed']:,} samples, chunk indices {r['replayed_indices']}); node VmHWM "
            f"{r['vm_hwm_mb']:.0f} MB.",
            "",
        ]
    if "scorer" in res:
        s = res["scorer"]
        out += [
            f"Scorer: {a['scorer_demos']} x {a['scorer_samples']} synthetic samples, {a['scorer_restarts']} restarts x "
            f"{a['scorer_epochs']} epochs (Stage 1: {s['stage1_s']:.1f} s); one call every "
            f"{a['scorer_period_s'] * 1e3:.0f} ms, the two services alternating.",
            "",
            "| service | scorer phase | calls | median ms | p95 ms | max ms |",
            "|---|---|---|---|---|---|",
        ]
        for r in s["latency"]:
            out.append(
                f"| {r['service']} | {r['phase']} | {r['n']} | {r['median']:.1f} | {r['p95']:.1f} | {r['max']:.1f} |"
            )
        out += ["", f"Calls over {SLOW_S * 1e3:.0f} ms: " + ("; ".join(s["slow_calls"]) or "none") + "."]
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bags", type=int, default=6)
    p.add_argument("--samples", type=int, default=50_000, help="per bag (schema and generic)")
    p.add_argument("--chunk-sizes", type=int, nargs="+", default=[1000, 2000, 5000, 10_000, 25_000, 50_000])
    p.add_argument("--repeats", type=int, default=3, help="in-process reads")
    p.add_argument("--e2e-repeats", type=int, default=5, help="node runs per chunk size")
    p.add_argument("--memory-bags", type=int, nargs="+", default=[2, 6, 12])
    p.add_argument("--memory-chunk-size", type=int, default=10_000)
    p.add_argument("--replay-chunk-size", type=int, default=8, help="a late joiner after 1 bag in this many chunks")
    p.add_argument("--generic-bags", type=int, default=2)
    p.add_argument("--scorer-demos", type=int, default=6)
    p.add_argument("--scorer-samples", type=int, default=5000)
    p.add_argument("--scorer-restarts", type=int, default=2)
    p.add_argument("--scorer-epochs", type=int, default=50)
    p.add_argument("--scorer-period-s", type=float, default=0.05)
    p.add_argument("--scorer-idle-s", type=float, default=3.0)
    p.add_argument("--scorer-timeout", type=float, default=300.0)
    p.add_argument("--skip", nargs="*", default=[], choices=["readers", "e2e", "generic", "memory", "scorer"])
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    res: dict = {
        "command": " ".join([".venv/bin/python", *sys.argv]),
        "date": datetime.now(UTC).strftime("%a %b %d %H:%M:%S UTC %Y"),
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "training_jobs_at_start": training_jobs(),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    with tempfile.TemporaryDirectory(prefix="ingest_speed_") as tmp:
        tmp = Path(tmp)
        logs = tmp / "logs"
        logs.mkdir()
        t0 = time.perf_counter()
        n_bags = max([args.bags, *args.memory_bags])
        write_schema_fleet(tmp / "bags", n_bags, args.samples)
        bags = {f"op_{b}": tmp / "bags" / f"op_{b}" for b in range(n_bags)}
        sizes = {1, args.bags, *args.memory_bags}
        fleets = {k: write_manifest(tmp / f"fleet_{k}.yaml", dict(list(bags.items())[:k])) for k in sizes}
        generic_bags = [tmp / f"robot_{i}" for i in range(args.generic_bags)]
        fixed_bags = [tmp / f"robot_fixed_{i}" for i in range(args.generic_bags)]
        for i, (b, f) in enumerate(zip(generic_bags, fixed_bags, strict=True)):
            write_generic_bag(b, args.samples, seed=i)
            write_generic_bag(f, args.samples, seed=i, shuffle=False)
        print(f"bags written in {time.perf_counter() - t0:.0f} s (untimed)", file=sys.stderr)
        client = Client("ingest_speed")
        try:
            if "readers" not in args.skip:
                res["readers"] = bench_readers(list(bags.values())[: args.bags], args.repeats)
            if "e2e" not in args.skip:
                total = args.bags * args.samples
                res["e2e"] = bench_e2e(client, fleets[args.bags], total, args.chunk_sizes, args.e2e_repeats, logs)
            if "generic" not in args.skip:
                rows, checks = bench_generic(generic_bags, fixed_bags, args.samples, args.repeats)
                res["generic"] = {"rows": rows, "checks": checks}
            if "memory" not in args.skip:
                res["memory"] = []
                for k in sorted(args.memory_bags):
                    total = k * args.samples
                    r = run_ingest(
                        client,
                        ["-m", "hetero_il_ros.nodes.ingest"],
                        fleets[k],
                        args.memory_chunk_size,
                        total,
                        logs / f"memory_{k}.log",
                    )
                    history = total * 4 * (STATE_DIM + ACTION_DIM + 2) / 2**20  # states, actions, episodes, steps
                    res["memory"].append({"bags": k, "samples": total, "history_mb": history, **r})
                res["replay"] = probe_replay(client, fleets[1], args.replay_chunk_size, logs / "replay.log")
            if "scorer" not in args.skip:
                write_synthetic_fleet(tmp / "scorer_fleet", args.scorer_demos, args.scorer_samples)
                demos = [f"demo_{i}" for i in range(args.scorer_demos)]
                res["scorer"] = bench_scorer(client, tmp / "scorer_fleet", demos, args, logs, tmp / "scorer_out")
        finally:
            client.close()
    res["training_jobs_at_end"] = training_jobs()
    print(
        f"\n{res['command']}\n{res['date']}; {res['machine']}; training jobs: start {res['training_jobs_at_start']}, "
        f"end {res['training_jobs_at_end']}\n"
    )
    print(markdown(res))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
