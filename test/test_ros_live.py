"""Live twin: wall-clock pacing, external IMU topics compared as they arrive, bag replay and recording.

A real rosbag2 — made here by ``vbi-twin bag synth`` from the current lab-beam scenario (128 Hz, 1 mm/s²
noise, a 1 s lead-in; labelled synthetic) — is re-published raw by the replay node with its recorded
timing; the monitor compares each replayed IMU with the twin's virtual IMU at the same sensor while the
twin runs in realtime, and records what it saw to a new bag. The start-up ordering is checked on the
monitor itself: it holds the twin's start until the replay is connected, and holds a vehicle position
that arrives before the crossing start until it has that start.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')


import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.experimental.events_executor import EventsExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from vbi_twin import bags as bag_io  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.conversions import imu_msg, time_from_ns  # noqa: E402
from vbi_twin.ros.launcher import TwinOptions, run_twin  # noqa: E402
from vbi_twin.ros.monitor_node import END_GRACE_S, MonitorNode  # noqa: E402
from vbi_twin.ros.node_support import STALE, Phase  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
BAG_RATE_HZ = 128.0
pytestmark = [pytest.mark.ros]


def crossing_samples(built) -> int:
    """Bag IMU samples within the crossing, t = k / 128 Hz in [0, n_steps·dt]: 574 on the lab beam (4.48 s)."""
    return int(built.n_steps * built.dt * BAG_RATE_HZ) + 1


@pytest.fixture(scope='module')
def bag(tmp_path_factory) -> Path:
    """A synthetic IMU bag of the lab-beam crossing, written by the bags module's CLI."""
    out = tmp_path_factory.mktemp('bags') / 'lab_synth'
    proc = subprocess.run([sys.executable, '-m', 'vbi_twin.cli', 'bag', 'synth', LAB, '--out', str(out), '--rate',
                           '128', '--noise', '0.001', '--seed', '1', '--delay', '1', '--storage', 'mcap'],
                          capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=100)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.timeout(120)
@pytest.mark.timing
def test_replay_through_real_nodes_compares_measured_and_virtual_imus(bag, tmp_path):
    record = tmp_path / 'recorded'
    outcome = run_twin(TwinOptions(scenario=LAB, replay=str(bag), realtime=True, realtime_factor=1.0,
                                   out_dir=str(tmp_path / 'out'),
                                   node_params={'monitor_node': {'record_bag': str(record)}}))
    assert outcome.exit_code == 0, outcome.message
    s = outcome.summary
    built = build(load_scenario(LAB))
    # realtime pacing: the bridge, which paces, takes the 4.48 s crossing in 4.48 s of wall time (never faster
    # than the wall clock); the monitor's rate, measured from its first batch's arrival to its last, carries
    # their delivery delays on a loaded machine (one executor for all nodes: ±0.4 s, RTF 0.93-1.04 seen)
    duration = built.n_steps * built.dt
    assert duration <= outcome.node_stats['bridge_node']['crossing_wall_s'] <= 1.05 * duration
    assert 0.8 <= s['real_time_factor'] <= 1.1
    assert s['daf'] == pytest.approx(run(built).daf, rel=1e-12)
    for sensor in ('midspan', 'quarter_span'):
        ext = s['external'][sensor]
        assert ext['topic'] == f'replay/bridge/imu/{sensor}'
        # every sample of the crossing pairs (one may sit a rounding outside it at t = 0), none lost
        assert ext['pairs'] >= crossing_samples(built) - 1, ext
        assert ext['correlation'] > 0.9                # the bag is this scenario plus 1 mm/s² noise
        assert ext['nrmse_raw'] < 0.5
        assert abs(ext['bias_m_s2']) < 1e-3            # gravity handled: REP 145 +g on z in both
        # the replay starts with the crossing: not stale before its first sample (the summary's worst level)
        assert s['diagnostics']['levels'][f'{s["namespace"].strip("/")}/monitor: {sensor} measured vs twin'] != 'STALE'
    info = bag_io.bag_info(record)          # topics recorded under their fully qualified names
    ns = outcome.namespace
    assert f'{ns}/replay/bridge/imu/midspan' in info.topics and f'{ns}/bridge/state_batch' in info.topics
    assert info.topics[f'{ns}/replay/bridge/imu/midspan'].count >= 500


@pytest.mark.timeout(150)
@pytest.mark.slow
def test_replay_with_bag_clock_one_process_per_node(bag, tmp_path):
    outcome = run_twin(TwinOptions(scenario=LAB, replay=str(bag), realtime=True, realtime_factor=1.0,
                                   bag_clock=True, processes=True, out_dir=str(tmp_path / 'out')))
    assert outcome.exit_code == 0, outcome.message
    s = outcome.summary
    # the replay is connected to the monitor before the twin's t0 and starts at it, and the monitor's deep
    # queue keeps what arrives while it is busy: every sample of the crossing pairs, not only those after the
    # processes found each other (before: 495-569 of 574 under load)
    for sensor in ('midspan', 'quarter_span'):
        ext = s['external'][sensor]
        assert ext['pairs'] >= crossing_samples(build(load_scenario(LAB))) - 1, ext
        assert ext['correlation'] > 0.99, ext            # side by side: 0.9998 with the bag's 1 mm/s² noise
    # the vehicle's early positions wait for the monitor's crossing start (before: 13-15 bad_stamp)
    assert s['rejected']['rejected_total'] == 0, s['rejected']


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_live_one_process_per_node_rejects_nothing(tmp_path):
    """A normal live run: the vehicle's first positions (stamped t0 + k·dt) can reach the monitor before its own
    copy of the crossing start; they wait for it, so nothing of a clean run is counted as rejected."""
    outcome = run_twin(TwinOptions(scenario=LAB, realtime=True, processes=True, out_dir=str(tmp_path / 'out')))
    assert outcome.exit_code == 0, outcome.message
    assert outcome.summary['complete']
    assert outcome.summary['rejected']['rejected_total'] == 0, outcome.summary['rejected']


@pytest.fixture
def context():
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope='module')
def lab():
    return build(load_scenario(LAB))


def _monitor(context, built, namespace: str, **params) -> MonitorNode:
    """A monitor of the lab beam in its own namespace (not spun unless a test does)."""
    overrides = [Parameter('scenario', value=LAB), Parameter('session', value='unit')]
    overrides += [Parameter(name, value=value) for name, value in params.items()]
    return MonitorNode(built, parameter_overrides=overrides, cli_args=['--ros-args', '-r', f'__ns:={namespace}'],
                       context=context)


@pytest.mark.timeout(60)
def test_monitor_starts_the_twin_once_the_replayed_imus_are_connected(context, lab):
    monitor = _monitor(context, lab, '/unit_connect', wait_for_external=True, peer_timeout=30.0,
                       external_imu_topics=['replay/bridge/imu/midspan'], external_imu_sensors=['midspan'])
    driver = rclpy.create_node('replay_node', namespace='/unit_connect', context=context)
    executor = EventsExecutor(context=context)
    try:
        executor.add_node(monitor)
        executor.add_node(driver)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        assert monitor.batch_subscription is None      # the bridge's step 0 waits for this subscription
        driver.create_publisher(Imu, 'replay/bridge/imu/midspan', topics.SENSOR_QOS)
        end = time.monotonic() + 20
        while monitor.batch_subscription is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        assert monitor.batch_subscription is not None
    finally:
        executor.shutdown()
        driver.destroy_node()
        monitor.destroy_node()


@pytest.mark.timeout(60)
def test_monitor_without_its_replay_starts_the_twin_after_half_the_peer_timeout(context, lab):
    monitor = _monitor(context, lab, '/unit_no_replay', wait_for_external=True, peer_timeout=1.0,
                       external_imu_topics=['replay/bridge/imu/midspan'], external_imu_sensors=['midspan'])
    executor = EventsExecutor(context=context)
    try:
        executor.add_node(monitor)
        end = time.monotonic() + 10
        while monitor.batch_subscription is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        assert monitor.batch_subscription is not None
        assert time.monotonic() - monitor.start_wall >= 0.5
    finally:
        executor.shutdown()
        monitor.destroy_node()


def _replayed_monitor(context, built, namespace: str) -> MonitorNode:
    """A monitor comparing a 128 Hz replay whose crossing starts at bag time 1.0 s, told its last step has
    arrived (as the bridge's last state batch does): it now waits only for the replay's last samples."""
    monitor = _monitor(context, built, namespace, external_imu_topics=['replay/bridge/imu/midspan'],
                       external_imu_sensors=['midspan'], external_time_offset=1.0)
    monitor.last_step_wall = time.monotonic()
    return monitor


def _replay_sample(monitor: MonitorNode, k: int) -> None:
    """Sample k of the replay (bag time 1.0 + k / 128 s) as it arrives."""
    stamp = time_from_ns(round((1.0 + k / BAG_RATE_HZ) * 1e9))
    monitor._on_external('replay/bridge/imu/midspan',
                         serialize_message(imu_msg(stamp, 'imu_midspan', 9.80665, 9.80665)))


@pytest.mark.timeout(60)
def test_monitor_summary_waits_for_the_external_samples_still_in_flight(context, lab):
    monitor = _replayed_monitor(context, lab, '/unit_in_flight')
    try:
        last = crossing_samples(lab) - 1               # the crossing's last sample (t = 4.4766 s of 4.48 s)
        for k in range(last):
            _replay_sample(monitor, k)
        monitor._finish_when_paired()
        assert monitor.summary is None                 # sample `last` is due inside the crossing: waited for
        _replay_sample(monitor, last)
        assert monitor.summary is not None             # the next would be after the crossing: written at once
        assert time.monotonic() - monitor.last_step_wall < END_GRACE_S
    finally:
        monitor.destroy_node()


@pytest.mark.timeout(60)
def test_monitor_summary_does_not_wait_for_a_stream_gone_silent(context, lab):
    monitor = _replayed_monitor(context, lab, '/unit_silent')
    try:
        for k in range(100):                           # the stream stops at t = 0.77 s of the crossing
            _replay_sample(monitor, k)
        monitor._finish_when_paired()
        assert monitor.summary is None                 # still live: it may deliver more
        time.sleep(float(monitor.values['stale_warn']))
        monitor._finish_when_paired()
        assert monitor.summary is not None             # silent for stale_warn: not waited for any longer
        assert time.monotonic() - monitor.last_step_wall < END_GRACE_S
    finally:
        monitor.destroy_node()


@pytest.mark.timeout(60)
def test_an_external_imu_is_not_late_before_the_crossing_but_silent_through_it_is_stale(context, lab):
    """Before the crossing (and for stale_warn into it) an external IMU without a sample is STALE on
    /diagnostics but not counted in the summary's worst levels; at the crossing's end a sensor that never
    published is counted STALE."""
    monitor = _monitor(context, lab, '/unit_pending', external_imu_topics=['site/imu/midspan'],
                       external_imu_sensors=['midspan'])
    name = 'unit_pending/monitor: midspan measured vs twin'
    try:
        levels = {n: level for n, level, *_ in monitor._levels()}
        assert levels[name] == STALE                      # never OK without a sample
        monitor._publish_diagnostics()
        assert name not in monitor.worst_levels           # ... but not late yet: the crossing has not begun
        monitor.phase = Phase.DONE                        # the crossing is over and nothing ever came
        monitor._publish_diagnostics()
        assert monitor.worst_levels[name] == STALE
    finally:
        monitor.destroy_node()
