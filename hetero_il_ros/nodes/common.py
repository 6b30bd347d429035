"""What every node shares: QoS chosen on purpose, message conversion, clean shutdown (parameters: parameters.py)."""

from __future__ import annotations

import array
import faulthandler
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from hetero_il_ros.app.contracts import EXIT_FAILED
from hetero_il_ros.app.output_folder import OutputFolderError
from hetero_il_ros.app.settings import SettingError
from hetero_il_ros.fleet_transport import Chunk
from hetero_il_ros.supervision import die_with_parent

NodeT = TypeVar("NodeT", bound=Node)

# Results a late subscriber must still get (expertise, summaries, the model location): the last
# one is kept by the publisher and replayed to anyone who joins later.
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The reader's side of a latched topic that several nodes publish (/fleet/ingest_summary, one ingest
# per shard of the fleet): a depth-1 reader holds one message for all writers together, so one
# writer's last message (its `finished`) can be overwritten by another's before it is taken.
LATCHED_FROM_MANY = QoSProfile(
    history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
# Bulk data every sample of which matters (demonstration and score chunks): nothing dropped, and the
# whole history replayed to a subscriber that starts after the publisher has finished.
REPLAYED_STREAM = QoSProfile(
    history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
# Status: only the newest matters, losing one is harmless.
STATUS = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


def f32(values: np.ndarray) -> array.array:
    """A float32 sequence field without a per-element Python loop."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, np.float32).tobytes())
    return out


def u32(values: np.ndarray) -> array.array:
    out = array.array("I")
    out.frombytes(np.ascontiguousarray(values, np.uint32).tobytes())
    return out


def i64(values: np.ndarray) -> array.array:
    out = array.array("q")
    out.frombytes(np.ascontiguousarray(values, np.int64).tobytes())
    return out


def chunk_to_msg(chunk: Chunk):
    from hetero_il_msgs.msg import DemonstrationChunk

    return DemonstrationChunk(
        source_id=chunk.source_id,
        demonstrator_id=chunk.demonstrator_id,
        bag_path=chunk.bag_path,
        chunk_index=chunk.chunk_index,
        first_index=chunk.first_index,
        state_dim=chunk.states.shape[1],
        action_dim=chunk.actions.shape[1],
        states=f32(chunk.states.ravel()),
        actions=f32(chunk.actions.ravel()),
        episodes=u32(chunk.episodes),
        steps=u32(chunk.steps),
        stamps_ns=i64(chunk.stamps_ns) if chunk.stamps_ns is not None else i64(np.zeros(0)),
        crc32=chunk.crc32,
        last=chunk.last,
        total_samples=chunk.total_samples,
    )


class MalformedChunkError(ValueError):
    """A DemonstrationChunk that cannot be a slice of a recording; the message says which and why."""


def chunk_from_msg(msg) -> Chunk:
    """The chunk a DemonstrationChunk carries; MalformedChunkError for one that is empty or whose
    fields disagree (it is rejected whole: guessing its shape would invent samples or a demonstrator)."""
    states = np.frombuffer(msg.states, np.float32)
    actions = np.frombuffer(msg.actions, np.float32)
    n = len(msg.episodes)
    where = f"chunk {msg.chunk_index} of {msg.demonstrator_id!r} from {msg.source_id!r}"
    problem = None
    if not msg.demonstrator_id:
        problem = "it names no demonstrator"
    elif n == 0:
        problem = "it holds no samples"
    elif msg.state_dim < 1 or msg.action_dim < 1:
        problem = f"state_dim/action_dim {msg.state_dim}/{msg.action_dim} must both be >= 1"
    elif len(states) != n * msg.state_dim or len(actions) != n * msg.action_dim or len(msg.steps) != n:
        problem = (
            f"{n} episodes, {len(msg.steps)} steps, {len(states)} state and {len(actions)} action values "
            f"do not make {n} samples of dims {msg.state_dim}/{msg.action_dim}"
        )
    elif len(msg.stamps_ns) not in (0, n):
        problem = f"{len(msg.stamps_ns)} stamps for {n} samples (a chunk has a stamp per sample or none)"
    elif msg.last and msg.total_samples < msg.first_index + n:
        problem = f"the last chunk says {msg.total_samples} samples in total, yet it ends at {msg.first_index + n}"
    if problem:
        raise MalformedChunkError(f"rejected: {where}: {problem}")
    return Chunk(
        states=states.reshape(n, msg.state_dim),
        actions=actions.reshape(n, msg.action_dim),
        episodes=np.frombuffer(msg.episodes, np.uint32),
        steps=np.frombuffer(msg.steps, np.uint32),
        stamps_ns=np.frombuffer(msg.stamps_ns, np.int64) if len(msg.stamps_ns) else None,
        source_id=msg.source_id,
        demonstrator_id=msg.demonstrator_id,
        bag_path=msg.bag_path,
        chunk_index=msg.chunk_index,
        first_index=msg.first_index,
        crc32=msg.crc32,
        last=msg.last,
        total_samples=msg.total_samples,
    )


async def off_the_executor(work: Callable[..., Any], *args: Any) -> Any:
    """`work(*args)` in a thread of its own, awaited: a service callback that awaits this (an `async def`
    in a callback group of its own) lets the node's one executor thread go on serving the other
    callbacks (status timer, other services, a stop) while the work runs."""
    done = Future()

    def target() -> None:
        try:
            done.set_result(work(*args))
        except BaseException as err:  # handed to the awaiting callback, which rclpy reports
            done.set_exception(err)

    threading.Thread(target=target, name=getattr(work, "__name__", "work"), daemon=True).start()
    return await done


def run(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Spin until SIGINT/SIGTERM, or until the node sets `exit_code` (it failed), then close and destroy
    the node and shut rclpy down; 0 on a clean stop, else the node's `exit_code` (EXIT_FAILED, with the
    reason and no traceback, when a parameter breaks its declaration or names a folder the node cannot write).

    The stop signals are handled here, not by rclpy: rclpy's handler wakes `spin` through a guard
    condition, and once in about 150 stops a SIGTERM was lost that way (the node then waited in
    `spin` until it was killed; seen in CI and in a stress loop of ingest + scorer stops). Our
    handler only sets a flag, and the executor waits at most `POLL_S` at a time, so a stop is acted
    on within `POLL_S` whatever the middleware does. A signal that arrives while the node is being
    built stops it as soon as it is built."""
    # a supervisor that finds this process hung sends SIGUSR1 first: every thread's stack goes to the log
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    die_with_parent()
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    node, executor = None, SingleThreadedExecutor()
    try:
        try:
            node = make_node()
        # a parameter outside its declared range or choices, or a folder it cannot write: say which, no traceback
        except (SettingError, OutputFolderError) as err:
            print(f"error: {err}", file=sys.stderr, flush=True)
            return EXIT_FAILED
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok() and getattr(node, "exit_code", None) is None:
            executor.spin_once(timeout_sec=POLL_S)
    finally:
        executor.shutdown()
        steps = []
        if node is not None:
            close = getattr(node, "close", None)
            if close:
                steps.append(_timed("close", close))
            steps.append(_timed("destroy_node", node.destroy_node))
        if rclpy.ok():
            steps.append(_timed("rclpy.shutdown", rclpy.shutdown))
        if sum(dt for _, dt in steps) > SLOW_STOP_S:
            print("slow stop: " + ", ".join(f"{name} {dt:.1f} s" for name, dt in steps), file=sys.stderr, flush=True)
    return getattr(node, "exit_code", None) or 0


def run_then_leave_if_busy(
    make_node: Callable[[], NodeT], busy: Callable[[NodeT], bool], args: list[str] | None = None, note: str = ""
) -> int:
    """`run`, then leave the process at once (os._exit, streams flushed) when `busy(node)` says its worker
    thread is still inside torch: an SB3 `learn` or an EM epoch cannot be interrupted, and finalising
    the interpreter under a running torch thread aborts (SIGABRT). What the node wrote is atomic, so
    leaving loses only the work in progress; `note`, when given, says so in the node's log first."""
    made: list[NodeT] = []

    def make() -> NodeT:
        made.append(make_node())
        return made[-1]

    code = run(make, args)
    if made and busy(made[0]):
        if note:
            made[0].get_logger().info(note)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


POLL_S = 0.2  # longest a stop request waits for the executor to notice it
FAILED_EXIT_S = 1.0  # a failed node keeps publishing why this long, then exits with code 1
SLOW_STOP_S = 2.0  # a stop slower than this is reported, step by step, so a hang can be located


def _timed(name: str, step: Callable[[], object]) -> tuple[str, float]:
    t0 = time.monotonic()
    step()
    return name, time.monotonic() - t0
