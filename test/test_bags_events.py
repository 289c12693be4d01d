"""Vehicle events in field-like records: synthetic records (several vehicles, ambient vibration, wall-clock
stamps, no vehicle/position), the streaming detector, and the identification of each crossing by fitting the
twin, against the truth the records were made with (real rosbag2 files, mcap and sqlite3)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.analysis.events import BagStreams, EventDetector, detect_events, find_events
from vbi_twin.analysis.identify import CrossingModel
from vbi_twin.analysis.synth import (
    SynthOptions,
    VehicleEvent,
    ambient_record,
    record_settings,
    synth_record,
    vehicle_mass_kg,
    vehicle_record,
)
from vbi_twin.analysis.twin import load_built
from vbi_twin.bags import bag_info, bridge_imu_sensors, read_imu
from vbi_twin.bags.topics import VEHICLE_POSITION_TOPIC
from vbi_twin.errors import FieldError
from vbi_twin.signals.dsp import dominant_frequencies, welch_psd

pytestmark = pytest.mark.slow      # module fixtures that simulate or write bags for seconds

ROOT = Path(__file__).resolve().parent.parent
SS25 = ROOT / 'config' / 'ss25_sprung_mass.yaml'
LAB = ROOT / 'config' / 'lab_beam.yaml'
EPOCH = 1_765_800_000_123_456_789          # a wall-clock epoch (ns), not a multiple of the sample period
NOISE, AMBIENT = 2e-3, 5e-3                 # m/s²: sensor noise, ambient RMS at midspan
TRUTH = [VehicleEvent(4.0, 20.0, 1.0), VehicleEvent(22.5, 31.0, 1.45), VehicleEvent(41.0, 26.0, 0.7)]


def _main(argv):
    from vbi_twin.cli import main
    return main(argv)


@pytest.fixture(scope='module')
def built():
    return load_built(SS25)


@pytest.fixture(scope='module')
def record_bags(tmp_path_factory, built):
    """The same three-vehicle record in both storages (module-scoped: the fits are shared)."""
    root = tmp_path_factory.mktemp('records')
    bags = {}
    for storage in ('mcap', 'sqlite3'):
        bags[storage] = root / storage
        synth_record(built, TRUTH, bags[storage], SynthOptions(noise_std=NOISE, ambient_rms=AMBIENT, seed=5,
                                                               include_position=False, epoch_ns=EPOCH,
                                                               storage=storage), duration_s=52.0)
    return bags


@pytest.fixture(scope='module')
def found(record_bags, built):
    return find_events(record_bags['mcap'], built, model='twin')


# ------------------------------------------------------------------------------------------ records
def test_one_vehicle_in_a_record_is_the_engine_crossing_then_its_free_vibration(built):
    """Entering at a whole step k0·dt, the record equals `simulate` of the scenario (deck at rest) step for
    step, and after the vehicle has left it equals the same crossing simulated on, in free vibration."""
    from vbi_twin.scenario import run
    k0 = 1500
    record = vehicle_record(built, [VehicleEvent(k0 * built.dt, 25.0)], duration_s=6.0)
    longer = load_built(SS25, overrides=['simulation.duration=4.5'])
    result = run(longer).result
    names = sorted(built.sensors)
    pos = np.array([built.sensors[n] for n in names])
    expected = result.acceleration(pos[:, 0], pos[:, 1])
    got = record[k0:k0 + expected.shape[0]]
    assert np.max(np.abs(record[:k0])) == 0.0                         # rest before the entry
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    assert np.abs(expected[-1000:]).max() > 0.05 * np.abs(expected).max()   # the tail really rings


def test_moving_forces_superpose_and_a_sprung_mass_meets_the_ringing_deck(built):
    """Moving forces do not couple: a record of two is the sum of the records of each (linearity). A sprung
    mass entering a deck that still rings from the first vehicle is simulated from that deck state: its mass
    detunes the ringing deck while on it (phase shift ≈ 2π·f1·T·Δf/f, Δf/f ≈ m_v·φ²/(2·M_modal)), so the
    record departs from the plain superposition, more for a heavier vehicle."""
    first = VehicleEvent(0.5, 25.0)
    force = load_built(SS25, overrides=['vehicles=[{type: moving_force, loads: [196133.0], speed: 25.0}]'])
    second = VehicleEvent(2.2, 22.0, 1.3)
    both = vehicle_record(force, [first, second], 6.0)
    apart = vehicle_record(force, [first], 6.0) + vehicle_record(force, [second], 6.0)
    np.testing.assert_allclose(both, apart, rtol=0, atol=1e-12 * np.abs(both).max())
    alone = vehicle_record(built, [first], 6.0)
    ring = np.abs(alone[int(2.2 / built.dt):]).max()
    departures = []
    for scale in (0.05, 0.2, 1.3):
        second = VehicleEvent(2.2, 22.0, scale)
        both = vehicle_record(built, [first, second], 6.0)
        departures.append(np.abs(both - alone - vehicle_record(built, [second], 6.0)).max() / ring)
    assert 0.02 < departures[0] < departures[1] < departures[2]
    # 1 t on a 60 t modal mass, φ² ≈ 1/2 on average, 1.1 s at 4 Hz: ≈ 0.1 rad, a departure of about 10 %
    assert departures[0] == pytest.approx(2 * np.pi * 4.0 * (25 / 22) * 1000 * 0.5 / (2 * 60000), rel=0.5)


def test_record_bag_has_wall_clock_stamps_no_position_and_its_truth(record_bags, built):
    for storage, bag in record_bags.items():
        info = bag_info(bag)
        assert info.synthetic and info.storage == storage
        assert not any(t.endswith(VEHICLE_POSITION_TOPIC) for t in info.topics)
        assert set(bridge_imu_sensors(info.topics)) == {'midspan', 'quarter_span'}
        imu = read_imu(bag, 'bridge/imu/midspan')
        assert imu.stamp_ns[0] == EPOCH
        assert set(np.diff(imu.stamp_ns)) <= {7_812_500}          # 128 Hz exactly
        assert imu.linear_acceleration[:, 2].mean() == pytest.approx(built.gravity, abs=0.01)   # REP 145
        settings = record_settings(bag)
        assert [(e['t_enter_s'], e['speed_m_s'], e['mass_scale']) for e in settings['events']] == [
            (e.t_enter_s, e.speed_m_s, e.mass_scale) for e in TRUTH]
        assert settings['events'][1]['mass_kg'] == pytest.approx(1.45 * 20000.0)


def test_ambient_vibration_has_the_asked_rms_and_the_bridge_frequencies(built):
    """The ambient part alone: RMS at the reference point (midspan) as asked, stationary from the start,
    and its spectrum peaks at the bridge's modes (4.0 Hz at midspan; the antisymmetric 16 Hz mode shows at
    quarter span, where it is not a node)."""
    rate = 128.0
    acc = ambient_record(built, int(600 * rate), rate, AMBIENT, np.random.default_rng(3))
    names = sorted(built.sensors)
    mid, quarter = acc[:, names.index('midspan')], acc[:, names.index('quarter_span')]
    assert np.sqrt(np.mean(mid**2)) == pytest.approx(AMBIENT, rel=1e-12)
    halves = [np.sqrt(np.mean(part**2)) for part in np.array_split(mid, 2)]
    assert halves[0] == pytest.approx(halves[1], rel=0.2)
    f1, f2 = built.bridge.frequencies_hz[:2]
    freqs, psd = welch_psd(mid, rate, segment_s=16.0)
    assert dominant_frequencies(freqs, psd, 0.5, 30.0, 1)[0] == pytest.approx(f1, abs=0.07)
    freqs, psd = welch_psd(quarter, rate, segment_s=16.0)
    assert any(abs(f - f2) < 0.1 for f in dominant_frequencies(freqs, psd, 0.5, 30.0, 3))


def test_record_input_errors_name_the_field(tmp_path, built):
    with pytest.raises(FieldError, match=r'events\[1\]\.t_enter_s: .*before the previous vehicle has left'):
        synth_record(built, [VehicleEvent(1.0, 25.0), VehicleEvent(1.5, 25.0)], tmp_path / 'a', SynthOptions(), 10.0)
    with pytest.raises(FieldError, match=r'events\[0\]\.t_enter_s: .*after the record ends'):
        synth_record(built, [VehicleEvent(9.5, 25.0)], tmp_path / 'b', SynthOptions(), 10.0)
    with pytest.raises(FieldError, match=r'event\[0\]\.speed_m_s'):
        VehicleEvent.parse('3,-2', 25.0)
    with pytest.raises(FieldError, match='ambient_rms: needs damped modes'):
        synth_record(load_built(LAB), [], tmp_path / 'c', SynthOptions(ambient_rms=1e-3), 5.0)
    assert not any(tmp_path.iterdir())                                   # nothing written half-way


# ------------------------------------------------------------------------------------------ detector
def test_detector_sample_by_sample_equals_block_by_block(record_bags, built):
    streams = BagStreams(record_bags['mcap'], sorted(built.sensors), built.gravity)
    blocks = detect_events(streams)
    live = EventDetector(streams.rate_hz, streams.sensors)
    one_by_one = []
    for t, values in streams.blocks(0.0, 40.0):
        for i in range(t.size):
            one_by_one.extend(live.push(float(t[i]), {name: float(v[i]) for name, v in values.items()}))
    one_by_one.extend(live.flush())
    assert len(blocks) == 3
    assert one_by_one[:2] == blocks[:2]


def test_detector_onsets_bracket_the_true_entries(record_bags, built):
    events = detect_events(BagStreams(record_bags['sqlite3'], sorted(built.sensors), built.gravity))
    assert len(events) == len(TRUTH)
    for event, truth in zip(events, TRUTH, strict=True):
        assert truth.t_enter_s - 0.13 <= event.t_start_s <= truth.t_enter_s + 0.5
        assert event.t_end_s > truth.t_enter_s + 25.0 / truth.speed_m_s      # rings beyond the crossing


def test_ambient_only_record_gives_no_event_and_a_small_truck_does(tmp_path, built):
    """Five minutes of ambient vibration and noise: no event. The same record with one light vehicle (0.5 ×
    the scenario's 20 t at 15 m/s) gives exactly that one."""
    opts = SynthOptions(noise_std=NOISE, ambient_rms=AMBIENT, seed=9, include_position=False, epoch_ns=EPOCH)
    synth_record(built, [], tmp_path / 'ambient', opts, duration_s=300.0)
    streams = BagStreams(tmp_path / 'ambient', sorted(built.sensors), built.gravity)
    assert detect_events(streams) == []
    synth_record(built, [VehicleEvent(150.0, 15.0, 0.5)], tmp_path / 'one', opts, duration_s=300.0)
    events = detect_events(BagStreams(tmp_path / 'one', sorted(built.sensors), built.gravity))
    assert len(events) == 1 and 149.87 <= events[0].t_start_s <= 150.5


# ------------------------------------------------------------------------------------------ identification
def test_events_identified_against_the_truth(found, built):
    """Entry time, speed and mass of each vehicle within 4 standard deviations of the fit's own
    uncertainty (from the curvature of the misfit and the residual spectrum), and within 1/8 of a sample
    period, 0.1 % and 2 %; the fits reach the noise level (NRMSE ≤ 0.1 against ambient + noise of about
    5 % of the crossing response) and give the true crossing's DAF."""
    events = found
    assert len(events) == len(TRUTH)
    model = CrossingModel(built, sorted(built.sensors), 128.0, None, 1.0)
    for event, truth in zip(events, TRUTH, strict=True):
        mass = truth.mass_scale * 20000.0
        assert abs(event.t_enter_s - truth.t_enter_s) <= 4 * event.sigma_t_enter_s
        assert abs(event.speed_m_s - truth.speed_m_s) <= 4 * event.sigma_speed_m_s
        assert abs(event.mass_kg - mass) <= 4 * event.sigma_mass_kg
        assert abs(event.t_enter_s - truth.t_enter_s) < 1 / 128 / 8
        assert abs(event.speed_m_s - truth.speed_m_s) < 1e-3 * truth.speed_m_s
        assert abs(event.mass_kg - mass) < 0.02 * mass
        assert 0 < event.sigma_t_enter_s < 1e-3 and 0 < event.sigma_speed_m_s < 0.05 and 0 < event.sigma_mass_kg < 500
        assert min(event.correlation.values()) > 0.99 and max(event.nrmse.values()) < 0.1
        assert 0.5 < event.misfit_ratio < 2.0 and not event.overlap         # at the ambient level: one vehicle
        assert event.daf == pytest.approx(model.daf(truth.speed_m_s, truth.mass_scale), abs=2e-3)


@pytest.mark.timeout(240)
def test_lab_vehicle_on_a_rough_road_is_identified(tmp_path):
    """The shipped lab case (0.6944 kg vehicle at 0.5 m/s on a rough road, 128 Hz, 1 mm/s² noise, wall-clock
    stamps, no position): the road-driven vehicle mode (8.8 Hz) makes the misfit's minima 1/(f·T) ≈ 2.6e-2
    apart in relative speed, finer than the coarse grid; the fine scan still lands in the true one, so the
    twin fits to the noise level and gives the true crossing's DAF."""
    lab = load_built(LAB)
    truth = VehicleEvent(1.0, 0.5, 1.0)
    synth_record(lab, [truth], tmp_path / 'lab', SynthOptions(noise_std=1e-3, seed=3, include_position=False,
                                                               epoch_ns=EPOCH), duration_s=10.0)
    [event] = find_events(tmp_path / 'lab', lab, model='twin')
    mass = vehicle_mass_kg(lab.traffic.vehicles[0], lab.gravity)
    assert abs(event.t_enter_s - truth.t_enter_s) < 1 / 128 / 8
    assert abs(event.speed_m_s - truth.speed_m_s) < 1e-3 * truth.speed_m_s
    assert abs(event.mass_kg - mass) < 0.02 * mass
    assert min(event.correlation.values()) > 0.99 and max(event.nrmse.values()) < 0.05
    model = CrossingModel(lab, sorted(lab.sensors), 128.0, None, 1.0)
    assert event.daf == pytest.approx(model.daf(truth.speed_m_s, truth.mass_scale), abs=2e-3)


def test_both_storages_give_the_same_events_and_fit_windows(record_bags, built, found):
    """sqlite3 and mcap hold the same samples: the same detections and bit-identical fit windows, hence the
    same identified events (fitted once, on the mcap bag)."""
    streams = {k: BagStreams(bag, sorted(built.sensors), built.gravity) for k, bag in record_bags.items()}
    assert detect_events(streams['mcap']) == detect_events(streams['sqlite3']) == [e.detected for e in found]
    for event in found:
        window = (event.detected.t_start_s - 3.0, event.detected.t_end_s)
        (ta, va), (tb, vb) = streams['mcap'].window(*window), streams['sqlite3'].window(*window)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(va, vb)


# ------------------------------------------------------------------------------------------ command line
def test_cli_synth_record_then_events_json_csv_plot(tmp_path, capsys):
    bag = tmp_path / 'rec'
    before = time.time_ns()
    assert _main(['bag', 'synth', str(SS25), '--out', str(bag), '--event', '2,24', '--event', '16,30,1.5',
                  '--ambient-rms', str(AMBIENT), '--noise', str(NOISE), '--no-position', '--epoch', 'now',
                  '--tail', '6', '--storage', 'sqlite3', '--json']) == 0
    made = json.loads(capsys.readouterr().out)
    assert before <= made['epoch_ns'] <= time.time_ns()
    assert made['duration_s'] == pytest.approx(16 + 25 / 30 + 6, abs=1 / 128)
    assert [e['mass_kg'] for e in made['events']] == [20000.0, 30000.0]
    assert not any('position' in t for t in made['topics'])
    png, csv = tmp_path / 'events.png', tmp_path / 'events.csv'
    assert _main(['bag', 'events', str(bag), '--scenario', str(SS25), '--json', '--plot', str(png),
                  '--csv', str(csv), '--model', 'twin']) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out['events']) == 2
    first = out['events'][0]
    for key in ('t_enter_s', 'speed_m_s', 'mass_kg', 'sigma_t_enter_s', 'sigma_speed_m_s', 'sigma_mass_kg',
                'correlation', 'nrmse', 'daf', 'detected'):
        assert key in first
    assert set(first['correlation']) == set(first['nrmse']) == {'midspan', 'quarter_span'}
    assert first['t_enter_s'] == pytest.approx(2.0, abs=1e-3) and first['speed_m_s'] == pytest.approx(24, rel=1e-3)
    assert out['events'][1]['mass_kg'] == pytest.approx(30000.0, rel=0.02)
    rows = csv.read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith('event,t_enter_s,')
    assert png.stat().st_size > 20_000


def test_cli_events_bad_input_is_one_line_exit_2(tmp_path, capsys):
    assert _main(['bag', 'events', str(tmp_path / 'missing'), '--scenario', str(SS25)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith('error: ') and 'missing' in err[-1]
    bag = tmp_path / 'rec'
    assert _main(['bag', 'synth', str(SS25), '--out', str(bag), '--event', '1', '--tail', '2']) == 0
    assert _main(['bag', 'events', str(bag), '--scenario', str(SS25), '--sensor', 'nowhere']) == 2
    assert "error: sensors: 'nowhere' is not a scenario sensor" in capsys.readouterr().err
    assert _main(['bag', 'events', str(bag), '--scenario', str(SS25), '--set',
                  'sensors=[{name: three_quarter, x: 18.75}]']) == 2
    assert 'error: bag:/bridge/imu/three_quarter: not in the bag' in capsys.readouterr().err
    assert _main(['bag', 'synth', str(SS25), '--out', str(tmp_path / 'x'), '--event', '1,25', '--event', '1.2,25']) == 2
    assert 'error: events[1].t_enter_s:' in capsys.readouterr().err
    assert not (tmp_path / 'x').exists()


# ------------------------------------------------------------------------------------------ compare, replay
@pytest.fixture(scope='module')
def field_bags(tmp_path_factory):
    """A 25 m simply supported beam, 128 Hz REP-145 IMUs at midspan and quarter span, 0.5 s of rest, one
    sprung-mass crossing at 25 m/s, 10 s of free vibration, 2 mm/s² noise, no vehicle/position, wall-clock
    stamps; mcap and sqlite3."""
    from vbi_twin.analysis.synth import synth_bag
    from vbi_twin.analysis.twin import twin_signals
    root = tmp_path_factory.mktemp('field')
    signals = twin_signals(SS25, tail_s=10.0)
    for storage in ('mcap', 'sqlite3'):
        synth_bag(signals, root / storage, SynthOptions(noise_std=NOISE, seed=1, delay_s=0.5, include_position=False,
                                                         epoch_ns=EPOCH, storage=storage))
    return {storage: root / storage for storage in ('mcap', 'sqlite3')}


def _filtered_noise_rms(sigma: float, fs: float = 128.0, lowpass: float = 32.0) -> float:
    """RMS of white noise of std ``sigma`` after compare's causal low-pass: σ·sqrt(Σ h²)."""
    from scipy import signal as sps

    from vbi_twin.signals.dsp import design_band
    impulse = np.zeros(int(20 * fs))
    impulse[0] = 1.0
    return sigma * float(np.sqrt(np.sum(sps.sosfilt(design_band(fs, lowpass), impulse) ** 2)))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_compare_without_position_aligns_in_the_event_and_reaches_the_noise_level(field_bags, storage, capsys):
    """The matched model: the twin's t = 0 at 0.5 s within 1/20 of a sample (the free vibration anchors the
    phase, no slip by cycles), the misfit is the filtered sensor noise alone (rms_error = σ·sqrt(Σh²) within
    15 %) over the crossing, and over the whole record (`--window full`: the twin continues in free
    vibration) too."""
    noise = _filtered_noise_rms(NOISE)
    for window in ('twin', 'full'):
        assert _main(['bag', 'compare', str(field_bags[storage]), '--scenario', str(SS25), '--speed', '25',
                      '--window', window, '--json']) == 0
        out = json.loads(capsys.readouterr().out)
        assert out['alignment']['method'] == 'event' and out['speed_m_s'] == 25.0
        assert out['alignment']['lag_s'] == pytest.approx(0.5, abs=1 / 128 / 20)
        for name in ('midspan', 'quarter_span'):
            s = out['sensors'][name]
            assert s['lag_method'] == 'event' and s['bias_method'] == 'rest_period'
            assert s['rms_error'] == pytest.approx(noise, rel=0.15)
            assert s['correlation'] > 0.9998
        if window == 'full':
            assert out['sensors']['midspan']['samples'] == 1 + 128 * 11 + 64       # 0.5 + 1 + 10 s, all of it


def test_compare_speed_auto_identifies_the_speed(field_bags, capsys):
    assert _main(['bag', 'compare', str(field_bags['mcap']), '--scenario', str(SS25), '--speed', 'auto',
                  '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['speed_source'] == 'identified'
    assert out['speed_m_s'] == pytest.approx(25.0, rel=1e-3)
    assert out['alignment']['lag_s'] == pytest.approx(0.5, abs=1 / 128 / 20)


def test_replay_start_is_the_detected_event(field_bags, built):
    """`twin --replay` of a bag without vehicle/position starts the twin at the event, 0.5 s after the bag's
    first stamp (not at the first message)."""
    from vbi_twin.analysis.events import twin_start_in_bag
    start = twin_start_in_bag(field_bags['mcap'], built)
    assert start - EPOCH * 1e-9 == pytest.approx(0.5, abs=1 / 128 / 20)


def _damage_midspan(topic, stamps, logs, acc):
    """Faults of a real driver on midspan only: a NaN (t = 41 s) and 0.5 s of lost samples (from 43 s), both
    inside the second crossing's window, and a duplicated and a backward stamp between the crossings (25 s)."""
    if not topic.endswith('/midspan'):
        return stamps, logs, acc
    t = (stamps - stamps[0]) * 1e-9
    acc[int(np.searchsorted(t, 41.0)), 2] = np.nan
    keep = (t < 43.0) | (t >= 43.5)
    stamps, logs, acc = stamps[keep], logs[keep], acc[keep]
    k = int(np.searchsorted(t[keep], 25.0))
    stamps[k + 1] = stamps[k]                        # a duplicate stamp
    stamps[k + 40] = stamps[k + 30]                  # a stamp going backwards
    return stamps, logs, acc


def test_quality_checks_refuse_or_exclude_and_flag_the_event_they_touch(tmp_path, built, capsys):
    """A record with a NaN, lost samples, a duplicate and a backward stamp on one sensor: refused (exit 2, one
    line naming the topic) unless --allow-partial; then the bad samples are counted per topic in the JSON, the
    stretches excluded, the crossing they touch is flagged and left unfitted, and the other crossing is fitted
    exactly as in the clean record."""
    from bagtools import rewrite_bag

    from vbi_twin.analysis.events import events_report
    from vbi_twin.bags import BagQualityError
    clean = tmp_path / 'clean'
    synth_record(built, [VehicleEvent(3.0, 25.0), VehicleEvent(40.0, 22.0, 1.3)], clean,
                 SynthOptions(noise_std=NOISE, ambient_rms=AMBIENT, seed=2, include_position=False, epoch_ns=EPOCH),
                 duration_s=52.0)
    faulty = rewrite_bag(clean, tmp_path / 'faulty', _damage_midspan)
    with pytest.raises(BagQualityError) as info:
        events_report(faulty, built, model='twin')
    assert info.value.field == '/bridge/imu/midspan' and '--allow-partial' in info.value.message
    assert _main(['bag', 'events', str(faulty), '--scenario', str(SS25), '--json']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith('error: /bridge/imu/midspan: ') and '1 non-finite' in err[-1]
    png = tmp_path / 'flagged.png'
    assert _main(['bag', 'events', str(faulty), '--scenario', str(SS25), '--json', '--allow-partial',
                  '--plot', str(png), '--model', 'twin']) == 0
    assert png.stat().st_size > 20_000
    out = json.loads(capsys.readouterr().out)
    mid, quarter = out['quality']['midspan'], out['quality']['quarter_span']
    assert quarter['intact'] and quarter['excluded_s'] == 0
    assert (mid['non_finite'], mid['duplicate_stamps'], mid['backward_stamps']) == (1, 1, 1)
    # a single sample left out is a dropped sample (filled on the grid, counted); the lost 0.5 s is a gap
    # of 0.5 s + one period
    assert mid['gap_count'] == 1 and mid['dropped'] == 3
    assert mid['missing_s'] == pytest.approx(0.5 + 1 / 128, abs=0.5 / 128)
    assert mid['excluded_s'] >= mid['missing_s']
    reference = events_report(clean, built, model='twin')
    assert len(out['events']) == len(reference.events) == 2
    first, second = out['events']
    assert first['fitted'] and first['excluded_s'] == 0
    assert first['t_enter_s'] == pytest.approx(reference.events[0].t_enter_s, abs=1e-6)
    assert first['speed_m_s'] == pytest.approx(reference.events[0].speed_m_s, rel=1e-6)
    assert not second['fitted'] and second['excluded_s'] > 0.5
    assert second['t_enter_s'] is None and second['mass_kg'] is None
    assert second['detected']['t_start_s'] == pytest.approx(reference.events[1].detected.t_start_s, abs=0.2)


def test_two_vehicles_on_the_deck_at_once_are_flagged_not_weighed_as_one(tmp_path, built):
    """Two 20 t vehicles 0.4 s apart, both on the 25 m deck for most of the crossing (their two crossings
    superposed on the linear deck, with ambient vibration and noise), make one detected event; the
    one-vehicle fit cannot explain it: its residual is many times the ambient level before it, and the event
    is flagged ``overlap`` with a warning instead of reported silently as one vehicle's mass."""
    from bagtools import rewrite_bag

    from vbi_twin.analysis.events import MAX_MISFIT_RATIO, events_report
    first, second = tmp_path / 'first', tmp_path / 'second'
    synth_record(built, [VehicleEvent(3.0, 25.0)], first,
                 SynthOptions(noise_std=NOISE, ambient_rms=AMBIENT, seed=3, include_position=False, epoch_ns=EPOCH),
                 duration_s=14.0)
    synth_record(built, [VehicleEvent(3.4, 25.0)], second, SynthOptions(include_position=False, epoch_ns=EPOCH),
                 duration_s=14.0)

    def add_second(topic, stamps, logs, acc):
        other = read_imu(second, topic)
        np.testing.assert_array_equal(other.stamp_ns, stamps)
        return stamps, logs, acc + other.linear_acceleration - [0.0, 0.0, built.gravity]

    both = rewrite_bag(first, tmp_path / 'both', add_second)
    report = events_report(both, built, model='twin')
    assert len(report.events) == 1
    event = report.events[0]
    assert event.misfit_ratio > MAX_MISFIT_RATIO and event.overlap and event.to_json()['overlap'] is True
    assert any('one vehicle does not explain it' in w for w in report.warnings)
    alone = events_report(first, built, model='twin').events[0]
    assert alone.misfit_ratio < 2.0 and not alone.overlap


def test_uncertainties_are_consistent_with_the_errors_over_seeds(tmp_path, built):
    """Calibration of the σ: over 8 seeds of one crossing (22 m/s, 1.2 × 20 t, 5 mm/s² ambient, 2 mm/s² noise,
    each its own record), the rms of error / σ of each figure is that of 8 unit normal draws: within the
    two-sided 99 % interval of sqrt(χ²₈ / 8), [0.41, 1.66]. σ too optimistic by 2× or too pessimistic by 2.5×
    fails. (8 fits: about 9 s on the loaded 2-core machine.)"""
    from scipy import stats
    truth = VehicleEvent(3.0, 22.0, 1.2)
    z = []
    for seed in range(8):
        bag = tmp_path / f'seed{seed}'
        synth_record(built, [truth], bag, SynthOptions(noise_std=NOISE, ambient_rms=AMBIENT, seed=seed,
                                                       include_position=False), duration_s=12.0)
        (event,) = find_events(bag, built, model='twin')
        z.append([(event.t_enter_s - truth.t_enter_s) / event.sigma_t_enter_s,
                  (event.speed_m_s - truth.speed_m_s) / event.sigma_speed_m_s,
                  (event.mass_kg - truth.mass_scale * 20000.0) / event.sigma_mass_kg])
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    lo, hi = np.sqrt(stats.chi2.ppf([0.005, 0.995], 8) / 8)
    assert np.all((lo < rms) & (rms < hi)), (rms, lo, hi)


def test_fit_settings_bridge_nuisance_fields_reject_bad_values():
    """The bridge nuisance of the crossing fit: κ over ``frequency_range`` (0.5 ≤ low ≤ 1 ≤ high ≤ 2, or None:
    κ = 1) and δ up to ``max_added_damping`` (in [0, 0.5]); a bad value is a FieldError naming the field."""
    from vbi_twin.analysis.identify import FitSettings
    FitSettings(speed_range=(0.25, 1.0)).validate()
    FitSettings(speed_range=(0.25, 1.0), frequency_range=None, max_added_damping=0.0).validate()
    for bad in ((0.4, 1.1), (1.05, 1.1), (0.9, 0.95), (0.9, 2.5), (math.nan, 1.1), (0.9, math.inf)):
        with pytest.raises(FieldError, match='^frequency_range: '):
            FitSettings(speed_range=(0.25, 1.0), frequency_range=bad).validate()
    for bad in (-0.01, 0.6, math.nan):
        with pytest.raises(FieldError, match='^max_added_damping: '):
            FitSettings(speed_range=(0.25, 1.0), max_added_damping=bad).validate()
