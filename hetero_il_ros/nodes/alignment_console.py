"""alignment_console: the human side of the alignment check, at a terminal.

Waits until the scorer holds a model, fetches a query from /scorer/alignment_query, shows each
sample (demonstrator, index, score, predicted label, state and action) and asks whether the
predicted label is right: y, n, or ? for the full vectors and what the question means. The
answers go to /scorer/alignment_verdict; the scorer's answer (verified or flipped) is printed.
Exit codes: 0 verdict accepted, 1 refused, scorer failed or timed out, 130 aborted (nothing sent).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np
import rclpy
from hetero_il_msgs.msg import AlignmentSample, ScorerStatus
from hetero_il_msgs.srv import GetAlignmentQuery, SubmitAlignmentVerdict
from rclpy.node import Node
from rclpy.utilities import remove_ros_args

from hetero_il_ros.nodes.common import STATUS
from hetero_il_ros.nodes.scorer import QUERY_SRV, STATUS_TOPIC, VERDICT_SRV

Ask = Callable[[str], str]
Show = Callable[[str], None]
HELP = (
    "The scorer has learned which samples look optimal, but cannot tell by itself whether it has them\n"
    "upside down. Judge this one sample: is the label it predicts the right one? y: yes, n: no.\n"
    "A majority of 'n' flips every score; a tie or a majority of 'y' keeps them."
)


def vector(values, full: bool = False) -> str:
    """One line (long vectors summarised, 2 decimals), or every value at full precision for '?'."""
    a = np.asarray(values, np.float64)
    if full:
        return np.array2string(a, precision=6, threshold=a.size + 1, max_line_width=100, suppress_small=True)
    return np.array2string(a, precision=2, threshold=16, edgeitems=4, max_line_width=10_000, suppress_small=True)


def describe(i: int, n: int, s: AlignmentSample) -> str:
    label = "optimal" if s.predicted_optimal else "not optimal"
    return (
        f"[{i}/{n}] {s.demonstrator_id} sample {s.index}: score {s.score:.3f}, predicted {label}\n"
        f"    state  {vector(s.state)} ({len(s.state)} values)\n"
        f"    action {vector(s.action)} ({len(s.action)} values)"
    )


def ask_sample(i: int, n: int, s: AlignmentSample, ask: Ask, show: Show) -> bool:
    """One sample's answer: True if the predicted label is right (EOFError when input ends)."""
    show(describe(i, n, s))
    while True:
        answer = ask("    is this label right? [y/n/?] ").strip().lower()
        if answer in ("y", "yes"):
            return True
        if answer in ("n", "no"):
            return False
        if answer == "?":
            show(f"{HELP}\n    state  {vector(s.state, full=True)}\n    action {vector(s.action, full=True)}")
        else:
            show("    please answer y, n or ?")


class AlignmentConsole:
    """Drives one query/verdict exchange with the scorer through `node`."""

    def __init__(self, node: Node, ask: Ask, show: Show, timeout_s: float) -> None:
        self.node, self.ask, self.show, self.timeout_s = node, ask, show, timeout_s
        self.status: ScorerStatus | None = None
        node.create_subscription(ScorerStatus, STATUS_TOPIC, self._on_status, STATUS)

    def _on_status(self, msg: ScorerStatus) -> None:
        if self.status is None or msg.phase != self.status.phase:
            self.show(f"scorer: {msg.phase}" + (f" ({msg.message})" if msg.message else ""))
        self.status = msg

    def _spin_until(self, condition: Callable[[], bool], what: str) -> bool:
        deadline = time.monotonic() + self.timeout_s
        while not condition():
            if time.monotonic() > deadline:
                self.show(f"gave up after {self.timeout_s:.0f} s waiting for {what}")
                return False
            rclpy.spin_once(self.node, timeout_sec=0.1)
        return True

    def _call(self, srv_type, name: str, request):
        client = self.node.create_client(srv_type, name)
        if not self._spin_until(client.service_is_ready, f"the service {name}"):
            return None
        future = client.call_async(request)
        return future.result() if self._spin_until(future.done, f"an answer from {name}") else None

    def _has_model(self) -> bool:
        return self.status is not None and self.status.phase in ("awaiting_verdict", "done", "failed")

    def run(self, n: int) -> int:
        """Query, ask, submit; the exit code of the module docstring."""
        if not self._spin_until(self._has_model, "the scorer to hold a model"):
            if self.status is None:
                self.show(f"nothing on {STATUS_TOPIC}: is a scorer running on this ROS_DOMAIN_ID?")
            return 1
        if self.status.phase == "failed":
            return 1
        query = self._call(GetAlignmentQuery, QUERY_SRV, GetAlignmentQuery.Request(n=n))
        if query is None:
            return 1
        if not query.ok:
            self.show(f"no query: {query.message}")
            return 1
        self.show(query.message)
        answers = [ask_sample(i + 1, len(query.samples), s, self.ask, self.show) for i, s in enumerate(query.samples)]
        request = SubmitAlignmentVerdict.Request(query_id=query.query_id, label_correct=answers)
        verdict = self._call(SubmitAlignmentVerdict, VERDICT_SRV, request)
        if verdict is None:
            return 1
        self.show(f"scorer: {verdict.message}" + (" -> labels flipped" if verdict.flipped else ""))
        return 0 if verdict.accepted else 1


def main(args: list[str] | None = None, ask: Ask = input, show: Show = print) -> int:
    """`args` as on the command line, without the program name (ROS arguments after --ros-args)."""
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(
        prog="alignment_console", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, default=0, help="samples to ask for (0: the scorer's default)")
    parser.add_argument("--timeout", type=float, default=600.0, help="longest wait for the scorer, s")
    opts = parser.parse_args(remove_ros_args(argv))
    rclpy.init(args=argv)
    node = Node("alignment_console")
    try:
        return AlignmentConsole(node, ask, show, opts.timeout).run(opts.n)
    except (EOFError, KeyboardInterrupt):
        show("aborted: no verdict sent")
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
