"""``bag estimate`` on real rosbag2 files with a hidden truth: the bag is simulated with one model (stiffer
bridge, damping, a heavier vehicle), recorded with sensor noise, ambient vibration (``bag synth``'s ambient
generator), wall-clock stamps and no vehicle/position, and estimated with the shipped lab-beam model. The
smoothed midspan deflection (against the truth) and the acceleration of an IMU left out of the fusion
(against that IMU) must both be at least twice as accurate as the open-loop twin; NIS flags the mismatch;
a matched bag is not flagged; damaged streams are handled."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.analysis.estimate import EstimateOptions, csv_text, estimate_bag
from vbi_twin.analysis.synth import SynthOptions, ambient_record, synth_bag
from vbi_twin.analysis.twin import load_built, signals_from_result
from vbi_twin.bags import BagRecorder, encode_imu_batch, imu_topic, read_imu
from vbi_twin.bags.errors import BagQualityError
from vbi_twin.scenario import run
from vbi_twin.signals.dsp import UniformSignal

pytestmark = pytest.mark.slow      # module fixtures that simulate or write bags for seconds

SCENARIO = 'config/lab_beam.yaml'
SENSORS = ('sensors=[{name: quarter_span, x: 0.54}, {name: midspan, x: 1.08}, {name: three_quarter, x: 1.62}, '
           '{name: probe, x: 0.8}]')
FUSED = ('quarter_span', 'midspan', 'three_quarter')
#: the lab vehicle 30 % heavier (masses and inertias), same wheels
HEAVY = ('vehicles=[{type: full_car_3dof, name: lab_vehicle, speed: 0.5, mass: 0.9027, pitch_inertia: 2.6e-4, '
         'roll_inertia: 1.3e-4, k_wheel: 550.48, a_rear: 0.03, a_front: 0.05, half_track: 0.04}]')
PERTURBED = (HEAVY, 'bridge.e_scale=1.06', 'modes.damping={type: modal, ratios: 0.01}')
DELAY_S = 1.0
NOISE = 0.001
AMBIENT = 0.002               # m/s² RMS at midspan: the deck's own vibration, twice the sensor noise
EPOCH_NS = 1_765_800_000 * 10**9


def _truth_bag(path: Path, perturbation: tuple[str, ...], storage: str = 'mcap', seed: int = 2):
    """Simulate the truth, write its IMUs (128 Hz, noise, no vehicle/position); returns (built, result)."""
    built = load_built(SCENARIO, overrides=[SENSORS, *perturbation, 'simulation.duration=8.0'])
    result = run(built).result
    synth_bag(signals_from_result(built, result), path,
              SynthOptions(rate_hz=128, noise_std=NOISE, seed=seed, delay_s=DELAY_S, include_vehicle=False,
                           storage=storage), overwrite=True)
    return built, result


def _with_ambient(src: Path, out: Path, built, rms: float, seed: int = 9) -> None:
    """Rewrite the IMU topics of ``src`` with the ambient vibration of ``bag synth`` (white-noise modal loads
    on the truth's damped modes, RMS ``rms`` at midspan) added, stamped from a wall-clock epoch."""
    names = sorted(built.sensors)
    blocks = {name: read_imu(src, imu_topic(name)) for name in names}
    ambient = ambient_record(built, blocks[names[0]].stamp_ns.size, 128.0, rms, np.random.default_rng(seed))
    with BagRecorder(out, 'mcap') as rec:
        for j, name in enumerate(names):
            acc = blocks[name].linear_acceleration.copy()
            acc[:, 2] += ambient[:, j]
            stamps = blocks[name].stamp_ns + EPOCH_NS
            for stamp, data in zip(stamps, encode_imu_batch(stamps, acc, f'{name}_imu'), strict=True):
                rec.write(imu_topic(name), 'sensor_msgs/msg/Imu', int(stamp), data)


def _truth_deflection(built, result, t: np.ndarray, point: tuple[float, float]) -> np.ndarray:
    return UniformSignal(result.displacement(*point)[:, 0], 1 / result.dt)(t - DELAY_S)


def _rms_rel(estimate: np.ndarray, reference: np.ndarray) -> float:
    ok = np.isfinite(reference)
    return float(np.sqrt(np.mean((estimate[ok] - reference[ok])**2)) / np.max(np.abs(reference[ok])))


def _options(**kw) -> EstimateOptions:
    return EstimateOptions(overrides=(SENSORS,), speed=0.5, entry_time_s=DELAY_S, sensors=FUSED, **kw)


@pytest.fixture(scope='module')
def perturbed(tmp_path_factory):
    folder = tmp_path_factory.mktemp('estimate')
    built, result = _truth_bag(folder / 'crossing', PERTURBED)
    bag = folder / 'perturbed'
    _with_ambient(folder / 'crossing', bag, built, AMBIENT)
    return bag, built, result, estimate_bag(bag, SCENARIO, _options())


def test_hidden_truth_twice_as_accurate_as_the_open_loop_twin(perturbed):
    """The truth's deflection is its crossing's (the ambient part, a few µm against a 1.1 mm peak, is left
    out of the reference)."""
    bag, built, result, est = perturbed
    w_true = _truth_deflection(built, result, est.t, built.sensors['midspan'])
    mid = est.points['midspan']
    err_w, err_w_twin = _rms_rel(mid.w, w_true), _rms_rel(mid.twin_w, w_true)
    probe = est.points['probe']
    a_meas = est.measured['probe']
    err_a, err_a_twin = _rms_rel(probe.a, a_meas), _rms_rel(probe.twin_a, a_meas)
    assert 'probe' not in est.fused
    assert err_w_twin / err_w >= 2.0, (err_w, err_w_twin)
    assert err_a_twin / err_a >= 2.0, (err_a, err_a_twin)
    # the truth lies inside the smoother's ±3σ band most of the time
    inside = np.abs(mid.w - w_true) <= 3 * mid.w_sd
    assert inside.mean() > 0.9
    # the load scale moves towards the heavier, stiffer truth (1.3 / 1.06 ≈ 1.23 in quasi-static deflection)
    assert est.load_scale[0]['scale'] > 1.1


def test_mismatch_flagged_by_nis_and_reported(perturbed):
    _, _, _, est = perturbed
    data = est.to_json()
    assert data['mismatch'] is True
    assert any(v['verdict'] == 'mismatch' for v in data['nis'].values())
    assert set(data['nis']) == set(FUSED)
    for name in (*FUSED, 'probe', 'daf'):
        p = data['points'][name]
        assert p['peak_deflection_m'] > 0 and p['peak_deflection_sigma_m'] > 0 and p['daf'] > 1.0
    assert data['crossing']['source'] == 'given'


def test_matched_bag_not_flagged_and_recovers_the_truth(tmp_path):
    """The bag made with the estimator's own model: no sensor's NIS is above its bounds, the load scale is
    1 within 2σ, the deflection and DAF are those of the twin."""
    built, result = _truth_bag(tmp_path / 'matched', (), storage='sqlite3', seed=5)
    est = estimate_bag(tmp_path / 'matched', SCENARIO, _options())
    assert all(v['verdict'] != 'mismatch' for v in est.nis.values()), est.nis
    s = est.load_scale[0]
    assert abs(s['scale'] - 1.0) < 2 * s['sigma']
    w_true = _truth_deflection(built, result, est.t, built.sensors['midspan'])
    assert _rms_rel(est.points['midspan'].w, w_true) < 0.02
    assert est.peaks['daf']['daf'] == pytest.approx(est.peaks['daf']['twin_daf'], rel=0.02)


def _damaged_copy(src: Path, out: Path, rng: np.random.Generator) -> dict[str, int]:
    """Rewrite the IMU topics with 10 % of the messages dropped, NaN samples, two swapped stamps and the
    midspan sensor dead after 4 s; returns what was done."""
    done = {'nan': 0, 'swapped': 0}
    with BagRecorder(out, 'sqlite3') as rec:
        for name in ('quarter_span', 'midspan', 'three_quarter', 'probe'):
            block = read_imu(src, imu_topic(name))
            stamps, acc = block.stamp_ns.copy(), block.linear_acceleration.copy()
            keep = rng.random(stamps.size) > 0.1
            if name == 'midspan':
                keep &= (stamps - stamps[0]) * 1e-9 < 4.0
            nan = rng.random(stamps.size) < 0.02
            acc[nan, 2] = np.nan
            done['nan'] += int(np.sum(nan & keep))
            stamps, acc = stamps[keep], acc[keep]
            order = np.arange(stamps.size)
            if name == 'quarter_span':
                order[[100, 101]] = order[[101, 100]]      # header stamps out of order
                order[[300, 301]] = order[[301, 300]]
                done['swapped'] = 2
            topic = imu_topic(name)
            # logged in arrival order, the header stamps of the swapped pairs going backwards
            for arrival, data in zip(stamps, encode_imu_batch(stamps[order], acc[order], f'{name}_imu'), strict=True):
                rec.write(topic, 'sensor_msgs/msg/Imu', int(arrival), data)
    return done


def test_dropped_messages_nan_samples_and_a_dying_sensor(perturbed, tmp_path):
    bag, built, result, clean = perturbed
    done = _damaged_copy(bag, tmp_path / 'damaged', np.random.default_rng(4))
    with pytest.raises(BagQualityError, match='rerun with --allow-partial'):    # the gate of every bag command
        estimate_bag(tmp_path / 'damaged', SCENARIO, _options())
    est = estimate_bag(tmp_path / 'damaged', SCENARIO, _options(allow_partial=True))
    assert est.rejected['non_finite'] == done['nan']
    assert est.rejected['out_of_order'] == done['swapped']
    mid_nis = est.nis['midspan']
    assert mid_nis['missing'] > 0.5 * est.t.size * 0.5      # dead for half the record, plus the drops
    w_true = _truth_deflection(built, result, est.t, built.sensors['midspan'])
    mid = est.points['midspan']
    # the deflection stays better than the open-loop twin's and inside its ±3σ band (with half a record of
    # the midspan IMU the weight is less well determined: a wider band, docs/estimation.md)
    assert _rms_rel(mid.w, w_true) < _rms_rel(mid.twin_w, w_true)
    assert np.mean(np.abs(mid.w - w_true) <= 3 * mid.w_sd) > 0.9
    probe = est.points['probe']
    assert _rms_rel(probe.twin_a, est.measured['probe']) / _rms_rel(probe.a, est.measured['probe']) >= 2.0
    assert np.all(np.isfinite(mid.w)) and np.all(np.isfinite(mid.w_sd))


@pytest.mark.subprocess
def test_csv_columns_and_cli(perturbed, tmp_path):
    """The CSV has t_s then NAME_w_m, NAME_a_m_s2 for every scenario sensor (fused or not) and daf; the CLI
    writes it with --json and --plot, and a bad --sensor is one line, exit 2."""
    bag, _, _, est = perturbed
    header = csv_text(est).splitlines()[0].split(',')
    names = ['quarter_span', 'midspan', 'three_quarter', 'probe', 'daf']
    assert header == ['t_s'] + [c for n in names for c in (f'{n}_w_m', f'{n}_a_m_s2')]
    cmd = [sys.executable, '-c', 'import sys; from vbi_twin.cli import main; sys.exit(main())', 'bag', 'estimate',
           str(bag),
           '--scenario', SCENARIO, '--set', SENSORS, '--speed', '0.5', '--entry-time', str(DELAY_S),
           '--sensor', 'quarter_span', '--sensor', 'three_quarter', '--out', str(tmp_path / 'e.csv'),
           '--plot', str(tmp_path / 'e.png'), '--json']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data['fused'] == ['quarter_span', 'three_quarter'] and set(data['nis']) == set(data['fused'])
    table = np.loadtxt(tmp_path / 'e.csv', delimiter=',', skiprows=1)
    assert table.shape == (data['n_samples'], 11) and (tmp_path / 'e.png').stat().st_size > 10_000
    assert table[1, 0] == pytest.approx(1 / 128)
    bad = subprocess.run(cmd[:-7] + ['--sensor', 'nowhere', '--out', str(tmp_path / 'x.csv')], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip().count('\n') == 0 and '--sensor' in bad.stderr
    assert not (tmp_path / 'x.csv').exists()


@pytest.mark.timeout(240)
def test_speed_auto_takes_the_crossing_from_the_events_fit(tmp_path):
    """No vehicle/position and no speed given (``--speed auto``): the entry time and speed come from the
    events fit of the bag, which on the estimator's own model recovers the truth (entry at 1 s, 0.5 m/s),
    and the estimate is then that of the given crossing: the same deflection history to 1 % of its peak (the
    events fit's mass scale, here within 1 % of 1, is the twin vehicle's; the bridge nuisance is nil)."""
    _truth_bag(tmp_path / 'matched', (), seed=7)
    est = estimate_bag(tmp_path / 'matched', SCENARIO,
                       EstimateOptions(overrides=(SENSORS,), speed='auto', sensors=FUSED))
    crossing = est.to_json()['crossing']
    assert crossing['source'] == 'events'
    assert abs(crossing['t_enter_s'] - DELAY_S) < 1 / 128 / 8
    assert abs(crossing['speed_m_s'] - 0.5) < 1e-3 * 0.5
    given = estimate_bag(tmp_path / 'matched', SCENARIO, _options())
    assert abs(crossing['mass_scale'] - 1.0) < 0.01
    assert abs(crossing['bridge_frequency_scale'] - 1.0) < 1e-4 and abs(crossing['bridge_damping_added']) < 1e-4
    assert est.to_json()['mismatch'] is False and est.to_json()['mismatch_sources'] == []
    assert _rms_rel(est.points['midspan'].w, given.points['midspan'].w) < 0.01


@pytest.mark.timeout(240)
def test_speed_auto_on_the_perturbed_bag_finds_the_crossing_and_halves_the_errors(perturbed):
    """The real-world case: no vehicle/position, wall-clock stamps, ambient vibration and a bridge and vehicle
    that differ from the scenario (the hidden truth of ``perturbed``). The events fit estimates the bridge's
    frequency scale κ and added damping δ with the crossing (nuisance parameters: without them the undamped
    twin's ringing leaves a residual 36× the ambient level, docs/bags.md); measured here: entry −0.05
    samples at 128 Hz, speed −0.012 %, mass scale 1.3006 (truth 1.3), κ 1.0226 (the truth's frequency
    ratios are 1.018–1.028 over the modes), δ 0.0102 (truth 0.01). The twin's vehicle is simulated at the
    fitted mass, and the estimate with the found crossing beats both open-loop twins at least twice over:
    measured, the midspan deflection error 1.1 % of its peak against 9.1 % for the scenario's twin at the
    true crossing and 3.4 % for the twin of the fitted crossing; the left-out probe's acceleration 0.9 %
    against 49 % and 34 %."""
    bag, built, result, given = perturbed
    est = estimate_bag(bag, SCENARIO, EstimateOptions(overrides=(SENSORS,), speed='auto', sensors=FUSED))
    crossing = est.to_json()['crossing']
    assert crossing['source'] == 'events'
    assert abs(crossing['t_enter_s'] - DELAY_S) < 1 / 128
    assert abs(crossing['speed_m_s'] - 0.5) < 0.005 * 0.5
    assert abs(crossing['mass_scale'] - 1.3) < 0.02 * 1.3
    assert 1.015 < crossing['bridge_frequency_scale'] < 1.03
    assert abs(crossing['bridge_damping_added'] - 0.01) < 0.002
    data = est.to_json()                    # the NIS follows the fitted vehicle; κ and δ flag the bridge
    assert data['mismatch'] is True and 'bridge' in data['mismatch_sources']
    w_true = _truth_deflection(built, result, est.t, built.sensors['midspan'])
    mid = est.points['midspan']
    err_w = _rms_rel(mid.w, w_true)
    assert _rms_rel(given.points['midspan'].twin_w, w_true) / err_w >= 2.0
    assert _rms_rel(mid.twin_w, w_true) / err_w >= 2.0
    assert np.mean(np.abs(mid.w - w_true) <= 3 * mid.w_sd) > 0.9
    a_meas = est.measured['probe']
    err_a = _rms_rel(est.points['probe'].a, a_meas)
    assert _rms_rel(given.points['probe'].twin_a, a_meas) / err_a >= 2.0
    assert _rms_rel(est.points['probe'].twin_a, a_meas) / err_a >= 2.0
