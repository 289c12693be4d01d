"""Knobs that multiply memory are checked against ``simulation.memory_limit_gb`` before any work starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from vbi_twin.cli.sweep import main as sweep_main
from vbi_twin.errors import FieldError
from vbi_twin.sweep.backends import WORKER_BYTES, Backend, check_workers_memory

ROOT = Path(__file__).resolve().parent.parent
SS25 = str(ROOT / 'config' / 'ss25_sprung_mass.yaml')


def test_sweep_workers_beyond_the_memory_limit_are_refused_naming_the_most_allowed(capsys):
    # 64 workers over 200 rows (13 chunks of 16): 13 processes of 320 MiB is about 4.4 GB > 2 GB; before the
    # check, 64 workers had reached 4.1 GB within 12.8 s
    assert sweep_main(['sweep', SS25, '--speeds', '10:30:200', '--workers', '64', '--no-progress']) == 2
    err = capsys.readouterr().err
    assert err.startswith('error: --workers: 13 worker processes need about ') and err.count('\n') == 1
    most = int(err.split('use at most ')[1].split()[0])
    assert most >= 1 and most * WORKER_BYTES <= 2e9 < (most + 2) * WORKER_BYTES


def test_the_worker_limit_follows_the_scenario_limit_and_the_chunks(capsys):
    # the same 64 workers start only as many processes as there are chunks (one here), so they fit
    check_workers_memory(Backend('processes', 64), 2.0, n_chunks=1)
    with pytest.raises(FieldError, match='--workers: 2 worker processes'):
        check_workers_memory(Backend('processes', 64), 0.5, n_chunks=2)
    code = sweep_main(['sweep', SS25, '--speeds', '10:30:200', '--workers', '8', '--no-progress',
                       '--set', 'simulation.memory_limit_gb=0.5', '--json'])
    assert code == 2 and 'simulation.memory_limit_gb = 0.5' in capsys.readouterr().err


def test_a_synthetic_record_longer_than_memory_allows_is_refused_before_simulating(capsys, tmp_path):
    # 24 h at 128 Hz of ss25 held 2.9 GB at 4 h (measured 188 kB per second of record): refused, naming the
    # longest record that fits, and nothing is written
    from vbi_twin.cli import main
    out = tmp_path / 'day'
    assert main(['bag', 'synth', SS25, '--out', str(out), '--duration', '86400', '--ambient-rms', '0.01']) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith('error: --duration: a record of 86400 s needs about ') and 'record at most ' in err
    longest = float(err.split('record at most ')[1].split()[0])
    assert 3600 < longest < 14400 and not out.exists()
