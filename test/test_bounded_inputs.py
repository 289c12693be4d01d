"""Every input file is checked before it is read: regular files only, each kind under its size limit.

Oversized files are sparse (``truncate``), so a refusal that read the file would take seconds and
gigabytes; the named pipe would block a reader forever (the test would hang, not pass).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from vbi_twin.bounded import LIMITS, checked_npz, read_bytes, read_text
from vbi_twin.cli import app as cli
from vbi_twin.errors import FieldError
from vbi_twin.sweep.store import StoreError, read_table

ROOT = Path(__file__).resolve().parent.parent
SS25 = str(ROOT / 'config' / 'ss25_sprung_mass.yaml')
THREE_SPAN = str(ROOT / 'config' / 'three_span_imported.yaml')


def sparse(path: Path, size: int) -> Path:
    """A file of ``size`` bytes that takes no disk space (all holes)."""
    with open(path, 'wb') as handle:
        handle.truncate(size)
    return path


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    path = tmp_path / 'pipe.yaml'
    os.mkfifo(path)
    return path


def refusal(capsys, *argv: str) -> str:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    assert code == 2 and out == ''
    assert err.count('\n') == 1 and err.startswith('error: ')
    return err


def test_scenario_device_pipe_folder_and_oversized_file_are_refused_naming_path_and_limit(capsys, tmp_path, fifo):
    assert 'scenario: /dev/zero is a device, not a regular file' in refusal(capsys, 'validate', '/dev/zero')
    assert f'scenario: {fifo} is a named pipe' in refusal(capsys, 'validate', str(fifo))
    assert f'scenario: {tmp_path} is a folder' in refusal(capsys, 'simulate', str(tmp_path))
    big = sparse(tmp_path / 'big.yaml', LIMITS['scenario'] + 1)
    err = refusal(capsys, 'validate', str(big))
    assert f'scenario: {big} is 64 MiB, larger than the 64 MiB limit for a scenario file' in err


def test_road_file_dev_zero_and_oversized_csv_are_refused_before_reading(capsys, tmp_path):
    err = refusal(capsys, 'validate', SS25, '--set', 'road.type=file', '--set', 'road.file=/dev/zero')
    assert 'road.file: /dev/zero is a device' in err
    big = sparse(tmp_path / 'road.csv', LIMITS['road'] + 1)
    err = refusal(capsys, 'validate', SS25, '--set', 'road.type=file', '--set', f'road.file={big}')
    assert f'road.file: {big} is 128 MiB, larger than the 128 MiB limit for a road file' in err


def test_imported_modes_device_and_oversized_file_are_refused(capsys, tmp_path):
    err = refusal(capsys, 'validate', THREE_SPAN, '--set', 'bridge.file=/dev/zero')
    assert 'bridge.file: /dev/zero is a device' in err
    big = sparse(tmp_path / 'big.modes.yaml', LIMITS['modes'] + 1)
    assert 'larger than the 512 MiB limit for a modes file' in refusal(capsys, 'validate', THREE_SPAN, '--set',
                                                                       f'bridge.file={big}')


def test_npz_that_expands_past_the_limit_is_refused(tmp_path):
    import numpy as np
    path = tmp_path / 'bomb.npz'
    np.savez_compressed(path, x=np.zeros(2 ** 18))          # 2 MiB of zeros, a few kB compressed
    assert path.stat().st_size < 2 ** 16
    with pytest.raises(FieldError, match=r'expands to 2 MiB, larger than the 1 MiB limit'):
        checked_npz(path, 'bridge.file', 'modes', limit=2 ** 20)
    assert checked_npz(path, 'bridge.file', 'modes') == path


def test_sweep_vehicle_file_and_table_are_bounded(capsys, tmp_path, fifo):
    from vbi_twin.cli.sweep import main as sweep_main
    assert sweep_main(['sweep', SS25, '--speeds', '10', '--vehicles', f'x={fifo}']) == 2
    assert f'--vehicles: {fifo} is a named pipe' in capsys.readouterr().err
    big = sparse(tmp_path / 'table.csv', LIMITS['sweep_table'] + 1)
    with pytest.raises(StoreError, match='larger than the 1.02e\\+03 MiB limit|larger than the 1 GiB limit'):
        read_table(big)


def test_params_file_is_bounded(fifo):
    params = pytest.importorskip('vbi_twin.ros.params')
    with pytest.raises(FieldError, match=f'params_file: {fifo} is a named pipe'):
        params.read_params_file(fifo)


def test_bag_storage_that_is_a_device_is_refused(capsys, tmp_path):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'x.mcap').symlink_to('/dev/zero')
    assert 'x.mcap: not a regular file' in refusal(capsys, 'bag', 'info', str(bag))


def test_reader_stops_at_the_limit_and_decodes_utf8_only(tmp_path):
    path = tmp_path / 'a.yaml'
    path.write_bytes(b'x' * 100)
    assert read_bytes(path, 'f', 'scenario', limit=100) == b'x' * 100
    with pytest.raises(FieldError, match='100 bytes, larger than the 99 bytes limit'):
        read_bytes(path, 'f', 'scenario', limit=99)
    path.write_bytes(b'a: \xff\n')
    with pytest.raises(FieldError, match='not UTF-8 text'):
        read_text(path, 'f', 'scenario')
