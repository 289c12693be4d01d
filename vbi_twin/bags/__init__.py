"""IMU rosbag2 bags: read/write (sqlite3 + mcap, via ``rosbags``; no rclpy), synthesise, compare, calibrate.

Public API for other modules (the ROS nodes use the first group):

- :func:`iter_raw` — stream ``RawMessage(topic, msgtype, timestamp_ns, data: bytes)``; ``data`` can be
  re-published raw with rclpy ``Publisher.publish(data)``; :func:`iter_replay` adds the wall-clock
  offset of each message for a timed replay (``rate_factor``);
- :class:`BagRecorder` — ``open()``, ``write(topic, msgtype, t_ns, raw_bytes_or_msg)``, ``close()``
  (atomic: the bag appears at its path only when closed); also a context manager;
- :func:`bag_info`, :func:`read_imu`, :func:`iter_imu_blocks`, :func:`read_positions`;
- ``synth``, ``compare``, ``calibrate`` submodules for the commands.
"""

from .io import (
    BRIDGE_IMU_PREFIX,
    IMU_TYPE,
    POINT_STAMPED_TYPE,
    STRING_TYPE,
    SYNTHETIC_TOPIC,
    VEHICLE_IMU_TOPIC,
    VEHICLE_POSITION_TOPIC,
    BagCorruptError,
    BagError,
    BagInfo,
    BagRecorder,
    ImuBlock,
    RawMessage,
    TopicInfo,
    bag_info,
    bridge_imu_sensors,
    decode_imu_batch,
    encode_imu_batch,
    imu_topic,
    iter_imu_blocks,
    iter_raw,
    iter_replay,
    read_imu,
    read_positions,
    resolve_topic,
)

__all__ = [
    'BRIDGE_IMU_PREFIX', 'IMU_TYPE', 'POINT_STAMPED_TYPE', 'STRING_TYPE', 'SYNTHETIC_TOPIC', 'VEHICLE_IMU_TOPIC',
    'VEHICLE_POSITION_TOPIC', 'BagCorruptError', 'BagError', 'BagInfo', 'BagRecorder', 'ImuBlock', 'RawMessage',
    'TopicInfo', 'bag_info', 'bridge_imu_sensors', 'decode_imu_batch', 'encode_imu_batch', 'imu_topic',
    'iter_imu_blocks', 'iter_raw', 'iter_replay', 'read_imu', 'read_positions', 'resolve_topic',
]
