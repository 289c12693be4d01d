"""The install-time warm-up fills the numba cache so that a user's first crossing compiles nothing.

It starts from an empty cache (``NUMBA_CACHE_DIR``), as on a fresh install, so it pays one full
compilation of the kernels (about 10 s on a quiet 2-core machine): that is the cost it checks is moved
out of the user's first run. Numba reports every cache write with ``NUMBA_DEBUG_CACHE=1``; a command
that compiles nothing writes none.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = 'from vbi_twin.cli import main; raise SystemExit(main())'


def _run(args: list[str], cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), NUMBA_DEBUG_CACHE='1',
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def _cache_writes(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in (proc.stdout + proc.stderr).splitlines() if line.startswith('[cache] data saved')]


@pytest.mark.subprocess
def test_after_the_warm_up_no_command_compiles(tmp_path):
    cache = tmp_path / 'numba-cache'
    first = _run(['-m', 'vbi_twin.warmup', '--json'], cache)
    assert _cache_writes(first)                            # an empty cache: the warm-up compiles ...
    second = _run(['-m', 'vbi_twin.warmup', '--json'], cache)
    assert not _cache_writes(second)                       # ... once: a second run loads everything
    report = json.loads(second.stdout.splitlines()[-1])
    assert report['compiled_now'] == 0 and len(report['kernels']) >= 8
    for command in (['simulate', 'config/lin_trethewey_1990_undamped.yaml', '--json'],
                    ['simulate', 'config/lab_beam.yaml', '--json'],
                    ['sweep', 'config/lab_beam.yaml', '--speeds', '0.4,0.5', '--road-classes', 'A', '--workers', '1',
                     '--json', '--no-progress']):
        proc = _run(['-c', CLI, *command], cache)
        assert not _cache_writes(proc), (command, _cache_writes(proc))
