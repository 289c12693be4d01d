"""Messages ⇄ numpy for the twin's topics, with the validation every received message goes through.

Nothing here computes physics: it only packs arrays into common_interfaces messages and unpacks and
checks them. Time is integer nanoseconds: step ``k`` is stamped ``k·dt`` exactly (``StepClock``).

Rejections raise :class:`RejectedMessageError` whose ``reason`` is one of :data:`REJECT_REASONS`; the nodes
count them per reason in their diagnostics and leave their state untouched.
"""

from __future__ import annotations

import array
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState, PointCloud2, PointField

from vbi_twin.model.coupling import ContactPrediction

REJECT_REASONS = ('non_finite', 'wheel_count', 'names', 'stale_stamp', 'future_stamp', 'bad_stamp',
                  'layout')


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


@dataclass(frozen=True)
class StepClock:
    """Simulation time of the lock-step: step k ⇄ stamp ``round(k·dt·1e9)`` integer nanoseconds.

    For a dt that is a whole number of nanoseconds this is exactly ``k·dt``; otherwise the stamp is
    the nearest nanosecond and the step is recovered exactly from it (dt ≥ 1 µs).
    """

    dt: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt >= 1e-6):
            raise ValueError(f'dt: must be a finite time step >= 1e-6 s, got {self.dt!r}')

    def ns(self, step: int) -> int:
        """Stamp of step ``step`` in integer nanoseconds."""
        return round(step * self.dt * 1e9)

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
        step = round(ns / (self.dt * 1e9))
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


# --- contact prediction (free response + flexibility) ---------------------------------------------

def flexibility_names(wheel_names: Sequence[str]) -> list[str]:
    """JointState names of a prediction: the wheels, then ``'<wheel_i>|<wheel_j>'`` row-major."""
    return list(wheel_names) + [f'{a}|{b}' for a in wheel_names for b in wheel_names]


def prediction_msg(template: JointStateTemplate, ns: int, prediction: ContactPrediction) -> JointState:
    """JointState carrying a prediction, stamped ``ns``; template names from :func:`flexibility_names`.

    position = [w_free (m) …, A_w (m/N) row-major …], velocity = [wd_free (m/s) …, A_v (m/s/N) …].
    The contact state at step k+1 is ``w = w_free − A_w·Q``, ``w' = wd_free − A_v·Q`` with Q the
    compressive (downward) contact loads.
    """
    position = np.concatenate([prediction.w_free, np.ravel(prediction.A_w)])
    velocity = np.concatenate([prediction.wd_free, np.ravel(prediction.A_v)])
    return template.fill(ns, position, velocity)


def read_prediction(msg: JointState, names: Sequence[str], n_wheels: int, step: int) -> ContactPrediction:
    """Unpack and check a prediction message for step ``step`` (see :func:`prediction_msg`)."""
    position, velocity = read_joint_state(msg, names, ('position', 'velocity'))
    nc = n_wheels
    return ContactPrediction(step=step, w_free=position[:nc], wd_free=velocity[:nc],
                             A_w=np.ascontiguousarray(position[nc:].reshape(nc, nc)),
                             A_v=np.ascontiguousarray(velocity[nc:].reshape(nc, nc)))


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


def imu_vertical_acceleration(msg: Imu, gravity: float) -> float:
    """Vertical acceleration a_z (m/s², z up, gravity removed) of a REP-145 IMU message."""
    value = float(msg.linear_acceleration.z) - float(gravity)
    if not np.isfinite(value):
        raise RejectedMessageError('non_finite', 'linear_acceleration.z is NaN or inf')
    return value


def point_msg(stamp: Time, frame_id: str, x: float, y: float, z: float = 0.0) -> PointStamped:
    """geometry_msgs/PointStamped."""
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.point.x, msg.point.y, msg.point.z = float(x), float(y), float(z)
    return msg


# --- raw CDR fast path for the two lock-step JointState topics ------------------------------------

def _align(offset: int, n: int) -> int:
    return (offset + n - 1) // n * n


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
        import struct

        self.lengths = lengths
        body = bytearray()
        meaningful: list[tuple[int, int]] = []          # payload byte ranges that must match

        def pad(n: int) -> None:
            body.extend(b'\0' * (_align(len(body), n) - len(body)))

        def put(raw: bytes) -> None:
            meaningful.append((len(body), len(body) + len(raw)))
            body.extend(raw)

        body.extend(b'\0' * 8)                        # stamp, written per message
        for text in [frame_id]:
            raw = text.encode() + b'\0'
            pad(4)
            put(struct.pack('<I', len(raw)) + raw)
        pad(4)
        put(struct.pack('<I', len(names)))
        for name in names:
            raw = name.encode() + b'\0'
            pad(4)
            put(struct.pack('<I', len(raw)) + raw)
        self.array_offsets: list[int] = []
        for n in lengths:
            pad(4)
            put(struct.pack('<I', n))
            if n:
                pad(8)
            self.array_offsets.append(len(body))
            body.extend(b'\0' * (8 * n))
        self.template = bytes(b'\x00\x01\x00\x00' + body)      # CDR_LE encapsulation + payload
        self.buffer = bytearray(self.template)
        self._struct = struct.Struct('<iI')
        index = np.concatenate([np.arange(4)] + [np.arange(a + 4, b + 4) for a, b in meaningful])
        self._index = index
        self._expected = np.frombuffer(self.template, dtype=np.uint8)[index].copy()
        self._views = [np.frombuffer(self.buffer, dtype='<f8', count=n, offset=4 + off)
                       for n, off in zip(lengths, self.array_offsets, strict=True)]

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
        head = np.frombuffer(data, dtype=np.uint8, count=len(self.template))
        if not np.array_equal(head[self._index], self._expected):
            return None
        sec, nanosec = self._struct.unpack_from(data, 4)
        arrays = [np.frombuffer(data, dtype='<f8', count=n, offset=4 + off).astype(np.float64)
                  for n, off in zip(self.lengths, self.array_offsets, strict=True)]
        return sec * 1_000_000_000 + nanosec, arrays


def finite_arrays(arrays: Sequence[np.ndarray], what: str) -> None:
    """Reject (``non_finite``) if any array holds NaN or inf."""
    for arr in arrays:
        if not np.all(np.isfinite(arr)):
            raise RejectedMessageError('non_finite', f'{what} contains NaN or inf')
