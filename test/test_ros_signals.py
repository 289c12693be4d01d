"""Processes and signals, as a user meets them with ``vbi-twin twin`` and with nodes started by hand.

- SIGINT (Ctrl-C) or SIGTERM to ``vbi-twin twin`` mid-crossing stops the whole twin within a second:
  every node process gone, the summary of what ran written and marked incomplete, exit 130 / 143,
  no traceback; in one process and one process per node;
- ``--timeout`` shorter than start-up: one line, no traceback;
- a stale summary in ``--out`` is never reported as this run's: a rerun whose monitor is interrupted
  reports the interruption (exit 1) and its own incomplete summary;
- a node stopped by SIGINT exits 130.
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

from rostools import wait_for_message  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from vbi_twin.ros import topics  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def _env() -> dict[str, str]:
    """A subprocess's environment: this test's ROS_DOMAIN_ID (conftest.ros_domain) and the source tree."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


CLI = [sys.executable, '-m', 'vbi_twin.cli']
pytestmark = [pytest.mark.ros]


def _alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie."""
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != 'Z'


def _start_twin(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(CLI + ['twin', LAB, '--json', *args], env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(proc: subprocess.Popen, text: str, timeout: float = 60.0) -> list[str]:
    """stderr lines of ``proc`` up to the first containing ``text``."""
    lines = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f'{text!r} not seen; stderr so far: {"".join(lines)}')


def _wait_for_steps(namespace: str, twin: subprocess.Popen) -> None:
    """Until the lock-step is under way: the bridge of ``namespace`` has published a batch of steps."""
    wait_for_message(f'{namespace}/{topics.STATE_BATCH}', PointCloud2, topics.STATE_QOS,
                     alive=lambda: twin.poll() is None)


@pytest.mark.timeout(120)
@pytest.mark.timing
@pytest.mark.parametrize(('sig', 'code', 'mode'), [(signal.SIGINT, 130, '--processes'),
                                                   (signal.SIGTERM, 143, '--processes'),
                                                   (signal.SIGINT, 130, None)])
def test_signal_stops_the_whole_twin_within_a_second(tmp_path, sig, code, mode):
    out = tmp_path / 'out'
    twin = _start_twin(['--realtime', '--out', str(out), '--namespace', f'/sig{code}'] + ([mode] if mode else []))
    try:
        # the lock-step runs (a 4.5 s crossing in real time)
        early = _wait_for(twin, 'the co-simulation peers present after')
        _wait_for_steps(f'/sig{code}', twin)
        t_signal = time.monotonic()
        twin.send_signal(sig)
        stdout, rest = twin.communicate(timeout=30)
        stop_s = time.monotonic() - t_signal
    finally:
        if twin.poll() is None:
            twin.kill()
    stderr = ''.join(early) + rest
    assert twin.returncode == code, stderr
    assert stop_s < 1.0, f'took {stop_s:.2f} s to stop'
    assert 'Traceback' not in stderr
    summary = json.loads(stdout)
    assert summary['complete'] is False and summary['daf_partial'] is True
    assert summary['interrupted'] == signal.Signals(sig).name
    assert 0 < summary['steps_received'] < summary['n_steps']
    assert summary['twin']['exit_code'] == code
    assert json.loads((out / 'summary.json').read_text())['session'] == summary['twin']['session']
    for name, pid in summary['twin']['node_pids'].items():        # no orphans
        assert not _alive(pid), f'{name} (pid {pid}) outlived the launcher'
    if mode:
        assert set(summary['twin']['node_exit_codes'].values()) == {code}   # each node: its own exit code


@pytest.mark.timeout(60)
def test_timeout_shorter_than_start_up_is_one_line(tmp_path):
    proc = subprocess.run(CLI + ['twin', LAB, '--processes', '--timeout', '1', '--out', str(tmp_path)],
                          env=_env(), capture_output=True, text=True, timeout=50)
    assert proc.returncode == 1
    assert 'Traceback' not in proc.stderr and 'KeyboardInterrupt' not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if not ln.startswith('[')]     # rcl log lines start with [
    assert len(lines) == 1 and lines[0].startswith('twin failed: launcher: timed out after 1 s'), proc.stderr
    assert not (tmp_path / 'summary.json').exists()


@pytest.mark.timeout(150)
def test_stale_summary_is_never_reported_as_this_run(tmp_path):
    out = tmp_path / 'out'
    first = subprocess.run(CLI + ['twin', LAB, '--json', '--out', str(out), '--namespace', '/stale'], env=_env(),
                           capture_output=True, text=True, timeout=100)
    assert first.returncode == 0, first.stderr
    old = json.loads(first.stdout)
    assert old['complete']
    umask = os.umask(0)
    os.umask(umask)
    for name in ('summary.json', 'history.npz', 'summary.png', 'launch.params.yaml'):   # outputs follow the umask
        assert (out / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    twin = _start_twin(['--processes', '--realtime', '--out', str(out), '--namespace', '/stale'])
    try:
        _wait_for(twin, 'the co-simulation peers present after')
        _wait_for_steps('/stale', twin)
        monitor = next(pid for pid, cmd in _node_processes() if 'vbi_twin.ros.monitor_node' in cmd
                       and '__ns:=/stale' in cmd)
        os.kill(monitor, signal.SIGINT)
        stdout, stderr = twin.communicate(timeout=60)
    finally:
        if twin.poll() is None:
            twin.kill()
    assert twin.returncode == 1, stderr
    new = json.loads(stdout)
    assert new['twin']['session'] != old['twin']['session']
    assert new['session'] == new['twin']['session']              # the summary is this run's ...
    assert new['complete'] is False and new['interrupted'] == 'SIGINT'    # ... and says what happened
    assert new['twin']['node_exit_codes']['monitor_node'] == 130
    assert 'monitor_node: interrupted by SIGINT' in new['twin']['message']


def _node_processes() -> list[tuple[int, str]]:
    out = []
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                out.append((int(entry.name), (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()))
            except OSError:
                continue
    return out
