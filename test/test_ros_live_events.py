"""The live twin on ROS time beside IMUs stamped by their drivers (wall clock), with real nodes and DDS.

A test node plays two IMU drivers at 128 Hz: each message is stamped with the wall clock when it is sent
and carries the deck acceleration of a 25 m beam crossed by a sprung mass at chosen wall-clock instants
(``vbi_twin.analysis.synth.vehicle_record``: the deck in free vibration between vehicles, no position topic),
plus 3 mm/s² of sensor noise and g (REP 145). The twin (``vbi-twin twin --trigger ...``, its own process
tree) must find each vehicle, run its crossing from the entry instant, and compare:

- ``--trigger TOPIC``: an axle detector publishes a ``geometry_msgs/PointStamped`` stamped at each entry;
  two vehicles, one after the other;
- ``--trigger auto``: the streaming event detector finds the vehicle in the IMU stream itself;
- a silent external IMU is STALE or ERROR on /diagnostics and in the summary, never OK.

Each test runs on its own ROS_DOMAIN_ID (derived from the pid) and destroys its nodes.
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
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from vbi_twin.analysis.synth import VehicleEvent, vehicle_record  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.conversions import time_from_ns  # noqa: E402
from vbi_twin.ros.launcher import stop_processes  # noqa: E402
from vbi_twin.ros.node_support import level_int  # noqa: E402
from vbi_twin.scenario import build, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SS25 = str(ROOT / 'config' / 'ss25_sprung_mass.yaml')
LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def _env() -> dict[str, str]:
    """The environment of a twin subprocess, read when it starts (ROS_DOMAIN_ID as this process has it now)."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


CLI = [sys.executable, '-m', 'vbi_twin.cli']
RATE_HZ = 128.0
NOISE = 3e-3
G = 9.80665
pytestmark = [pytest.mark.ros]


class FieldSensors(Node):
    """Two IMU drivers (wall-clock stamps) and an optional axle detector, for vehicles entering at
    ``entries`` s after ``t0_ns`` (wall clock)."""

    def __init__(self, context, entries: list[float], duration_s: float, axle_topic: str | None) -> None:
        super().__init__('field_sensors', context=context)
        built = build(load_scenario(SS25))
        speed = float(built.traffic.paths[0].speed)
        self.dt = built.dt
        self.sensors = sorted(built.sensors)
        self.acc = vehicle_record(built, [VehicleEvent(t, speed) for t in entries], duration_s)
        self.entries = list(entries)
        self.rng = np.random.default_rng(7)
        self.pubs = {s: self.create_publisher(Imu, f'/site/imu/{s}', topics.SENSOR_QOS) for s in self.sensors}
        self.axle = self.create_publisher(PointStamped, axle_topic, 10) if axle_topic else None
        self.t0_ns: int | None = None          # the record starts once the twin listens (see start)
        self.sent_axles = 0
        self.samples = 0
        self.create_timer(1.0 / RATE_HZ, self._tick)

    def entry_ns(self, i: int) -> int:
        return self.t0_ns + round(self.entries[i] * 1e9)

    def start_when_heard(self) -> None:
        """Start the record (t = 0 now) once the twin subscribes to the IMUs (and the axle detector)."""
        listening = all(self.count_subscribers(f'/site/imu/{s}') for s in self.sensors)
        if self.axle is not None:
            listening = listening and self.count_subscribers(self.axle.topic_name) > 0
        if self.t0_ns is None and listening:
            self.t0_ns = time.time_ns()

    def _tick(self) -> None:
        now = time.time_ns()
        self.start_when_heard()
        k = int((now - self.t0_ns) * 1e-9 / self.dt) if self.t0_ns is not None else 0   # at rest before
        if k >= self.acc.shape[0]:
            return
        for j, sensor in enumerate(self.sensors):
            msg = Imu()
            msg.header.stamp = time_from_ns(now)
            msg.header.frame_id = f'imu_{sensor}'
            msg.orientation_covariance[0] = -1.0
            msg.linear_acceleration.z = float(self.acc[k, j] + G + NOISE * self.rng.standard_normal())
            self.pubs[sensor].publish(msg)
        self.samples += 1
        while self.axle is not None and self.t0_ns is not None and self.sent_axles < len(self.entries) and \
                now >= self.entry_ns(self.sent_axles):
            msg = PointStamped()
            msg.header.stamp = time_from_ns(self.entry_ns(self.sent_axles))     # the detector's own stamp
            msg.header.frame_id = 'axle_detector'
            self.axle.publish(msg)
            self.sent_axles += 1


def _run_live(tmp_path: Path, entries: list[float], duration_s: float, trigger: str, timeout_s: float,
              axle_topic: str | None = None) -> tuple[dict, FieldSensors, subprocess.CompletedProcess]:
    """The field sensors in this process, ``vbi-twin twin --trigger`` beside them; its JSON and stderr."""
    context = Context()
    rclpy.init(context=context)
    field = FieldSensors(context, entries, duration_s, axle_topic)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(field)
    cmd = CLI + ['twin', SS25, '--trigger', trigger, '--max-events', str(len(entries)), '--event-tail', '2',
                 '--external-imu', '/site/imu/midspan=midspan', '--external-imu', '/site/imu/quarter_span=quarter_span',
                 '--json', '--out', str(tmp_path / 'out'), '--timeout', str(timeout_s)]
    twin = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.monotonic() + timeout_s + 10
        while twin.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.002)
        out, err = twin.communicate(timeout=20)
    finally:
        if twin.poll() is None:
            stop_processes({'twin': twin})
        executor.shutdown()
        field.destroy_node()
        rclpy.try_shutdown(context=context)
    assert twin.returncode == 0, (field.sent_axles, field.samples, err[-3000:])
    return json.loads(out), field, subprocess.CompletedProcess(cmd, twin.returncode, out, err)


def _check_event(event: dict, entry_ns: int, min_correlation: float, max_nrmse: float) -> None:
    window = (1.0 + 2.0) * RATE_HZ                       # the crossing (1 s) and the 2 s tail, at 128 Hz
    for sensor in ('midspan', 'quarter_span'):
        ext = event['external'][sensor]
        assert ext['pairs'] >= 0.9 * window, ext
        assert ext['correlation'] >= min_correlation, ext
        assert ext['nrmse'] <= max_nrmse, ext
        assert abs(ext['bias_m_s2']) < 2e-3                 # gravity and time bases handled (REP 145, ROS time)
    assert abs(event['t_enter_s'] - entry_ns * 1e-9) < 0.1


@pytest.mark.timeout(120)
def test_trigger_topic_runs_one_crossing_per_vehicle_on_ros_time(tmp_path):
    entries = [3.0, 7.0]
    summary, field, _ = _run_live(tmp_path, entries, 17.0, '/site/axle', 60.0, axle_topic='/site/axle')
    assert summary['twin']['exit_code'] == 0 and summary['complete'] and summary['n_events'] == 2
    assert field.sent_axles == 2
    for i, event in enumerate(summary['events']):
        assert event['index'] == i and event['trigger'] == '/site/axle'
        # the entry instant is exact (the detector's stamp): the twin is the record's own model
        assert event['t_enter_s'] == pytest.approx(field.entry_ns(i) * 1e-9, abs=field.dt)
        _check_event(event, field.entry_ns(i), 0.99, 0.1)
    written = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert written['events'] == summary['events']


@pytest.mark.timeout(150)
def test_trigger_auto_finds_the_vehicle_in_the_imu_stream(tmp_path):
    entries = [5.0]
    summary, field, _ = _run_live(tmp_path, entries, 30.0, 'auto', 80.0)
    assert summary['complete'] and summary['n_events'] == 1
    event = summary['events'][0]
    assert event['trigger'] == 'auto' and event['detected']['t_start_s'] > 0
    # the detector's entry guess (its onset) is within a few frames of the true entry
    _check_event(event, field.entry_ns(0), 0.8, 0.7)


@pytest.mark.timeout(90)
def test_silent_external_imu_is_stale_or_error_never_ok(tmp_path):
    context = Context()
    rclpy.init(context=context)
    watcher = Node('diag_watcher', context=context)
    seen: dict[str, list[int]] = {}
    names: set[str] = set()

    def on_diag(msg: DiagnosticArray) -> None:
        names.update(st.name for st in msg.status)
        for st in msg.status:
            if 'measured vs twin' in st.name:
                seen.setdefault(st.name, []).append(level_int(st.level))

    watcher.create_subscription(DiagnosticArray, '/diagnostics', on_diag, topics.DIAGNOSTICS_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(watcher)
    params = tmp_path / 'diag.params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    diagnostics_period: 0.1\n')
    twin = subprocess.Popen(CLI + ['twin', LAB, '--realtime', '--set', 'simulation.duration=4.0', '--external-imu',
                                   '/site/imu/silent=midspan', '--params-file', str(params), '--json', '--out',
                                   str(tmp_path / 'out')],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.monotonic() + 60
        while twin.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        out, err = twin.communicate(timeout=20)
    finally:
        if twin.poll() is None:
            stop_processes({'twin': twin})
        executor.shutdown()
        watcher.destroy_node()
        rclpy.try_shutdown(context=context)
    summary = json.loads(out)
    levels = seen.get('vbi_twin/monitor: midspan measured vs twin', [])
    assert levels and all(level >= 2 for level in levels), (levels, names, err[-2000:])   # STALE/ERROR
    assert summary['diagnostics']['levels']['vbi_twin/monitor: midspan measured vs twin'] in ('STALE', 'ERROR')
    assert summary['external']['midspan']['pairs'] == 0
