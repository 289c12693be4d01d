"""Soak of the live-events monitor's per-sample path: hours of stream, flat memory, detection statistics.

    python bench/bench_soak.py [--hours 4] [--rate 200] [--spacing 10] [--imus 4]

A synthetic field stream (the 25 m beam of ``config/ss25_sprung_mass.yaml`` with IMUs at 1/8, 1/4, 1/2 and
3/4 span; a truck every ``--spacing`` s, its mass × 0.8–1.3 and speed 22–28 m/s; ambient deck vibration and
3 mm/s² noise; stamps on ROS time from 1.8e9 s with 1 ms jitter and 2 % drops) is generated a minute at a
time (in a process of its own, so its allocations are not in the measured RSS) and fed, as fast as the
machine goes (the accelerated soak), through exactly the objects the
``live_events`` node runs per sample and per event: the onset trigger
(:class:`vbi_twin.signals.onset.OnsetDetector`) on the first IMU, a :class:`SampleBuffer` per IMU, the entry
refined from the first second and again after the vehicle has left (``refine_entry``), the per-event
comparison (``compare_window``, against the scenario's crossing placed at the refined entry) and the
append-only ``EventLog``. Not covered: DDS and the rclpy nodes (the bridge's crossings), measured by the
live tests instead.

Prints one JSON object: RSS (kB) every simulated 10 min, its growth per hour after the first 20 min, the
event count, missed and false detections, detection latency (trigger − true entry) and entry error
(refined − true) statistics, the slope of the entry error against the event index, and the wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.timing import load_text  # noqa: E402
from vbi_twin.analysis.synth import VehicleEvent, ambient_record, vehicle_record  # noqa: E402
from vbi_twin.ros.live_compare import EventLog, SampleBuffer, TwinSeries, compare_window, refine_entry  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402
from vbi_twin.signals.onset import OnsetDetector, OnsetTuning  # noqa: E402

T0 = 1.8e9
CHUNK_S = 60.0


def rss_kb() -> int:
    """Resident set size now, kB (/proc/self/statm)."""
    pages = int(Path('/proc/self/statm').read_text().split()[1])
    return pages * 4


def _generate(scenario: str, args: argparse.Namespace, queue) -> None:
    """The stream, a minute at a time, in its own process (its allocations never count in the measured RSS):
    (entries s, stamps s, kept mask, values (n, n_imus) m/s²) per chunk, then None."""
    built = build(load_scenario(scenario))
    names = sorted(built.sensors)
    rng = np.random.default_rng(args.seed)
    for c in range(int(math.ceil(args.hours * 3600 / CHUNK_S))):
        start = c * CHUNK_S
        entries = np.arange(start + 5.0, start + CHUNK_S - 3.0, args.spacing) + rng.uniform(0, 1)
        events = [VehicleEvent(float(t - start), float(rng.uniform(22, 28)), float(rng.uniform(0.8, 1.3)))
                  for t in entries]
        acc = vehicle_record(built, events, CHUNK_S)
        n = int(CHUNK_S * args.rate)
        ambient = ambient_record(built, n, args.rate, 0.004, rng)
        t_local = np.arange(n) / args.rate
        keep = rng.random(n) >= 0.02
        stamps = T0 + start + t_local + rng.normal(0, 1e-3, n)
        grid = np.arange(acc.shape[0]) * built.dt
        values = np.stack([np.interp(t_local, grid, acc[:, j]) + ambient[:, j] + 3e-3 * rng.standard_normal(n)
                           for j in range(len(names))], axis=1)
        queue.put((T0 + entries, stamps, keep, values))
    queue.put(None)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--hours', type=float, default=4.0)
    p.add_argument('--rate', type=float, default=200.0)
    p.add_argument('--spacing', type=float, default=10.0, help='s between vehicles')
    p.add_argument('--imus', type=int, default=4, choices=(1, 2, 3, 4))
    p.add_argument('--seed', type=int, default=1)
    args = p.parse_args()
    print(f'bench_soak: {args.hours:g} h at {args.rate:g} Hz, {args.imus} IMUs, a vehicle every {args.spacing:g} s; '
          f'{load_text()}', file=sys.stderr)

    spec = yaml.safe_load((ROOT / 'config' / 'ss25_sprung_mass.yaml').read_text())
    spec['sensors'] = [{'name': f'imu_{i}', 'x': x} for i, x in enumerate((12.5, 6.25, 3.125, 18.75)[:args.imus])]
    with tempfile.TemporaryDirectory() as tmp:
        scenario = Path(tmp) / 'soak.yaml'
        scenario.write_text(yaml.safe_dump(spec))
        built = build(load_scenario(str(scenario)))
        names = sorted(built.sensors)
        xy = np.array([built.sensors[n] for n in names])
        template = run(built).result.acceleration(xy[:, 0], xy[:, 1]).T
        crossing_s = built.n_steps * built.dt
        log = EventLog(str(Path(tmp) / 'events.jsonl'))
        detector = OnsetDetector(OnsetTuning(hold_s=crossing_s + 0.5))
        buffers = [SampleBuffer(120.0) for _ in names]
        detector_index = names.index('imu_0')
        pending, closing, truth = [], [], []
        rss, stats = [], {'events': 0, 'latency': [], 'error': [], 'false': 0}
        import multiprocessing

        ctx = multiprocessing.get_context('spawn')
        queue = ctx.Queue(maxsize=2)
        worker = ctx.Process(target=_generate, args=(str(scenario), args, queue), daemon=True)
        worker.start()
        wall0 = time.perf_counter()
        c = 0
        while (chunk := queue.get()) is not None:
            chunk_entries, stamps, keep, values = chunk
            truth += list(chunk_entries)
            for i in np.flatnonzero(keep):
                t = float(stamps[i])
                row = values[i]
                for j, buf in enumerate(buffers):
                    buf.add(t, float(row[j]))
                for onset in detector.push(t, float(row[detector_index])):
                    pending.append(onset)
                while pending and buffers[0].latest >= pending[0].t_pick_s + 1.25:
                    onset = pending.pop(0)
                    first = refine_entry(buffers, template, built.dt, onset.t_pick_s, 500.0, after_s=1.0)
                    closing.append((onset, first))
                while closing and buffers[0].latest >= closing[0][1] + crossing_s + 1.0:
                    onset, first = closing.pop(0)
                    final = refine_entry(buffers, template, built.dt, first, 500.0, search=(-0.1, 0.1),
                                         after_s=crossing_s + 0.5)
                    twin = TwinSeries(final, built.dt, template[0])
                    metrics = compare_window(twin, buffers[names.index('imu_0')], final, final + crossing_s)
                    nearest = min(truth[-40:], key=lambda e: abs(e - final))
                    if abs(nearest - final) > 0.5:
                        stats['false'] += 1
                    else:
                        stats['latency'].append(onset.t_trigger_s - nearest)
                        stats['error'].append(final - nearest)
                    stats['events'] += 1
                    log.append({'index': stats['events'], 't_enter_s': final, 'onset': onset.to_json(), **metrics})
            c += 1
            if c % 10 == 0:
                rss.append({'stream_h': round(c * CHUNK_S / 3600, 3), 'rss_kb': rss_kb(),
                            'wall_s': round(time.perf_counter() - wall0, 1)})
                print(f'  {rss[-1]}', file=sys.stderr)
        worker.join()
        lines = len(EventLog.read(log.path))
    warm = [r for r in rss if r['stream_h'] >= 1 / 3]
    growth = (np.polyfit([r['stream_h'] for r in warm], [r['rss_kb'] for r in warm], 1)[0] / 1024
              if len(warm) >= 2 else None)
    err, lat = np.array(stats['error']), np.array(stats['latency'])
    out = {'hours': args.hours, 'rate_hz': args.rate, 'imus': args.imus, 'spacing_s': args.spacing,
           'vehicles': len(truth), 'events': stats['events'], 'log_lines': lines, 'false': stats['false'],
           'missed': len(truth) - (stats['events'] - stats['false']),
           'latency_s': {'median': float(np.median(lat)), 'max': float(lat.max())} if lat.size else None,
           'entry_error_s': {'mean': float(err.mean()), 'std': float(err.std()), 'max_abs': float(np.abs(err).max()),
                             'slope_per_event': float(np.polyfit(np.arange(err.size), err, 1)[0])} if err.size > 1
           else None,
           'rss_growth_mb_per_h': growth, 'rss': rss, 'detector': detector.state(),
           'wall_s': round(time.perf_counter() - wall0, 1), 'load': load_text()}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
