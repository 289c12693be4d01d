"""Synthesise lab-beam IMU bags from the twin and compare them back: alignment, filtering, resampling,
gravity conventions, PSD peaks, storage parity and the command line (real rosbag2 bags throughout)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from vbi_twin import bags
from vbi_twin.analysis.compare import CompareOptions, compare_bag
from vbi_twin.analysis.synth import SynthOptions, stamps_ns, synth_bag
from vbi_twin.analysis.twin import load_built, twin_signals

ROOT = Path(__file__).resolve().parent.parent
LAB = ROOT / 'config' / 'lab_beam.yaml'
SAMPLE_BAG = ROOT / 'data' / 'lab_beam_synthetic_128hz'


@pytest.fixture(scope='module')
def twin():
    return twin_signals(LAB)


def _metrics(result):
    return {name: s.to_json() for name, s in result.sensors.items()}


@pytest.mark.slow
def test_twin_against_itself_correlates_with_zero_lag(tmp_path, twin):
    synth_bag(twin, tmp_path / 'bag', SynthOptions(rate_hz=128.0))
    result = compare_bag(tmp_path / 'bag', twin)
    assert result.synthetic
    assert result.alignment['method'] == 'vehicle_position'
    assert set(result.sensors) == {'midspan', 'quarter_span'}
    for s in result.sensors.values():
        assert s.correlation > 0.99999
        assert abs(s.lag_s) < 1e-6
        assert s.nrmse < 1e-3
        assert s.peak_ratio == pytest.approx(1.0, abs=1e-3)
        assert s.samples == pytest.approx(twin.duration * 128.0, abs=2)
    assert result.vehicle is not None and result.vehicle.correlation > 0.99999


@pytest.mark.slow
def test_known_delay_is_recovered_from_position_by_event_and_by_cross_correlation(tmp_path, twin):
    delay = 1.37                                       # s; not a whole number of 128 Hz samples
    synth_bag(twin, tmp_path / 'pos', SynthOptions(rate_hz=128.0, noise_std=5e-4, seed=3, delay_s=delay))
    synth_bag(twin, tmp_path / 'xc', SynthOptions(rate_hz=128.0, noise_std=5e-4, seed=3, delay_s=delay,
                                                  include_vehicle=False))
    by_position = compare_bag(tmp_path / 'pos', twin)
    assert by_position.alignment['method'] == 'vehicle_position'
    injected = delay
    assert by_position.alignment['lag_s'] == pytest.approx(injected, abs=1e-6)
    by_event = compare_bag(tmp_path / 'xc', twin)            # no vehicle/position: the first vehicle event
    assert by_event.alignment['method'] == 'event'
    for s in by_event.sensors.values():
        assert s.lag_method == 'event'
        assert s.lag_s == pytest.approx(injected, abs=0.05 / 128)   # 1/20 of a sample
    by_xcorr = compare_bag(tmp_path / 'xc', twin, CompareOptions(align='xcorr'))
    assert by_xcorr.alignment['method'] == 'cross_correlation'
    for s in by_xcorr.sensors.values():
        assert s.lag_method == 'cross_correlation'
        assert s.lag_s == pytest.approx(injected, abs=0.25 / 128)   # a quarter sample
        assert s.correlation > 0.99


@pytest.mark.slow
def test_noise_rms_error_matches_the_filtered_noise_level(tmp_path, twin):
    """White noise σ through the 32 Hz low-pass at 128 Hz keeps σ·sqrt(B_noise / 64 Hz), B_noise = 32.8 Hz
    for a 4th-order Butterworth (noise bandwidth = f_c·(π/2n)/sin(π/2n))."""
    sigma = 2e-3
    synth_bag(twin, tmp_path / 'bag', SynthOptions(rate_hz=128.0, noise_std=sigma, seed=11, delay_s=2.0))
    result = compare_bag(tmp_path / 'bag', twin)
    n_order = 4
    bandwidth = 32.0 * (np.pi / (2 * n_order)) / np.sin(np.pi / (2 * n_order))
    expected = sigma * np.sqrt(bandwidth / 64.0)
    for s in result.sensors.values():
        assert s.rms_error == pytest.approx(expected, rel=0.1)      # ≈ 600 samples: ~3 % sampling error


@pytest.mark.slow
@pytest.mark.parametrize('rate', [200.0, 1000.0])
def test_bag_rate_different_from_twin_rate(tmp_path, twin, rate):
    assert abs(twin.fs - rate) > 100                  # the twin's own dt is ≈ 1/1549 s
    synth_bag(twin, tmp_path / 'bag', SynthOptions(rate_hz=rate))
    result = compare_bag(tmp_path / 'bag', twin)
    for s in result.sensors.values():
        assert s.rate_hz == rate
        assert s.correlation > 0.9999


@pytest.mark.slow
def test_sqlite3_and_mcap_give_identical_comparisons(tmp_path, twin):
    opts = SynthOptions(rate_hz=128.0, noise_std=1e-3, seed=7, delay_s=0.5)
    synth_bag(twin, tmp_path / 'a', opts)
    synth_bag(twin, tmp_path / 'b', SynthOptions(**{**opts.__dict__, 'storage': 'sqlite3'}))
    ra, rb = compare_bag(tmp_path / 'a', twin), compare_bag(tmp_path / 'b', twin)
    assert (ra.storage, rb.storage) == ('mcap', 'sqlite3')
    ja, jb = ra.to_json(), rb.to_json()
    for key in ('bag', 'storage'):
        ja.pop(key)
        jb.pop(key)
    assert json.dumps(ja, sort_keys=True) == json.dumps(jb, sort_keys=True)


def _custom_imu_bag(path, twin, z_of, rate=128.0, delay_s=1.0):
    """A bag whose bridge IMUs read z_of(a) (a = twin deck acceleration at the bag rate, up)."""
    from vbi_twin.signals.dsp import resample_uniform
    with bags.BagRecorder(path, 'mcap') as rec:
        for name, values in twin.sensors.items():
            a = np.concatenate([np.zeros(int(delay_s * rate)), resample_uniform(values, twin.fs, rate)])
            acc = np.zeros((a.size, 3))
            acc[:, 2] = z_of(a)
            stamps = stamps_ns(a.size, rate)
            rec.write_many(bags.imu_topic(name), bags.IMU_TYPE, stamps, bags.encode_imu_batch(stamps, acc, name))


@pytest.mark.parametrize(('label', 'z_of', 'convention'), [
    ('rep145', lambda a: a + 9.80665 + 0.03, 'REP 145'),          # +g at rest, with a 0.03 m/s² bias
    ('z_down', lambda a: -(a + 9.80665), 'z down'),                # IMU mounted upside down
    ('no_gravity', lambda a: a, 'gravity already removed'),
])
def test_gravity_and_sign_conventions(tmp_path, twin, label, z_of, convention):
    _custom_imu_bag(tmp_path / label, twin, z_of)
    result = compare_bag(tmp_path / label, twin)
    for s in result.sensors.values():
        assert convention in s.gravity_convention
        assert s.correlation > 0.9999                 # sign right: +1, not -1
        assert s.lag_s == pytest.approx(1.0, abs=0.25 / 128)
        assert s.nrmse < 0.02                         # bias and g removed
    if label == 'rep145':
        assert result.sensors['midspan'].bias == pytest.approx(0.03, abs=1e-3)


def _imu_bag_3axis(path, twin, acc_of, rate=128.0, delay_s=1.0, names=None):
    """A bag whose bridge IMUs read acc_of(a, in_crossing) (n, 3) (a = twin deck acceleration, up)."""
    from vbi_twin.signals.dsp import resample_uniform
    with bags.BagRecorder(path, 'mcap') as rec:
        for name in names or sorted(twin.sensors):
            values = twin.sensors[name]
            body = resample_uniform(values, twin.fs, rate)
            a = np.concatenate([np.zeros(int(round(delay_s * rate))), body])
            crossing = np.arange(a.size) >= int(round(delay_s * rate))
            stamps = stamps_ns(a.size, rate)
            rec.write_many(bags.imu_topic(name), bags.IMU_TYPE, stamps,
                           bags.encode_imu_batch(stamps, acc_of(a, crossing), name))


def test_z_axis_horizontal_is_not_taken_for_gravity_removed(tmp_path, twin):
    """z reads 0 at rest but |a| = g (gravity on x): the z axis is not vertical, an error that says so
    (reading z alone, this looked like a driver that removed gravity)."""
    g = twin.gravity
    _imu_bag_3axis(tmp_path / 'bag', twin, lambda a, _: np.column_stack([a + g, np.zeros_like(a), 1e-4 * a]))
    with pytest.raises(bags.BagError, match='z axis is not vertical') as err:
        compare_bag(tmp_path / 'bag', twin)
    assert '|a| = 9.807' in str(err.value)


def test_gravity_removed_is_recognised_from_the_magnitude(tmp_path, twin):
    _imu_bag_3axis(tmp_path / 'bag', twin, lambda a, _: np.column_stack([np.zeros_like(a), np.zeros_like(a), a]))
    result = compare_bag(tmp_path / 'bag', twin)
    for s in result.sensors.values():
        assert 'gravity already removed' in s.gravity_convention
        assert s.correlation > 0.9999 and s.nrmse < 0.02


def test_tilted_z_axis_is_a_warning_naming_the_angle(tmp_path, twin):
    g, tilt = twin.gravity, np.radians(10.0)
    _imu_bag_3axis(tmp_path / 'bag', twin,
                   lambda a, _: np.column_stack([(a + g) * np.sin(tilt), np.zeros_like(a), (a + g) * np.cos(tilt)]))
    result = compare_bag(tmp_path / 'bag', twin)
    assert any('tilted 10.0°' in w for w in result.warnings)
    mid = result.sensors['midspan']
    assert 'REP 145' in mid.gravity_convention and mid.correlation > 0.9999
    assert mid.peak_ratio == pytest.approx(np.cos(tilt), rel=2e-3)       # z reads a·cos(tilt)


@pytest.mark.slow
def test_rest_period_level_is_removed_not_a_bias_fitted_to_the_twin(tmp_path, twin):
    """The bag reads g exactly at rest, then twin + 0.01 m/s² during the crossing (a real discrepancy).
    Removing the rest-period level keeps it in rms_error; a bias fitted against the twin would absorb it."""
    g, offset = twin.gravity, 0.01
    zeros = np.zeros
    _imu_bag_3axis(tmp_path / 'bag', twin,
                   lambda a, c: np.column_stack([zeros(a.size), zeros(a.size), a + g + offset * c]))
    result = compare_bag(tmp_path / 'bag', twin)
    for s in result.sensors.values():
        assert s.bias_method == 'rest_period'
        assert abs(s.bias) < 1e-9
        assert s.rms_error == pytest.approx(offset, rel=0.05)
    # no rest period (the crossing starts with the bag): the bias is fitted, and a warning says so
    _imu_bag_3axis(tmp_path / 'no_rest', twin,
                   lambda a, c: np.column_stack([zeros(a.size), zeros(a.size), a + g + offset * c]), delay_s=0.0)
    fitted = compare_bag(tmp_path / 'no_rest', twin, CompareOptions(align='none'))
    for s in fitted.sensors.values():
        assert s.bias_method == 'fitted_to_twin'
        assert s.bias == pytest.approx(offset, rel=1e-3)
        assert s.rms_error < 0.1 * offset
    assert any('no rest period' in w for w in fitted.warnings)


@pytest.mark.slow
def test_missing_sensor_topic_is_an_error_unless_sensors_are_restricted(tmp_path, twin, capsys):
    _imu_bag_3axis(tmp_path / 'bag', twin,
                   lambda a, _: np.column_stack([np.zeros_like(a), np.zeros_like(a), a + twin.gravity]),
                   names=['midspan'])
    with pytest.raises(bags.BagError) as err:
        compare_bag(tmp_path / 'bag', twin)
    text = str(err.value)
    assert "'quarter_span'" in text and '/bridge/imu/quarter_span' in text
    assert 'the bag has: /bridge/imu/midspan' in text and '--sensor' in text
    only = compare_bag(tmp_path / 'bag', twin, CompareOptions(sensors=('midspan',)))
    assert set(only.sensors) == {'midspan'} and only.sensors['midspan'].correlation > 0.9999
    assert _main(['bag', 'compare', str(tmp_path / 'bag'), '--scenario', str(LAB)]) == 2
    assert '/bridge/imu/midspan' in capsys.readouterr().err
    assert _main(['bag', 'compare', str(tmp_path / 'bag'), '--scenario', str(LAB), '--sensor', 'midspan']) == 0
    assert _main(['bag', 'compare', str(tmp_path / 'bag'), '--scenario', str(LAB), '--sensor', 'quarter_span']) == 2
    assert 'the bag has: /bridge/imu/midspan' in capsys.readouterr().err


def test_gravity_level_that_is_not_g_is_a_clear_error(tmp_path, twin):
    _custom_imu_bag(tmp_path / 'tilted', twin, lambda a: a + 5.0)
    with pytest.raises(bags.BagError, match='neither \\+g, -g nor 0'):
        compare_bag(tmp_path / 'tilted', twin)
    forced = compare_bag(tmp_path / 'tilted', twin, CompareOptions(gravity='none'))
    assert forced.sensors['midspan'].correlation > 0.9999     # Pearson ignores the offset
    assert forced.sensors['midspan'].rms_error == pytest.approx(5.0, rel=1e-3)


SMOOTH = ['road={type: smooth}']
ROUGH = ['road={type: iso8608, class: A, seed: 1, n_min: 0.5, n_max: 40.0}']


def _assert_no_side_lobe_peaks(s):
    """Reported peaks are at least main lobe + first side lobe (3 bins of the Welch segment) apart; the
    segment is at most the compared window (samples + 1), so 3·fs/(samples + 1) is a lower bound."""
    for peaks in (s.dominant_frequencies_hz, s.twin_dominant_frequencies_hz):
        gaps = np.diff(sorted(peaks))
        assert np.all(gaps >= 3 * s.rate_hz / (s.samples + 1)), (s.name, peaks)


@pytest.mark.slow
@pytest.mark.parametrize('road', ['smooth', 'rough'])
def test_psd_peaks_find_the_beam_fundamental_and_vehicle_frequency(tmp_path, road):
    """Paper Fig. 10: the beam fundamental (4.58 Hz unloaded, lower with the vehicle on the deck) and the
    vehicle frequency (8.65 Hz on rigid ground) appear in the PSDs, and no window side lobe does.

    On a smooth road the deck barely feels the vehicle mode (its PSD there is ~1e-4 of the fundamental's,
    below the 1 % threshold), so the midspan peaks are the symmetric bending modes only; a rough road
    (ISO class A at lab scale) brings the vehicle mode into the midspan PSD."""
    overrides = SMOOTH if road == 'smooth' else ROUGH
    twin = twin_signals(LAB, overrides=overrides)
    synth_bag(twin, tmp_path / 'bag', SynthOptions(rate_hz=128.0, noise_std=2e-4, seed=2))
    result = compare_bag(tmp_path / 'bag', twin)
    built = load_built(LAB, overrides=overrides)
    bending = [f for f, k in zip(built.all_modes.frequencies_hz, built.all_modes.kind, strict=True)
               if k == 'bending']
    f1 = float(bending[0])
    f_vehicle = float(built.traffic.vehicles[0].frequencies_hz()[0])
    assert f_vehicle == pytest.approx(8.65, abs=0.1)
    mid = result.sensors['midspan']
    for s in [*result.sensors.values(), result.vehicle]:
        _assert_no_side_lobe_peaks(s)
    assert mid.dominant_frequencies_hz[0] == pytest.approx(mid.twin_dominant_frequencies_hz[0], abs=0.05)
    vehicle_peaks = result.vehicle.dominant_frequencies_hz
    assert any(abs(f - f_vehicle) < 0.05 * f_vehicle for f in vehicle_peaks)
    if road == 'smooth':
        assert mid.dominant_frequencies_hz[0] == pytest.approx(f1, rel=0.06)     # loaded: 4.42 Hz
        symmetric = (bending[0], bending[2])                                    # midspan: modes 1 and 3
        for f in mid.dominant_frequencies_hz:                                   # nothing else, no side lobe
            assert min(abs(f - b) / b for b in symmetric) < 0.06, mid.dominant_frequencies_hz
        assert any(abs(f - f1) < 0.06 * f1 for f in vehicle_peaks)
    else:
        assert any(abs(f - f_vehicle) < 0.05 * f_vehicle for f in mid.dominant_frequencies_hz)
        assert any(abs(f - f_vehicle) < 0.05 * f_vehicle for f in mid.twin_dominant_frequencies_hz)


def test_bag_without_imu_topics_lists_what_it_has(tmp_path, twin):
    with bags.BagRecorder(tmp_path / 'bag', 'sqlite3') as rec:
        rec.write('vehicle/position', bags.POINT_STAMPED_TYPE, 0, bags.encode_point_stamped(0, 0.0))
        rec.write('camera/info', 'std_msgs/msg/String', 0, bags.encode_string('x'))
    with pytest.raises(bags.BagError) as err:
        compare_bag(tmp_path / 'bag', twin)
    assert '/bridge/imu/midspan' in str(err.value)
    assert '/camera/info' in str(err.value) and '/vehicle/position' in str(err.value)


@pytest.mark.slow
def test_truncated_bag_is_compared_on_its_readable_part_when_allowed(tmp_path, twin):
    synth_bag(twin, tmp_path / 'bag', SynthOptions(rate_hz=1000.0, noise_std=1e-4, seed=4))
    storage_file = tmp_path / 'bag' / 'bag.mcap'
    os.truncate(storage_file, int(storage_file.stat().st_size * 0.7))
    with pytest.raises(bags.BagCorruptError):
        compare_bag(tmp_path / 'bag', twin)
    result = compare_bag(tmp_path / 'bag', twin, CompareOptions(allow_partial=True))
    assert result.partial and any('truncated' in w or 'cut short' in w for w in result.warnings)
    for s in result.sensors.values():
        assert 0 < s.samples < twin.duration * 1000
        assert s.correlation > 0.999


@pytest.mark.slow
def test_full_window_covers_the_whole_bag(tmp_path, twin):
    synth_bag(twin, tmp_path / 'bag', SynthOptions(rate_hz=128.0, delay_s=3.0))
    result = compare_bag(tmp_path / 'bag', twin, CompareOptions(window='full'))
    n_bag = bags.bag_info(tmp_path / 'bag').topics['/bridge/imu/midspan'].count
    assert result.sensors['midspan'].samples == n_bag
    assert result.sensors['midspan'].correlation > 0.9999       # the twin is 0 at rest, like the bag


@pytest.mark.slow
def test_shipped_sample_bag(twin):
    """data/lab_beam_synthetic_128hz: small, labelled SYNTHETIC, 128 Hz IMUs at 1/4 and 1/2 span."""
    size = sum(p.stat().st_size for p in SAMPLE_BAG.iterdir())
    assert size < 2 * 2**20
    info = bags.bag_info(SAMPLE_BAG)
    assert info.synthetic and info.custom_data[bags.SYNTHETIC_KEY] == 'true'
    assert {'/bridge/imu/quarter_span', '/bridge/imu/midspan', '/vehicle/position', '/vehicle/imu',
            '/synthetic'} <= set(info.topics)
    (label,) = list(bags.iter_raw(SAMPLE_BAG, ['synthetic']))
    assert bags.decode_string(label.data).startswith('SYNTHETIC')
    first = next(bags.iter_raw(SAMPLE_BAG, ['bridge/imu/midspan']))
    assert bags.TYPESTORE.deserialize_cdr(first.data, bags.IMU_TYPE).header.frame_id.endswith('_synthetic')
    block = bags.read_imu(SAMPLE_BAG, 'bridge/imu/midspan')
    assert np.all(np.diff(block.stamp_ns) == 7_812_500)            # 128 Hz, integer ns
    assert np.median(block.linear_acceleration[:128, 2]) == pytest.approx(9.80665, abs=5e-3)   # REP 145
    assert twin.sensor_positions['quarter_span'][0] == pytest.approx(2.16 / 4)
    result = compare_bag(SAMPLE_BAG, twin)
    assert result.alignment['lag_s'] == pytest.approx(1.0, abs=1e-6)
    assert all(s.correlation > 0.98 for s in result.sensors.values())


# ------------------------------------------------------------------------------------------------
# command line (the handlers registered into vbi-twin)

def _main(argv):
    from vbi_twin.cli import main
    return main(argv)


@pytest.mark.slow
def test_cli_synth_and_compare_json(tmp_path, capsys):
    out = tmp_path / 'bag'
    assert _main(['bag', 'synth', str(LAB), '--out', str(out), '--storage', 'sqlite3', '--rate', '128',
                  '--noise', '0.001', '--seed', '5', '--delay', '0.5', '--json']) == 0
    synth = json.loads(capsys.readouterr().out)
    assert synth['synthetic'] and synth['storage'] == 'sqlite3'
    png = tmp_path / 'cmp.png'
    assert _main(['bag', 'compare', str(out), '--scenario', str(LAB), '--json', '--plot', str(png)]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)                 # exactly one JSON object on stdout
    assert captured.out.count('\n') == 1
    for name in ('midspan', 'quarter_span'):
        entry = data['sensors'][name]
        for key in ('correlation', 'rms_error', 'nrmse', 'peak_ratio', 'lag_s', 'dominant_frequencies_hz',
                    'twin_dominant_frequencies_hz'):
            assert key in entry
        assert entry['lag_s'] == pytest.approx(0.5, abs=1e-6)
    assert png.stat().st_size > 10_000
    assert _main(['bag', 'synth', str(LAB), '--out', str(out)]) == 2          # exists, no --overwrite


@pytest.mark.slow
def test_cli_bad_input_exit_codes(tmp_path, capsys):
    assert _main(['bag', 'compare', str(tmp_path / 'missing'), '--scenario', str(LAB), '--json']) == 2
    captured = capsys.readouterr()
    assert captured.out == '' and 'does not exist' in captured.err
    assert _main(['bag', 'compare', str(SAMPLE_BAG), '--scenario', str(LAB), '--lowpass', '70']) == 2
    assert 'lowpass: 70 Hz' in capsys.readouterr().err
    damaged = tmp_path / 'damaged'
    damaged.mkdir()
    data = (SAMPLE_BAG / 'lab_beam_synthetic_128hz.mcap').read_bytes()
    (damaged / 'damaged.mcap').write_bytes(data[:len(data) // 2])
    assert _main(['bag', 'compare', str(damaged), '--scenario', str(LAB)]) == 2
    assert '--allow-partial' in capsys.readouterr().err
    assert _main(['bag', 'compare', str(damaged), '--scenario', str(LAB), '--allow-partial', '--json']) == 0
    assert json.loads(capsys.readouterr().out)['partial'] is True
    assert _main(['bag', 'info', str(SAMPLE_BAG), '--json']) == 0
    assert json.loads(capsys.readouterr().out)['synthetic'] is True


@pytest.mark.slow
def test_header_stamps_on_another_clock_than_log_time(tmp_path, twin):
    """A recorded bag: log times in epoch ns with 5 ms latency, header stamps from the IMU's own clock,
    another topic 3 s before the IMUs start. The comparison uses header stamps throughout."""
    from vbi_twin.signals.dsp import UniformSignal, antialias
    rate, delay, epoch = 128.0, 0.75, 1_700_000_000 * 10**9
    n = int((twin.duration + delay) * rate) + 1
    with bags.BagRecorder(tmp_path / 'bag', 'sqlite3') as rec:
        rec.write('camera/status', 'std_msgs/msg/String', epoch - 3 * 10**9, bags.encode_string('on'))
        for name, values in twin.sensors.items():
            a = UniformSignal(antialias(values, twin.fs, rate), twin.fs)(np.arange(n) / rate - delay)
            acc = np.zeros((n, 3))
            acc[:, 2] = a + twin.gravity
            header = stamps_ns(n, rate, start_ns=42 * 10**9)          # device clock
            rec.write_many(bags.imu_topic(name), bags.IMU_TYPE, header + (epoch - 42 * 10**9) + 5_000_000,
                           bags.encode_imu_batch(header, acc, name))
    result = compare_bag(tmp_path / 'bag', twin)
    for s in result.sensors.values():
        assert s.lag_s == pytest.approx(delay, abs=0.25 / rate)
        assert s.correlation > 0.9999
        assert s.samples == pytest.approx(twin.duration * rate, abs=2)


def test_shipped_sample_bag_is_reproduced_by_its_documented_command(tmp_path, twin):
    """If this fails after a change to config/lab_beam.yaml or the engine, regenerate the bag with
    vbi_twin.cli.bags.SAMPLE_BAG_COMMAND (docs/bags.md)."""
    from vbi_twin.cli.bags import SAMPLE_BAG_COMMAND
    assert '--rate 128 --noise 0.001 --seed 1 --delay 1 --storage mcap' in SAMPLE_BAG_COMMAND
    synth_bag(twin, tmp_path / 'again', SynthOptions(rate_hz=128.0, noise_std=0.001, seed=1, delay_s=1.0))
    for topic in ('bridge/imu/midspan', 'bridge/imu/quarter_span', 'vehicle/imu'):
        shipped, again = bags.read_imu(SAMPLE_BAG, topic), bags.read_imu(tmp_path / 'again', topic)
        np.testing.assert_array_equal(shipped.stamp_ns, again.stamp_ns)
        np.testing.assert_allclose(shipped.linear_acceleration, again.linear_acceleration, rtol=0, atol=1e-6,
                                   err_msg=f'{topic}: stale sample bag; regenerate: {SAMPLE_BAG_COMMAND}')


@pytest.mark.slow
def test_demo_helper_writes_plot_and_json(tmp_path):
    from vbi_twin.cli.bags import demo, sample_bag_path
    assert sample_bag_path() == SAMPLE_BAG
    data = demo(tmp_path, LAB)
    files = data.pop('files')
    assert files == [str(tmp_path / 'bag_compare.png'), str(tmp_path / 'bag_compare.json')]
    assert json.loads((tmp_path / 'bag_compare.json').read_text()) == data
    assert (tmp_path / 'bag_compare.png').stat().st_size > 10_000
    assert data['sensors']['midspan']['lag_s'] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_cli_bag_damaged_in_the_middle(tmp_path, twin, capsys, storage):
    """2000 bytes overwritten at 1/3 of the storage file (inside the data; the mcap summary is intact):
    bag info says it is damaged, compare fails with a clear error, --allow-partial compares the part
    before the damage."""
    bag = tmp_path / 'bag'
    synth_bag(twin, bag, SynthOptions(rate_hz=1000.0, noise_std=1e-4, seed=4, delay_s=0.5, storage=storage))
    storage_file = next(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))
    data = bytearray(storage_file.read_bytes())
    at = len(data) // 3
    data[at:at + 2000] = np.random.default_rng(9).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    storage_file.write_bytes(bytes(data))

    assert _main(['bag', 'info', str(bag), '--json']) == 0
    info = json.loads(capsys.readouterr().out)
    assert info['damaged'] is True and info['verified'] is False and info['warnings']
    assert _main(['bag', 'compare', str(bag), '--scenario', str(LAB)]) == 2
    err = capsys.readouterr().err
    assert 'corrupted' in err and '--allow-partial' in err
    assert 'ssize_t' not in err and 'numpy' not in err
    if storage == 'mcap':
        assert 'byte offset' in err
    assert _main(['bag', 'compare', str(bag), '--scenario', str(LAB), '--allow-partial', '--json']) == 0
    result = json.loads(capsys.readouterr().out)
    assert result['partial'] is True
    for entry in result['sensors'].values():
        assert entry['samples'] > 500                     # the readable part is compared
        assert entry['correlation'] > 0.99
