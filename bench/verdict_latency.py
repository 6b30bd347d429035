"""What the scorer node serves while it applies an expert's verdict, watched from another node.

    .venv/bin/python bench/verdict_latency.py --fleet FLEET --out bench/results/issue12/verdict/new.json
    git worktree add /tmp/old <rev> && .venv/bin/python bench/verdict_latency.py --fleet FLEET \
        --code /tmp/old --out bench/results/issue12/verdict/old.json

Starts a scorer on FLEET (read in-process, awaiting a verdict) and the oracle node (which answers
from the fleet's labels) as processes in a ROS domain of their own, with the code under `--code`
(default: this checkout). This process subscribes to the scorer's status and calls its get_scores
every 0.5 s, from the start until the expertise is published. Between the first status awaiting a
verdict and the expertise (the verdict is asked, answered and applied), it counts the status messages
that arrived and the get_scores answers, and the longest time without either: a scorer that applies
the verdict on its one executor thread goes silent for as long as that takes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from run_meta import run_meta

from hetero_il_ros.app import contracts as names
from hetero_il_ros.app.contracts import ScorerPhase
from hetero_il_ros.core.atomic import atomic_write_text

POLL_S = 0.5  # between get_scores calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fleet", type=Path, required=True, help="a fleet folder with labels (hetero-il record)")
    parser.add_argument("--code", type=Path, default=Path(__file__).resolve().parents[1], help="checkout to run")
    parser.add_argument("--work", type=Path, default=None, help="nodes' output and logs (default: a temp folder)")
    parser.add_argument("--domain", type=int, default=57, help="ROS_DOMAIN_ID of the run")
    parser.add_argument("--timeout", type=float, default=1800.0, help="give up after this long, s")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    os.environ.update(ROS_DOMAIN_ID=str(args.domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    work = args.work or Path(tempfile.mkdtemp(prefix="verdict_latency_"))
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(args.code.resolve()), "OMP_NUM_THREADS": "1"}
    fleet = f"fleet:={args.fleet.resolve()}"
    nodes = {
        "scorer": [
            *("-p", fleet, "-p", f"output_dir:={work.resolve() / 'out'}", "-p", f"verdict_timeout_s:={args.timeout}")
        ],
        "oracle": ["-p", fleet],
    }
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-m", f"hetero_il_ros.nodes.{name}", "--ros-args", *params],
            env=env,
            cwd=work,  # not a checkout: `python -m` puts the working folder first on sys.path
            stdout=(work / f"{name}.log").open("w"),
            stderr=subprocess.STDOUT,
        )
        for name, params in nodes.items()
    }
    try:
        events = watch(args.timeout)
    finally:
        for proc in procs.values():
            proc.send_signal(2)
        codes = {name: proc.wait(60) for name, proc in procs.items()}
    summary = summarise(events)
    print(json.dumps(summary, indent=1))
    record = {"meta": run_meta(code=str(args.code), exit_codes=codes), "summary": summary, "events": events}
    atomic_write_text(args.out, json.dumps(record, indent=1))


def watch(timeout: float) -> list[list]:
    """Status arrivals and get_scores round trips, seconds from the start, until the expertise."""
    import rclpy
    from hetero_il_msgs.msg import FleetExpertise, ScorerStatus
    from hetero_il_msgs.srv import GetScores

    from hetero_il_ros.nodes.common import LATCHED, STATUS

    rclpy.init()
    node = rclpy.create_node("verdict_latency")
    t0, events = time.monotonic(), []

    def at() -> float:
        return time.monotonic() - t0

    def heard(kind: str):
        return lambda m: events.append([kind, at(), getattr(m, "phase", "")])

    node.create_subscription(ScorerStatus, names.SCORER_STATUS.used, heard("status"), STATUS)
    node.create_subscription(FleetExpertise, names.SCORER_EXPERTISE.used, heard("expertise"), LATCHED)
    client = node.create_client(GetScores, names.GET_SCORES.used)
    pending, sent = None, -POLL_S
    try:
        while at() < timeout and not any(e[0] == "expertise" for e in events):
            rclpy.spin_once(node, timeout_sec=0.05)
            if pending is None and client.service_is_ready() and at() - sent >= POLL_S:
                sent = at()
                pending = client.call_async(GetScores.Request(demonstrator_id="demonstrator_0", stop=10))
            if pending is not None and pending.done():
                events.append(["get_scores", sent, at() - sent])
                pending = None
        if pending is not None:
            events.append(["get_scores_unanswered", sent, at() - sent])
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return events


def summarise(events: list[list]) -> dict:
    """The verdict's window: from the first status awaiting a verdict to the expertise."""
    start = next(e[1] for e in events if e[0] == "status" and e[2] == ScorerPhase.AWAITING_VERDICT)
    end = next(e[1] for e in events if e[0] == "expertise")
    heard = sorted([start, end] + [e[1] for e in events if e[0] == "status" and start < e[1] < end])
    answers = [e for e in events if e[0] == "get_scores" and start <= e[1] and e[1] + e[2] <= end]
    unanswered = [e for e in events if e[0] == "get_scores_unanswered"]
    return {
        "window_s": end - start,
        "status_messages": len(heard) - 2,
        "longest_without_status_s": max(b - a for a, b in itertools.pairwise(heard)),
        "get_scores_answered": len(answers),
        "get_scores_slowest_s": max((e[2] for e in answers), default=None),
        "get_scores_unanswered_s": unanswered[0][2] if unanswered else None,
    }


if __name__ == "__main__":
    main()
