"""The live twin's session objects, without DDS: the append-only event log and the recording's time base.

- ``EventLog`` (``events.jsonl``): one line per event, on disk when ``append`` returns; a process killed in the
  middle of a write leaves a partial last line, which the reader drops (the events before it are all there);
- ``TwinRecording``: messages before the time base wait and are then placed; a co-simulation (stamps k·dt
  from 0) is logged from the wall-clock instant of its start, so the bag does not start in 1970, while every
  message keeps its own stamp; a zero stamp and one before the twin's step 0 are counted, not kept.
"""

from __future__ import annotations

import math

import pytest

pytest.importorskip('rclpy')

from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.conversions import time_from_ns  # noqa: E402
from vbi_twin.ros.live_compare import EventLog  # noqa: E402
from vbi_twin.ros.recording import TwinRecording  # noqa: E402


def _imu(stamp_ns: int, z: float) -> bytes:
    msg = Imu()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.linear_acceleration.z = z
    return serialize_message(msg)


def test_event_log_keeps_every_closed_event_when_killed_mid_write(tmp_path):
    path = tmp_path / 'out' / 'events.jsonl'
    log = EventLog(str(path))
    for i in range(3):
        log.append({'session': 's', 'index': i, 'daf': 1.0 + i / 10, 'latency_s': math.nan})
    with open(path, 'ab') as handle:          # a kill in the middle of the fourth line
        handle.write(b'{"session":"s","index":3,"da')
    events = EventLog.read(str(path))
    assert [e['index'] for e in events] == [0, 1, 2]
    assert events[1]['daf'] == pytest.approx(1.1) and events[0]['latency_s'] is None   # NaN: null
    EventLog(str(path)).append({'session': 't', 'index': 0})   # a later run appends: its line stays whole
    assert [(e['session'], e['index']) for e in EventLog.read(str(path))] == [('s', 0), ('s', 1), ('s', 2), ('t', 0)]


def test_recording_logs_a_cosimulation_from_its_start_date_and_keeps_the_stamps(tmp_path):
    from rosbags.rosbag2 import Reader

    start_ns = 1_797_000_000_000_000_000
    rec = TwinRecording(str(tmp_path / 'bag'), 'test', 'unit')
    qos = [topics.bag_qos(topics.STATE_QOS)]
    rec.write('/ns/bridge/imu/midspan', 'sensor_msgs/msg/Imu', _imu(0, 0.5), qos)        # waits for the base
    assert rec.count == 0
    rec.set_time_base(0, log_offset_ns=start_ns)
    for k in range(1, 4):
        rec.write('/ns/bridge/imu/midspan', 'sensor_msgs/msg/Imu', _imu(k * 1_000_000, 0.5 + k), qos)
    assert rec.count == 4 and rec.skipped_before_start == 0        # step 0 is stamped 0 in a co-simulation
    rec.close()
    with Reader(tmp_path / 'bag') as reader:
        got = [(t, data) for _, t, data in reader.messages()]
    assert [t for t, _ in got] == [start_ns, start_ns + 1_000_000, start_ns + 2_000_000, start_ns + 3_000_000]
    assert got[2][1] == _imu(2_000_000, 2.5)                   # the message itself untouched: stamp k·dt


def test_recording_moves_external_sensors_onto_the_twins_time_base(tmp_path):
    from rosbags.rosbag2 import Reader

    rec = TwinRecording(str(tmp_path / 'bag'), 'test', 'unit')
    qos = [topics.bag_qos(topics.SENSOR_QOS)]
    epoch, offset = 5_000_000_000, 1_797_000_000_000_000_000        # twin step 0 at 5 s; sensor's own clock
    rec.set_time_base(epoch, external_shift_ns=offset - epoch)
    rec.write('/site/imu', 'sensor_msgs/msg/Imu', _imu(offset + 250_000_000, 9.8), qos, external=True)
    rec.write('/site/imu', 'sensor_msgs/msg/Imu', _imu(offset - 250_000_000, 9.8), qos, external=True)  # before
    rec.close()
    with Reader(tmp_path / 'bag') as reader:
        assert [t for _, t, _ in reader.messages()] == [epoch + 250_000_000]
    assert rec.summary()['skipped_before_start'] == 1 and rec.summary()['topics'] == ['/site/imu']


def test_live_recording_drops_zero_stamps(tmp_path):
    rec = TwinRecording(str(tmp_path / 'bag'), 'test', 'unit')
    now = 1_797_000_000_000_000_000
    rec.set_time_base(now - 120 * 10**9)                 # live: ROS time less the sample buffer
    rec.write('/site/imu', 'sensor_msgs/msg/Imu', _imu(0, 9.8), [topics.bag_qos(topics.SENSOR_QOS)])
    rec.write('/site/imu', 'sensor_msgs/msg/Imu', _imu(now, 9.8), [topics.bag_qos(topics.SENSOR_QOS)])
    rec.close()
    assert rec.count == 1 and rec.skipped_before_start == 1
