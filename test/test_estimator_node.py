"""Live virtual sensing: the estimator node (its own process, real DDS, own domain and namespace) fuses two
IMU streams published here at 128 Hz, wall-clock stamped; its filtered midspan deflection equals the offline
filter's on the same samples, the IMU that dies half-way is predict-only and reported STALE on
/diagnostics."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import AccelWithCovarianceStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from vbi_twin.analysis.estimate import Crossing, EstimateOptions, filter_setup, twin_input  # noqa: E402
from vbi_twin.model import kalman  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.conversions import ns_from_time, time_from_ns  # noqa: E402
from vbi_twin.ros.launcher import stop_processes  # noqa: E402
from vbi_twin.ros.node_support import level_int  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
RATE = 128.0
G = 9.80665
SENSORS = ('quarter_span', 'midspan')
pytestmark = [pytest.mark.ros]


def _samples(n: int, lead: int, dead_from: int, seed: int = 3) -> np.ndarray:
    """(n, 2) deck accelerations of the lab crossing at 128 Hz, ``lead`` samples of rest first, 2 mm/s² noise;
    the midspan IMU silent (NaN) from sample ``dead_from``."""
    from vbi_twin.analysis.twin import load_built, signals_from_result
    from vbi_twin.scenario import run
    built = load_built(LAB)
    sig = signals_from_result(built, run(built).result)
    t = np.arange(n) / RATE - lead / RATE
    z = np.column_stack([np.interp(t, sig.t, sig.sensors[s], left=0.0) for s in SENSORS])
    z += np.random.default_rng(seed).normal(0.0, 0.002, z.shape)
    z[dead_from:, 1] = np.nan
    return z


def _node(namespace: str, domain: int, offset_ns: int, *params: str, rate: float = RATE) -> subprocess.Popen:
    """An estimator node in its own process on the lab beam's two IMUs at ``rate`` Hz (``params``: more -p)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=str(ROOT))
    cmd = [sys.executable, '-m', 'vbi_twin.ros.estimator_node', '--ros-args', '-r', f'__ns:={namespace}',
           '-p', f'scenario:={LAB}', '-p', "imu_topics:=['imu/quarter_span','imu/midspan']",
           '-p', "imu_sensors:=['quarter_span','midspan']", '-p', f'imu_rate:={rate!r}',
           '-p', f'external_time_offset:={offset_ns * 1e-9!r}', *[a for p in params for a in ('-p', p)]]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


class _Driver:
    """The test's side over real DDS: per estimator namespace, IMU publishers and subscriptions to the
    midspan deflection (step stamp ns -> (w, var)), the IMU biases and /diagnostics; publishes samples
    z (n, 2) (deck acceleration + what the IMU adds: g, bias) stamped ``t0_ns + k / 128 s``."""

    def __init__(self, domain: int, namespaces: list[str], t0_ns: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node('estimator_test_driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.t0_ns, self.namespaces = t0_ns, namespaces
        self.received: dict[str, dict[int, tuple[float, float]]] = {ns: {} for ns in namespaces}
        self.bias: dict[str, dict[str, list]] = {ns: {s: [] for s in SENSORS} for ns in namespaces}
        self.diagnostics: list[DiagnosticArray] = []
        self.pubs = {}
        for ns in namespaces:
            self.node.create_subscription(
                PoseWithCovarianceStamped, f'{ns}/estimator/midspan/deflection',
                lambda m, ns=ns: self.received[ns].__setitem__(ns_from_time(m.header.stamp),
                                                               (m.pose.pose.position.z, m.pose.covariance[14])),
                topics.STATE_QOS)
            for s in SENSORS:
                self.node.create_subscription(AccelWithCovarianceStamped, f'{ns}/estimator/{s}/bias',
                                              self.bias[ns][s].append, topics.STATE_QOS)
            self.pubs[ns] = [self.node.create_publisher(Imu, f'{ns}/imu/{s}', topics.SENSOR_QOS) for s in SENSORS]
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      topics.DIAGNOSTICS_QOS)
        self.msg = Imu()
        self.msg.linear_acceleration_covariance[8] = 0.002**2

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)

    def publish(self, ns: str, z: np.ndarray, k: int) -> None:
        msg = self.msg
        msg.header.stamp = time_from_ns(self.t0_ns + k * 1_000_000_000 // 128)
        for j, p in enumerate(self.pubs[ns]):
            if np.isfinite(z[k, j]):
                msg.header.frame_id = f'{SENSORS[j]}_imu'
                msg.linear_acceleration.z = float(z[k, j])
                p.publish(msg)

    def run(self, procs: dict[str, subprocess.Popen], samples: dict[str, np.ndarray], expected: int) -> None:
        """Wait for discovery, publish every namespace's samples at 128 Hz (wall clock), collect."""
        deadline = time.monotonic() + 90
        while any(p.get_subscription_count() == 0 for pubs in self.pubs.values() for p in pubs) or any(
                self.node.count_publishers(f'{ns}/estimator/midspan/deflection') == 0 for ns in self.namespaces):
            dead = [name for name, proc in procs.items() if proc.poll() is not None]
            assert time.monotonic() < deadline and not dead, procs[dead[0]].stdout.read() if dead else 'timeout'
            self.executor.spin_once(timeout_sec=0.05)
        # the first sample again until its estimate comes back: discovery is complete both ways (a repeat
        # the node already has is rejected as a duplicate)
        deadline = time.monotonic() + 20
        while not all(self.received.values()):
            assert time.monotonic() < deadline, 'no estimate of the first sample'
            for ns in self.namespaces:
                if not self.received[ns]:
                    self.publish(ns, samples[ns], 0)
            for _ in range(4):
                self.executor.spin_once(timeout_sec=0.05)
        n = min(z.shape[0] for z in samples.values())
        start = time.monotonic()
        for k in range(1, n):
            for ns in self.namespaces:
                self.publish(ns, samples[ns], k)
            self.executor.spin_once(timeout_sec=0.0)
            while time.monotonic() < start + k / RATE:
                self.executor.spin_once(timeout_sec=max(0.0, start + k / RATE - time.monotonic()))
        deadline = time.monotonic() + 20
        while (any(len(r) < expected for r in self.received.values()) or not self.diagnostics) and \
                time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        self.spin(1.0)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def online(self, ns: str, offset_ns: int, lead: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Record rows (step + lead) of the received midspan deflection, its values and variances."""
        steps = {int(round((stamp - offset_ns) * 1e-9 * RATE)): v for stamp, v in self.received[ns].items()}
        ks = np.array(sorted(steps))
        return ks + lead, np.array([steps[k][0] for k in ks]), np.array([steps[k][1] for k in ks])


@pytest.mark.timeout(120)
def test_live_estimator_equals_offline_filter_and_reports_a_dead_imu(ros_domain):
    n, lead, dead_from = 320, 64, 192
    z = _samples(n, lead, dead_from)
    domain = ros_domain
    namespace = f'/est{os.getpid()}'
    t0_ns = time.time_ns() + 100 * 1_000_000_000          # stamps ahead of ROS time: only the samples pace the filter
    offset_ns = t0_ns + lead * 1_000_000_000 // 128
    proc = _node(namespace, domain, offset_ns, 'stale_after:=0.5', 'diagnostics_period:=0.2')
    driver = _Driver(domain, [namespace], t0_ns)
    try:
        driver.run({'estimator_node': proc}, {namespace: z + G}, n - 8)  # the last max_latency of steps waits
    finally:
        driver.close()
        stop_processes({'estimator_node': proc}, signal.SIGINT, grace_s=10.0)
    assert proc.returncode == 130, proc.stdout.read()          # SIGINT: a clean shutdown

    # offline: the same model and samples through the record driver
    twin = twin_input(LAB, Crossing(0.0, 0.5, 1.0, 'scenario'), 1 / RATE)
    setup = filter_setup(twin, list(SENSORS), EstimateOptions())
    rec = kalman.filter_record(setup.model, setup.load, z, np.full(2, 0.002**2), k0=-lead)
    offline = kalman.record_outputs(setup.model, setup.load, rec, smoothed=False)
    j = list(setup.points).index('midspan')
    rows, online_w, online_var = driver.online(namespace, offset_ns, lead)
    assert rows.size >= n - 10
    peak = np.abs(offline['w'][:, j]).max()
    assert np.max(np.abs(online_w - offline['w'][rows, j])) < 1e-9 * peak
    assert np.allclose(online_var, offline['w_var'][rows, j], rtol=1e-9, atol=0)
    # the dead IMU: its samples stop being fused, and /diagnostics says it is silent
    latest = {s.name: s for d in driver.diagnostics for s in d.status}
    mid = latest['vbi_twin/estimator/midspan']
    assert level_int(mid.level) == 3, mid.message            # STALE
    values = {kv.key: kv.value for kv in mid.values}
    assert int(values['fused']) == dead_from and int(values['missing']) >= rows.size - dead_from - 1
    assert level_int(latest['vbi_twin/estimator/quarter_span'].level) == 3   # silent now too (the stream ended)


def _estimator_counts(diagnostics: list[DiagnosticArray]) -> dict[str, int]:
    """The counters of the last ``vbi_twin/estimator`` status in ``diagnostics`` ({} if none)."""
    last = [st for d in diagnostics for st in d.status if st.name == 'vbi_twin/estimator']
    return {kv.key: int(kv.value) for kv in last[-1].values if kv.key != 'load_scale'} if last else {}


def _layout_rejections(diagnostics: list[DiagnosticArray]) -> int:
    return _estimator_counts(diagnostics).get('rejected_layout', 0)


@pytest.mark.timeout(120)
def test_a_node_joining_a_running_1khz_stream_fuses_every_sample_it_receives(ros_domain):
    """The IMUs stream at 1 kHz before the node exists (as on a bridge): samples that reach it while it sets
    up its filter must not come in one burst per topic, which fuses steps without the other sensor and
    rejects its samples as late. Every step from the first received is fused with both sensors; a truncated
    message is rejected and counted."""
    rate, seconds = 1000.0, 1.5
    domain = ros_domain
    namespace = f'/est_join{os.getpid()}'
    t0_ns = time.time_ns() + 100 * 1_000_000_000          # stamps ahead of ROS time: only the samples pace the filter
    driver = _Driver(domain, [namespace], t0_ns)
    proc = None
    try:
        msg, pubs = driver.msg, driver.pubs[namespace]
        start, k, joined = time.monotonic(), 0, None
        proc = _node(namespace, domain, t0_ns, 'diagnostics_period:=0.2', rate=rate)
        while joined is None or k < joined + seconds * rate:
            assert time.monotonic() - start < 90 and proc.poll() is None, 'estimator_node did not come up'
            msg.header.stamp = time_from_ns(t0_ns + k * 1_000_000)
            for j, p in enumerate(pubs):
                msg.linear_acceleration.z = G + 0.01 * j
                p.publish(msg)
            if joined is None and all(p.get_subscription_count() for p in pubs):
                joined = k
            k += 1
            driver.executor.spin_once(timeout_sec=0.0)
            while time.monotonic() < start + k / rate:
                driver.executor.spin_once(timeout_sec=max(0.0, start + k / rate - time.monotonic()))
        # a truncated message: rejected and counted. It is best effort, like the stream, and the node may still
        # be working through the stream's tail: wait for a report that counts it (resent if it was lost)
        truncated, sent = serialize_message(msg)[:100], 0
        deadline = time.monotonic() + 30
        while _layout_rejections(driver.diagnostics) < 1:
            assert time.monotonic() < deadline and proc.poll() is None, 'the truncated message was never counted'
            pubs[0].publish(truncated)
            sent += 1
            driver.spin(2.0)
    finally:
        driver.close()
        if proc is not None:
            stop_processes({'estimator_node': proc}, signal.SIGINT, grace_s=10.0)
    counts = _estimator_counts(driver.diagnostics)
    assert counts, 'no diagnostics'
    assert counts['received'] >= seconds * rate               # both streams reached the node
    assert counts['rejected_late'] == 0 and counts['rejected_duplicate'] == 0, counts
    assert 1 <= counts['rejected_layout'] <= sent, (counts, sent)      # each counted once, none lost but by DDS
    assert counts['predict_only_steps'] == 0, counts
    assert counts['fused_steps'] >= counts['received'] // 2 - int(0.05 * rate), counts   # all but the last max_latency


DAMPED = 'modes.damping={type: modal, ratios: 0.01}'     # ambient vibration needs damped modes
BIAS = (0.05, 0.03)                                       # m/s² on quarter_span, midspan: typical MEMS offsets


@pytest.mark.timeout(300)
def test_live_estimator_is_not_biased_by_a_constant_imu_bias(tmp_path, ros_domain):
    """Three estimator nodes (own processes, one domain, three namespaces) fed a ``bag synth`` record of the
    damped lab beam (ambient vibration 2 mm/s², noise 1 mm/s²) at 128 Hz, wall-clock stamped: node ``bias``
    gets it with 0.05 / 0.03 m/s² of IMU bias, ``plain`` the same with its bias states off
    (``bias_std:=0``), ``clean`` it without bias. The midspan deflection error against the truth (the
    matched twin's crossing) of ``bias`` is that of ``clean`` and ten times smaller than ``plain``'s; it
    equals the offline filter on the same samples; the bias estimate is published (frame of the IMU) and
    on /diagnostics."""
    from vbi_twin.analysis.estimate import read_measurements
    from vbi_twin.analysis.synth import SensorBias, SynthOptions, VehicleEvent, synth_record
    from vbi_twin.analysis.twin import load_built
    built = load_built(LAB, overrides=[DAMPED])
    entry_twin = built.traffic.paths[0].time_at(-float(np.max(built.traffic.vehicles[0].contact_x)))
    lead, duration = 128, 7.0                                # 1 s of ambient vibration before the twin starts
    event = VehicleEvent(entry_twin + lead / RATE, 0.5)
    epoch = time.time_ns()
    records = {}
    for name, bias in (('clean', ()), ('bias', tuple(SensorBias(s, b) for s, b in zip(SENSORS, BIAS, strict=True)))):
        synth_record(built, [event], tmp_path / name, SynthOptions(noise_std=0.001, ambient_rms=0.002, seed=6,
                                                                   include_position=False, epoch_ns=epoch,
                                                                   bias=bias), duration)
        meas = read_measurements(tmp_path / name, list(SENSORS))
        assert meas.names == list(SENSORS)
        records[name] = meas.z                               # as the IMUs report it: g (and bias) included
    n = records['clean'].shape[0]
    domain = ros_domain
    t0_ns = time.time_ns() + 100 * 1_000_000_000          # stamps ahead of ROS time: only the samples pace the filter
    offset_ns = t0_ns + lead * 1_000_000_000 // 128
    spaces = {label: f'/bias_{label}{os.getpid()}' for label in ('bias', 'plain', 'clean')}
    common = (f'overrides:=["{DAMPED}"]', 'diagnostics_period:=0.5')
    procs = {label: _node(ns, domain, offset_ns, *common, *(('bias_std:=0.0',) if label == 'plain' else ()))
             for label, ns in spaces.items()}
    driver = _Driver(domain, list(spaces.values()), t0_ns)
    samples = {spaces['bias']: records['bias'], spaces['plain']: records['bias'], spaces['clean']: records['clean']}
    try:
        driver.run(procs, samples, n - 8)
    finally:
        driver.close()
        stop_processes(procs, signal.SIGINT, grace_s=10.0)
    assert all(p.returncode == 130 for p in procs.values()), {k: p.stdout.read()[-2000:] for k, p in procs.items()}

    # the truth: the matched twin's crossing (open loop), on the node's own model and time base
    twin = twin_input(LAB, Crossing(entry_twin, 0.5, 1.0, 'scenario'), 1 / RATE, (DAMPED,))
    setup = filter_setup(twin, list(SENSORS), EstimateOptions(overrides=(DAMPED,)))
    j = list(setup.points).index('midspan')
    truth = kalman.open_loop_outputs(setup.model, setup.load, n, k0=-lead)['w'][:, j]
    peak = np.abs(truth).max()
    errors = {}
    for label, ns in spaces.items():
        rows, w, _ = driver.online(ns, offset_ns, lead)
        assert rows.size >= n - 10, (label, rows.size)
        errors[label] = float(np.sqrt(np.mean((w - truth[rows])**2)) / peak)
    assert errors['clean'] < 0.03, errors
    assert errors['bias'] < 1.1 * errors['clean'], errors
    assert errors['plain'] > 5 * errors['bias'], errors      # measured: 0.0099 / 0.0099 / 0.102 (10×)
    # offline equals online with the bias states
    rec = kalman.filter_record(setup.model, setup.load, records['bias'] - G, np.full(2, 0.002**2), k0=-lead)
    offline = kalman.record_outputs(setup.model, setup.load, rec, smoothed=False)
    rows, w, var = driver.online(spaces['bias'], offset_ns, lead)
    assert np.max(np.abs(w - offline['w'][rows, j])) < 1e-9 * peak
    assert np.allclose(var, offline['w_var'][rows, j], rtol=1e-9, atol=0)
    # the bias estimate: published in the IMU's frame and on /diagnostics; none without bias states
    for s, b in zip(SENSORS, BIAS, strict=True):
        last = driver.bias[spaces['bias']][s][-1]
        assert last.header.frame_id == f'{s}_imu'
        assert abs(last.accel.accel.linear.z - b) < max(3 * np.sqrt(last.accel.covariance[14]), 2e-3), last
        assert abs(driver.bias[spaces['clean']][s][-1].accel.accel.linear.z) < 2e-3
        assert not driver.bias[spaces['plain']][s]
    values = {kv.key: float(kv.value) for d in driver.diagnostics for st in d.status
              if st.name == 'vbi_twin/estimator/midspan' and st.hardware_id == f'{spaces["bias"]}/estimator_node'
              for kv in st.values if kv.key.startswith('bias')}
    assert abs(values['bias_m_s2'] - BIAS[1]) < 2e-3 and values['bias_sigma_m_s2'] > 0


def test_estimate_needs_imus_and_takes_the_replayed_bag_rate():
    from vbi_twin.errors import FieldError
    from vbi_twin.ros.estimator_node import launch_values
    with pytest.raises(FieldError, match='--estimate'):
        launch_values({'scenario': LAB})
    bag = ROOT / 'data' / 'lab_beam_synthetic_128hz'
    values = launch_values({'scenario': LAB, 'external_imu_topics': ['replay/bridge/imu/midspan'],
                            'external_imu_sensors': ['midspan'], 'external_time_offset': 1.0}, str(bag))
    assert values['imu_topics'] == ['replay/bridge/imu/midspan'] and values['imu_sensors'] == ['midspan']
    assert values['imu_rate'] == pytest.approx(128.0, rel=2e-3) and values['external_time_offset'] == 1.0


@pytest.mark.timeout(240)
def test_twin_replay_with_estimate_runs_the_estimator_beside_the_twin(tmp_path):
    """``twin --replay BAG --estimate``: the twin's crossing is unaffected (exit 0, complete), the estimator
    ran in its own process with the bag's IMUs and was stopped cleanly."""
    import yaml

    from vbi_twin.ros.launcher import LAUNCH_PARAMS, TwinOptions, run_twin
    outcome = run_twin(TwinOptions(scenario=LAB, replay=str(ROOT / 'data' / 'lab_beam_synthetic_128hz'),
                                   estimate=True, out_dir=str(tmp_path), timeout_s=180))
    assert outcome.exit_code == 0, outcome.message
    assert outcome.summary['complete']
    params = yaml.safe_load((tmp_path / LAUNCH_PARAMS).read_text())
    section = next(v['ros__parameters'] for k, v in params.items() if k.endswith('estimator_node'))
    assert sorted(section['imu_sensors']) == ['midspan', 'quarter_span'] and section['imu_rate'] > 100
