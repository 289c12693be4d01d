"""``bag estimate`` fusing a strain gauge / displacement sensor with the IMUs, on a record of a richer truth
than the nominal scenario a user would write (no inverse crime): the truth is a 23.4 t two-mass truck
(quarter car: body on suspension on tyre) on an ISO 8608 class A road over a girder with 2.5 % damping;
the estimator's scenario has an 18 t sprung mass on a smooth road and 2 % damping. 100 Hz IMUs (2 mm/s²
noise), a midspan strain gauge on the bottom fibre (0.5 µε noise) and a midspan displacement sensor
(20 µm noise); 2 s of rest before the entry."""

from __future__ import annotations

import numpy as np
import pytest

from vbi_twin.analysis.estimate import EstimateOptions, estimate_bag
from vbi_twin.analysis.synth import SynthOptions, synth_bag
from vbi_twin.analysis.twin import twin_signals
from vbi_twin.scenario import build, run, scenario_from_mapping
from vbi_twin.scenario.loader import write_scenario

SPEED = 20.0
TRUE_MASS = 23_400.0
NOMINAL_MASS = 18_000.0
DELAY = 2.0


def _girder(vehicle: dict, road: dict, zeta: float) -> dict:
    return {'name': 'girder28',
            'bridge': {'type': 'beam', 'spans': [28.0], 'elements_per_span': 28,
                       'section': {'E': 3.4e10, 'nu': 0.2, 'A': 3.2, 'I': 0.9, 'J': 1.2, 'rho': 2500, 'width': 10.0},
                       'supports': ['pinned', 'roller'], 'torsion': False},
            'modes': {'count': 10, 'selection': 'all', 'damping': {'type': 'modal', 'ratios': zeta}},
            'vehicles': [vehicle], 'road': road, 'simulation': {'steps_per_period': 20},
            'sensors': [{'name': 'quarter', 'x': 7.0}, {'name': 'midspan', 'x': 14.0},
                        {'name': 'three_quarter', 'x': 21.0},
                        {'name': 'midspan_strain', 'kind': 'strain', 'x': 14.0, 'z': -0.9},
                        {'name': 'midspan_disp', 'kind': 'displacement', 'x': 14.0}],
            'daf': {'x': 14.0}}


NOMINAL = _girder({'type': 'sprung_mass', 'name': 'truck', 'mass': NOMINAL_MASS,
                   'k': NOMINAL_MASS * (2 * np.pi * 2.5)**2, 'c': 2 * 0.05 * NOMINAL_MASS * 2 * np.pi * 2.5,
                   'speed': SPEED}, {'type': 'smooth'}, 0.02)
TRUTH = _girder({'type': 'quarter_car', 'name': 'truck', 'sprung': 21_000.0, 'unsprung': 2_400.0,
                 'k_suspension': 21_000 * (2 * np.pi * 2.2)**2, 'c_suspension': 2 * 0.08 * 21_000 * 2 * np.pi * 2.2,
                 'k_tyre': 8e6, 'c_tyre': 2e4, 'speed': SPEED}, {'type': 'iso8608', 'class': 'A', 'seed': 3}, 0.025)


@pytest.fixture(scope='module')
def record(tmp_path_factory):
    d = tmp_path_factory.mktemp('gauges')
    nominal = write_scenario(NOMINAL, d / 'nominal.yaml')
    truth = write_scenario(TRUTH, d / 'truth.yaml')
    bag = d / 'bag'
    synth_bag(twin_signals(truth, tail_s=3.0), bag,
              SynthOptions(rate_hz=100.0, noise_std=2e-3, strain_noise_std=5e-7, displacement_noise_std=2e-5,
                           delay_s=DELAY, include_position=False, seed=1, storage='sqlite3'))
    outcome = run(build(scenario_from_mapping(TRUTH)))
    true_peak = float(np.max(np.abs(outcome.result.displacement([14.0])[:, 0])))
    return bag, nominal, true_peak, outcome.daf


def _estimate(record, sensors):
    bag, nominal, _, _ = record
    return estimate_bag(bag, nominal, EstimateOptions(speed=SPEED, entry_time_s=DELAY, sensors=sensors)).to_json()


@pytest.mark.parametrize('gauge', ['midspan_strain', 'midspan_disp'])
def test_a_midspan_gauge_makes_weight_and_peak_deflection_observable(record, gauge):
    _, _, true_peak, true_daf = record
    out = _estimate(record, ('quarter', 'three_quarter', gauge))
    vehicle = out['vehicles'][0]
    point = vehicle['points']['midspan']
    error = point['peak_deflection_m'] - true_peak
    assert abs(error) < 0.03 * true_peak                               # goal: within 3 %
    assert vehicle['mass_kg'] == pytest.approx(TRUE_MASS, rel=0.05)    # goal: within 5 %
    assert point['daf'] is not None and abs(point['daf'] - true_daf) < 0.02 * true_daf
    assert out['nis'][gauge]['fused'] > 400          # every gauge sample of the record fused


def test_without_a_gauge_the_daf_is_null_with_its_reason(record):
    out = _estimate(record, ('quarter', 'three_quarter'))
    point = out['vehicles'][0]['points']['midspan']
    assert point['daf'] is None and point['daf_sigma'] is None
    assert 'quasi-static reference not identified' in point['daf_reason']
