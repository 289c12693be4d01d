"""The batched Imu read (payloads gathered per chunk, decoded at fixed offsets) against rosbags' own
reader and deserialiser, bit for bit, on real mcap and sqlite3 bags."""

from __future__ import annotations

import numpy as np
import pytest

from vbi_twin import bags
from vbi_twin.bags.batchread import iter_payload_batches
from vbi_twin.bags.reader import storage_file_of

# frame_id lengths 0..8 cover every CDR padding before the doubles (8-byte alignment)
FRAMES = {f'bridge/imu/s{k}': 'f' * k for k in range(9)}
MIXED = 'bridge/imu/mixed'             # a topic whose frame_id changes length mid-stream
N = 700


def _imu(stamp_ns: int, frame: str, values: np.ndarray) -> bytes:
    """One Imu serialised by rosbags (every field set from ``values``: 40 doubles)."""
    T = bags.TYPESTORE.types
    v3 = T['geometry_msgs/msg/Vector3']
    sec, nsec = divmod(stamp_ns, 10**9)
    msg = T[bags.IMU_TYPE](
        header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec),
                                        frame_id=frame),
        orientation=T['geometry_msgs/msg/Quaternion'](x=values[0], y=values[1], z=values[2], w=values[3]),
        orientation_covariance=values[4:13].copy(),
        angular_velocity=v3(x=values[13], y=values[14], z=values[15]),
        angular_velocity_covariance=values[16:25].copy(),
        linear_acceleration=v3(x=values[25], y=values[26], z=values[27]),
        linear_acceleration_covariance=values[28:37].copy())
    return bytes(bags.TYPESTORE.serialize_cdr(msg, bags.IMU_TYPE))


def _write(path, storage: str, seed: int = 0, corrupt: str | None = None) -> None:
    """Interleaved Imu topics, with values that stress a decoder: NaN, ±inf, −0, subnormals, huge numbers,
    and header stamps unrelated to the log times. ``corrupt``: a topic whose message 300 is cut short."""
    rng = np.random.default_rng(seed)
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 5e-324, 1.7e308, -1e-300])
    topics = [*FRAMES, MIXED]
    with bags.BagRecorder(path, storage) as rec:
        for k in range(N):
            for j, topic in enumerate(topics):
                values = rng.normal(0.0, 10.0, 37)
                values[rng.random(37) < 0.05] = rng.choice(special)
                frame = FRAMES.get(topic, 'm' * (k % 5))
                stamp = int(rng.integers(0, 2**31 - 1)) * 10**9 + int(rng.integers(0, 10**9))
                data = _imu(stamp, frame, values)
                if topic == corrupt and k == 300:
                    data = data[:40]
                rec.write(topic, bags.IMU_TYPE, 1_000_000 * k + j, data)


def _reference(path, topics, start_ns=None, stop_ns=None) -> dict[str, tuple[np.ndarray, ...]]:
    """Per topic (stamps, log times, linear acceleration) from rosbags' reader and deserialiser."""
    from rosbags.rosbag2 import Reader
    out: dict[str, list] = {}
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        for conn, log, data in reader.messages(conns, start=start_ns, stop=stop_ns):
            msg = bags.TYPESTORE.deserialize_cdr(data, conn.msgtype)
            la = msg.linear_acceleration
            out.setdefault(conn.topic, []).append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, log,
                                                   la.x, la.y, la.z))
    return {t: (np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], np.int64),
                np.array([r[2:] for r in rows], np.float64)) for t, rows in out.items()}


def _batched(path, topics, block_size, **kw) -> dict[str, tuple[np.ndarray, ...]]:
    parts: dict[str, list[bags.ImuBlock]] = {}
    for topic, block in bags.iter_imu_blocks(path, topics, block_size, **kw):
        assert block.stamp_ns.size <= block_size
        parts.setdefault(topic, []).append(block)
    return {t: tuple(np.concatenate(p) for p in zip(*blocks, strict=True)) for t, blocks in parts.items()}


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_batched_imu_read_equals_rosbags_bit_for_bit(tmp_path, storage):
    bag = tmp_path / 'bag'
    _write(bag, storage)
    topics = ['/' + t for t in [*FRAMES, MIXED]]
    assert iter_payload_batches(storage_file_of(bag), topics) is not None       # the batched path is taken
    for window in ((None, None), (123_456_789, 456_000_003)):                   # whole bag, time-bounded read
        ref = _reference(bag, topics, *window)
        got = _batched(bag, topics, 97, start_ns=window[0], stop_ns=window[1])
        assert sorted(got) == sorted(ref)
        for topic in topics:
            stamps, logs, acc = got[topic]
            np.testing.assert_array_equal(stamps, ref[topic][0])
            np.testing.assert_array_equal(logs, ref[topic][1])
            np.testing.assert_array_equal(_bits(acc), _bits(ref[topic][2]))       # NaN payloads and −0 too


@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_malformed_imu_payload_is_refused_naming_its_topic(tmp_path, storage):
    bag = tmp_path / 'bag'
    _write(bag, storage, corrupt='bridge/imu/s3')
    with pytest.raises(bags.BagError) as info:
        _batched(bag, ['/bridge/imu/s3'], 64)
    assert info.value.field == '/bridge/imu/s3'
    assert 'not a valid sensor_msgs/msg/Imu' in info.value.message
    # the other topics still read, equal to rosbags
    ref = _reference(bag, ['/bridge/imu/s4'])
    np.testing.assert_array_equal(_bits(_batched(bag, ['/bridge/imu/s4'], 64)['/bridge/imu/s4'][2]),
                                  _bits(ref['/bridge/imu/s4'][2]))


def test_fixed_offset_decoder_refuses_rows_of_another_layout():
    """``decode_imu_rows`` takes only rows whose every header string length fits their size; a changed
    length in one message sends the whole batch to the generic deserialiser."""
    datas = bags.encode_imu_batch(np.arange(4) * 10**6, np.ones((4, 3)), 'abc')
    rows = np.frombuffer(b''.join(datas), np.uint8).reshape(4, -1).copy()
    log = np.arange(4)
    assert bags.decode_imu_rows(rows, log) is not None
    rows[2, 12] = 9                     # the string length of message 2 no longer fits the payload size
    assert bags.decode_imu_rows(rows, log) is None
    with pytest.raises(bags.BagError) as info:
        bags.decode_imu_batch(rows, log, '/bridge/imu/x')
    assert info.value.field == '/bridge/imu/x'
