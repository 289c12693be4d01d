"""`colcon build` and `colcon test` succeed on the package in a fresh workspace (PyPI ROS wheels + colcon).

The package is copied into ``<tmp>/src/vbi_twin``; ``colcon build`` installs it (ament_python: the
ament index marker, package.xml, config/ and the three node console scripts under
``lib/vbi_twin`` where ``ros2 run`` looks), ``colcon test`` runs the message-conversion tests of the
package and ``colcon test-result`` reports them; finally the installed ``bridge_node`` script starts
and exits with its clear peer-timeout message (what ``ros2 run vbi_twin bridge_node`` would run).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
EXCLUDE = {'.venv', '.git', 'out', 'build', 'install', 'log', 'data', '.ruff_cache', '__pycache__',
           '.pytest_cache'}
pytestmark = [pytest.mark.timeout(90), pytest.mark.slow]


def _colcon(args: list[str], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / 'colcon'), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=80)


def test_colcon_build_and_test_in_a_workspace(tmp_path):
    src = tmp_path / 'src' / 'vbi_twin'
    shutil.copytree(ROOT, src, ignore=lambda d, names: [n for n in names if n in EXCLUDE or n.endswith('.pyc')])
    env = dict(os.environ, PATH=f'{BIN}{os.pathsep}{os.environ.get("PATH", "")}')
    env.pop('PYTHONPATH', None)
    build = _colcon(['build', '--base-paths', 'src'], tmp_path, env)
    assert build.returncode == 0, build.stdout + build.stderr
    install = tmp_path / 'install' / 'vbi_twin'
    assert (install / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'vbi_twin').is_file()
    assert (install / 'share' / 'vbi_twin' / 'package.xml').is_file()
    assert (install / 'share' / 'vbi_twin' / 'config' / 'lab_beam.yaml').is_file()
    assert (install / 'share' / 'vbi_twin' / 'config' / 'twin.params.yaml').is_file()
    assert (install / 'share' / 'vbi_twin' / 'launch' / 'twin.launch.py').is_file()   # ros2 launch vbi_twin ...
    for script in ('bridge_node', 'vehicle_node', 'monitor_node'):
        assert (install / 'lib' / 'vbi_twin' / script).is_file(), script

    test = _colcon(['test', '--base-paths', 'src', '--pytest-args', '-p', 'no:cacheprovider', '-k',
                    'test_ros_conversions'], tmp_path, env)
    assert test.returncode == 0, test.stdout + test.stderr
    result = _colcon(['test-result', '--all', '--verbose'], tmp_path, env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert '0 errors, 0 failures' in result.stdout and ' 0 tests' not in result.stdout

    site = next((install / 'lib').glob('python3*/site-packages'))
    run_env = dict(env, PYTHONPATH=str(site))
    node = subprocess.run([str(install / 'lib' / 'vbi_twin' / 'bridge_node'), '--ros-args', '-p',
                           f'scenario:={install / "share" / "vbi_twin" / "config" / "lab_beam.yaml"}', '-p',
                           'peer_timeout:=0.5'], capture_output=True, text=True, env=run_env, timeout=60)
    assert node.returncode == 1
    assert 'waited 0.5 s for the co-simulation peers' in node.stderr
