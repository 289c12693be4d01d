"""``vbi-twin sweep``: JSON shape, agreement with a single simulated crossing, grids, table, plot, errors."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vbi_twin.cli.sweep import main as sweep_main
from vbi_twin.sweep.store import COLUMNS, read_table

ROOT = Path(__file__).resolve().parents[1]


def _child_env() -> dict:
    """This environment (OPENBLAS_* settings included) with the source tree first on PYTHONPATH."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
SCENARIO = ROOT / 'config' / 'lin_trethewey_1990_undamped.yaml'
FAST = ['--set', 'simulation.dt=2e-5']   # 50x the benchmark's step: the same model, fewer steps


def cli(*args: str) -> subprocess.CompletedProcess:
    """Run the real command line in a subprocess (``vbi-twin sweep`` when cli.py registers it)."""
    try:
        import vbi_twin.cli  # noqa: F401
        module = 'vbi_twin.cli'
    except ImportError:  # until the product shell's cli.py lands
        module = 'vbi_twin.cli.sweep'
    return subprocess.run([sys.executable, '-m', module, 'sweep', *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, env=_child_env())


@pytest.mark.subprocess
def test_json_has_speeds_and_daf_in_the_given_order():
    proc = cli(str(SCENARIO), '--speeds', '334.8,103.8,502.2', '--json', '--workers', '1', *FAST)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)          # exactly one JSON object, nothing else on stdout
    assert report['speeds'] == [334.8, 103.8, 502.2]
    assert len(report['daf']) == 3 and all(1.0 < d < 2.0 for d in report['daf'])
    assert report['n_rows'] == 3 and report['computed_rows'] == 3 and report['resumed_rows'] == 0
    assert set(report['summary']) >= {'mean', 'std', 'p95', 'exceedance_probability', 'code_daf'}
    assert report['summary']['code_daf'] == pytest.approx(1.33)
    assert [g['speed_mps'] for g in report['by_speed']] == [334.8, 103.8, 502.2]


def test_sweep_row_equals_a_single_simulated_crossing(capsys):
    from vbi_twin.scenario import build, load_scenario, run, speed_override

    speed = 669.6
    assert sweep_main(['sweep', str(SCENARIO), '--speeds', f'{speed},103.8', '--json', '--workers', '1',
                       '--no-progress', *FAST]) == 0
    report = json.loads(capsys.readouterr().out)
    single = run(build(load_scenario(SCENARIO, ['simulation.dt=2e-5', speed_override(speed)])))
    assert report['daf'][0] == pytest.approx(single.daf, rel=1e-12)
    assert report['max_static_m'][0] == pytest.approx(single.max_static_m, rel=1e-12)


@pytest.mark.slow
def test_grid_with_classes_seeds_table_and_plot(tmp_path, capsys):
    out, png = tmp_path / 'grid.parquet', tmp_path / 'daf.png'
    args = ['sweep', str(SCENARIO), '--speeds', '200,400', '--road-classes', 'A,C', '--seeds', '2',
            '--out', str(out), '--plot', str(png), '--json', '--workers', '1', '--no-progress', *FAST]
    assert sweep_main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report['n_rows'] == 8 and len(report['daf']) == 8
    rows = read_table(out)
    assert len(rows) == 8 and list(rows[0]) == list(COLUMNS)
    assert {(r['road_class'], r['seed'], r['speed_mps']) for r in rows} == {
        (c, s, v) for c in 'AC' for s in (0, 1) for v in (200.0, 400.0)}
    assert [r['daf'] for r in rows] == report['daf']
    # roughness matters: the two seeds of class C give different DAFs at the same speed
    c200 = [r['daf'] for r in rows if r['road_class'] == 'C' and r['speed_mps'] == 200.0]
    assert c200[0] != c200[1]
    assert all(math.isfinite(r['daf']) for r in rows)
    assert {g['road_class'] for g in report['by_group']} == {'A', 'C'}
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b'\x89PNG'


@pytest.mark.parametrize('args, fragment', [
    (['--speeds', '0,10'], '--speeds'),
    (['--speeds', '100', '--vehicles', 'no_such_car'], '--vehicles'),
    (['--speeds', '100', '--seeds', '3'], '--seeds'),            # several seeds on a smooth road
    (['--speeds', '100', '--out', 'x.xlsx'], '--out'),
    (['--speeds', '100', '--set', 'simulation.dt=-1'], 'simulation.dt'),
    (['--speeds', '100', '--road-classes', 'Q'], '--road-classes'),
    (['--speeds', '100', '--road-classes', 'smooth', '--seeds', '2'], '--seeds'),
    (['--speeds', '100', '--chunk-size', '0'], '--chunk-size'),
    (['--speeds', '100', '--code-daf', 'nan'], '--code-daf'),
])
def test_bad_input_exits_2_naming_the_field(args, fragment, capsys):
    assert sweep_main(['sweep', str(SCENARIO), '--workers', '1', *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    assert fragment in captured.err and 'Traceback' not in captured.err


def test_missing_scenario_exits_2(capsys):
    assert sweep_main(['sweep', 'no/such/file.yaml', '--speeds', '10']) == 2
    assert 'no such file' in capsys.readouterr().err


@pytest.mark.slow
def test_vehicle_variants_from_the_scenario_and_a_file(tmp_path, capsys):
    from vbi_twin.scenario import build, load_scenario, run

    variant = tmp_path / 'force.yaml'
    variant.write_text('type: moving_force\nloads: [43.14]\n')
    assert sweep_main(['sweep', str(SCENARIO), '--speeds', '300,600', '--vehicles',
                       f'lin_trethewey,force={variant}', '--json', '--workers', '1', '--no-progress', *FAST]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report['grid']['vehicles'] == ['lin_trethewey', 'force']
    assert {g['vehicle'] for g in report['by_group']} == {'lin_trethewey', 'force'}
    half_car, force = report['daf'][:2], report['daf'][2:]
    assert sweep_main(['sweep', str(SCENARIO), '--speeds', '300,600', '--json', '--workers', '1',
                       '--no-progress', *FAST]) == 0
    assert json.loads(capsys.readouterr().out)['daf'] == half_car   # the scenario's own vehicle
    single = run(build(load_scenario(SCENARIO, ['simulation.dt=2e-5', 'vehicles=[{type: moving_force, '
                                                'loads: [43.14], speed: 600.0}]'])))
    assert force[1] == pytest.approx(single.daf, rel=1e-12)
    assert force != half_car


def test_bad_vehicle_files_exit_2(tmp_path, capsys):
    broken = tmp_path / 'broken.yaml'
    broken.write_text('type: moving_force\nloads: [1, 2\n')
    invalid = tmp_path / 'invalid.yaml'
    invalid.write_text('type: moving_force\nloads: [-5]\n')
    for path, fragment in ((broken, '--vehicles'), (invalid, 'loads')):
        assert sweep_main(['sweep', str(SCENARIO), '--speeds', '100', '--vehicles', f'x={path}']) == 2
        err = capsys.readouterr().err
        assert fragment in err and 'Traceback' not in err


def test_rough_road_row_equals_simulate_with_the_derived_seed(capsys):
    from vbi_twin.scenario import build, load_scenario, run, speed_override
    from vbi_twin.sweep.grid import derive_profile_seed

    assert sweep_main(['sweep', str(SCENARIO), '--speeds', '250,500', '--road-classes', 'B', '--seeds', '3,8',
                       '--json', '--workers', '1', '--no-progress', *FAST]) == 0
    report = json.loads(capsys.readouterr().out)
    # grid order: seed 3 at 250, 500, then seed 8 at 250, 500; the last row is (B, seed 8, 500 m/s)
    overrides = ['simulation.dt=2e-5', 'road.type=iso8608', 'road.class=B',
                 f'road.seed={derive_profile_seed("B", 8)}']
    single = run(build(load_scenario(SCENARIO, [*overrides, speed_override(500.0)])))
    assert report['daf'][3] == pytest.approx(single.daf, rel=1e-12)
    assert report['daf'][1] != report['daf'][3]      # another seed, another road


@pytest.mark.slow
def test_bad_input_met_by_a_worker_process_exits_2(capsys):
    # 0.01 m/s at dt = 20 µs needs ~10^7 steps: over the builder's limit, found only inside a worker
    args = ['sweep', str(SCENARIO), '--speeds', '300,0.01', '--chunk-size', '1', '--workers', '2',
            '--no-progress', *FAST]
    assert sweep_main(args) == 2
    err = capsys.readouterr().err
    assert 'simulation.dt' in err and '0.01 m/s' in err and 'Traceback' not in err
