"""Faults and bad input with real nodes over real DDS.

- a vehicle node killed mid-crossing: the bridge continues in free vibration after its step timeout,
  the monitor reports the stale input at ERROR, the launcher exits non-zero naming the node;
- NaN/inf, a wrong number of wheels, a stamp from the past: rejected, counted in /diagnostics, and the
  crossing is still exactly the reference one (state not corrupted);
- a late-starting node: the others wait for it, by name (a foreign subscriber is no peer); a peer that never
  comes: a clear message and exit 1;
- a bad params file or scenario: one line naming the field, exit code 2.
"""

from __future__ import annotations

import json
import math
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
from rclpy.context import Context  # noqa: E402
from rclpy.experimental.events_executor import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from rostools import ros_nodes, wait_for_graph  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402

from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.bridge_node import BridgeNode  # noqa: E402
from vbi_twin.ros.conversions import JointStateTemplate, cloud_fields, cloud_msg  # noqa: E402
from vbi_twin.ros.launcher import start_node, stop_processes  # noqa: E402
from vbi_twin.ros.monitor_node import MonitorNode  # noqa: E402
from vbi_twin.ros.node_support import level_int  # noqa: E402
from vbi_twin.ros.twin_model import wheel_names  # noqa: E402
from vbi_twin.ros.vehicle_node import VehicleNode  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def _env() -> dict[str, str]:
    """The environment of a twin subprocess, read when it starts (ROS_DOMAIN_ID as this process has it now)."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


CLI = [sys.executable, '-m', 'vbi_twin.cli']
pytestmark = [pytest.mark.ros]


def _children(pid: int) -> dict[int, str]:
    """Direct child processes of ``pid``: {pid: command line}."""
    out = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
            ppid = int(stat.rsplit(')', 1)[1].split()[1])
            if ppid == pid:
                out[int(entry.name)] = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_vehicle_killed_mid_crossing_bridge_goes_free_and_launcher_fails(tmp_path):
    params = tmp_path / 'fault.params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    step_timeout: 0.5\n    diagnostics_period: 0.1\n'
                      '/**/monitor_node:\n  ros__parameters:\n    stale_warn: 0.1\n    stale_error: 0.4\n'
                      '    diagnostics_period: 0.1\n')
    launcher = subprocess.Popen(CLI + ['twin', LAB, '--processes', '--realtime', '--realtime-factor', '2',
                                       '--params-file', str(params), '--json', '--out', str(tmp_path / 'out')],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    context = Context()
    rclpy.init(context=context)
    watcher = Node('fault_watcher', context=context)
    sim_time = [0.0]
    levels: dict[str, int] = {}

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            levels[st.name] = max(levels.get(st.name, 0), level_int(st.level))
            if st.name.endswith('/bridge_node'):          # live: no /clock; the bridge reports its simulation time
                values = {kv.key: kv.value for kv in st.values}
                sim_time[0] = max(sim_time[0], float(values.get('sim_time_s', 0.0)))

    watcher.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diag, topics.DIAGNOSTICS_QOS)
    executor = EventsExecutor(context=context)
    executor.add_node(watcher)
    killed_at = None
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and launcher.poll() is None:
            executor.spin_once(timeout_sec=0.05)
            if killed_at is None and sim_time[0] >= 1.0:        # mid-crossing (4.48 s crossing)
                vehicles = [p for p, cmd in _children(launcher.pid).items() if 'vbi_twin.ros.vehicle_node' in cmd]
                assert vehicles, 'vehicle_node process not found'
                os.kill(vehicles[0], signal.SIGKILL)
                killed_at = sim_time[0]
        out, err = launcher.communicate(timeout=30)
    finally:
        if launcher.poll() is None:
            stop_processes({'launcher': launcher})
        executor.shutdown()
        watcher.destroy_node()
        rclpy.try_shutdown(context=context)
    assert killed_at is not None
    assert launcher.returncode == 1, err
    assert 'vehicle_node' in err and 'killed by signal 9' in err and 'free vibration' in err
    summary = json.loads(out)
    assert summary['twin']['exit_code'] == 1
    # the bridge ran to the end in free vibration, but the crossing is not complete: the DAF is partial
    assert summary['vehicle_lost'] is True and summary['complete'] is False and summary['daf_partial'] is True
    assert summary['missing_steps'] == 0 and summary['last_loaded_step'] < summary['n_steps']
    assert summary['fault'].startswith('vehicle_node lost')
    ns = summary['twin']['namespace'].strip('/')                           # status names carry the namespace
    assert summary["diagnostics"]["levels"][f"{ns}/monitor: vehicle input"] == "ERROR", json.dumps(summary)[:6000]
    assert levels.get(f'{ns}/monitor: vehicle input', 0) >= 1             # seen live on /diagnostics
    assert levels.get(f'{ns}/bridge_node', 0) == 2                         # bridge: ERROR, free vibration


@pytest.mark.timeout(60)
def test_monitor_judges_the_vehicle_on_the_loads_the_bridge_applied():
    """The vehicle's input is the loads the bridge applied (state batches; the monitor takes no vehicle topic): a
    vehicle whose loads stopped while the bridge runs on in free vibration is ERROR, the bridge fresh."""
    built = build(load_scenario(LAB))
    context = Context()
    rclpy.init(context=context)
    monitor = None
    try:
        monitor = MonitorNode(built, parameter_overrides=[Parameter('scenario', value=LAB),
                                                          Parameter('session', value='dead_vehicle')],
                              cli_args=['--ros-args', '-r', '__ns:=/unit_dead_vehicle'], context=context)
        layout = monitor.batch_layout
        loaded, free = 100, 2000                       # loads to step 99, then 1.2 s of free vibration
        rows = np.zeros((loaded + free, layout.width))
        rows[:, 0] = np.arange(loaded + free)
        rows[:loaded, 1] = 1.0
        fields = cloud_fields(layout.columns)
        monitor._on_batch(serialize_message(cloud_msg(monitor.clock.stamp(0), 'dead_vehicle', fields, rows[:loaded])))
        monitor._on_batch(serialize_message(cloud_msg(monitor.clock.stamp(loaded), 'dead_vehicle', fields,
                                                      rows[loaded:])))
        assert monitor.rejected.total == 0 and monitor.last_loads_step == loaded - 1
        levels = {name: (level, message) for name, level, message, *_ in monitor._levels()}
        level, message = levels['unit_dead_vehicle/monitor: vehicle input']
        assert level == 2, message                     # lag 2000·dt = 1.29 s ≥ stale_error (1 s)
        assert levels['unit_dead_vehicle/monitor: bridge input'][0] == 0            # the bridge's batches are fresh
    finally:
        if monitor is not None:
            monitor.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.timeout(60)
def test_monitor_takes_vehicle_position_only_to_record_it(tmp_path):
    """The monitor reads the vehicle's liveness off the state batches: it subscribes to vehicle/position (155 Hz
    on the lab beam, a delivery and a callback each) only when it records a bag."""
    built = build(load_scenario(LAB))
    context = Context()
    rclpy.init(context=context)
    try:
        for record_bag, takes_position in (('', False), (str(tmp_path / 'bag'), True)):
            monitor = MonitorNode(built, parameter_overrides=[Parameter('scenario', value=LAB),
                                                              Parameter('session', value='positions'),
                                                              Parameter('record_bag', value=record_bag)],
                                  cli_args=['--ros-args', '-r', '__ns:=/unit_positions'], context=context)
            try:
                taken = {sub.topic_name for sub in monitor.subscriptions}
                assert ('/unit_positions/vehicle/position' in taken) is takes_position, taken
            finally:
                monitor.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


class _Injector(Node):
    """Publishes malformed messages of the twin's session into the running lock-step, once each, at the bridge's
    next step, then a well-formed block of another session (ignored and counted, never taken)."""

    def __init__(self, bridge: BridgeNode, context) -> None:
        super().__init__('injector', context=context)
        self.bridge = bridge
        self.wheels = list(bridge.wheels)
        self.pub_loads = self.create_publisher(JointState, topics.WHEEL_LOADS, topics.EXCHANGE_QOS)
        self.pub_positions = self.create_publisher(PointCloud2, topics.WHEEL_POSITIONS, topics.EXCHANGE_QOS)
        self.sent: list[str] = []
        self.diag: list[DiagnosticArray] = []
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self.diag.append, topics.DIAGNOSTICS_QOS)
        self.create_timer(0.02, self._tick)

    def _tick(self) -> None:
        k = self.bridge.step
        if k < 100 or len(self.sent) >= 6:
            return
        clock = self.bridge.clock
        nc = len(self.wheels)
        session = self.bridge.session
        loads = JointStateTemplate(self.wheels, session)
        n = self.bridge.block_steps
        if 'nan' not in self.sent:
            q = np.full(n * nc, 1.0)
            q[1] = math.nan
            self.pub_loads.publish(loads.fill(clock.ns(k + 1), np.zeros(n * nc), np.zeros(n * nc), q))
            self.sent.append('nan')
        elif 'count' not in self.sent:
            self.pub_loads.publish(JointStateTemplate(self.wheels[:3], session).fill(
                clock.ns(k + 1), np.zeros(3), np.zeros(3), np.ones(3)))
            self.sent.append('count')
        elif 'past' not in self.sent:          # a duplicate of an already committed block
            self.pub_loads.publish(loads.fill(clock.ns(k - n + 1), np.zeros(n * nc), np.zeros(n * nc), np.ones(n * nc)))
            self.sent.append('past')
        elif 'inf_positions' not in self.sent:
            rows = np.column_stack([np.full(nc, float(k + 1)), np.full(nc, math.inf), np.zeros(nc), np.zeros(nc)])
            self.pub_positions.publish(cloud_msg(clock.stamp(k + 1), session, cloud_fields(('step', 'x', 'y', 'vx')),
                                                 rows))
            self.sent.append('inf_positions')
        else:                                  # well-formed loads of another twin: never taken
            other = JointStateTemplate(self.wheels, 'another_twin')
            self.pub_loads.publish(other.fill(clock.ns(k + 1), np.zeros(n * nc), np.zeros(n * nc),
                                              np.full(n * nc, 1e3)))
            self.sent.append('other_session' if 'other_session' not in self.sent else 'other_session_2')


@pytest.mark.timeout(120)
def test_bad_messages_rejected_counted_and_state_not_corrupted(tmp_path):
    built = build(load_scenario(LAB))
    ref = run(built)
    context = Context()
    rclpy.init(context=context)
    common = [Parameter('scenario', value=LAB), Parameter('diagnostics_period', value=0.1),
              Parameter('session', value='faults_test')]
    nodes = []
    try:
        monitor = MonitorNode(built, parameter_overrides=common + [
            Parameter('history_path', value=str(tmp_path / 'h.npz')), Parameter('use_sim_time', value=True)],
            context=context)
        bridge = BridgeNode(built, parameter_overrides=common, context=context)
        vehicle = VehicleNode(built, parameter_overrides=common + [Parameter('use_sim_time', value=True)],
                              context=context)
        injector = _Injector(bridge, context)
        nodes = [monitor, bridge, vehicle, injector]
        executor = EventsExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        executor.spin_until_future_complete(monitor.done, timeout_sec=90)
        executor.spin_until_future_complete(vehicle.done, timeout_sec=5)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:                    # let the last /diagnostics arrive
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        assert injector.sent == ['nan', 'count', 'past', 'inf_positions', 'other_session', 'other_session_2']
        counts = bridge.rejected.as_dict()
        assert counts['rejected_non_finite'] == 2 and counts['rejected_wheel_count'] == 1
        assert counts['rejected_stale_stamp'] == 1 and counts['rejected_total'] == 4
        assert bridge.other_session == 2 and bridge.block_steps == 24
        bridge_status = [st for msg in injector.diag for st in msg.status if st.name.endswith('/bridge_node')]
        final = {kv.key: kv.value for kv in bridge_status[-1].values}
        assert final['rejected_total'] == '4' and final['rejected[vehicle/wheel_loads:non_finite]'] == '1'
        assert final['ignored_other_session'] == '2'
        assert level_int(bridge_status[-1].level) == 1                  # WARN: inputs were rejected
        assert bridge.fault is None and monitor.summary['complete']
        h = np.load(tmp_path / 'h.npz')
        assert np.max(np.abs(h['xi'] - ref.result.xi)) <= 1e-12 * np.max(np.abs(ref.result.xi))   # untouched
        assert monitor.summary['daf'] == pytest.approx(ref.daf, rel=1e-12)
        assert wheel_names(built.traffic) == tuple(bridge.wheels)
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


def _node_args(**extra) -> list[str]:
    """``--ros-args -p name:=value ...`` for a node started by hand."""
    values = {'scenario': LAB, 'peer_timeout': '30.0', **extra}
    return ['--ros-args'] + [a for k, v in values.items() for a in ('-p', f'{k}:={v}')]


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_late_vehicle_node_is_waited_for(tmp_path):
    summary = tmp_path / 'summary.json'
    bridge = start_node('bridge_node', _node_args())
    monitor = start_node('monitor_node', _node_args(use_sim_time='true', summary_path=str(summary)))
    vehicle = None
    try:
        # the vehicle starts late: once the bridge and the monitor see each other and wait for it
        wait_for_graph(lambda probe: probe.count_publishers(f'/{topics.STATE_BATCH}') >= 1
                       and probe.count_subscribers(f'/{topics.STATE_BATCH}') >= 1,
                       alive=lambda: bridge.poll() is None and monitor.poll() is None)
        assert bridge.poll() is None and monitor.poll() is None
        vehicle = start_node('vehicle_node', _node_args(use_sim_time='true'))
        assert bridge.wait(timeout=90) == 0
        assert monitor.wait(timeout=30) == 0
        assert vehicle.wait(timeout=30) == 0
    finally:
        stop_processes({str(i): p for i, p in enumerate((bridge, monitor, vehicle)) if p is not None})
    s = json.loads(summary.read_text())
    assert s['complete'] and not s['vehicle_lost']
    assert s['daf'] == pytest.approx(run(build(load_scenario(LAB))).daf, rel=1e-12)


@pytest.mark.timeout(120)
def test_a_foreign_subscriber_is_not_taken_for_the_monitor_or_the_vehicle():
    """A dashboard (or ``ros2 bag record -a``) subscribed to every twin topic before the monitor starts: the
    bridge waits for the monitor by name, so the monitor still sees the whole crossing."""
    built = build(load_scenario(LAB))
    common = [Parameter('scenario', value=LAB), Parameter('session', value='foreign_test')]
    with ros_nodes() as nodes:
        bridge = nodes.add(BridgeNode(built, parameter_overrides=common, context=nodes.context))
        nodes.add(VehicleNode(built, parameter_overrides=common, context=nodes.context))
        dashboard = Node('dashboard', context=nodes.context)
        batches: list[bytes] = []
        for msg_type, topic, qos in ((PointCloud2, topics.STATE_BATCH, topics.STATE_QOS),
                                     (JointState, topics.CONTACT_PREDICTION, topics.EXCHANGE_QOS),
                                     (JointState, topics.CROSSING_START, topics.START_QOS)):
            dashboard.create_subscription(msg_type, topic, batches.append if topic == topics.STATE_BATCH
                                          else (lambda _m: None), qos, raw=True)
        nodes.add(dashboard)
        nodes.spin_for(2.0)
        assert bridge.phase == 'waiting_peers' and bridge.step == -1 and not batches
        monitor = nodes.add(MonitorNode(built, parameter_overrides=common, context=nodes.context))
        nodes.spin_until_done(monitor, then_s=0.0)
        assert monitor.summary['complete'] and monitor.summary['missing_steps'] == 0
        assert monitor.summary['daf'] == pytest.approx(run(built).daf, rel=1e-9)
        assert batches


@pytest.mark.timeout(60)
def test_the_end_of_the_run_leaves_the_monitors_time_base_alone():
    """``bridge/crossing_start`` carries the crossing's t₀ (event ≥ 0) and, at the end, event −1 stamped at the
    last step: the monitor's time base stays the crossing's, whichever arrives last of it and the final batch."""
    built = build(load_scenario(LAB))
    with ros_nodes() as nodes:
        monitor = nodes.add(MonitorNode(built, parameter_overrides=[
            Parameter('scenario', value=LAB), Parameter('session', value='end_test')], context=nodes.context))
        sender = nodes.add(Node('bridge_node', context=nodes.context))
        pub = sender.create_publisher(JointState, topics.CROSSING_START, topics.START_QOS)
        for event, stamp_ns in ((0, 2_000_000_000), (-1, 2_000_000_000 + round(built.duration * 1e9))):
            msg = JointState(name=['event', 'more'], position=[float(event), 0.0])
            msg.header.frame_id = 'end_test'
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
            pub.publish(msg)
            nodes.spin_for(1.0)
            assert monitor.clock.epoch_ns == 2_000_000_000, event


@pytest.mark.timeout(60)
def test_missing_peer_times_out_with_a_clear_message():
    proc = subprocess.run([sys.executable, '-m', 'vbi_twin.ros.bridge_node', '--ros-args', '-p', f'scenario:={LAB}',
                           '-p', 'peer_timeout:=1.0'], capture_output=True, text=True, env=_env(), timeout=50)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith('error: bridge_node: waited 1 s for the co-simulation peers')
    assert 'vehicle_node' in last and 'peer_timeout' in last


@pytest.mark.timeout(60)
def test_bad_params_file_and_scenario_exit_2_with_one_line(tmp_path):
    bad = tmp_path / 'bad.params.yaml'
    bad.write_text('bridge_node:\n  ros__parameters:\n    step_timeout: -2.0\n')
    proc = subprocess.run(CLI + ['twin', LAB, '--params-file', str(bad)], capture_output=True, text=True, env=_env(),
                          timeout=50)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == \
        'error: bridge_node.step_timeout: must be in [0.01, 600], got -2.0'
    proc = subprocess.run(CLI + ['twin', LAB, '--set', 'vehicles.0.speed=-3', '--json'], capture_output=True,
                          text=True, env=_env(), timeout=50)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith('error: vehicles')
    assert 'error' in json.loads(proc.stdout)
    proc = subprocess.run([sys.executable, '-m', 'vbi_twin.ros.monitor_node', '--ros-args', '-p', f'scenario:={LAB}',
                           '-p', 'daf_warn:=-1.0'], capture_output=True, text=True, env=_env(), timeout=50)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == 'error: monitor_node.daf_warn: must be in [0, 100], got -1.0'
