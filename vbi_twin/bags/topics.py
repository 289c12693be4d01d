"""Topic names, message types and topic lookup of the IMU bags (no I/O).

Topics (relative names; bags store them absolute, e.g. ``/bridge/imu/midspan``):

- ``bridge/imu/<sensor>``: ``sensor_msgs/msg/Imu``, REP 103/145, linear_acceleration.z = a_z + g (m/s²),
  covariance[0] = -1 for orientation and angular velocity (not provided);
- ``bridge/strain/<sensor>``: ``geometry_msgs/msg/Vector3Stamped``, vector.x = longitudinal strain (m/m,
  tension +) of a scenario strain gauge, frame ``strain_<sensor>``;
- ``bridge/displacement/<sensor>``: ``geometry_msgs/msg/PointStamped``, point.z = vertical displacement (m,
  up +) of a scenario displacement sensor, frame ``displacement_<sensor>``;
- ``vehicle/position``: ``geometry_msgs/msg/PointStamped``, point.x = vehicle reference position along
  the deck (m);
- ``vehicle/imu``: ``sensor_msgs/msg/Imu`` of the vehicle body;
- ``synthetic``: ``std_msgs/msg/String``, present only in synthetic bags (their label).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

from .errors import BagError

__all__ = [
    'BRIDGE_IMU_PREFIX', 'IMU_TYPE', 'POINT_STAMPED_TYPE', 'SENSOR_KINDS', 'STORAGES', 'STRING_TYPE', 'SYNTHETIC_KEY',
    'SYNTHETIC_TOPIC', 'VECTOR3_STAMPED_TYPE', 'VEHICLE_IMU_TOPIC', 'VEHICLE_POSITION_TOPIC', 'SensorKind',
    'absolute_topic', 'bridge_imu_sensors', 'bridge_sensors', 'find_topic', 'imu_topic', 'normalise_msgtype',
    'resolve_topic', 'sensor_frame', 'sensor_topic',
]

IMU_TYPE = 'sensor_msgs/msg/Imu'
POINT_STAMPED_TYPE = 'geometry_msgs/msg/PointStamped'
VECTOR3_STAMPED_TYPE = 'geometry_msgs/msg/Vector3Stamped'
STRING_TYPE = 'std_msgs/msg/String'
BRIDGE_IMU_PREFIX = 'bridge/imu/'


class SensorKind(NamedTuple):
    """How one kind of deck sensor travels: topic prefix, message type, the component of the message's
    3-vector that carries the reading (0 x, 2 z), its unit."""

    prefix: str
    msgtype: str
    axis: int
    unit: str


#: Every deck sensor kind of a scenario (``sensors[i].kind``) on the wire and in bags.
SENSOR_KINDS = {
    'imu': SensorKind(BRIDGE_IMU_PREFIX, IMU_TYPE, 2, 'm/s²'),          # linear_acceleration.z = a + g
    'strain': SensorKind('bridge/strain/', VECTOR3_STAMPED_TYPE, 0, 'm/m'),          # vector.x, tension +
    'displacement': SensorKind('bridge/displacement/', POINT_STAMPED_TYPE, 2, 'm'),  # point.z, up +
}
VEHICLE_POSITION_TOPIC = 'vehicle/position'
VEHICLE_IMU_TOPIC = 'vehicle/imu'
SYNTHETIC_TOPIC = 'synthetic'
SYNTHETIC_KEY = 'vbi_twin.synthetic'      # metadata.yaml custom_data key of a synthetic bag
STORAGES = ('mcap', 'sqlite3')


def normalise_msgtype(msgtype: str) -> str:
    """``sensor_msgs/Imu`` → ``sensor_msgs/msg/Imu``."""
    parts = msgtype.strip('/').split('/')
    if len(parts) == 2:
        return f'{parts[0]}/msg/{parts[1]}'
    return '/'.join(parts)


def absolute_topic(topic: str) -> str:
    """Relative ROS name → absolute (bags store absolute names)."""
    return topic if topic.startswith('/') else '/' + topic


def imu_topic(sensor: str) -> str:
    """Absolute bridge IMU topic of a sensor name (``/bridge/imu/<sensor>``)."""
    return absolute_topic(BRIDGE_IMU_PREFIX + sensor)


def resolve_topic(wanted: str, available: Iterable[str]) -> str:
    """Find ``wanted`` (relative or absolute) among a bag's topics; a namespaced match counts.

    Raises BagError (field: the topic) listing the bag's topics when it is absent or ambiguous.
    """
    names = sorted(available)
    target = absolute_topic(wanted)
    if target in names:
        return target
    matches = [n for n in names if n.endswith(target)]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise BagError(target, f'topic not in bag; the bag has: {", ".join(names) or "(no topics)"}')
    raise BagError(target, f'topic is ambiguous in bag: {", ".join(matches)}')


def find_topic(relative: str, available: Iterable[str]) -> str | None:
    """The first of ``available`` that is ``relative`` under any namespace (``/ns/vehicle/position``), or None."""
    suffix = '/' + relative.strip('/')
    return next((t for t in sorted(available) if t.rstrip('/').endswith(suffix)), None)


def sensor_topic(kind: str, sensor: str) -> str:
    """Absolute topic of a deck sensor of ``kind`` (``/bridge/strain/<sensor>``, ...)."""
    return absolute_topic(SENSOR_KINDS[kind].prefix + sensor)


def sensor_frame(kind: str, sensor: str) -> str:
    """frame_id of a deck sensor's messages: ``imu_<sensor>``, ``strain_<sensor>``, ``displacement_<sensor>``."""
    return f'{kind}_{sensor}'


def bridge_imu_sensors(topics: Iterable[str]) -> dict[str, str]:
    """Sensor name → absolute topic for every ``.../bridge/imu/<name>`` topic."""
    return bridge_sensors(topics, 'imu')


def bridge_sensors(topics: Iterable[str], kind: str) -> dict[str, str]:
    """Sensor name → absolute topic for every ``.../bridge/<kind prefix>/<name>`` topic of ``kind``."""
    found: dict[str, str] = {}
    marker = '/' + SENSOR_KINDS[kind].prefix
    for name in sorted(topics):
        if marker in name:
            sensor = name.rsplit(marker, 1)[1]
            if sensor and '/' not in sensor:
                found[sensor] = name
    return found
