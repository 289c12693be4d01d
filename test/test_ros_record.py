"""``vbi-twin twin --record``: everything a user replays in Foxglove or PlotJuggler, on one time base, with
the publishers' QoS profiles, read back with ``vbi-twin bag info`` and rosbags.

The replayed IMU bag is stamped from a wall-clock epoch (as real drivers stamp), the twin from 0: the
recording puts both on the twin's time base, so its duration is the crossing's, not 1.8e9 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def _env() -> dict[str, str]:
    """A subprocess's environment: this test's ROS_DOMAIN_ID (conftest.ros_domain) and the source tree."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


CLI = [sys.executable, '-m', 'vbi_twin.cli']
EPOCH_NS = 1_797_000_000_000_000_000
pytestmark = [pytest.mark.ros]


@pytest.mark.timeout(180)
def test_record_holds_every_output_on_one_time_base_with_qos(tmp_path):
    from rosbags.interfaces import QosReliability
    from rosbags.rosbag2 import Reader

    synth = tmp_path / 'wall_stamped'
    made = subprocess.run(CLI + ['bag', 'synth', LAB, '--out', str(synth), '--rate', '128', '--noise', '0.001',
                                 '--seed', '2', '--delay', '1', '--epoch', str(EPOCH_NS), '--storage', 'mcap'],
                          env=_env(), capture_output=True, text=True, timeout=100)
    assert made.returncode == 0, made.stderr
    record = tmp_path / 'recorded'
    twin = subprocess.run(CLI + ['twin', LAB, '--replay', str(synth), '--rate-factor', '2', '--record', str(record),
                                 '--json', '--out', str(tmp_path / 'out')], env=_env(), capture_output=True, text=True,
                          timeout=150)
    assert twin.returncode == 0, twin.stderr
    summary = json.loads(twin.stdout)
    info = subprocess.run(CLI + ['bag', 'info', str(record)], env=_env(), capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    ns = summary['twin']['namespace']
    wanted = {f'{ns}/bridge/imu/midspan', f'{ns}/bridge/imu/quarter_span', f'{ns}/monitor/daf', '/diagnostics',
              f'{ns}/vehicle/position', f'{ns}/vehicle/imu', f'{ns}/bridge/state_batch', f'{ns}/bridge/modal_state',
              f'{ns}/replay/bridge/imu/midspan'}
    for topic in wanted:
        assert topic in info.stdout
    crossing_s = summary['n_steps'] * summary['dt_s']
    with Reader(record) as reader:
        connections = {c.topic: c for c in reader.connections}
        assert wanted <= set(connections)
        # one time base, the twin outputs' (ROS time t0 + k·dt here: a replay runs live), the external IMUs
        # moved onto it by the monitor's alignment: the bag spans the crossing, not 1.8e9 s
        assert reader.duration / 1e9 == pytest.approx(crossing_s, abs=0.1)
        for topic, conn in connections.items():
            profiles = conn.ext.offered_qos_profiles
            assert len(profiles) == 1, topic
            expected = QosReliability.BEST_EFFORT if '/replay/' in topic else QosReliability.RELIABLE
            assert profiles[0].reliability == expected, topic
        external = [t for c, t, _ in reader.messages(connections=[connections[f'{ns}/replay/bridge/imu/midspan']])]
        virtual = [t for c, t, _ in reader.messages(connections=[connections[f'{ns}/bridge/imu/midspan']])]
    assert abs(external[0] - virtual[0]) < 0.1e9 and abs(external[-1] - virtual[-1]) < 0.1e9   # side by side
    pairs = summary['external']['midspan']['pairs']
    assert pairs >= 0.75 * 128 * crossing_s                 # best effort at 2x replay speed: most samples arrive
    assert len(external) >= pairs                           # every sample the monitor compared is in the bag
    assert summary['record_bag']['messages'] >= len(external)
