"""live_events: the monitor of a live twin that runs one crossing per vehicle event (``--trigger``).

It stands in the monitor's role (node name ``monitor_node``, the monitor's parameters) when the twin
runs live on ROS time with a trigger:

- **trigger** — ``auto``: the external IMUs (stamped by their drivers, ROS time) stream through the
  streaming :class:`vbi_twin.analysis.detect.EventDetector`; each detected event's entry guess becomes the
  entry instant. ``TOPIC``: every message on TOPIC whose type starts with a ``std_msgs/Header`` (any
  such type; the type is looked up on the graph, the message is received raw and only its stamp is
  read) is one vehicle entering the deck at its stamp. Either way the entry instant goes to the bridge
  on ``live/trigger``; the bridge runs the crossing from that instant (catching up faster than real
  time), then ``event_tail`` s of free vibration, and waits for the next event;
- **comparison** — per event, each external IMU against the twin's acceleration at its sensor (every
  step, from ``bridge/state_batch``, linear between steps) over the crossing and the tail: correlation,
  NRMSE (offset removed), pairs. Published on ``monitor/events`` (diagnostic_msgs/DiagnosticArray, one
  status per sensor) and written to ``summary.json`` (``events``) in the output folder;
- **diagnostics** — each external IMU on ``/diagnostics``: STALE while it has never published since the
  twin started, WARN/ERROR when silent for ``stale_warn``/``stale_error`` s (wall), never OK then.

The run ends after ``max_events`` events (0: until stopped). Numerics: :mod:`vbi_twin.ros.live_compare`.
"""

from __future__ import annotations

import importlib
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState, PointCloud2
from std_msgs.msg import Header

from vbi_twin.atomic import atomic_write_text
from vbi_twin.errors import FieldError
from vbi_twin.model.kinematics import entry_time
from vbi_twin.scenario import BuiltScenario

from . import topics
from .conversions import (
    CloudReader,
    OtherSessionError,
    RejectedMessageError,
    StepClock,
    header_stamp_ns,
    ns_from_time,
    read_imu,
    time_from_ns,
)
from .live_compare import SampleBuffer, TwinSeries, compare_window, refine_entry
from .node_support import (
    OK,
    STALE,
    Level,
    Phase,
    TwinNodeMixin,
    diagnostic_array,
    level_for,
    run_node_main,
    status,
    wall_timer,
)
from .params import MONITOR, check_thresholds, declare, external_imus
from .state_batch import StateBatchLayout
from .twin_model import load_built, wheel_names

BUFFER_S = 600.0            # external samples kept for comparisons, s
SETTLE_S = 2.0              # wall s to wait for external samples past an event's window once the twin has it
RATE_SAMPLES = 32           # external samples used to estimate the IMU rate for the detector


class LiveEventsNode(TwinNodeMixin, Node):
    """Vehicle events → crossings of the live twin, and their measured-vs-twin comparison."""

    def __init__(self, built: BuiltScenario | None = None, *, parameter_overrides: Sequence[Parameter] = (),
                 cli_args: Sequence[str] | None = None, context=None) -> None:
        super().__init__('monitor_node', parameter_overrides=list(parameter_overrides),
                         cli_args=list(cli_args) if cli_args else None, context=context)
        self._init_twin()
        self.values = declare(self, MONITOR, cross_check=check_thresholds)
        v = self.values
        self.exit_when_done = bool(v['exit_when_done'])
        self.built = b = built or load_built(str(v['scenario']), float(v['speed']), list(v['overrides']))
        self.trigger = str(v['trigger'])
        if not self.trigger:
            raise FieldError('monitor_node.trigger', "live events need a trigger: 'auto' or a topic")
        self.clock = StepClock(b.dt)
        self.session = str(v['session'])
        self.last_step = b.n_steps
        self.tail_steps = int(round(float(v['event_tail']) / b.dt))
        self.t_enter_s = entry_time(b.traffic.paths[0], b.traffic.vehicles[0].contact_x, b.deck_length)
        self.summary: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.triggers: list[dict[str, Any]] = []       # sent to the bridge, in order (one per crossing)
        self.current: dict[str, Any] | None = None     # the event whose crossing the bridge is running
        self.ignored_triggers = 0
        self.worst_levels: dict[str, int] = {}

        ext_imus = external_imus(v, b.sensors)
        if self.trigger == 'auto' and not ext_imus:
            raise FieldError('monitor_node.trigger', "'auto' watches the external IMUs: give at least one "
                                                     "(--external-imu TOPIC=SENSOR)")
        self.external: dict[str, dict[str, Any]] = {}
        for topic, sensor in ext_imus:
            x, y = b.sensors[sensor]
            self.external[topic] = {'sensor': sensor, 'phi': b.bridge.shapes.values(np.array([x]), np.array([y]))[0],
                                    'buffer': SampleBuffer(BUFFER_S), 'last_wall': None, 'count': 0}
            self.create_subscription(Imu, topic, lambda data, t=topic: self._on_external(t, data),
                                     topics.SENSOR_STREAM_QOS, raw=True)
        self.ext_phi = np.array([e['phi'] for e in self.external.values()]).reshape(len(self.external),
                                                                                    b.bridge.n_modes)
        self.detector = None
        self.template: np.ndarray | None = None     # auto: the crossing's response from rest at the sensors
        if self.trigger == 'auto':
            from vbi_twin.scenario import run

            result = run(b).result
            xy = np.array([b.sensors[e['sensor']] for e in self.external.values()], float)
            self.template = result.acceleration(xy[:, 0], xy[:, 1]).T
        self.detector_topic = ext_imus[0][0] if self.trigger == 'auto' else None
        self.detector_t0: float | None = None
        self.rate_stamps: list[float] = []
        self.trigger_sub = None

        self.batch_layout = StateBatchLayout(b.bridge.n_modes, wheel_names(b.traffic))
        self.pub_trigger = self.create_publisher(Header, topics.TRIGGER, topics.EXCHANGE_QOS)
        self.pub_events = self.create_publisher(DiagnosticArray, topics.EVENTS, topics.DIAGNOSTICS_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.batch_reader = CloudReader(self.session, self.batch_layout.columns)
        self.create_subscription(PointCloud2, topics.STATE_BATCH, self._on_batch, topics.STATE_QOS, raw=True)
        self.create_subscription(JointState, topics.CROSSING_START, self._on_crossing_start, topics.START_QOS)
        wall_timer(self, float(v['diagnostics_period']), self._publish_diagnostics)
        wall_timer(self, 0.1, self._watchdog)
        self.phase = Phase.RUNNING
        self.run_start_wall = time.monotonic()
        ext_names = [sensor for _, sensor in ext_imus] or 'none'
        self.get_logger().info(f'live events: trigger {self.trigger}, external IMUs {ext_names}, '
                               f'max_events {v["max_events"] or "unlimited"}, tail {v["event_tail"]:g} s')

    # ------------------------------------------------------------------ triggers
    def _send_trigger(self, entry_ns: int, source: dict[str, Any]) -> None:
        """One vehicle entering at ``entry_ns`` (ROS time): to the bridge, unless it falls within the
        previous trigger's crossing (one vehicle on the deck at a time)."""
        crossing_ns = round((self.last_step * self.clock.dt - self.t_enter_s) * 1e9)
        if self.triggers and entry_ns < self.triggers[-1]['entry_ns'] + crossing_ns:
            self.ignored_triggers += 1
            return
        limit = int(self.values['max_events'])
        if limit and len(self.triggers) >= limit:
            return
        self.triggers.append({'entry_ns': int(entry_ns), **source})
        self.pub_trigger.publish(Header(stamp=time_from_ns(int(entry_ns)), frame_id=self.session))
        self.get_logger().info(f'vehicle event: entry at {entry_ns * 1e-9:.3f} s ({source["trigger"]})')

    def _subscribe_trigger_topic(self) -> None:
        """Find the trigger topic's type on the graph and subscribe to it raw (stamp only)."""
        name = self.resolve_topic_name(self.trigger)
        for topic, types in self.get_topic_names_and_types():
            if topic != name or not types:
                continue
            package, _, type_name = types[0].split('/')
            msg_class = getattr(importlib.import_module(f'{package}.msg'), type_name)
            fields = list(msg_class.get_fields_and_field_types().items())
            if not fields or fields[0][1] != 'std_msgs/Header':
                self.fault = f'trigger topic {name} carries {types[0]}, which has no std_msgs/Header first'
                self.get_logger().error(self.fault)
                self._finish_run()
                return
            # one message per vehicle: reliable when every publisher offers it, else best effort
            reliable = all(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           for info in self.get_publishers_info_by_topic(name))
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT)
            self.trigger_sub = self.create_subscription(msg_class, name, self._on_trigger_message, qos, raw=True)
            self.get_logger().info(f'trigger: {name} ({types[0]})')
            return

    def _on_trigger_message(self, data: bytes) -> None:
        try:
            entry_ns = header_stamp_ns(data)
        except RejectedMessageError as exc:
            self.reject(self.trigger, exc)
            return
        self._send_trigger(entry_ns, {'trigger': self.trigger})

    def _feed_detector(self, t: float, value: float) -> None:
        """auto: the first external IMU through the streaming event detector (its rate estimated first)."""
        if self.detector is None:
            self.rate_stamps.append(t)
            if len(self.rate_stamps) < RATE_SAMPLES:
                return
            rate = 1.0 / float(np.median(np.diff(self.rate_stamps)))
            from vbi_twin.analysis.detect import EventDetector

            self.detector = EventDetector(rate, [self.external[self.detector_topic]['sensor']])
            self.detector_t0 = self.rate_stamps[0]
            self.get_logger().info(f'event detector on {self.detector_topic} at {rate:.1f} Hz')
            return
        sensor = self.external[self.detector_topic]['sensor']
        for event in self.detector.push(t - self.detector_t0, {sensor: value}):
            guess = self.detector_t0 + event.t_enter_guess_s
            entry = refine_entry([e['buffer'] for e in self.external.values()], self.template, self.clock.dt,
                                 guess, self.detector.rate_hz)
            self._send_trigger(round(entry * 1e9), {'trigger': 'auto', 'detected': event.to_json(),
                                                    'entry_guess_s': guess})

    # ------------------------------------------------------------------ inputs
    def _on_external(self, topic: str, data: bytes) -> None:
        """One external IMU sample, as CDR bytes (``read_imu``)."""
        ext = self.external[topic]
        try:
            sample = read_imu(data)
            a = sample.vertical_acceleration(float(self.values['external_gravity']))
        except RejectedMessageError as exc:
            self.reject(topic, exc)
            return
        t = sample.stamp_ns * 1e-9
        ext['last_wall'] = time.monotonic()
        ext['count'] += 1
        ext['buffer'].add(t, a)
        if topic == self.detector_topic:
            self._feed_detector(t, a)

    def _on_crossing_start(self, msg: JointState) -> None:
        """The bridge starts event ``index``'s crossing at the stamp (ROS time), or ends the run (< 0)."""
        index = self.crossing_started(msg)
        if index is None:
            return
        n = self.last_step + self.tail_steps + 1
        source = self.triggers[int(index)] if int(index) < len(self.triggers) else {'trigger': self.trigger}
        self.current = {'index': int(index), 'epoch_ns': ns_from_time(msg.header.stamp), 'source': source,
                        'acc': np.zeros((n, len(self.external))), 'have': np.zeros(n, bool), 'twin_done': None}

    def _on_batch(self, data: bytes) -> None:
        """The twin's modal state per step (received raw): its acceleration at each external sensor, for the
        event."""
        ev = self.current
        if ev is None:
            return
        try:
            stamp_ns, cloud = self.batch_reader.read(data)
            rows = self.batch_layout.split(cloud)
        except OtherSessionError:
            return
        except RejectedMessageError as exc:
            self.reject(topics.STATE_BATCH, exc)
            return
        if stamp_ns != StepClock(self.clock.dt, ev['epoch_ns']).ns(int(rows.step[0])):
            return                                  # a batch of an earlier crossing
        steps = rows.step
        ok = (steps >= 0) & (steps < ev['have'].size)
        ev['acc'][steps[ok]] = rows.xi_ddot[ok] @ self.ext_phi.T
        ev['have'][steps[ok]] = True
        if ev['have'].all() and ev['twin_done'] is None:
            ev['twin_done'] = time.monotonic()

    # ------------------------------------------------------------------ events
    def _watchdog(self) -> None:
        if self.phase != Phase.RUNNING:
            return
        if self.trigger != 'auto' and self.trigger_sub is None:
            self._subscribe_trigger_topic()
        ev = self.current
        if ev is None or ev['twin_done'] is None:
            return
        t1 = (ev['epoch_ns'] * 1e-9) + (self.last_step + self.tail_steps) * self.clock.dt
        settled = all(e['buffer'].latest >= t1 for e in self.external.values())
        if settled or time.monotonic() - ev['twin_done'] >= SETTLE_S:
            self._close_event(ev)

    def _close_event(self, ev: dict[str, Any]) -> None:
        """Compare the event's window, publish and write it."""
        self.current = None
        dt = self.clock.dt
        epoch = ev['epoch_ns'] * 1e-9
        t0, t1 = epoch + self.t_enter_s, epoch + (self.last_step + self.tail_steps) * dt
        external = {}
        for i, (topic, ext) in enumerate(self.external.items()):
            metrics = compare_window(TwinSeries(epoch, dt, ev['acc'][:, i]), ext['buffer'], t0, t1)
            external[ext['sensor']] = {'topic': topic, **metrics}
        entry = {'index': ev['index'], 't_enter_s': t0, 'window_s': [t0, t1],
                 'crossing_s': self.last_step * dt - self.t_enter_s, 'tail_s': self.tail_steps * dt,
                 **ev['source'], 'external': external}
        entry.pop('entry_ns', None)
        self.events.append(entry)
        v = self.values
        statuses = []
        for sensor, m in external.items():
            nrmse = m['nrmse'] if m['nrmse'] is not None else math.nan
            level = level_for(nrmse, v['mismatch_warn'], v['mismatch_error']) if m['pairs'] else STALE
            statuses.append(status(f'vbi_twin/event {ev["index"]}: {sensor} measured vs twin', level,
                                   f'{m["pairs"]} pairs, correlation {m["correlation"]}, NRMSE {m["nrmse"]}',
                                   {'t_enter_s': f'{t0:.6f}', 'window_end_s': f'{t1:.6f}', **m},
                                   hardware_id=self.twin_id))
        self.pub_events.publish(diagnostic_array(time_from_ns(round(t0 * 1e9)), statuses))
        self.get_logger().info(f'event {ev["index"]}: ' + ', '.join(
            f'{s} r = {m["correlation"]}, NRMSE = {m["nrmse"]} ({m["pairs"]} pairs)' for s, m in external.items()))
        limit = int(v['max_events'])
        self._write_summary(complete=bool(limit) and len(self.events) >= limit)
        if limit and len(self.events) >= limit:
            self._finish_run()

    def _write_summary(self, complete: bool, fault: str | None = None) -> None:
        self.summary = {'session': self.session, 'mode': 'live_events', 'trigger': self.trigger,
                        'scenario': self.built.scenario.name, 'events': self.events, 'n_events': len(self.events),
                        'complete': complete, 'fault': fault, 'ignored_triggers': self.ignored_triggers,
                        'external_messages': {e['sensor']: e['count'] for e in self.external.values()},
                        'diagnostics': {'levels': {name: Level(level).name for name, level in
                                                   self.worst_levels.items()}}}
        path = str(self.values['summary_path'])
        if path:
            atomic_write_text(Path(path), json.dumps(self.summary, indent=1) + '\n')

    def _finish_run(self) -> None:
        self.phase = Phase.DONE
        self._publish_diagnostics()
        if self.summary is None or self.fault:
            self._write_summary(complete=False, fault=self.fault)
        self.finish(self.fault)

    def on_interrupt(self, reason: str) -> None:
        """Stopped (SIGINT/SIGTERM): the summary of the events so far, marked incomplete."""
        self.phase = Phase.DONE
        self._write_summary(complete=False, fault=reason)
        self.finish(reason)

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        v = self.values
        statuses = []
        for topic, ext in self.external.items():
            if ext['last_wall'] is None:
                level, text = STALE, f'no message on {topic} since the twin started'
                gap = now - self.run_start_wall
            else:
                gap = now - ext['last_wall']
                level = level_for(gap, v['stale_warn'], v['stale_error'])
                text = f'{ext["count"]} messages, last {gap:.2f} s ago'
            name = f'vbi_twin/monitor: {ext["sensor"]} external IMU'
            self.worst_levels[name] = max(self.worst_levels.get(name, OK), level)
            statuses.append(status(name, level, text, {'topic': topic, 'messages': ext['count'],
                                                       'wall_gap_s': f'{gap:.3f}'}, hardware_id=self.twin_id))
        statuses.append(status('vbi_twin/monitor: events', OK, f'{len(self.events)} events compared',
                               {'events': len(self.events), 'triggers': len(self.triggers),
                                'ignored_triggers': self.ignored_triggers, **self.rejected.as_dict()},
                               hardware_id=self.twin_id))
        stamp = time_from_ns(int(self.get_clock().now().nanoseconds))
        self.pub_diag.publish(diagnostic_array(stamp, statuses))


def main(args: Sequence[str] | None = None) -> int:
    """``python -m vbi_twin.ros.live_events``: the monitor role of a triggered live twin."""
    return run_node_main(LiveEventsNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
