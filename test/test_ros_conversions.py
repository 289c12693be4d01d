"""Message ⇄ numpy conversions, validation and parameter checks of the ROS twin (no DDS needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip('rclpy')

from vbi_twin.errors import FieldError  # noqa: E402
from vbi_twin.ros import conversions as cv  # noqa: E402
from vbi_twin.ros.params import BRIDGE, check_params_file  # noqa: E402

pytestmark = pytest.mark.timeout(30)


def test_step_clock_stamps_are_k_dt_in_integer_nanoseconds():
    clock = cv.StepClock(0.001)
    assert cv.ns_from_time(clock.stamp(1234)) == 1_234_000_000
    odd = cv.StepClock(0.0006457338512221412)         # the lab beam's dt: not a whole number of ns
    for k in (0, 1, 999, 6938, 10**6):
        stamp = odd.stamp(k)
        assert cv.ns_from_time(stamp) == round(k * odd.dt * 1e9)
        assert odd.step_of(stamp) == k
    with pytest.raises(cv.RejectedMessageError) as err:
        odd.step_of(cv.time_from_ns(odd.ns(10) + 1))
    assert err.value.reason == 'bad_stamp'
    with pytest.raises(cv.RejectedMessageError) as err:
        clock.expect_step(clock.stamp(4), 5)
    assert err.value.reason == 'stale_stamp'
    with pytest.raises(cv.RejectedMessageError) as err:
        clock.expect_step(clock.stamp(6), 5)
    assert err.value.reason == 'future_stamp'


def test_joint_state_round_trip_and_rejections():
    names = ['car/rear', 'car/front']
    tpl = cv.JointStateTemplate(names, 'deck')
    msg = tpl.fill(5_000_000, np.array([1.0, 2.0]), np.array([0.5, 0.5]), np.array([10.0, 12.0]))
    x, q = cv.read_joint_state(msg, names, ('position', 'effort'))
    assert x.tolist() == [1.0, 2.0] and q.tolist() == [10.0, 12.0]
    assert msg.header.stamp.nanosec == 5_000_000 and msg.header.frame_id == 'deck'
    bad = cv.joint_state(cv.time_from_ns(0), names, effort=np.array([1.0, math.nan]))
    with pytest.raises(cv.RejectedMessageError) as err:
        cv.read_joint_state(bad, names, ('effort',))
    assert err.value.reason == 'non_finite'
    short = cv.joint_state(cv.time_from_ns(0), names[:1], effort=np.array([1.0]))
    with pytest.raises(cv.RejectedMessageError) as err:
        cv.read_joint_state(short, names, ('effort',))
    assert err.value.reason == 'wheel_count'
    inf = cv.joint_state(cv.time_from_ns(0), names, effort=np.array([1.0, math.inf]))
    with pytest.raises(cv.RejectedMessageError):
        cv.read_joint_state(inf, names, ('effort',))


def _block_prediction(n: int, nc: int, m: int, seed: int = 1):
    from vbi_twin.model.block_exchange import BlockPrediction

    rng = np.random.default_rng(seed)
    return BlockPrediction(-1, rng.normal(size=(n, nc)), rng.normal(size=(n, nc)), rng.normal(size=(n, nc, nc)),
                           rng.normal(size=(n, nc, nc)), rng.normal(size=(n, nc, m)), rng.normal(size=(n, nc, m)),
                           rng.normal(size=(n, m)), rng.normal(size=(n, m)))


def test_block_messages_carry_predictions_and_loads_exactly_on_both_paths():
    """Fast (fixed-layout) and slow (deserialised) paths give the same arrays bit for bit, for any block length."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    wheels = ['a', 'b', 'c']
    wire = cv.BlockWire(wheels, 2, 'twin42')
    names = wire.row_names
    assert names[:3] == wheels and names[3] == 'a|a' and names[5] == 'a|c' and names[12] == 'a|mode_1'
    assert names[-2:] == ['lag|mode_1', 'lag|mode_2'] and wire.row == 3 + 9 + 6 + 2
    pred = _block_prediction(5, 3, 2)
    data = wire.encode_prediction(7_000, pred)
    msg = deserialize_message(data, JointState)
    assert msg.header.frame_id == 'twin42' and len(msg.position) == 5 * wire.row
    for expected_n in (5, 3):                     # 3: the fast path does not match, the slow path reads it
        ns, back = wire.decode_prediction(data if expected_n == 5 else serialize_message(msg), expected_n)
        assert ns == 7_000 and back.n_steps == 5
        for field in ('w_free', 'wd_free', 'A_w', 'A_v', 'phi', 'phi_v', 'lag_w', 'lag_v'):
            assert np.array_equal(getattr(back, field), getattr(pred, field)), field
    x, v, q = (np.arange(6.0).reshape(2, 3) + k for k in range(3))
    ns, x2, v2, q2 = wire.decode_loads(wire.encode_loads(1_000, x, v, q), 2)
    assert ns == 1_000 and np.array_equal(x2, x) and np.array_equal(v2, v) and np.array_equal(q2, q)


def test_block_messages_of_another_session_or_malformed_are_refused_with_a_reason():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    wire = cv.BlockWire(['a', 'b'], 1, 'mine')
    other = cv.BlockWire(['a', 'b'], 1, 'theirs')
    x = np.ones((3, 2))
    with pytest.raises(cv.OtherSessionError) as err:
        wire.decode_loads(other.encode_loads(0, x, x, x), 3)
    assert err.value.session == 'theirs'
    with pytest.raises(cv.OtherSessionError):
        wire.decode_prediction(other.encode_prediction(0, _block_prediction(2, 2, 1)), 2)
    msg = deserialize_message(wire.encode_loads(0, x, x, x), JointState)
    msg.effort = msg.effort[:-1]                  # not a whole number of steps
    with pytest.raises(cv.RejectedMessageError) as err:
        wire.decode_loads(serialize_message(msg), 3)
    assert err.value.reason == 'wheel_count'
    q = x.copy()
    q[1, 0] = math.nan
    with pytest.raises(cv.RejectedMessageError) as err:
        wire.decode_loads(wire.encode_loads(0, x, x, q), 3)
    assert err.value.reason == 'non_finite'
    msg = deserialize_message(wire.encode_loads(0, x, x, x), JointState)
    msg.name = ['a', 'z']
    with pytest.raises(cv.RejectedMessageError) as err:
        wire.decode_loads(serialize_message(msg), 3)
    assert err.value.reason == 'names'


def test_point_cloud_round_trip_and_layout_check():
    fields = cv.cloud_fields(('step', 'x', 'y', 'vx'))
    data = np.array([[3.0, 0.1, -0.05, 0.5], [3.0, 0.2, 0.05, 0.5]])
    msg = cv.cloud_msg(cv.time_from_ns(0), 'deck', fields, data)
    assert np.array_equal(cv.read_cloud(msg, ('step', 'x', 'y', 'vx'), 2), data)
    with pytest.raises(cv.RejectedMessageError) as err:
        cv.read_cloud(msg, ('x', 'y', 'vx'))
    assert err.value.reason == 'layout'
    data[1, 1] = math.nan
    with pytest.raises(cv.RejectedMessageError) as err:
        cv.read_cloud(cv.cloud_msg(cv.time_from_ns(0), 'deck', fields, data), ('step', 'x', 'y', 'vx'))
    assert err.value.reason == 'non_finite'


def test_virtual_imu_follows_rep_145():
    msg = cv.imu_msg(cv.time_from_ns(0), 'imu_midspan', -0.25, 9.80665)
    assert msg.linear_acceleration.z == pytest.approx(9.80665 - 0.25)
    assert msg.orientation_covariance[0] == -1.0 and msg.angular_velocity_covariance[0] == -1.0
    from rclpy.serialization import serialize_message

    assert cv.read_imu(serialize_message(msg)).vertical_acceleration(9.80665) == pytest.approx(-0.25)


def test_imu_read_off_the_bytes_equals_the_deserialised_message_for_every_frame_length_and_byte_order():
    import struct

    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    rng = np.random.default_rng(7)
    for n in range(0, 20):
        msg = Imu()
        msg.header.stamp = cv.time_from_ns(1_734_000_000_123_456_789 + n)
        msg.header.frame_id = 'é' * (n // 2) + 'x' * (n % 2)          # multi-byte UTF-8 too
        doubles = rng.normal(size=37)
        msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = doubles[:4]
        msg.orientation_covariance = doubles[4:13]
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = doubles[13:16]
        msg.angular_velocity_covariance = doubles[16:25]
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = doubles[25:28]
        msg.linear_acceleration_covariance = doubles[28:37]
        little = serialize_message(msg)
        expected = cv.ImuSample(cv.ns_from_time(msg.header.stamp), msg.header.frame_id, doubles[27], doubles[36])
        assert cv.read_imu(little) == expected
        name = msg.header.frame_id.encode() + b'\x00'               # big-endian CDR, built by hand
        sec, nanosec = divmod(expected.stamp_ns, 1_000_000_000)
        head = struct.pack('>iII', sec, nanosec, len(name)) + name
        big = b'\x00\x00\x00\x00' + head + bytes(-len(head) % 8) + struct.pack('>37d', *doubles)
        assert cv.read_imu(big) == expected
        with pytest.raises(cv.RejectedMessageError) as err:
            cv.read_imu(little[:-1])
        assert err.value.reason == 'layout'
    msg.linear_acceleration.z = float('nan')
    with pytest.raises(cv.RejectedMessageError) as err:
        cv.read_imu(serialize_message(msg)).vertical_acceleration(9.80665)
    assert err.value.reason == 'non_finite'


def test_params_file_errors_name_the_field(tmp_path):
    good = tmp_path / 'good.yaml'
    good.write_text('bridge_node:\n  ros__parameters:\n    step_timeout: 0.5\n    realtime: true\n')
    assert check_params_file(good).values['bridge_node'] == {'step_timeout': 0.5, 'realtime': True}
    cases = {
        'bridge_node:\n  ros__parameters:\n    step_timeout: -1.0\n': 'bridge_node.step_timeout: must be in',
        'bridge_node:\n  ros__parameters:\n    step_timout: 1.0\n': 'bridge_node.step_timout: unknown parameter',
        'bridge_node:\n  ros__parameters:\n    exchange: magic\n': "bridge_node.exchange: must be one of",
        'brige_node:\n  ros__parameters: {}\n': 'brige_node: unknown node',
        'bridge_node:\n  ros__parameters:\n    realtime: [1, \n': 'params_file:',
        'monitor_node:\n  ros__parameters:\n    daf_warn: yes please\n': 'monitor_node.daf_warn: must be a number',
    }
    for i, (text, expected) in enumerate(cases.items()):
        path = tmp_path / f'bad{i}.yaml'
        path.write_text(text)
        with pytest.raises(FieldError) as err:
            check_params_file(path)
        assert str(err.value).startswith(expected), str(err.value)
        assert '\n' not in str(err.value)


def test_parameter_descriptor_carries_the_range():
    assert BRIDGE['step_timeout'].descriptor().floating_point_range[0].from_value == 0.01


def test_fixed_layout_codec_is_plain_cdr_of_the_same_joint_state():
    """The lock-step fast path writes exactly what rclpy deserialises, and reads what rclpy serialises."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    names = cv.block_row_names(['car/rear_left', 'car/rear_right', 'car/front'], 2)
    n = len(names)
    codec = cv.JointStateCodec(names, 'deck', (n, n, 0))
    pos, vel = np.linspace(-1, 1, n), np.linspace(2, 3, n)
    msg = deserialize_message(codec.encode(6_000_000_123, pos, vel, np.zeros(0)), JointState)
    assert list(msg.name) == names and msg.header.frame_id == 'deck'
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (6, 123)
    assert np.array_equal(np.array(msg.position), pos) and np.array_equal(np.array(msg.velocity), vel)
    assert len(msg.effort) == 0
    stamp, (p2, v2, e2) = codec.decode(serialize_message(msg))
    assert stamp == 6_000_000_123 and np.array_equal(p2, pos) and np.array_equal(v2, vel) and e2.size == 0
    other = cv.JointStateTemplate(names[:-1] + ['x'], 'deck').fill(1, pos, vel)
    assert codec.decode(serialize_message(other)) is None          # other names: the slow, validated path


def test_patched_message_bytes_equal_serialising_the_message_with_those_values():
    """The raw output path (serialise once, patch stamp and floats) sends what rclpy would serialise."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    raw = cv.virtual_imu('imu_midspan', 9.80665, rates=True)
    msg = cv.imu_msg(cv.time_from_ns(3_000_000_007), 'imu_midspan', -0.25, 9.80665)
    msg.angular_velocity_covariance[0] = 0.0
    msg.angular_velocity.x, msg.angular_velocity.y = 0.5, -0.125
    assert raw.encode(3_000_000_007, -0.25 + 9.80665, 0.5, -0.125) == serialize_message(msg)
    point = cv.PatchedMessage(cv.point_msg(cv.time_from_ns(0), 'deck', 0.0, 0.1), ['point.x', 'point.z'])
    assert point.encode(12, 1.5, -2e-3) == serialize_message(cv.point_msg(cv.time_from_ns(12), 'deck', 1.5, 0.1, -2e-3))
    clock = cv.PatchedMessage(Clock(), stamp_path='clock')
    assert clock.encode(1_500_000_000) == serialize_message(cv.clock_msg(cv.time_from_ns(1_500_000_000)))


def test_cloud_encoder_bytes_equal_serialising_the_cloud():
    """Raw PointCloud2s (serialised once per point count, stamp and data patched) are what rclpy serialises."""
    from rclpy.serialization import serialize_message

    fields = cv.cloud_fields(('x', 'y', 'z', 'vz', 'az'))
    raw = cv.CloudEncoder('deck', fields)
    rng = np.random.default_rng(3)
    for n in (7, 3, 7):
        data = rng.normal(size=(n, 5))
        expected = serialize_message(cv.cloud_msg(cv.time_from_ns(2_000_000_011 * n), 'deck', fields, data))
        assert raw.encode(2_000_000_011 * n, data) == expected
    with pytest.raises(ValueError, match='data'):
        cv.PatchedMessage(cv.cloud_msg(cv.time_from_ns(0), 'deck', fields, np.zeros((2, 5))),
                          data_path='data').encode(0, data=np.zeros(3))


def test_cloud_reader_reads_the_bytes_as_deserialising_them_and_refuses_what_read_cloud_refuses():
    """The fixed-layout read of a session's cloud (every session length, so every padding) gives the rows and
    stamp rclpy's deserialisation gives; another session, layout or truncation leaves the fast path and is
    ignored or rejected with read_cloud's reason (a truncated one as ``layout``, where rclpy raises); NaN is
    rejected on the fast path too."""
    from rclpy.serialization import serialize_message

    columns = ('step', 'x', 'y', 'vx')
    fields = cv.cloud_fields(columns)
    rng = np.random.default_rng(5)
    for session in ('a', 'ab', 'abc', 'abcd', '1fd9b9ee'):
        reader = cv.CloudReader(session, columns)
        for n in (1, 4, 400):
            rows = rng.normal(size=(n, 4))
            ns = 1_797_000_000_123_456_789 + n
            for data in (cv.CloudEncoder(session, fields).encode(ns, rows),
                         serialize_message(cv.cloud_msg(cv.time_from_ns(ns), session, fields, rows))):
                assert reader.fixed_layout_rows(data) is not None
                got_ns, got = reader.read(data)
                assert got_ns == ns and np.array_equal(got, rows) and got.flags.writeable
        other = serialize_message(cv.cloud_msg(cv.time_from_ns(0), session + 'x', fields, rows))
        assert reader.fixed_layout_rows(other) is None
        with pytest.raises(cv.OtherSessionError):
            reader.read(other)
        wrong = serialize_message(cv.cloud_msg(cv.time_from_ns(0), session, cv.cloud_fields(('step', 'x', 'y', 'w')),
                                               rows))
        assert reader.fixed_layout_rows(wrong) is None
        with pytest.raises(cv.RejectedMessageError) as err:
            reader.read(wrong)
        assert err.value.reason == 'layout'
        bad = rows.copy()
        bad[0, 1] = np.nan
        with pytest.raises(cv.RejectedMessageError) as err:
            reader.read(cv.CloudEncoder(session, fields).encode(0, bad))
        assert err.value.reason == 'non_finite'
        good = cv.CloudEncoder(session, fields).encode(0, rows)
        assert reader.fixed_layout_rows(good[:-9]) is None        # truncated inside the data: rejected, not raised
        with pytest.raises(cv.RejectedMessageError) as err:
            reader.read(good[:-9])
        assert err.value.reason == 'layout'
    assert cv.CloudReader('', columns).fixed_layout_rows(good) is None     # no session: always deserialised


def test_header_stamp_read_off_the_bytes_equals_the_deserialised_stamp_in_both_byte_orders():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu, JointState

    for msg in (Imu(), JointState()):
        for ns in (0, 1, 1_734_000_000_123_456_789, 2**31 * 1_000_000_000 - 1):
            msg.header.stamp = cv.time_from_ns(ns)
            little = serialize_message(msg)
            assert little[1] == 1                              # rmw serialises little-endian CDR
            assert cv.header_stamp_ns(little) == ns
            sec, nanosec = divmod(ns, 1_000_000_000)
            big = b'\x00\x00\x00\x00' + sec.to_bytes(4, 'big', signed=True) + nanosec.to_bytes(4, 'big')
            assert cv.header_stamp_ns(big) == ns
    for bad, why in ((b'\x00\x01\x00\x00\x01', 'too short'),
                     (b'\x00\x01\x00\x00' + (0).to_bytes(4, 'little') + (10**9).to_bytes(4, 'little'),
                      'out of range')):
        with pytest.raises(cv.RejectedMessageError, match=why) as err:
            cv.header_stamp_ns(bad)
        assert err.value.reason == 'layout'
