"""live_events: the monitor of a live twin that runs one crossing per vehicle event (``--trigger``).

It stands in the monitor's role (node name ``monitor_node``, the monitor's parameters) when the twin
runs live on ROS time with a trigger:

- **trigger** — ``auto``: the first external IMU (stamped by its driver, ROS time) streams through the
  onset trigger (:class:`vbi_twin.signals.onset.OnsetDetector`: STA/LTA on the band-limited energy, timed by
  the stamps); at the onset the entry is picked, refined from the first second of data
  (:func:`live_compare.refine_entry`) and sent at once; once the vehicle has left it is refined again
  for the comparison and the report. ``TOPIC``: every message on TOPIC with a header (``std_msgs/Header``
  itself or any type whose first field is one; looked up on the graph, received raw, only the stamp read)
  is one vehicle entering the deck at its stamp; a zero or implausible stamp is rejected and counted.
  Either way the entry goes to the bridge on ``live/trigger``, which runs the crossing from it (catching up
  faster than real time) beside the sensors, then ``event_tail`` s of free vibration;
- **per event** — each external IMU against the twin (``bridge/state_batch``, linear between steps) over the
  crossing and the tail (``nrmse_raw``: unfiltered, mean offset removed), the DAF at the DAF points
  (``monitor/daf`` while the crossing runs; the event's DAF refined as ``vbi-twin simulate`` does), the
  detection's ``detected_at_s`` (ROS time) and ``latency_s``. Published on ``monitor/events``, as a status on
  ``/diagnostics``, appended to ``events.jsonl`` (one line per vehicle, :class:`live_compare.EventLog`) and
  kept (the last :data:`SUMMARY_EVENTS`) in ``summary.json``;
- **diagnostics** — ``<namespace>/monitor: ...``: each external IMU (STALE until it has published, WARN/ERROR
  when silent), the trigger (ERROR on a fault), DAF, events and the last event.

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
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu, JointState, PointCloud2
from std_msgs.msg import Header

from vbi_twin.atomic import atomic_write_text
from vbi_twin.errors import FieldError
from vbi_twin.model.kinematics import entry_time
from vbi_twin.scenario import BuiltScenario, static_flexibility
from vbi_twin.signals.onset import OnsetDetector, OnsetTuning

from . import topics
from .conversions import (
    CloudReader,
    JointStateCodec,
    OtherSessionError,
    RejectedMessageError,
    StepClock,
    header_stamp_ns,
    ns_from_time,
    read_imu,
    time_from_ns,
)
from .live_compare import EventLog, SampleBuffer, TwinSeries, compare_window, refine_entry
from .monitor_session import CrossingHistory
from .node_support import (
    ERROR,
    OK,
    STALE,
    Level,
    Phase,
    TwinNodeMixin,
    diagnostic_array,
    level_for,
    raw_sender,
    run_node_main,
    status,
    wall_timer,
)
from .params import MONITOR, check_thresholds, declare, external_imus
from .recording import TwinRecording, output_topics, subscribe_raw
from .state_batch import StateBatchLayout
from .twin_model import load_built, wheel_names

SETTLE_S = 2.0              # wall s to wait for external samples past an event's window once the twin has it
SUMMARY_EVENTS = 100        # events kept in summary.json (every event is in events.jsonl)
FIRST_REFINE_S = 1.0        # s of data after the onset pick the first refinement uses
REFINE_HZ = 500.0           # grid of the entry refinement (2 ms lags)
TRIGGER_AHEAD_S = 10.0      # a trigger stamped more than this ahead of ROS time is implausible
REFERENCE_POINT = 'reference'


class LiveEventsNode(TwinNodeMixin, Node):
    """Vehicle events → crossings of the live twin, and their measured-vs-twin comparison and DAF."""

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
        self.crossing_s = self.last_step * b.dt - self.t_enter_s
        self.buffer_s = max(120.0, 2.0 * (self.last_step + self.tail_steps) * b.dt + 30.0)
        self.summary: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []         # the last SUMMARY_EVENTS events
        self.n_events = 0
        self.triggers: list[dict[str, Any]] = []       # sent to the bridge, not yet closed (one per crossing)
        self.n_triggers = 0
        self.last_entry_ns: int | None = None
        self.pending: list[dict[str, Any]] = []        # auto: onsets waiting for their first second of data
        self.current: dict[str, Any] | None = None     # the event whose crossing the bridge is running
        self.ignored_triggers = 0
        self.worst_levels: dict[str, int] = {}
        self.last_event_status = None
        self.log = EventLog(str(v['events_path'])) if v['events_path'] else None

        # DAF points: the scenario's reference point and the sensors (as the monitor)
        available = {REFERENCE_POINT: b.daf_point, **b.sensors}
        self.point_names = [n for n in (list(v['daf_points']) or list(available)) if n in available]
        self.points = np.array([available[n] for n in self.point_names], float)
        self.flex = static_flexibility(b.beam, b.all_modes, self.points)
        self.n_wheels = len(wheel_names(b.traffic))
        self.running_daf = np.full(len(self.point_names), np.nan)
        self.event_dafs: list[float] = []

        ext_imus = external_imus(v, b.sensors)
        if self.trigger == 'auto' and not ext_imus:
            raise FieldError('monitor_node.trigger', "'auto' watches the external IMUs: give at least one "
                                                     "(--external-imu TOPIC=SENSOR)")
        self.recording = (TwinRecording(str(v['record_bag']), 'monitor_node', b.scenario.name)
                          if v['record_bag'] else None)
        self.external: dict[str, dict[str, Any]] = {}
        for topic, sensor in ext_imus:
            x, y = b.sensors[sensor]
            self.external[topic] = {'sensor': sensor, 'phi': b.bridge.shapes.values(np.array([x]), np.array([y]))[0],
                                    'buffer': SampleBuffer(self.buffer_s), 'last_wall': None, 'count': 0,
                                    'name': self.resolve_topic_name(topic)}
        self.ext_phi = np.array([e['phi'] for e in self.external.values()]).reshape(len(self.external),
                                                                                    b.bridge.n_modes)
        self.detector: OnsetDetector | None = None
        self.template: np.ndarray | None = None     # auto: the crossing's response from rest at the sensors
        if self.trigger == 'auto':
            from vbi_twin.scenario import run

            result = run(b).result
            xy = np.array([b.sensors[e['sensor']] for e in self.external.values()], float)
            self.template = result.acceleration(xy[:, 0], xy[:, 1]).T
            self.detector = OnsetDetector(OnsetTuning(hold_s=self.crossing_s + 0.5))
            import vbi_twin.analysis.identify  # noqa: F401 - the refinement's, loaded now, not at the first onset
        self.detector_topic = ext_imus[0][0] if self.trigger == 'auto' else None
        self.trigger_sub = None
        self.trigger_type = ''

        self.batch_layout = StateBatchLayout(b.bridge.n_modes, wheel_names(b.traffic))
        self.pub_trigger = self.create_publisher(Header, topics.TRIGGER, topics.EXCHANGE_QOS)
        self.pub_events = self.create_publisher(DiagnosticArray, topics.EVENTS, topics.DIAGNOSTICS_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.pub_daf = self.create_publisher(JointState, topics.DAF, topics.STATE_QOS)
        self.send_daf = raw_sender(self.pub_daf)
        self.raw_daf = JointStateCodec(self.point_names, '', (len(self.point_names), 0, 0))
        self.batch_reader = CloudReader(self.session, self.batch_layout.columns)
        self.create_subscription(PointCloud2, topics.STATE_BATCH, self._on_batch, topics.STATE_QOS, raw=True)
        self.create_subscription(JointState, topics.CROSSING_START, self._on_crossing_start, topics.START_QOS)
        if self.recording is not None:
            # live: every stamp is ROS time already; a message more than the buffer before the start is not kept
            self.recording.set_time_base(self._now_ns() - round(self.buffer_s * 1e9))
            subscribe_raw(self, self.recording, output_topics(b, clock=True))
        wall_timer(self, float(v['diagnostics_period']), self._publish_diagnostics)
        wall_timer(self, 0.1, self._watchdog)
        # the IMU subscriptions last, once everything is set up (the auto trigger's crossing template takes a
        # while): a driver that starts when it sees them is never read seconds behind its stamps
        for topic in self.external:
            self.create_subscription(Imu, topic, lambda data, t=topic: self._on_external(t, data),
                                     topics.SENSOR_STREAM_QOS, raw=True)
        self.phase = Phase.RUNNING
        self.run_start_wall = time.monotonic()
        ext_names = [sensor for _, sensor in ext_imus] or 'none'
        self.get_logger().info(f'live events: trigger {self.trigger}, external IMUs {ext_names}, '
                               f'max_events {v["max_events"] or "unlimited"}, tail {v["event_tail"]:g} s')

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _record_own(self, topic: str, msgtype: str, msg: Any, qos) -> None:
        if self.recording is not None:
            data = msg if isinstance(msg, bytes) else serialize_message(msg)
            self.recording.write(self.resolve_topic_name(topic), msgtype, data, [topics.bag_qos(qos)])

    # ------------------------------------------------------------------ triggers
    def _send_trigger(self, entry_ns: int, source: dict[str, Any]) -> None:
        """One vehicle entering at ``entry_ns`` (ROS time): to the bridge, unless it falls within the
        previous trigger's crossing (one vehicle on the deck at a time)."""
        crossing_ns = round(self.crossing_s * 1e9)
        if self.last_entry_ns is not None and entry_ns < self.last_entry_ns + crossing_ns:
            self.ignored_triggers += 1
            return
        limit = int(self.values['max_events'])
        if limit and self.n_triggers >= limit:
            return
        self.last_entry_ns = int(entry_ns)
        self.n_triggers += 1
        self.triggers.append({'entry_ns': int(entry_ns), **source})
        msg = Header(stamp=time_from_ns(int(entry_ns)), frame_id=self.session)
        self.pub_trigger.publish(msg)
        self._record_own(topics.TRIGGER, 'std_msgs/msg/Header', msg, topics.EXCHANGE_QOS)
        self.get_logger().info(f'vehicle event: entry at {entry_ns * 1e-9:.3f} s ({source["trigger"]}, '
                               f'{(self._now_ns() - entry_ns) * 1e-9:.3f} s ago)')

    def _subscribe_trigger_topic(self) -> None:
        """Find the trigger topic's type on the graph and subscribe to it raw (stamp only): ``std_msgs/Header``
        itself or any type whose first field is a ``std_msgs/Header`` (the same bytes: the stamp first)."""
        name = self.resolve_topic_name(self.trigger)
        for topic, types in self.get_topic_names_and_types():
            if topic != name or not types:
                continue
            package, _, type_name = types[0].split('/')
            msg_class = getattr(importlib.import_module(f'{package}.msg'), type_name)
            fields = list(msg_class.get_fields_and_field_types().items())
            if types[0] != 'std_msgs/msg/Header' and (not fields or fields[0][1] != 'std_msgs/Header'):
                self.fault = f'trigger topic {name} carries {types[0]}, which is no std_msgs/Header and has none first'
                self.get_logger().error(self.fault)
                self._finish_run()
                return
            # one message per vehicle: reliable when every publisher offers it, else best effort
            reliable = all(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           for info in self.get_publishers_info_by_topic(name))
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT)
            self.trigger_type = types[0]
            self.trigger_qos = qos
            self.trigger_sub = self.create_subscription(msg_class, name, self._on_trigger_message, qos, raw=True)
            self.get_logger().info(f'trigger: {name} ({types[0]})')
            return

    def _on_trigger_message(self, data: bytes) -> None:
        """One stamped message on the trigger topic: a vehicle entering at its stamp. A zero stamp, one older
        than the sample buffer or more than TRIGGER_AHEAD_S ahead of ROS time is rejected and counted."""
        now = self._now_ns()
        try:
            entry_ns = header_stamp_ns(data)
            if entry_ns <= 0:
                raise RejectedMessageError('zero_stamp', 'the trigger stamp is 0 (no time set by its sender)')
            if entry_ns > now + round(TRIGGER_AHEAD_S * 1e9) or entry_ns < now - round(self.buffer_s * 1e9):
                raise RejectedMessageError('implausible_stamp', f'the trigger stamp {entry_ns * 1e-9:.3f} s is '
                                                                f'{(entry_ns - now) * 1e-9:+.3f} s from ROS time')
        except RejectedMessageError as exc:
            self.reject(self.trigger, exc)
            return
        if self.recording is not None:
            self.recording.write(self.resolve_topic_name(self.trigger), self.trigger_type, data,
                                 [topics.bag_qos(self.trigger_qos)])
        self._send_trigger(entry_ns, {'trigger': self.trigger, 'detected_at_ns': now})

    def _feed_detector(self, t: float, value: float) -> None:
        """auto: the detector IMU's sample through the onset trigger; each onset waits for its first second."""
        for onset in self.detector.push(t, value):
            self.pending.append({'onset': onset, 'detected_at_ns': self._now_ns()})
            self.get_logger().debug(f'onset at {onset.t_trigger_s:.3f} s (picked {onset.t_pick_s:.3f} s, '
                                    f'STA/LTA {onset.ratio:.1f} > {onset.threshold:.1f})')
        self._refine_pending()

    def _refine_pending(self) -> None:
        """auto: an onset whose first second of data is in: refine its entry and send it at once."""
        while self.pending:
            onset = self.pending[0]['onset']
            ready_at = onset.t_pick_s + 0.25 + FIRST_REFINE_S
            if min(e['buffer'].latest for e in self.external.values()) < ready_at:
                return
            item = self.pending.pop(0)
            entry = refine_entry([e['buffer'] for e in self.external.values()], self.template, self.clock.dt,
                                 onset.t_pick_s, REFINE_HZ, after_s=FIRST_REFINE_S)
            self._send_trigger(round(entry * 1e9), {'trigger': 'auto', 'onset': onset.to_json(),
                                                    'detected_at_ns': item['detected_at_ns'],
                                                    'entry_first_s': entry})

    # ------------------------------------------------------------------ inputs
    def _on_external(self, topic: str, data: bytes) -> None:
        """One external IMU sample, as CDR bytes (``read_imu``)."""
        ext = self.external[topic]
        try:
            sample = read_imu(data)
            a = sample.vertical_acceleration(float(self.values['external_gravity']))
            if sample.stamp_ns <= 0:
                raise RejectedMessageError('zero_stamp', 'the IMU stamp is 0')
        except RejectedMessageError as exc:
            self.reject(topic, exc)
            return
        t = sample.stamp_ns * 1e-9
        ext['last_wall'] = time.monotonic()
        ext['count'] += 1
        ext['buffer'].add(t, a)
        if self.recording is not None:
            self.recording.write(ext['name'], 'sensor_msgs/msg/Imu', data, [topics.bag_qos(topics.SENSOR_QOS)])
        if topic == self.detector_topic:
            self._feed_detector(t, a)

    def _on_crossing_start(self, msg: JointState) -> None:
        """The bridge starts event ``index``'s crossing at the stamp (ROS time), or ends the run (< 0)."""
        index = self.crossing_started(msg)
        if index is None:
            return
        if self.current is not None:              # the next crossing: close the last one with what has come
            self._close_event(self.current)
        n = self.last_step + self.tail_steps + 1
        source = self.triggers.pop(0) if self.triggers else {'trigger': self.trigger}
        # the crossing's histories and DAF, as the co-simulation monitor keeps them (monitor_session)
        self.current = {'index': int(index), 'epoch_ns': ns_from_time(msg.header.stamp), 'source': source,
                        'acc': np.zeros((n, len(self.external))), 'have': np.zeros(n, bool), 'twin_done': None,
                        'crossing': CrossingHistory(self.built, self.points, self.flex, self.n_wheels)}
        self.running_daf = np.full(len(self.point_names), np.nan)

    def _on_batch(self, data: bytes) -> None:
        """The twin's modal state per step (received raw): its acceleration at each external sensor and the
        displacement at the DAF points, for the event."""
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
        self._record_own(topics.STATE_BATCH, 'sensor_msgs/msg/PointCloud2', data, topics.STATE_QOS)
        steps = rows.step
        ok = (steps >= 0) & (steps < ev['have'].size)
        ev['acc'][steps[ok]] = rows.xi_ddot[ok] @ self.ext_phi.T
        ev['have'][steps[ok]] = True
        history = ev['crossing']
        crossing = ok & (steps <= self.last_step) & (steps > history.last_modal_step)
        if np.any(crossing) and steps[crossing][0] == history.last_modal_step + 1:
            c = crossing
            history.store(steps[c], rows.xi[c], rows.xi_dot[c], rows.xi_ddot[c], rows.contact_x[c],
                          rows.contact_load[c], rows.vehicle_loads[c])
            self.running_daf = history.running_daf
            daf = self.raw_daf.encode(StepClock(self.clock.dt, ev['epoch_ns']).ns(history.last_modal_step),
                                      self.running_daf, np.zeros(0), np.zeros(0))
            self.send_daf(daf)
            self._record_own(topics.DAF, 'sensor_msgs/msg/JointState', daf, topics.STATE_QOS)
        if ev['have'].all() and ev['twin_done'] is None:
            ev['twin_done'] = time.monotonic()

    # ------------------------------------------------------------------ events
    def _watchdog(self) -> None:
        if self.phase != Phase.RUNNING:
            return
        if self.trigger != 'auto' and self.trigger_sub is None:
            self._subscribe_trigger_topic()
        if self.pending:
            self._refine_pending()
        ev = self.current
        if ev is None or ev['twin_done'] is None:
            return
        t1 = (ev['epoch_ns'] * 1e-9) + (self.last_step + self.tail_steps) * self.clock.dt
        settled = all(e['buffer'].latest >= t1 for e in self.external.values())
        if settled or time.monotonic() - ev['twin_done'] >= SETTLE_S:
            self._close_event(ev)

    def _final_entry(self, ev: dict[str, Any], sent_s: float) -> float:
        """The event's entry: a trigger message's stamp; auto, refined again once the vehicle has left (the
        whole crossing, ±0.1 s of the one sent). ``sent_s`` is where the twin's crossing put it (the bridge
        starts crossings on its step grid, within a step of the entry)."""
        if self.trigger != 'auto':
            return ev['source']['entry_ns'] * 1e-9 if 'entry_ns' in ev['source'] else sent_s
        return refine_entry([e['buffer'] for e in self.external.values()], self.template, self.clock.dt, sent_s,
                            REFINE_HZ, search=(-0.1, 0.1), after_s=self.crossing_s + 0.5)

    def _close_event(self, ev: dict[str, Any]) -> None:
        """Compare the event's window, compute its DAF, publish, log and write it."""
        self.current = None
        dt = self.clock.dt
        epoch = ev['epoch_ns'] * 1e-9
        sent = epoch + self.t_enter_s
        entry = self._final_entry(ev, sent)
        shift = entry - sent                               # the twin's crossing placed at the refined entry
        t0, t1 = entry, epoch + shift + (self.last_step + self.tail_steps) * dt
        external = {}
        for i, (topic, ext) in enumerate(self.external.items()):
            metrics = compare_window(TwinSeries(epoch + shift, dt, ev['acc'][:, i]), ext['buffer'], t0, t1)
            external[ext['sensor']] = {'topic': topic, **metrics}
        history = ev['crossing']
        dafs = history.final_daf()[2] if history.last_modal_step > 0 else np.full(len(self.point_names), np.nan)
        source = dict(ev['source'])
        detected_ns = source.pop('detected_at_ns', None)
        source.pop('entry_ns', None)
        record = {'session': self.session, 'index': ev['index'], 't_enter_s': entry, 't_enter_sent_s': sent,
                  'window_s': [t0, t1], 'crossing_s': self.crossing_s, 'tail_s': self.tail_steps * dt,
                  'detected_at_s': detected_ns * 1e-9 if detected_ns is not None else None,
                  'latency_s': detected_ns * 1e-9 - entry if detected_ns is not None else None,
                  **source, 'daf': _num(dafs[0]), 'daf_points': dict(zip(self.point_names, map(_num, dafs),
                                                                          strict=True)),
                  'steps_received': int(ev['have'].sum()), 'external': external}
        if math.isfinite(dafs[0]):
            self.event_dafs.append(float(dafs[0]))
        self.n_events += 1
        self.events = (self.events + [record])[-SUMMARY_EVENTS:]
        if self.log is not None:
            self.log.append(record)
        v = self.values
        statuses = []
        for sensor, m in external.items():
            nrmse = m['nrmse_raw'] if m['nrmse_raw'] is not None else math.nan
            level = level_for(nrmse, v['mismatch_warn'], v['mismatch_error']) if m['pairs'] else STALE
            statuses.append(status(self.status_name(f'event {ev["index"]}: {sensor} measured vs twin'), level,
                                   f'{m["pairs"]} pairs, correlation {m["correlation"]}, NRMSE (raw) {m["nrmse_raw"]}',
                                   {'t_enter_s': f'{t0:.6f}', 'window_end_s': f'{t1:.6f}', **m},
                                   hardware_id=self.twin_id))
        stamp = time_from_ns(round(t0 * 1e9))
        events_msg = diagnostic_array(stamp, statuses)
        self.pub_events.publish(events_msg)
        self._record_own(topics.EVENTS, 'diagnostic_msgs/msg/DiagnosticArray', events_msg, topics.DIAGNOSTICS_QOS)
        daf_level = level_for(dafs[0], v['daf_warn'], v['daf_error']) if math.isfinite(dafs[0]) else STALE
        worst = max([daf_level] + [s.level[0] if isinstance(s.level, bytes) else int(s.level) for s in statuses])
        self.last_event_status = status(
            self.status_name('monitor: last event'), min(worst, ERROR),
            f'event {ev["index"]}: DAF {record["daf"]}, latency {record["latency_s"]}', {
                'index': ev['index'], 't_enter_s': f'{entry:.6f}', 'detected_at_s': record['detected_at_s'],
                'latency_s': record['latency_s'], 'daf': record['daf'],
                **{f'{s}_nrmse_raw': m['nrmse_raw'] for s, m in external.items()},
                **{f'{s}_correlation': m['correlation'] for s, m in external.items()}}, hardware_id=self.twin_id)
        self.pub_diag.publish(diagnostic_array(stamp, [self.last_event_status]))
        self.get_logger().info(f'event {ev["index"]}: entry {entry:.3f} s, DAF {record["daf"]}, latency '
                               f'{record["latency_s"]}; ' + ', '.join(
                                   f'{s} r = {m["correlation"]}, NRMSE (raw) = {m["nrmse_raw"]} ({m["pairs"]} pairs)'
                                   for s, m in external.items()))
        limit = int(v['max_events'])
        self._write_summary(complete=bool(limit) and self.n_events >= limit)
        if limit and self.n_events >= limit:
            self._finish_run()

    def _write_summary(self, complete: bool, fault: str | None = None) -> None:
        latencies = [e['latency_s'] for e in self.events if e.get('latency_s') is not None]
        self.summary = {
            'session': self.session, 'mode': 'live_events', 'trigger': self.trigger,
            'scenario': self.built.scenario.name, 'namespace': self.get_namespace(), 'events': self.events,
            'n_events': self.n_events, 'events_in_summary': len(self.events),
            'events_path': str(self.values['events_path']) or None, 'complete': complete, 'fault': fault,
            'interrupted': getattr(self, 'interrupted_by', None),
            'ignored_triggers': self.ignored_triggers, 'rejected': self.rejected.as_dict(),
            'daf_max': max(self.event_dafs) if self.event_dafs else None,
            'latency_max_s': max(latencies) if latencies else None,
            'detector': self.detector.state() if self.detector is not None else None,
            'external_messages': {e['sensor']: e['count'] for e in self.external.values()},
            'record_bag': self.recording.summary() if self.recording is not None else None,
            'diagnostics': {'levels': {name: Level(level).name for name, level in self.worst_levels.items()}}}
        path = str(self.values['summary_path'])
        if path:
            atomic_write_text(Path(path), json.dumps(self.summary, indent=1) + '\n')

    def _finish_run(self) -> None:
        self.phase = Phase.DONE
        self._publish_diagnostics()
        if self.summary is None or self.fault:
            self._write_summary(complete=False, fault=self.fault)
        self._close_recording()
        self.finish(self.fault)

    def on_interrupt(self, reason: str) -> None:
        """Stopped (SIGINT/SIGTERM): the summary of the events so far, marked incomplete."""
        self.phase = Phase.DONE
        self.interrupted_by = reason
        self._write_summary(complete=False, fault=reason)
        self._close_recording()
        self.finish(reason)

    def _close_recording(self) -> None:
        if self.recording is not None:
            self.recording.close()

    def destroy_node(self) -> None:
        """Close the recording (what arrived is kept) before the node goes."""
        self._close_recording()
        super().destroy_node()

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
            statuses.append(status(self.status_name(f'monitor: {ext["sensor"]} external IMU'), level, text,
                                   {'topic': topic, 'messages': ext['count'], 'wall_gap_s': f'{gap:.3f}'},
                                   hardware_id=self.twin_id))
        trigger_level = ERROR if self.fault else OK
        trigger_values: dict[str, Any] = {'trigger': self.trigger, 'triggers': self.n_triggers,
                                          'ignored_triggers': self.ignored_triggers, **self.rejected.as_dict()}
        if self.detector is not None:
            trigger_values.update(self.detector.state())
        statuses.append(status(self.status_name('monitor: trigger'), trigger_level, self.fault or
                               f'{self.n_triggers} vehicles triggered', trigger_values, hardware_id=self.twin_id))
        daf = self.running_daf[0] if self.running_daf.size else math.nan
        shown = daf if math.isfinite(daf) else (self.event_dafs[-1] if self.event_dafs else math.nan)
        daf_level = level_for(shown, v['daf_warn'], v['daf_error']) if math.isfinite(shown) else OK
        statuses.append(status(self.status_name('monitor: DAF'), daf_level,
                               f'DAF {shown:.4f}' if math.isfinite(shown) else 'no crossing yet',
                               {'running_daf': _num(daf), 'last_event_daf': self.event_dafs[-1] if self.event_dafs
                                else None, 'max_event_daf': max(self.event_dafs) if self.event_dafs else None,
                                **{f'running_daf_{n}': _num(x) for n, x in zip(self.point_names, self.running_daf,
                                                                                strict=True)}},
                               hardware_id=self.twin_id))
        statuses.append(status(self.status_name('monitor: events'), OK, f'{self.n_events} events compared',
                               {'events': self.n_events, 'triggers': self.n_triggers}, hardware_id=self.twin_id))
        if self.last_event_status is not None:
            statuses.append(self.last_event_status)
        for st in statuses:
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            self.worst_levels[st.name] = max(self.worst_levels.get(st.name, OK), level)
        msg = diagnostic_array(time_from_ns(self._now_ns()), statuses)
        self.pub_diag.publish(msg)


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``live_events_node``: the monitor role of a triggered live twin."""
    return run_node_main(LiveEventsNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
