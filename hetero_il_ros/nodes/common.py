"""What every node shares: QoS chosen on purpose, parameter declaration, message conversion, clean shutdown."""

from __future__ import annotations

import array
import sys
from collections.abc import Callable

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from hetero_il_ros.fleet_transport import Chunk

# Results a late subscriber must still get (expertise, summaries, the model location): the last
# one is kept by the publisher and replayed to anyone who joins later.
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Bulk data every sample of which matters (demonstration and score chunks): nothing dropped, and the
# whole history replayed to a subscriber that starts after the publisher has finished.
REPLAYED_STREAM = QoSProfile(
    history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
# Status: only the newest matters, losing one is harmless.
STATUS = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


def declare(node: Node, name: str, default, description: str):
    """Declare a parameter with its description and return its value."""
    return node.declare_parameter(name, default, ParameterDescriptor(description=description)).value


def f32(values: np.ndarray) -> array.array:
    """A float32 sequence field without a per-element Python loop."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, np.float32).tobytes())
    return out


def u32(values: np.ndarray) -> array.array:
    out = array.array("I")
    out.frombytes(np.ascontiguousarray(values, np.uint32).tobytes())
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
        crc32=chunk.crc32,
        last=chunk.last,
        total_samples=chunk.total_samples,
    )


def chunk_from_msg(msg) -> Chunk:
    states = np.frombuffer(msg.states, np.float32)
    actions = np.frombuffer(msg.actions, np.float32)
    ds, da = max(msg.state_dim, 1), max(msg.action_dim, 1)
    return Chunk(
        msg.source_id,
        msg.demonstrator_id,
        msg.bag_path,
        msg.chunk_index,
        msg.first_index,
        states.reshape(-1, ds) if len(states) % ds == 0 else states.reshape(1, -1),
        actions.reshape(-1, da) if len(actions) % da == 0 else actions.reshape(1, -1),
        np.frombuffer(msg.episodes, np.uint32),
        np.frombuffer(msg.steps, np.uint32),
        msg.crc32,
        msg.last,
        msg.total_samples,
    )


def run(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Spin until SIGINT/SIGTERM, then destroy the node and shut rclpy down; exit code 0 on a clean stop."""
    rclpy.init(args=args if args is not None else sys.argv)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT/SIGTERM arrived while the node was being built (rclpy then invalidates the
        # context under it): that is a requested stop, not a failure
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close:
                close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
