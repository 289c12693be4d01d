"""Strain gauges and displacement sensors over real DDS: the bridge node publishes each on its topic
(``bridge/strain/<name>`` Vector3Stamped vector.x, ``bridge/displacement/<name>`` PointStamped point.z) with the
in-process crossing's readings (``CrossingOutcome.gauge_history``, the omitted modes' static share included)."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip('rclpy')

from vbi_twin.ros.node_support import domain_id_from_pid  # noqa: E402

os.environ['ROS_DOMAIN_ID'] = str(domain_id_from_pid())

from geometry_msgs.msg import PointStamped, Vector3Stamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rostools import ros_nodes  # noqa: E402
from test_gauges import EI, C, L, P, _scenario  # noqa: E402

from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.bridge_node import BridgeNode  # noqa: E402
from vbi_twin.ros.conversions import ns_from_time  # noqa: E402
from vbi_twin.ros.monitor_node import MonitorNode  # noqa: E402
from vbi_twin.ros.vehicle_node import VehicleNode  # noqa: E402
from vbi_twin.scenario import build, run, scenario_from_mapping  # noqa: E402

pytestmark = [pytest.mark.ros]


@pytest.mark.timeout(180)
def test_bridge_publishes_strain_and_displacement_with_the_in_process_readings(tmp_path):
    from vbi_twin.scenario.loader import write_scenario
    data = _scenario(speed=4.0)
    path = str(write_scenario(data, tmp_path / 'girder.yaml'))
    built = build(scenario_from_mapping(data))
    outcome = run(built)
    want = outcome.gauge_history()
    got: dict[str, list] = {'strain': [], 'displacement': []}
    frames: set[str] = set()
    with ros_nodes() as nodes:
        probe = nodes.add(Node('gauge_probe', context=nodes.context))

        def keep(kind, value):
            def take(msg):
                frames.add(msg.header.frame_id)
                got[kind].append((round(ns_from_time(msg.header.stamp) / (built.dt * 1e9)), value(msg)))
            return take
        probe.create_subscription(Vector3Stamped, topics.deck_sensor_topic('strain', 'midspan_strain'),
                                  keep('strain', lambda m: (m.vector.x, m.vector.y, m.vector.z)), topics.STATE_QOS)
        probe.create_subscription(PointStamped, topics.deck_sensor_topic('displacement', 'midspan_disp'),
                                  keep('displacement', lambda m: (m.point.z, m.point.x, m.point.y)), topics.STATE_QOS)
        common = [Parameter('scenario', value=path), Parameter('session', value='gauges_test')]
        monitor = nodes.add(MonitorNode(built, parameter_overrides=common, context=nodes.context))
        bridge = nodes.add(BridgeNode(built, parameter_overrides=common, context=nodes.context))
        nodes.add(VehicleNode(built, parameter_overrides=common, context=nodes.context))
        nodes.spin_until_done(monitor)
        assert monitor.summary['complete']
        decimation = bridge.values['imu_decimation']
    expected = np.union1d(np.arange(0, built.n_steps + 1, decimation), [built.n_steps])
    assert frames == {'strain_midspan_strain', 'displacement_midspan_disp'}
    for j, kind in enumerate(('strain', 'displacement')):
        steps = np.array([k for k, _ in got[kind]])
        values = np.array([v for _, v in got[kind]])
        assert np.array_equal(steps, expected), kind
        assert not values[:, 1:].any()                       # only the documented component carries the reading
        scale = np.max(np.abs(want[:, j]))
        assert np.max(np.abs(values[:, 0] - want[steps, j])) <= 1e-9 * scale, kind
    # and what the bridge published peaks where statics says (4 m/s: a DAF of a few %)
    assert np.max([v[0] for _, v in got['strain']]) == pytest.approx(-C * P * L / 4 / EI, rel=0.05)
