"""The ROS 2 twin over real DDS reproduces the in-process crossing (`vbi-twin simulate`).

Real rclpy nodes (bridge, vehicle, monitor) exchanging contact loads over topics, all in one process on
one executor, and each in its own process. Acceptance: peak within 0.5 % and time-history
relative RMS difference ≤ 1e-3; with the one-round-trip flexibility exchange the two are the same
computation, so the test also checks agreement to round-off. Each test file isolates itself on a
ROS_DOMAIN_ID derived from the pid.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')


from vbi_twin.ros.launcher import TwinOptions, run_twin  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
pytestmark = [pytest.mark.ros]


@pytest.fixture(scope='module')
def reference():
    """The in-process crossing of the lab beam (what `vbi-twin simulate` computes)."""
    built = build(load_scenario(LAB))
    return built, run(built)


def _compare(history_path: Path, built, ref) -> tuple[float, float]:
    """(relative peak difference, relative RMS difference) of the displacement history at the DAF reference
    point."""
    h = np.load(history_path)
    w = h['point_displacement'][:, list(h['point_names']).index('reference')]   # what the DAF uses
    w_ref = ref.dynamic_history
    assert w.shape == w_ref.shape
    peak = abs(np.max(np.abs(w)) - np.max(np.abs(w_ref))) / np.max(np.abs(w_ref))
    rms = np.sqrt(np.mean((w - w_ref) ** 2)) / np.sqrt(np.mean(w_ref**2))
    return float(peak), float(rms)


def _check_outcome(outcome, built, ref, bit_identical: bool = False) -> None:
    assert outcome.exit_code == 0, outcome.message
    s = outcome.summary
    assert s['complete'] and s['missing_steps'] == 0 and s['steps_received'] == built.n_steps + 1
    assert s['vehicle_lost'] is False and s['rejected']['rejected_total'] == 0
    assert s['daf'] == pytest.approx(ref.daf, rel=5e-3)
    assert s['max_dynamic_m'] == pytest.approx(ref.max_dynamic_m, rel=5e-3)
    assert s['max_static_m'] == pytest.approx(ref.max_static_m, rel=1e-9)
    peak, rms = _compare(Path(outcome.out_dir) / 'history.npz', built, ref)
    assert peak <= 5e-3 and rms <= 1e-3
    # blocks with the exact block flexibility, solved by forward substitution: the in-process computation
    assert peak <= 1e-12 and rms <= 1e-12
    h = np.load(Path(outcome.out_dir) / 'history.npz')
    assert np.max(np.abs(h['xi'] - ref.result.xi)) <= 1e-12 * np.max(np.abs(ref.result.xi))
    assert np.max(np.abs(h['contact_force'] - ref.result.contact_force)) <= 1e-12 * np.max(ref.result.contact_force)
    if bit_identical:                                                   # one step per round trip
        assert np.array_equal(h['xi'], ref.result.xi)                   # the modal history, bit for bit
        assert np.array_equal(h['contact_force'], ref.result.contact_force)
    assert (Path(outcome.out_dir) / 'summary.json').is_file() and (Path(outcome.out_dir) / 'summary.png').is_file()


@pytest.mark.timeout(120)
def test_one_process_cosimulation_matches_in_process_run(reference, tmp_path):
    built, ref = reference
    outcome = run_twin(TwinOptions(scenario=LAB, out_dir=str(tmp_path / 'one')))
    _check_outcome(outcome, built, ref)
    assert outcome.node_exit_codes == {'monitor_node': 0, 'bridge_node': 0, 'vehicle_node': 0}
    assert outcome.node_stats['bridge_node']['block_steps'] == 24          # the default: 20 ms live latency
    assert outcome.node_stats['bridge_node']['blocks'] == -(-built.n_steps // 24)
    # the summary's pace is the bridge's (its commit clock), over the steps after the first batch: a part of
    # the bridge's own crossing wall time, and its rate the steps over that part
    s = outcome.summary
    first_batch_last_step = 99                                             # batch_steps 100 from step 0
    assert 0 < s['wall_time_s'] <= outcome.node_stats['bridge_node']['crossing_wall_s']
    assert s['steps_per_s'] == pytest.approx((built.n_steps - first_batch_last_step) / s['wall_time_s'], rel=1e-12)
    assert s['real_time_factor'] == pytest.approx(s['steps_per_s'] * built.dt, rel=1e-12)


@pytest.mark.timeout(120)
@pytest.mark.parametrize('block_steps', [1, 37])
def test_block_sizes_over_dds_match_in_process_run(reference, tmp_path, block_steps):
    """One step per round trip is the in-process computation bit for bit; 37 steps (not a divisor of the
    6938-step crossing) to round-off."""
    built, ref = reference
    assert built.n_steps % 37
    outcome = run_twin(TwinOptions(scenario=LAB, block_steps=block_steps, out_dir=str(tmp_path / 'b')))
    _check_outcome(outcome, built, ref, bit_identical=block_steps == 1)
    assert outcome.node_stats['bridge_node']['blocks'] == -(-built.n_steps // block_steps)


@pytest.mark.timeout(180)
@pytest.mark.slow
def test_one_process_per_node_matches_in_process_run(reference, tmp_path):
    built, ref = reference
    outcome = run_twin(TwinOptions(scenario=LAB, processes=True, out_dir=str(tmp_path / 'procs')))
    _check_outcome(outcome, built, ref)
    assert outcome.node_exit_codes == {'bridge_node': 0, 'vehicle_node': 0, 'monitor_node': 0}


@pytest.mark.timeout(120)
def test_cli_twin_json_matches_simulate_json(tmp_path):
    """`vbi-twin twin SCENARIO --json` prints one JSON object whose DAF equals `vbi-twin simulate --json`."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, '-m', 'vbi_twin.cli']
    sim = subprocess.run(cmd + ['simulate', LAB, '--speed', '0.6', '--json'], capture_output=True, text=True,
                         env=env, timeout=100)
    assert sim.returncode == 0, sim.stderr
    twin = subprocess.run(cmd + ['twin', LAB, '--speed', '0.6', '--json', '--out', str(tmp_path)],
                          capture_output=True, text=True, env=env, timeout=100)
    assert twin.returncode == 0, twin.stderr
    a, b = json.loads(sim.stdout), json.loads(twin.stdout)      # exactly one JSON object each
    assert b['daf'] == pytest.approx(a['daf'], rel=1e-9)
    assert b['max_dynamic_m'] == pytest.approx(a['max_dynamic_m'], rel=1e-9)
    assert b['twin']['exit_code'] == 0 and b['speed_m_s'] == [0.6]


@pytest.mark.timeout(120)
def test_iterated_exchange_over_dds_converges_to_the_same_crossing(reference, tmp_path):
    """The partitioned baseline (fixed-point iteration over DDS) reaches the same answer, more slowly."""
    built, ref = reference
    outcome = run_twin(TwinOptions(scenario=LAB, exchange='iterate', out_dir=str(tmp_path / 'it'),
                                   overrides=['simulation.duration=1.5']))
    assert outcome.exit_code == 0, outcome.message
    short = build(load_scenario(LAB, ['simulation.duration=1.5']))
    peak, rms = _compare(Path(outcome.out_dir) / 'history.npz', short, run(short))
    assert peak <= 5e-3 and rms <= 1e-3


@pytest.mark.timeout(120)
def test_demo_hook_runs_the_twin_on_the_lab_beam(tmp_path):
    """What `make demo` calls (vbi_twin.cli.twin.demo): summary JSON and plot of the lab-beam twin."""
    from vbi_twin.cli.twin import demo

    part = demo(tmp_path)
    assert part['daf'] == pytest.approx(run(build(load_scenario(LAB))).daf, rel=1e-12)
    for path in part['files']:
        assert Path(path).is_file() and Path(path).stat().st_size > 0
    assert json.loads((tmp_path / 'twin' / 'summary.json').read_text())['complete'] is True


@pytest.mark.timeout(180)
@pytest.mark.parametrize('config, processes, block_steps', [
    ('lin_trethewey_1990_undamped.yaml', False, 0), ('lin_trethewey_1990_damped.yaml', True, 7),
    ('three_span_imported.yaml', False, 0), ('three_span_imported.yaml', True, 50)])
def test_block_exchange_over_dds_matches_simulate_on_the_benchmarks(tmp_path, config, processes, block_steps):
    """The half-vehicle benchmark (both cases) and the three-span imported bridge over real DDS, default and
    other block sizes (7, 50 do not divide their step counts): the modal history of `simulate` to round-off."""
    path = str(ROOT / 'config' / config)
    built = build(load_scenario(path))
    ref = run(built).result
    if block_steps:
        assert built.n_steps % block_steps
    outcome = run_twin(TwinOptions(scenario=path, processes=processes, block_steps=block_steps,
                                   out_dir=str(tmp_path / 'b')))
    assert outcome.exit_code == 0, outcome.message
    h = np.load(Path(outcome.out_dir) / 'history.npz')
    assert h['xi'].shape == ref.xi.shape
    assert np.max(np.abs(h['xi'] - ref.xi)) <= 1e-12 * np.max(np.abs(ref.xi))
    assert np.max(np.abs(h['contact_force'] - ref.contact_force)) <= 1e-12 * np.max(np.abs(ref.contact_force))
