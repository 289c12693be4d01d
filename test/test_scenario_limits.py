"""Scenario input at its limits: parser attacks, duplicate keys, large inputs, misleading errors.

Each test reproduces one way a scenario used to fail (a traceback, exit 1, a silently ignored value,
quadratic time) and checks the refusal names the field, in one line, in bounded time.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
import yaml

from vbi_twin.cli import main
from vbi_twin.errors import FieldError
from vbi_twin.scenario import build, find_problems, load_scenario, parse_override, read_mapping
from vbi_twin.scenario.yaml_input import ALIAS_BUDGET, MAX_DEPTH, load_yaml

CONFIG = Path(__file__).resolve().parent.parent / 'config'
LAB = CONFIG / 'lab_beam.yaml'


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def lab_text() -> str:
    """The lab scenario's text without its description (tests append their own)."""
    return re.sub(r'description: >-\n(  .*\n)+', '', LAB.read_text(encoding='utf-8'))


# ------------------------------------------------------------------------------------------ YAML attacks

def billion_laughs(levels: int = 9) -> str:
    """Nested aliases: ``levels`` lists of nine aliases to the list before (9**levels leaves, ~2 KB)."""
    lines = ['l0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]']
    for k in range(1, levels + 1):
        lines.append(f'l{k}: &l{k} [' + ', '.join([f'*l{k - 1}'] * 9) + ']')
    return '\n'.join(lines) + '\n'


def test_nested_aliases_are_refused_quickly(tmp_path, capsys):
    # 9**9 = 387 million leaves behind 1.5 KB: refused while composing, long before any expansion
    # (before, the validation message's repr of the description expanded them: minutes and gigabytes)
    laughs = ''.join(f'  {line}\n' for line in billion_laughs().splitlines())
    path = tmp_path / 'laughs.yaml'
    path.write_text(lab_text() + 'description:\n' + laughs)
    t0 = time.perf_counter()
    code, out, err = run_cli(capsys, 'validate', path)
    elapsed = time.perf_counter() - t0
    assert code == 2 and out == '' and err.count('\n') == 1
    assert err.startswith('error: description.l')
    assert f'aliases expand to more than {ALIAS_BUDGET} nodes' in err
    assert elapsed < 5.0


def test_a_few_aliases_still_work(tmp_path):
    # anchors are ordinary YAML: one section for both supports' springs is fine
    text = lab_text().replace('- {kind: rotational_spring, k_rot: 1656.0}   # N·m/rad (estimate: f1 = 4.58 Hz)',
                              '- &bolted {kind: rotational_spring, k_rot: 1656.0}', 1)
    text = text.replace('    - {kind: rotational_spring, k_rot: 1656.0}\n', '    - *bolted\n', 1)
    path = tmp_path / 'anchors.yaml'
    path.write_text(text)
    scenario = load_scenario(path)
    assert scenario.bridge.supports[0] == scenario.bridge.supports[1]
    assert scenario.bridge.supports[1].k_rot == 1656.0


@pytest.mark.slow
@pytest.mark.parametrize('flow', [True, False], ids=['flow', 'block'])
def test_deep_nesting_is_refused_not_recursion(tmp_path, capsys, flow):
    depth = 5000          # plain yaml.safe_load plus validation raised RecursionError (exit 1)
    if flow:
        nested = '[' * depth + ']' * depth
        text = lab_text() + f'description: {nested}\n'
    else:
        text = lab_text() + 'description:\n' + ''.join(f'{" " * (i + 1)}- \n' for i in range(depth)).rstrip() + ' x\n'
    path = tmp_path / 'deep.yaml'
    path.write_text(text)
    code, out, err = run_cli(capsys, 'validate', path)
    assert code == 2 and err.count('\n') == 1 and 'Traceback' not in err
    assert f'nested deeper than {MAX_DEPTH} levels' in err
    assert err.startswith('error: description[0][0]')


@pytest.mark.slow
def test_deep_nesting_in_a_set_value_and_in_its_key():
    with pytest.raises(FieldError, match='nested deeper'):
        parse_override('description=' + '[' * 3000 + ']' * 3000)
    with pytest.raises(FieldError, match='parts; at most'):
        parse_override('.'.join(['a'] * 3000) + '=1')


def test_alias_pointing_into_a_deep_node_counts_its_depth(tmp_path):
    # an alias at depth 30 naming a node 30 levels deep makes 60 levels once expanded
    inner = '[' * 30 + ']' * 30
    outer = '[' * 30 + '*d' + ']' * 30
    with pytest.raises(FieldError, match='alias \\*d nests deeper'):
        load_yaml(f'a: &d {inner}\nb: {outer}\n', 'scenario', 'test')


# ------------------------------------------------------------------------------------------ duplicate keys

def test_duplicate_key_in_a_file_names_the_key_and_both_lines(tmp_path, capsys):
    text = lab_text().replace('    speed: 0.5                 # m/s\n',
                              '    speed: 0.5\n    accel: 0\n    speed: 0.9\n')
    path = tmp_path / 'dup.yaml'
    path.write_text(text)
    lines = text.splitlines()
    first = next(i for i, line in enumerate(lines) if line.strip() == 'speed: 0.5') + 1
    code, _, err = run_cli(capsys, 'validate', path)
    assert code == 2 and err.count('\n') == 1
    assert err.startswith('error: vehicles[0].speed: ')
    assert f"duplicate key 'speed' (lines {first} and {first + 2})" in err
    # before, yaml.safe_load kept the later value silently
    assert yaml.safe_load(text)['vehicles'][0]['speed'] == 0.9


def test_duplicate_top_level_key_and_flow_mapping(tmp_path):
    path = tmp_path / 'dup_top.yaml'
    path.write_text(lab_text() + 'road: {type: smooth}\n')
    with pytest.raises(FieldError) as info:
        read_mapping(path)
    assert info.value.field == 'road' and 'duplicate key' in info.value.message
    path.write_text(lab_text().replace('{name: midspan, x: 1.08, y: 0.0}', '{name: midspan, x: 1.08, x: 0.1}'))
    with pytest.raises(FieldError) as info:
        read_mapping(path)
    assert info.value.field == 'sensors[1].x' and 'columns' in info.value.message


def test_duplicate_key_in_a_set_mapping(capsys):
    code, _, err = run_cli(capsys, 'validate', LAB, '--set', 'road={type: iso8608, class: A, class: H}')
    assert code == 2 and err.count('\n') == 1
    assert err.startswith("error: road.class: the value: duplicate key 'class' (line 1, columns 17 and 27)")


def test_merge_keys_may_override_what_they_merge(tmp_path):
    text = lab_text().replace('modes:\n', 'base: &base {type: none}\nmodes:\n', 1)
    text = text.replace('  damping: {type: none}        # the paper neglects damping in the lab case',
                        '  damping:\n    <<: *base\n    type: none')
    mapping = yaml.safe_load(text)
    del mapping['base']
    assert mapping['modes']['damping'] == {'type': 'none'}
    path = tmp_path / 'merge.yaml'
    path.write_text(text)
    assert read_mapping(path)['modes']['damping'] == {'type': 'none'}


# ------------------------------------------------------------------------------------------ large inputs

def _with_sensors(n: int) -> dict:
    data = read_mapping(LAB)
    data['sensors'] = [{'name': f's{i}', 'x': 2.16 * i / n} for i in range(n)]
    return data


@pytest.mark.slow
def test_sensor_duplicate_check_is_linear():
    # 100,000 sensors took more than 120 s (each name compared with every earlier one)
    data = _with_sensors(100_000)
    t0 = time.perf_counter()
    assert find_problems(data, CONFIG) == []
    elapsed = time.perf_counter() - t0
    assert elapsed < 20.0, elapsed
    data['sensors'][-1]['name'] = 's7'
    problems = find_problems(data, CONFIG)
    assert [p.field for p in problems] == ['sensors[99999].name']
    assert problems[0].message == "duplicate sensor name 's7' (also sensors[7])"


def test_duplicate_vehicle_name_names_both():
    data = read_mapping(LAB)
    data['vehicles'].append(dict(data['vehicles'][0], entry_time=2.0))
    problems = find_problems(data, CONFIG)
    assert [str(p) for p in problems] == ["vehicles[1].name: duplicate vehicle name 'lab_vehicle' (also vehicles[0])"]


# ------------------------------------------------------------------------------------------ misleading errors

def test_missing_modes_file_is_the_only_error(tmp_path, capsys):
    path = tmp_path / 'imported.yaml'
    path.write_text('bridge: {type: imported, file: nope.yaml}\n'
                    'vehicles: [{type: moving_force, loads: [1000], speed: 10}]\n')
    code, _, err = run_cli(capsys, 'validate', path)
    assert code == 2
    assert err.count('\n') == 1, err             # no second, false complaint about modes.damping.type
    assert err.startswith('error: bridge.file: no such file')


def test_corrupt_modes_file_is_one_line(tmp_path, capsys):
    (tmp_path / 'modes').mkdir()
    scenario = tmp_path / 'three_span.yaml'
    scenario.write_text((CONFIG / 'three_span_imported.yaml').read_text(encoding='utf-8'))
    original = (CONFIG / 'modes' / 'three_span_girder.modes.yaml').read_text(encoding='utf-8')
    (tmp_path / 'modes' / 'three_span_girder.modes.yaml').write_text(original[:3000])     # cut mid-list
    code, _, err = run_cli(capsys, 'validate', scenario)
    assert code == 2 and err.count('\n') == 1, err                # was 4 lines of PyYAML context
    assert err.startswith('error: bridge.file: ') and 'YAML syntax error at line' in err


@pytest.mark.parametrize('content, message', [
    ('', 'is empty: it needs a header line'),
    ('x,r\n', 'has 0 data row(s) after its header; at least 4'),
    ('x,r\n0,0\n1,0\n1,0\n2.2,0\n', 'line 4: x = 1 m does not increase'),
    ('x,r\n0,0\n1,0\n1.5,abc\n2.2,0\n', "line 4: 'abc' is not a number"),
    ('x,r\n0,0\n1,0,3\n', 'line 3: 3 columns, the rows before have 2'),
], ids=['empty', 'header-only', 'not-increasing', 'text', 'ragged'])
def test_bad_road_csv_is_one_clear_line(tmp_path, capsys, content, message):
    road = tmp_path / 'road.csv'
    road.write_text(content)
    code, _, err = run_cli(capsys, 'validate', LAB, '--no-build', '--set', f'road={{type: file, file: {road}}}')
    assert code == 2 and err.count('\n') == 1, err               # was a numpy warning and a reshape error
    assert err.startswith('error: road.file: ') and message in err


def test_road_file_covering_part_of_the_deck_is_refused(tmp_path, capsys):
    road = tmp_path / 'part.csv'
    road.write_text('x,r\n0,0\n0.1,0.0002\n0.3,-0.0001\n0.5,0\n')      # 0–0.5 m of the 2.16 m deck
    code, _, err = run_cli(capsys, 'validate', LAB, '--no-build', '--set', f'road={{type: file, file: {road}}}')
    assert code == 2
    assert 'covers x = 0 to 0.5 m but the deck runs from 0 to 2.16 m: 0.5 to 2.16 m would be flat' in err
    road.write_text('x,r\n-0.5,0\n0.1,0.0002\n1.3,-0.0001\n2.5,0\n')
    assert load_scenario(LAB, [f'road={{type: file, file: {road}}}']).road.file_info.n_rows == 4


@pytest.mark.slow
def test_road_file_coverage_of_an_imported_deck_is_checked_at_build(tmp_path):
    road = tmp_path / 'part.csv'
    road.write_text('x,r\n0,0\n10,0.001\n20,0\n30,0\n')                # the imported girder is 70 m long
    scenario = load_scenario(CONFIG / 'three_span_imported.yaml', [f'road={{type: file, file: {road}}}'])
    with pytest.raises(FieldError, match='30 to 70 m would be flat') as info:
        build(scenario)
    assert info.value.field == 'road.file'


def test_road_tracks_must_match_the_columns(tmp_path):
    road = tmp_path / 'two.csv'
    road.write_text('x,left,right\n0,0,0\n1,0,0\n2,0,0\n2.16,0,0\n')
    with pytest.raises(FieldError) as info:
        load_scenario(LAB, [f'road={{type: file, file: {road}}}'])
    assert info.value.field == 'road.tracks_y' and 'has 2 elevation column(s)' in info.value.message
    assert load_scenario(LAB, [f'road={{type: file, file: {road}, tracks_y: [-0.04, 0.04]}}']).road.tracks_y


def test_nearly_free_beam_blames_the_supports_not_the_damping(capsys):
    springs = 'bridge.supports=[{kind: vertical_spring, k_vert: 1e-12}, {kind: vertical_spring, k_vert: 1e-12}]'
    code, _, err = run_cli(capsys, 'validate', LAB, '--set', springs,
                           '--set', 'modes.damping={type: rayleigh, ratios: [0.01, 0.02]}')
    assert code == 2 and err.count('\n') == 1
    assert err.startswith('error: bridge.supports: the beam is (nearly) a mechanism'), err


# ------------------------------------------------------------------------------------------ extreme values

@pytest.mark.parametrize('override, field', [
    ('bridge.section.E=1e308', 'bridge.section.E'),               # was ZeroDivisionError, exit 1
    ('bridge.section.rho=1e-300', 'bridge.section.rho'),          # was ZeroDivisionError, exit 1
    ('vehicles.0.speed=1e9', 'vehicles[0].speed'),                # was "response is identically zero"
    ('vehicles.0.mass=1e300', 'vehicles[0].mass'),
    ('vehicles.0.accel=1e300', 'vehicles[0].accel'),
    ('simulation.duration=1e300', 'simulation.duration'),
], ids=lambda v: v if '=' in v else None)
@pytest.mark.slow
def test_extreme_values_are_refused_by_validate_too(capsys, override, field):
    base = CONFIG / 'lin_trethewey_1990_undamped.yaml'
    for command in (['validate', '--no-build'], ['validate'], ['simulate']):
        code, out, err = run_cli(capsys, command[0], base, *command[1:], '--set', override)
        assert code == 2 and err.count('\n') == 1, (command, err)
        assert err.startswith(f'error: {field}: must be in '), err


@pytest.mark.parametrize('scenario, overrides, field', [
    # was "response is identically zero" (exit 1) while validate said ok
    (CONFIG / 'lin_trethewey_1990_undamped.yaml',
     ['vehicles.0={type: moving_force, loads: [43.2], speed: 100}', 'simulation.dt=10'], 'simulation.dt'),
    (LAB, ['vehicles.0.speed=9000'], 'vehicles[0].speed'),        # in range, but 0.24 ms on the deck
    (LAB, ['simulation.duration=1e-5'], 'simulation.duration'),
], ids=['dt', 'speed', 'duration'])
def test_too_few_steps_are_refused_naming_the_field(capsys, scenario, overrides, field):
    code, _, err = run_cli(capsys, 'validate', scenario, *[a for o in overrides for a in ('--set', o)])
    assert code == 2 and err.count('\n') == 1
    assert err.startswith(f'error: {field}: the crossing lasts '), err
    assert 'at least 10 are needed' in err


@pytest.mark.slow
def test_no_vehicle_on_the_deck_is_an_input_error(capsys):
    code, _, err = run_cli(capsys, 'validate', LAB, '--set', 'vehicles.0.entry_time=100',
                           '--set', 'simulation.duration=5')
    assert code == 2 and err.startswith('error: simulation.duration: no vehicle is on the deck'), err


def test_tiny_sweep_speed_is_refused_not_floating_point_error(tmp_path, capsys):
    code, _, err = run_cli(capsys, 'sweep', LAB, '--speeds', '1e-9', '--out', tmp_path / 'T.csv')
    assert code == 2 and err.count('\n') == 1, err                # was FloatingPointError, exit 1
    assert err.startswith('error: --speeds: ') and 'must be in [0.001, 10000] m/s' in err and '1e-09' in err


def test_rayleigh_fit_with_negative_damping_is_refused(capsys):
    # ζ = 0.16 at mode 1 and 0.02 at mode 2: the fitted β < 0 gives mode 3 negative damping, and the
    # crossing diverged (exit 1, "non-finite state") instead of naming the input
    code, _, err = run_cli(capsys, 'validate', CONFIG / 'lin_trethewey_1990_damped.yaml',
                           '--set', 'modes.damping.ratios=[0.16, 0.02]')
    assert code == 2 and err.count('\n') == 1
    assert err.startswith('error: modes.damping: gives mode 3 ('), err
    assert 'rayleigh with ratios 0.16, 0.02' in err
