"""The monitor's live OMA: external IMU samples (real CDR) through monitor_node's callback, the modes
published on monitor/modes to a real subscriber, and the health status on /diagnostics' list."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from vbi_twin.ros.node_support import domain_id_from_pid  # noqa: E402

os.environ['ROS_DOMAIN_ID'] = str((domain_id_from_pid() + 37) % 101 + 1)

from rclpy.parameter import Parameter  # noqa: E402
from rostools import ros_nodes  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

pytestmark = [pytest.mark.ros]
SCENARIO = str(Path(__file__).resolve().parents[1] / 'config' / 'ss25_sprung_mass.yaml')
THREE_IMUS = 'sensors=[{name: a_quarter, x: 6.25}, {name: b_mid, x: 12.5}, {name: c_three_quarter, x: 18.75}]'


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_monitor_publishes_the_modes_of_rolling_windows():
    from vbi_twin.analysis.synth import ambient_record
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.bags.cdr import encode_imu_batch
    from vbi_twin.ros import topics
    from vbi_twin.ros.monitor_node import MonitorNode
    built = load_built(SCENARIO, overrides=[THREE_IMUS])
    rate, seconds = 100.0, 130.0
    n = int(rate * seconds)
    acc = ambient_record(built, n, rate, 5e-3, np.random.default_rng(1))
    acc += np.random.default_rng(2).normal(0, 2e-3, acc.shape)
    names = sorted(built.sensors)
    imu_topics = [f'bridge/imu/{s}' for s in names]
    stamps = 1_765_000_000 * 10**9 + np.rint(np.arange(n) * 1e9 / rate).astype(np.int64)
    with ros_nodes() as nodes:
        monitor = nodes.add(MonitorNode(built, parameter_overrides=[
            Parameter('scenario', value=SCENARIO), Parameter('external_imu_topics', value=imu_topics),
            Parameter('external_imu_sensors', value=names), Parameter('oma_window_s', value=120.0),
            Parameter('oma_step_s', value=10.0)], context=nodes.context,
            cli_args=['--ros-args', '-r', '__ns:=/oma_test']))
        listener = nodes.add(rclpy_node('oma_listener', nodes.context))
        got: list[Float64MultiArray] = []
        listener.create_subscription(Float64MultiArray, '/oma_test/' + topics.MODES, got.append, topics.MODES_QOS)
        payloads = [encode_imu_batch(stamps, np.column_stack([np.zeros((n, 2)), acc[:, j] + 9.80665]), names[j])
                    for j in range(3)]
        for k in range(n):
            for j, topic in enumerate(monitor.external):
                monitor._on_external(topic, payloads[j][k])
        status = {name: (level, message, values) for name, level, message, values, _ in monitor._levels()}
        nodes.spin_for(2.0)
        assert monitor.rejected.total == 0
        level, message, values = status['oma_test/monitor: modes']   # <namespace>/monitor: modes
        assert level == 0, message                         # no reference chart: modes only, OK
        assert len(got) == 2                                # windows ending at 120 s and 130 s of stream
        msg = got[-1]
        assert [d.label for d in msg.layout.dim] == ['mode', 'frequency_hz,damping_ratio']
        f = np.array(msg.data[0::2])
        truth = built.bridge.frequencies_hz[:3]
        assert np.all(np.abs(f / truth - 1) < 0.01), f
        assert all(0 < z < 0.1 for z in msg.data[1::2])
        assert math.isclose(float(values['f1_hz']), f[0], rel_tol=1e-5)


def rclpy_node(name, context):
    from rclpy.node import Node
    return Node(name, context=context, namespace='/oma_test')
