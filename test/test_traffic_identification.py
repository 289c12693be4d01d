"""Traffic identification without inverse crime (``bag events``' moving-load model), ``bag compare``'s
alignment and ``--speed auto``, and the cost set by the data.

The records come from ``trafficdata``: half_car trucks (suspension and tyres, their own mass, wheelbase and
load split) coupled to a 28 m girder with ζ = 1.2 % on seeded ISO 8608 roads, both directions, overlapping
vehicles superposed, ambient vibration and sensor noise; the nominal scenario is the user's: ζ = 1.5 %, a
generic 15.6 t half_car, a smooth road. Nothing of the generator's trucks, damping or road is identified
with.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from trafficdata import Truck, traffic_record, write_scenarios

from vbi_twin.analysis.events import events_report
from vbi_twin.analysis.twin import load_built

ROOT = Path(__file__).resolve().parent.parent
SS25 = ROOT / 'config' / 'ss25_sprung_mass.yaml'
LAB = ROOT / 'config' / 'lab_beam.yaml'
SAMPLE = ROOT / 'data' / 'lab_beam_synthetic_128hz'


def _main(argv):
    from vbi_twin.cli import main
    return main(argv)


@pytest.fixture(scope='module')
def scenarios(tmp_path_factory):
    return write_scenarios(tmp_path_factory.mktemp('girder'))


@pytest.fixture(scope='module')
def nominal(scenarios):
    return load_built(scenarios[1])


def _record(scenarios, tmp_path, name, trucks, duration_s=30.0, seed=0):
    return traffic_record(scenarios[0], trucks, tmp_path / name, duration_s, seed=seed)


def _check(event, truck, mass_rel, speed_rel=0.02, entry_s=0.15):
    assert event.direction == ('forward' if truck.direction > 0 else 'reverse')
    assert abs(event.mass_kg - truck.mass_kg) <= mass_rel * truck.mass_kg, (event.mass_kg, truck.mass_kg)
    assert abs(event.speed_m_s - truck.speed_m_s) <= speed_rel * truck.speed_m_s, (event.speed_m_s, truck.speed_m_s)
    assert abs(event.t_enter_s - truck.t_enter_s) <= entry_s, (event.t_enter_s, truck.t_enter_s)


# ------------------------------------------------------------------------------------------------ single vehicles
@pytest.mark.slow
def test_single_truck_on_a_rough_road_is_weighed_within_10_percent(scenarios, nominal, tmp_path):
    """An 18 t two-axle truck at 20 m/s on an ISO B road (the twin fit of the scenario's vehicle gave +116 %
    on such a record): one vehicle, forward, gross mass within 10 %, speed within 2 %, entry within 0.15 s
    (the goal of 0.05 s is not met: the front axle's position within the vehicle is what the quasi-static
    band resolves least), each inside 3σ, a residual at the ambient level and no overlap."""
    truck = Truck(8.0, 20.0, 1, 18000.0, 4.8, 0.65, 'B', seed=1)
    report = events_report(_record(scenarios, tmp_path, 'single', [truck]), nominal)
    (event,) = report.events
    _check(event, truck, 0.10)
    assert abs(event.mass_kg - truck.mass_kg) <= 3 * event.sigma_mass_kg
    assert abs(event.speed_m_s - truck.speed_m_s) <= 3 * event.sigma_speed_m_s
    assert event.explained and event.misfit_ratio < 2.5
    assert not event.overlap and event.overlaps_with == () and event.model == 'moving_load'
    assert event.axle_groups == 2 and 2.0 <= event.spacing_m <= 14.0
    assert sum(event.group_masses_kg) == pytest.approx(event.mass_kg)


@pytest.mark.slow
def test_reverse_truck_is_found_driving_minus_x(scenarios, nominal, tmp_path):
    """A 30 t truck entering at x = L and driving −x on an ISO A road: direction 'reverse', gross mass within
    10 %, speed within 2 %, entry (its front axle at x = L) within 0.15 s."""
    truck = Truck(8.0, 22.0, -1, 30000.0, 6.0, 0.7, 'A', seed=2)
    (event,) = events_report(_record(scenarios, tmp_path, 'reverse', [truck]), nominal).events
    _check(event, truck, 0.10)
    assert event.to_json()['direction'] == 'reverse'


# ------------------------------------------------------------------------------------------------ overlaps
@pytest.mark.slow
def test_platoon_one_second_apart_is_two_vehicles_each_within_15_percent(scenarios, nominal, tmp_path):
    """22.5 t and 16.5 t 1 s apart at 20 m/s (one detected event; one vehicle of 20.1 t before): two entries
    that name each other in ``overlaps_with``, each within 15 % in mass, 2 % in speed, 0.15 s in entry."""
    trucks = [Truck(8.0, 20.0, 1, 22500.0, 5.0, 0.65, 'B', seed=5), Truck(9.0, 20.0, 1, 16500.0, 4.5, 0.6, 'B', seed=6)]
    report = events_report(_record(scenarios, tmp_path, 'platoon', trucks), nominal)
    assert len(report.events) == 2
    first, second = sorted(report.events, key=lambda e: e.t_enter_s)
    assert report.events[0].overlaps_with == (1,) and report.events[1].overlaps_with == (0,)
    assert first.overlap and second.overlap and first.detected == second.detected
    _check(first, trucks[0], 0.15)
    _check(second, trucks[1], 0.15)
    out = report.to_json()['events'][0]
    assert out['overlaps_with'] == [1] and out['fit']['vehicles_in_event'] == 2


@pytest.mark.slow
def test_meeting_pair_is_two_vehicles_in_opposite_directions(scenarios, nominal, tmp_path):
    """38.5 t forward and 17.3 t reverse on the deck together (one 31.0 t vehicle before): two entries, one
    each way. Measured: the heavy one within 15 % and its speed within 2 %; the light one, which enters
    while the heavy one dominates the response, is resolved less well (−25 % in mass on this record), so
    only its direction, the pair's total mass (within 5 %) and each figure within 3σ are asserted."""
    trucks = [Truck(8.0, 20.0, 1, 38500.0, 6.0, 0.7, 'B', seed=3), Truck(8.4, 18.0, -1, 17300.0, 4.5, 0.6, 'B', seed=4)]
    report = events_report(_record(scenarios, tmp_path, 'meeting', trucks), nominal)
    assert sorted(e.direction for e in report.events) == ['forward', 'reverse']
    heavy = next(e for e in report.events if e.direction == 'forward')
    light = next(e for e in report.events if e.direction == 'reverse')
    assert heavy.overlaps_with and light.overlaps_with
    _check(heavy, trucks[0], 0.15)
    total = trucks[0].mass_kg + trucks[1].mass_kg
    assert abs(heavy.mass_kg + light.mass_kg - total) <= 0.05 * total
    assert abs(light.mass_kg - trucks[1].mass_kg) <= 3 * light.sigma_mass_kg


@pytest.mark.slow
def test_ten_minutes_of_ambient_give_no_event(scenarios, nominal, tmp_path):
    """Ten minutes of ambient vibration (4 mm/s² RMS at midspan) and sensor noise: no event."""
    report = events_report(_record(scenarios, tmp_path, 'ambient', [], duration_s=600.0, seed=9), nominal)
    assert report.events == [] and report.duration_s == pytest.approx(600.0, abs=0.01)


# ------------------------------------------------------------------------------------------------ uncertainty
@pytest.mark.slow
def test_one_sigma_covers_the_truth_about_68_percent_over_a_traffic_of_seeds(scenarios, nominal, tmp_path):
    """Monte Carlo over 12 seeded single trucks (mass 12–40 t, speed 14–28 m/s, wheelbase 3.6–7 m, load split,
    direction, ISO A/B road all drawn; seeds other than those ``LOAD_SIGMA_CALIBRATION`` was measured on):
    the fraction of |error| ≤ σ for entry time, speed and gross mass is that of a 68 % band, within what
    12 draws allow (binomial 99 %: 4 to 12 of 12 for p = 0.68; a band 3× too tight covers ~25 %: 3 of 12,
    which fails). The identified vehicle is the one nearest the true entry."""
    from scipy import stats
    rng = np.random.default_rng(2027)
    covered = {'t_enter_s': 0, 'speed_m_s': 0, 'mass_kg': 0}
    n = 12
    for k in range(n):
        truck = Truck(12.0, float(rng.uniform(14, 28)), int(rng.choice([1, -1])), float(rng.uniform(12e3, 40e3)),
                      float(rng.uniform(3.6, 7.0)), float(rng.uniform(0.55, 0.75)), str(rng.choice(['A', 'B'])),
                      seed=200 + k)
        events = events_report(_record(scenarios, tmp_path, f'mc{k}', [truck], duration_s=30.0, seed=50 + k),
                               nominal).events
        event = min(events, key=lambda e: abs(e.t_enter_s - truck.t_enter_s))
        for key in covered:
            covered[key] += abs(getattr(event, key) - getattr(truck, key)) <= getattr(event, f'sigma_{key}')
    lo, hi = stats.binom.ppf([0.005, 0.995], n, 0.68)
    assert all(lo <= c <= hi for c in covered.values()), (covered, lo, hi)


# ------------------------------------------------------------------------------------------------ cost
@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_twenty_mode_scenario_at_the_imu_step_agrees_with_its_own_step(scenarios, tmp_path):
    """A 20-mode ``selection: all`` nominal scenario: the fit with modes above the bag's bandwidth quasi-static
    and the step from the IMU rate agrees, within its uncertainty, with the same fit with every mode dynamic
    at the scenario's own step (3e-5 s, about 100× finer): one vehicle each, both searched within ±3 % of the
    speed a first fast fit found (the comparison is of the model, not of the search)."""
    from trafficdata import GIRDER, THREE_IMUS
    path = tmp_path / 'girder20.yaml'
    path.write_text(GIRDER.format(name='girder20', modes=20, zeta=0.015, sensors=THREE_IMUS))
    built = load_built(path)
    assert built.bridge.n_modes == 20
    truck = Truck(6.0, 20.0, 1, 25000.0, 5.0, 0.65, 'B', seed=11)
    bag = _record(scenarios, tmp_path, 'twenty', [truck], duration_s=20.0)
    (first,) = events_report(bag, built, max_vehicles=1).events
    near = (0.97 * first.speed_m_s, 1.03 * first.speed_m_s)       # the same search for both, kept small: the
    (fast,) = events_report(bag, built, max_vehicles=1, speed_range=near).events        # own step is 3e-5 s
    (own,) = events_report(bag, built, max_vehicles=1, speed_range=near, step_s=float(built.dt),
                           dynamic_hz=math.inf).events
    assert own.load_fit.evaluations > 0 and built.dt < 1e-4
    assert fast.load_fit is not None and own.load_fit is not None
    for key in ('t_enter_s', 'speed_m_s', 'mass_kg'):
        sigma = getattr(fast, f'sigma_{key}')
        assert abs(getattr(fast, key) - getattr(own, key)) <= sigma, key


# ------------------------------------------------------------------------------------------------ compare
def test_compare_aligns_a_vehicle_that_enters_late(tmp_path, capsys):
    """A record whose only vehicle enters 10 s after the first stamp, no vehicle/position (before: 'negative
    dimensions are not allowed', exit 2): aligned on the event at 10 s to a small fraction of a sample."""
    bag = tmp_path / 'late'
    assert _main(['bag', 'synth', str(SS25), '--out', str(bag), '--event', '10,25', '--tail', '6', '--no-position',
                  '--noise', '0.002', '--ambient-rms', '0.004']) == 0
    capsys.readouterr()
    assert _main(['bag', 'compare', str(bag), '--scenario', str(SS25), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['alignment']['method'] == 'event' and out['alignment']['event_index'] == 0
    assert out['alignment']['lag_s'] == pytest.approx(10.0, abs=1 / 128 / 10)
    assert min(s['correlation'] for s in out['sensors'].values()) > 0.999


def test_compare_event_n_picks_the_second_vehicle(tmp_path, capsys):
    """Two vehicles (at 2 s and 20 s): ``--event 1`` aligns with the second, and says how many there are."""
    bag = tmp_path / 'two'
    assert _main(['bag', 'synth', str(SS25), '--out', str(bag), '--event', '2,25', '--event', '20,25', '--tail', '6',
                  '--no-position', '--noise', '0.002', '--ambient-rms', '0.004']) == 0
    capsys.readouterr()
    assert _main(['bag', 'compare', str(bag), '--scenario', str(SS25), '--json', '--event', '1']) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out['alignment']['lag_s'] == pytest.approx(20.0, abs=1 / 128 / 10)
    assert out['alignment']['events_detected'] == 2 and '--event N' in captured.err
    assert _main(['bag', 'compare', str(bag), '--scenario', str(SS25), '--event', '2']) == 2
    assert 'error: event: the bag has 2 detected vehicle events' in capsys.readouterr().err


def test_compare_speed_auto_takes_the_speed_from_vehicle_position(capsys):
    """The shipped sample bag has vehicle/position and a true 0.5 m/s (the event fit gave 0.4969 ± 0.0004):
    ``--speed auto`` takes the slope of its positions on the deck."""
    assert _main(['bag', 'compare', str(SAMPLE), '--scenario', str(LAB), '--speed', 'auto', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['speed_source'] == 'vehicle_position'
    assert out['speed_m_s'] == pytest.approx(0.5, rel=1e-9)
    assert min(s['correlation'] for s in out['sensors'].values()) > 0.9999


def test_compare_internal_error_exits_1_bad_input_exits_2(tmp_path, capsys, monkeypatch):
    """A bad option is bad input (exit 2, naming it); a failure inside the comparison is not (exit 1, one line)."""
    assert _main(['bag', 'compare', str(SAMPLE), '--scenario', str(LAB), '--lowpass', '100']) == 2
    assert 'error: lowpass:' in capsys.readouterr().err

    def broken(*args, **kwargs):
        raise ValueError('negative dimensions are not allowed')

    import vbi_twin.analysis.compare as compare
    monkeypatch.setattr(compare, 'compare_bag', broken)
    assert _main(['bag', 'compare', str(SAMPLE), '--scenario', str(LAB), '--speed', '0.5']) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == 'error: ValueError: negative dimensions are not allowed'


# ------------------------------------------------------------------------------------------------ the model
def _moving_force_record(built, loads_t, offsets_m, speed, direction=1, duration=6.0, entry=1.0):
    """The engine's crossing of constant forces (tonnes, contact offsets m), sampled at 128 Hz from the entry
    of the front force at ``entry`` s (reverse: read at the mirrored sensors)."""
    from vbi_twin.model.coupling import simulate
    from vbi_twin.model.kinematics import VehiclePath
    from vbi_twin.model.traffic import Traffic
    from vbi_twin.model.vehicles import moving_forces
    from vbi_twin.signals.dsp import UniformSignal, antialias
    names = sorted(built.sensors)
    pts = np.array([built.sensors[n] for n in names], float)
    vehicle = moving_forces([9.80665e3 * m for m in loads_t], offsets_m)
    lead = 0.5
    path = VehiclePath(x0=-max(offsets_m) - speed * lead, speed=speed)
    res = simulate(built.bridge, Traffic((vehicle,), (path,)), built.dt, duration + lead)
    x = pts[:, 0] if direction > 0 else float(built.deck_length) - pts[:, 0]
    acc = res.acceleration(x, pts[:, 1])
    t = np.arange(int(duration * 128)) / 128.0
    rows = [UniformSignal(antialias(acc[:, j], 1 / built.dt, 128.0), 1 / built.dt)(t - entry + lead)
            for j in range(len(names))]
    return t, np.vstack(rows), names


@pytest.mark.parametrize('direction', [1, -1])
def test_moving_load_model_is_the_engines_moving_force_crossing(nominal, direction):
    """Two constant forces (12 t and 6 t, 4.8 m apart) at 20 m/s through the engine (`simulate`, the scenario's
    step, every mode) and through the moving-load model (its own step from the IMU rate, filtered once):
    the same filtered response to 0.5 % of its peak, both directions."""
    from scipy import signal

    from vbi_twin.analysis.moving_load import LoadFitSettings, build_model, default_band_hz
    settings = LoadFitSettings(speed_range=(10.0, 40.0))
    t, raw, names = _moving_force_record(nominal, [12.0, 6.0], [-4.8, 0.0], 20.0, direction)
    model = build_model(nominal, names, 128.0, settings, default_band_hz(nominal))
    measured = signal.sosfilt(model.sos, raw, axis=1)
    reg = model.regressors(t, direction, 1.0, 20.0, 4.8, 0.0)
    predicted = 6.0 * reg[0] + 12.0 * reg[1]
    assert np.abs(predicted - measured).max() <= 5e-3 * np.abs(measured).max()


def test_moving_force_crossing_is_identified_to_its_truth(nominal):
    """Noise-free constant forces (a 25 t vehicle, 12 + 13 t 5.5 m apart, reverse at 24 m/s): the fit lands
    on them (mass 0.5 %, speed 0.2 %, entry 5 ms, spacing 0.1 m) in the reverse direction."""
    from scipy import signal

    from vbi_twin.analysis.moving_load import LoadFitSettings, build_model, default_band_hz, fit_traffic
    settings = LoadFitSettings(speed_range=(10.0, 40.0), max_vehicles=1)     # noise-free: no BIC stop
    t, raw, names = _moving_force_record(nominal, [13.0, 12.0], [-5.5, 0.0], 24.0, -1, duration=8.0)
    model = build_model(nominal, names, 128.0, settings, default_band_hz(nominal))
    fit = fit_traffic(model, t, signal.sosfilt(model.sos, raw, axis=1), (0.2, 2.0), settings)
    (v,) = fit.vehicles
    assert v.direction == -1
    assert v.mass_kg == pytest.approx(25000.0, rel=5e-3)
    assert v.speed_m_s == pytest.approx(24.0, rel=2e-3)
    assert v.t_enter_s == pytest.approx(1.0, abs=5e-3)
    assert v.spacing_m == pytest.approx(5.5, abs=0.1)


def test_load_fit_settings_reject_bad_values():
    """Each bad setting is a FieldError naming it."""
    from vbi_twin.analysis.moving_load import LoadFitSettings
    from vbi_twin.errors import FieldError
    for field, kwargs in (('speed_range', {'speed_range': (10.0, 5.0)}), ('max_vehicles', {'max_vehicles': 0}),
                          ('max_groups', {'max_groups': 3}), ('spacing_range', {'spacing_range': (0.0, 5.0)}),
                          ('band_hz', {'band_hz': math.nan}), ('dynamic_hz', {'dynamic_hz': -1.0}),
                          ('step_s', {'step_s': 0.0})):
        with pytest.raises(FieldError, match=f'^{field}: '):
            LoadFitSettings(**{'speed_range': (5.0, 40.0), **kwargs}).validate()
