"""replay_node: publish a rosbag2's messages raw (CDR bytes, never deserialised) with their recorded timing.

Every bag topic ``/a/b`` is re-published on ``<prefix>/a/b`` (default prefix ``replay``) so a replayed
``bridge/imu/midspan`` never collides with the twin's own virtual IMU of the same name; the monitor
compares ``replay/bridge/imu/<sensor>`` with the twin. With ``publish_clock`` the node also publishes
``/clock`` = bag time (then the bridge must not). Reading and timing come from ``vbi_twin.bags``
(``iter_replay``).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Iterator, Sequence

from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from vbi_twin.errors import FieldError

from . import topics
from .conversions import clock_msg, ns_from_time, time_from_ns
from .node_support import TwinNodeMixin, exit_now, run_node_main, wall_timer
from .params import REPLAY, declare, string_list

CATCH_UP_BURST = 64    # messages published per 2 ms tick at most: a late start catches up in steps, not one burst


def message_class(msgtype: str):
    """The rclpy message class of a rosbag2 type name (``sensor_msgs/msg/Imu``)."""
    parts = msgtype.replace('/msg/', '/').split('/')
    if len(parts) != 2:
        raise ValueError(f'unsupported message type {msgtype!r}')
    return getattr(importlib.import_module(f'{parts[0]}.msg'), parts[1])


class BagReplayNode(TwinNodeMixin, Node):
    """Replays a bag raw, paced by the wall clock × rate_factor."""

    def __init__(self, *, parameter_overrides: Sequence[Parameter] = (), cli_args: Sequence[str] | None = None,
                 context=None) -> None:
        super().__init__('replay_node', parameter_overrides=list(parameter_overrides),
                         cli_args=list(cli_args) if cli_args else None, context=context)
        self._init_twin()
        from vbi_twin import bags as bag_io

        self.values = v = declare(self, REPLAY)
        self.exit_when_done = bool(v['exit_when_done'])
        if not v['bag']:
            raise FieldError('replay_node.bag', 'required: a rosbag2 path')
        try:
            self.info = bag_io.bag_info(str(v['bag']))
        except (bag_io.BagError, OSError) as exc:
            raise FieldError('replay_node.bag', str(exc)) from None
        self._stream: Iterator = bag_io.iter_replay(str(v['bag']), rate_factor=float(v['rate_factor']))
        self._next = None
        self._raw_publishers: dict[str, object] = {}
        self.prefix = str(v['prefix']).strip('/')
        self.pub_clock = self.create_publisher(Clock, topics.CLOCK, topics.CLOCK_QOS) if v['publish_clock'] else None
        self.published = 0
        for topic, meta in self.info.topics.items():            # every publisher up front: peers can match
            self._publisher(topic, meta.msgtype)
        self.created_wall = time.monotonic()
        self.start_wall: float | None = None
        self.twin_start_ns: int | None = None        # the twin's crossing start (ROS time), when followed
        if v['follow_crossing_start']:
            self.create_subscription(JointState, topics.CROSSING_START, self._on_crossing_start, topics.START_QOS)
        wall_timer(self, 0.002, self._tick)
        self.get_logger().info(f'replaying {v["bag"]} ({self.info.message_count} messages, '
                               f'{self.info.duration_s:.2f} s) at x{v["rate_factor"]:g} under /{self.prefix}')

    def topic_for(self, bag_topic: str) -> str:
        """Re-published name of a bag topic (relative, under the prefix)."""
        return f'{self.prefix}/{bag_topic.lstrip("/")}' if self.prefix else bag_topic.lstrip('/')

    def _publisher(self, topic: str, msgtype: str):
        pub = self._raw_publishers.get(topic)
        if pub is None:
            qos = topics.SENSOR_STREAM_QOS if msgtype.endswith('/Imu') else topics.STATE_QOS
            pub = self.create_publisher(message_class(msgtype), self.topic_for(topic), qos)
            self._raw_publishers[topic] = pub
        return pub

    def _on_crossing_start(self, msg: JointState) -> None:
        """The twin's crossing start: the replay's own start (the first one of this session; not the end of a
        run, event index < 0, which a replay started late would find latched)."""
        if self.twin_start_ns is None and self.crossing_started(msg) is not None:
            self.twin_start_ns = ns_from_time(msg.header.stamp)

    def _unmatched(self) -> list[str]:
        """The ``wait_topics`` (empty: the bag's bridge/imu topics, one matched is enough) without a matched
        subscriber yet, as seen by this node's publishers: a best-effort message published before its reader
        is matched here is lost."""
        wanted = ['/' + t.lstrip('/') for t in string_list(self.values['wait_topics'])]
        if wanted:
            return [t for t in wanted if t in self._raw_publishers
                    and self._raw_publishers[t].get_subscription_count() == 0]
        imus = {t: p for t, p in self._raw_publishers.items() if '/bridge/imu/' in t}
        return sorted(imus) if imus and all(p.get_subscription_count() == 0 for p in imus.values()) else []

    def _ready(self) -> bool:
        """Start once the wait topics have matched subscribers and, when following the twin, its crossing start
        has arrived (or, for either, the peer timeout passed): then the replay's time origin is that start's
        stamp, so bag and twin run side by side, and what is already due is caught up at once (a few messages
        per tick, see :data:`CATCH_UP_BURST`), not dropped."""
        v = self.values
        now = time.monotonic()
        waited = now - self.created_wall >= float(v['peer_timeout'])
        unmatched = self._unmatched() if v['wait_for_subscribers'] else []
        following = bool(v['follow_crossing_start'])
        if (unmatched or (following and self.twin_start_ns is None)) and not waited:
            return False
        if unmatched:
            self.get_logger().warning(f'no subscriber on {", ".join(unmatched)} after {v["peer_timeout"]:g} s; '
                                      f'replaying anyway')
        if following and self.twin_start_ns is None:
            self.get_logger().warning(f'no crossing start after {v["peer_timeout"]:g} s; replaying anyway')
        if following and self.twin_start_ns is not None:
            late_s = max(0.0, (self.get_clock().now().nanoseconds - self.twin_start_ns) * 1e-9)
            self.start_wall = now - late_s
            self.get_logger().info(f'replay starts with the crossing start, {late_s:.3f} s after it')
        else:
            self.start_wall = now + float(v['start_delay'])
        return True

    def _tick(self) -> None:
        if self.start_wall is None and not self._ready():
            return
        elapsed = time.monotonic() - self.start_wall
        if elapsed < 0 or self.done.done():
            return
        burst = 0
        while burst < CATCH_UP_BURST:
            if self._next is None:
                self._next = next(self._stream, None)
                if self._next is None:
                    self.get_logger().info(f'replay done: {self.published} messages')
                    self.finish()
                    return
            offset, msg = self._next
            rate = float(self.values['rate_factor'])
            skip = float(self.values['skip'])
            if offset * rate < skip and not msg.topic.endswith('/synthetic'):
                self._next = None                     # before the replay window: not published
                continue
            if offset - skip / rate > elapsed:
                return
            self._publisher(msg.topic, msg.msgtype).publish(msg.data)     # raw CDR bytes
            if self.pub_clock is not None:
                self.pub_clock.publish(clock_msg(time_from_ns(msg.timestamp_ns)))
            self.published += 1
            burst += 1
            self._next = None


def main(args: Sequence[str] | None = None) -> int:
    """``python -m vbi_twin.ros.replay_node --ros-args -p bag:=DIR``."""
    return run_node_main(BagReplayNode, args)


if __name__ == '__main__':
    exit_now(main())
