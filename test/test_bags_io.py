"""rosbag2 I/O on real bags (sqlite3 and mcap): round trips, raw replay bytes, damage and atomicity."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from vbi_twin import bags

STORAGES = ('mcap', 'sqlite3')
RATE_HZ = 128.0


def _write_bag(path, storage, n=2000, seed=0):
    """Two IMU topics and a position topic, interleaved in time; returns what was written."""
    rng = np.random.default_rng(seed)
    stamps = np.rint(np.arange(n) * (1e9 / RATE_HZ)).astype(np.int64)
    acc = {name: rng.normal(0.0, 0.01, (n, 3)) + [0.0, 0.0, 9.80665] for name in ('midspan', 'quarter_span')}
    payload = {name: bags.encode_imu_batch(stamps, a, f'{name}_imu') for name, a in acc.items()}
    x = np.linspace(-0.1, 2.2, n)
    with bags.BagRecorder(path, storage) as rec:
        for k in range(n):
            for name in sorted(payload):
                rec.write(bags.imu_topic(name), bags.IMU_TYPE, int(stamps[k]), payload[name][k])
            rec.write('vehicle/position', 'geometry_msgs/PointStamped', int(stamps[k]),
                      bags.encode_point_stamped(int(stamps[k]), float(x[k])))
    return stamps, acc, x


@pytest.mark.parametrize('storage', STORAGES)
def test_round_trip_values_and_stamps(tmp_path, storage):
    stamps, acc, x = _write_bag(tmp_path / 'bag', storage)
    info = bags.bag_info(tmp_path / 'bag')
    assert info.storage == storage
    assert info.topics['/bridge/imu/midspan'] == bags.TopicInfo(bags.IMU_TYPE, len(stamps))
    assert info.start_ns == 0
    for name, a in acc.items():
        block = bags.read_imu(tmp_path / 'bag', f'bridge/imu/{name}')
        np.testing.assert_array_equal(block.stamp_ns, stamps)        # integer ns, exact
        np.testing.assert_array_equal(block.log_ns, stamps)
        np.testing.assert_array_equal(block.linear_acceleration, a)  # float64, bit exact
    pos_stamps, pos_x = bags.read_positions(tmp_path / 'bag')
    np.testing.assert_array_equal(pos_stamps, stamps)
    np.testing.assert_array_equal(pos_x, x)


def test_imu_codec_matches_rosbags_typestore():
    """The vectorised CDR codec agrees with rosbags' own (de)serialiser, REP 145 fields included."""
    stamps = np.array([0, 7_812_500, 3_000_000_001], dtype=np.int64)
    acc = np.array([[0.1, -0.2, 9.9], [0.0, 0.0, 9.80665], [1e-3, 2e-3, -9.7]])
    rates = np.array([[0.01, 0.02, 0.03]] * 3)
    for frame in ('a', 'midspan_imu', 'abcdefg'):      # frame_id lengths with different CDR padding
        datas = bags.encode_imu_batch(stamps, acc, frame, angular_velocity=rates)
        for k, data in enumerate(datas):
            msg = bags.TYPESTORE.deserialize_cdr(data, bags.IMU_TYPE)
            assert msg.header.frame_id == frame
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamps[k]
            assert (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z) == tuple(acc[k])
            assert msg.angular_velocity.z == rates[k, 2]
            assert msg.orientation_covariance[0] == -1.0          # orientation not provided
            assert msg.orientation.w == 1.0
            assert bytes(bags.TYPESTORE.serialize_cdr(msg, bags.IMU_TYPE)) == data
        plain = bags.encode_imu_batch(stamps, acc, frame)
        assert bags.TYPESTORE.deserialize_cdr(plain[0], bags.IMU_TYPE).angular_velocity_covariance[0] == -1.0
        decoded = bags.decode_imu_batch(datas, stamps)
        np.testing.assert_array_equal(decoded.stamp_ns, stamps)
        np.testing.assert_array_equal(decoded.linear_acceleration, acc)


@pytest.mark.parametrize('storage', STORAGES)
def test_iter_raw_gives_publishable_bytes_in_time_order(tmp_path, storage):
    stamps, acc, _ = _write_bag(tmp_path / 'bag', storage, n=50)
    messages = list(bags.iter_raw(tmp_path / 'bag'))
    assert len(messages) == 150
    assert all(isinstance(m.data, bytes) for m in messages)          # rclpy Publisher.publish(bytes)
    assert [m.timestamp_ns for m in messages] == sorted(m.timestamp_ns for m in messages)
    mid = [m for m in messages if m.topic == '/bridge/imu/midspan']
    assert mid[7].msgtype == bags.IMU_TYPE
    assert mid[7].data == bags.encode_imu_batch(stamps[7:8], acc['midspan'][7:8], 'midspan_imu')[0]


@pytest.mark.parametrize('storage', STORAGES)
def test_missing_topic_lists_the_bags_topics(tmp_path, storage):
    _write_bag(tmp_path / 'bag', storage, n=10)
    with pytest.raises(bags.BagError) as err:
        bags.read_imu(tmp_path / 'bag', 'bridge/imu/deck_edge')
    text = str(err.value)
    assert 'bridge/imu/deck_edge' in text
    for topic in ('/bridge/imu/midspan', '/bridge/imu/quarter_span', '/vehicle/position'):
        assert topic in text


def test_not_a_bag(tmp_path):
    with pytest.raises(bags.BagError, match='does not exist'):
        bags.bag_info(tmp_path / 'nothing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(bags.BagError, match='not a rosbag2 directory'):
        bags.bag_info(tmp_path / 'empty')


@pytest.mark.parametrize('storage', STORAGES)
def test_truncated_bag_clear_error_and_readable_prefix(tmp_path, storage):
    n = 6000                      # several mcap chunks (~1 MB each) and many sqlite pages
    stamps, acc, _ = _write_bag(tmp_path / 'bag', storage, n=n)
    storage_file = next(p for p in (tmp_path / 'bag').iterdir() if p.suffix in ('.mcap', '.db3'))
    os.truncate(storage_file, int(storage_file.stat().st_size * 0.6))

    with pytest.raises(bags.BagCorruptError) as err:
        bags.read_imu(tmp_path / 'bag', 'bridge/imu/midspan')
    assert 'truncated or corrupted' in str(err.value)
    assert err.value.messages_read > 0

    damage: list[bags.BagCorruptError] = []
    blocks = [b for _, b in bags.iter_imu_blocks(tmp_path / 'bag', ['bridge/imu/midspan'], salvage=True,
                                               damage=damage)]
    assert len(damage) == 1
    got_stamps = np.concatenate([b.stamp_ns for b in blocks])
    got_acc = np.concatenate([b.linear_acceleration for b in blocks])
    k = len(got_stamps)
    assert 0.2 * n < k < n                              # a real part survived, not all of it
    np.testing.assert_array_equal(got_stamps, stamps[:k])        # exactly the first k, unaltered
    np.testing.assert_array_equal(got_acc, acc['midspan'][:k])
    info = bags.bag_info(tmp_path / 'bag')
    assert info.warnings                                 # info still works and says the bag is damaged
    assert '/bridge/imu/midspan' in info.topics


@pytest.mark.parametrize('storage', STORAGES)
def test_bag_without_metadata_is_read_from_its_storage_file(tmp_path, storage):
    """A recorder killed before writing metadata.yaml leaves a readable storage file."""
    stamps, acc, _ = _write_bag(tmp_path / 'bag', storage, n=100)
    (tmp_path / 'bag' / 'metadata.yaml').unlink()
    block = bags.read_imu(tmp_path / 'bag', 'bridge/imu/quarter_span')
    np.testing.assert_array_equal(block.linear_acceleration, acc['quarter_span'])


def test_corrupted_bytes_in_mcap(tmp_path):
    stamps, acc, _ = _write_bag(tmp_path / 'bag', 'mcap', n=3000)
    f = tmp_path / 'bag' / 'bag.mcap'
    data = bytearray(f.read_bytes())
    data[-200:] = b'\xff' * 200                          # summary section and footer destroyed
    f.write_bytes(bytes(data))
    with pytest.raises(bags.BagCorruptError):
        bags.read_imu(tmp_path / 'bag', 'bridge/imu/midspan')
    block = bags.read_imu(tmp_path / 'bag', 'bridge/imu/midspan', salvage=True)
    assert len(block.stamp_ns) > 0
    np.testing.assert_array_equal(block.linear_acceleration, acc['midspan'][:len(block.stamp_ns)])


@pytest.mark.parametrize('storage', STORAGES)
def test_recorder_is_atomic(tmp_path, storage):
    out = tmp_path / 'rec'
    rec = bags.BagRecorder(out, storage).open()
    rec.write('bridge/imu/midspan', 'sensor_msgs/msg/Imu', 5, bags.encode_imu_batch([5], [[0, 0, 9.8]], 'f')[0])
    assert not out.exists()                             # nothing at the final path before close
    rec.close()
    assert (out / 'metadata.yaml').exists()
    assert [p.name for p in tmp_path.iterdir()] == ['rec']   # no temporary left behind

    with pytest.raises(bags.BagError, match='exists'):
        bags.BagRecorder(out, storage).open()
    aborted = tmp_path / 'aborted'
    with pytest.raises(RuntimeError), bags.BagRecorder(aborted, storage) as rec2:
        rec2.write('vehicle/position', bags.POINT_STAMPED_TYPE, 0, bags.encode_point_stamped(0, 1.0))
        raise RuntimeError('simulated failure')
    assert not aborted.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['rec']


def test_recorder_accepts_rosbags_messages_and_overwrite(tmp_path):
    out = tmp_path / 'rec'
    T = bags.TYPESTORE.types
    msg = T['std_msgs/msg/String'](data='hello')
    with bags.BagRecorder(out, 'mcap') as rec:
        rec.write('note', 'std_msgs/String', 42, msg)
    with bags.BagRecorder(out, 'mcap', overwrite=True) as rec:
        rec.write('note', 'std_msgs/msg/String', 43, msg)
    (m,) = list(bags.iter_raw(out))
    assert (m.topic, m.msgtype, m.timestamp_ns, bags.decode_string(m.data)) == ('/note', bags.STRING_TYPE, 43, 'hello')
    with pytest.raises(bags.BagError, match='storage'):
        bags.BagRecorder(tmp_path / 'x', 'rosbag1')
    shutil.rmtree(out)


def test_replay_offsets_follow_recorded_timing(tmp_path):
    stamps, _, _ = _write_bag(tmp_path / 'bag', 'mcap', n=64)
    timed = list(bags.iter_replay(tmp_path / 'bag', ['bridge/imu/midspan'], rate_factor=2.0))
    offsets = np.array([t for t, _ in timed])
    np.testing.assert_allclose(offsets, stamps * 1e-9 / 2.0, rtol=0, atol=1e-12)
    assert [m.timestamp_ns for _, m in timed] == list(stamps)
    with pytest.raises(ValueError, match='rate_factor'):
        next(bags.iter_replay(tmp_path / 'bag', rate_factor=0.0))


def test_recorder_write_message_with_rclpy_messages(tmp_path):
    """The monitor's use: BagRecorder(path).write_message(topic, rclpy_msg) ... close(); the type and
    log time come from the message, and the bag reads back identically through rosbags."""
    pytest.importorskip('rclpy')
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import Imu

    from vbi_twin.bags import recorder
    out = tmp_path / 'monitor'
    rec = recorder.BagRecorder(out)                   # opens on the first write
    imu = Imu()
    imu.header.stamp.sec, imu.header.stamp.nanosec = 3, 125_000_000
    imu.header.frame_id = 'midspan_imu'
    imu.linear_acceleration.z = 9.80665 + 0.0123
    imu.orientation_covariance[0] = -1.0
    rec.write_message('bridge/imu/midspan', imu)
    pos = PointStamped()
    pos.header.stamp.sec = 4
    pos.point.x = 1.08
    rec.write_message('vehicle/position', pos)
    assert not out.exists()
    rec.close()
    block = bags.read_imu(out, 'bridge/imu/midspan')
    assert list(block.stamp_ns) == [3_125_000_000] and list(block.log_ns) == [3_125_000_000]
    assert block.linear_acceleration[0, 2] == 9.80665 + 0.0123
    stamps, xs = bags.read_positions(out)
    assert list(stamps) == [4_000_000_000] and list(xs) == [1.08]
    assert bags.bag_info(out).topics['/vehicle/position'].msgtype == bags.POINT_STAMPED_TYPE
    with pytest.raises(bags.BagError, match='closed'):
        rec.write_message('vehicle/position', pos)


def _damage_middle(storage_file, seed, nbytes=2000, at=1 / 3):
    """Overwrite ``nbytes`` at ``at`` of the file with seeded random bytes (mid-chunk for mcap)."""
    data = bytearray(storage_file.read_bytes())
    offset = int(len(data) * at)
    data[offset:offset + nbytes] = np.random.default_rng(seed).integers(0, 256, nbytes, dtype=np.uint8).tobytes()
    storage_file.write_bytes(bytes(data))
    return offset


@pytest.mark.parametrize(('storage', 'compress', 'seed'), [
    ('mcap', False, 0), ('mcap', False, 1), ('mcap', True, 2), ('sqlite3', False, 0), ('sqlite3', False, 1)])
def test_damage_in_the_middle_of_the_data_clear_error_and_prefix(tmp_path, storage, compress, seed):
    """2000 bytes overwritten at 1/3 of the storage file, inside a chunk (mcap) or a page (sqlite3): a clear
    error naming the damage, no internal exception text; salvage gives exactly the messages before it;
    bag_info(verify=True) does not report the bag as healthy."""
    n = 6000
    path = tmp_path / 'bag'
    rng = np.random.default_rng(seed)
    stamps = np.rint(np.arange(n) * (1e9 / RATE_HZ)).astype(np.int64)
    acc = {name: rng.normal(0.0, 0.01, (n, 3)) + [0.0, 0.0, 9.80665] for name in ('midspan', 'quarter_span')}
    payload = {name: bags.encode_imu_batch(stamps, a, f'{name}_imu') for name, a in acc.items()}
    with bags.BagRecorder(path, storage, compress=compress) as rec:
        for k in range(n):
            for name in sorted(payload):
                rec.write(bags.imu_topic(name), bags.IMU_TYPE, int(stamps[k]), payload[name][k])
    assert bags.bag_info(path, verify=True).verified                 # healthy before the damage
    storage_file = next(p for p in path.iterdir() if p.suffix in ('.mcap', '.db3'))
    _damage_middle(storage_file, seed)

    with pytest.raises(bags.BagCorruptError) as err:
        bags.read_imu(path, 'bridge/imu/midspan')
    text = str(err.value)
    assert 'corrupted' in text
    for internal in ('ssize_t', 'numpy', 'ctypes', 'Traceback', 'struct.error'):
        assert internal not in text
    if storage == 'mcap':
        assert 'byte offset' in text

    damage: list[bags.BagCorruptError] = []
    got = {name: bags.read_imu(path, f'bridge/imu/{name}', salvage=True) for name in acc}
    for name, block in got.items():
        k = len(block.stamp_ns)
        assert 0.15 * n < k < 0.5 * n                                # the part before the damage, not more
        np.testing.assert_array_equal(block.stamp_ns, stamps[:k])    # exactly the first k, unaltered
        np.testing.assert_array_equal(block.linear_acceleration, acc[name][:k])
    list(bags.iter_raw(path, salvage=True, damage=damage))
    assert len(damage) == 1 and 'corrupted' in str(damage[0])

    info = bags.bag_info(path, verify=True)
    assert info.warnings and not info.verified and info.counts_from == 'scan'
    assert info.message_count < 2 * n


def test_verify_reports_the_first_damaged_record_offset(tmp_path):
    _write_bag(tmp_path / 'bag', 'mcap', n=3000)
    f = tmp_path / 'bag' / 'bag.mcap'
    offset = _damage_middle(f, 5, nbytes=500, at=0.5)
    problem = bags.verify_storage(f)
    assert problem is not None and 'byte offset' in problem
    first = int(problem.split('byte offset ')[1].split()[0])
    assert offset <= first < offset + 500                     # the first record header inside the damage


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_write_rows_makes_the_bag_of_one_write_per_message(tmp_path, storage):
    """Batched writing (numpy-assembled mcap chunks, one sqlite executemany) is the bag that one
    ``write`` per message in stamp order makes: mcap byte for byte (across several 1 MiB chunks, two
    calls, ties between topics, frame ids of different lengths), sqlite3 message for message."""
    from vbi_twin.bags.cdr import encode_imu_rows
    from vbi_twin.bags.recorder import BagRecorder
    from vbi_twin.bags.topics import IMU_TYPE, STRING_TYPE

    (tmp_path / 'rows').mkdir()
    (tmp_path / 'one').mkdir()
    rng = np.random.default_rng(5)
    parts = []
    for j, name in enumerate(('a', 'quarter_span_long_name')):
        stamps = np.sort(rng.integers(0, 10**10, 3500)) + 10**18
        stamps[::7] = (np.arange(3500)[::7] * 2_000_000 + 10**18)             # ties with the other topic
        stamps = np.sort(stamps)
        parts.append((f'/bridge/imu/{name}', IMU_TYPE, stamps,
                      encode_imu_rows(stamps, rng.normal(size=(3500, 3)), name + '_f')))
    halves = [[(t, m, s[:1200], r[:1200]) for t, m, s, r in parts],
              [(t, m, s[1200:], r[1200:]) for t, m, s, r in parts]]
    with BagRecorder(tmp_path / 'rows' / 'bag', storage) as rec:
        rec.write('/synthetic', STRING_TYPE, 10**18, bags.encode_string('x'))
        for half in halves:
            rec.write_rows(half)
    with BagRecorder(tmp_path / 'one' / 'bag', storage) as rec:
        rec.write('/synthetic', STRING_TYPE, 10**18, bags.encode_string('x'))
        for half in halves:
            msgs = [(int(s), t, r.tobytes()) for t, _, ss, rr in half for s, r in zip(ss, rr, strict=True)]
            msgs.sort(key=lambda m: m[0])
            for s, t, payload in msgs:
                rec.write(t, IMU_TYPE, s, payload)
    assert rec.count == 7001
    got = [(m.topic, m.timestamp_ns, m.data) for m in bags.iter_raw(tmp_path / 'rows' / 'bag')]
    want = [(m.topic, m.timestamp_ns, m.data) for m in bags.iter_raw(tmp_path / 'one' / 'bag')]
    assert len(got) == 7001 and got == want
    meta = [(tmp_path / d / 'bag' / 'metadata.yaml').read_text() for d in ('rows', 'one')]
    assert meta[0] == meta[1]
    if storage == 'mcap':
        data = (tmp_path / 'rows' / 'bag' / 'bag.mcap').read_bytes()
        assert len(data) > 2 * 2**20 and data == (tmp_path / 'one' / 'bag' / 'bag.mcap').read_bytes()
