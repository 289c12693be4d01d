"""IMU rosbag2 bags: read/write (sqlite3 + mcap, via ``rosbags``; no rclpy), synthesise, compare, calibrate.

One module per role, as in ``rosbags.rosbag2``:

- :mod:`.topics` — topic names and message types, topic lookup;
- :mod:`.reader` — :func:`bag_info`, :func:`iter_raw` (``RawMessage(topic, msgtype, timestamp_ns,
  data: bytes)``; ``data`` can be re-published raw with rclpy ``Publisher.publish(data)``),
  :func:`iter_replay` (adds the wall-clock offset of each message for a timed replay, ``rate_factor``),
  :func:`read_imu`, :func:`iter_imu_blocks`, :func:`read_positions`;
- :mod:`.salvage` — the record-by-record parser of damaged storage files;
- :mod:`.cdr` — the CDR codec (Imu vectorised, PointStamped, String);
- :mod:`.recorder` — :class:`BagRecorder`: ``open()``, ``write(topic, msgtype, t_ns, raw_bytes_or_msg)``,
  ``close()`` (atomic: the bag appears at its path only when closed); also a context manager;
- :mod:`.errors` — :class:`BagError`, :class:`BagCorruptError`, :class:`BagQualityError`;
- ``quality``, ``synth``, ``compare``, ``calibrate`` submodules for the commands.

The package-level names are imported from their submodule on first use, so that importing one light
submodule (``vbi_twin.bags.topics``, the command registration) does not load ``rosbags``.
"""

from vbi_twin.lazy_names import lazy_package

_SUBMODULE_NAMES = {   # the package-level names by submodule, imported on first use (PEP 562)
    'cdr': ('TYPESTORE', 'ImuBlock', 'PositionSample', 'SensorBlock', 'decode_imu_batch', 'decode_imu_rows',
            'decode_point_stamped', 'decode_sensor_batch', 'decode_string', 'decode_xyz_batch', 'encode_imu_batch',
            'encode_point_stamped', 'encode_string', 'encode_xyz_batch'),
    'errors': ('BagCorruptError', 'BagError', 'BagQualityError'),
    'reader': ('BagInfo', 'PositionSeries', 'RawMessage', 'TopicInfo', 'bag_info', 'iter_imu_blocks', 'iter_raw',
               'iter_replay', 'iter_sensor_blocks', 'read_imu', 'read_positions', 'read_sensor', 'storage_file_of'),
    'recorder': ('BagRecorder', 'rclpy_msgtype'),
    'salvage': ('verify_storage',),
    'topics': ('BRIDGE_IMU_PREFIX', 'IMU_TYPE', 'POINT_STAMPED_TYPE', 'SENSOR_KINDS', 'STORAGES', 'STRING_TYPE',
               'SYNTHETIC_KEY', 'SYNTHETIC_TOPIC', 'VECTOR3_STAMPED_TYPE', 'VEHICLE_IMU_TOPIC',
               'VEHICLE_POSITION_TOPIC', 'SensorKind', 'absolute_topic', 'bridge_imu_sensors', 'bridge_sensors',
               'find_topic', 'imu_topic', 'normalise_msgtype', 'resolve_topic', 'sensor_frame', 'sensor_topic'),
}
__all__, __getattr__, __dir__ = lazy_package(__name__, _SUBMODULE_NAMES)
