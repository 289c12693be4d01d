"""Parameters as a ROS user meets them: rcl's precedence, params files in every form rcl accepts, and the
rcl parameter services (ListParameters, GetParameters, DescribeParameters, SetParameters) of real nodes.

- the three-node recipe of docs/ros.md, run as written (``python -m vbi_twin.ros.<node>`` for
  ``ros2 run vbi_twin <node>``), writes its summary and equals ``simulate``;
- the shipped params file and a second file's per-node section apply under ``-r __ns:=/lab``
  (``use_sim_time`` reads back the second file's true) and a later ``-p`` beats them;
- every parameter reads back through GetParameters (typed defaults, empty string arrays included);
  read-only ones are refused with a reason; dynamic ones are tracked (a DAF threshold changed
  mid-crossing changes the crossing's DAF level);
- :func:`check_params_file` agrees with rcl itself on which sections apply to which node.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')


import rclpy  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from vbi_twin.errors import FieldError  # noqa: E402
from vbi_twin.ros.launcher import start_node, stop_processes  # noqa: E402
from vbi_twin.ros.params import MONITOR, check_params_file, write_params_file  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
SHIPPED = str(ROOT / 'config' / 'twin.params.yaml')


def _env() -> dict[str, str]:
    """A subprocess's environment: this test's ROS_DOMAIN_ID (conftest.ros_domain) and the source tree."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


pytestmark = [pytest.mark.ros]


class ParamClient:
    """rcl parameter service clients of one remote node (what ``ros2 param`` uses)."""

    def __init__(self, node: Node, target: str) -> None:
        self.node = node
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)
        self.clients = {name: node.create_client(srv, f'{target}/{name}') for name, srv in (
            ('list_parameters', ListParameters), ('get_parameters', GetParameters),
            ('describe_parameters', DescribeParameters), ('set_parameters', SetParameters))}

    def wait(self, timeout: float = 30.0) -> None:
        for client in self.clients.values():
            assert client.wait_for_service(timeout_sec=timeout), f'no service {client.srv_name}'

    def call(self, name: str, request, timeout: float = 10.0):
        future = self.clients[name].call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), f'{name} did not answer'
        return future.result()

    def list(self) -> list[str]:
        return list(self.call('list_parameters', ListParameters.Request()).result.names)

    def get(self, names: list[str]) -> list[ParameterValue]:
        return list(self.call('get_parameters', GetParameters.Request(names=names)).values)

    def describe(self, names: list[str]):
        return list(self.call('describe_parameters', DescribeParameters.Request(names=names)).descriptors)

    def set(self, **values: float | str):
        params = []
        for key, value in values.items():
            if isinstance(value, float):
                pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
            else:
                pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
            params.append(ParameterMsg(name=key, value=pv))
        return list(self.call('set_parameters', SetParameters.Request(parameters=params)).results)


@pytest.fixture
def ros_node():
    context = Context()
    rclpy.init(context=context)
    node = Node('param_probe', context=context)
    yield node
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def _value(pv: ParameterValue):
    return {ParameterType.PARAMETER_BOOL: pv.bool_value, ParameterType.PARAMETER_INTEGER: pv.integer_value,
            ParameterType.PARAMETER_DOUBLE: pv.double_value, ParameterType.PARAMETER_STRING: pv.string_value,
            ParameterType.PARAMETER_STRING_ARRAY: list(pv.string_array_value)}[pv.type]


def recipe_commands() -> list[list[str]]:
    """The node commands of the docs/ros.md recipe, as a user would type them."""
    text = (ROOT / 'docs' / 'ros.md').read_text()
    section = text[text.index('## Running without the launcher'):]
    block = section[section.index('```sh') + 5:section.index('```', section.index('```sh') + 5)]
    joined = block.replace('\\\n', ' ')
    return [shlex.split(line.strip().rstrip('&')) for line in joined.splitlines()
            if line.strip().startswith('ros2 run vbi_twin')]


@pytest.mark.timeout(150)
def test_docs_three_node_recipe_as_written_writes_its_summary(tmp_path):
    commands = recipe_commands()
    assert [c[3] for c in commands] == ['monitor_node', 'vehicle_node', 'bridge_node']
    procs = {}
    summary = None
    try:
        for cmd in commands:
            args = []
            for arg in cmd[4:]:      # the installed share folder is the source checkout here
                arg = arg.replace('install/vbi_twin/share/vbi_twin/', f'{ROOT}/')
                args.append(re.sub(r'summary_path:=\S+', f'summary_path:={tmp_path}/summary.json', arg))
            procs[cmd[3]] = subprocess.Popen([sys.executable, '-m', f'vbi_twin.ros.{cmd[3]}', *args], env=_env(),
                                             stderr=subprocess.PIPE, text=True, start_new_session=True)
        assert procs['bridge_node'].wait(timeout=120) == 0
        assert procs['monitor_node'].wait(timeout=30) == 0
        summary = json.loads((tmp_path / 'summary.json').read_text())
    finally:
        stop_processes(procs)
    assert summary['namespace'] == '/lab'                     # the recipe runs the twin under /lab
    assert summary['complete'] and summary['fault'] is None
    assert summary['daf'] == pytest.approx(run(build(load_scenario(LAB))).daf, rel=1e-12)


@pytest.mark.timeout(90)
def test_parameters_read_back_and_refused_through_the_services(ros_node, tmp_path):
    """A monitor_node under /lab with the shipped params file, a second file's ``/**/monitor_node`` section and a
    later -p: every parameter through the rcl services, with rcl's precedence."""
    follow_clock = tmp_path / 'follow_clock.yaml'
    follow_clock.write_text('/**/monitor_node:\n  ros__parameters:\n    use_sim_time: true\n')
    proc = start_node('monitor_node', ['--ros-args', '-r', '__ns:=/lab', '--params-file', SHIPPED,
                                       '--params-file', str(follow_clock),
                                       '-p', f'scenario:={LAB}', '-p', 'daf_warn:=1.2', '-p', 'peer_timeout:=60.0'])
    try:
        client = ParamClient(ros_node, '/lab/monitor_node')
        client.wait()
        names = client.list()
        assert set(MONITOR) | {'use_sim_time'} <= set(names)
        values = client.get(names)
        assert len(values) == len(names)                      # every parameter has a value (ros2 param dump)
        got = {n: _value(v) for n, v in zip(names, values, strict=True)}
        assert got['use_sim_time'] is True                    # /**/monitor_node applies under /lab, later file wins
        assert got['daf_warn'] == 1.2                         # the later -p beats the file's /** entry
        assert got['daf_error'] == 1.6 and got['scenario'] == LAB
        assert got['overrides'] == [] and got['external_imu_topics'] == []     # typed empty string arrays
        described = {d.name: d for d in client.describe(['scenario', 'daf_warn', 'step_timeout', 'overrides'])}
        assert described['scenario'].read_only and described['step_timeout'].read_only
        assert not described['daf_warn'].read_only
        assert described['daf_warn'].floating_point_range[0].to_value == 100.0
        assert described['overrides'].type == ParameterType.PARAMETER_STRING_ARRAY
        refused = client.set(scenario='other.yaml')[0]
        assert not refused.successful and 'read-only' in refused.reason
        crossed = client.set(daf_warn=1.7)[0]                 # above daf_error 1.6: refused by the cross check
        assert not crossed.successful and 'daf_error' in crossed.reason
        accepted = client.set(daf_warn=1.0)[0]
        assert accepted.successful
        assert _value(client.get(['daf_warn'])[0]) == 1.0
    finally:
        stop_processes({'monitor_node': proc})
    assert proc.returncode == 143                             # stopped by SIGTERM: its own exit code


@pytest.mark.timeout(90)
def test_every_node_reads_every_parameter_back(ros_node):
    """GetParameters of all ListParameters names answers a value for each, on the bridge and vehicle nodes too
    (what ``ros2 param dump`` does); every one of their own parameters is read-only."""
    from vbi_twin.ros.params import BRIDGE, VEHICLE

    args = ['--ros-args', '-r', '__ns:=/dump', '--params-file', SHIPPED, '-p', f'scenario:={LAB}',
            '-p', 'peer_timeout:=60.0']
    procs = {name: start_node(name, args) for name in ('bridge_node', 'vehicle_node')}
    try:
        for name, specs in (('bridge_node', BRIDGE), ('vehicle_node', VEHICLE)):
            client = ParamClient(ros_node, f'/dump/{name}')
            client.wait()
            names = client.list()
            assert set(specs) <= set(names)
            assert len(client.get(names)) == len(names), name
            assert all(d.read_only for d in client.describe(list(specs))), name
    finally:
        stop_processes(procs)


@pytest.mark.timeout(150)
def test_dynamic_threshold_set_mid_crossing_changes_the_daf_level(ros_node, tmp_path):
    """daf_warn / daf_error set through SetParameters while the twin runs are what the monitor uses."""
    out = tmp_path / 'out'
    twin = subprocess.Popen([sys.executable, '-m', 'vbi_twin.cli', 'twin', LAB, '--processes', '--realtime',
                             '--realtime-factor', '1', '--namespace', '/dyn', '--json', '--out', str(out)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        client = ParamClient(ros_node, '/dyn/monitor_node')
        client.wait(60)
        results = client.set(daf_warn=1.0, daf_error=1.02)    # the lab beam's DAF is 1.08
        assert all(r.successful for r in results), results
        stdout, stderr = twin.communicate(timeout=120)
    finally:
        stop_processes({'twin': twin})
    assert twin.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary['daf'] > 1.02
    assert summary['daf_level'] == 'ERROR' and summary['worst_level'] == 'ERROR'
    assert 'DAF level ERROR' in summary['twin']['message']


RCL_CASES = {
    '/**:\n  ros__parameters:\n    daf_warn: 1.1\n': 1.1,
    '/**/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n': 1.1,
    '/*/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n': 1.1,
    '/lab/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n': 1.1,
    'lab:\n  monitor_node:\n    ros__parameters:\n      daf_warn: 1.1\n': 1.1,
    'monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n': None,          # /monitor_node: not under /lab
    '/other/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n': None,
    # rcl: sections in order of first appearance, the later matching one wins
    '/lab/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n/**:\n  ros__parameters:\n    daf_warn: 1.2\n': 1.2,
    '/**:\n  ros__parameters:\n    daf_warn: 1.2\n/**/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n': 1.1,
    '/**:\n  ros__parameters:\n    daf_warn: 1.2\n/lab/monitor_node:\n  ros__parameters:\n    daf_warn: 1.1\n'
    '/**:\n  ros__parameters:\n    daf_warn: 1.3\n': 1.1,                         # a key's entry keeps its place
}


@pytest.mark.timeout(60)
def test_params_file_check_agrees_with_rcl_on_every_form(tmp_path):
    """For each node-name form and order, check_params_file finds the value rcl gives a node /lab/monitor_node."""
    for i, (text, expected) in enumerate(RCL_CASES.items()):
        path = tmp_path / f'p{i}.yaml'
        path.write_text(text)
        checked = check_params_file(path, '/lab')
        ours = checked.values['monitor_node'].get('daf_warn')
        context = Context()
        rclpy.init(args=['--ros-args', '-r', '__ns:=/lab', '--params-file', str(path)], context=context)
        try:
            probe = Node('monitor_node', context=context, automatically_declare_parameters_from_overrides=True,
                         start_parameter_services=False)
            theirs = probe.get_parameter('daf_warn').value if probe.has_parameter('daf_warn') else None
            probe.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
        assert ours == theirs == expected, (text, ours, theirs)
        assert (expected is None) == bool(checked.not_applied), text


def test_params_file_check_names_the_section_and_field(tmp_path):
    cases = {
        '/**:\n  ros__parameters:\n    diagnostics_period: 0.0\n': '/**.diagnostics_period: must be in [0.01, 60]',
        '/**:\n  ros__parameters:\n    realtim: true\n': '/**.realtim: unknown parameter',
        '/**/monitor_node:\n  ros__parameters:\n    realtime: true\n': '/**/monitor_node.realtime: unknown parameter',
        '/**/monitr_node:\n  ros__parameters: {}\n': '/**/monitr_node: unknown node',
        '/**:\n  parameters: {}\n': '/**/parameters: must map to ros__parameters',
    }
    for i, (text, expected) in enumerate(cases.items()):
        path = tmp_path / f'bad{i}.yaml'
        path.write_text(text)
        with pytest.raises(FieldError) as err:
            check_params_file(path, '/lab')
        assert str(err.value).startswith(expected), str(err.value)
    shipped = check_params_file(SHIPPED, '/lab')
    assert not shipped.not_applied
    assert shipped.values['vehicle_node']['use_sim_time'] is False      # reads no ROS time: takes no /clock
    assert shipped.values['bridge_node']['use_sim_time'] is False
    assert shipped.values['monitor_node']['diagnostics_period'] == 0.5


@pytest.mark.timeout(60)
def test_written_params_file_keeps_number_like_strings_strings(tmp_path):
    """rcl types ``064014e7`` (a hex session id) as a double unless it is quoted: every string the launcher
    writes reaches the node as a string, and numbers, booleans and string arrays keep their types."""
    values = {'session': '064014e7', 'scenario': '12345678', 'speed': 1.5, 'peers': ['1e3', 'b'], 'flag': True}
    path = write_params_file(tmp_path / 'p.yaml', '/lab', {'bridge_node': values})
    context = Context()
    rclpy.init(args=['--ros-args', '-r', '__ns:=/lab', '--params-file', str(path)], context=context)
    try:
        probe = Node('bridge_node', context=context, automatically_declare_parameters_from_overrides=True,
                     start_parameter_services=False)
        read = {name: probe.get_parameter(name).value for name in values}
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    assert read == values


def test_the_vehicle_and_monitor_follow_ros_time_only_on_a_replayed_bags_clock(tmp_path):
    """In a co-simulation, and live on the wall clock, the vehicle and monitor read no ROS time, so the launcher
    gives them no use_sim_time and they take no /clock (which cost each of them every /clock message's delivery
    and Python callback); with --bag-clock they follow the replayed bag's /clock, on which events are stamped."""
    from vbi_twin.ros.launcher import TwinOptions, node_values

    cases = [(TwinOptions(scenario=LAB), False), (TwinOptions(scenario=LAB, realtime=True), False),
             (TwinOptions(scenario=LAB, realtime=True, bag_clock=True), True)]
    for options, follows_clock in cases:
        values = node_values(options, tmp_path, 'sess')
        assert values['vehicle_node']['use_sim_time'] is follows_clock
        assert values['monitor_node']['use_sim_time'] is follows_clock
        assert 'use_sim_time' not in values['bridge_node']          # the bridge's own default: it owns /clock
