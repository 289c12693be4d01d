"""The twin's decimated outputs over real DDS: every message at its rate, with the in-process crossing's values.

The bridge and vehicle compute the values of a block's decimated outputs at once and write them into
messages serialised once; this checks what a subscriber receives, topic by topic, against
``vbi-twin simulate``'s history of the same crossing (to round-off): ``/clock``, ``bridge/modal_state``,
``bridge/contact_state``, ``bridge/imu/<sensor>``, ``bridge/deck_field``, ``vehicle/position`` and
``vehicle/imu`` — the steps published (every N-th and the last) and the message contents.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')


import rclpy  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.experimental.events_executor import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from rostools import modal_state_probe, ros_nodes  # noqa: E402
from sensor_msgs.msg import Imu, JointState, PointCloud2  # noqa: E402

from vbi_twin.errors import FieldError  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.bridge_node import FIELD_COLUMNS, BridgeNode  # noqa: E402
from vbi_twin.ros.conversions import ns_from_time, read_cloud  # noqa: E402
from vbi_twin.ros.monitor_node import MonitorNode  # noqa: E402
from vbi_twin.ros.vehicle_node import VehicleNode  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
pytestmark = [pytest.mark.ros]


class _Probe(Node):
    """Subscribes to every decimated output and keeps (step, values) per topic."""

    def __init__(self, context, dt: float, sensors) -> None:
        super().__init__('probe', context=context)
        self.dt = dt
        self.got: dict[str, list] = {}
        q = topics.STATE_QOS
        self._sub(Clock, topics.CLOCK, lambda m: (m.clock, []), topics.CLOCK_QOS)
        self._sub(JointState, topics.MODAL_STATE, lambda m: (m.header.stamp, [m.position, m.velocity, m.effort]), q)
        self._sub(JointState, topics.CONTACT_STATE, lambda m: (m.header.stamp, [m.position, m.velocity, m.effort]), q)
        for s in sensors:
            self._sub(Imu, topics.virtual_imu_topic(s), lambda m: (m.header.stamp, [m.linear_acceleration.z]), q)
        self._sub(PointCloud2, topics.DECK_FIELD, lambda m: (m.header.stamp, [read_cloud(m, FIELD_COLUMNS)]), q)
        self._sub(PointStamped, topics.VEHICLE_POSITION,
                  lambda m: (m.header.stamp, [m.point.x, m.point.y, m.point.z]), q)
        self._sub(Imu, topics.VEHICLE_IMU, lambda m: (m.header.stamp, [
            m.linear_acceleration.z, m.angular_velocity.x, m.angular_velocity.y]), q)

    def _sub(self, msg_type, topic: str, read, qos) -> None:
        rows = self.got.setdefault(topic, [])

        def take(msg) -> None:
            stamp, values = read(msg)
            rows.append((round(ns_from_time(stamp) / (self.dt * 1e9)), [np.asarray(v, float) for v in values]))

        self.create_subscription(msg_type, topic, take, qos)

    def steps(self, topic: str) -> np.ndarray:
        return np.array([k for k, _ in self.got[topic]])

    def values(self, topic: str, i: int) -> np.ndarray:
        return np.array([v[i] for _, v in self.got[topic]])


def _decimated_steps(built, decimation: int) -> np.ndarray:
    """Steps of a decimated output: every ``decimation``-th and the last."""
    return np.union1d(np.arange(0, built.n_steps + 1, decimation), [built.n_steps])


@pytest.mark.timeout(180)
def test_every_decimated_output_carries_the_in_process_values_at_its_rate():
    built = build(load_scenario(LAB))
    ref = run(built).result
    context = Context()
    rclpy.init(context=context)
    common = [Parameter('scenario', value=LAB), Parameter('session', value='outputs_test')]
    sim = [Parameter('use_sim_time', value=True)]
    nodes = []
    try:
        monitor = MonitorNode(built, parameter_overrides=common + sim, context=context)
        bridge = BridgeNode(built, parameter_overrides=common, context=context)
        vehicle = VehicleNode(built, parameter_overrides=common + sim, context=context)
        probe = _Probe(context, built.dt, list(built.sensors))
        nodes = [monitor, bridge, vehicle, probe]
        executor = EventsExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        executor.spin_until_future_complete(monitor.done, timeout_sec=90)
        for _ in range(20):                                  # the last messages to the probe
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        assert monitor.summary['complete']
        v = bridge.values
        p = probe
        assert np.array_equal(p.steps(topics.CLOCK), _decimated_steps(built, v['clock_decimation']))
        k = _decimated_steps(built, v['state_decimation'])
        for topic in (topics.MODAL_STATE, topics.CONTACT_STATE):
            assert np.array_equal(p.steps(topic), k), topic
        for i, want in enumerate((ref.xi, ref.xi_dot, ref.xi_ddot)):
            got = p.values(topics.MODAL_STATE, i)
            assert np.max(np.abs(got - want[k])) <= 1e-9 * np.max(np.abs(want)), i
        w = p.values(topics.CONTACT_STATE, 0)
        assert np.max(np.abs(w[1:] - ref.contact_deck_w[k][1:])) <= 1e-9 * np.max(np.abs(ref.contact_deck_w))
        q = p.values(topics.CONTACT_STATE, 2)
        assert np.max(np.abs(q - ref.contact_force[k])) <= 1e-9 * np.max(ref.contact_force)
        k_imu = _decimated_steps(built, v['imu_decimation'])
        for name, (x, y) in built.sensors.items():
            topic = topics.virtual_imu_topic(name)
            assert np.array_equal(p.steps(topic), k_imu), topic
            phi = built.bridge.shapes.values(np.array([x]), np.array([y]))[0]
            want = ref.xi_ddot[k_imu] @ phi + built.gravity
            assert np.max(np.abs(p.values(topic, 0) - want)) <= 1e-9 * np.max(np.abs(ref.xi_ddot[k_imu] @ phi))
        k_field = _decimated_steps(built, v['field_decimation'])
        assert np.array_equal(p.steps(topics.DECK_FIELD), k_field)
        field = p.values(topics.DECK_FIELD, 0)                        # (steps, nodes, 5)
        node_x = built.bridge.shapes.node_x
        phi = built.bridge.shapes.values(node_x, np.zeros_like(node_x))
        assert np.array_equal(field[:, :, 0], np.broadcast_to(node_x, field.shape[:2])) and not field[:, :, 1].any()
        for c, want in zip((2, 3, 4), (ref.xi, ref.xi_dot, ref.xi_ddot), strict=True):
            assert np.max(np.abs(field[:, :, c] - want[k_field] @ phi.T)) <= 1e-9 * np.max(np.abs(want @ phi.T)) * 10
        k_veh = _decimated_steps(built, vehicle.values['output_decimation'])
        for topic in (topics.VEHICLE_POSITION, topics.VEHICLE_IMU):
            assert np.array_equal(p.steps(topic), k_veh), topic
        path = built.traffic.paths[0]
        assert np.array_equal(p.values(topics.VEHICLE_POSITION, 0), path.position(k_veh * built.dt))
        assert np.all(p.values(topics.VEHICLE_POSITION, 1) == path.y)
        dofs = built.traffic.vehicles[0].body_dofs
        d_scale = np.max(np.abs(ref.vehicle_d))
        assert np.max(np.abs(p.values(topics.VEHICLE_POSITION, 2) - ref.vehicle_d[k_veh, dofs['bounce']])) \
            <= 1e-9 * d_scale
        a_z = ref.vehicle_a[k_veh, dofs['bounce']] + built.gravity
        assert np.max(np.abs(p.values(topics.VEHICLE_IMU, 0) - a_z)) <= 1e-9 * np.max(np.abs(ref.vehicle_a))
        assert np.max(np.abs(p.values(topics.VEHICLE_IMU, 1) - ref.vehicle_v[k_veh, dofs['roll']])) <= 1e-9
        assert np.max(np.abs(p.values(topics.VEHICLE_IMU, 2) + ref.vehicle_v[k_veh, dofs['pitch']])) <= 1e-9
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


def _twin(nodes, built, session: str, **bridge_params) -> tuple[MonitorNode, BridgeNode, VehicleNode]:
    """Monitor, bridge (with ``bridge_params``) and vehicle of the lab beam, added to ``nodes``."""
    common = [Parameter('scenario', value=LAB), Parameter('session', value=session)]
    extra = [Parameter(k, value=v) for k, v in bridge_params.items()]
    monitor = nodes.add(MonitorNode(built, parameter_overrides=common, context=nodes.context))
    bridge = nodes.add(BridgeNode(built, parameter_overrides=common + extra, context=nodes.context))
    vehicle = nodes.add(VehicleNode(built, parameter_overrides=common, context=nodes.context))
    return monitor, bridge, vehicle


@pytest.mark.timeout(180)
def test_an_output_is_sent_only_while_subscribed_and_a_late_subscriber_gets_the_rest():
    """Nobody subscribes to the deck field, the virtual IMUs, /clock or the vehicle outputs: none is sent.
    ``bridge/modal_state`` gains a subscriber halfway through the crossing: from then on every decimated
    step reaches it (a contiguous run up to the last step, the in-process values), and the bridge sent
    exactly what it received."""
    built = build(load_scenario(LAB))
    outcome = run(built)
    ref = outcome.result
    with ros_nodes() as nodes:
        monitor, bridge, vehicle = _twin(nodes, built, 'gate_test')
        deadline = time.monotonic() + 90
        while bridge.step < built.n_steps // 2 and time.monotonic() < deadline:
            nodes.executor.spin_once(timeout_sec=0.05)
        assert bridge.step < built.n_steps, 'the crossing ended before the late subscriber joined'
        got = modal_state_probe(nodes, built.dt, 'late_probe')
        nodes.spin_until_done(monitor)
        assert monitor.summary['complete']
        assert monitor.summary['daf'] == pytest.approx(outcome.daf, rel=1e-9)
        for stream in (bridge.stream_field, bridge.stream_clock, bridge.stream_contact, *bridge.stream_imu,
                       *(s for out in vehicle.outputs for s in (out.position, out.imu))):
            assert stream.sent == 0, stream.topic
        steps = np.array([k for k, _ in got])
        expected = _decimated_steps(built, bridge.values['state_decimation'])
        assert steps.size > 0 and steps[0] > 0
        assert np.array_equal(steps, expected[expected >= steps[0]])
        assert bridge.stream_modal.sent == steps.size
        xi = np.array([v for _, v in got])
        assert np.max(np.abs(xi - ref.xi[steps])) <= 1e-9 * np.max(np.abs(ref.xi))


@pytest.mark.timeout(180)
def test_await_subscribers_holds_step_0_until_the_subscriber_comes_and_it_gets_every_step():
    built = build(load_scenario(LAB))
    ref = run(built).result
    with ros_nodes() as nodes:
        with pytest.raises(FieldError, match='await_subscribers'):
            BridgeNode(built, parameter_overrides=[Parameter('scenario', value=LAB), Parameter(
                'await_subscribers', value=['bridge/modal state'])], context=nodes.context)
        monitor, bridge, _ = _twin(nodes, built, 'wait_test', await_subscribers=[topics.MODAL_STATE])
        nodes.spin_for(2.0)
        assert bridge.step == -1 and bridge.stream_modal.sent == 0
        got = modal_state_probe(nodes, built.dt)
        nodes.spin_until_done(monitor)
        assert monitor.summary['complete']
        steps = np.array([k for k, _ in got])
        assert np.array_equal(steps, _decimated_steps(built, bridge.values['state_decimation']))
        xi = np.array([v for _, v in got])
        assert np.max(np.abs(xi - ref.xi[steps])) <= 1e-9 * np.max(np.abs(ref.xi))


@pytest.mark.timeout(240)
@pytest.mark.parametrize('processes', [False, True], ids=['one_process', 'processes'])
def test_a_dashboard_in_another_process_gets_every_output_of_a_whole_crossing(tmp_path, processes):
    """A dashboard subscribed to every streamed output first, ``vbi-twin twin`` (in one process, and one
    process per node) started after it with those topics in ``await_subscribers``: the twin completes, and the
    dashboard counts every decimated message of the crossing on every topic (the vehicle's too: the vehicle
    holds the start until its own publishers have matched the dashboard)."""
    from vbi_twin.ros.params import BRIDGE, VEHICLE

    built = build(load_scenario(LAB))
    defaults = {name: p.default for name, p in {**BRIDGE, **VEHICLE}.items()}

    def every(decimation: int) -> int:
        return len(_decimated_steps(built, decimation))

    outputs = {topics.MODAL_STATE: (JointState, every(defaults['state_decimation'])),
               topics.CONTACT_STATE: (JointState, every(defaults['state_decimation'])),
               topics.DECK_FIELD: (PointCloud2, every(defaults['field_decimation'])),
               topics.VEHICLE_POSITION: (PointStamped, every(defaults['output_decimation'])),
               topics.VEHICLE_IMU: (Imu, every(defaults['output_decimation'])),
               **{topics.virtual_imu_topic(s): (Imu, every(defaults['imu_decimation'])) for s in built.sensors}}
    ns = topics.twin_namespace(built.scenario.name)
    params = tmp_path / 'dashboard.params.yaml'
    awaited = '  ros__parameters:\n    await_subscribers: [' + ', '.join(outputs) + ']\n'
    # both nodes hold the start: the bridge until every topic has a subscriber in the graph, the vehicle until
    # its own publishers have matched them (a publisher matches later than the graph shows the subscriber)
    params.write_text('/**/bridge_node:\n' + awaited + '/**/vehicle_node:\n' + awaited)
    context = Context()
    rclpy.init(context=context)
    dashboard = Node('dashboard', context=context)
    counts = dict.fromkeys(outputs, 0)
    for topic, (msg_type, _) in outputs.items():
        dashboard.create_subscription(msg_type, f'{ns}/{topic}', lambda _d, t=topic: counts.__setitem__(
            t, counts[t] + 1), topics.STATE_QOS, raw=True)
    executor = EventsExecutor(context=context)
    executor.add_node(dashboard)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    twin = subprocess.Popen([sys.executable, '-m', 'vbi_twin.cli', 'twin', LAB, '--params-file', str(params),
                             '--json', '--out', str(tmp_path / 'out'), '--timeout', '120']
                            + (['--processes'] if processes else []),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 150
        while twin.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        for _ in range(20):
            executor.spin_once(timeout_sec=0.05)
        out, err = twin.communicate(timeout=30)
    finally:
        if twin.poll() is None:
            twin.kill()
        executor.shutdown()
        dashboard.destroy_node()
        rclpy.try_shutdown(context=context)
    assert twin.returncode == 0, err[-2000:]
    assert json.loads(out)['complete']
    assert counts == {t: n for t, (_, n) in outputs.items()}
