"""Start-up: each command imports only the heavy libraries it uses (plots, rough roads, bags, kernels).

A small crossing interprets its kernels and never imports numba (``vbi_twin.model.jit``); a large one
loads them compiled.

Each case runs the real command line in a fresh interpreter and lists which heavy modules were loaded
by the time it returned. ``bench/bench_startup.py`` times the same commands.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ('matplotlib', 'numba', 'rclpy', 'rosbags', 'scipy.interpolate', 'scipy.signal', 'scipy.stats',
         'pyarrow', 'distributed')
PROBE = f'''
import contextlib, io, json, sys
HEAVY = {HEAVY!r}
from vbi_twin.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        code = main(sys.argv[1:])
    except SystemExit as exc:
        code = exc.code
print(json.dumps(dict(code=code, loaded=[m for m in HEAVY if m in sys.modules])))
'''


def loaded_by(*args: str) -> list[str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
    env.pop('VBI_TWIN_KERNELS', None)            # the way kernels run is decided by each run's size
    proc = subprocess.run([sys.executable, '-c', PROBE, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report['code'] in (0, None), proc.stderr[-2000:]
    return report['loaded']


@pytest.mark.parametrize('args, allowed', [
    (['--help'], []),
    (['sweep', '--help'], []),
    (['bag', '--help'], []),
    (['validate', 'config/lab_beam.yaml', '--no-build'], []),
    (['validate', 'config/lin_trethewey_1990_undamped.yaml'], []),     # builds the model (no pre-run)
    (['simulate', 'config/lin_trethewey_1990_undamped.yaml', '--json'], []),   # small: kernels interpreted
    (['simulate', 'config/lab_beam.yaml', '--json'], ['numba', 'scipy.interpolate']),   # large, rough road
])
@pytest.mark.subprocess
def test_commands_load_only_what_they_use(args, allowed):
    assert sorted(loaded_by(*args)) == sorted(allowed)
