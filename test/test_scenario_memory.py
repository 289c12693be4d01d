"""Memory bounded by bytes: results independent of the block sizes, an honest estimate, early refusal.

- The quasi-static response, the truncation correction and the mode ordinates under the contacts are
  formed in blocks; the DAF, the peaks and the histories are the same for any block size (down to one
  step per block) as in one block.
- ``validate``'s estimate is an upper bound of the measured peak RSS of ``simulate`` (a fresh process,
  the compiled kernels cached), and not looser than a factor of 3.
- A scenario that needed about 24 GB (200 modes at the default step rule: 3 million steps) is refused
  held whole, naming a field, before anything large is allocated; streamed (``simulate``) it fits.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.errors import FieldError
from vbi_twin.model import coupling, response
from vbi_twin.scenario import build, load_scenario, run

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / 'config'
LT = CONFIG / 'lin_trethewey_1990_undamped.yaml'
LAB = CONFIG / 'lab_beam.yaml'
MOVING_FORCES = 'vehicles.0={type: moving_force, loads: [20, 23], x_offsets: [0, 0.72], speed: 103.8}'
LONG_LT = [MOVING_FORCES, 'bridge.elements_per_span=40', 'modes.count=20', 'simulation.dt=2e-7']


def _outcome_numbers(outcome) -> dict[str, np.ndarray]:
    return {'daf': np.array([outcome.daf]), 'max_dynamic': np.array([outcome.max_dynamic_m]),
            'max_static': np.array([outcome.max_static_m]), 'field_daf': outcome.field.daf,
            'dynamic_history': outcome.dynamic_history, 'static_history': outcome.static_history,
            'xi': outcome.result.xi}


@pytest.mark.slow
def test_results_do_not_depend_on_the_block_size(monkeypatch):
    # the lab beam: mode selection by MPS (5 of 30 modes), so the truncation correction is not zero
    built = build(load_scenario(LAB, ['simulation.duration=1.5']))
    whole = _outcome_numbers(run(built))
    monkeypatch.setattr(response, 'BLOCK_BYTES', 1)          # one time step per block
    monkeypatch.setattr(coupling, 'CHUNK_BYTES', 1)          # one step of mode ordinates per chunk
    blocked = _outcome_numbers(run(built))
    for key, value in whole.items():
        np.testing.assert_allclose(blocked[key], value, rtol=1e-13, atol=0, err_msg=key)
    assert abs(whole['daf'][0] - 1.0) > 1e-3                 # a real dynamic amplification was compared


# Peak RSS of this process image: VmHWM (reset by exec). getrusage's ru_maxrss is not: on Linux it keeps
# the forking parent's RSS across fork + exec, so under a large pytest process it reports the parent's size.
_CHILD = ('import re, sys\n'
          'from vbi_twin.cli import main\n'
          'rc = 0\n'
          'for argv in sys.argv[1:]:\n'
          '    rc = main(argv.split("\\x1f"))\n'
          'hwm = re.search(r"VmHWM:\\s+(\\d+) kB", open("/proc/self/status").read()).group(1)\n'
          'sys.stderr.write(f"peak_rss_kb {hwm}\\n")\n'
          'sys.exit(rc)\n')


def _child_peak(*commands: list[str]) -> tuple[int, str, str, float]:
    """Exit code (of the last), stdout, stderr and peak RSS (GB) of ``vbi-twin`` commands run one after
    the other in one fresh process."""
    proc = subprocess.run([sys.executable, '-c', _CHILD, *('\x1f'.join(c) for c in commands)], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith('peak_rss_kb '), proc.stderr[-500:]
    return proc.returncode, proc.stdout, proc.stderr, int(last.split()[1]) * 1024 / 1e9


def _sets(overrides: list[str]) -> list[str]:
    return [a for o in overrides for a in ('--set', o)]


@pytest.mark.subprocess
@pytest.mark.parametrize('overrides', [[], LONG_LT], ids=['lin_trethewey', 'moving_forces_92k_steps'])
def test_estimate_bounds_the_measured_peak(overrides):
    # validate's estimate, then the crossing itself, in one process: the estimate bounds its peak RSS
    code, out, err, measured = _child_peak(['validate', str(LT), '--json', *_sets(overrides)],
                                           ['simulate', str(LT), *_sets(overrides)])
    assert code == 0, err[-500:]
    estimate = json.loads(out.splitlines()[0])['memory_estimate_gb']
    assert measured <= estimate, (measured, estimate)            # an upper bound, always
    if overrides:
        # and a useful one where the crossing's arrays dominate; the short benchmark crossing (0.19 GB peak)
        # is dominated by the estimate's fixed allowances (kernels loaded, scratch blocks), 0.4 GB over
        assert estimate <= 3 * measured, (measured, estimate)


@pytest.mark.subprocess
def test_a_24_gb_scenario_is_refused_early_in_memory_and_streams_within_the_limit():
    # 200 modes of the lab beam at the default step rule: 3.0 million steps; the histories alone were
    # 3 × 4.8 GB (the machine swapped at 23.7 GB). A crossing held whole (the bag commands) is refused
    # before anything large is allocated; simulate streams it (validate gives its estimate).
    overrides = ['bridge.elements_per_span=100', 'modes={count: 200, selection: all}']
    with pytest.raises(FieldError) as info:
        build(load_scenario(LAB, overrides))
    assert info.value.field == 'simulation.steps_per_period'
    needed = float(info.value.message.split('needs about ')[1].split(' GB')[0])
    assert needed > 20 and 'above simulation.memory_limit_gb = 2' in info.value.message
    code, out, err, measured = _child_peak(['validate', str(LAB), '--json', *_sets(overrides)])
    assert code == 0, err[-500:]
    report = json.loads(out.splitlines()[0])
    assert report['n_steps'] > 2_900_000 and report['memory_estimate_gb'] < 2.0, report['memory_estimate_gb']
    assert measured < 0.5, measured                        # validate allocates nothing of the crossing


def test_the_limit_is_a_scenario_field():
    scenario = load_scenario(LT, ['simulation.memory_limit_gb=0.3'])
    with pytest.raises(FieldError) as info:
        build(scenario)
    assert 'above simulation.memory_limit_gb = 0.3' in info.value.message
    built = build(load_scenario(LT))
    assert 0.3 < built.memory.peak_gb < 2.0
    assert set(built.memory.parts) == {'modal analysis', 'crossing', 'DAF field and peaks'}
    with pytest.raises(FieldError, match=r'simulation.memory_limit_gb: must be in \[0.1, 10000\] GB'):
        load_scenario(LT, ['simulation.memory_limit_gb=0'])


_SPANS_300 = ['bridge.spans=' + '[' + ', '.join(['10.0'] * 300) + ']',
              'bridge.supports=[pinned' + ', roller' * 300 + ']', 'bridge.elements_per_span=10',
              'vehicles.0.speed=100', 'daf.x=1505', 'sensors=[{name: a, x: 5.0}]']
_MODES_200 = ['bridge.elements_per_span=120',
              'modes={count: 200, selection: all, damping: {type: rayleigh, modes: [1, 2], ratios: [0.02, 0.02]}}',
              'simulation={dt: 1.0e-5, duration: 1.0}']


@pytest.mark.slow
@pytest.mark.subprocess
@pytest.mark.parametrize(('config', 'overrides', 'arrays_dominate'), [
    ('lab_beam.yaml', [], False), ('ss25_sprung_mass.yaml', [], False), ('three_span_imported.yaml', [], False),
    ('lin_trethewey_1990_damped.yaml', [], False),
    ('ss25_sprung_mass.yaml', _SPANS_300, True),            # 300 spans, 3000 elements, 15,000 steps
    ('ss25_sprung_mass.yaml', _MODES_200, True),            # 200 modes over 100,000 steps, streamed
], ids=['lab_beam', 'ss25', 'three_span', 'lin_trethewey_damped', '300_spans', '200_modes_100k_steps'])
def test_estimate_bounds_the_measured_peak_across_shipped_and_extreme_scenarios(config, overrides, arrays_dominate):
    # the stated factor: measured <= estimate always; estimate <= 3 × measured where the crossing's arrays
    # dominate, else within the fixed allowances (kernels, scratch and engine segments: 0.7 GB) of it
    path = str(CONFIG / config)
    code, out, err, measured = _child_peak(['validate', path, '--json', *_sets(overrides)],
                                           ['simulate', path, *_sets(overrides)])
    assert code == 0, err[-500:]
    estimate = json.loads(out.splitlines()[0])['memory_estimate_gb']
    assert measured <= estimate, (measured, estimate)
    assert estimate <= (3 * measured if arrays_dominate else measured + 0.7), (measured, estimate)
