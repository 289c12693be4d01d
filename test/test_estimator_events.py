"""The live estimator through several vehicle events: the node (its own process, real DDS, own domain and
namespace) follows ``bridge/crossing_start`` — each event's load restarts from the crossing's stamp — and
equals the offline filter run over the same samples with the same events to 1e-9; time is the stamps' only."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')

from sensor_msgs.msg import JointState  # noqa: E402
from test_estimator_node import LAB, RATE, SENSORS, G, _Driver, _node  # noqa: E402

from vbi_twin.analysis.estimate import Crossing, EstimateOptions, event_load, filter_setup, twin_input  # noqa: E402
from vbi_twin.model import kalman  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.conversions import time_from_ns  # noqa: E402
from vbi_twin.ros.exit_codes import domain_id_from_pid  # noqa: E402
from vbi_twin.ros.launcher import stop_processes  # noqa: E402
from vbi_twin.ros.node_support import level_int  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]     # 30–50 s each: real-time streams of 5.8 s
SPEED = 2.0
EVENTS_S = (0.0, 1.8, 3.6)        # twin time 0 of each crossing (the front contact enters then), filter time
LEAD = 64                         # samples of rest before the first event


def _record(n: int, seed: int = 5) -> np.ndarray:
    """(n, 2) deck accelerations of three lab-vehicle crossings at 2 m/s (the deck rings on between them),
    at 128 Hz from filter time −LEAD/128 s, 2 mm/s² noise."""
    from vbi_twin.analysis.synth import VehicleEvent, vehicle_record
    from vbi_twin.analysis.twin import load_built
    built = load_built(LAB, SPEED)
    lead_s = LEAD / RATE
    duration = n / RATE + 0.1
    acc = vehicle_record(built, [VehicleEvent(t + lead_s, SPEED) for t in EVENTS_S], duration)
    t_fine = np.arange(acc.shape[0]) * built.dt
    names = sorted(built.sensors)
    t = np.arange(n) / RATE
    z = np.column_stack([np.interp(t, t_fine, acc[:, names.index(s)]) for s in SENSORS])
    return z + np.random.default_rng(seed).normal(0.0, 0.002, z.shape)


class _EventDriver(_Driver):
    """Also publishes each event's ``bridge/crossing_start`` (stamp = its twin time 0) 0.4 s of samples ahead."""

    def __init__(self, domain: int, namespace: str, t0_ns: int, offset_ns: int) -> None:
        super().__init__(domain, [namespace], t0_ns)
        self.start_pub = self.node.create_publisher(JointState, f'{namespace}/{topics.CROSSING_START}',
                                                    topics.START_QOS)
        self.due = {max(1, int(round((t - 0.4) * RATE)) + LEAD): (i, offset_ns + int(round(t * 1e9)))
                    for i, t in enumerate(EVENTS_S)}

    def publish(self, ns: str, z: np.ndarray, k: int) -> None:
        if k in self.due:
            i, stamp = self.due.pop(k)
            msg = JointState()
            msg.header.stamp = time_from_ns(stamp)
            msg.name = ['event', 'more']
            msg.position = [float(i), 1.0]
            self.start_pub.publish(msg)
            self.spin(0.05)
        super().publish(ns, z, k)


@pytest.mark.timeout(180)
def test_live_estimator_follows_three_events_and_equals_the_offline_filter():
    n = LEAD + int(5.3 * RATE)
    z = _record(n)
    domain = (domain_id_from_pid() + 53) % 101 + 1
    namespace = f'/events{os.getpid()}'
    t0_ns = time.time_ns() + 100 * 1_000_000_000          # stamps ahead of ROS time: only the samples pace the filter
    offset_ns = t0_ns + LEAD * 1_000_000_000 // 128
    proc = _node(namespace, domain, offset_ns, f'speed:={SPEED!r}', 'diagnostics_period:=0.2')
    driver = _EventDriver(domain, namespace, t0_ns, offset_ns)
    try:
        driver.run({'estimator_node': proc}, {namespace: z + G}, n - 8)
    finally:
        driver.close()
        stop_processes({'estimator_node': proc}, signal.SIGINT, grace_s=10.0)
    assert proc.returncode == 130, proc.stdout.read()
    latest = {s.name: s for d in driver.diagnostics for s in d.status}
    values = {kv.key: kv.value for kv in latest['vbi_twin/estimator'].values}
    assert int(values['events']) == 3

    # offline: the node's model (the scenario's crossing at filter time 0) and each event's load from its step
    dt = 1 / RATE
    opts = EstimateOptions()
    setup = filter_setup(twin_input(LAB, Crossing(0.0, SPEED, 1.0, 'scenario'), dt), list(SENSORS), opts)
    loads = [event_load(LAB, setup, Crossing(t, SPEED, 1.0, 'event'), opts, on_grid=True) for t in EVENTS_S]
    events = {load.k0: load for load in loads}
    assert sorted(events) == [int(round(t / dt)) for t in EVENTS_S]
    # on the grid the load is the simulated one's (a crossing starting on a step): 3.6 s is 460.8 steps → 461
    simulated = event_load(LAB, setup, Crossing(461 * dt, SPEED, 1.0, 'event'), opts)
    assert simulated.k0 == 461
    assert np.allclose(simulated.u, events[461].u, rtol=0, atol=1e-12 * np.abs(simulated.u).max())
    rec = kalman.filter_record(setup.model, setup.load, z, np.full(2, 0.002**2), k0=-LEAD, events=events)
    offline = kalman.record_outputs(setup.model, setup.load, rec, smoothed=False, events=events)
    j = list(setup.points).index('midspan')
    rows, online_w, online_var = driver.online(namespace, offset_ns, LEAD)
    assert rows.size >= n - 10
    peak = np.abs(offline['w'][:, j]).max()
    assert np.max(np.abs(online_w - offline['w'][rows, j])) < 1e-9 * peak
    assert np.allclose(online_var, offline['w_var'][rows, j], rtol=1e-9, atol=0)
    # every event moved the deck: during each crossing (1.1 s) the filtered midspan deflection is 10× the rest's
    t = (rows - LEAD) * dt
    rest = np.abs(online_w[t < 0]).max()
    for t_event in EVENTS_S:
        during = (t >= t_event) & (t <= t_event + 1.2)
        assert np.abs(online_w[during]).max() > 10 * rest
    assert level_int(latest['vbi_twin/estimator'].level) == 0


GAUGE_SET = ('sensors=[{name: quarter_span, x: 0.54}, {name: midspan, x: 1.08}, '
             '{name: mid_strain, kind: strain, x: 1.08, z: -0.003}]')


class _GaugeDriver(_EventDriver):
    """Also publishes a midspan strain gauge (Vector3Stamped, vector.x) with the IMU samples (column 2)."""

    def __init__(self, domain: int, namespace: str, t0_ns: int, offset_ns: int) -> None:
        super().__init__(domain, namespace, t0_ns, offset_ns)
        from geometry_msgs.msg import Vector3Stamped
        self.gauge_pub = self.node.create_publisher(Vector3Stamped, f'{namespace}/gauge/mid_strain', topics.SENSOR_QOS)
        self.gauge_msg = Vector3Stamped()

    def publish(self, ns: str, z: np.ndarray, k: int) -> None:
        super().publish(ns, z[:, :2], k)
        msg = self.gauge_msg
        msg.header.stamp = time_from_ns(self.t0_ns + k * 1_000_000_000 // 128)
        msg.vector.x = float(z[k, 2])
        self.gauge_pub.publish(msg)


@pytest.mark.timeout(180)
def test_live_estimator_fuses_a_strain_gauge_as_offline():
    """The same three events with a midspan strain gauge fused beside the two IMUs (the same sensor kinds as
    ``bag estimate``): equal to the offline filter over the same samples to 1e-9."""
    from vbi_twin.analysis.synth import VehicleEvent, vehicle_record_with_gauges
    from vbi_twin.analysis.twin import load_built
    n = LEAD + int(5.3 * RATE)
    built = load_built(LAB, SPEED, [GAUGE_SET])
    acc, gauge = vehicle_record_with_gauges(built, [VehicleEvent(t + LEAD / RATE, SPEED) for t in EVENTS_S],
                                            n / RATE + 0.1)
    t_fine, t = np.arange(acc.shape[0]) * built.dt, np.arange(n) / RATE
    names = sorted(built.sensors)
    rng = np.random.default_rng(7)
    z = np.column_stack([np.interp(t, t_fine, acc[:, names.index(s)]) + rng.normal(0.0, 0.002, n) for s in SENSORS]
                        + [np.interp(t, t_fine, gauge[:, 0]) + rng.normal(0.0, 1e-7, n)])
    domain = (domain_id_from_pid() + 61) % 101 + 1
    namespace = f'/gauges{os.getpid()}'
    t0_ns = time.time_ns() + 100 * 1_000_000_000
    offset_ns = t0_ns + LEAD * 1_000_000_000 // 128
    proc = _node(namespace, domain, offset_ns, f'speed:={SPEED!r}', 'diagnostics_period:=0.2',
                 f'overrides:=["{GAUGE_SET}"]', "gauge_topics:=['gauge/mid_strain']", "gauge_sensors:=['mid_strain']",
                 'strain_noise_std:=1.0e-7')
    driver = _GaugeDriver(domain, namespace, t0_ns, offset_ns)
    imu = z.copy()
    imu[:, :2] += G
    try:
        driver.run({'estimator_node': proc}, {namespace: imu}, n - 8)
    finally:
        driver.close()
        stop_processes({'estimator_node': proc}, signal.SIGINT, grace_s=10.0)
    assert proc.returncode == 130, proc.stdout.read()
    latest = {s.name: s for d in driver.diagnostics for s in d.status}
    strain = {kv.key: kv.value for kv in latest['vbi_twin/estimator/mid_strain'].values}
    assert int(strain['fused']) >= n - 10

    dt = 1 / RATE
    opts = EstimateOptions(overrides=(GAUGE_SET,))
    twin = twin_input(LAB, Crossing(0.0, SPEED, 1.0, 'scenario'), dt, (GAUGE_SET,))
    setup = filter_setup(twin, list(SENSORS), opts, ['mid_strain'])
    events = {load.k0: load for load in (event_load(LAB, setup, Crossing(t, SPEED, 1.0, 'event'), opts, on_grid=True)
                                         for t in EVENTS_S)}
    r = np.array([0.002**2, 0.002**2, 1e-14])
    rec = kalman.filter_record(setup.model, setup.load, z, r, k0=-LEAD, events=events)
    offline = kalman.record_outputs(setup.model, setup.load, rec, smoothed=False, events=events)
    j = list(setup.points).index('midspan')
    rows, online_w, online_var = driver.online(namespace, offset_ns, LEAD)
    assert rows.size >= n - 10
    peak = np.abs(offline['w'][:, j]).max()
    assert np.max(np.abs(online_w - offline['w'][rows, j])) < 1e-9 * peak
    assert np.allclose(online_var, offline['w_var'][rows, j], rtol=1e-9, atol=0)
