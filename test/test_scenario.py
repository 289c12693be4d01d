"""Scenario files: validation errors name the field and range, overrides, building, shipped configs.

Physical facts checked: the Lin & Trethewey vehicle's axle loads split by the lever rule, the beam's
fundamental against the Euler–Bernoulli closed form, the quasi-static midspan deflection against the
simply supported beam influence line, the crossing time, symmetry of DAC about midspan, zero torsion
participation under a centred load, and the paper's Tab. 3 DAF at 103.8 m/s.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.errors import FieldError
from vbi_twin.scenario import (
    apply_overrides,
    build,
    load_scenario,
    parse_override,
    read_mapping,
    run,
    scenario_from_mapping,
    speed_override,
    write_scenario,
)

CONFIG = Path(__file__).resolve().parent.parent / 'config'
LT_UNDAMPED = CONFIG / 'lin_trethewey_1990_undamped.yaml'
LT_DAMPED = CONFIG / 'lin_trethewey_1990_damped.yaml'
LAB = CONFIG / 'lab_beam.yaml'
THREE_SPAN = CONFIG / 'three_span_imported.yaml'

# paper Tab. 1 (as read in docs/paper.md)
L_LT, E_LT, I_LT, RHO_LT, A_LT = 1.1938, 10.48e10, 0.9448e-5, 2960.2, 0.51e-2
MV, A1, A2, G_LT = 4.4025, 0.348, 0.371, 9.8


@pytest.mark.parametrize('path', [LT_UNDAMPED, LT_DAMPED, LAB, THREE_SPAN], ids=lambda p: p.stem)
def test_shipped_scenarios_validate(path):
    scenario = load_scenario(path)
    assert scenario.name == path.stem
    assert scenario.vehicles


def test_lin_trethewey_values_follow_errata():
    s = load_scenario(LT_UNDAMPED)
    p = s.vehicles[0].params
    assert (p['k_rear'], p['k_front']) == (2.164e6, 1.803e6)
    assert (p['a_rear'], p['a_front'], p['mass'], p['pitch_inertia']) == (A1, A2, MV, 0.56825)
    assert s.vehicles[0].speed == 103.8 and s.simulation.gravity == G_LT
    d = load_scenario(LT_DAMPED)
    assert d.modes.damping.type == 'rayleigh' and d.modes.damping.ratios == (0.02, 0.05)
    assert d.modes.damping.modes == (0, 1)
    assert (d.vehicles[0].params['c_rear'], d.vehicles[0].params['c_front']) == (88.68, 78.41)


def test_lin_trethewey_build_matches_closed_forms():
    built = build(load_scenario(LT_UNDAMPED))
    vehicle = built.traffic.vehicles[0]
    # static axle loads by the lever rule: rear carries W·a2/(a1+a2)
    weight = MV * G_LT
    np.testing.assert_allclose(vehicle.static_load, [weight * A2 / (A1 + A2), weight * A1 / (A1 + A2)], rtol=1e-12)
    # Euler–Bernoulli simply supported fundamental, f1 = π/(2L²)·sqrt(EI/ρA); 20 Hermite elements: < 1e-5
    f1 = math.pi / (2 * L_LT**2) * math.sqrt(E_LT * I_LT / (RHO_LT * A_LT))
    assert built.bridge.frequencies_hz[0] == pytest.approx(f1, rel=1e-5)
    # the crossing lasts until the rear contact leaves: (L + a1 + a2)/v
    assert built.duration == pytest.approx((L_LT + A1 + A2) / 103.8, rel=1e-12)
    assert built.daf_point == (pytest.approx(L_LT / 2), 0.0)


def test_lin_trethewey_daf_at_103_8_within_half_percent_of_tab3():
    outcome = run(build(load_scenario(LT_UNDAMPED)))
    assert outcome.daf == pytest.approx(1.246, rel=0.005)
    assert outcome.result.converged
    # quasi-static midspan deflection: two axle loads on the simply supported influence line,
    # δ(a) = a (3L² − 4a²)/(48 EI) per newton for a load at a ≤ L/2 (symmetric beyond)
    P_rear, P_front = outcome.built.traffic.vehicles[0].static_load
    front = np.linspace(0.0, L_LT + A1 + A2, 200_001)
    rear = front - (A1 + A2)

    def influence(a):
        a = np.where(a > L_LT / 2, L_LT - a, a)
        return np.where((a >= 0), a * (3 * L_LT**2 - 4 * a**2) / (48 * E_LT * I_LT), 0.0)

    static_peak = np.max(P_rear * influence(rear) + P_front * influence(front))
    assert outcome.max_static_m == pytest.approx(static_peak, rel=1e-5)
    # DAC is 1 at the reference point and symmetric about midspan on a symmetric beam
    f = outcome.field
    k = int(np.argmin(np.abs(f.x - L_LT / 2)))
    assert f.dac[k] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(f.dac, f.dac[::-1], rtol=1e-9, atol=1e-12)
    assert f.corrected_daf[k] == pytest.approx(outcome.daf, rel=1e-12)


@pytest.mark.slow
def test_speed_override_sets_every_vehicle_before_validation():
    scenario = load_scenario(THREE_SPAN, [speed_override(12.5)])
    assert [v['speed'] for v in scenario.data['vehicles']] == [12.5, 12.5]      # the mapping says it too
    assert [p.speed for p in build(scenario).traffic.paths] == [12.5, 12.5]
    refined = load_scenario(THREE_SPAN, [speed_override(12.5), 'vehicles.1.speed=9'])
    assert [v.speed for v in refined.vehicles] == [12.5, 9.0]
    with pytest.raises(FieldError) as info:
        load_scenario(LT_UNDAMPED, [speed_override(-1.0)])
    assert info.value.field == 'vehicles[0].speed' and 'm/s' in info.value.message


@pytest.mark.slow
def test_lab_beam_frequencies_and_mps_selection():
    built = build(load_scenario(LAB))
    f = built.all_modes.frequencies_hz
    # rotational springs: between pinned (2.997 Hz) and clamped (6.79 Hz), estimate tuned to 4.58 Hz measured
    assert f[0] == pytest.approx(4.58, rel=0.01)
    part = built.participation
    assert part is not None
    sel = built.selected
    assert 0 in sel
    assert part.mps[sel].sum() >= 0.995 - 1e-12
    # dropping any selected mode goes below the threshold (fewest modes)
    assert part.mps[sel].sum() - part.mps[sel].min() < 0.995
    # a centred vehicle does not excite torsion (symmetry): torsion shares vanish
    torsion = np.array([k == 'torsion' for k in built.all_modes.kind])
    assert torsion.any()
    assert part.mps[torsion].max() < 1e-10
    eccentric = build(load_scenario(LAB, ['vehicles.0.y=0.05']))
    assert eccentric.participation.mps[torsion].max() > 1e-4


@pytest.mark.slow
def test_imported_scenario_reference_point_defaults_to_longest_span():
    built = build(load_scenario(THREE_SPAN, ['daf=null']))
    assert built.beam is None
    assert built.deck_length == pytest.approx(70.0)
    assert built.daf_point == (pytest.approx(35.0), 0.0)
    assert len(built.traffic.vehicles) == 2


# --------------------------------------------------------------------------------------------------
# validation errors: the dotted field and the allowed range

BAD_INPUTS = [
    (LT_UNDAMPED, 'vehicles.0.speed=-3', 'vehicles[0].speed', 'must be in [0.001, 10000] m/s (got -3)'),
    (LT_UNDAMPED, 'vehicles.0.sped=3', 'vehicles[0].sped', "did you mean 'speed'"),
    (LT_UNDAMPED, 'vehicles.0.k_rear=0', 'vehicles[0].k_rear', 'must be in [0.001, 1e+12] N/m (got 0)'),
    (LT_UNDAMPED, 'vehicles.0.type=bus', 'vehicles[0].type', 'must be one of moving_force'),
    (LT_UNDAMPED, 'vehicle=[]', 'vehicle', "did you mean 'vehicles'"),
    (LT_UNDAMPED, 'bridge.section.E=0', 'bridge.section.E', 'must be in [1000, 1e+13] Pa (got 0)'),
    (LT_UNDAMPED, 'bridge.section.nu=0.7', 'bridge.section.nu', 'must be in (-1, 0.5] (got 0.7)'),
    (LT_UNDAMPED, 'bridge.supports.0=hinge', 'bridge.supports[0].kind', 'must be one of pinned, roller'),
    (LT_UNDAMPED, 'bridge.supports=[pinned]', 'bridge.supports', 'needs one support per span end: 2'),
    (LT_UNDAMPED, 'bridge.elements_per_span=0', 'bridge.elements_per_span', 'an integer in [1, 100000] (got 0)'),
    (LT_UNDAMPED, 'bridge.type=truss', 'bridge.type', 'must be one of beam, imported'),
    (LT_UNDAMPED, 'simulation.dt=0', 'simulation.dt', 'must be in (0, 10] s (got 0)'),
    (LT_UNDAMPED, 'simulation.duration=-1', 'simulation.duration', 'must be in (0, 1e+07] s (or auto)'),
    (LT_UNDAMPED, 'simulation.max_iter=0', 'simulation.max_iter', 'an integer in [1, 1000] (got 0)'),
    (LT_UNDAMPED, 'simulation.steps_per_period=10', 'simulation.steps_per_period', 'either dt or'),
    (LT_UNDAMPED, 'road.type=iso8608', 'road.class', 'is required'),
    (LT_UNDAMPED, 'road={type: iso8608, class: Z}', 'road.class', 'must be one of A, B, C'),
    (LT_UNDAMPED, 'modes.threshold=0.9', 'modes.threshold', 'applies to selection mps only'),
    (LAB, 'modes.threshold=1.5', 'modes.threshold', 'must be in (0, 1] (got 1.5)'),
    (LAB, 'modes.count=0', 'modes.count', 'an integer in [1, 100000] (got 0)'),
    (LAB, 'modes.damping={type: rayleigh, ratios: [0.02]}', 'modes.damping.ratios', 'at least 2'),
    (LAB, 'modes.damping={type: modal, ratios: 1.2}', 'modes.damping.ratios', 'must be in [0, 1)'),
    (LAB, 'bridge.supports.0.k_rot=-1', 'bridge.supports[0].k_rot', 'must be in [0, 1e+15] N·m/rad'),
    (LAB, 'bridge.supports.0.k_vert=1', 'bridge.supports[0].k_vert', 'applies to kind vertical_spring only'),
    (LAB, 'sensors.0.x=5', 'sensors[0].x', 'must be in [0, 2.16] m (got 5)'),
    (LAB, 'sensors.1.name=quarter_span', 'sensors[1].name', 'duplicate sensor name'),
    (LAB, 'sensors.0.name=Quarter-Span', 'sensors[0].name', 'must match [a-z][a-z0-9_]*'),
    (LAB, 'vehicles.0.y=0.5', 'vehicles[0].y', 'must be in [-0.1, 0.1] m'),
    (LAB, 'daf.x=3', 'daf.x', 'must be in [0, 2.16] m (got 3)'),
    (THREE_SPAN, 'vehicles.1.x_offsets=[0.0]', 'vehicles[1].x_offsets', 'one value per load (2)'),
    (THREE_SPAN, 'bridge.file=missing.yaml', 'bridge.file', 'no such file'),
    (THREE_SPAN, 'modes.count=99', 'modes.count', 'must be <= 12'),
]


@pytest.mark.parametrize(('path', 'override', 'field', 'text'), BAD_INPUTS,
                         ids=[b[1].split('=')[0] + '@' + b[0].stem[:8] for b in BAD_INPUTS])
def test_bad_input_names_field_and_range(path, override, field, text):
    with pytest.raises(FieldError) as info:
        build(load_scenario(path, [override]))
    error = info.value
    assert error.field == field
    assert text in error.message
    assert str(error) == f'{field}: {error.message}'
    assert '\n' not in str(error)


@pytest.mark.slow
def test_vehicle_that_stops_on_the_deck_needs_a_duration():
    with pytest.raises(FieldError) as info:
        build(load_scenario(LAB, ['vehicles.0.accel=-0.1']))
    assert info.value.field == 'vehicles[0].accel'
    ok = build(load_scenario(LAB, ['vehicles.0.accel=-0.1', 'simulation.duration=3']))
    assert ok.duration == 3.0


def test_yaml_syntax_error_and_missing_file(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('bridge: {type: beam\nvehicles: [\n')
    with pytest.raises(FieldError, match='YAML syntax error at line'):
        load_scenario(bad)
    with pytest.raises(FieldError, match='no such file'):
        load_scenario(tmp_path / 'nope.yaml')
    (tmp_path / 'list.yaml').write_text('- 1\n- 2\n')
    with pytest.raises(FieldError, match='must hold a mapping'):
        load_scenario(tmp_path / 'list.yaml')


# --------------------------------------------------------------------------------------------------
# overrides

def test_parse_override_values_are_yaml():
    assert parse_override('vehicles.0.speed=2.5') == (['vehicles', 0, 'speed'], 2.5)
    assert parse_override('vehicles[1].name=car') == (['vehicles', 1, 'name'], 'car')
    assert parse_override('simulation.dt=1e-5') == (['simulation', 'dt'], 1e-5)   # YAML 1.1 string → float
    assert parse_override('modes.list=[1, 3]') == (['modes', 'list'], [1, 3])
    assert parse_override('daf=null') == (['daf'], None)
    with pytest.raises(FieldError, match='dotted.key=value'):
        parse_override('vehicles.0.speed')
    with pytest.raises(FieldError, match='dotted names'):
        parse_override('vehicles..speed=1')


def test_apply_overrides_list_index_new_keys_and_removal():
    data = read_mapping(LAB)
    out = apply_overrides(data, ['vehicles.0.speed=2', 'road=null', 'road.type=iso8608', 'road.class=c',
                                 'sensors.2={name: three_quarter, x: 1.62}', 'daf=null'])
    assert out['vehicles'][0]['speed'] == 2
    assert out['road'] == {'type': 'iso8608', 'class': 'c'}
    assert out['sensors'][2] == {'name': 'three_quarter', 'x': 1.62}
    assert 'daf' not in out
    assert data['vehicles'][0]['speed'] == 0.5          # the original is untouched
    scenario = scenario_from_mapping(out, base_dir=CONFIG)
    assert scenario.vehicles[0].speed == 2.0 and scenario.road.road_class == 'C'
    assert [s.name for s in scenario.sensors] == ['quarter_span', 'midspan', 'three_quarter']
    with pytest.raises(FieldError) as info:
        apply_overrides(data, ['vehicles.3.speed=1'])
    assert info.value.field == 'vehicles[3]' and 'list index must be in [0, 0]' in info.value.message
    with pytest.raises(FieldError, match='is a value'):
        apply_overrides(data, ['name.first=x'])


def test_loaded_override_reaches_the_model():
    built = build(load_scenario(LT_UNDAMPED, ['vehicles[0].speed=334.8', 'modes.count=4']))
    assert built.traffic.paths[0].speed == 334.8
    assert built.bridge.n_modes == 4


def test_write_scenario_round_trip(tmp_path):
    original = load_scenario(LAB, ['vehicles.0.speed=0.75'])
    target = write_scenario(original.data, tmp_path / 'sub' / 'copy.yaml')
    assert target.is_file() and not list(target.parent.glob('.*tmp'))
    again = load_scenario(target)
    assert again.vehicles == original.vehicles
    assert again.bridge == original.bridge
    assert again.sensors == original.sensors


# --------------------------------------------------------------------------------------------------
# the schema document stays in step with the code

DOC = Path(__file__).resolve().parent.parent / 'docs' / 'scenario.md'


def test_docs_name_every_vehicle_type_and_parameter():
    from vbi_twin.scenario.schema import DAMPING_TYPES, ROAD_TYPES, SUPPORT_KINDS, VEHICLE_PARAMS
    text = DOC.read_text(encoding='utf-8')
    for kind, table in VEHICLE_PARAMS.items():
        assert f'`{kind}`' in text, kind
        for name in table:
            assert f'`{name}`' in text, f'{kind}.{name}'
    for word in (*DAMPING_TYPES, *ROAD_TYPES, *SUPPORT_KINDS):
        assert f'`{word}`' in text, word


def test_docs_minimal_example_runs(tmp_path):
    text = DOC.read_text(encoding='utf-8')
    example = text.split('## A minimal example', 1)[1].split('```yaml', 1)[1].split('```', 1)[0]
    (tmp_path / 'minimal.yaml').write_text(example)
    outcome = run(build(load_scenario(tmp_path / 'minimal.yaml')))
    # a slow sprung mass on a 20 m span: a small dynamic increment, and the static peak of a single
    # load at midspan, P L³ / (48 EI) with P = m g
    assert 1.0 < outcome.daf < 1.2
    assert outcome.max_static_m == pytest.approx(5000 * 9.80665 * 20.0**3 / (48 * 3.4e10 * 0.9), rel=1e-4)


def test_find_problems_reports_every_section(tmp_path):
    from vbi_twin.scenario import find_problems
    data = apply_overrides(read_mapping(LAB), [
        'colour=red', 'bridge.section.E=-1', 'vehicles.0.speed=0', 'road=null', 'road.type=iso8608',
        'simulation.tol=2'])
    fields = [p.field for p in find_problems(data, CONFIG)]
    assert fields == ['colour', 'bridge.section.E', 'vehicles[0].speed', 'road.class', 'simulation.tol']
    # with a valid bridge the sensors are checked one by one, and cross-field rules last
    data = apply_overrides(read_mapping(LAB), ['sensors.0.x=9', 'sensors.1.y=1'])
    assert [p.field for p in find_problems(data, CONFIG)] == ['sensors[0].x', 'sensors[1].y']
    data = apply_overrides(read_mapping(LAB), ['sensors.1.name=quarter_span'])
    assert [p.field for p in find_problems(data, CONFIG)] == ['sensors[1].name']
    assert find_problems(read_mapping(LAB), CONFIG) == []
