"""Realistic traffic records (bag synth --traffic): time and peak memory of a one-hour, four-IMU, 128 Hz
record with about 120 vehicles, against an ambient-only record of the same length (the baseline: filtering,
ambient, encoding and writing, without vehicles) timed in the same run, and a 6 min record (memory must
not grow with the length: generation and writing are block-wise).

    python bench/bench_synth_traffic.py [--minutes 60] [--arrival-rate 120] [--pair-fraction 0.1]
                                        [--write-minutes 10]

Each case runs in its own process (peak RSS per case); best of --repeats. Then the write path alone, in
this process: --write-minutes of four 128 Hz IMUs (CDR rows from ``cdr.encode_imu_rows``) written in
8192-sample blocks, one ``BagRecorder.write`` per message in stamp order (what the traffic record did
before) against ``BagRecorder.write_rows`` (what it does now; the same bag byte for byte), interleaved,
best of --repeats, per storage, as a ratio.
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


def write_paths(minutes: float, repeats: int) -> None:
    """Per-message writes against write_rows, interleaved in this process: best wall time and ratio."""
    import numpy as np

    from bench.timing import best_of
    from vbi_twin.bags.cdr import encode_imu_rows
    from vbi_twin.bags.recorder import BagRecorder
    from vbi_twin.bags.topics import IMU_TYPE

    rng = np.random.default_rng(0)
    n = int(minutes * 60 * 128)
    names = ('midspan', 'quarter_span', 'three_quarter_span', 'support')
    blocks = []
    for lo in range(0, n, 8192):
        k = np.arange(lo, min(n, lo + 8192))
        parts = []
        for name in names:
            stamps = 10**18 + np.rint(k * 1e9 / 128 + rng.normal(0, 2e6, k.size)).astype(np.int64)
            stamps = np.maximum.accumulate(stamps)
            parts.append((f'/bridge/imu/{name}', IMU_TYPE, stamps, encode_imu_rows(stamps, rng.normal(size=(k.size, 3)),
                                                                         f'{name}_imu')))
        blocks.append(parts)

    def one_by_one(storage: str) -> None:
        with tempfile.TemporaryDirectory() as tmp, BagRecorder(Path(tmp) / 'bag', storage) as rec:
            for parts in blocks:
                msgs = [(int(s), t, r.tobytes()) for t, _, ss, rr in parts for s, r in zip(ss, rr, strict=True)]
                msgs.sort(key=lambda m: m[0])
                for stamp, topic, payload in msgs:
                    rec.write(topic, IMU_TYPE, stamp, payload)

    def batched(storage: str) -> None:
        with tempfile.TemporaryDirectory() as tmp, BagRecorder(Path(tmp) / 'bag', storage) as rec:
            for parts in blocks:
                rec.write_rows(parts)

    for storage in ('mcap', 'sqlite3'):
        old = new = float('inf')
        for _ in range(repeats):                       # interleaved: a change of load hits both alike
            old = min(old, best_of(lambda s=storage: one_by_one(s), 1))
            new = min(new, best_of(lambda s=storage: batched(s), 1))
        print(f'write path, {storage:7s} {4 * n:8d} messages: one write per message {old:6.2f} s, write_rows '
              f'{new:6.2f} s: {old / new:4.1f}x faster')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--minutes', type=float, default=60.0)
    ap.add_argument('--arrival-rate', type=float, default=120.0, help='vehicles per hour')
    ap.add_argument('--pair-fraction', type=float, default=0.1)
    ap.add_argument('--repeats', type=int, default=1)
    ap.add_argument('--write-minutes', type=float, default=10.0, help='length of the write-path comparison')
    ap.add_argument('--write-only', action='store_true', help='only the write-path comparison')
    args = ap.parse_args()
    header('bench_synth_traffic: realistic traffic record, 4 IMUs at 128 Hz, 12-mode 28 m girder')
    cases = {'traffic': (args.minutes, args.arrival_rate, args.pair_fraction),
             'ambient only (baseline)': (args.minutes, 0.0, 0.0),
             'traffic, 1/10 the length': (args.minutes / 10, args.arrival_rate, args.pair_fraction)}
    if args.write_only:
        write_paths(args.write_minutes, max(args.repeats, 3))
        footer()
        return
    results = {name: run(*c, args.repeats) for name, c in cases.items()}
    base = results['ambient only (baseline)']['wall_s']
    for name, r in results.items():
        print(f'{name:28s} {r["wall_s"]:7.1f} s  ({r["wall_s"] / base:4.2f} × baseline)  '
              f'{r["vehicles"]:4d} vehicles, {r["overlapping"]:3d} overlapping, {r["coupled_steps"]:8d} coupled steps, '
              f'{r["messages"]:8d} messages, encode+write {r["timings"]["encode_write"]:.1f} s, '
              f'peak RSS {r["peak_rss_mb"]:.0f} MB')
    write_paths(args.write_minutes, max(args.repeats, 3))
    footer()


if __name__ == '__main__':
    main()
