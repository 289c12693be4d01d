"""A crossing streamed segment by segment gives the numbers and files of the crossing held whole, in memory
that does not grow with its length.

The block sizes are shrunk (many segments, blocks and history pieces per crossing) so that every
boundary case of the streaming (a block's margins in the previous segment, a reference history lagging
the sensors, the first sample) is met; the comparison is exact (``==``, NaN where NaN).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.cli.app import run_to_file, write_histories
from vbi_twin.model import coupling, response
from vbi_twin.scenario import build, builder, load_scenario, run
from vbi_twin.scenario.streamed import run_streamed

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / 'config'
SHIPPED = ['lab_beam.yaml', 'ss25_sprung_mass.yaml',
           pytest.param('three_span_imported.yaml', marks=pytest.mark.slow)]   # 30 s: 7-DOF truck, 3 spans


@pytest.fixture
def small_blocks(monkeypatch):
    monkeypatch.setattr(coupling, 'CHUNK_BYTES', 2 ** 13)      # engine segments of a few dozen steps
    monkeypatch.setattr(response, 'BLOCK_BYTES', 2 ** 18)      # DAF-field blocks of tens of steps
    monkeypatch.setattr(builder, 'HISTORY_BYTES', 2 ** 14)     # history pieces of a few dozen steps


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True)


GAUGES = ('sensors=[{name: quarter_span, x: 6.25}, {name: midspan, x: 12.5}, '
          '{name: strain_mid, kind: strain, x: 12.5, z: -0.6}, {name: disp_mid, kind: displacement, x: 12.0}]')


@pytest.mark.parametrize('name', [*SHIPPED, 'ss25_sprung_mass.yaml+gauges'])
def test_streamed_outcome_equals_the_whole_crossing_bit_for_bit(small_blocks, name):
    overrides = (['simulation.duration=1.0'] if name == 'lab_beam.yaml'
                 else [GAUGES] if name.endswith('+gauges') else [])
    built = build(load_scenario(CONFIG / name.removesuffix('+gauges'), overrides))
    whole, streamed = run(built), run_streamed(built)
    assert len(coupling.segments(whole.result.t.size, 1, built.traffic.combined.n_contacts,
                                 built.bridge.n_modes)) > 20
    a, b = whole.summary(), streamed.summary()
    a.pop('timing_s'), b.pop('timing_s')
    assert a == b                                   # DAF, peaks, field, MPN-based DAC, sensors, coupling stats
    for key in ('max_dynamic', 'max_static', 'daf', 'dac', 'corrected_daf', 'mpn'):
        assert _same(getattr(whole.field, key), getattr(streamed.field, key)), key
    assert _same(whole.dynamic_history, streamed.dynamic_history)
    assert _same(whole.static_history, streamed.static_history)
    assert _same(whole.result.t, streamed.history_t)
    assert whole.daf > 1.0 + 1e-3                  # a real dynamic amplification was compared


@pytest.mark.parametrize('suffix', ['csv', 'npz'])
def test_streamed_files_equal_the_whole_histories_and_decimate_by_rows(small_blocks, tmp_path, suffix):
    built = build(load_scenario(CONFIG / 'ss25_sprung_mass.yaml', [GAUGES]))
    write_histories(run(built), tmp_path / f'whole.{suffix}')
    run_to_file(built, tmp_path / f'streamed.{suffix}')
    outcome = run_to_file(built, tmp_path / f'every7.{suffix}', decimate=7)
    if suffix == 'csv':
        whole_text = (tmp_path / 'whole.csv').read_bytes()
        assert (tmp_path / 'streamed.csv').read_bytes() == whole_text
        lines = whole_text.decode().splitlines()
        assert (tmp_path / 'every7.csv').read_text().splitlines() == [lines[0], *lines[1::7]]
        return
    whole, streamed, every7 = (np.load(tmp_path / f'{n}.npz') for n in ('whole', 'streamed', 'every7'))
    assert sorted(whole.files) == sorted(streamed.files) == sorted(every7.files)
    n = whole['t_s'].size
    assert whole['xi'].shape == (n, built.bridge.n_modes)
    for key in whole.files:
        assert _same(whole[key], streamed[key]), key
        per_step = whole[key].shape[:1] == (n,)
        assert _same(whole[key][::7] if per_step else whole[key], every7[key]), key
    assert outcome.result is None and outcome.streamed['decimate'] == 7


@pytest.mark.subprocess
def test_decimate_is_checked_on_the_command_line():
    proc = subprocess.run([sys.executable, '-m', 'vbi_twin.cli', 'simulate', str(CONFIG / 'lab_beam.yaml'),
                           '--decimate', '0'], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and '--decimate' in proc.stderr and 'must be in [1, 1e9]' in proc.stderr


_CHILD = ('import re, sys\n'
          'from vbi_twin.cli import main\n'
          'rc = main(sys.argv[1:])\n'
          'hwm = re.search(r"VmHWM:\\s+(\\d+) kB", open("/proc/self/status").read()).group(1)\n'
          'sys.stderr.write(f"peak_rss_kb {hwm}\\n")\n'
          'sys.exit(rc)\n')


@pytest.mark.slow
def test_200_modes_over_700k_steps_stream_within_2_gb(tmp_path):
    # the case issue 20 found refused ("needs about 7.61 GB ... modal history 6.92 GB"): 200 modes of a
    # 25 m beam, dt 10 µs over 7 s. Held whole it needs > 6 GB; streamed into an .npz (every 100th step),
    # it must stay within the 2 GB default limit and within validate's estimate.
    sets = ['--set', 'bridge.elements_per_span=120', '--set',
            'modes={count: 200, selection: all, damping: {type: rayleigh, modes: [1, 2], ratios: [0.02, 0.02]}}',
            '--set', 'simulation={dt: 1.0e-5, duration: 7.0}']
    scenario = load_scenario(CONFIG / 'ss25_sprung_mass.yaml', [s for s in sets if s != '--set'])
    with pytest.raises(Exception, match='needs about'):
        build(scenario)                                   # held whole: refused (> 2 GB)
    out = tmp_path / 'h.npz'
    proc = subprocess.run([sys.executable, '-c', _CHILD, 'simulate', str(CONFIG / 'ss25_sprung_mass.yaml'), *sets,
                           '--out', str(out), '--decimate', '100', '--json'],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-800:]
    peak_gb = int(proc.stderr.strip().splitlines()[-1].split()[1]) * 1024 / 1e9
    summary = json.loads(proc.stdout)
    assert summary['n_steps'] == 700_000 and summary['n_modes'] == 200
    assert peak_gb < 2.0, peak_gb
    with np.load(out) as z:
        assert z['xi'].shape == (7001, 200) and np.all(np.isfinite(z['xi']))
        assert z['t_s'][1] == pytest.approx(1e-3)
