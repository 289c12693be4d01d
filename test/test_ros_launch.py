"""``launch/twin.launch.py``: the ROS-native way to start the twin (``ros2 launch vbi_twin twin.launch.py``).

The PyPI wheels have no ``launch_ros``: here the file's node list is checked against the console scripts
of setup.py (what ``ros2 run``/``launch_ros`` execute) and its installation by setup.py; where
``launch_ros`` is installed, the file is imported and its launch description built and checked too.
"""

from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch' / 'twin.launch.py'


def _console_scripts() -> set[str]:
    """Names of the node console scripts in setup.py (``name = vbi_twin.ros.<module>:main``)."""
    return set(re.findall(r"'(\w+) = vbi_twin\.ros\.\w+:main'", (ROOT / 'setup.py').read_text()))


def _assigned(tree: ast.AST, name: str):
    """The literal value assigned to ``name`` at the launch file's top level."""
    return next(ast.literal_eval(n.value) for n in ast.walk(tree)
                if isinstance(n, ast.Assign) and any(getattr(t, 'id', '') == name for t in n.targets))


def test_launch_file_starts_the_three_twin_node_scripts():
    tree = ast.parse(LAUNCH.read_text())
    nodes = _assigned(tree, 'NODES')
    assert sorted(nodes) == ['bridge_node', 'monitor_node', 'vehicle_node']
    executables = set(nodes) | {_assigned(tree, 'TRIGGER_MONITOR'), _assigned(tree, 'ESTIMATOR')}
    assert executables <= _console_scripts()
    assert "glob('launch/*.launch.py')" in (ROOT / 'setup.py').read_text()   # installed to share/vbi_twin/launch


def test_every_node_module_has_a_console_script():
    """``ros2 run vbi_twin <node>`` for every node module with a main(), the live-events monitor included."""
    scripts = dict(re.findall(r"'(\w+) = vbi_twin\.ros\.(\w+):main'", (ROOT / 'setup.py').read_text()))
    with_main = {p.stem for p in (ROOT / 'vbi_twin' / 'ros').glob('*.py') if '\ndef main(' in p.read_text()}
    assert with_main == set(scripts.values())
    assert scripts['live_events_node'] == 'live_events'


def test_launch_file_declares_the_field_mode_arguments():
    """The trigger, external-sensor, estimator and record arguments, each of them read by the node builder and
    mapped onto a node parameter that exists (checked against the parameter tables)."""
    from vbi_twin.ros.params import MONITOR

    text = LAUNCH.read_text()
    tree = ast.parse(text)
    arguments = {name: default for name, default, _ in _assigned(tree, 'ARGUMENTS')}
    assert {'scenario', 'namespace', 'params_file', 'summary_path', 'trigger', 'max_events', 'event_tail',
            'external_imus', 'estimator', 'record', 'events_path'} <= set(arguments)
    assert arguments['trigger'] == '' and arguments['estimator'] == 'false'
    builder = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == '_nodes')
    keys = {k.value for n in ast.walk(builder) if isinstance(n, ast.Dict) for k in n.keys
            if isinstance(k, ast.Constant)}
    keys |= {kw.arg for n in ast.walk(builder) if isinstance(n, ast.Call) for kw in n.keywords if kw.arg}
    for param in ('trigger', 'max_events', 'event_tail', 'external_imu_topics', 'external_imu_sensors',
                  'record_bag', 'events_path', 'summary_path'):
        assert param in keys and param in MONITOR, param
    assert 'imu_topics' in keys and 'imu_sensors' in keys                # the estimator's own names
    for name in arguments:                                  # every declared argument is used
        assert f"arg['{name}']" in text, name


def test_launch_description_where_launch_ros_exists():
    pytest.importorskip('launch_ros', reason='launch_ros has no PyPI wheel; checked where ROS is installed')
    from launch.actions import DeclareLaunchArgument

    spec = importlib.util.spec_from_file_location('twin_launch', LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    declared = {e.name for e in description.entities if isinstance(e, DeclareLaunchArgument)}
    assert declared == {name for name, _, _ in module.ARGUMENTS}
