"""Test helpers: real rclpy nodes in a context of their own, spun by one EventsExecutor, always cleaned up."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from vbi_twin.ros import topics
from vbi_twin.ros.conversions import ns_from_time


class NodeSet:
    """The nodes of one test in their own context: ``add`` them, spin, and read what they hold."""

    def __init__(self, context: Context) -> None:
        self.context = context
        self.nodes: list[Node] = []
        self.executor = EventsExecutor(context=context)

    def add(self, node: Node) -> Node:
        """Spin ``node`` with the others from now on (it is destroyed on exit)."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_for(self, seconds: float) -> None:
        """Spin for ``seconds`` of wall time."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.05)

    def spin_until_done(self, node, timeout_s: float = 90.0, then_s: float = 1.0) -> None:
        """Spin until ``node.done`` (a twin node) or ``timeout_s``, then ``then_s`` more for the last messages."""
        self.executor.spin_until_future_complete(node.done, timeout_sec=timeout_s)
        self.spin_for(then_s)


@contextmanager
def ros_nodes() -> Iterator[NodeSet]:
    """A fresh rclpy context with an EventsExecutor; on exit every added node is destroyed and the context shut
    down, whatever the test did."""
    context = Context()
    rclpy.init(context=context)
    nodes = NodeSet(context)
    try:
        yield nodes
    finally:
        nodes.executor.shutdown()
        for node in nodes.nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def modal_state_probe(nodes: NodeSet, dt: float, name: str = 'dashboard') -> list[tuple[int, np.ndarray]]:
    """A node subscribed to ``bridge/modal_state``: the list it fills with (step, ξ) per message."""
    got: list[tuple[int, np.ndarray]] = []
    probe = Node(name, context=nodes.context)
    probe.create_subscription(JointState, topics.MODAL_STATE, lambda m: got.append(
        (round(ns_from_time(m.header.stamp) / (dt * 1e9)), np.array(m.position))), topics.STATE_QOS)
    nodes.add(probe)
    return got


def wait_for_message(topic: str, msg_type, qos, timeout_s: float = 60.0, alive=None) -> None:
    """Block until one message on ``topic`` (fully qualified) arrives in a context of this test's own, or fail
    after ``timeout_s`` (or as soon as ``alive()``, if given, turns False: the publisher's process died)."""
    got: list[object] = []
    with ros_nodes() as nodes:
        probe = Node('test_waiter', context=nodes.context)
        probe.create_subscription(msg_type, topic, got.append, qos, raw=True)
        nodes.add(probe)
        deadline = time.monotonic() + timeout_s
        while not got:
            assert time.monotonic() < deadline, f'no message on {topic} within {timeout_s} s'
            assert alive is None or alive(), f'the publisher of {topic} is gone'
            nodes.executor.spin_once(timeout_sec=0.05)


def wait_for_graph(condition, timeout_s: float = 60.0, alive=None) -> None:
    """Block until ``condition(node)`` holds for a probe node's view of the ROS graph (counts of publishers and
    subscribers), or fail after ``timeout_s`` (or once ``alive()``, if given, turns False)."""
    with ros_nodes() as nodes:
        probe = nodes.add(Node('test_graph_probe', context=nodes.context))
        deadline = time.monotonic() + timeout_s
        while not condition(probe):
            assert time.monotonic() < deadline, f'the ROS graph did not reach the condition within {timeout_s} s'
            assert alive is None or alive(), 'a process the test waits on is gone'
            nodes.executor.spin_once(timeout_sec=0.05)
