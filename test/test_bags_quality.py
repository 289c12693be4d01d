"""Corrupt bag content is named, never averaged in: gaps, NaN and implausible values, duplicate and backward
stamps, payloads of another type, damaged files and metadata (real rosbag2 bags, sqlite3 and mcap)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from bagtools import rewrite_bag, storage_file

from vbi_twin import bags
from vbi_twin.analysis.synth import SynthOptions, synth_bag
from vbi_twin.analysis.twin import twin_signals
from vbi_twin.cli import main
from vbi_twin.signals.quality import QualityChecker

ROOT = Path(__file__).resolve().parent.parent
LAB = ROOT / 'config' / 'lab_beam.yaml'
RATE = 128.0
MID = '/bridge/imu/midspan'


@pytest.fixture(scope='module')
def clean(tmp_path_factory):
    """An intact synthetic bag of the lab-beam crossing per storage (1 s of rest, noise 1 mm/s²)."""
    root = tmp_path_factory.mktemp('quality')
    twin = twin_signals(LAB)
    out = {}
    for storage in ('mcap', 'sqlite3'):
        out[storage] = root / f'clean_{storage}'
        synth_bag(twin, out[storage], SynthOptions(rate_hz=RATE, noise_std=1e-3, seed=1, delay_s=1.0, storage=storage))
    return out


def _run(capsys, *argv):
    """(exit code, stdout, stderr lines) of the vbi-twin command line, run in this process."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def _errors(lines):
    return [line for line in lines if line.startswith('error:')]


def _compare(capsys, bag, *extra):
    code, out, err = _run(capsys, 'bag', 'compare', bag, '--scenario', LAB, '--json', *extra)
    return code, (json.loads(out) if code == 0 else None), err


def _assert_refused(code, err, *words):
    """Exit 2 with exactly one one-line error that contains ``words``, and no internal text."""
    assert code == 2
    errors = _errors(err)
    assert len(errors) == 1, err
    for word in words:
        assert word in errors[0], errors[0]
    for internal in ('Traceback', 'OverflowError', 'TypeError', 'KeyError', 'ord()', 'low-pass'):
        assert internal not in '\n'.join(err)


def _gap(start_s, end_s):
    def edit(topic, stamps, logs, acc):
        t = (stamps - stamps[0]) * 1e-9
        keep = ~((t > start_s) & (t < end_s))
        return stamps[keep], logs[keep], acc[keep]
    return edit


def _sample(index, value):
    def edit(topic, stamps, logs, acc):
        if topic == MID:
            acc[index, 2] = value
        return stamps, logs, acc
    return edit


# ------------------------------------------------------------------------------------------------
# bag compare

@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_2s_gap_is_refused_or_left_out_never_interpolated(tmp_path, clean, capsys, storage):
    """Two seconds of IMU samples missing: refused with the stretch named; with --allow-partial the
    stretch plus the filter's settling time (order 4 / 32 Hz) is left out, the rest matches the twin
    as the intact bag does, and samples + excluded points add up to the intact window."""
    bag = rewrite_bag(clean[storage], tmp_path / 'gap', _gap(2.0, 4.0))
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, MID, 'gap', '2.000 s', '--allow-partial')

    code, intact, _ = _compare(capsys, clean[storage])
    assert code == 0 and intact['partial'] is False
    code, data, err = _compare(capsys, bag, '--allow-partial')
    assert code == 0 and data['partial'] is True
    for name in ('midspan', 'quarter_span'):
        s, ref = data['sensors'][name], intact['sensors'][name]
        q = s['quality']
        assert q['gap_count'] == 1 and not q['intact']
        (start, end), = q['gaps']
        assert start == pytest.approx(2.0, abs=1 / RATE) and end == pytest.approx(4.0, abs=1 / RATE)
        assert s['excluded_s'] == pytest.approx(end - start + 4 / 32.0, abs=2 / RATE)
        assert s['samples'] + round(s['excluded_s'] * RATE) == pytest.approx(ref['samples'], abs=1)
        assert s['correlation'] == pytest.approx(ref['correlation'], abs=2e-4)
        assert s['rms_error'] == pytest.approx(ref['rms_error'], rel=0.15)     # the same noise, fewer samples
    assert any('left out' in w and 'gap' in w for w in data['warnings'])


@pytest.mark.slow
def test_one_nan_sample_gives_numbers_or_exit_2_never_null_metrics(tmp_path, clean, capsys):
    bag = rewrite_bag(clean['mcap'], tmp_path / 'nan', _sample(300, np.nan))
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, MID, 'non-finite')
    code, data, _ = _compare(capsys, bag, '--allow-partial')
    assert code == 0 and data['partial'] is True
    s = data['sensors']['midspan']
    for key in ('correlation', 'rms_error', 'nrmse', 'peak_ratio'):
        assert s[key] is not None and np.isfinite(s[key])
    assert s['correlation'] > 0.9999
    assert s['quality']['non_finite'] == 1 and s['quality']['usable'] == s['quality']['samples'] - 1
    assert data['sensors']['quarter_span']['quality']['intact'] is True


@pytest.mark.slow
def test_without_position_a_partial_bag_is_aligned_on_its_intact_stretches(tmp_path, capsys):
    """No vehicle/position, a NaN and a 1e300 sample: with --allow-partial the alignment avoids them
    (cross-correlation with the excluded stretches held at rest) and finds the 1 s delay."""
    clean = tmp_path / 'clean'
    assert main(['bag', 'synth', str(LAB), '--out', str(clean), '--no-vehicle', '--noise', '0.001',
                 '--delay', '1', '--seed', '1']) == 0
    bag = rewrite_bag(clean, tmp_path / 'bad', _sample(300, np.nan))
    bag = rewrite_bag(bag, tmp_path / 'worse', _sample(310, 1e300))
    capsys.readouterr()
    code, data, err = _compare(capsys, bag, '--allow-partial')
    assert code == 0 and data['partial'] is True, err
    s = data['sensors']['midspan']
    assert s['quality']['non_finite'] == 1 and s['quality']['out_of_range'] == 1
    assert s['lag_s'] == pytest.approx(1.0, abs=0.25 / RATE) and s['correlation'] > 0.999


@pytest.mark.slow
def test_a_1e300_spike_is_named_not_an_overflow(tmp_path, clean, capsys):
    bag = rewrite_bag(clean['sqlite3'], tmp_path / 'spike', _sample(400, 1e300))
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, MID, 'beyond')
    code, data, _ = _compare(capsys, bag, '--allow-partial')
    assert code == 0 and data['sensors']['midspan']['quality']['out_of_range'] == 1
    assert data['sensors']['midspan']['peak_ratio'] == pytest.approx(1.0, abs=0.02)


@pytest.mark.slow
@pytest.mark.parametrize('flag', [(), ('--allow-partial',)])
def test_reversed_stamps_are_refused_as_a_broken_time_base(tmp_path, clean, capsys, flag):
    """Header stamps in reverse order: nothing sorted or guessed, the stamps are blamed, not the filter."""
    def reverse(topic, stamps, logs, acc):
        return (stamps[::-1].copy(), logs, acc) if topic == MID else (stamps, logs, acc)
    bag = rewrite_bag(clean['mcap'], tmp_path / 'reversed', reverse)
    code, _, err = _compare(capsys, bag, *flag)
    _assert_refused(code, err, MID, 'backwards', 'time base')
    assert 'filter' not in _errors(err)[0]


@pytest.mark.slow
def test_reversed_position_stamps_are_refused_not_aligned_on(tmp_path, clean, capsys):
    """vehicle/position with its header stamps reversed: alignment by position is refused, naming the
    topic; --align xcorr still compares the (intact) IMUs."""
    msgs = [m for m in bags.iter_raw(clean['mcap']) if m.topic == '/vehicle/position']
    reversed_stamps = iter([bags.decode_point_stamped(m.data).stamp_ns for m in msgs][::-1])

    def edit(msg):
        if msg.topic != '/vehicle/position':
            return msg
        sample = bags.decode_point_stamped(msg.data)
        return msg._replace(data=bags.encode_point_stamped(next(reversed_stamps), sample.x))
    bag = rewrite_bag(clean['mcap'], tmp_path / 'pos_reversed', raw_edit=edit)
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, '/vehicle/position', 'backwards')
    code, data, _ = _compare(capsys, bag, '--align', 'xcorr')
    assert code == 0 and data['sensors']['midspan']['lag_s'] == pytest.approx(1.0, abs=0.5 / RATE)


@pytest.mark.slow
def test_duplicated_messages_are_dropped_and_change_nothing(tmp_path, clean, capsys):
    """Ten messages recorded twice (same stamp): counted, left out, and the comparison equals the intact
    one exactly (no sample is missing, so nothing is excluded)."""
    def duplicate(topic, stamps, logs, acc):
        idx = np.sort(np.concatenate([np.arange(len(stamps)), np.arange(200, 210)]))
        return stamps[idx], logs[idx], acc[idx]
    bag = rewrite_bag(clean['mcap'], tmp_path / 'dup', duplicate)
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, 'duplicate header stamps')
    code, data, _ = _compare(capsys, bag, '--allow-partial')
    _, intact, _ = _compare(capsys, clean['mcap'])
    s, ref = data['sensors']['midspan'], intact['sensors']['midspan']
    assert s['quality']['duplicate_stamps'] == 10 and s['quality']['gap_count'] == 0 and s['excluded_s'] == 0
    for key in ('samples', 'correlation', 'rms_error', 'peak_ratio', 'lag_s'):
        assert s[key] == pytest.approx(ref[key], rel=1e-12, abs=1e-15)


@pytest.mark.slow
def test_a_dead_sensor_is_refused_not_null_metrics(tmp_path, clean, capsys):
    """A sensor that reads exactly g throughout: no correlation exists, so exit 2 naming it."""
    def dead(topic, stamps, logs, acc):
        if topic == MID:
            acc[:] = (0.0, 0.0, 9.80665)
        return stamps, logs, acc
    bag = rewrite_bag(clean['mcap'], tmp_path / 'dead', dead)
    for flag in ((), ('--allow-partial',)):
        code, _, err = _compare(capsys, bag, *flag)
        _assert_refused(code, err, MID, 'constant')


# ------------------------------------------------------------------------------------------------
# bad content: one line, exit 2, naming the topic or the file

def _imu_on_position(src, dst):
    def edit(msg):
        if msg.topic == '/vehicle/position':
            return msg._replace(data=bags.encode_imu_batch([msg.timestamp_ns], [[0.0, 0.0, 9.8]], 'x')[0])
        return msg
    return rewrite_bag(src, dst, raw_edit=edit), '/vehicle/position'


def _short_imu_payload(src, dst):
    with bags.BagRecorder(dst, 'mcap') as rec:
        k = 0
        for msg in bags.iter_raw(src):
            data = msg.data
            if msg.topic == MID:
                k += 1
                data = data[:20] if k == 100 else data        # a 20-byte Imu payload
            rec.write(msg.topic, msg.msgtype, msg.timestamp_ns, data)
    return dst, MID


def _eight_byte_mcap(src, dst):
    dst.mkdir()
    (dst / 'run.mcap').write_bytes(storage_file(src).read_bytes()[:8])
    return dst, str(dst)


def _spike(src, dst):
    return rewrite_bag(src, dst, _sample(10, 1e300)), MID


@pytest.mark.slow
@pytest.mark.parametrize('make', [_imu_on_position, _short_imu_payload, _eight_byte_mcap, _spike])
def test_bad_content_is_one_line_exit_2_naming_topic_or_file(tmp_path, clean, capsys, make):
    bag, field = make(clean['mcap'], tmp_path / 'bad')
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, field)
    code, _, err = _run(capsys, 'calibrate', LAB, '--bag', bag)
    _assert_refused(code, err, field)


# ------------------------------------------------------------------------------------------------
# metadata

@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_intact_bag_without_metadata_yaml_is_compared(tmp_path, clean, capsys, storage):
    bag = tmp_path / 'no_metadata'
    shutil.copytree(clean[storage], bag)
    (bag / 'metadata.yaml').unlink()
    code, data, _ = _compare(capsys, bag)
    assert code == 0 and data['partial'] is False
    assert data['sensors']['midspan']['correlation'] > 0.9999
    assert any('metadata.yaml missing' in w for w in data['warnings'])
    code, out, _ = _run(capsys, 'bag', 'info', bag, '--json')
    info = json.loads(out)
    assert code == 0 and info['damaged'] is False and info['verified'] is True
    assert info['topics'][MID]['count'] == 702


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_wrong_message_counts_in_metadata_are_noticed(tmp_path, clean, capsys, storage):
    bag = tmp_path / 'counts'
    shutil.copytree(clean[storage], bag)
    meta = bag / 'metadata.yaml'
    meta.write_text(re.sub(r'message_count: \d+', 'message_count: 99999', meta.read_text()))
    code, out, err = _run(capsys, 'bag', 'info', bag, '--json')
    info = json.loads(out)
    assert code == 0 and info['counts_from'] == 'storage'
    assert info['topics'][MID]['count'] == 702 and info['topics']['/synthetic']['count'] == 1
    assert info['message_count'] == 4 * 702 + 1
    assert any(MID in n and '99999' in n and '702' in n for n in info['notes'])
    assert any(line.startswith('note:') and '99999' in line for line in err)
    code, out, _ = _run(capsys, 'bag', 'info', bag)
    assert 'the metadata disagrees with the storage' in out


@pytest.mark.slow
def test_corrupt_metadata_yaml_is_one_line(tmp_path, clean, capsys):
    """A metadata.yaml that is not YAML: the intact storage is read directly, with a one-line note; when
    the storage is damaged too, one error line naming the bag."""
    bag = tmp_path / 'bad_yaml'
    shutil.copytree(clean['mcap'], bag)
    meta = bag / 'metadata.yaml'
    meta.write_text(meta.read_text()[:200] + '\n  : [ {\n')
    code, data, _ = _compare(capsys, bag)
    assert code == 0 and data['partial'] is False
    assert any('metadata.yaml unusable' in w and '\n' not in w for w in data['warnings'])
    f = storage_file(bag)
    f.write_bytes(f.read_bytes()[:8])
    code, _, err = _compare(capsys, bag)
    _assert_refused(code, err, str(bag))


# ------------------------------------------------------------------------------------------------
# calibrate --bag: the same rules

@pytest.mark.slow
def test_calibrate_names_a_2s_gap_and_fits_without_it(tmp_path, capsys):
    """k_rot = 700 N·m/rad and 12 s of free vibration, with 2 s of the free vibration missing: refused,
    naming the gap; with --allow-partial the stretch is left out (no Welch segment spans it) and k_rot is
    recovered as from the intact bag (within 2 %)."""
    intact = tmp_path / 'intact'
    truth = ['--set', 'bridge.supports.0.k_rot=700', '--set', 'bridge.supports.1.k_rot=700',
             '--set', 'road={type: smooth}']
    assert main(['bag', 'synth', str(LAB), *truth, '--out', str(intact), '--noise', '0.001', '--seed', '3',
                 '--tail', '12']) == 0
    bag = rewrite_bag(intact, tmp_path / 'gap', _gap(13.0, 15.0))
    capsys.readouterr()
    code, _, err = _run(capsys, 'calibrate', LAB, '--bag', bag, '--free-vibration')
    _assert_refused(code, err, MID, 'gap', '2.000 s', '--allow-partial')
    code, out, err = _run(capsys, 'calibrate', LAB, '--bag', bag, '--free-vibration', '--allow-partial', '--json')
    data = json.loads(out)
    assert code == 0 and data['partial'] is True
    assert data['quality'][MID]['gap_count'] == 1 and data['quality'][MID]['missing_s'] == pytest.approx(2.0, abs=0.02)
    assert any('gap' in w for w in data['warnings'])
    assert data['fitted']['k_rot'] == pytest.approx(700.0, rel=0.02)


@pytest.mark.slow
def test_calibrate_does_not_drop_an_unusable_channel(tmp_path, clean, capsys):
    """An IMU topic whose samples all share one stamp cannot be used: named, not left out silently."""
    def one_stamp(topic, stamps, logs, acc):
        return (np.full_like(stamps, stamps[5]), logs, acc) if topic == '/bridge/imu/quarter_span' else (
            stamps, logs, acc)
    bag = rewrite_bag(clean['mcap'], tmp_path / 'flat', one_stamp)
    code, _, err = _run(capsys, 'calibrate', LAB, '--bag', bag)
    _assert_refused(code, err, '/bridge/imu/quarter_span')
    code, _, err = _run(capsys, 'calibrate', LAB, '--bag', bag, '--allow-partial')
    _assert_refused(code, err, '/bridge/imu/quarter_span')


# ------------------------------------------------------------------------------------------------
# the checker itself

def test_checker_counts_across_blocks():
    """Block boundaries change nothing: a drop, a gap, a duplicate and a backward stamp straddling two blocks."""
    period = 10_000_000                                    # 100 Hz
    stamps = np.arange(52, dtype=np.int64) * period
    stamps = np.delete(stamps, [5, 20, 21, 22, 23])        # 1 sample dropped (interpolated); 4 missing: a gap
    stamps = np.insert(stamps, 30, stamps[29])             # a duplicate
    stamps = np.insert(stamps, 40, stamps[38] - 1)         # a backward stamp
    values = np.zeros(stamps.size)
    whole = QualityChecker('t', 100.0, 0)
    mask_whole = whole.push(stamps, values)
    split = QualityChecker('t', 100.0, 0)
    first = split.push(stamps[:30], values[:30])         # the duplicate is the first sample of block 2
    mask_split = np.concatenate([first, split.push(stamps[30:], values[30:])])
    for q in (whole.finish(), split.finish()):
        assert (q.duplicate_stamps, q.backward_stamps, len(q.gaps), q.dropped) == (1, 1, 1, 1)
        assert q.gaps[0].duration_s == pytest.approx(0.05)
        assert q.resampled == 52 - 4                       # every grid point but the 4 inside the gap
        assert q.usable == stamps.size - 2
    np.testing.assert_array_equal(mask_whole, mask_split)
