"""Topic names, message types and topic lookup of the IMU bags (no I/O).

Topics (relative names; bags store them absolute, e.g. ``/bridge/imu/midspan``):

- ``bridge/imu/<sensor>``: ``sensor_msgs/msg/Imu``, REP 103/145, linear_acceleration.z = a_z + g (m/s²),
  covariance[0] = -1 for orientation and angular velocity (not provided);
- ``vehicle/position``: ``geometry_msgs/msg/PointStamped``, point.x = vehicle reference position along
  the deck (m);
- ``vehicle/imu``: ``sensor_msgs/msg/Imu`` of the vehicle body;
- ``synthetic``: ``std_msgs/msg/String``, present only in synthetic bags (their label).
"""

from __future__ import annotations

from collections.abc import Iterable

from .errors import BagError

__all__ = [
    'BRIDGE_IMU_PREFIX', 'IMU_TYPE', 'POINT_STAMPED_TYPE', 'STORAGES', 'STRING_TYPE', 'SYNTHETIC_KEY',
    'SYNTHETIC_TOPIC', 'TEMPERATURE_TOPIC', 'TEMPERATURE_TYPE', 'VEHICLE_IMU_TOPIC', 'VEHICLE_POSITION_TOPIC',
    'absolute_topic', 'bridge_imu_sensors',
    'find_topic', 'imu_topic', 'normalise_msgtype', 'resolve_topic',
]

IMU_TYPE = 'sensor_msgs/msg/Imu'
POINT_STAMPED_TYPE = 'geometry_msgs/msg/PointStamped'
STRING_TYPE = 'std_msgs/msg/String'
TEMPERATURE_TYPE = 'sensor_msgs/msg/Temperature'
BRIDGE_IMU_PREFIX = 'bridge/imu/'
VEHICLE_POSITION_TOPIC = 'vehicle/position'
VEHICLE_IMU_TOPIC = 'vehicle/imu'
SYNTHETIC_TOPIC = 'synthetic'
TEMPERATURE_TOPIC = 'bridge/temperature'   # the deck's temperature, °C (track)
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


def bridge_imu_sensors(topics: Iterable[str]) -> dict[str, str]:
    """Sensor name → absolute topic for every ``.../bridge/imu/<name>`` topic."""
    found: dict[str, str] = {}
    marker = '/' + BRIDGE_IMU_PREFIX
    for name in sorted(topics):
        if marker in name:
            sensor = name.rsplit(marker, 1)[1]
            if sensor and '/' not in sensor:
                found[sensor] = name
    return found
