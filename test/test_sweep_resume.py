"""An interrupted sweep (a real subprocess killed mid-run) resumes with no row lost or duplicated."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vbi_twin.sweep.backends import Backend
from vbi_twin.sweep.grid import SweepGrid, parse_speeds
from vbi_twin.sweep.runner import run_sweep
from vbi_twin.sweep.store import read_table

ROOT = Path(__file__).resolve().parents[1]


def _child_env() -> dict:
    """This environment (OPENBLAS_* settings included) with the source tree first on PYTHONPATH."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
SCENARIO = ROOT / 'config' / 'lin_trethewey_1990_undamped.yaml'
SPEEDS = '100:200:48'
OVERRIDES = ['simulation.dt=2e-6']   # ~10^4 steps per crossing: slow enough to interrupt


def _command(out: Path) -> list[str]:
    return [sys.executable, '-m', 'vbi_twin.cli.sweep', 'sweep', str(SCENARIO), '--speeds', SPEEDS,
            '--workers', '1', '--chunk-size', '1', '--out', str(out), '--json', '--no-progress',
            *[a for o in OVERRIDES for a in ('--set', o)]]


@pytest.mark.subprocess
def test_killed_sweep_resumes_without_losing_or_duplicating_rows(tmp_path):
    out = tmp_path / 'sweep.csv'
    parts = tmp_path / 'sweep.csv.parts'
    env = _child_env()
    proc = subprocess.Popen(_command(out), cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list(parts.glob('chunk-*.json'))) >= 3:
                break
            time.sleep(0.005)
        assert proc.poll() is None, 'the sweep finished before it could be interrupted'
        os.kill(proc.pid, signal.SIGKILL)   # no clean-up of any kind: a crash or a power cut
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    done_before = {row['row_id'] for part in parts.glob('chunk-*.json')
                   for row in json.loads(part.read_text())['rows']}
    assert 3 <= len(done_before) < 48
    assert not out.exists()

    resumed = subprocess.run(_command(out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    report = json.loads(resumed.stdout)
    assert report['resumed_rows'] == len(done_before)
    assert report['computed_rows'] == 48 - len(done_before)
    rows = read_table(out)
    assert len(rows) == 48
    assert len({r['row_id'] for r in rows}) == 48
    assert [r['speed_mps'] for r in rows] == list(parse_speeds(SPEEDS))
    assert not parts.exists()

    # rows from before and after the interruption equal an uninterrupted run, bit for bit (each row is
    # its own batch at chunk size 1, so a sub-grid of the same speeds reproduces them)
    before = [r for r in rows if r['row_id'] in done_before][:2]
    after = [r for r in rows if r['row_id'] not in done_before][-2:]
    speeds = tuple(r['speed_mps'] for r in before + after)
    reference = run_sweep(SCENARIO, SweepGrid(speeds=speeds), overrides=OVERRIDES,
                          backend=Backend('serial', 1), chunk_size=1, progress=False)
    assert before + after == [dict(r, index=old['index']) for r, old in zip(reference.rows, before + after)]
