"""Lifecycle of the twin's processes: every node exits when the twin gives up at start-up, and the summary
names the node that failed and the signal it got (real nodes, real DDS, own ROS_DOMAIN_ID).

- nodes started by hand (as ``ros2 launch`` does) without a monitor: the bridge gives up after
  ``peer_timeout`` and says so on ``bridge/crossing_start``; the vehicle, which found the bridge, exits 1
  with it instead of waiting for ever;
- ``vbi-twin twin --processes`` with bridge_node SIGKILLed at start-up: the launcher stops the others, exits 1
  naming ``bridge_node: killed by signal 9 (SIGKILL)``, no node process is left, and the summary the monitor
  wrote when the launcher stopped it says so (``failed_node``, ``interrupted_by_launcher``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from vbi_twin.ros.exit_codes import domain_id_from_pid  # noqa: E402

os.environ['ROS_DOMAIN_ID'] = str(domain_id_from_pid())

from vbi_twin.ros.launcher import start_node, stop_processes  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
pytestmark = [pytest.mark.ros]


def _children(pid: int) -> dict[int, str]:
    """Direct child processes of ``pid``: {pid: command line}."""
    out = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / 'stat').read_text().rsplit(')', 1)[1].split()[1])
            if ppid == pid:
                out[int(entry.name)] = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


@pytest.mark.timeout(120)
def test_the_vehicle_exits_when_the_bridge_gives_up_at_start_up(tmp_path):
    args = ['--ros-args', '-r', '__ns:=/giveup', '-p', f'scenario:={LAB}', '-p', 'peer_timeout:=4.0']
    bridge = start_node('bridge_node', args)
    vehicle = start_node('vehicle_node', args)
    try:
        assert bridge.wait(timeout=60) == 1                  # no monitor: it gives up after peer_timeout
        assert vehicle.wait(timeout=30) == 1                 # ... and the vehicle goes with it, at once
    finally:
        stop_processes({'bridge': bridge, 'vehicle': vehicle})


@pytest.mark.timeout(150)
def test_a_node_killed_at_start_up_brings_the_twin_down_and_is_named(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = tmp_path / 'out'
    twin = subprocess.Popen([sys.executable, '-m', 'vbi_twin.cli', 'twin', LAB, '--processes', '--realtime',
                             '--namespace', '/killed', '--json', '--out', str(out), '--timeout', '100'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        bridge = None
        while bridge is None and time.monotonic() < deadline:
            bridge = next((p for p, cmd in _children(twin.pid).items() if 'vbi_twin.ros.bridge_node' in cmd), None)
            time.sleep(0.05)
        assert bridge is not None, 'bridge_node process not found'
        time.sleep(0.5)                                      # started, still importing / waiting for peers
        nodes = [p for p, cmd in _children(twin.pid).items() if 'vbi_twin.ros.' in cmd]
        killed_at = time.monotonic()
        os.kill(bridge, signal.SIGKILL)
        stdout, stderr = twin.communicate(timeout=60)
        took = time.monotonic() - killed_at
    finally:
        if twin.poll() is None:
            stop_processes({'twin': twin})
    assert twin.returncode == 1, stderr[-2000:]
    assert 'bridge_node: killed by signal 9 (SIGKILL)' in stderr
    assert took < 30.0                                       # not peer_timeout (15 s) after peer_timeout
    assert len(nodes) == 3 and not [p for p in nodes if Path(f'/proc/{p}').exists()]   # no node left behind
    summary = json.loads(stdout)
    assert summary['twin']['node_exit_codes']['bridge_node'] == -9
    if summary.get('session'):                               # the monitor was up and wrote a summary
        assert summary['failed_node']['node'] == 'bridge_node'
        assert 'SIGKILL' in summary['failed_node']['reason']
        if summary.get('interrupted'):
            assert 'bridge_node' in summary['interrupted_by_launcher']
