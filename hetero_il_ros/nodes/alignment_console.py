"""alignment_console: the human side of the alignment check, at a terminal.

Waits until the scorer holds a model, fetches a query from scorer/alignment_query, shows each
sample (demonstrator, index, score, predicted label, state and action) and asks whether the
predicted label is right: y, n, or ? for the full vectors and what the question means. The
answers go to scorer/alignment_verdict; the scorer's answer (verified or flipped) is printed. The
names are relative to the console's namespace (app/contracts.py): run it with the scorer's `__ns`.
Exit codes: 0 verdict accepted, 1 refused, scorer failed or timed out, 130 aborted (nothing sent).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import rclpy
from hetero_il_msgs.msg import ScorerStatus
from hetero_il_msgs.srv import GetAlignmentQuery, SubmitAlignmentVerdict
from rclpy.node import Node
from rclpy.utilities import remove_ros_args

from hetero_il_ros.app.alignment_prompt import Ask, Show, ask_sample
from hetero_il_ros.app.contracts import (
    ALIGNMENT_QUERY,
    ALIGNMENT_VERDICT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    HOLDS_MODEL,
    SCORER_STATUS,
    ScorerPhase,
)
from hetero_il_ros.nodes.common import STATUS


class AlignmentConsole:
    """Drives one query/verdict exchange with the scorer through `node`."""

    def __init__(self, node: Node, ask: Ask, show: Show, timeout_s: float) -> None:
        self.node, self.ask, self.show, self.timeout_s = node, ask, show, timeout_s
        self.status: ScorerStatus | None = None
        self.topic = node.create_subscription(ScorerStatus, SCORER_STATUS.used, self._on_status, STATUS).topic_name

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
        return self.status is not None and self.status.phase in HOLDS_MODEL

    def run(self, n: int) -> int:
        """Query, ask, submit; the exit code of the module docstring."""
        self.show(f"waiting for a scorer holding a model (its status on {self.topic})")
        if not self._spin_until(self._has_model, "the scorer to hold a model"):
            if self.status is None:
                self.show(f"nothing on {self.topic}: is a scorer running on this ROS_DOMAIN_ID and namespace?")
            return EXIT_FAILED
        if self.status.phase == ScorerPhase.FAILED:
            return EXIT_FAILED
        query = self._call(GetAlignmentQuery, ALIGNMENT_QUERY.used, GetAlignmentQuery.Request(n=n))
        if query is None:
            return EXIT_FAILED
        if not query.ok:
            self.show(f"no query: {query.message}")
            return EXIT_FAILED
        self.show(query.message)
        answers = [ask_sample(i + 1, len(query.samples), s, self.ask, self.show) for i, s in enumerate(query.samples)]
        request = SubmitAlignmentVerdict.Request(query_id=query.query_id, label_correct=answers)
        verdict = self._call(SubmitAlignmentVerdict, ALIGNMENT_VERDICT.used, request)
        if verdict is None:
            return EXIT_FAILED
        self.show(f"scorer: {verdict.message}" + (" -> labels flipped" if verdict.flipped else ""))
        return EXIT_OK if verdict.accepted else EXIT_FAILED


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
        return EXIT_INTERRUPTED
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
