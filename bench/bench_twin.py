"""Benchmark of the ROS 2 twin on config/lab_beam.yaml: steps/s and real-time factor over DDS.

Measured in one run, on this machine, against the in-process crossing (``vbi-twin simulate``):

- the co-simulation in one process (EventsExecutor, and the SingleThreadedExecutor for reference) and
  with one process per node, at the scenario's own step (dt = T_min/20 ≈ 0.646 ms, 1.55 kHz exchange)
  and at a 1 kHz exchange (``simulation.dt = 1 ms``: PIM is exact per step for the linear load, so the
  coarser step keeps the accuracy bound — reported against the fine in-process run);
- the one-round-trip exchange (bridge sends its free contact response and contact flexibility, the
  vehicle solves the coupled step) against iterating the contact forces over DDS (fixed point with
  Aitken relaxation), with iteration counts and accuracy.

Steps/s and RTF are the monitor's (from its first state batch to the end of the crossing: start-up
excluded); ``wall_s`` is the whole run including node start-up. Goal (issue 3): RTF ≥ 5 in one process
and ≥ 1 across processes at a 1 kHz exchange. Prints a table on stderr and one JSON object on stdout.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vbi_twin.ros.node_support import domain_id_from_pid  # noqa: E402

os.environ.setdefault('ROS_DOMAIN_ID', str(domain_id_from_pid()))

from vbi_twin.ros.launcher import TwinOptions, run_twin  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

LAB = str(ROOT / 'config' / 'lab_beam.yaml')
KHZ = ['simulation.dt=0.001', 'simulation.steps_per_period=null']
HZ200 = ['simulation.dt=0.005', 'simulation.steps_per_period=null']


def midspan_errors(history: Path, built, reference) -> tuple[float, float]:
    """(relative peak difference, relative RMS difference) of the midspan displacement vs a reference run
    (interpolated onto the reference time grid when the steps differ)."""
    h = np.load(history)
    w = h['point_displacement'][:, list(h['point_names']).index('midspan')]
    ref_t, ref_w = reference.result.t, reference.dynamic_history
    if w.shape != ref_w.shape or not np.allclose(h['t'], ref_t):
        w = np.interp(ref_t, h['t'], w)
    peak = abs(np.abs(w).max() - np.abs(ref_w).max()) / np.abs(ref_w).max()
    rms = np.sqrt(np.mean((w - ref_w) ** 2)) / np.sqrt(np.mean(ref_w**2))
    return float(peak), float(rms)


def in_process(overrides: list[str]) -> dict:
    built = build(load_scenario(LAB, overrides))
    run(built)                                   # JIT warm-up
    t0 = time.perf_counter()
    outcome = run(built)
    wall = time.perf_counter() - t0
    return {'built': built, 'outcome': outcome, 'steps_per_s': built.n_steps / wall,
            'real_time_factor': built.duration / wall, 'wall_s': wall}


def twin_case(name: str, tmp: Path, reference: dict, fine: dict, **options) -> dict:
    out = tmp / name
    outcome = run_twin(TwinOptions(scenario=LAB, out_dir=str(out), **options))
    s = outcome.summary or {}
    row = {'case': name, 'exit_code': outcome.exit_code, 'steps_per_s': s.get('steps_per_s'),
           'real_time_factor': s.get('real_time_factor'), 'wall_s': outcome.wall_time_s, 'daf': s.get('daf'),
           'steps': s.get('n_steps'), 'dt_s': s.get('dt_s')}
    if outcome.exit_code == 0:
        row['peak_rel_diff'], row['rms_rel_diff'] = midspan_errors(out / 'history.npz', reference['built'],
                                                                    reference['outcome'])
        row['peak_rel_diff_vs_fine_dt'], row['rms_rel_diff_vs_fine_dt'] = midspan_errors(
            out / 'history.npz', reference['built'], fine['outcome']) if reference is not fine else \
            (row['peak_rel_diff'], row['rms_rel_diff'])
        row['daf_rel_diff'] = abs(s['daf'] - reference['outcome'].daf) / reference['outcome'].daf
    else:
        row['message'] = outcome.message
    row.update({f'{node}.{k}': v for node, st in outcome.node_stats.items() for k, v in st.items()
                if k in ('iterations_mean', 'iterations_max', 'trial_replies')})
    return row


def main() -> int:
    fine = in_process([])
    khz = in_process(KHZ)
    rows = [{'case': 'in-process simulate (dt 0.646 ms)', 'steps_per_s': fine['steps_per_s'],
             'real_time_factor': fine['real_time_factor'], 'wall_s': fine['wall_s'], 'daf': fine['outcome'].daf},
            {'case': 'in-process simulate (dt 1 ms)', 'steps_per_s': khz['steps_per_s'],
             'real_time_factor': khz['real_time_factor'], 'wall_s': khz['wall_s'], 'daf': khz['outcome'].daf,
             'peak_rel_diff_vs_fine_dt': midspan_errors_inproc(khz, fine)[0],
             'rms_rel_diff_vs_fine_dt': midspan_errors_inproc(khz, fine)[1]}]
    with tempfile.TemporaryDirectory(prefix='bench_twin_') as d:
        tmp = Path(d)
        rows.append(twin_case('one process, events executor, dt 0.646 ms', tmp, fine, fine))
        rows.append(twin_case('one process, events executor, 1 kHz', tmp, khz, fine, overrides=KHZ))
        rows.append(twin_case('one process, single-threaded executor, 1 kHz', tmp, khz, fine, overrides=KHZ,
                              executor='single'))
        rows.append(twin_case('one process, iterate over DDS, 1 kHz', tmp, khz, fine, overrides=KHZ,
                              exchange='iterate'))
        rows.append(twin_case('one process per node, 1 kHz', tmp, khz, fine, overrides=KHZ, processes=True))
        rows.append(twin_case('one process per node, iterate over DDS, 1 kHz', tmp, khz, fine, overrides=KHZ,
                              processes=True, exchange='iterate'))
        # the faster exchange: PIM is exact per step for the linear load, so a 5 ms exchange step stays
        # far inside the accuracy bound (errors reported against the fine in-process run)
        rows.append(twin_case('one process, 200 Hz exchange (dt 5 ms)', tmp, fine, fine, overrides=HZ200))
        rows.append(twin_case('one process per node, 200 Hz exchange (dt 5 ms)', tmp, fine, fine, overrides=HZ200,
                              processes=True))
    load = os.getloadavg()
    print(f'ROS twin benchmark, lab_beam ({fine["built"].n_steps} steps at 0.646 ms, '
          f'{khz["built"].n_steps} at 1 ms); load average {load[0]:.2f} on {os.cpu_count()} cores', file=sys.stderr)
    print(f'{"case":50s} {"steps/s":>8s} {"RTF":>6s} {"wall s":>6s} {"peak diff":>9s} {"RMS diff":>9s} '
          f'{"peak vs fine":>12s} {"RMS vs fine":>11s} {"iter":>5s}', file=sys.stderr)
    for r in rows:
        print(f'{r["case"]:50s} {_f(r.get("steps_per_s"), 8, 0)} {_f(r.get("real_time_factor"), 6, 2)} '
              f'{_f(r.get("wall_s"), 6, 2)} {_f(r.get("peak_rel_diff"), 9, 1, True)} '
              f'{_f(r.get("rms_rel_diff"), 9, 1, True)} {_f(r.get("peak_rel_diff_vs_fine_dt"), 12, 1, True)} '
              f'{_f(r.get("rms_rel_diff_vs_fine_dt"), 11, 1, True)} '
              f'{_f(r.get("vehicle_node.iterations_mean"), 5, 2)}', file=sys.stderr)
    goals = {'one_process_rtf_1khz': rows[3]['real_time_factor'], 'processes_rtf_1khz': rows[6]['real_time_factor'],
             'one_process_rtf_200hz': rows[8]['real_time_factor'], 'processes_rtf_200hz': rows[9]['real_time_factor'],
             'goal_one_process': 5.0, 'goal_processes': 1.0}
    print(json.dumps({'rows': rows, 'goals': goals, 'load_average': load}, default=float))
    return 0


def midspan_errors_inproc(coarse: dict, fine: dict) -> tuple[float, float]:
    """Peak / RMS relative difference of the midspan history of two in-process runs (coarse on fine grid)."""
    t_f, w_f = fine['outcome'].result.t, fine['outcome'].dynamic_history
    w_c = np.interp(t_f, coarse['outcome'].result.t, coarse['outcome'].dynamic_history)
    peak = abs(np.abs(coarse['outcome'].dynamic_history).max() - np.abs(w_f).max()) / np.abs(w_f).max()
    return float(peak), float(np.sqrt(np.mean((w_c - w_f) ** 2)) / np.sqrt(np.mean(w_f**2)))


def _f(value, width: int, digits: int, sci: bool = False) -> str:
    if value is None:
        return f'{"-":>{width}s}'
    return f'{value:>{width}.{digits}e}' if sci else f'{value:>{width}.{digits}f}'


if __name__ == '__main__':
    raise SystemExit(main())
