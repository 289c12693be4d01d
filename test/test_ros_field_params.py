"""Field-mode parameters: ``vbi-twin twin -p [NODE.]NAME:=VALUE`` and YAML integers for double parameters.

- ``-p`` reaches every node that has the parameter (``NODE.NAME`` one node), is checked like the params file
  (one line naming ``node.parameter``, exit 2) and the later ``-p`` wins;
- a YAML or command-line integer for a double parameter (``daf_warn: 1``) is that double, in the launcher's
  check and in a real node's declaration (rcl types it an integer; rclpy would refuse it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from vbi_twin.cli.twin import param_overrides  # noqa: E402
from vbi_twin.ros.exit_codes import domain_id_from_pid  # noqa: E402
from vbi_twin.ros.launcher import TwinOptions, node_values  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def test_p_reaches_the_nodes_that_have_it_and_the_later_wins(tmp_path):
    got = param_overrides(['step_timeout:=3', 'monitor_node.daf_warn:=1', 'bridge_node.realtime_factor:=2',
                           'monitor_node.daf_warn:=1.2'])
    assert set(got['bridge_node']) == {'step_timeout', 'realtime_factor'}
    assert got['vehicle_node'] == {'step_timeout': 3} and got['monitor_node'] == {'step_timeout': 3, 'daf_warn': 1.2}
    values = node_values(TwinOptions(scenario=LAB, node_params=got), tmp_path, 's')
    assert values['monitor_node']['daf_warn'] == 1.2
    assert values['bridge_node']['step_timeout'] == 3.0 and isinstance(values['bridge_node']['step_timeout'], float)
    with pytest.raises(ValueError, match='no twin node has a parameter'):
        param_overrides(['no_such:=1'])
    with pytest.raises(ValueError, match='unknown node'):
        param_overrides(['lab.daf_warn:=1'])


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_a_bad_p_value_exits_2_naming_the_parameter(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), ROS_DOMAIN_ID=str(domain_id_from_pid()))
    done = subprocess.run([sys.executable, '-m', 'vbi_twin.cli', 'twin', LAB, '-p', 'monitor_node.daf_warn:=-1',
                           '--out', str(tmp_path / 'out')], env=env, capture_output=True, text=True, timeout=50)
    assert done.returncode == 2, done.stderr
    assert 'monitor_node.daf_warn: must be in [0, 100], got -1' in done.stderr


@pytest.mark.ros
@pytest.mark.timeout(30)
def test_a_yaml_integer_for_a_double_parameter_is_that_double(tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    from vbi_twin.ros.params import MONITOR, check_thresholds, declare

    params = tmp_path / 'int.params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    daf_warn: 1\n    daf_error: 2\n')
    context = Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file', str(params)])
    try:
        node = Node('monitor_node', context=context)
        values = declare(node, MONITOR, cross_check=check_thresholds)
        assert values['daf_warn'] == 1.0 and isinstance(values['daf_warn'], float)
        assert node.get_parameter('daf_error').value == 2.0
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
