"""The vbi-twin command line: exit codes, one-line errors, one JSON object, output files, plugins."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.cli import app as cli

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / 'config'
LT = str(CONFIG / 'lin_trethewey_1990_undamped.yaml')
LAB = str(CONFIG / 'lab_beam.yaml')


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.subprocess
def test_bad_scenario_value_subprocess_one_line_exit_2_no_traceback():
    proc = subprocess.run([sys.executable, '-m', 'vbi_twin.cli', 'validate', LT, '--set', 'vehicles.0.speed=-3'],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr == 'error: vehicles[0].speed: must be in [0.001, 10000] m/s (got -3)\n'
    assert proc.stdout == ''


@pytest.mark.parametrize(('argv', 'start'), [
    (['validate', LT, '--set', 'bridge.section.E=-1'], 'error: bridge.section.E: must be in [1000, 1e+13] Pa (got -1)'),
    (['simulate', LT, '--set', 'vehicles.0.mas=4'], "error: vehicles[0].mas: unknown key (did you mean 'mass'?)"),
    (['simulate', LT, '--speed', '-2'], 'error: vehicles[0].speed: must be in [0.001, 10000] m/s (got -2)'),
    (['simulate', LT, '--out', 'x.txt'], 'error: --out: must end in .csv or .npz'),
    (['modes', LAB, '--set', 'modes.threshold=2'], 'error: modes.threshold: must be in (0, 1] (got 2)'),
    (['validate', 'no/such/file.yaml'], 'error: scenario: no such file'),
    (['validate', LT, '--set', 'novalue'], 'error: --set novalue: must look like dotted.key=value'),
])
def test_bad_input_exit_2_one_line(capsys, argv, start):
    code, out, err = run_cli(capsys, *argv)
    assert code == 2
    assert out == ''
    assert err.startswith(start)
    assert err.count('\n') == 1 and 'Traceback' not in err


def test_yaml_syntax_error_is_one_line(capsys, tmp_path):
    bad = tmp_path / 'broken.yaml'
    bad.write_text('bridge:\n  type: beam\n   spans: [1\n')
    code, out, err = run_cli(capsys, 'validate', str(bad))
    assert code == 2 and err.count('\n') == 1 and 'YAML syntax error at line' in err


@pytest.mark.slow
def test_validate_ok_summary(capsys):
    code, out, err = run_cli(capsys, 'validate', LAB)
    assert code == 0
    assert out.startswith('ok: lab_beam\n')
    assert 'quarter_span' in out and 'selected modes [1' in out


@pytest.mark.slow
def test_validate_json(capsys):
    code, out, _ = run_cli(capsys, 'validate', LAB, '--json', '--set', 'vehicles.0.speed=0.25')
    assert code == 0
    info = json.loads(out)
    assert info['ok'] is True and info['vehicles'][0]['speed_m_s'] == 0.25
    assert info['sensors'] == {'quarter_span': [0.54, 0.0], 'midspan': [1.08, 0.0]}


def test_simulate_json_is_exactly_one_object(capsys):
    code, out, err = run_cli(capsys, 'simulate', LT, '--json')
    assert code == 0
    lines = out.splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary['daf'] == pytest.approx(1.246, rel=0.005)          # paper Tab. 3, case 1, 103.8 m/s
    assert summary['daf'] == pytest.approx(summary['max_dynamic_m'] / summary['max_static_m'], rel=1e-12)
    assert summary['coupling']['converged'] is True
    assert summary['coupling']['iterations_max'] >= 1
    assert summary['timing_s']['simulate'] > 0
    assert 'building' in err                                         # logs went to stderr


@pytest.mark.slow
def test_simulate_speed_and_outputs(capsys, tmp_path):
    csv_path, npz_path, png = tmp_path / 'h.csv', tmp_path / 'h.npz', tmp_path / 'p.png'
    code, out, _ = run_cli(capsys, 'simulate', LT, '--speed', '669.6', '--json', '--out', str(csv_path),
                           '--plot', str(png))
    assert code == 0
    summary = json.loads(out)
    assert summary['speed_m_s'] == [669.6]
    assert summary['daf'] == pytest.approx(1.665, rel=0.005)          # Tab. 3, case 1, 669.6 m/s
    header = csv_path.read_text().splitlines()[0].split(',')
    table = np.loadtxt(csv_path, delimiter=',', skiprows=1)
    assert header[:3] == ['t_s', 'w_reference_m', 'w_static_reference_m']
    assert table.shape == (summary['n_steps'] + 1, len(header))
    np.testing.assert_allclose(table[:, 0], np.arange(table.shape[0]) * summary['dt_s'], rtol=1e-9, atol=0)
    # the peak of the written history is the reported one (sampled peak <= Hermite-refined peak)
    peak = np.max(np.abs(table[:, 1]))
    assert peak <= summary['max_dynamic_m'] * (1 + 1e-9)
    assert peak == pytest.approx(summary['max_dynamic_m'], rel=1e-3)
    assert png.stat().st_size > 10_000
    code, _, _ = run_cli(capsys, 'simulate', LT, '--out', str(npz_path))
    assert code == 0
    with np.load(npz_path) as data:
        assert data['xi'].shape[0] == data['t_s'].size
        np.testing.assert_allclose(data['force_rear_N'][0] + data['force_front_N'][0], 4.4025 * 9.8, rtol=1e-12)


@pytest.mark.slow
def test_modes_json_table(capsys):
    code, out, _ = run_cli(capsys, 'modes', LAB, '--json')
    assert code == 0
    info = json.loads(out)
    rows = info['modes']
    freqs = [r['frequency_hz'] for r in rows]
    assert freqs == sorted(freqs)
    for r in rows:
        assert r['modal_mass_kg'] == pytest.approx(1.0 / r['dmx'] ** 2, rel=1e-12)   # Eq. 1
    assert [r['mode'] for r in rows if r['selected']] == info['selected']
    assert sum(r['mps'] for r in rows) == pytest.approx(1.0, rel=1e-12)
    assert sum(r['mps'] for r in rows if r['selected']) >= 0.995
    assert rows[-1]['cumulative_mps'] == pytest.approx(1.0)


@pytest.mark.slow
def test_modes_text_marks_selected(capsys, tmp_path):
    code, out, _ = run_cli(capsys, 'modes', LT, '--plot', str(tmp_path / 'mpn.png'))
    assert code == 0
    marked = [line for line in out.splitlines() if line.startswith('*')]
    assert len(marked) == 10                                # selection: all
    assert (tmp_path / 'mpn.png').stat().st_size > 10_000


def test_runtime_failure_exit_1(capsys, monkeypatch):
    def broken(args):
        raise RuntimeError('kernel exploded')
    parser = cli.build_parser()
    monkeypatch.setattr(cli, 'build_parser', lambda: parser)
    parser._subparsers._group_actions[0].choices['validate'].set_defaults(func=broken)
    code, out, err = run_cli(capsys, 'validate', LT)
    assert code == 1 and err == 'error: RuntimeError: kernel exploded\n'


def test_missing_and_broken_plugins_do_not_break_the_cli(capsys, monkeypatch):
    broken = types.ModuleType('vbi_twin_test_broken_commands')

    def register(subparsers):
        raise ImportError('rclpy missing')
    broken.register = register
    monkeypatch.setitem(sys.modules, 'vbi_twin_test_broken_commands', broken)
    monkeypatch.setattr(cli, 'PLUGIN_MODULES', ('vbi_twin.no_such_group.commands',
                                                'vbi_twin_test_broken_commands'))
    code, out, err = run_cli(capsys, 'validate', LAB, '--no-build')
    assert code == 0 and out.startswith('ok: lab_beam')
    assert 'warning: vbi_twin_test_broken_commands not available: ImportError: rclpy missing' in err
    assert 'no_such_group' not in err


def test_plugin_registers_a_command(capsys, monkeypatch):
    plugin = types.ModuleType('vbi_twin_test_plugin_commands')

    def register(subparsers):
        p = subparsers.add_parser('hello')
        cli.add_scenario_arguments(p)
        p.set_defaults(func=lambda args: (cli.print_json({'name': cli.scenario_from_args(args).name}), 0)[1])
    plugin.register = register
    monkeypatch.setitem(sys.modules, 'vbi_twin_test_plugin_commands', plugin)
    monkeypatch.setattr(cli, 'PLUGIN_MODULES', ('vbi_twin_test_plugin_commands',))
    code, out, _ = run_cli(capsys, 'hello', LAB, '--set', 'name=renamed')
    assert code == 0 and json.loads(out) == {'name': 'renamed'}


@pytest.mark.slow
def test_demo_reproduces_tab3_and_writes_plots(capsys, tmp_path):
    code, out, err = run_cli(capsys, 'demo', '--out', str(tmp_path), '--json')
    assert code == 0
    info = json.loads(out)
    case1, case2 = info['cases']['case 1 (undamped)'], info['cases']['case 2 (damped)']
    assert info['speeds_m_s'] == [103.8, 334.8, 502.2, 669.6, 837.1, 1004.5]
    np.testing.assert_allclose(case1['daf'], [1.246, 1.381, 1.582, 1.665, 1.651, 1.590], rtol=0.005)
    np.testing.assert_allclose(case2['daf'], [1.173, 1.342, 1.535, 1.616, 1.601, 1.550], rtol=0.025)
    for name in ('daf_vs_speed.png', 'deflection_case1.png', 'daf_field_case1.png', 'lab_mpn.png',
                 'lab_crossing.png', 'demo_summary.json'):
        assert (tmp_path / name).stat().st_size > 1000
    assert json.loads((tmp_path / 'demo_summary.json').read_text())['cases']['case 1 (undamped)']['daf'] == case1['daf']


@pytest.mark.slow
def test_plugin_demo_hook_is_called(capsys, monkeypatch, tmp_path):
    plugin = types.ModuleType('vbi_twin_test_demo_commands')
    plugin.register = lambda subparsers: None
    calls = []

    def demo(out):
        calls.append(out)
        return {'daf': 1.5, 'files': []}
    plugin.demo = demo
    monkeypatch.setitem(sys.modules, 'vbi_twin_test_demo_commands', plugin)
    monkeypatch.setattr(cli, 'PLUGIN_MODULES', ('vbi_twin_test_demo_commands',))
    monkeypatch.setattr(cli, 'TAB3_SPEEDS', (103.8, 334.8, 502.2, 669.6))     # keep it short
    monkeypatch.setattr(cli, 'TAB3_REFERENCE', {k: v[:4] for k, v in cli.TAB3_REFERENCE.items()})
    code, out, _ = run_cli(capsys, 'demo', '--out', str(tmp_path), '--json')
    assert code == 0 and calls == [tmp_path]
    assert json.loads(out)['plugins'] == {'vbi_twin_test_demo_commands': {'daf': 1.5, 'files': []}}


def test_validate_lists_every_problem_one_line_each(capsys):
    code, out, err = run_cli(capsys, 'validate', LAB, '--set', 'bridge.section.rho=0', '--set', 'vehicles.0.speed=-1',
                             '--set', 'simulation.tol=2')
    assert code == 2 and out == ''
    assert err.splitlines() == ['error: bridge.section.rho: must be in [1, 100000] kg/m³ (got 0)',
                                'error: vehicles[0].speed: must be in [0.001, 10000] m/s (got -1)',
                                'error: simulation.tol: must be in (0, 1) (got 2)']
    code, out, _ = run_cli(capsys, 'validate', LAB, '--json', '--set', 'vehicles.0.speed=-1')
    assert code == 2
    assert json.loads(out) == {'ok': False, 'problems': [{'field': 'vehicles[0].speed',
                                                          'message': 'must be in [0.001, 10000] m/s (got -1)'}]}


@pytest.mark.slow
def test_modes_mpn_over_a_chosen_node_set(capsys):
    """Eq. 8 over the whole deck is Eq. 7 (MPS); over a part it is a share that still sums to 1."""
    code, out, _ = run_cli(capsys, 'modes', LAB, '--json', '--mpn-range', '0,2.16')
    assert code == 0
    rows = json.loads(out)['modes']
    np.testing.assert_allclose([r['mpn_range'] for r in rows], [r['mps'] for r in rows], rtol=1e-12, atol=1e-15)
    code, out, _ = run_cli(capsys, 'modes', LAB, '--json', '--mpn-range', '1.3,2.16')
    part = [r['mpn_range'] for r in json.loads(out)['modes']]
    assert sum(part) == pytest.approx(1.0) and part != pytest.approx([r['mps'] for r in rows])
    code, _, err = run_cli(capsys, 'modes', LAB, '--mpn-range', '3,4')
    assert code == 2 and err.strip().splitlines()[-1].startswith('error: --mpn-range')
