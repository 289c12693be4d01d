"""estimator_node: live virtual sensing, a thin rclpy shell over :class:`vbi_twin.model.kalman.ModalKalmanFilter`.

It fuses external IMUs (``sensor_msgs/Imu``, REP 145: +g on z) as they arrive, on ROS time, into the
modal Kalman filter of the scenario's twin (the same model and load input as ``vbi-twin bag estimate``,
docs/estimation.md), one filter step per IMU period. A sample goes to the step nearest its header stamp
(``twin time = stamp − external_time_offset``; twin time 0 is the scenario's crossing start). A step is
fused once every live sensor has delivered it, or once a sample ``max_latency`` later has arrived, or once
ROS time has passed it by ``max_latency`` (a dead sensor, or all of them: predict-only steps). Late,
duplicate and non-finite samples are rejected and counted.

Publishes, every ``publish_decimation`` steps, stamped with the step's ROS time, frame ``deck``:
- ``estimator/<point>/deflection`` (geometry_msgs/PoseWithCovarianceStamped): position = (x, y, w) of the
  deck point, w the filtered deflection (m, + up), covariance[14] = var(w) (m²); x, y exact (0), the
  rotations not estimated (1e9);
- ``estimator/<point>/acceleration`` (geometry_msgs/AccelWithCovarianceStamped): accel.linear.z = deck
  acceleration (m/s², + up, gravity excluded), covariance[14] = its variance (m²/s⁴); the rest 0 / 1e9;
- ``estimator/<sensor>/bias`` (geometry_msgs/AccelWithCovarianceStamped), per fused sensor, every
  ``diagnostics_period`` s once the filter runs: accel.linear.z = the estimated constant bias of the IMU's z
  reading (m/s², what it reads above its deck acceleration + ``external_gravity``), covariance[14] = its
  variance; frame = the IMU messages' frame_id; the rest 0 / 1e9 (a filter state, ``bias_std`` 0: none);
- ``/diagnostics``: per fused sensor the NIS (mean over the last ``nis_window`` fused samples and since
  the start) against its 95 % χ² bounds: OK inside, WARN above (model–bridge mismatch), STALE when the
  sensor has been silent for ``stale_after`` s.
Points: every scenario sensor and ``daf`` (the DAF reference point).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelWithCovarianceStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from vbi_twin.errors import FieldError
from vbi_twin.model import kalman
from vbi_twin.model.kinematics import entry_time

from . import topics
from .conversions import RejectedMessageError, read_imu, time_from_ns
from .node_support import OK, STALE, WARN, TwinNodeMixin, diagnostic_array, exit_now, run_node_main, status
from .params import COMMON, NodeParameter, declare, parameter_table, string_list

UNKNOWN_VARIANCE = 1e9          # covariance of the quantities not estimated (rotations)
CATCH_UP_LIMIT_S = 10.0         # ROS time further ahead of the stamps than this is another time base
RATE_SAMPLES = 16               # imu_rate 0: the rate from this many stamps of one sensor

ESTIMATOR = parameter_table(
    *(p for p in COMMON if p.name in ('scenario', 'speed', 'overrides', 'diagnostics_period', 'exit_when_done')),
    NodeParameter('imu_topics', [], 'external sensor_msgs/Imu topics to fuse (REP 145: +g on z)'),
    NodeParameter('imu_sensors', [], 'scenario sensor name of each IMU topic (same order)'),
    NodeParameter('imu_rate', 0.0, 'IMU sample rate = filter rate, Hz (0: from the first stamps)', 0.0, 100_000.0),
    NodeParameter('external_time_offset', 0.0, 'subtracted from IMU stamps (and ROS time) to get twin time, s',
                  -1e10, 1e10),
    NodeParameter('external_gravity', 9.80665, 'gravity on z in the IMUs (REP 145), m/s²', 0.0, 20.0),
    NodeParameter('noise_std', 0.01, 'IMU noise std when a message has no linear_acceleration_covariance[8], m/s²',
                  1e-9, 100.0),
    NodeParameter('contact_noise', kalman.NoiseSettings.contact_noise_rel,
                  'unmodelled contact force per filter step / static wheel load', 0.0, 100.0),
    NodeParameter('load_noise', kalman.NoiseSettings.load_noise_rel,
                  'unmodelled modal load per filter step / peak modal load', 0.0, 100.0),
    NodeParameter('scale_std', kalman.NoiseSettings.scale_std, 'prior std of each vehicle load scale', 1e-6, 100.0),
    NodeParameter('scale_walk', kalman.NoiseSettings.scale_walk, 'random-walk std of a load scale, 1/sqrt(s)',
                  0.0, 100.0),
    NodeParameter('bias_std', kalman.NoiseSettings.bias_std, 'prior std of each IMU\'s constant bias, m/s² '
                  '(0: no bias states)', 0.0, 100.0),
    NodeParameter('bias_walk', kalman.NoiseSettings.bias_walk, 'random-walk std (drift) of a bias, m/s²/sqrt(s)',
                  0.0, 100.0),
    NodeParameter('dynamic_band', kalman.DEFAULT_DYNAMIC_BAND, 'modes below this fraction of imu_rate are filter '
                  'states, the others quasi-static', 0.01, 0.5),
    NodeParameter('max_latency', 0.05, 'a step is fused at the latest this long (s) after its time', 0.0, 60.0),
    NodeParameter('publish_decimation', 1, 'publish the estimates every N filter steps', 1, 1_000_000),
    NodeParameter('nis_window', 500, 'fused samples per sensor in the windowed NIS on /diagnostics', 10, 1_000_000),
    NodeParameter('stale_after', 1.0, 'wall time without samples after which a sensor is STALE, s', 0.01, 600.0),
)


def launch_values(monitor: dict, replay_bag: str | None = None) -> dict:
    """The estimator's parameters in ``vbi-twin twin --estimate``: the monitor's scenario and its external
    (or replayed) IMUs, on the same time base, and the IMU rate of a replayed bag (so the filter is built
    before the twin starts; live IMUs: from their first stamps). FieldError when there are no IMUs."""
    imu_topics = string_list(monitor.get('external_imu_topics', []))
    if not imu_topics:
        raise FieldError('--estimate', 'needs IMUs to fuse: give --external-imu TOPIC=SENSOR or --replay BAG')
    values = {k: monitor[k] for k in ('scenario', 'speed', 'overrides') if k in monitor}
    if replay_bag:
        from vbi_twin.bags import bag_info, imu_topic
        info = bag_info(replay_bag)
        topic = imu_topic(string_list(monitor['external_imu_sensors'])[0])
        if topic in info.topics and info.topics[topic].count > 1 and info.duration_s > 0:
            values['imu_rate'] = float(round((info.topics[topic].count - 1) / info.duration_s, 6))
    return {**values, 'imu_topics': imu_topics, 'imu_sensors': string_list(monitor['external_imu_sensors']),
            'external_time_offset': float(monitor.get('external_time_offset', 0.0)), **(
                {'external_gravity': monitor['external_gravity']} if 'external_gravity' in monitor else {})}


class EstimatorNode(TwinNodeMixin, Node):
    """Live modal Kalman filter on the external IMUs (see the module docstring)."""

    def __init__(self, built=None, *, parameter_overrides: Sequence[Parameter] = (),
                 cli_args: Sequence[str] | None = None, context=None) -> None:
        super().__init__('estimator_node', parameter_overrides=list(parameter_overrides),
                         cli_args=list(cli_args) if cli_args else None, context=context)
        self._init_twin()
        self.values = v = declare(self, ESTIMATOR)
        self.exit_when_done = False
        imu_topics, sensors = string_list(v['imu_topics']), string_list(v['imu_sensors'])
        if not imu_topics or len(imu_topics) != len(sensors):
            raise FieldError('estimator_node.imu_sensors',
                             f'needs one scenario sensor per IMU topic ({len(imu_topics)} topics), got {sensors}')
        from .twin_model import load_built
        base = built or load_built(str(v['scenario']), float(v['speed']), list(v['overrides']))
        bad = [s for s in sensors if s not in base.sensors]
        if bad:
            raise FieldError('estimator_node.imu_sensors', f'unknown sensor(s) {bad}; scenario sensors: '
                                                           f'{sorted(base.sensors)}')
        self.base, self.built, self.sensors = base, base, sensors
        self.point_names = list(base.sensors) + ['daf']
        self.points = {**base.sensors, 'daf': base.daf_point}
        self.offset_ns = int(round(float(v['external_time_offset']) * 1e9))
        self.gravity = float(v['external_gravity'])
        ns, npts = len(sensors), len(self.point_names)
        self.setup = None                                  # the filter model, once the IMU rate is known
        self.dt = 0.0
        self.clock_mismatch = False
        self.early: list[tuple[int, int, float]] = []      # (sensor, stamp ns, value) before the rate is known
        self.r = np.full(ns, np.nan)                       # measurement variances, from the first message
        self.kf: kalman.ModalKalmanFilter | None = None
        self.pending: dict[int, np.ndarray] = {}           # step -> (ns,) samples, NaN = none yet
        self.newest = -(2**62)                             # newest step any sensor delivered
        self._no_samples = np.full(ns, np.nan)
        self.last_wall = [None] * ns
        self.windows = [deque(maxlen=int(v['nis_window'])) for _ in range(ns)]
        self.counts = {'received': 0, 'fused_steps': 0, 'predict_only_steps': 0, 'rejected_non_finite': 0,
                       'rejected_layout': 0, 'rejected_late': 0, 'rejected_duplicate': 0}
        self.out = {k: np.zeros(npts) for k in ('w', 'w_var', 'a', 'a_var')}
        self.pub_w = {p: self.create_publisher(PoseWithCovarianceStamped, f'estimator/{p}/deflection',
                                               topics.STATE_QOS) for p in self.point_names}
        self.pub_a = {p: self.create_publisher(AccelWithCovarianceStamped, f'estimator/{p}/acceleration',
                                               topics.STATE_QOS) for p in self.point_names}
        self._msg_w = {p: self._pose_template(p) for p in self.point_names}
        self._msg_a = {p: self._accel_template() for p in self.point_names}
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.pub_bias = [self.create_publisher(AccelWithCovarianceStamped, f'estimator/{s}/bias', topics.STATE_QOS)
                         for s in sensors]
        self._msg_bias = [self._accel_template() for _ in sensors]
        self.bias, self.bias_var = np.zeros(ns), np.zeros(ns)
        self.create_timer(0.02, self._on_timer)              # on ROS time: fuses the steps of dead sensors
        from .node_support import wall_timer
        wall_timer(self, float(v['diagnostics_period']), self._publish_diagnostics)
        self.imu_topics = imu_topics
        if float(v['imu_rate']) > 0:
            self._configure(1.0 / float(v['imu_rate']))
        # subscribed last: samples that arrive before the executor spins are handed over in one burst per topic,
        # not interleaved, so a slow start-up (the filter set-up above: 0.4 s) would make them late
        for j, topic in enumerate(imu_topics):       # a deep queue: a busy moment does not drop samples
            self.create_subscription(Imu, topic, lambda data, j=j: self._on_imu(j, data), topics.SENSOR_STREAM_QOS,
                                     raw=True)         # CDR bytes: read_imu takes what is fused off them

    def _configure(self, dt: float) -> None:
        """Build the filter for IMU period ``dt`` (s): the twin's crossing on a step dividing it."""
        from vbi_twin.analysis.estimate import Crossing, EstimateOptions, filter_setup, twin_input
        v, base = self.values, self.base
        path = base.traffic.paths[0]
        entry = entry_time(path, base.traffic.vehicles[0].contact_x, base.deck_length)
        speed = float(v['speed']) or float(path.speed)
        noise = kalman.NoiseSettings(contact_noise_rel=float(v['contact_noise']), load_noise_rel=float(v['load_noise']),
                                     scale_std=float(v['scale_std']), scale_walk=float(v['scale_walk']),
                                     bias_std=float(v['bias_std']), bias_walk=float(v['bias_walk']))
        opts = EstimateOptions(noise=noise, dynamic_band=float(v['dynamic_band']), overrides=tuple(v['overrides']))
        twin = twin_input(str(v['scenario']), Crossing(entry, speed, 1.0, 'scenario'), dt, tuple(v['overrides']))
        self.dt = dt
        self.setup = filter_setup(twin, self.sensors, opts)
        self.built = twin.built
        self.latency_steps = max(1, math.ceil(float(v['max_latency']) / dt))
        self.get_logger().info(f'estimator: fusing {dict(zip(self.imu_topics, self.sensors, strict=True))} at '
                               f'{1 / dt:g} Hz, {self.setup.model.m} dynamic modes, points {self.point_names}')
        early, self.early = self.early, []
        for j, stamp, value in sorted(early, key=lambda e: e[1]):
            self._accept(j, stamp, value)

    def _detect_rate(self) -> None:
        """imu_rate 0: the rate is the median stamp spacing of the first RATE_SAMPLES samples of a sensor."""
        for j in range(len(self.sensors)):
            stamps = np.sort([st for s, st, _ in self.early if s == j])
            if stamps.size >= RATE_SAMPLES:
                spacing = np.diff(stamps)
                spacing = spacing[spacing > 0]
                if spacing.size:
                    self._configure(float(np.median(spacing)) * 1e-9)
                return

    # ------------------------------------------------------------------ messages
    def _pose_template(self, point: str) -> PoseWithCovarianceStamped:
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = topics.DECK_FRAME
        x, y = self.points[point]
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
        msg.pose.pose.orientation.w = 1.0
        cov = [0.0] * 36
        for i in (21, 28, 35):
            cov[i] = UNKNOWN_VARIANCE
        msg.pose.covariance = cov
        return msg

    @staticmethod
    def _accel_template() -> AccelWithCovarianceStamped:
        msg = AccelWithCovarianceStamped()
        msg.header.frame_id = topics.DECK_FRAME
        cov = [0.0] * 36
        for i in (21, 28, 35):
            cov[i] = UNKNOWN_VARIANCE
        msg.accel.covariance = cov
        return msg

    def _step_of(self, stamp_ns: int) -> int:
        return int(round((stamp_ns - self.offset_ns) * 1e-9 / self.dt))

    def _on_imu(self, j: int, data: bytes) -> None:
        self.counts['received'] += 1
        try:
            sample = read_imu(data)
            value = sample.vertical_acceleration(self.gravity)
        except RejectedMessageError as exc:              # reason 'layout' or 'non_finite'
            self.counts[f'rejected_{exc.reason}'] += 1
            return
        if not math.isfinite(self.r[j]):
            self._msg_bias[j].header.frame_id = sample.frame_id
            var = sample.accel_z_var
            self.r[j] = var if math.isfinite(var) and var > 0 else float(self.values['noise_std'])**2
            if self.kf is not None:
                self.kf.r[j] = self.r[j]
        stamp = sample.stamp_ns
        if self.setup is None:
            self.early.append((j, stamp, value))
            self._detect_rate()
            return
        self._accept(j, stamp, value)

    def _accept(self, j: int, stamp_ns: int, value: float) -> None:
        """One finite sample of sensor j: queue it at its step and fuse what is ready."""
        k = self._step_of(stamp_ns)
        if self.kf is not None and k <= self.kf.k:
            self.counts['rejected_late'] += 1
            return
        row = self.pending.get(k)
        if row is None:
            row = self.pending[k] = self._no_samples.copy()
        if math.isfinite(row[j]):
            self.counts['rejected_duplicate'] += 1
            return
        row[j] = value
        self.newest = max(self.newest, k)
        self.last_wall[j] = time.monotonic()
        self._advance()

    def _on_timer(self) -> None:
        """On ROS time: steps older than max_latency are fused with what they have (predict-only if nothing)."""
        now = self.get_clock().now().nanoseconds
        if now <= 0 or self.kf is None or self.setup is None:
            return
        horizon = self._step_of(now) - self.latency_steps
        if horizon - self.kf.k > CATCH_UP_LIMIT_S / self.dt:
            # ROS time is far ahead of the stamps (another time base, e.g. a replayed bag without /clock):
            # only the samples pace the filter
            if not self.clock_mismatch:
                self.clock_mismatch = True
                self.get_logger().warning(f'ROS time is {(horizon - self.kf.k) * self.dt:.3g} s ahead of the IMU '
                                          'stamps: steps are fused as samples arrive, not on ROS time')
            return
        self._advance(horizon)

    def _ready(self, k: int, horizon: int | None) -> bool:
        """Step k can be fused: every sensor has delivered it, or a sample max_latency later has arrived, or
        (``horizon``) ROS time is max_latency past it."""
        if horizon is not None and k <= horizon:
            return True
        row = self.pending.get(k)
        return (row is not None and not np.isnan(row).any()) or self.newest >= k + self.latency_steps

    def _advance(self, horizon: int | None = None) -> None:
        """Fuse every step that is ready, in order."""
        if self.kf is None:
            if not self.pending:
                return
            first = min(self.pending)
            if not self._ready(first, horizon):
                return
            default = float(self.values['noise_std'])**2
            self.kf = kalman.ModalKalmanFilter(self.setup.model, self.setup.load,
                                               np.where(np.isfinite(self.r), self.r, default), k_start=first)
        kf = self.kf
        while True:
            k = kf.k + 1
            if not self._ready(k, horizon):
                break
            row = self.pending.pop(k, None)
            if row is None and horizon is None and not self.pending:
                break
            kf.step(row if row is not None else self._no_samples)
            if row is None:
                self.counts['predict_only_steps'] += 1
            else:
                self.counts['fused_steps'] += 1
            for s in range(len(self.sensors)):
                nu, S = kf.innovation[s], kf.innovation_var[s]
                if math.isfinite(nu):
                    self.windows[s].append(nu * nu / S)
            if (kf.k - self.setup.twin.k0) % int(self.values['publish_decimation']) == 0:
                self._publish(kf.k)

    def _publish(self, k: int) -> None:
        o = self.out
        self.kf.outputs(o['w'], o['w_var'], o['a'], o['a_var'])
        stamp = time_from_ns(self.offset_ns + int(round(k * self.dt * 1e9)))
        for i, p in enumerate(self.point_names):
            mw = self._msg_w[p]
            mw.header.stamp = stamp
            mw.pose.pose.position.z = float(o['w'][i])
            mw.pose.covariance[14] = float(o['w_var'][i])
            self.pub_w[p].publish(mw)
            ma = self._msg_a[p]
            ma.header.stamp = stamp
            ma.accel.accel.linear.z = float(o['a'][i])
            ma.accel.covariance[14] = float(o['a_var'][i])
            self.pub_a[p].publish(ma)

    def _publish_bias(self) -> None:
        """Each fused IMU's bias estimate, stamped with the filter step's ROS time."""
        self.kf.bias(self.bias, self.bias_var)
        if not self.setup.model.n_bias:
            return
        stamp = time_from_ns(self.offset_ns + int(round(self.kf.k * self.dt * 1e9)))
        for j, msg in enumerate(self._msg_bias):
            msg.header.stamp = stamp
            msg.accel.accel.linear.z = float(self.bias[j])
            msg.accel.covariance[14] = float(self.bias_var[j])
            self.pub_bias[j].publish(msg)

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self) -> None:
        statuses = []
        node_id = self.get_fully_qualified_name()          # hardware_id: which estimator (several may run)
        if self.kf is not None:
            self._publish_bias()
        now = time.monotonic()
        stale_after = float(self.values['stale_after'])
        for s, name in enumerate(self.sensors):
            window = self.windows[s]
            total = self.kf.stats[s] if self.kf is not None else kalman.InnovationStats()
            values: dict[str, object] = {'fused': total.fused, 'missing': total.missing,
                                         'nis_mean': total.nis_mean}
            if self.kf is not None and self.setup.model.n_bias:
                values.update(bias_m_s2=float(self.bias[s]), bias_sigma_m_s2=math.sqrt(self.bias_var[s]))
            level, message = OK, 'consistent'
            if window:
                mean = float(np.mean(window))
                lo, hi = kalman.nis_bounds(len(window))
                values.update(nis_window_mean=mean, nis_window=len(window), nis_low=lo, nis_high=hi)
                if mean > hi:
                    level, message = WARN, f'NIS {mean:.3g} above its 95 % bound {hi:.3g}: model and bridge disagree'
                elif mean < lo:
                    message = f'NIS {mean:.3g} below {lo:.3g}: conservative process noise'
            last = self.last_wall[s]
            if last is None or now - last > stale_after:
                level, message = STALE, 'no samples' if last is None else f'silent for {now - last:.1f} s'
            statuses.append(status(f'vbi_twin/estimator/{name}', level, message, values, node_id))
        scale = self.kf.load_scale if self.kf is not None else np.ones(len(self.base.traffic.vehicles))
        statuses.append(status('vbi_twin/estimator', OK, 'running' if self.kf is not None else 'waiting for IMUs',
                               {**self.counts, 'step': self.kf.k if self.kf is not None else -1,
                                'load_scale': ', '.join(f'{x:.4f}' for x in scale)}, node_id))
        self.pub_diag.publish(diagnostic_array(self.get_clock().now().to_msg(), statuses))


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``estimator_node``."""
    return run_node_main(EstimatorNode, args)


if __name__ == '__main__':
    exit_now(main())
