"""Two twins side by side on one DDS domain, as a monitoring network runs one twin per bridge.

The same command started twice on one ROS_DOMAIN_ID (the second once the first holds its namespace): each twin
takes its own namespace (the scenario's, or ``<scenario>_2`` when a twin already holds it), runs its own session,
and each equals
``vbi-twin simulate`` (the whole modal history, to round-off). A twin's monitor takes no state batch of
another session.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def _env() -> dict[str, str]:
    """A subprocess's environment: this test's ROS_DOMAIN_ID (conftest.ros_domain) and the source tree."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


pytestmark = [pytest.mark.ros]


def _namespace_lock(namespace: str) -> Path:
    """The lock file by which a launcher on this host holds ``namespace`` on this test's domain
    (``launcher.NamespaceClaim``)."""
    folder = Path(tempfile.gettempdir()) / f'vbi_twin-{os.getuid()}'
    return folder / f'domain{os.environ["ROS_DOMAIN_ID"]}{namespace.replace("/", "~")}.lock'


def _wait_until_locked(path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until a process holds a lock on ``path``, read off /proc/locks (taking the lock to test it would race
    with the twin for it)."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert time.monotonic() < deadline and proc.poll() is None, f'{path} was never locked'
        if path.exists():
            inode = f':{path.stat().st_ino} '
            if any(inode in line for line in Path('/proc/locks').read_text().splitlines()):
                return
        time.sleep(0.02)


@pytest.mark.timeout(240)
@pytest.mark.slow
def test_two_twins_on_one_domain_each_equal_simulate(tmp_path):
    reference = run(build(load_scenario(LAB)))
    twins = []
    try:
        for i in range(2):
            # the first paced on the wall clock (the 4.3 s crossing), so that it still holds its namespace when
            # the second has started: unpaced, a quiet machine finishes it before the second's start-up is over
            paced = ['--realtime'] if i == 0 else []
            twins.append(subprocess.Popen([sys.executable, '-m', 'vbi_twin.cli', 'twin', LAB, *paced, '--json',
                                           '--out', str(tmp_path / f'twin{i}')], env=_env(), stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
            if i == 0:      # the second starts once the first holds /lab_beam (its launcher's namespace lock)
                _wait_until_locked(_namespace_lock('/lab_beam'), twins[0])
        results = [twin.communicate(timeout=200) for twin in twins]
    finally:
        for twin in twins:
            if twin.poll() is None:
                twin.kill()
    summaries = []
    for twin, (stdout, stderr) in zip(twins, results, strict=True):
        assert twin.returncode == 0, stderr
        summaries.append(json.loads(stdout))
    assert {s['twin']['namespace'] for s in summaries} == {'/lab_beam', '/lab_beam_2'}
    assert summaries[0]['session'] != summaries[1]['session']
    for i, s in enumerate(summaries):
        assert s['complete'] and s['rejected']['rejected_total'] == 0
        assert s['daf'] == pytest.approx(reference.daf, rel=1e-12)
        history = np.load(tmp_path / f'twin{i}' / 'history.npz')
        np.testing.assert_allclose(history['xi'], reference.result.xi, rtol=0, atol=1e-12 * np.abs(
            reference.result.xi).max())
