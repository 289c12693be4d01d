"""CDR codec of the bag messages: ``sensor_msgs/Imu`` vectorised (fixed layout for a given frame_id),
``PointStamped``, ``Temperature`` and ``String`` through the ``rosbags`` ROS 2 Jazzy type store.

A payload that is not a valid CDR message of its type raises :class:`BagError` naming the topic
(``topic=``) and the message's log time, never a serialiser's internal error.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np
from rosbags.typesys import Stores, get_typestore

from .errors import BagError
from .imu_wire import ANG_VEL, IMU_DOUBLES, LIN_ACC, imu_layout
from .topics import IMU_TYPE, POINT_STAMPED_TYPE, SENSOR_KINDS, STRING_TYPE, TEMPERATURE_TYPE, VECTOR3_STAMPED_TYPE

__all__ = [
    'ImuBlock', 'PositionSample', 'SensorBlock', 'TYPESTORE', 'decode_imu_batch', 'decode_imu_rows',
    'decode_point_stamped', 'decode_sensor_batch', 'decode_string', 'decode_temperature', 'decode_xyz_batch',
    'encode_imu_batch', 'encode_imu_rows', 'encode_point_stamped', 'encode_string', 'encode_temperature',
    'encode_xyz_batch',
]

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

_CDR_LE = b'\x00\x01\x00\x00'



class ImuBlock(NamedTuple):
    """Decoded Imu messages: header stamps (ns), log times (ns), linear acceleration (n, 3) m/s²."""

    stamp_ns: np.ndarray
    log_ns: np.ndarray
    linear_acceleration: np.ndarray

    @staticmethod
    def empty() -> ImuBlock:
        """A block of no messages."""
        return ImuBlock(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))


class PositionSample(NamedTuple):
    """A decoded PointStamped: header stamp (ns) and point (m)."""

    stamp_ns: int
    x: float
    y: float
    z: float


def _deserialize(data: bytes, msgtype: str, topic: str, log_ns: int | None) -> Any:
    """rosbags' deserialiser, its failures turned into a BagError naming the topic."""
    try:
        return TYPESTORE.deserialize_cdr(data, msgtype)
    except Exception as err:  # noqa: BLE001 - any serialiser failure means an invalid payload
        when = f' at log time {log_ns} ns' if log_ns is not None else ''
        detail = ' '.join(str(err).split()) or type(err).__name__
        raise BagError(topic, f'message{when} is not a valid {msgtype} ({len(data)} bytes of CDR: {detail}); is '
                              'the topic recorded with another type?') from None


_XYZ_TYPES = (VECTOR3_STAMPED_TYPE, POINT_STAMPED_TYPE)    # Header + (x, y, z): one CDR layout


def encode_xyz_batch(stamps_ns: np.ndarray, xyz: np.ndarray, frame_id: str) -> list[bytes]:
    """Serialise geometry_msgs/Vector3Stamped or PointStamped messages (the same CDR, little endian),
    vectorised: stamps_ns (n,) int ns, xyz (n, 3)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    xyz = np.asarray(xyz, dtype=np.float64)
    n = stamps.shape[0]
    if xyz.shape != (n, 3):
        raise ValueError(f'xyz must have shape ({n}, 3), got {xyz.shape}')
    name = frame_id.encode()
    start, size = imu_layout(len(name), 3)
    template = bytearray(size)
    template[0:4] = _CDR_LE
    struct.pack_into('<I', template, 12, len(name) + 1)
    template[16:16 + len(name)] = name
    buf = np.tile(np.frombuffer(bytes(template), dtype=np.uint8), (n, 1))
    sec, nsec = np.divmod(stamps, 1_000_000_000)
    buf[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
    buf[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
    buf[:, start:size] = xyz.astype('<f8').view(np.uint8).reshape(n, 24)
    return [row.tobytes() for row in buf]


def decode_xyz_batch(datas: list[bytes], log_ns: Iterable[int], msgtype: str, topic: str = '') -> ImuBlock:
    """Decode Vector3Stamped / PointStamped messages: an :class:`ImuBlock` whose third field holds the
    (n, 3) vector / point (at fixed offsets when the payloads share one layout, else one by one).
    BagError (field ``topic``) for a payload that is not a message of ``msgtype``."""
    n = len(datas)
    log = np.fromiter(log_ns, dtype=np.int64, count=n)
    if n == 0:
        return ImuBlock.empty()
    if all(len(d) == len(datas[0]) for d in datas):
        rows = np.frombuffer(b''.join(datas), dtype=np.uint8).reshape(n, len(datas[0]))
        if (rows.shape[1] >= 16 and np.all(rows[:, :4] == np.frombuffer(_CDR_LE, np.uint8))
                and np.all(rows[:, 12:16] == rows[0, 12:16])):
            strlen = int(rows[0, 12:16].view('<u4')[0])
            start, end = imu_layout(max(strlen - 1, 0), 3)
            if strlen >= 1 and end == rows.shape[1]:
                sec = np.ascontiguousarray(rows[:, 4:8]).view('<i4')[:, 0].astype(np.int64)
                nsec = np.ascontiguousarray(rows[:, 8:12]).view('<u4')[:, 0].astype(np.int64)
                xyz = np.ascontiguousarray(rows[:, start:end]).view('<f8').astype(np.float64)
                return ImuBlock(sec * 1_000_000_000 + nsec, log, xyz)
    stamps = np.empty(n, np.int64)
    xyz = np.empty((n, 3))
    for i, data in enumerate(datas):
        msg = _deserialize(data, msgtype, topic, int(log[i]))
        stamps[i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        v = msg.vector if msgtype == VECTOR3_STAMPED_TYPE else msg.point
        xyz[i] = (v.x, v.y, v.z)
    return ImuBlock(stamps, log, xyz)


class SensorBlock(NamedTuple):
    """Decoded messages of one deck sensor: header stamps (ns), log times (ns), the reading (n,) in the unit of
    its kind (Imu linear_acceleration.z m/s² with g; Vector3Stamped vector.x m/m; PointStamped point.z m),
    and what the quality gate checks: every axis a command reads (an Imu's linear_acceleration (n, 3):
    gravity detection reads x and y too; a gauge's reading)."""

    stamp_ns: np.ndarray
    log_ns: np.ndarray
    value: np.ndarray
    checked: np.ndarray


def decode_sensor_batch(datas: list[bytes] | np.ndarray, log_ns: Iterable[int], kind: str, topic: str = ''
                        ) -> SensorBlock:
    """Decode the messages of a deck sensor of ``kind`` (``topics.SENSOR_KINDS``) into its reading."""
    spec = SENSOR_KINDS[kind]
    if spec.msgtype == IMU_TYPE:
        block = decode_imu_batch(datas, log_ns, topic)
    else:
        if isinstance(datas, np.ndarray):
            datas = [row.tobytes() for row in datas]
        block = decode_xyz_batch(datas, log_ns, spec.msgtype, topic)
    value = block.linear_acceleration[:, spec.axis].copy()
    return SensorBlock(block.stamp_ns, block.log_ns, value, block.linear_acceleration if kind == 'imu' else value)


def encode_imu_batch(stamps_ns: np.ndarray, linear_acceleration: np.ndarray, frame_id: str,
                     angular_velocity: np.ndarray | None = None) -> list[bytes]:
    """Serialise sensor_msgs/Imu messages (CDR, little endian), vectorised: one ``bytes`` per message
    (the rows of :func:`encode_imu_rows`)."""
    return [row.tobytes() for row in encode_imu_rows(stamps_ns, linear_acceleration, frame_id, angular_velocity)]


def encode_imu_rows(stamps_ns: np.ndarray, linear_acceleration: np.ndarray, frame_id: str,
                    angular_velocity: np.ndarray | None = None) -> np.ndarray:
    """Serialise sensor_msgs/Imu messages (CDR, little endian), vectorised: (n, size) uint8, one message a
    row (all of one size for one frame_id), as ``BagRecorder.write_rows`` takes them.

    stamps_ns (n,) int ns; linear_acceleration (n, 3) m/s² (REP 145: include +g on z);
    angular_velocity (n, 3) rad/s or None (then covariance[0] = -1 marks it not provided).
    Orientation is never provided (identity quaternion, covariance[0] = -1).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    acc = np.asarray(linear_acceleration, dtype=np.float64)
    n = stamps.shape[0]
    if acc.shape != (n, 3):
        raise ValueError(f'linear_acceleration must have shape ({n}, 3), got {acc.shape}')
    name = frame_id.encode()
    start, size = imu_layout(len(name))
    template = bytearray(size)
    template[0:4] = _CDR_LE
    struct.pack_into('<I', template, 12, len(name) + 1)
    template[16:16 + len(name)] = name
    doubles = np.zeros(IMU_DOUBLES)
    doubles[3] = 1.0                     # orientation w
    doubles[4] = -1.0                    # orientation covariance[0]: not provided
    if angular_velocity is None:
        doubles[16] = -1.0               # angular velocity covariance[0]: not provided
    template[start:size] = doubles.tobytes()
    buf = np.tile(np.frombuffer(bytes(template), dtype=np.uint8), (n, 1))
    sec, nsec = np.divmod(stamps, 1_000_000_000)
    buf[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
    buf[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
    vals = buf[:, start:size].copy().view('<f8')
    vals[:, LIN_ACC] = acc
    if angular_velocity is not None:
        vals[:, ANG_VEL] = np.asarray(angular_velocity, dtype=np.float64)
    buf[:, start:size] = vals.view(np.uint8)
    return buf


def decode_imu_rows(rows: np.ndarray, log_ns: np.ndarray, topic: str = '') -> ImuBlock | None:
    """Decode ``(n, size)`` uint8 Imu CDR payloads at fixed offsets, or None when they do not all share
    the little-endian layout of one frame_id length (every message's header string length is checked)."""
    n, size = rows.shape
    if n == 0 or size < 16:
        return None
    if not (np.all(rows[:, :4] == np.frombuffer(_CDR_LE, np.uint8)) and np.all(rows[:, 12:16] == rows[0, 12:16])):
        return None
    strlen = int(rows[0, 12:16].view('<u4')[0])
    if strlen < 1:
        return None
    start, end = imu_layout(strlen - 1)
    if end != size:
        return None
    sec = np.ascontiguousarray(rows[:, 4:8]).view('<i4')[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view('<u4')[:, 0].astype(np.int64)
    acc = np.ascontiguousarray(rows[:, start + 8 * LIN_ACC.start:start + 8 * LIN_ACC.stop]).view('<f8')
    return ImuBlock(sec * 1_000_000_000 + nsec, np.asarray(log_ns, dtype=np.int64), acc.astype(np.float64))


def decode_imu_batch(datas: list[bytes] | np.ndarray, log_ns: Iterable[int], topic: str = '') -> ImuBlock:
    """Decode Imu CDR messages (a list of payloads, or an ``(n, size)`` uint8 array of equal-size ones):
    at fixed offsets (:func:`decode_imu_rows`) when they share one layout, else message by message with
    the rosbags deserialiser. Raises BagError (field ``topic``) for a payload that is not an Imu message."""
    n = len(datas)
    log = np.fromiter(log_ns, dtype=np.int64, count=n)
    if n == 0:
        return ImuBlock.empty()
    if isinstance(datas, np.ndarray):
        rows = datas
    elif all(len(d) == len(datas[0]) for d in datas):
        rows = np.frombuffer(b''.join(datas), dtype=np.uint8).reshape(n, len(datas[0]))
    else:
        rows = None
    fast = decode_imu_rows(rows, log, topic) if rows is not None else None
    if fast is not None:
        return fast
    stamps = np.empty(n, np.int64)
    acc = np.empty((n, 3))
    for i in range(n):
        data = rows[i].tobytes() if rows is not None else datas[i]
        msg = _deserialize(data, IMU_TYPE, topic, int(log[i]))
        stamps[i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        la = msg.linear_acceleration
        acc[i] = (la.x, la.y, la.z)
    return ImuBlock(stamps, log, acc)


def _time(stamp_ns: int) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return TYPESTORE.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def encode_point_stamped(stamp_ns: int, x: float, y: float = 0.0, z: float = 0.0,
                         frame_id: str = 'bridge') -> bytes:
    """Serialise a geometry_msgs/PointStamped (m)."""
    T = TYPESTORE.types
    msg = T[POINT_STAMPED_TYPE](
        header=T['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=frame_id),
        point=T['geometry_msgs/msg/Point'](x=float(x), y=float(y), z=float(z)))
    return bytes(TYPESTORE.serialize_cdr(msg, POINT_STAMPED_TYPE))


def decode_point_stamped(data: bytes, topic: str = '', log_ns: int | None = None) -> PositionSample:
    """Header stamp (ns) and point (m) of a PointStamped; BagError (field ``topic``) if it is not one."""
    msg = _deserialize(data, POINT_STAMPED_TYPE, topic, log_ns)
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    return PositionSample(stamp, msg.point.x, msg.point.y, msg.point.z)


def encode_string(text: str) -> bytes:
    """Serialise a std_msgs/String."""
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[STRING_TYPE](data=text), STRING_TYPE))


def decode_string(data: bytes, topic: str = '') -> str:
    """Text of a std_msgs/String; BagError (field ``topic``) if it is not one."""
    return str(_deserialize(data, STRING_TYPE, topic, None).data)


def encode_temperature(stamp_ns: int, celsius: float, variance: float = 0.0, frame_id: str = 'deck') -> bytes:
    """Serialise a sensor_msgs/Temperature (°C, variance in °C²; 0: unknown)."""
    T = TYPESTORE.types
    msg = T[TEMPERATURE_TYPE](header=T['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=frame_id),
                              temperature=float(celsius), variance=float(variance))
    return bytes(TYPESTORE.serialize_cdr(msg, TEMPERATURE_TYPE))


def decode_temperature(data: bytes, topic: str = '', log_ns: int | None = None) -> tuple[int, float]:
    """(header stamp ns, °C) of a sensor_msgs/Temperature; BagError (field ``topic``) if it is not one."""
    msg = _deserialize(data, TEMPERATURE_TYPE, topic, log_ns)
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, float(msg.temperature)
