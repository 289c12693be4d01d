"""Benchmark: ``bag events`` on a one-hour, four-sensor, 128 Hz record with ten vehicle crossings.

The record (mcap) is made by ``vbi_twin.analysis.synth.synth_record`` from ``config/ss25_sprung_mass.yaml`` with
four deck IMUs (1/8, 1/4, 1/2 and 3/4 span): ten crossings of vehicle 0 at seeded entry times, speeds
(15–35 m/s) and mass scales (0.6–1.8), ambient vibration of 5 mm/s² RMS at midspan, 2 mm/s² sensor noise,
wall-clock stamps and no vehicle/position. ``events_report`` (what ``vbi-twin bag events`` runs) then
detects (one streaming pass) and identifies every event; it runs in a child process that reports its peak
RSS, and the same run on a one-minute record with one crossing gives the memory baseline. Printed: the
time per event identified, the detection pass, the errors against the truth and the load average (the
machine is shared: figures move with the load). Run:

    .venv/bin/python bench/bench_events.py [--minutes 60] [--events 10] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.timing import footer, header, load_text  # noqa: E402

SS25 = ROOT / 'config' / 'ss25_sprung_mass.yaml'
SENSORS = ('sensors=[{name: eighth_span, x: 3.125}, {name: quarter_span, x: 6.25}, {name: midspan, x: 12.5}, '
           '{name: three_quarter_span, x: 18.75}]')
EPOCH_NS = 1_765_800_000_000_000_000


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0      # Linux: KiB


def _truth(minutes: float, count: int) -> list[dict]:
    """``count`` crossings spread over the record, seeded: one per slot of equal length, at a random
    point of its first half."""
    rng = np.random.default_rng(8)
    slot = minutes * 60.0 / count
    return [{'t_enter_s': round(float(i * slot + rng.uniform(0.1, 0.5) * slot), 3),
             'speed_m_s': round(float(rng.uniform(15.0, 35.0)), 2),
             'mass_scale': round(float(rng.uniform(0.6, 1.8)), 3)} for i in range(count)]


def generate(out: Path, minutes: float, count: int) -> dict:
    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_record
    from vbi_twin.analysis.twin import load_built
    built = load_built(SS25, overrides=[SENSORS])
    truth = _truth(minutes, count)
    t0 = time.perf_counter()
    synth_record(built, [VehicleEvent(e['t_enter_s'], e['speed_m_s'], e['mass_scale']) for e in truth], out,
                 SynthOptions(noise_std=2e-3, ambient_rms=5e-3, seed=4, include_position=False, epoch_ns=EPOCH_NS),
                 duration_s=minutes * 60.0)
    size = sum(p.stat().st_size for p in out.rglob('*') if p.is_file())
    return {'phase': 'generate', 'seconds': time.perf_counter() - t0, 'bag_mb': size / 2**20, 'truth': truth,
            'messages': int(4 * (minutes * 60 * 128 + 1)), 'peak_rss_mb': _peak_rss_mb()}


def events(bag: Path, repeats: int) -> dict:
    from vbi_twin.analysis.events import BagStreams, detect_events, events_report
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.bags.reader import bag_info
    built = load_built(SS25, overrides=[SENSORS])
    t0 = time.perf_counter()
    bag_info(bag, verify=True)                       # every record checked once (then cached), timed apart
    verify_s = time.perf_counter() - t0
    streams = BagStreams(bag, sorted(built.sensors), built.gravity)
    t0 = time.perf_counter()
    plain = _plain_read(bag, list(streams.topics.values()))
    plain_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    detected = detect_events(streams)
    detect_s = time.perf_counter() - t0
    runs, loads, inside, report = [], [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        report = events_report(bag, built)
        runs.append(time.perf_counter() - t0)
        loads.append(os.getloadavg()[0])
        inside.append(report.timings)
    assert report is not None
    found = [{'t_enter_s': e.t_enter_s, 'speed_m_s': e.speed_m_s, 'mass_scale': e.mass_scale,
              'sigma_t_enter_s': e.sigma_t_enter_s, 'sigma_speed_m_s': e.sigma_speed_m_s,
              'sigma_mass_scale': e.sigma_mass_kg / report.nominal_mass_kg,
              'nrmse_max': max(e.nrmse.values())} for e in report.events]
    return {'phase': 'events', 'seconds': runs, 'loads': loads, 'timings': inside, 'verify_seconds': verify_s,
            'detect_seconds': detect_s, 'plain_read_seconds': plain_s, 'plain_read_messages': plain,
            'detected': len(detected), 'events': found, 'peak_rss_mb': _peak_rss_mb()}


def _plain_read(bag: Path, topics: list[str]) -> int:
    """The plain rosbags read of the IMU topics, every message's bytes, nothing decoded: the reference of the
    same-run ratio (its count of messages)."""
    from rosbags.rosbag2 import Reader
    count = 0
    with Reader(bag) as reader:
        for _ in reader.messages([c for c in reader.connections if c.topic in topics]):
            count += 1
    return count


def _child(phase: str, bag: Path, minutes: float, count: int, repeats: int) -> dict:
    cmd = [sys.executable, __file__, '--phase', phase, '--bag', str(bag), '--minutes', str(minutes),
           '--events', str(count), '--repeats', str(repeats)]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _errors(truth: list[dict], found: list[dict]) -> dict[str, float]:
    """Largest |error| and largest |error| / σ over the events (matched in order)."""
    out = {}
    for key, unit in (('t_enter_s', 1.0), ('speed_m_s', 1.0), ('mass_scale', 1.0)):
        err = [abs(f[key] - t[key]) for t, f in zip(truth, found, strict=True)]
        z = [e / f[f'sigma_{key}'] for e, f in zip(err, found, strict=True)]
        out[key] = max(err) * unit
        out[f'{key}_z'] = max(z)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--minutes', type=float, default=60.0, help='record length, min (default 60)')
    parser.add_argument('--events', type=int, default=10, help='crossings in the record (default 10)')
    parser.add_argument('--repeats', type=int, default=1, help='best of N runs of bag events (default 1)')
    parser.add_argument('--baseline-minutes', type=float, default=1.0, help='memory baseline record, min')
    parser.add_argument('--phase', choices=('generate', 'events'), help=argparse.SUPPRESS)
    parser.add_argument('--bag', type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase == 'generate':
        print(json.dumps(generate(args.bag, args.minutes, args.events)))
        return 0
    if args.phase == 'events':
        print(json.dumps(events(args.bag, args.repeats)))
        return 0
    header('bag events: one-hour, four-sensor, 128 Hz record with vehicle crossings (bench/bench_events.py)')
    report = {}
    with tempfile.TemporaryDirectory(prefix='vbi-bench-events-') as tmp:
        for label, minutes, count, repeats in (('baseline', args.baseline_minutes, 1, 1),
                                               ('long', args.minutes, args.events, args.repeats)):
            bag = Path(tmp) / label
            gen = _child('generate', bag, minutes, count, 1)
            ev = _child('events', bag, minutes, count, repeats)
            best_i = int(np.argmin(ev['seconds']))
            best = ev['seconds'][best_i]
            n = len(ev['events'])
            per_event = ev['timings'][best_i]['identify'] / n if n else float('nan')
            err = _errors(gen['truth'], ev['events']) if n == count else {}
            report[label] = {'minutes': minutes, 'generate': gen, 'events': ev, 'errors': err}
            print(f'{label}: {minutes:g} min, {gen["messages"]} IMU messages ({gen["bag_mb"]:.0f} MiB, written in '
                  f'{gen["seconds"]:.0f} s); bag events best of {len(ev["seconds"])}: {best:.1f} s '
                  f'(load {ev["loads"][best_i]:.1f}), of which detection {ev["timings"][best_i]["detect"]:.1f} s '
                  f'(one streaming pass), fit {ev["timings"][best_i]["identify"]:.1f} s; {n} of {count} events, '
                  f'{per_event:.2f} s per event identified; peak RSS {ev["peak_rss_mb"]:.0f} MiB', flush=True)
            print(f'  same run: detection pass alone {ev["detect_seconds"]:.1f} s vs plain rosbags read of the same '
                  f'{ev["plain_read_messages"]} IMU messages (bytes only, nothing decoded) '
                  f'{ev["plain_read_seconds"]:.1f} s: ratio {ev["detect_seconds"] / ev["plain_read_seconds"]:.2f}; '
                  f'record check {ev["verify_seconds"]:.1f} s before that', flush=True)
            if err:
                print(f'  largest errors vs truth: t_enter {err["t_enter_s"] * 1e3:.3f} ms '
                      f'({err["t_enter_s_z"]:.1f} σ), speed {err["speed_m_s"]:.4f} m/s ({err["speed_m_s_z"]:.1f} σ), '
                      f'mass scale {err["mass_scale"]:.4f} ({err["mass_scale_z"]:.1f} σ)', flush=True)
    ratio = report['long']['events']['peak_rss_mb'] / report['baseline']['events']['peak_rss_mb']
    print(f'peak RSS ratio {args.minutes:g} min / {args.baseline_minutes:g} min record: {ratio:.2f} '
          '(bounded memory: ≈ 1)')
    print(f'target: ≤ 60 s for the hour; {load_text()}')
    footer()
    print(json.dumps(report))
    return 0


if __name__ == '__main__':
    sys.exit(main())
