"""Realistic traffic records (bag synth --traffic): time and peak memory of a one-hour, four-IMU, 128 Hz
record with about 120 vehicles, against an ambient-only record of the same length (the baseline: filtering,
ambient, encoding and writing, without vehicles) timed in the same run, and a 6 min record (memory must
not grow with the length: generation and writing are block-wise).

    python bench/bench_synth_traffic.py [--minutes 60] [--arrival-rate 120] [--pair-fraction 0.1]

Each case runs in its own process (peak RSS per case); best of --repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.timing import footer, header  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / 'config' / 'traffic_girder_28m.yaml'

CHILD = r'''
import json, resource, sys, time
from vbi_twin.analysis.synth import SynthOptions
from vbi_twin.analysis.synth_traffic import LoggerOptions, TrafficGenerator, synth_traffic_record
from vbi_twin.analysis.twin import load_built
scenario, out = sys.argv[1], sys.argv[2]
minutes, rate, pairs = (float(a) for a in sys.argv[3:6])
built = load_built(scenario)
duration = 60.0 * minutes
traffic = TrafficGenerator(duration_s=duration, arrival_rate_per_h=rate, pair_fraction=pairs, seed=1).vehicles(built)
t0 = time.perf_counter()
report = synth_traffic_record(built, traffic, out, SynthOptions(noise_std=2e-3, ambient_rms=3e-3, seed=1), duration,
                              LoggerOptions(jitter_ms=2.0, drop_fraction=0.05), overwrite=True)
wall = time.perf_counter() - t0
overlapping = sum(1 for v in report.vehicles if v['overlaps_with'])
print(json.dumps({'wall_s': wall, 'vehicles': len(report.vehicles), 'overlapping': overlapping,
                  'coupled_steps': report.coupled_steps, 'messages': sum(report.topics.values()),
                  'timings': report.timings_s,
                  'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
'''


def run(minutes: float, rate: float, pairs: float, repeats: int) -> dict:
    best = None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(os.environ, PYTHONPATH=str(ROOT))
            proc = subprocess.run([sys.executable, '-c', CHILD, str(SCENARIO), str(Path(tmp) / 'bag'), str(minutes),
                                   str(rate), str(pairs)], capture_output=True, text=True, env=env, check=True)
            result = json.loads(proc.stdout.strip().splitlines()[-1])
        if best is None or result['wall_s'] < best['wall_s']:
            best = result
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--minutes', type=float, default=60.0)
    ap.add_argument('--arrival-rate', type=float, default=120.0, help='vehicles per hour')
    ap.add_argument('--pair-fraction', type=float, default=0.1)
    ap.add_argument('--repeats', type=int, default=1)
    args = ap.parse_args()
    header('bench_synth_traffic: realistic traffic record, 4 IMUs at 128 Hz, 12-mode 28 m girder')
    cases = {'traffic': (args.minutes, args.arrival_rate, args.pair_fraction),
             'ambient only (baseline)': (args.minutes, 0.0, 0.0),
             'traffic, 1/10 the length': (args.minutes / 10, args.arrival_rate, args.pair_fraction)}
    results = {name: run(*c, args.repeats) for name, c in cases.items()}
    base = results['ambient only (baseline)']['wall_s']
    for name, r in results.items():
        print(f'{name:28s} {r["wall_s"]:7.1f} s  ({r["wall_s"] / base:4.2f} × baseline)  '
              f'{r["vehicles"]:4d} vehicles, {r["overlapping"]:3d} overlapping, {r["coupled_steps"]:8d} coupled steps, '
              f'{r["messages"]:8d} messages, encode+write {r["timings"]["encode_write"]:.1f} s, '
              f'peak RSS {r["peak_rss_mb"]:.0f} MB')
    footer()


if __name__ == '__main__':
    main()
