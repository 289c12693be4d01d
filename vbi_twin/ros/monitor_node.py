"""monitor_node: running DAF, diagnostics and the end-of-crossing summary of the twin.

Inputs: ``bridge/modal_state`` (every step), ``vehicle/wheel_loads`` (every step) and, live, external
IMU topics named by parameters. The running DAF at each configured point is ``max|w_dyn|`` so far
(Hermite-refined between steps, ``response.refined_peak_abs``) over ``max|w_sta|`` so far, the
quasi-static deck response to the static axle loads at the received wheel positions. The summary at
the end of the crossing uses the library's definitions exactly as ``vbi-twin simulate``
(``response.refined_peak_abs`` over the received history, ``response.quasi_static_response`` on the
same dense time grid), so the two are comparable number for number.

``/diagnostics`` levels: DAF limit (``daf_warn``/``daf_error``), stale inputs (``stale_warn``/
``stale_error``: simulation-time lag of an input behind the bridge, or wall time without messages),
model–measurement mismatch (NRMSE of an external IMU against the virtual IMU at the same sensor).
"""

from __future__ import annotations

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
from sensor_msgs.msg import Imu, JointState, PointCloud2

from vbi_twin.atomic import atomic_write, atomic_write_text
from vbi_twin.errors import FieldError
from vbi_twin.model import response
from vbi_twin.model.coupling import SimulationResult
from vbi_twin.numbers import finite_or_none as _num
from vbi_twin.scenario import BuiltScenario, static_flexibility
from vbi_twin.signals.dsp import PairStatistics

from . import topics
from .conversions import (
    CloudReader,
    JointStateCodec,
    OtherSessionError,
    RejectedMessageError,
    StepClock,
    ns_from_time,
    read_imu,
)
from .monitor_session import CrossingHistory
from .node_support import (
    OK,
    STALE,
    WARN,
    Interrupted,
    Level,
    Phase,
    TwinNodeMixin,
    diagnostic_array,
    exit_now,
    interruptible,
    level_for,
    raw_sender,
    run_node_main,
    signal_name,
    status,
    wall_timer,
)
from .params import MONITOR, check_thresholds, declare, external_imus, string_list
from .recording import TwinRecording, output_topics, subscribe_raw
from .state_batch import StateBatchLayout
from .twin_model import load_built, wheel_names

DAF_LEVEL_MIN_STATIC = 0.2    # DAF levels apply once the static peak so far is 20 % of the crossing's
END_GRACE_S = 1.0             # wall s the summary waits at most after the last step for external samples in flight
REFERENCE_POINT = 'reference'  # DAF point name of the scenario's reference point (``built.daf_point``)


class MonitorNode(TwinNodeMixin, Node):
    """Running DAF, /diagnostics and the end-of-crossing summary (JSON + plot, written atomically)."""

    def __init__(self, built: BuiltScenario | None = None, *, parameter_overrides: Sequence[Parameter] = (),
                 cli_args: Sequence[str] | None = None, context=None) -> None:
        super().__init__('monitor_node', parameter_overrides=list(parameter_overrides),
                         cli_args=list(cli_args) if cli_args else None, context=context)
        self._init_twin()
        self.values = declare(self, MONITOR, cross_check=check_thresholds)
        v = self.values
        self.exit_when_done = bool(v['exit_when_done'])
        self._remove_stale_outputs()
        self.built = built or load_built(str(v['scenario']), float(v['speed']), list(v['overrides']))
        b = self.built
        self.clock = StepClock(b.dt)
        self.last_step = b.n_steps
        nt = self.last_step + 1

        # DAF points: the scenario's reference point and the sensors
        available = {REFERENCE_POINT: b.daf_point, **b.sensors}
        names = string_list(v['daf_points']) or list(available)
        unknown = [n for n in names if n not in available]
        if unknown:
            raise FieldError('monitor_node.daf_points', f'unknown point(s) {unknown}; allowed: {sorted(available)}')
        self.point_names = names
        self.points = np.array([available[n] for n in names], float)
        self.flex = static_flexibility(b.beam, b.all_modes, self.points)
        self.wheels = wheel_names(b.traffic)
        # the crossing's received histories and running DAF (no rclpy: monitor_session.CrossingHistory)
        self.crossing = CrossingHistory(b, self.points, self.flex, len(self.wheels))
        self.point_phi = self.crossing.point_phi                                        # (n_pts, m)
        self.n_modes = b.bridge.n_modes
        self.batch_layout = StateBatchLayout(self.n_modes, self.wheels)
        # expected quasi-static peak of the crossing, for gating the DAF level early in the crossing
        t_dense = np.linspace(0.0, self.clock.seconds(self.last_step), max(4001, nt))
        self.expected_static_peak = np.max(np.abs(response.quasi_static_response(self.flex, b.traffic, t_dense)),
                                           axis=0)

        self.last_modal_wall: float | None = None
        self.last_loads_wall: float | None = None
        self.worst_levels: dict[str, int] = {}
        self.session = str(v['session'])
        self.other_session = 0                   # state batches of another twin session, ignored
        self.first_wall: float | None = None     # wall time the first batch arrived ...
        self.first_batch_step = 0                # ... and the last step it held (rates are measured from there)
        self.commit_wall_s = (0.0, 0.0)          # the bridge's commit clock at that step and at the last step received
        self.last_step_wall: float | None = None  # wall time the crossing's last step arrived
        self.summary: dict[str, Any] | None = None

        # external IMUs
        self.external: dict[str, dict[str, Any]] = {}
        for topic, sensor in external_imus(v, b.sensors):
            x, y = b.sensors[sensor]
            self.external[topic] = ext = {'sensor': sensor, 'stats': PairStatistics(), 'pending': [],
                                          'phi': b.bridge.shapes.values(np.array([x]), np.array([y]))[0],
                                          'last_wall': None, 'count': 0, 'newest_s': -math.inf, 'spacing_s': 0.0}
            ext['subscription'] = self.create_subscription(
                Imu, topic, lambda data, t=topic: self._on_external(t, data), topics.SENSOR_STREAM_QOS, raw=True)

        self.oma = None                           # live OMA of the external IMUs (oma_window_s > 0)
        if float(v['oma_window_s']) > 0 and self.external:
            from .oma_hook import OmaHook
            self.oma = OmaHook(self, b, [e['sensor'] for e in self.external.values()], v)
        self.pub_daf = self.create_publisher(JointState, topics.DAF, topics.STATE_QOS)
        self.send_daf = raw_sender(self.pub_daf)
        self.raw_daf = JointStateCodec(self.point_names, '', (len(self.point_names), 0, 0))
        self._no_values = np.zeros(0)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.create_subscription(JointState, topics.CROSSING_START, self._on_crossing_start, topics.START_QOS)
        self.recording = (TwinRecording(str(v['record_bag']), 'monitor_node', b.scenario.name)
                          if v['record_bag'] else None)
        self.time_base_known = False              # the crossing start (or the first state batch) has arrived
        self.batch_subscription = None            # bridge/state_batch, which the bridge's step 0 waits for
        self.batch_reader = CloudReader(self.session, self.batch_layout.columns)
        self._connect_inputs()
        wall_timer(self, float(v['diagnostics_period']), self._publish_diagnostics)
        wall_timer(self, 0.1, self._watchdog)
        if self.recording is not None:
            subscribe_raw(self, self.recording, output_topics(b, clock=True))
        ext_names = [e['sensor'] for e in self.external.values()] or 'none'
        self.get_logger().info(f'monitor: DAF at {names}, external IMUs {ext_names}')

    # ------------------------------------------------------------------ inputs
    def _on_batch(self, data: bytes) -> None:
        """A block of consecutive steps from the bridge (received raw): modal state, wheel positions and applied
        loads."""
        if self.summary is not None:
            return
        try:
            stamp_ns, cloud = self.batch_reader.read(data)
            rows = self.batch_layout.split(cloud)
            steps = rows.step
            if self.last_modal_step < 0 and rows.step.size:     # the time base, if its crossing start is late
                self.clock = StepClock(self.built.dt, stamp_ns - StepClock(self.built.dt).ns(int(rows.step[0])))
            if steps.size == 0 or np.any(np.diff(steps) != 1) or self.clock.step_of_ns(stamp_ns) != steps[0]:
                raise RejectedMessageError('bad_stamp', 'rows must be consecutive steps starting at the stamp')
            if steps[0] != self.last_modal_step + 1:
                reason = 'stale_stamp' if steps[0] <= self.last_modal_step else 'future_stamp'
                raise RejectedMessageError(reason, f'batch starts at step {steps[0]}, expected '
                                                   f'{self.last_modal_step + 1}')
            if steps[-1] > self.last_step:
                raise RejectedMessageError('future_stamp', f'step {steps[-1]} beyond the crossing ({self.last_step})')
        except OtherSessionError as exc:
            self.ignore(topics.STATE_BATCH, exc)
            return
        except RejectedMessageError as exc:
            self.reject(topics.STATE_BATCH, exc)
            return
        now = time.monotonic()
        self._time_base_known()
        if self.first_wall is None:
            self.first_wall, self.first_batch_step = now, int(steps[-1])
            self.commit_wall_s = (float(rows.commit_wall_s[-1]),) * 2
        self.commit_wall_s = (self.commit_wall_s[0], float(rows.commit_wall_s[-1]))
        self.last_modal_wall = now
        # the vehicle's input: the loads the bridge applied
        if self.crossing.store(steps, rows.xi, rows.xi_dot, rows.xi_ddot, rows.contact_x, rows.contact_load,
                               rows.vehicle_loads):
            self.last_loads_wall = now
        self._drain_external()
        daf = self.raw_daf.encode(self.clock.ns(self.last_modal_step), self.running_daf, self._no_values,
                                  self._no_values)
        self.send_daf(daf)
        if self.recording is not None:
            self._record(topics.STATE_BATCH, 'sensor_msgs/msg/PointCloud2', data, topics.STATE_QOS)
            self._record(topics.DAF, 'sensor_msgs/msg/JointState', daf, topics.STATE_QOS)
        if self.last_modal_step >= self.last_step:
            self.last_step_wall = now
            self._finish_when_paired()

    # the crossing's state, read where the node reports it (kept in ``self.crossing``)
    xi = property(lambda self: self.crossing.xi)
    xi_dot = property(lambda self: self.crossing.xi_dot)
    xi_ddot = property(lambda self: self.crossing.xi_ddot)
    have_modal = property(lambda self: self.crossing.have_modal)
    have_loads = property(lambda self: self.crossing.have_loads)
    contact_x = property(lambda self: self.crossing.contact_x)
    contact_q = property(lambda self: self.crossing.contact_q)
    running_daf = property(lambda self: self.crossing.running_daf)
    sta_peak = property(lambda self: self.crossing.sta_peak)
    dyn_peak = property(lambda self: self.crossing.dyn_peak)
    last_modal_step = property(lambda self: self.crossing.last_modal_step)
    last_loads_step = property(lambda self: self.crossing.last_loads_step)
    point_history = property(lambda self: self.crossing.point_history)

    # ------------------------------------------------------------------ external sensors (live twin)
    def _on_crossing_start(self, msg: JointState) -> None:
        """The bridge's crossing start: its stamp is the time base of the twin's outputs (ROS time live); the
        end of the run (event index < 0) changes nothing."""
        if self.crossing_started(msg) is None:
            return
        self.clock = StepClock(self.built.dt, ns_from_time(msg.header.stamp))
        self._time_base_known()

    def _external_offset_s(self) -> float:
        """Subtracted from external stamps to get twin time: ``external_time_offset``, or (0) the crossing's
        start on ROS time."""
        return float(self.values['external_time_offset']) or self.clock.epoch_ns * 1e-9

    def _on_external(self, topic: str, data: bytes) -> None:
        """One external IMU sample, as CDR bytes (``read_imu``)."""
        ext = self.external[topic]
        try:
            sample = read_imu(data)
            a = sample.vertical_acceleration(float(self.values['external_gravity']))
        except RejectedMessageError as exc:
            self.reject(topic, exc)
            return
        ext['last_wall'] = time.monotonic()
        ext['count'] += 1
        stamp_s = sample.stamp_ns * 1e-9
        if stamp_s > ext['newest_s']:
            if math.isfinite(ext['newest_s']):
                ext['spacing_s'] = stamp_s - ext['newest_s']
            ext['newest_s'] = stamp_s
        ext['pending'].append((stamp_s, a))
        if self.oma is not None:
            self.oma.push(ext['sensor'], stamp_s, a)
        if self.recording is not None:
            # on the time base of the twin's own outputs (k·dt, or t0 + k·dt on ROS time live)
            self._record(topic, 'sensor_msgs/msg/Imu', data, topics.SENSOR_QOS, external=True)
        self._drain_external()
        if self.last_step_wall is not None:
            self._finish_when_paired()

    def _finish_when_paired(self) -> None:
        """After the last step: write the summary once no external IMU can still deliver a sample inside the
        crossing, or ``END_GRACE_S`` (wall s) after the last step at most.

        An external stream runs beside the twin, not in lock-step with it (a replay paces on its own timer, a
        sensor driver on its own), so its last samples of the crossing may arrive just after the bridge's last
        state batch. A stream is waited for while its next sample (newest stamp + its last spacing, s) is still
        inside the crossing and it is live (a sample within ``stale_warn`` wall s)."""
        if self.summary is not None:
            return
        now = time.monotonic()
        t_end = self.clock.seconds(self.last_step) + self._external_offset_s()     # on the external time base
        in_flight = [ext for ext in self.external.values()
                     if ext['newest_s'] + ext['spacing_s'] <= t_end and ext['last_wall'] is not None
                     and now - ext['last_wall'] < float(self.values['stale_warn'])]
        if in_flight and now - self.last_step_wall < END_GRACE_S:
            return
        if in_flight:
            names = ', '.join(ext['sensor'] for ext in in_flight)
            self.get_logger().warning(f'summary {END_GRACE_S:g} s after the last step without the crossing\'s last '
                                      f'samples of {names}')
        self._finish_crossing()

    def _drain_external(self) -> None:
        """Pair external samples with the virtual IMU (linear in time between steps) once the twin has them."""
        if self.last_modal_step < 1:
            return
        t_twin = self.clock.seconds(self.last_modal_step)
        t_end = self.clock.seconds(self.last_step)
        offset = self._external_offset_s()
        for ext in self.external.values():
            shifted = [(stamp - offset, a) for stamp, a in ext['pending']]
            ready = [(t, a) for t, a in shifted if t <= t_twin]
            ext['pending'] = [(t + offset, a) for t, a in shifted if t_twin < t <= t_end]   # later ones never pair
            if not ready:
                continue
            ts = np.array([t for t, _ in ready])
            meas = np.array([a for _, a in ready])
            ok = ts >= 0
            k = np.clip(np.floor(ts[ok] / self.clock.dt).astype(int), 0, self.last_modal_step - 1)
            frac = ts[ok] / self.clock.dt - k
            a0 = self.xi_ddot[k] @ ext['phi']
            a1 = self.xi_ddot[k + 1] @ ext['phi']
            ext['stats'].update(meas[ok], a0 + frac * (a1 - a0))

    # ------------------------------------------------------------------ diagnostics
    def _levels(self) -> list[tuple[str, int, str, dict[str, object], bool]]:
        """(status name, level, message, values, counted) for the DAF, each input and each external IMU;
        ``counted``: the level goes into the summary's worst levels (False for an IMU not late yet)."""
        v = self.values
        now = time.monotonic()
        out = []
        # DAF limit
        gate = self.sta_peak >= DAF_LEVEL_MIN_STATIC * self.expected_static_peak
        daf_now = np.where(gate, self.running_daf, np.nan)
        worst = float(np.nanmax(daf_now)) if np.any(np.isfinite(daf_now)) else float('nan')
        level = level_for(worst, v['daf_warn'], v['daf_error']) if math.isfinite(worst) else OK
        text = f'max running DAF {worst:.4f}' if math.isfinite(worst) else 'no DAF yet'
        values = {n: f'{d:.6f}' for n, d in zip(self.point_names, self.running_daf, strict=True)}
        out.append((self.status_name('monitor: DAF'), level, text, values, True))
        # stale inputs: simulation-time lag behind the bridge, or wall time without any message; the vehicle's input
        # is the loads the bridge applied (state batches), so no vehicle topic is taken at its output rate
        done = self.summary is not None
        for name, last_step, last_wall in (('bridge', self.last_modal_step, self.last_modal_wall),
                                           ('vehicle', self.last_loads_step, self.last_loads_wall)):
            lag_sim = max(0, self.last_modal_step - last_step) * self.clock.dt
            gap = 0.0 if (last_wall is None or done) else now - last_wall
            if last_step >= self.last_step:     # that input has delivered the whole crossing
                gap = 0.0
            lag = max(lag_sim, gap)
            level = level_for(lag, v['stale_warn'], v['stale_error'])
            if last_wall is None:
                level, msg = OK, 'waiting for the first message'
            else:
                msg = f'{name} input {level.name.lower() if level else "fresh"}: lag {lag:.3f} s'
            out.append((self.status_name(f'monitor: {name} input'), level, msg,
                        {'last_step': last_step, 'lag_sim_s': f'{lag_sim:.6f}', 'wall_gap_s': f'{gap:.3f}'}, True))
        # external IMUs: staleness and model–measurement mismatch
        for topic, ext in self.external.items():
            stats: PairStatistics = ext['stats']
            nrmse = _metric(stats, 'nrmse')     # accelerometer offset (gravity, bias) removed
            level = level_for(nrmse, v['mismatch_warn'], v['mismatch_error']) if math.isfinite(nrmse) else OK
            gap = 0.0 if ext['last_wall'] is None or done else now - ext['last_wall']
            level = max(level, level_for(gap, v['stale_warn'], v['stale_error']))
            text = f'NRMSE {nrmse:.3f}, {stats.n} pairs' if stats.n else 'no pairs yet'
            name = self.status_name(f'monitor: {ext["sensor"]} measured vs twin')
            counted = True
            if ext['last_wall'] is None:
                level = STALE                   # never published since the monitor started: never OK
                # ... but before the crossing and for stale_warn into it a stream that starts with the crossing
                # (a replay) is not late yet: STALE on /diagnostics, not counted in the summary's worst levels
                # (at the crossing's end it is: a sensor silent through a whole crossing is STALE there too)
                running_s = 0.0 if self.first_wall is None else now - self.first_wall
                counted = self.phase == Phase.DONE or running_s >= float(v['stale_warn'])
                text = f'no sample {running_s:.1f} s into the crossing' if counted else 'no sample yet'
            out.append((name, level, text,
                        {'topic': topic, 'pairs': stats.n, 'nrmse_raw': f'{nrmse:.6f}',
                         'correlation': f'{stats.correlation:.6f}', 'bias_m_s2': f'{stats.bias:.6f}',
                         'peak_ratio': f'{_metric(stats, "peak_ratio"):.6f}',
                         'wall_gap_s': f'{gap:.3f}', 'messages': ext['count']}, counted))
        if self.oma is not None:
            out.append(self.oma.status())
        return out

    def _publish_diagnostics(self) -> None:
        if self.first_wall is None and not self.external:
            return
        statuses = []
        for name, level, message, values, counted in self._levels():
            if counted:
                self.worst_levels[name] = max(self.worst_levels.get(name, OK), level)
            statuses.append(status(name, level, message, values, hardware_id=self.twin_id))
        rej = self.rejected.as_dict()
        statuses.append(status(self.status_name('monitor: input validation'), WARN if self.rejected.total else OK,
                               f'{self.rejected.total} messages rejected', rej, self.twin_id))
        self.pub_diag.publish(diagnostic_array(self.diagnostics_stamp(max(self.last_modal_step, 0)), statuses))

    def _connect_inputs(self) -> None:
        """Subscribe to ``bridge/state_batch``, the subscription the bridge waits for before its step 0, once the
        inputs needed from the crossing's first instant are there: with ``wait_for_external`` (``vbi-twin twin
        --replay``) a publisher on every external IMU topic, so the replay is discovered (seconds across
        processes under load) before t₀ and not inside the crossing, whose best-effort samples sent before the
        match would be lost. After ``peer_timeout``/2 (wall s) without one it subscribes anyway, with a
        warning, so the bridge's own peer wait never fails for a missing replay."""
        if self.batch_subscription is not None:
            return
        if self.values['wait_for_external']:
            missing = [t for t, ext in self.external.items() if ext['subscription'].get_publisher_count() == 0]
            limit = 0.5 * float(self.values['peer_timeout'])
            if missing and time.monotonic() - self.start_wall < limit:
                return
            if missing:
                self.get_logger().warning(f'no publisher on {", ".join(missing)} after {limit:g} s; starting the '
                                          f'twin without it')
        self.batch_subscription = self.create_subscription(PointCloud2, topics.STATE_BATCH, self._on_batch,
                                                           topics.STATE_QOS, raw=True)

    def _watchdog(self) -> None:
        """Connect the inputs at start-up; give up (summary of what arrived, fault) when the bridge never
        starts or stops mid-crossing."""
        self._connect_inputs()
        if self.last_step_wall is not None:
            self._finish_when_paired()
        if self.summary is not None or not self.exit_when_done:
            return
        now = time.monotonic()
        timeout = float(self.values['peer_timeout'])
        if self.last_modal_wall is None and now - self.start_wall > timeout + float(self.values['step_timeout']):
            self._finish_crossing(f'no modal state from bridge_node within {timeout:g} s')
        elif self.last_modal_wall is not None and now - self.last_modal_wall > timeout:
            self._finish_crossing(f'bridge_node lost: no modal state for {timeout:g} s after step '
                                  f'{self.last_modal_step}')

    # ------------------------------------------------------------------ end of crossing
    def _remove_stale_outputs(self) -> None:
        """Remove a summary, history or plot left at the output paths by an earlier run, so nothing found
        there afterwards can pass for this run's (each is written atomically at the end)."""
        for name in ('summary_path', 'history_path', 'plot_path'):
            if self.values[name]:
                Path(str(self.values[name])).unlink(missing_ok=True)

    def on_interrupt(self, reason: str) -> None:
        """Stopped by a signal: write the summary of what arrived, marked incomplete (no plot: exit fast)."""
        if self.summary is None:
            self._finish_crossing(reason, plot=False)
        self.finish(reason)

    def _finish_crossing(self, fault: str | None = None, plot: bool = True) -> None:
        if fault:
            self.get_logger().error(fault)
            self.fault = fault
        if self.last_loads_step < self.last_step and self.fault is None:
            self.fault = (f'vehicle_node lost: wheel loads stopped after step {self.last_loads_step} of '
                          f'{self.last_step}; the DAF covers a partial crossing')
            self.get_logger().error(self.fault)
        self.phase = Phase.DONE
        self._publish_diagnostics()
        v = self.values
        try:      # a stop signal before or during the writing: the summary says so, the process stops at once
            with interruptible():
                self.summary = self.compute_summary()
                if v['summary_path']:
                    write_json(Path(str(v['summary_path'])), self.summary)
                if v['history_path']:
                    self.write_history(Path(str(v['history_path'])))
                if v['plot_path'] and plot:
                    try:
                        write_summary_plot(Path(str(v['plot_path'])), self)
                    except Exception as exc:  # noqa: BLE001 - a plot failure must not lose the summary
                        self.get_logger().error(f'plot failed: {exc}')
        except Interrupted as stopped:
            self.stop_signal = stopped.signum
            self.summary = self.compute_summary()            # complete: false, interrupted: the signal
            if v['summary_path']:
                write_json(Path(str(v['summary_path'])), self.summary)
        self._close_recorder()
        s = self.summary
        self.get_logger().info(f'crossing summary: DAF {s["daf"]} at the reference point '
                               f'({s["steps_received"]}/{self.last_step + 1} steps, complete: {s["complete"]})')
        self.finish(None if s['complete'] else self.fault or (
            f'interrupted by {signal_name(self.stop_signal)}' if self.stop_signal is not None else
            f'incomplete crossing: {s["missing_steps"]} modal states missing'))

    def compute_summary(self) -> dict[str, Any]:
        """The end-of-crossing summary (JSON-ready), DAF computed as ``vbi-twin simulate`` does.

        ``complete`` only when every step arrived, the vehicle sent loads to the last step, and nothing
        failed or interrupted the run; otherwise ``daf_partial`` is true and ``fault`` says why.
        """
        b = self.built
        dyn, sta, dafs = self.crossing.final_daf()
        ref = self.point_names.index(REFERENCE_POINT) if REFERENCE_POINT in self.point_names else 0
        # the twin's pace on the bridge's clock (the batches' commit times), not on this node's: across processes
        # the monitor may take the batches in bursts (one quiet run's arrivals gave RTF 169 for a bridge at 17)
        wall = self.commit_wall_s[1] - self.commit_wall_s[0]
        timed_steps = self.last_modal_step - self.first_batch_step
        levels = {name: Level(level).name for name, level in self.worst_levels.items()}
        worst = Level(max(self.worst_levels.values(), default=OK))
        missing = self.crossing.missing_steps
        vehicle_lost = self.crossing.vehicle_lost
        complete = missing == 0 and not vehicle_lost and self.fault is None and self.stop_signal is None
        daf_level = levels.get(self.status_name('monitor: DAF'), 'OK')
        return {
            'scenario': b.scenario.name,
            'namespace': self.get_namespace(),
            'session': str(self.values['session']),
            'speed_m_s': [float(p.speed) for p in b.traffic.paths],
            'daf': _num(dafs[ref]),
            'max_dynamic_m': _num(dyn[ref]),
            'max_static_m': _num(sta[ref]),
            'reference_point_m': [float(x) for x in b.daf_point],
            'daf_point': self.point_names[ref],
            'daf_partial': not complete,
            'daf_level': daf_level,
            'worst_level': worst.name,
            'points': {name: {'x_m': float(self.points[i, 0]), 'y_m': float(self.points[i, 1]),
                              'daf': _num(dafs[i]), 'max_dynamic_m': _num(dyn[i]), 'max_static_m': _num(sta[i])}
                       for i, name in enumerate(self.point_names)},
            'dt_s': b.dt,
            'n_steps': int(self.last_step),
            'steps_received': int(self.have_modal.sum()),
            'missing_steps': missing,
            'loads_received': int(self.have_loads.sum()),
            'complete': complete,
            'vehicle_lost': vehicle_lost,
            'last_loaded_step': int(self.last_loads_step),
            'fault': self.fault,
            'interrupted': None if self.stop_signal is None else signal_name(self.stop_signal),
            'diagnostics': {'worst_level': worst.name, 'levels': levels},
            'rejected': self.rejected.as_dict(),
            'ignored_other_session': self.other_session,
            'record_bag': self.recording.summary() if self.recording is not None else None,
            'external': {ext['sensor']: {'topic': topic, **ext['stats'].summary()}
                         for topic, ext in self.external.items()},
            'wall_time_s': wall,
            'steps_per_s': float(timed_steps / wall) if wall > 0 and timed_steps > 0 else None,
            'real_time_factor': float(timed_steps * self.clock.dt / wall) if wall > 0 and timed_steps > 0 else None,
        }

    def received_result(self) -> SimulationResult:
        """The received histories as the engine's SimulationResult (``CrossingHistory.received_result``)."""
        return self.crossing.received_result()

    def write_history(self, path: Path) -> None:
        """Received time histories as NPZ, atomically (``CrossingHistory.history_arrays``)."""
        arrays = self.crossing.history_arrays(self.point_names)
        atomic_write(path, lambda handle: np.savez(handle, **arrays))

    def destroy_node(self) -> None:
        """Close the recording (what arrived is kept) before the node goes."""
        self._close_recorder()
        super().destroy_node()

    def _close_recorder(self) -> None:
        if self.recording is not None:
            self.recording.close()

    def _record(self, topic: str, msgtype: str, data: bytes, qos, external: bool = False) -> None:
        """One message the monitor reads (or sends) itself, to the recording (``recording.TwinRecording``)."""
        self.recording.write(self.resolve_topic_name(topic), msgtype, data, [topics.bag_qos(qos)], external)

    def _time_base_known(self) -> None:
        """The twin's time base is known: the recording places what waited for it (a co-simulation's stamps
        k·dt are logged from the wall-clock instant of the crossing start)."""
        if self.time_base_known:
            return
        self.time_base_known = True
        if self.recording is not None:
            epoch = self.clock.epoch_ns
            self.recording.set_time_base(epoch, external_shift_ns=round(self._external_offset_s() * 1e9) - epoch,
                                         log_offset_ns=time.time_ns() if epoch == 0 else 0)


def _metric(stats: PairStatistics, name: str) -> float:
    """A PairStatistics metric with the mean offset (``bias``) removed (``<name>_at(offset)`` in signals.dsp)."""
    return float(getattr(stats, f'{name}_at')(stats.bias))


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON (indented, newline-terminated) to ``path`` atomically."""
    atomic_write_text(path, json.dumps(data, indent=2) + '\n')


def write_summary_plot(path: Path, monitor: MonitorNode) -> None:
    """Dynamic vs quasi-static displacement at the DAF points and the deck acceleration, PNG written
    atomically."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    b = monitor.built
    n = monitor.last_modal_step + 1
    t = np.arange(n) * monitor.clock.dt
    have = monitor.have_modal[:n]
    w = monitor.point_history if monitor.point_history is not None else monitor.xi[:n] @ monitor.point_phi.T
    sta = response.quasi_static_response(monitor.flex, b.traffic, t)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, name in enumerate(monitor.point_names):
        axes[0].plot(t[have], 1e3 * w[have, i], label=f'{name} dynamic')
        axes[0].plot(t, 1e3 * sta[:, i], '--', label=f'{name} quasi-static')
    axes[0].set_ylabel('deck displacement (mm, up)')
    axes[0].legend(fontsize=8)
    s = monitor.summary or {}
    axes[0].set_title(f'{b.scenario.name}: twin over ROS 2 topics, DAF {s.get("daf", float("nan")):.4f} '
                      f'at the reference point')
    axes[1].plot(t[have], monitor.xi_ddot[:n][have] @ monitor.point_phi.T)
    axes[1].set_ylabel('deck acceleration (m/s²)')
    axes[1].set_xlabel('simulation time (s)')
    fig.tight_layout()
    try:
        atomic_write(path, lambda handle: fig.savefig(handle, format='png', dpi=110))
    finally:
        plt.close(fig)


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``monitor_node``."""
    return run_node_main(MonitorNode, args)


if __name__ == '__main__':
    exit_now(main())
