"""Sweep grid expansion, deterministic row ids / seeds, chunk planning and option parsing."""

import pytest

from vbi_twin.errors import FieldError
from vbi_twin.sweep.grid import (
    SweepGrid,
    derive_profile_seed,
    expand,
    parse_road_classes,
    parse_seeds,
    parse_speeds,
    parse_vehicles,
)
from vbi_twin.sweep.runner import plan_chunks


def test_expansion_covers_the_product_in_grid_order():
    grid = SweepGrid(speeds=(10.0, 20.0, 30.0), road_classes=('A', 'B'), seeds=(0, 1), vehicles=('v1', 'v2'))
    rows = expand(grid, 'fp')
    assert len(rows) == grid.n_rows == 3 * 2 * 2 * 2
    combos = {(r.vehicle, r.road_class, r.seed, r.speed) for r in rows}
    assert len(combos) == 24
    # speed varies fastest, then seed, then road class, then vehicle
    assert [r.speed for r in rows[:3]] == [10.0, 20.0, 30.0]
    assert (rows[3].seed, rows[3].speed) == (1, 10.0)
    assert rows[6].road_class == 'B' and rows[12].vehicle == 'v2'
    assert [r.index for r in rows] == list(range(24))


def test_row_ids_are_deterministic_unique_and_depend_on_the_scenario():
    grid = SweepGrid(speeds=(1.0, 2.0), road_classes=('A', 'C'), seeds=(0, 5))
    a, b = expand(grid, 'fp'), expand(grid, 'fp')
    assert [r.row_id for r in a] == [r.row_id for r in b]
    assert len({r.row_id for r in a}) == len(a)
    other = expand(grid, 'another-scenario')
    assert not {r.row_id for r in a} & {r.row_id for r in other}


def test_profile_seed_is_common_across_speeds_and_vehicles_but_not_classes_or_seeds():
    grid = SweepGrid(speeds=(5.0, 6.0), road_classes=('A', 'B'), seeds=(0, 1), vehicles=(None, 'x'))
    rows = expand(grid, 'fp')
    by_key: dict = {}
    for r in rows:
        by_key.setdefault((r.road_class, r.seed), set()).add(r.profile_seed)
    assert all(len(s) == 1 for s in by_key.values())
    assert len({next(iter(s)) for s in by_key.values()}) == 4
    assert derive_profile_seed('A', 3) == derive_profile_seed('A', 3)
    assert 0 <= derive_profile_seed('H', 10**9) < 2**63


def test_chunks_group_by_vehicle_and_class_and_do_not_depend_on_progress():
    grid = SweepGrid(speeds=tuple(float(v) for v in range(1, 8)), road_classes=('A', 'B'), vehicles=('p', 'q'))
    rows = expand(grid, 'fp')
    chunks = plan_chunks(rows, 3)
    assert sorted(r.index for c in chunks for r in c) == list(range(len(rows)))
    for chunk in chunks:
        assert len({r.group_key for r in chunk}) == 1
        assert len(chunk) <= 3
    assert [len(c) for c in chunks] == [3, 3, 1] * 4
    assert plan_chunks(rows, 3) == chunks


def test_parse_speeds_list_and_inclusive_range():
    assert parse_speeds('10, 20.5,30') == (10.0, 20.5, 30.0)
    speeds = parse_speeds('5:30:26')
    assert len(speeds) == 26 and speeds[0] == 5.0 and speeds[-1] == pytest.approx(30.0, abs=1e-12)
    assert parse_speeds('7:7:1') == (7.0,)


@pytest.mark.parametrize('text, fragment', [
    ('', 'empty'), ('10,abc', "'abc' is not a number"), ('0,10', 'in [0.001, 10000] m/s'),
    ('-5', 'in [0.001, 10000] m/s'), ('0.5,1e-9', 'got 1e-09'), ('0:20:5', 'got 0.0'), ('20000', 'got 20000'),
    ('10,10', 'distinct'), ('1:2', 'START:STOP:COUNT'), ('1:5:0', 'COUNT must be in 1..100000, got 0'),
    ('0.3:0.8:1000000000', 'COUNT must be in 1..100000'), ('nan', 'got nan'),
])
def test_parse_speeds_errors_name_the_option(text, fragment):
    with pytest.raises(FieldError) as err:
        parse_speeds(text)
    assert err.value.field == '--speeds'
    assert fragment in str(err.value)


def test_parse_seeds_count_or_list():
    assert parse_seeds(None) == (0,)
    assert parse_seeds('4') == (0, 1, 2, 3)
    assert parse_seeds('3,7,11') == (3, 7, 11)
    for bad in ('0', '-1,2', 'x', '2,2'):
        with pytest.raises(FieldError, match='--seeds'):
            parse_seeds(bad)


def test_parse_road_classes_and_vehicles():
    assert parse_road_classes(None) == (None,)
    assert parse_road_classes('a,B,smooth') == ('A', 'B', 'smooth')
    with pytest.raises(FieldError, match='A-H'):
        parse_road_classes('A,Z')
    assert parse_vehicles('lab_vehicle,other') == ('lab_vehicle', 'other')
    with pytest.raises(FieldError, match='distinct'):
        parse_vehicles('a,a')
