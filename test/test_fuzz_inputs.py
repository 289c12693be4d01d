"""Property tests of bad and extreme input (seeded, bounded, each case fast): the cases a fuzzer found that
broke the error contract (issue 23) stay here, so a regression fails.

The contract: bad input prints exactly one line ``error: <field>: <message>`` on stderr and exits 2; anything
else that fails is exit 1 with one line; an output is written only to a new path or a regular file; a
measurement the quality gate refuses is named by its topic.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from bagtools import rewrite_bag

from vbi_twin.analysis.estimate import read_measurements
from vbi_twin.analysis.synth import SynthOptions, synth_bag
from vbi_twin.analysis.twin import twin_signals
from vbi_twin.atomic import atomic_write_text, check_target
from vbi_twin.bags.errors import BagQualityError
from vbi_twin.cli import main
from vbi_twin.cli.app import exit_code
from vbi_twin.errors import FieldError
from vbi_twin.signals.quality import QualityChecker

ROOT = Path(__file__).resolve().parent.parent
LAB = ROOT / 'config' / 'lab_beam.yaml'
IMPORTED = ROOT / 'config' / 'three_span_imported.yaml'
SEED = 23
MID = '/bridge/imu/midspan'


def _run(capsys, *argv):
    """(exit code, stdout, stderr lines) of the vbi-twin command line, run in this process."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def _one_error(code, err, *words):
    """Exit 2 and exactly one stderr line, an ``error:`` line holding ``words``."""
    errors = [line for line in err if line.startswith('error:')]
    assert code == 2, err
    assert len(errors) == 1 and len([line for line in err if not line.startswith(('building', 'simulating'))]) == 1, err
    for word in words:
        assert word in errors[0], errors[0]


# ------------------------------------------------------------------------------------------------ argparse

BAD_NUMBERS = ('-1', '0', 'nan', 'inf', '-inf', '1e400', 'abc', '', '0x10')
OPTIONS = [  # (command line before the option, option, values that are bad for it)
    (['bag', 'synth', LAB, '--out', 'x'], '--rate', BAD_NUMBERS),
    (['bag', 'synth', LAB, '--out', 'x'], '--noise', ('-1', 'nan', 'inf', 'abc')),
    (['bag', 'compare', 'b', '--scenario', LAB], '--lowpass', ('0', '-1', 'nan', 'inf', 'abc')),
    (['bag', 'compare', 'b', '--scenario', LAB], '--psd-segment', BAD_NUMBERS),
    (['bag', 'events', 'b', '--scenario', LAB], '--lowpass', ('0', '-3', 'nan')),
    (['bag', 'events', 'b', '--scenario', LAB], '--mass-range', ('0,1', '2,1', 'a,b', '1', 'nan,2')),
    (['bag', 'estimate', 'b', '--scenario', LAB, '--out', 'e.csv'], '--noise-std', BAD_NUMBERS),
    (['bag', 'estimate', 'b', '--scenario', LAB, '--out', 'e.csv'], '--entry-time', ('nan', 'inf', 'abc')),
    (['calibrate', LAB, '--frequencies', '4.5'], '--match', ('mad', '')),
    (['modes', LAB], '--mpn-range', ('1,0', '-1,1', 'a')),
]


def test_every_argparse_error_is_one_error_line_and_exit_2(capsys):
    """Seeded draws of a bad value for an option's range or type, an unknown option, a missing argument."""
    rng = np.random.default_rng(SEED)
    for _ in range(40):
        before, option, values = OPTIONS[int(rng.integers(len(OPTIONS)))]
        value = values[int(rng.integers(len(values)))]
        with pytest.raises(SystemExit) as stop:
            main([str(a) for a in before] + [f'{option}={value}'])
        err = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2, (option, value, err)
        assert len(err) == 1 and err[0].startswith('error: '), (option, value, err)
        assert 'usage:' not in err[0] and option in err[0], err
    for argv in (['simulate'], ['bag', 'compare'], ['simulate', LAB, '--no-such-flag'], ['no-such-command']):
        with pytest.raises(SystemExit) as stop:
            main([str(a) for a in argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2 and len(err) == 1 and err[0].startswith('error: '), (argv, err)


def test_the_one_mapping_bad_input_2_anything_else_1():
    assert exit_code(FieldError('x', 'bad')) == 2 and exit_code(BagQualityError('/t', 'bad')) == 2
    assert exit_code(ValueError('negative dimensions are not allowed')) == 1   # internal: never as bad input
    assert exit_code(FloatingPointError()) == 1 and exit_code(KeyboardInterrupt()) == 130


# ------------------------------------------------------------------------------------------------ scenarios

def test_nul_bytes_and_huge_integers_in_a_scenario_are_one_line_exit_2(tmp_path, capsys):
    rng = np.random.default_rng(SEED)
    text = LAB.read_text()
    for i in range(4):
        at = int(rng.integers(0, len(text)))
        bad = tmp_path / f'nul{i}.yaml'
        bad.write_text(text[:at] + '\0' * int(rng.integers(1, 4)) + text[at:])
        code, _, err = _run(capsys, 'validate', bad, '--no-build')
        _one_error(code, err, bad.name, '#x0000')
    digits = '7' * int(rng.integers(4400, 6000))
    big = tmp_path / 'big.yaml'
    big.write_text(text.replace('speed: 0.5', f'speed: {digits}', 1))
    code, _, err = _run(capsys, 'validate', big, '--no-build')
    _one_error(code, err, 'digits')
    code, _, err = _run(capsys, 'validate', LAB, '--no-build', '--set', f'vehicles.0.speed={digits}')
    _one_error(code, err, '--set vehicles.0.speed', 'digits')


@pytest.mark.parametrize('text', ['inf', 'nan', '1e5', '12', '-0.0', '.inf'])
def test_a_string_field_stays_a_string_under_set(capsys, text):
    code, out, err = _run(capsys, 'validate', LAB, '--no-build', '--json', '--set', f'name={text}')
    assert code == 0, err
    assert json.loads(out)['scenario'] == text


def test_a_sensor_named_nan_is_a_sensor_named_nan(capsys):
    code, out, err = _run(capsys, 'validate', LAB, '--no-build', '--set', 'sensors.0.name=nan')
    assert code == 0, err
    assert 'sensors: nan, midspan' in out


def test_validate_refuses_what_simulate_cannot_run(tmp_path, capsys):
    """An imported mode at 1e12 Hz and road elevations of 1e200 m: exit 2 naming the field and the limit."""
    (tmp_path / 'modes').mkdir()
    source = (IMPORTED.parent / 'modes' / 'three_span_girder.modes.yaml').read_text()
    first = source.split('frequencies_hz: [', 1)[1].split(',', 1)[0]
    (tmp_path / 'modes' / 'three_span_girder.modes.yaml').write_text(source.replace(first, '1e12', 1))
    scenario = tmp_path / 'imported.yaml'
    scenario.write_text(IMPORTED.read_text())
    code, _, err = _run(capsys, 'validate', scenario)
    _one_error(code, err, 'frequencies_hz', '1e+12')
    x = np.linspace(-1.0, 4.0, 64)
    rows = '\n'.join(f'{a:.6f},{1e200 if i == 20 else 0.0}' for i, a in enumerate(x))
    (tmp_path / 'road.csv').write_text('x_m,r_m\n' + rows + '\n')
    lab = tmp_path / 'lab.yaml'
    lab.write_text(LAB.read_text())
    code, _, err = _run(capsys, 'validate', lab, '--set', 'road={type: file, file: road.csv}')
    _one_error(code, err, 'road.file', '1e+200')


def test_a_daf_point_at_a_support_is_null_with_its_reason_and_no_numpy_warning(capsys):
    with warnings.catch_warnings():
        warnings.simplefilter('error', RuntimeWarning)
        code, out, err = _run(capsys, 'simulate', LAB, '--json', '--set', 'daf.x=0')
    assert code == 0, err
    summary = json.loads(out)
    assert summary['daf'] is None and 'support' in summary['daf_reason']
    assert all(v is None for v in summary['field']['dac'])


# ------------------------------------------------------------------------------------------------ outputs

def test_only_new_paths_or_regular_files_are_written(tmp_path, capsys):
    fifo = tmp_path / 'pipe'
    os.mkfifo(fifo)
    targets = {'a directory': tmp_path, 'a named pipe': fifo, 'a character device': Path('/dev/null')}
    for kind, target in targets.items():
        with pytest.raises(FieldError, match=f'is {kind}'):
            atomic_write_text(target, 'x')
        assert not Path(target).is_file()
    assert fifo.is_fifo()
    assert check_target(tmp_path / 'new.txt') == tmp_path / 'new.txt'
    atomic_write_text(tmp_path / 'f.txt', 'a')
    atomic_write_text(tmp_path / 'f.txt', 'b')                     # a regular file is replaced
    assert (tmp_path / 'f.txt').read_text() == 'b'
    code, _, err = _run(capsys, 'modes', LAB, '--plot', fifo)
    _one_error(code, err, str(fifo), 'named pipe')
    assert fifo.is_fifo()


# ------------------------------------------------------------------------------------------------ options

def test_options_that_contradict_each_other_are_refused(capsys):
    code, _, err = _run(capsys, 'twin', LAB, '--bag-clock')
    _one_error(code, err, '--bag-clock', '--replay')


# ------------------------------------------------------------------------------------------------ the gate

@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    """A small synthetic lab-beam bag (100 Hz, 1 s of rest) per storage."""
    root = tmp_path_factory.mktemp('gate')
    twin = twin_signals(LAB)
    out = {}
    for storage in ('mcap', 'sqlite3'):
        out[storage] = root / f'clean_{storage}'
        synth_bag(twin, out[storage], SynthOptions(rate_hz=100.0, noise_std=1e-3, seed=1, delay_s=1.0,
                                                   storage=storage))
    return out


def _set_sample(k, axis, value):
    """An imu_edit that sets sample ``k``, axis ``axis`` of the midspan IMU to ``value``."""
    def edit(topic, stamps, logs, acc):
        if topic == MID:
            acc[k, axis] = value
        return stamps, logs, acc
    return edit


def test_the_gate_guards_estimate_spikes_and_every_axis(tmp_path, sample):
    """A 1e6 m/s² sample (estimate fused it silently) and NaN in x during the first second (which the gravity
    check reads): refused naming the topic; with allow_partial counted and left out."""
    rng = np.random.default_rng(SEED)
    for case, storage in enumerate(('mcap', 'sqlite3')):
        k = int(rng.integers(10, 90))
        spike = rewrite_bag(sample[storage], tmp_path / f'spike{case}', _set_sample(k, 2, 1e6))
        with pytest.raises(BagQualityError, match=r'/bridge/imu/midspan: .*beyond ±10000 m/s²'):
            read_measurements(spike, ['midspan', 'quarter_span'])
        meas = read_measurements(spike, ['midspan', 'quarter_span'], allow_partial=True)
        assert meas.rejected['out_of_range'] == 1 and not meas.quality['midspan'].intact
        assert np.nanmax(np.abs(meas.z)) < 100.0                   # nothing of the spike is fused
        axis = int(rng.integers(0, 2))
        nan_x = rewrite_bag(sample[storage], tmp_path / f'nan{case}', _set_sample(k, axis, np.nan))
        with pytest.raises(BagQualityError, match='non-finite'):
            read_measurements(nan_x, ['midspan'])


def test_the_live_checker_is_the_same_gate_sample_by_sample():
    rng = np.random.default_rng(SEED)
    n = 500
    stamps = np.arange(n, dtype=np.int64) * 10_000_000
    values = rng.normal(0.0, 0.1, (n, 3))
    values[rng.integers(0, n, 5), rng.integers(0, 3, 5)] = np.nan
    values[rng.integers(0, n, 3), 2] = 5e4
    block = QualityChecker('t', 100.0, 0)
    live = QualityChecker('t', 100.0, 0)
    mask = block.push(stamps, values)
    assert [live.accept(int(s), v) for s, v in zip(stamps, values, strict=True)] == mask.tolist()
    assert block.finish().to_json() == live.finish().to_json()


def test_an_entry_time_outside_the_record_is_refused(tmp_path, sample, capsys):
    for entry in (1e9, -1e3):
        code, _, err = _run(capsys, 'bag', 'estimate', sample['mcap'], '--scenario', LAB, '--speed', '0.5',
                            '--entry-time', entry, '--out', tmp_path / 'e.csv')
        _one_error(code, err, '--entry-time', 'not in the record')
        assert not (tmp_path / 'e.csv').exists()


def test_nan_positions_are_reported_not_dropped_silently(tmp_path, sample):
    from vbi_twin.bags import iter_raw
    from vbi_twin.bags.cdr import decode_point_stamped
    from vbi_twin.signals.quality import check_positions
    stamps, xs = [], []
    for msg in iter_raw(sample['sqlite3'], ['vehicle/position']):
        stamp, x, _, _ = decode_point_stamped(msg.data, msg.topic, msg.timestamp_ns)
        stamps.append(stamp)
        xs.append(x)
    xs = np.array(xs)
    xs[[3, 40]] = np.nan
    with pytest.raises(BagQualityError, match=r'/vehicle/position: 2 non-finite values'):
        check_positions('/vehicle/position', np.array(stamps), xs, 0, allow_partial=False)
    notes: list[str] = []
    usable, report = check_positions('/vehicle/position', np.array(stamps), xs, 0, True, notes)
    assert report.non_finite == 2 and int(np.count_nonzero(~usable)) == 2 and 'left out' in notes[0]


def test_the_live_nodes_refuse_what_the_bag_commands_refuse():
    """The monitor, estimator and live-events nodes read an Imu through ImuSample.vertical_acceleration:
    beyond ±1e4 m/s² it is rejected (counted as out_of_range), as the bag commands' gate leaves it out."""
    pytest.importorskip('rclpy')
    from vbi_twin.ros.conversions import REJECT_REASONS, ImuSample, RejectedMessageError
    rng = np.random.default_rng(SEED)
    assert 'out_of_range' in REJECT_REASONS
    for value in rng.choice([-1.0, 1.0], 5) * 10.0 ** rng.uniform(4.01, 300, 5):
        with pytest.raises(RejectedMessageError) as err:
            ImuSample(0, 'imu', float(value), 0.0).vertical_acceleration(9.80665)
        assert err.value.reason == 'out_of_range'
    assert ImuSample(0, 'imu', 9.9e3, 0.0).vertical_acceleration(9.80665) == pytest.approx(9.9e3 - 9.80665)
