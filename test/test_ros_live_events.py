"""The live twin in the field, with real nodes and DDS: triggers, onset detection, event log, record.

A test node plays IMU drivers on the wall clock: sample j is taken at ``t0 + j / rate`` of the deck
acceleration of a 25 m beam crossed by trucks (``vbi_twin.analysis.synth.vehicle_record``: the deck in free
vibration between vehicles, no position topic), plus 3 mm/s² of noise and g (REP 145), stamped with 1 ms of
jitter, 2 % of the samples dropped; every sample due is sent (a late timer never thins the stream). The twin
(``vbi-twin twin --trigger ...``, its own process tree) must find each vehicle, run its crossing from the
entry instant, compare, and log it:

- ``--trigger TOPIC`` with ``std_msgs/Header`` messages (the twin's own type), a zero-stamp and a far-future
  message among them (rejected, counted), recorded with ``--record`` and read back with rosbags: every
  output on ROS time, the trigger, ``monitor/events``, ``crossing_start``; namespaced /diagnostics
  (every status matched by the shipped aggregator analyzers); the Foxglove layout's topics are in the bag;
- ``--trigger auto`` at 100 and 200 Hz over 10 trucks of other masses and speeds than the scenario's: each
  detected ≤ 1 s after its entry, its entry within 0.05 s, no drift with the event index (slow);
- a silent external IMU is STALE or ERROR on /diagnostics and in the summary, never OK.

Each test runs on its own ROS_DOMAIN_ID (derived from the pid) and destroys its nodes.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip('rclpy')

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from vbi_twin.analysis.synth import VehicleEvent, vehicle_record  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.conversions import time_from_ns  # noqa: E402
from vbi_twin.ros.launcher import stop_processes  # noqa: E402
from vbi_twin.ros.live_compare import EventLog  # noqa: E402
from vbi_twin.ros.node_support import level_int  # noqa: E402
from vbi_twin.scenario import build, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SS25 = str(ROOT / 'config' / 'ss25_sprung_mass.yaml')
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
LAYOUT = ROOT / 'config' / 'foxglove_layout.json'
AGGREGATOR = ROOT / 'config' / 'diagnostics.params.yaml'
CLI = [sys.executable, '-m', 'vbi_twin.cli']
NOISE = 3e-3
G = 9.80665
pytestmark = [pytest.mark.ros]


def _env() -> dict[str, str]:
    """The environment of a twin subprocess (ROS_DOMAIN_ID as this process has it now)."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


class FieldDriver(Node):
    """IMU drivers on the wall clock (stamp jitter, drops) and an optional trigger publisher; the record
    starts (t = 0) once the twin subscribes."""

    def __init__(self, context, rate_hz: float, events: list[VehicleEvent], duration_s: float,
                 trigger_topic: str | None = None, jitter_s: float = 1e-3, drop: float = 0.02, seed: int = 7) -> None:
        super().__init__('field_driver', context=context)
        built = build(load_scenario(SS25))
        self.sensors = sorted(built.sensors)
        self.events = list(events)
        acc = vehicle_record(built, self.events, duration_s)
        self.n = int(duration_s * rate_hz)
        t = np.arange(self.n) / rate_hz
        grid = np.arange(acc.shape[0]) * built.dt
        rng = np.random.default_rng(seed)
        self.values = np.stack([np.interp(t, grid, acc[:, j]) + G + NOISE * rng.standard_normal(self.n)
                                for j in range(len(self.sensors))], axis=1)
        self.offset_ns = np.round((t + rng.normal(0.0, jitter_s, self.n)) * 1e9).astype(np.int64)
        self.keep = rng.random(self.n) >= drop
        self.pubs = {s: self.create_publisher(Imu, f'/site/imu/{s}', topics.SENSOR_QOS) for s in self.sensors}
        self.trigger = self.create_publisher(Header, trigger_topic, 10) if trigger_topic else None
        self.t0_ns: int | None = None
        self.next = 0
        self.sent_triggers = 0
        self.extra_triggers: list[int] = []     # absolute stamps (ns) to send before the first real one
        self.create_timer(0.005, self._tick)

    def entry_s(self, i: int) -> float:
        return (self.t0_ns + round(self.events[i].t_enter_s * 1e9)) * 1e-9

    def _listening(self) -> bool:
        ok = all(self.count_subscribers(f'/site/imu/{s}') for s in self.sensors)
        return ok and (self.trigger is None or self.count_subscribers(self.trigger.topic_name) > 0)

    def _tick(self) -> None:
        now = time.time_ns()
        if self.t0_ns is None:
            if not self._listening():
                return
            self.t0_ns = now
        while self.next < self.n and self.t0_ns + self.offset_ns[self.next] <= now:
            j = self.next
            self.next += 1
            if not self.keep[j]:
                continue
            for k, sensor in enumerate(self.sensors):
                msg = Imu()
                msg.header.stamp = time_from_ns(int(self.t0_ns + self.offset_ns[j]))
                msg.header.frame_id = f'imu_{sensor}'
                msg.orientation_covariance[0] = -1.0
                msg.linear_acceleration.z = float(self.values[j, k])
                self.pubs[sensor].publish(msg)
        if self.trigger is not None:
            while self.extra_triggers:
                self.trigger.publish(Header(stamp=time_from_ns(self.extra_triggers.pop(0)), frame_id='axle'))
            while self.sent_triggers < len(self.events) and now >= round(self.entry_s(self.sent_triggers) * 1e9):
                entry_ns = self.t0_ns + round(self.events[self.sent_triggers].t_enter_s * 1e9)
                self.trigger.publish(Header(stamp=time_from_ns(entry_ns), frame_id='axle_detector'))
                self.sent_triggers += 1

    @property
    def done(self) -> bool:
        return self.t0_ns is not None and self.next >= self.n


def _run_live(tmp_path: Path, driver: FieldDriver, trigger: str, timeout_s: float, *extra: str):
    """The driver in this process, ``vbi-twin twin --trigger`` beside it; (JSON, stderr, /diagnostics seen)."""
    watcher = Node('diag_watcher', context=driver.context)
    statuses: dict[str, int] = {}
    stamps: dict[str, float] = {}       # the earliest /diagnostics stamp of each status, s

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            statuses[st.name] = max(statuses.get(st.name, 0), level_int(st.level))
            stamps[st.name] = min(stamps.get(st.name, math.inf), msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)

    watcher.create_subscription(DiagnosticArray, '/diagnostics', on_diag, topics.DIAGNOSTICS_QOS)
    driver.diagnostics_stamps = stamps
    executor = SingleThreadedExecutor(context=driver.context)
    executor.add_node(driver)
    executor.add_node(watcher)
    cmd = CLI + ['twin', SS25, '--trigger', trigger, '--max-events', str(len(driver.events)), '--event-tail', '1',
                 '--external-imu', '/site/imu/midspan=midspan', '--external-imu', '/site/imu/quarter_span=quarter_span',
                 '--json', '--out', str(tmp_path / 'out'), '--timeout', str(timeout_s), *extra]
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
        watcher.destroy_node()
    (tmp_path / 'twin.stderr').write_text(err)
    assert twin.returncode == 0, (driver.next, driver.sent_triggers, str(tmp_path / 'twin.stderr'), err[-3000:])
    return json.loads(out), err, statuses


def _layout_topics(layout: dict) -> set[str]:
    """Topics a Foxglove layout reads: message paths (``/topic.field``) and topic fields of its panels."""
    found: set[str] = set()
    for config in layout['configById'].values():
        for path in config.get('paths', []):
            found.add(re.match(r'(/[^.{\[]+)', path['value']).group(1))
        for key in ('topicPath', 'topicToRender'):
            if config.get(key):
                found.add(re.match(r'(/[^.{\[]+)', config[key]).group(1))
    return found


def _aggregated(name: str, analyzers: dict) -> list[str]:
    """The analyzers of a diagnostic_aggregator params file whose GenericAnalyzer rules match ``name``."""
    hits = []
    for key, spec in analyzers.items():
        if not isinstance(spec, dict):
            continue
        rules = [any(name.startswith(p) for p in spec.get('startswith', [])),
                 any(p in name for p in spec.get('contains', [])),
                 name in spec.get('name', []) or name in spec.get('expected', []),
                 any(re.search(p, name) for p in spec.get('regex', []))]
        if any(rules):
            hits.append(key)
    return hits


@pytest.mark.timeout(150)
def test_header_trigger_zero_stamp_record_diagnostics_and_foxglove_layout(tmp_path):
    from rosbags.rosbag2 import Reader

    context = Context()
    rclpy.init(context=context)
    try:
        events = [VehicleEvent(3.0, 25.0), VehicleEvent(7.0, 25.0)]
        driver = FieldDriver(context, 128.0, events, 12.0, trigger_topic='/site/axle', jitter_s=0.0, drop=0.0)
        # before the first vehicle: a zero stamp and one an hour ahead (both rejected and counted)
        driver.extra_triggers = [0, time.time_ns() + 3600 * 10**9]
        record = tmp_path / 'bag'
        started = time.time()
        summary, err, statuses = _run_live(tmp_path, driver, '/site/axle', 70.0, '--namespace', 'lab_beam',
                                           '--record', str(record))
    finally:
        driver.destroy_node()
        rclpy.try_shutdown(context=context)
    assert summary['complete'] and summary['n_events'] == 2, err[-2000:]
    assert summary['rejected']['rejected[/site/axle:zero_stamp]'] == 1
    assert summary['rejected']['rejected[/site/axle:implausible_stamp]'] == 1
    logged = EventLog.read(str(tmp_path / 'out' / 'events.jsonl'))
    assert [e['index'] for e in logged if e['session'] == summary['session']] == [0, 1]
    for i, event in enumerate(summary['events']):
        assert event['trigger'] == '/site/axle'
        assert event['t_enter_s'] == pytest.approx(driver.entry_s(i), abs=1e-6)   # the trigger's own stamp
        assert 0.0 <= event['latency_s'] < 0.5                # received as the vehicle entered
        assert event['daf'] is not None and 1.0 < event['daf'] < 1.5
        for sensor in ('midspan', 'quarter_span'):
            ext = event['external'][sensor]
            assert ext['pairs'] >= 0.95 * 128 * 2.0           # crossing 1 s + tail 1 s, every sample sent
            assert ext['correlation'] > 0.99 and ext['nrmse_raw'] < 0.1
        assert logged[i]['daf'] == event['daf'] and logged[i]['latency_s'] == event['latency_s']
    # namespaced statuses, each matched by the shipped aggregator analyzers (exactly one)
    analyzers = yaml.safe_load(AGGREGATOR.read_text())['analyzers']['ros__parameters']
    twin_statuses = [n for n in statuses if n.startswith('lab_beam/')]
    assert {'lab_beam/monitor: DAF', 'lab_beam/monitor: last event', 'lab_beam/monitor: trigger',
            'lab_beam/bridge_node', 'lab_beam/vehicle_node'} <= set(twin_statuses), sorted(statuses)
    assert not [n for n in statuses if n.startswith('vbi_twin/')]
    for name in twin_statuses:
        assert len(_aggregated(name, analyzers)) == 1, name
        assert driver.diagnostics_stamps[name] > started - 60     # the twin's time (ROS time) from the first one
    # the bag: every output on ROS time (not 1970), the trigger, events, crossing starts; the layout's topics
    with Reader(record) as reader:
        bag_topics = {c.topic for c in reader.connections}
        assert started - 5 < reader.start_time * 1e-9 and reader.end_time * 1e-9 < time.time()
    wanted = {'/site/axle', '/lab_beam/live/trigger', '/lab_beam/monitor/events', '/lab_beam/bridge/crossing_start',
              '/lab_beam/monitor/daf', '/diagnostics', '/lab_beam/bridge/imu/midspan', '/lab_beam/bridge/state_batch',
              '/site/imu/midspan', '/site/imu/quarter_span'}
    assert wanted <= bag_topics, sorted(bag_topics)
    assert _layout_topics(json.loads(LAYOUT.read_text())) <= bag_topics
    assert summary['record_bag']['messages'] > 0 and summary['record_bag']['skipped_before_start'] == 0


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize('rate_hz', [100.0, 200.0])
def test_auto_trigger_fires_at_each_arrival_without_drift(tmp_path, rate_hz):
    rng = np.random.default_rng(int(rate_hz))
    entries = 8.0 + 6.0 * np.arange(10) + rng.uniform(0.0, 0.5, 10)
    events = [VehicleEvent(float(t), float(rng.uniform(23, 27)), float(rng.uniform(0.8, 1.3))) for t in entries]
    context = Context()
    rclpy.init(context=context)
    try:
        driver = FieldDriver(context, rate_hz, events, float(entries[-1] + 4.0), seed=int(rate_hz))
        summary, err, _ = _run_live(tmp_path, driver, 'auto', 200.0)
    finally:
        driver.destroy_node()
        rclpy.try_shutdown(context=context)
    assert summary['complete'] and summary['n_events'] == 10, err[-2000:]
    errors = []
    for i, event in enumerate(summary['events']):
        truth = driver.entry_s(i)
        assert event['trigger'] == 'auto'
        assert 0.0 < event['detected_at_s'] - truth <= 1.0, event       # detected at the arrival
        assert abs(event['t_enter_s'] - truth) < 0.05, event
        assert event['latency_s'] == pytest.approx(event['detected_at_s'] - event['t_enter_s'])
        errors.append(event['t_enter_s'] - truth)
    slope = np.polyfit(np.arange(len(errors)), errors, 1)[0]
    delays = [e['detected_at_s'] - driver.entry_s(i) for i, e in enumerate(summary['events'])]
    (tmp_path / 'numbers.json').write_text(json.dumps({'rate_hz': rate_hz, 'entry_error_s': errors, 'slope': slope,
                                                       'detected_after_entry_s': delays}))
    assert abs(slope) < 2e-3, errors                                    # s per event: no drift
    assert len(EventLog.read(str(tmp_path / 'out' / 'events.jsonl'))) == 10
    assert summary['detector']['rejected_stamps'] <= 0.01 * driver.n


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
    name = f'{summary["namespace"].strip("/")}/monitor: midspan measured vs twin'
    levels = seen.get(name, [])
    assert levels and all(level >= 2 for level in levels), (levels, names, err[-2000:])   # STALE/ERROR
    assert summary['diagnostics']['levels'][name] in ('STALE', 'ERROR')
    assert summary['external']['midspan']['pairs'] == 0


@pytest.mark.timeout(120)
def test_a_trigger_topic_without_a_header_shows_error_and_brings_the_twin_down(tmp_path):
    from std_msgs.msg import String

    context = Context()
    rclpy.init(context=context)
    talker = Node('not_a_detector', context=context)
    pub = talker.create_publisher(String, '/site/words', 10)
    talker.create_timer(0.2, lambda: pub.publish(String(data='a vehicle, maybe')))
    seen: dict[str, int] = {}
    talker.create_subscription(DiagnosticArray, '/diagnostics', lambda m: seen.update(
        {st.name: max(seen.get(st.name, 0), level_int(st.level)) for st in m.status}), topics.DIAGNOSTICS_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(talker)
    twin = subprocess.Popen(CLI + ['twin', SS25, '--trigger', '/site/words', '--namespace', 'words', '--json',
                                   '--out', str(tmp_path / 'out'), '--timeout', '90'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.monotonic() + 100
        while twin.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        out, err = twin.communicate(timeout=20)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        if twin.poll() is None:
            stop_processes({'twin': twin})
        executor.shutdown()
        talker.destroy_node()
        rclpy.try_shutdown(context=context)
    assert twin.returncode == 1, err[-2000:]
    assert 'which is no std_msgs/Header and has none first' in err
    assert 'timed out' not in err                              # it came down at once, not at the time limit
    assert seen.get('words/monitor: trigger') == 2             # ERROR on /diagnostics
    assert json.loads(out)['fault'].startswith('trigger topic /site/words carries std_msgs/msg/String')
