"""Real nodes in real processes, and an in-test client to watch them: the harness for node tests.

Every test run gets its own ROS_DOMAIN_ID and localhost-only discovery (set before rclpy starts
and inherited by the node processes). Waiting is always on a condition with a generous timeout,
never a fixed sleep: discovery here takes from 5 ms to about 2.5 s.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable

import rclpy
from rclpy.node import Node

TIMEOUT = 60.0


def isolate_ros() -> None:
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    # random, not pid-based: two concurrent runs (a developer's and CI's) must not share a domain
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randrange(1, 101)))


class Client:
    """An rclpy node inside the test, spun only while waiting for something."""

    def __init__(self, name: str = "test_client"):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, condition: Callable[[], bool], timeout: float = TIMEOUT, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, srv_type, name: str, request, timeout: float = TIMEOUT):
        client = self.node.create_client(srv_type, name)
        self.spin_until(client.service_is_ready, timeout, f"service {name}")
        future = client.call_async(request)
        self.spin_until(future.done, timeout, f"a response from {name}")
        return future.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
