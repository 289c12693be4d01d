"""The wire layout of sensor_msgs/Imu in plain CDR (XCDR1), the one both Imu codecs use: the vectorised batch
codec of bags (:mod:`vbi_twin.bags.cdr`) and the node's reader of one received message
(``vbi_twin.ros.conversions.read_imu``). No rosbags, no rclpy: importing it costs nothing.

A 4-byte encapsulation, the Header (stamp sec int32, nanosec uint32, frame_id: uint32 length with its NUL,
the bytes), then 37 float64 aligned to 8 bytes from the payload's start: orientation (4), its covariance (9),
angular_velocity (3), its covariance (9), linear_acceleration (3), its covariance (9).
"""

from __future__ import annotations

__all__ = ['ANG_VEL', 'IMU_ACCEL_Z', 'IMU_ACCEL_Z_VAR', 'IMU_DOUBLES', 'LIN_ACC', 'imu_layout']

IMU_DOUBLES = 37
ANG_VEL = slice(13, 16)                 # angular_velocity x, y, z within the 37 doubles
LIN_ACC = slice(25, 28)                 # linear_acceleration x, y, z
IMU_ACCEL_Z = LIN_ACC.stop - 1          # linear_acceleration.z
IMU_ACCEL_Z_VAR = IMU_DOUBLES - 1        # linear_acceleration_covariance[8]


def imu_layout(frame_id_len: int, doubles: int = IMU_DOUBLES) -> tuple[int, int]:
    """(offset of the doubles, total size) of a plain-CDR message (either byte order) of a Header whose
    frame_id has ``frame_id_len`` bytes (NUL not counted) followed by ``doubles`` float64 (Imu: 37;
    Vector3Stamped and PointStamped: 3)."""
    pos = 16 + frame_id_len + 1                 # header(4) sec(4) nsec(4) strlen(4) chars + NUL
    start = 4 + -(-(pos - 4) // 8) * 8          # 8-byte alignment relative to the CDR payload
    return start, start + 8 * doubles
