"""The twin's recording session (``--record BAG``): what a node records, on which time base (no rclpy).

A :class:`TwinRecording` wraps the bags module's :class:`vbi_twin.bags.BagRecorder` (mcap, atomic) with the
rules every recording node shares:

- **one time base** — a message is logged at its header stamp (its ``builtin_interfaces/Time`` first field
  for ``/clock``), an external sensor's moved by the node's alignment (``external_shift_ns``), plus
  ``log_offset_ns``: 0 live (the stamps are ROS time already), the wall-clock instant of the crossing start
  in a co-simulation (stamps ``k·dt`` from 0), so a co-simulation bag starts at the date it was recorded,
  not in 1970, while every message keeps its own stamp;
- **before the time base** messages wait in a bounded queue (``max_waiting``) and are placed once it is
  known; a message stamped before ``min_stamp_ns`` is counted, not kept: before the twin's step 0 in a
  co-simulation (step 0 itself is stamped 0 there), or live, where it is ROS time less the sample buffer, a
  zero stamp or one from another clock.

The node subscribes (raw) and calls :meth:`write`; :meth:`close` renames the bag into place.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from vbi_twin.errors import FieldError

from .conversions import RejectedMessageError, header_stamp_ns

MAX_WAITING = 100_000       # messages held until the time base is known


class TwinRecording:
    """One rosbag2 of a twin run; :meth:`set_time_base` then :meth:`write` (raw CDR bytes or messages)."""

    def __init__(self, path: str, recorded_by: str, scenario: str, field: str = 'monitor_node.record_bag',
                 max_waiting: int = MAX_WAITING) -> None:
        from vbi_twin.bags import BagError, BagRecorder

        self.path = str(path)
        try:
            self.recorder: Any = BagRecorder(self.path, custom_data={'vbi_twin.recorded_by': recorded_by,
                                                                     'vbi_twin.scenario': scenario}).open()
        except BagError as exc:
            raise FieldError(field, str(exc)) from None
        self.known = False
        self.min_stamp_ns = 0
        self.external_shift_ns = 0
        self.log_offset_ns = 0
        self.skipped_before_start = 0
        self.rejected = 0
        self.topics: set[str] = set()
        self._waiting: deque = deque(maxlen=max(1, int(max_waiting)))
        self._final_count = 0

    @property
    def count(self) -> int:
        """Messages written so far."""
        return self.recorder.count if self.recorder is not None else self._final_count

    def set_time_base(self, min_stamp_ns: int, *, external_shift_ns: int = 0, log_offset_ns: int = 0) -> None:
        """The time base is known: record what waited for it. Later calls change nothing."""
        if self.known:
            return
        self.known = True
        self.min_stamp_ns = int(min_stamp_ns)
        self.external_shift_ns = int(external_shift_ns)
        self.log_offset_ns = int(log_offset_ns)
        while self._waiting:
            self.write(*self._waiting.popleft())

    def write(self, topic: str, msgtype: str, data: Any, qos: list[dict[str, Any]], external: bool = False) -> None:
        """Append one message (raw bytes or an rclpy message) under its fully qualified ``topic`` with its
        ``qos`` (offered profiles, ``topics.bag_qos``)."""
        if self.recorder is None:
            return
        if not self.known:
            if len(self._waiting) == self._waiting.maxlen:
                self.skipped_before_start += 1
            self._waiting.append((topic, msgtype, data, qos, external))
            return
        try:
            stamp_ns = header_stamp_ns(data) if isinstance(data, bytes) else _message_stamp_ns(data)
        except RejectedMessageError:
            self.rejected += 1
            return
        if external:
            stamp_ns -= self.external_shift_ns
        if stamp_ns < self.min_stamp_ns:
            self.skipped_before_start += 1
            return
        self.topics.add(topic)
        self.recorder.write(topic, msgtype, stamp_ns + self.log_offset_ns, data, qos=qos)

    def close(self) -> None:
        """Close the bag (what arrived is kept)."""
        if self.recorder is not None:
            recorder, self.recorder = self.recorder, None
            self._final_count = recorder.count
            recorder.close()

    def summary(self) -> dict[str, Any]:
        """``record_bag`` of a summary: path, messages, skipped before the start, topics."""
        return {'path': self.path, 'messages': self.count, 'skipped_before_start': self.skipped_before_start,
                'rejected': self.rejected, 'log_offset_ns': self.log_offset_ns, 'topics': sorted(self.topics)}


def _message_stamp_ns(msg: Any) -> int:
    """Header stamp of an rclpy message, or its ``clock`` (rosgraph_msgs/Clock), ns."""
    stamp = msg.header.stamp if hasattr(msg, 'header') else msg.clock
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def output_topics(built: Any, *, clock: bool = True) -> list[tuple[str, Any, Any]]:
    """(topic, message class, QoS) of what the twin's nodes publish that a recording node does not read
    itself: virtual IMUs, modal and contact state, deck field, every vehicle's position and IMU,
    ``bridge/crossing_start``, ``/diagnostics`` and (``clock``) ``/clock``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PointStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Imu, JointState, PointCloud2

    from . import topics

    wanted = [(topics.virtual_imu_topic(s), Imu, topics.STATE_QOS) for s in built.sensors]
    wanted += [(topics.MODAL_STATE, JointState, topics.STATE_QOS),
               (topics.CONTACT_STATE, JointState, topics.STATE_QOS),
               (topics.DECK_FIELD, PointCloud2, topics.STATE_QOS),
               (topics.CROSSING_START, JointState, topics.START_QOS),
               (topics.DIAGNOSTICS, DiagnosticArray, topics.DIAGNOSTICS_QOS)]
    if clock:
        wanted.append((topics.CLOCK, Clock, topics.CLOCK_QOS))
    for i, vehicle in enumerate(built.traffic.vehicles):
        wanted.append((topics.vehicle_topic(topics.VEHICLE_POSITION, i, vehicle.name), PointStamped,
                       topics.STATE_QOS))
        wanted.append((topics.vehicle_topic(topics.VEHICLE_IMU, i, vehicle.name), Imu, topics.STATE_QOS))
    return wanted


def type_name(msg_class: Any) -> str:
    """``package/msg/Type`` of an rclpy message class."""
    return f'{msg_class.__module__.split(".")[0]}/msg/{msg_class.__name__}'


def subscribe_raw(node: Any, recording: TwinRecording, wanted: list[tuple[str, Any, Any]]) -> None:
    """Raw subscriptions of ``node`` (CDR bytes, not deserialised) that write each message to ``recording``
    under its fully qualified name with its QoS."""
    from . import topics

    for topic, msg_class, qos in wanted:
        name, msgtype, profile = node.resolve_topic_name(topic), type_name(msg_class), [topics.bag_qos(qos)]
        node.create_subscription(msg_class, topic, lambda data, n=name, ty=msgtype, q=profile: recording.write(
            n, ty, data, q), qos, raw=True)
