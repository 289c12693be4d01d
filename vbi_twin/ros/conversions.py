"""Messages ⇄ numpy for the twin's topics, with the validation every received message goes through.

Nothing here computes physics: it only packs arrays into common_interfaces messages and unpacks and
checks them. Time is integer nanoseconds: step ``k`` is stamped ``k·dt`` exactly (``StepClock``).

Rejections raise :class:`RejectedMessageError` whose ``reason`` is one of :data:`REJECT_REASONS`; the nodes
count them per reason in their diagnostics and leave their state untouched.
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState, PointCloud2, PointField

from vbi_twin.bags.imu_wire import IMU_ACCEL_Z, IMU_ACCEL_Z_VAR, imu_layout
from vbi_twin.model.block_exchange import BlockPrediction
from vbi_twin.signals.quality import MAX_ABS_ACCELERATION_M_S2

_STAMP_LE, _STAMP_BE = struct.Struct('<iI'), struct.Struct('>iI')   # builtin_interfaces/Time in CDR: sec, nanosec
REJECT_REASONS = ('non_finite', 'wheel_count', 'names', 'stale_stamp', 'future_stamp', 'bad_stamp',
                  'layout', 'out_of_range')


class OtherSessionError(Exception):
    """A lock-step message of another twin session: ignored and counted, never taken (not a rejection)."""

    def __init__(self, session: str) -> None:
        super().__init__(f'message of session {session!r}')
        self.session = session


class RejectedMessageError(ValueError):
    """A received message failed validation; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f'{reason}: {message}')
        self.reason = reason


# --- time ------------------------------------------------------------------------------------------

def time_from_ns(ns: int) -> Time:
    """builtin_interfaces/Time from integer nanoseconds (ns ≥ 0)."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def ns_from_time(stamp: Time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header_stamp_ns(data: bytes) -> int:
    """``header.stamp`` (integer ns) of a serialised message whose first field is a std_msgs/Header, read
    from the bytes. CDR: a 4-byte encapsulation header (byte 1: 0 big endian, 1 little endian), then the
    Header, whose first field is the builtin_interfaces/Time ``{int32 sec, uint32 nanosec}``.
    RejectedMessageError (``layout``) if too short or the nanoseconds are out of range."""
    if len(data) < 12:
        raise RejectedMessageError('layout', f'{len(data)} bytes is too short for a stamped message')
    sec, nanosec = (_STAMP_LE if data[1] & 1 else _STAMP_BE).unpack_from(data, 4)
    if nanosec >= 1_000_000_000:
        raise RejectedMessageError('layout', f'nanosec {nanosec} out of range')
    return sec * 1_000_000_000 + nanosec


def deserialize_received(data: bytes, msg_type):
    """The message of received raw bytes; RejectedMessageError (``layout``) if they do not deserialise as
    ``msg_type`` (truncated, corrupt): a raw subscription gets what a typed one drops without a word."""
    from rclpy.serialization import deserialize_message

    try:
        return deserialize_message(data, msg_type)
    except RuntimeError as exc:
        raise RejectedMessageError('layout', f'{len(data)} bytes do not deserialise as {msg_type.__name__}: '
                                             f'{str(exc).splitlines()[0][:120]}') from None


@dataclass(frozen=True)
class StepClock:
    """Time of the twin's steps: step k ⇄ stamp ``epoch_ns + round(k·dt·1e9)`` integer nanoseconds.

    The lock-step runs on epoch 0 (simulation time from the crossing start); the outputs of a live twin
    on ROS time have the crossing's start instant as epoch. For a dt that is a whole number of
    nanoseconds the offset is exactly ``k·dt``; otherwise it is the nearest nanosecond and the step is
    recovered exactly from the stamp (dt ≥ 1 µs).
    """

    dt: float
    epoch_ns: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt >= 1e-6):
            raise ValueError(f'dt: must be a finite time step >= 1e-6 s, got {self.dt!r}')

    def ns(self, step: int) -> int:
        """Stamp of step ``step`` in integer nanoseconds."""
        return self.epoch_ns + round(step * self.dt * 1e9)

    def stamp(self, step: int) -> Time:
        """builtin_interfaces/Time of step ``step``."""
        return time_from_ns(self.ns(step))

    def seconds(self, step: int) -> float:
        """Simulation time of step ``step``, s."""
        return step * self.dt

    def step_of(self, stamp: Time) -> int:
        """Step index of a stamp; rejects a stamp between steps (reason ``bad_stamp``)."""
        return self.step_of_ns(ns_from_time(stamp))

    def step_of_ns(self, ns: int) -> int:
        """Step index of a stamp in integer nanoseconds (``bad_stamp`` between steps)."""
        step = round((ns - self.epoch_ns) / (self.dt * 1e9))
        if self.ns(step) != ns:
            raise RejectedMessageError('bad_stamp', f'stamp {ns} ns is not a step of dt = {self.dt!r} s')
        return int(step)

    def expect_step(self, stamp: Time | int, expected: int) -> int:
        """Step of ``stamp`` (Time or ns), which must be ``expected`` (``stale_stamp``/``future_stamp``)."""
        step = self.step_of_ns(stamp) if isinstance(stamp, int) else self.step_of(stamp)
        if step < expected:
            raise RejectedMessageError('stale_stamp', f'step {step} is in the past (expected step {expected})')
        if step > expected:
            raise RejectedMessageError('future_stamp', f'step {step} is ahead of the lock-step (expected {expected})')
        return step


def clock_msg(stamp: Time) -> Clock:
    """rosgraph_msgs/Clock at ``stamp``."""
    return Clock(clock=stamp)





# --- JointState ------------------------------------------------------------------------------------

def f64_array(values: np.ndarray) -> array.array:
    """float64 values as the ``array.array('d')`` rclpy stores for ``float64[]`` fields (fast assignment)."""
    return array.array('d', np.ascontiguousarray(values, dtype=np.float64).tobytes())


def set_stamp(header, ns: int) -> None:
    """Set ``header.stamp`` in place from integer nanoseconds."""
    header.stamp.sec, header.stamp.nanosec = divmod(int(ns), 1_000_000_000)


class JointStateTemplate:
    """A reusable JointState with fixed names and frame: the hot path fills arrays and stamp only."""

    def __init__(self, names: Sequence[str], frame_id: str = '') -> None:
        self.msg = JointState()
        self.msg.name = list(names)
        self.msg.header.frame_id = frame_id

    def fill(self, ns: int, position: np.ndarray | None = None, velocity: np.ndarray | None = None,
             effort: np.ndarray | None = None) -> JointState:
        """The message stamped ``ns`` (integer nanoseconds) with the given arrays (others left empty)."""
        msg = self.msg
        set_stamp(msg.header, ns)
        msg.position = f64_array(position) if position is not None else array.array('d')
        msg.velocity = f64_array(velocity) if velocity is not None else array.array('d')
        msg.effort = f64_array(effort) if effort is not None else array.array('d')
        return msg


def joint_state(stamp: Time, names: Sequence[str], position: np.ndarray | None = None,
                velocity: np.ndarray | None = None, effort: np.ndarray | None = None,
                frame_id: str = '') -> JointState:
    """A JointState; arrays are float64 and either empty or one value per name."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.name = list(names)
    if position is not None:
        msg.position = f64_array(position)
    if velocity is not None:
        msg.velocity = f64_array(velocity)
    if effort is not None:
        msg.effort = f64_array(effort)
    return msg


#: ``bridge/crossing_start`` names: position = [event index (−1: the run is over), 1 if more crossings follow]
CROSSING_START_NAMES = ('event', 'more')


def read_crossing_start(msg: JointState) -> tuple[int, bool]:
    """Event index (−1: the run is over, every load committed) and whether more crossings follow, of a
    ``bridge/crossing_start`` message; RejectedMessageError as :func:`read_joint_state`."""
    event, more = read_joint_state(msg, CROSSING_START_NAMES, ('position',))[0]
    return int(event), bool(more)


def read_joint_state(msg: JointState, names: Sequence[str], fields: Sequence[str]
                     ) -> tuple[np.ndarray, ...]:
    """The requested arrays of a JointState, checked against the expected names and for finiteness.

    Raises RejectedMessageError: ``wheel_count`` (wrong number of names or values), ``names`` (same count,
    other names) or ``non_finite`` (NaN or inf in a requested field).
    """
    if len(msg.name) != len(names):
        raise RejectedMessageError('wheel_count', f'{len(msg.name)} names, expected {len(names)}')
    if msg.name != names and list(msg.name) != list(names):
        raise RejectedMessageError('names', f'names {list(msg.name)} differ from {list(names)}')
    out = []
    for field in fields:
        raw = getattr(msg, field)
        arr = np.frombuffer(raw, dtype=np.float64) if len(raw) else np.zeros(0)
        if arr.size != len(names):
            raise RejectedMessageError('wheel_count', f'{field} has {arr.size} values, expected {len(names)}')
        if not np.all(np.isfinite(arr)):
            raise RejectedMessageError('non_finite', f'{field} contains NaN or inf')
        out.append(arr.copy())
    return tuple(out)


# --- PointCloud2 with float64 columns -------------------------------------------------------------

def cloud_fields(columns: Sequence[str]) -> list[PointField]:
    """PointField list for float64 columns, packed in order."""
    return [PointField(name=name, offset=8 * i, datatype=PointField.FLOAT64, count=1)
            for i, name in enumerate(columns)]


def cloud_msg(stamp: Time, frame_id: str, fields: list[PointField], data: np.ndarray) -> PointCloud2:
    """An unordered PointCloud2 (height 1) from a (n_points, n_fields) float64 array."""
    data = np.ascontiguousarray(data, dtype='<f8')
    msg = PointCloud2()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = data.shape[0]
    msg.fields = fields
    msg.is_bigendian = False
    msg.point_step = 8 * len(fields)
    msg.row_step = msg.point_step * msg.width
    msg.data = data.tobytes()
    msg.is_dense = True
    return msg


def read_cloud(msg: PointCloud2, columns: Sequence[str], n_points: int | None = None) -> np.ndarray:
    """(n_points, len(columns)) float64 array of a cloud made by :func:`cloud_msg`; checked."""
    names = [f.name for f in msg.fields]
    if names != list(columns) or any(f.datatype != PointField.FLOAT64 for f in msg.fields) \
            or msg.point_step != 8 * len(columns) or msg.is_bigendian:
        raise RejectedMessageError('layout', f'fields {names}, expected float64 {list(columns)}')
    if n_points is not None and msg.width * msg.height != n_points:
        raise RejectedMessageError('wheel_count', f'{msg.width * msg.height} points, expected {n_points}')
    raw = bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray)) else msg.data
    if len(raw) != msg.point_step * msg.width * msg.height:
        raise RejectedMessageError('layout', f'{len(raw)} data bytes for {msg.width * msg.height} points')
    arr = np.frombuffer(raw, dtype='<f8').reshape(-1, len(columns)).astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise RejectedMessageError('non_finite', 'point data contains NaN or inf')
    return arr


def _align(offset: int, n: int) -> int:
    return (offset + n - 1) // n * n


class _FixedCdr:
    """A little-endian XCDR1 payload of fixed layout, built field by field, remembering which bytes another
    message of the layout must share: what is ``put`` (strings, counts, constants) and the encapsulation, not
    the padding (the rmw leaves it uninitialised) nor what ``skip`` reserves (stamps, values, data)."""

    ENCAPSULATION = b'\x00\x01\x00\x00'                 # CDR little endian

    def __init__(self) -> None:
        self.body = bytearray()
        self._meaningful: list[tuple[int, int]] = []       # payload byte ranges that must match

    def pad(self, n: int) -> None:
        self.body.extend(b'\0' * (_align(len(self.body), n) - len(self.body)))

    def put(self, raw: bytes) -> None:
        self._meaningful.append((len(self.body), len(self.body) + len(raw)))
        self.body.extend(raw)

    def string(self, text: str) -> None:
        raw = text.encode() + b'\0'
        self.pad(4)
        self.put(struct.pack('<I', len(raw)) + raw)

    def skip(self, n: int) -> int:
        """Reserve ``n`` zero bytes that are not matched; their payload offset."""
        at = len(self.body)
        self.body.extend(b'\0' * n)
        return at

    @property
    def template(self) -> bytes:
        """The serialised message: encapsulation and payload (reserved bytes zero)."""
        return self.ENCAPSULATION + bytes(self.body)

    def matcher(self) -> tuple[np.ndarray, np.ndarray]:
        """(message byte offsets, their bytes) that a message of this layout has: ``data[index] == expected``."""
        index = np.concatenate([np.arange(4)] + [np.arange(a + 4, b + 4) for a, b in self._meaningful])
        return index, np.frombuffer(self.template, dtype=np.uint8)[index].copy()


class CloudReader:
    """Reads the float64 clouds of :func:`cloud_msg`'s layout of one twin session (``header.frame_id``) off their
    CDR bytes (little endian).

    Such a cloud's bytes are fixed but for the stamp, the width, the row step and the data (XCDR1: stamp,
    frame_id, height, width, the PointFields, is_bigendian, point_step, row_step, data, is_dense), so they are
    matched against the layout (padding ignored: the rmw leaves it uninitialised) and the rows taken with one
    ``frombuffer``, without deserialising the message and its PointField list (86 µs for a 25-column state
    batch on a 2-core machine). Other bytes are deserialised: another session's raise OtherSessionError, and
    the rest are checked by :func:`read_cloud`, so their rejections keep their reasons. An empty session
    accepts any frame (always deserialised).
    """

    def __init__(self, session: str, columns: Sequence[str]) -> None:
        self.session, self.columns = str(session), list(columns)
        cdr = _FixedCdr()
        cdr.skip(8)                                               # the stamp
        cdr.string(self.session)
        cdr.pad(4)
        cdr.put(struct.pack('<I', 1))                             # height
        self._width_at = 4 + cdr.skip(4)
        cdr.put(struct.pack('<I', len(self.columns)))
        for i, name in enumerate(self.columns):
            cdr.string(name)
            cdr.pad(4)
            cdr.put(struct.pack('<IB', 8 * i, PointField.FLOAT64))
            cdr.pad(4)
            cdr.put(struct.pack('<I', 1))
        cdr.put(b'\0')                                            # is_bigendian: false
        cdr.pad(4)
        self._point_step = 8 * len(self.columns)
        cdr.put(struct.pack('<I', self._point_step))
        self._row_step_at = len(cdr.template)                     # row_step, then the data's length
        self._data_at = self._row_step_at + 8
        self._index, self._expected = cdr.matcher()

    def fixed_layout_rows(self, data: bytes) -> np.ndarray | None:
        """The rows of bytes in this reader's layout (a read-only view), or None for any other bytes."""
        if len(data) <= self._data_at:
            return None
        if not np.array_equal(np.frombuffer(data, dtype=np.uint8, count=self._row_step_at)[self._index],
                              self._expected):
            return None
        (width,) = struct.unpack_from('<I', data, self._width_at)
        row_step, size = struct.unpack_from('<II', data, self._row_step_at)
        end = self._data_at + size
        if not (row_step == size == width * self._point_step and len(data) > end and data[end] == 1):
            return None
        return np.frombuffer(data, dtype='<f8', count=width * len(self.columns),
                             offset=self._data_at).reshape(width, len(self.columns))

    def read(self, data: bytes) -> tuple[int, np.ndarray]:
        """(stamp ns, rows (n_points, n_columns) float64) of a serialised cloud of this session;
        OtherSessionError, or RejectedMessageError (``layout``, ``non_finite``) as :func:`read_cloud`."""
        rows = self.fixed_layout_rows(data) if self.session else None
        if rows is None:
            msg = deserialize_received(data, PointCloud2)
            if self.session and msg.header.frame_id != self.session:
                raise OtherSessionError(msg.header.frame_id)
            return ns_from_time(msg.header.stamp), read_cloud(msg, self.columns)
        rows = rows.astype(np.float64)
        if not np.isfinite(rows).all():
            raise RejectedMessageError('non_finite', 'point data contains NaN or inf')
        return header_stamp_ns(data), rows


class CloudEncoder:
    """Raw PointCloud2s of float64 columns (:func:`cloud_msg`'s layout) in one frame: serialised once per
    point count (``PatchedMessage``), then only the stamp and the data are written per message."""

    def __init__(self, frame_id: str, fields: list[PointField]) -> None:
        self.frame_id, self.fields = frame_id, fields
        self._by_points: dict[int, PatchedMessage] = {}

    def encode(self, ns: int, data: np.ndarray) -> bytes:
        """The serialised cloud of ``data`` (n_points, n_fields), stamped ``ns`` (integer ns)."""
        data = np.ascontiguousarray(data, dtype='<f8')
        raw = self._by_points.get(data.shape[0])
        if raw is None:
            raw = self._by_points[data.shape[0]] = PatchedMessage(
                cloud_msg(Time(), self.frame_id, self.fields, np.zeros(data.shape)), data_path='data')
        return raw.encode(ns, data=data)


# --- sensors ---------------------------------------------------------------------------------------

def imu_msg(stamp: Time, frame_id: str, accel_z: float, gravity: float) -> Imu:
    """Virtual IMU per REP 145: linear_acceleration.z = a_z + g (+g at rest), x = y = 0.

    Orientation and angular velocity are not provided (covariance[0] = -1); the linear acceleration
    covariance is all zero (unknown).
    """
    msg = Imu()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.orientation_covariance[0] = -1.0
    msg.angular_velocity_covariance[0] = -1.0
    msg.linear_acceleration.z = float(accel_z) + float(gravity)
    return msg


class PatchedMessage:
    """A message serialised once and republished with a new stamp, new float64 values and new bytes in place.

    For messages of fixed layout (strings and arrays keep their lengths): the byte offsets of the stamp
    (``stamp_path``, a builtin_interfaces/Time), of each float64 field in ``fields`` (dotted paths, e.g.
    ``'linear_acceleration.z'``) and of the content of the ``uint8[]`` field ``data_path`` (e.g. a
    PointCloud2's ``'data'``, of the length it has in ``msg``) are found once by serialising distinct
    sentinel values; :meth:`encode` writes into the buffer and returns a copy, which the publisher sends
    raw. Same bytes as serialising the message with those values (``test_ros_conversions``), without a
    Python message object per publish.
    """

    def __init__(self, msg, fields: Sequence[str] = (), stamp_path: str = 'header.stamp',
                 data_path: str | None = None) -> None:
        import struct

        from rclpy.serialization import serialize_message

        def locate(setter, sentinel: bytes) -> int:
            setter(True)
            data = serialize_message(msg)
            setter(False)
            at = data.find(sentinel)
            if at < 0 or data.find(sentinel, at + 1) >= 0:
                raise ValueError(f'{type(msg).__name__}: cannot locate a field in the serialised bytes')
            return at

        def attr(path: str):
            *parents, leaf = path.split('.')
            obj = msg
            for name in parents:
                obj = getattr(obj, name)
            return obj, leaf

        stamp_obj, stamp_leaf = attr(stamp_path)
        stamp = getattr(stamp_obj, stamp_leaf)
        saved = (stamp.sec, stamp.nanosec)

        def set_stamp_sentinel(on: bool) -> None:
            stamp.sec, stamp.nanosec = (0x5EAD1E57, 0x1E57AB1E) if on else saved

        self._stamp_at = locate(set_stamp_sentinel, struct.pack('<iI', 0x5EAD1E57, 0x1E57AB1E))
        self._offsets = []
        for i, path in enumerate(fields):
            obj, leaf = attr(path)
            old = getattr(obj, leaf)
            sentinel = -1.2345678901234567e-301 * (i + 1)

            def set_value(on: bool, obj=obj, leaf=leaf, old=old, sentinel=sentinel) -> None:
                setattr(obj, leaf, sentinel if on else old)

            self._offsets.append(locate(set_value, struct.pack('<d', sentinel)))
        self._data = slice(0, 0)
        if data_path is not None:
            obj, leaf = attr(data_path)
            old = bytes(getattr(obj, leaf))
            if len(old) < 16:
                raise ValueError(f'{type(msg).__name__}.{data_path}: at least 16 bytes to patch, got {len(old)}')
            sentinel = (np.arange(len(old)) * 2654435761 % 251 + 3).astype(np.uint8).tobytes()

            def set_data(on: bool) -> None:
                setattr(obj, leaf, sentinel if on else old)

            at = locate(set_data, sentinel)
            self._data = slice(at, at + len(old))
        self.buffer = bytearray(serialize_message(msg))
        self._time = struct.Struct('<iI')
        self._f64 = struct.Struct('<d')

    def encode(self, ns: int, *values: float, data: bytes | np.ndarray | None = None) -> bytes:
        """The serialised message stamped ``ns`` (integer ns) with ``values`` for the fields, in order, and
        ``data`` (bytes, or an array whose bytes are taken, of the data field's length) for the data field."""
        self._time.pack_into(self.buffer, self._stamp_at, *divmod(int(ns), 1_000_000_000))
        for offset, value in zip(self._offsets, values, strict=True):
            self._f64.pack_into(self.buffer, offset, float(value))
        if data is not None:
            raw = memoryview(data).cast('B') if isinstance(data, np.ndarray) else data
            if len(raw) != self._data.stop - self._data.start:
                raise ValueError(f'data: {len(raw)} bytes for a field of {self._data.stop - self._data.start}')
            self.buffer[self._data] = raw
        return bytes(self.buffer)


def virtual_imu(frame_id: str, gravity: float, rates: bool = False) -> PatchedMessage:
    """Raw REP-145 virtual IMU (see :func:`imu_msg`): encode(ns, a_z + g[, roll rate, -pitch rate])."""
    msg = imu_msg(Time(), frame_id, 0.0, gravity)
    if rates:
        msg.angular_velocity_covariance[0] = 0.0
    fields = ['linear_acceleration.z'] + (['angular_velocity.x', 'angular_velocity.y'] if rates else [])
    return PatchedMessage(msg, fields)


def virtual_gauge(kind: str, frame_id: str) -> PatchedMessage:
    """Raw virtual strain gauge (geometry_msgs/Vector3Stamped: encode(ns, strain m/m) into vector.x, tension +)
    or displacement sensor (geometry_msgs/PointStamped: encode(ns, w m) into point.z, up +)."""
    from geometry_msgs.msg import PointStamped, Vector3Stamped

    msg = Vector3Stamped() if kind == 'strain' else PointStamped()
    msg.header.frame_id = frame_id
    return PatchedMessage(msg, ['vector.x' if kind == 'strain' else 'point.z'])


@dataclass(frozen=True)
class ImuSample:
    """What the twin reads of an external sensor_msgs/Imu: stamp (ns), frame, ``linear_acceleration.z``
    (m/s², gravity included as published) and its variance ``linear_acceleration_covariance[8]`` (m²/s⁴;
    0 or negative: unknown)."""

    stamp_ns: int
    frame_id: str
    accel_z: float
    accel_z_var: float

    def vertical_acceleration(self, gravity: float) -> float:
        """a_z (m/s², z up, gravity removed, REP 145); RejectedMessageError on NaN or inf (``non_finite``) and
        beyond the quality gate's ±1e4 m/s² (``out_of_range``: a corrupted sample, as in the bag commands)."""
        value = self.accel_z - float(gravity)
        if not math.isfinite(value):
            raise RejectedMessageError('non_finite', 'linear_acceleration.z is NaN or inf')
        if abs(self.accel_z) > MAX_ABS_ACCELERATION_M_S2:
            raise RejectedMessageError('out_of_range', f'linear_acceleration.z = {self.accel_z:g} m/s² is beyond '
                                                       f'±{MAX_ABS_ACCELERATION_M_S2:g} m/s² (not a reading)')
        return value


_U32_LE, _U32_BE = struct.Struct('<I'), struct.Struct('>I')
_F64_LE, _F64_BE = struct.Struct('<d'), struct.Struct('>d')


def read_imu(data: bytes) -> ImuSample:
    """The :class:`ImuSample` of a serialised sensor_msgs/Imu, read off the bytes without building the message,
    so that a malformed one is rejected and counted by the node (a typed rclpy subscription drops it without a
    word). Plain CDR (XCDR1) of either byte order: a 4-byte encapsulation, the stamp, the frame_id (uint32
    length with its NUL, the bytes), then the float64 fields aligned to 8 bytes from the payload's start.
    Another encapsulation is deserialised. RejectedMessageError (``layout``) if the size disagrees."""
    if data[:1] != b'\x00' or data[1:2] not in (b'\x00', b'\x01'):
        msg = deserialize_received(data, Imu)
        return ImuSample(ns_from_time(msg.header.stamp), msg.header.frame_id, float(msg.linear_acceleration.z),
                         float(msg.linear_acceleration_covariance[8]))
    stamp_ns = header_stamp_ns(data)
    little = data[1] == 1
    if len(data) < 16:
        raise RejectedMessageError('layout', f'{len(data)} bytes is too short for a sensor_msgs/Imu')
    (n,) = (_U32_LE if little else _U32_BE).unpack_from(data, 12)
    first, size = imu_layout(max(n - 1, 0))        # the 37 float64 (bags.cdr: the one Imu layout)
    if len(data) < size:
        raise RejectedMessageError('layout', f'{len(data)} bytes is too short for a sensor_msgs/Imu with a '
                                             f'{n}-byte frame_id')
    f64 = _F64_LE if little else _F64_BE
    frame_id = data[16:16 + n].rstrip(b'\x00').decode('utf-8', 'replace')
    return ImuSample(stamp_ns, frame_id, f64.unpack_from(data, first + 8 * IMU_ACCEL_Z)[0],
                     f64.unpack_from(data, first + 8 * IMU_ACCEL_Z_VAR)[0])


def point_msg(stamp: Time, frame_id: str, x: float, y: float, z: float = 0.0) -> PointStamped:
    """geometry_msgs/PointStamped."""
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.point.x, msg.point.y, msg.point.z = float(x), float(y), float(z)
    return msg


# --- raw CDR fast path for the two lock-step JointState topics ------------------------------------

class JointStateCodec:
    """Fixed-layout CDR (little endian) of a JointState with fixed names, frame and array lengths.

    The lock-step topics always carry the same names, so the serialised message has a fixed layout: this
    writes the stamp and the float64 arrays into a preallocated buffer (``encode``) and reads them back
    from received bytes (``decode``) without building Python message objects. Bytes that do not match
    the layout (other names, other lengths) return None from ``decode``: the caller then deserialises
    them normally and validates them, so rejections keep their reasons. Padding bytes are ignored when
    matching (the rmw leaves them uninitialised) and trailing bytes are allowed.
    """

    def __init__(self, names: Sequence[str], frame_id: str, lengths: tuple[int, int, int]) -> None:
        self.lengths = lengths
        cdr = _FixedCdr()
        cdr.skip(8)                                   # stamp, written per message
        cdr.string(frame_id)
        cdr.pad(4)
        cdr.put(struct.pack('<I', len(names)))
        for name in names:
            cdr.string(name)
        self.array_offsets: list[int] = []
        for n in lengths:
            cdr.pad(4)
            cdr.put(struct.pack('<I', n))
            if n:
                cdr.pad(8)
            self.array_offsets.append(cdr.skip(8 * n))
        self.template = cdr.template
        self.buffer = bytearray(self.template)
        self._struct = struct.Struct('<iI')
        self._index, self._expected = cdr.matcher()
        self._views = [np.frombuffer(self.buffer, dtype='<f8', count=n, offset=4 + off)
                       for n, off in zip(lengths, self.array_offsets, strict=True)]
        # the bytes between the stamp and the arrays' values (padding included, zero as encode writes it)
        edges = [12] + [x for n, off in zip(lengths, self.array_offsets, strict=True)
                        for x in (4 + off, 4 + off + 8 * n)] + [len(self.template)]
        self._fixed = [(lo, hi, self.template[lo:hi]) for lo, hi in zip(edges[::2], edges[1::2], strict=True)]

    def encode(self, ns: int, *arrays: np.ndarray) -> bytes:
        """Serialised message stamped ``ns`` with the arrays (position, velocity, effort)."""
        sec, nanosec = divmod(int(ns), 1_000_000_000)
        self._struct.pack_into(self.buffer, 4, sec, nanosec)
        for view, values in zip(self._views, arrays, strict=True):
            view[:] = values
        return bytes(self.buffer)

    def decode(self, data: bytes) -> tuple[int, list[np.ndarray]] | None:
        """(stamp ns, [position, velocity, effort] copies), or None if ``data`` is not this layout."""
        if len(data) < len(self.template):
            return None
        if data[:4] != self.template[:4] or any(data[lo:hi] != raw for lo, hi, raw in self._fixed):
            head = np.frombuffer(data, dtype=np.uint8, count=len(self.template))   # padding may differ
            if not np.array_equal(head[self._index], self._expected):
                return None
        sec, nanosec = self._struct.unpack_from(data, 4)
        arrays = [np.frombuffer(data, dtype='<f8', count=n, offset=4 + off).astype(np.float64)
                  for n, off in zip(self.lengths, self.array_offsets, strict=True)]
        return sec * 1_000_000_000 + nanosec, arrays


def finite_arrays(arrays: Sequence[np.ndarray], what: str) -> None:
    """Reject (``non_finite``) if any array holds NaN or inf."""
    for arr in arrays:
        if not np.isfinite(arr).all():
            raise RejectedMessageError('non_finite', f'{what} contains NaN or inf')


# --- block exchange: the two lock-step messages, n steps each ------------------------------------

def flexibility_names(wheel_names: Sequence[str]) -> list[str]:
    """The wheels, then ``'<wheel_i>|<wheel_j>'`` row-major (one name per flexibility entry)."""
    return list(wheel_names) + [f'{a}|{b}' for a in wheel_names for b in wheel_names]


def block_row_names(wheel_names: Sequence[str], n_modes: int) -> list[str]:
    """JointState names of one step (row) of a block prediction: the wheels, the wheel pairs, then
    ``'<wheel>|mode_<r>'`` and ``'lag|mode_<r>'`` (r = 1 … m, the selected modes in order)."""
    modes = [f'mode_{r}' for r in range(1, n_modes + 1)]
    return flexibility_names(wheel_names) + [f'{w}|{mode}' for w in wheel_names for mode in modes] + \
        [f'lag|{mode}' for mode in modes]


class BlockWire:
    """Wire layout of the block exchange of one twin session (``header.frame_id`` = the session id).

    ``bridge/contact_prediction`` (JointState, stamp = first step of the block, names = the entries of one
    step): position holds, part after part, ``w_free`` (n·nc), ``A_w`` (n·nc², row-major per step), ``Φ``
    (n·nc·m) and ``lag_w`` (n·m), velocity likewise ``wd_free, A_v, Φv, lag_v`` (see
    :class:`vbi_twin.model.block_exchange.BlockPrediction`; step j's lag entries are the kernel of lag j),
    so that each part is read back as a view of one contiguous array. ``vehicle/wheel_loads`` (JointState,
    stamp = first step, names = the wheels): position = contact x (m), velocity = contact speed (m/s),
    effort = load Q (N, down on the deck), n·nc values each, step-major. Both go through fixed-layout CDR
    codecs (one per block length); bytes that do not match (another session, other names or lengths) are
    deserialised and validated. A wire with an empty session accepts messages of any session.
    """

    def __init__(self, wheels: Sequence[str], n_modes: int, session: str) -> None:
        from . import topics

        self.wheels = list(wheels)
        self.nc, self.m, self.session = len(wheels), int(n_modes), str(session)
        self.row_names = block_row_names(wheels, n_modes)
        self.row = len(self.row_names)
        self._deck_frame = topics.DECK_FRAME
        self._prediction: dict[int, JointStateCodec] = {}
        self._loads: dict[int, JointStateCodec] = {}
        self._no_values = np.zeros(0)

    def check_session(self, frame_id: str) -> None:
        """Raise OtherSessionError for a message of another session (an empty session accepts any)."""
        if self.session and frame_id != self.session:
            raise OtherSessionError(frame_id)

    def _codec(self, cache: dict[int, JointStateCodec], n: int, names: Sequence[str], lengths) -> JointStateCodec:
        codec = cache.get(n)
        if codec is None:
            codec = cache[n] = JointStateCodec(names, self.session, lengths)
        return codec

    def prediction_codec(self, n: int) -> JointStateCodec:
        return self._codec(self._prediction, n, self.row_names, (n * self.row, n * self.row, 0))

    def loads_codec(self, n: int) -> JointStateCodec:
        k = n * self.nc
        return self._codec(self._loads, n, self.wheels, (k, k, k))

    def encode_prediction(self, ns: int, pred: BlockPrediction) -> bytes:
        """Serialised block prediction stamped ``ns`` (the first step's stamp)."""
        pos = np.concatenate([pred.w_free.ravel(), pred.A_w.ravel(), pred.phi.ravel(), pred.lag_w.ravel()])
        vel = np.concatenate([pred.wd_free.ravel(), pred.A_v.ravel(), pred.phi_v.ravel(), pred.lag_v.ravel()])
        return self.prediction_codec(pred.phi.shape[0]).encode(ns, pos, vel, self._no_values)

    def encode_loads(self, ns: int, x: np.ndarray, speed: np.ndarray, Q: np.ndarray) -> bytes:
        """Serialised loads of a block (x, speed, Q: (n, nc)) stamped ``ns`` (the first step's stamp)."""
        return self.loads_codec(x.shape[0]).encode(ns, np.ravel(x), np.ravel(speed), np.ravel(Q))

    def _slow(self, data: bytes, names: Sequence[str], fields: Sequence[str], row: int
              ) -> tuple[int, list[np.ndarray]]:
        msg = deserialize_received(data, JointState)
        self.check_session(msg.header.frame_id)
        if len(msg.name) != len(names):
            raise RejectedMessageError('wheel_count', f'{len(msg.name)} names, expected {len(names)}')
        if list(msg.name) != list(names):
            raise RejectedMessageError('names', 'names differ from the twin\'s')
        arrays = [np.array(getattr(msg, f), dtype=np.float64) for f in fields]
        size = arrays[0].size
        if size == 0 or size % row or any(a.size != size for a in arrays):
            raise RejectedMessageError('wheel_count', f'{[a.size for a in arrays]} values is not a whole number '
                                                      f'of steps of {row}')
        return ns_from_time(msg.header.stamp), arrays

    def decode_prediction(self, data: bytes, expected_n: int) -> tuple[int, BlockPrediction]:
        """(stamp ns, prediction with first_step = -1) of received bytes; RejectedMessageError or
        OtherSessionError. Any block length is accepted; ``expected_n`` picks the fast path."""
        fast = self.prediction_codec(expected_n).decode(data)
        if fast is not None:
            ns, (pos, vel, _) = fast
        else:
            ns, (pos, vel) = self._slow(data, self.row_names, ('position', 'velocity'), self.row)
        finite_arrays((pos, vel), 'prediction')
        nc, m = self.nc, self.m
        n = pos.size // self.row
        a, b, c = n * nc, n * (nc + nc * nc), n * (nc + nc * nc + nc * m)     # where each part ends

        def parts(arr: np.ndarray) -> tuple[np.ndarray, ...]:
            return (arr[:a].reshape(n, nc), arr[a:b].reshape(n, nc, nc), arr[b:c].reshape(n, nc, m),
                    arr[c:].reshape(n, m))

        (w, A_w, phi, lag_w), (wd, A_v, phi_v, lag_v) = parts(pos), parts(vel)
        return ns, BlockPrediction(-1, w, wd, A_w, A_v, phi, phi_v, lag_w, lag_v)

    def decode_loads(self, data: bytes, expected_n: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """(stamp ns, x, speed, Q each (n, nc)) of received bytes; RejectedMessageError or OtherSessionError."""
        fast = self.loads_codec(expected_n).decode(data)
        if fast is not None:
            ns, arrays = fast
        else:
            ns, arrays = self._slow(data, self.wheels, ('position', 'velocity', 'effort'), self.nc)
        finite_arrays(arrays, 'wheel loads')
        x, speed, q = (a.reshape(-1, self.nc) for a in arrays)
        return ns, x, speed, q
