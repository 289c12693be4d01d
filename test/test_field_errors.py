"""One input-error type: the model raises FieldError naming its own input, the builder re-prefixes it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from vbi_twin.errors import FieldError
from vbi_twin.model import vehicles as vm
from vbi_twin.model.kinematics import VehiclePath
from vbi_twin.scenario import load_scenario
from vbi_twin.scenario.builder import beam_model
from vbi_twin.scenario.modes_file import load_modes

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def test_within_re_prefixes_dotted_and_indexed_fields():
    error = FieldError('speed', 'must be > 0 m/s (got -3)')
    assert str(error.within('vehicles[0]')) == 'vehicles[0].speed: must be > 0 m/s (got -3)'
    assert error.within('vehicles[0]').field == 'vehicles[0].speed'
    assert FieldError('[2].x', 'bad').within('sensors').field == 'sensors[2].x'
    assert FieldError('', 'bad').within('road').field == 'road'
    assert isinstance(error.within('a'), ValueError)


@pytest.mark.parametrize(('make', 'field'), [
    (lambda: VehiclePath(x0=0.0, speed=-1.0), 'speed'),
    (lambda: VehiclePath(x0=0.0, speed=0.0), 'accel'),
    (lambda: VehiclePath(x0=np.nan, speed=1.0), 'x0'),
    (lambda: vm.sprung_mass(-5.0, 1e5), 'mass'),
    (lambda: vm.moving_forces([1e4, 2e4], x_offsets=[0.0]), 'x_offsets'),
])
def test_model_names_its_own_input(make, field):
    with pytest.raises(FieldError) as info:
        make()
    assert info.value.field == field


def test_beam_error_is_named_by_the_scenario_key():
    spec = load_scenario(CONFIG / 'lin_trethewey_1990_undamped.yaml').bridge
    bad = dataclasses.replace(spec, sections=(dataclasses.replace(spec.sections[0], E=-1.0),))
    with pytest.raises(FieldError) as info:
        beam_model(bad)
    assert info.value.field == 'bridge.section.E'
    assert 'Pa' in info.value.message


@pytest.mark.slow
def test_modes_file_error_names_file_and_key(tmp_path):
    source = yaml.safe_load((CONFIG / 'modes' / 'three_span_girder.modes.yaml').read_text())
    source['frequencies_hz'] = [-1.0] * len(source['frequencies_hz'])
    path = tmp_path / 'bad.modes.yaml'
    path.write_text(yaml.safe_dump(source))
    with pytest.raises(FieldError) as info:
        load_modes(path)
    assert info.value.field == f'{path}:frequencies_hz'


@pytest.mark.parametrize(('override', 'field'), [
    ('sensors=[{name: far, x: 95.0}]', 'sensors[0].x'),     # the imported deck is 70 m long
    ('daf={x: 71.0}', 'daf.x'),
    ('vehicles.0.entry_x=70.0', 'vehicles[0].entry_x'),
])
@pytest.mark.slow
def test_one_deck_check_names_the_field_on_an_imported_deck(override, field):
    """The deck of imported modes is known only once the file is read: the builder runs the same deck
    check the schema runs for a built-in beam."""
    from vbi_twin.scenario import build

    scenario = load_scenario(CONFIG / 'three_span_imported.yaml', [override])   # valid as a file
    with pytest.raises(FieldError) as info:
        build(scenario)
    assert info.value.field == field


def test_the_beam_deck_check_runs_at_validation_and_reports_every_problem():
    from vbi_twin.scenario import apply_overrides, find_problems, read_mapping

    path = CONFIG / 'lab_beam.yaml'
    with pytest.raises(FieldError) as info:
        load_scenario(path, ['sensors.0.x=5'])
    assert info.value.field == 'sensors[0].x' and 'must be in [0, 2.16] m (got 5)' in info.value.message
    data = apply_overrides(read_mapping(path), ['sensors.0.x=5', 'sensors.1.y=0.5', 'daf.x=9'])
    assert [p.field for p in find_problems(data, CONFIG)] == ['sensors[0].x', 'sensors[1].y', 'daf.x']


def test_road_interpolation_is_checked_with_the_scenario(tmp_path):
    road = tmp_path / 'ramp.csv'
    road.write_text('x_m,r_m\n0,0\n0.4,0\n0.6,0.001\n2.16,0.001\n')
    ok = load_scenario(CONFIG / 'lab_beam.yaml', [f'road={{type: file, file: {road}}}'])
    assert ok.road.interpolation == 'linear'                      # corner points are meant as corners
    with pytest.raises(FieldError) as info:
        load_scenario(CONFIG / 'lab_beam.yaml', [f'road={{type: file, file: {road}, interpolation: spline}}'])
    assert info.value.field == 'road.interpolation' and 'pchip' in info.value.message
