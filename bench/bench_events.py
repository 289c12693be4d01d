"""Benchmark: ``bag events`` on a one-hour, four-IMU, 128 Hz traffic record (120 vehicles, 20 % overlapping)
with a 20-mode ``selection: all`` nominal scenario; and ``bag compare --speed auto`` against ``--speed V``.

The record comes from ``test/trafficdata.py`` (the generator of the identification tests): half_car trucks
(suspension, tyres; 5–40 t, wheelbase 3.6–7 m, load split 0.55–0.75) coupled to a 28 m girder with ζ = 1.2 %,
each on its own seeded ISO 8608 A or B road, in both directions, 14–28 m/s; 96 alone and 12 overlapping pairs
(6 platoons 0.8–1.5 s apart, 6 meeting pairs), ambient vibration 4 mm/s² and 2 mm/s² noise, wall-clock
stamps, no vehicle/position. The nominal scenario differs in damping (1.5 %), vehicle (a generic 15.6 t
half_car) and road (smooth), and has 20 modes. ``events_report`` (what ``vbi-twin bag events`` runs) detects
and identifies; each identified vehicle is matched to the nearest true one of the same direction whose entry
is within 1.5 s. Printed: the time (and per vehicle), found / missed / false, the error distributions
(median and 90th percentile), the share of truths inside ±1σ, the load. Run:

    .venv/bin/python bench/bench_events.py [--minutes 60] [--vehicles 120] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'test'))

from bench.timing import footer, header, load_text  # noqa: E402


def traffic(minutes: float, count: int, seed: int = 18) -> list:
    """``count`` trucks over the record: 80 % alone, 20 % in overlapping pairs (half platoons, half meeting)."""
    from trafficdata import Truck
    rng = np.random.default_rng(seed)
    n_pairs = int(round(0.1 * count))
    slots = count - n_pairs                       # one slot per single truck or pair
    slot = minutes * 60.0 / slots
    pair_slots = set(rng.choice(slots, n_pairs, replace=False).tolist())
    out = []

    def draw(t: float, direction: int) -> Truck:
        return Truck(round(t, 3), round(float(rng.uniform(14, 28)), 2), direction,
                     round(float(rng.uniform(5e3, 40e3)), -1), round(float(rng.uniform(3.6, 7.0)), 2),
                     round(float(rng.uniform(0.55, 0.75)), 3), str(rng.choice(['A', 'B'])), int(rng.integers(1e6)))
    for i in range(slots):
        t = i * slot + float(rng.uniform(0.1, 0.4)) * slot
        first = draw(t, int(rng.choice([1, -1])))
        out.append(first)
        if i in pair_slots:
            meeting = len([p for p in pair_slots if p < i]) % 2 == 1
            out.append(draw(t + float(rng.uniform(0.2, 0.6) if meeting else rng.uniform(0.8, 1.5)),
                            -first.direction if meeting else first.direction))
    return out


def _match(trucks: list, events: list) -> tuple[list[tuple], list, list]:
    """(pairs (truck, event), missed trucks, false events): nearest entry, same direction, within 1.5 s."""
    used, pairs, missed = set(), [], []
    for truck in trucks:
        direction = 'forward' if truck.direction > 0 else 'reverse'
        best = None
        for k, e in enumerate(events):
            if k in used or e.direction != direction or not math.isfinite(e.t_enter_s):
                continue
            d = abs(e.t_enter_s - truck.t_enter_s)
            if d <= 1.5 and (best is None or d < best[0]):
                best = (d, k)
        if best is None:
            missed.append(truck)
        else:
            used.add(best[1])
            pairs.append((truck, events[best[1]]))
    return pairs, missed, [e for k, e in enumerate(events) if k not in used]


def _stats(values: list[float]) -> str:
    a = np.abs(np.asarray(values, float))
    return f'median {np.median(a):.3g}, 90 % {np.percentile(a, 90):.3g}, max {a.max():.3g}' if a.size else 'none'


def events_bench(minutes: float, count: int, repeats: int, tmp: Path) -> dict:
    from trafficdata import FOUR_IMUS, GIRDER, traffic_record, write_scenarios

    from vbi_twin.analysis.events import events_report
    from vbi_twin.analysis.twin import load_built
    truth_yaml, _ = write_scenarios(tmp, sensors=FOUR_IMUS)
    nominal = tmp / 'girder20.yaml'
    nominal.write_text(GIRDER.format(name='girder20', modes=20, zeta=0.015, sensors=FOUR_IMUS))
    trucks = traffic(minutes, count)
    t0 = time.perf_counter()
    bag = traffic_record(truth_yaml, trucks, tmp / 'record', minutes * 60.0, seed=4)
    generate_s = time.perf_counter() - t0
    built = load_built(nominal)
    runs, loads, report = [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        report = events_report(bag, built)
        runs.append(time.perf_counter() - t0)
        loads.append(os.getloadavg()[0])
    assert report is not None
    pairs, missed, false = _match(trucks, report.events)
    heavy = [p for p in pairs if p[0].mass_kg > 3500]
    single = [(t, e) for t, e in heavy if not e.overlaps_with]
    overlapping = [(t, e) for t, e in heavy if e.overlaps_with]
    err = {
        'mass_single_rel': [(e.mass_kg - t.mass_kg) / t.mass_kg for t, e in single],
        'mass_overlapping_rel': [(e.mass_kg - t.mass_kg) / t.mass_kg for t, e in overlapping],
        'speed_rel': [(e.speed_m_s - t.speed_m_s) / t.speed_m_s for t, e in heavy],
        'entry_s': [e.t_enter_s - t.t_enter_s for t, e in heavy]}
    cover = {'mass': float(np.mean([abs(e.mass_kg - t.mass_kg) <= e.sigma_mass_kg for t, e in heavy])),
             'speed': float(np.mean([abs(e.speed_m_s - t.speed_m_s) <= e.sigma_speed_m_s for t, e in heavy])),
             'entry': float(np.mean([abs(e.t_enter_s - t.t_enter_s) <= e.sigma_t_enter_s for t, e in heavy]))}
    best = int(np.argmin(runs))
    return {'seconds': runs, 'loads': loads, 'best': runs[best], 'timings': report.timings, 'generate_s': generate_s,
            'trucks': len(trucks), 'found': len(pairs), 'missed': len(missed), 'false': len(false),
            'missed_heavy': sum(t.mass_kg > 3500 for t in missed), 'errors': err, 'coverage': cover,
            'within_goal': {'mass_single_10pct': float(np.mean(np.abs(err['mass_single_rel']) <= 0.10)),
                            'mass_overlapping_15pct': float(np.mean(np.abs(err['mass_overlapping_rel']) <= 0.15)),
                            'speed_2pct': float(np.mean(np.abs(err['speed_rel']) <= 0.02)),
                            'entry_50ms': float(np.mean(np.abs(err['entry_s']) <= 0.05))}}


def compare_bench(repeats: int, tmp: Path) -> dict:
    """``bag compare`` of a late single crossing without vehicle/position: ``--speed auto`` (the speed
    identified from the event, on the one built scenario) vs ``--speed 25``, interleaved, best of N."""
    import contextlib
    import io

    from vbi_twin.cli import main
    ss25 = str(ROOT / 'config' / 'ss25_sprung_mass.yaml')
    bag = tmp / 'single'
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        main(['bag', 'synth', ss25, '--out', str(bag), '--event', '10,25', '--tail', '6', '--no-position',
              '--noise', '0.002', '--ambient-rms', '0.004'])
    times: dict[str, list[float]] = {'25': [], 'auto': []}
    for _ in range(repeats):
        for speed in times:
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                assert main(['bag', 'compare', str(bag), '--scenario', ss25, '--speed', speed]) == 0
            times[speed].append(time.perf_counter() - t0)
    return {'given_s': min(times['25']), 'auto_s': min(times['auto']),
            'ratio': min(times['auto']) / min(times['25'])}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--minutes', type=float, default=60.0, help='record length, min (default 60)')
    parser.add_argument('--vehicles', type=int, default=120, help='trucks in the record (default 120)')
    parser.add_argument('--repeats', type=int, default=1, help='best of N runs of bag events (default 1)')
    parser.add_argument('--compare-repeats', type=int, default=3, help='best of N of each compare (default 3)')
    args = parser.parse_args()
    header('bag events on a one-hour traffic record; bag compare --speed auto vs --speed V (bench/bench_events.py)')
    with tempfile.TemporaryDirectory(prefix='vbi-bench-events-') as tmp:
        cmp = compare_bench(args.compare_repeats, Path(tmp))
        print(f'bag compare, late crossing, no position: --speed 25 {cmp["given_s"]:.2f} s, --speed auto '
              f'{cmp["auto_s"]:.2f} s: ratio {cmp["ratio"]:.2f} (goal ≤ 2); {load_text()}', flush=True)
        ev = events_bench(args.minutes, args.vehicles, args.repeats, Path(tmp))
    err = ev['errors']
    print(f'bag events: {args.minutes:g} min, 4 IMUs, 128 Hz, {ev["trucks"]} trucks (record written in '
          f'{ev["generate_s"]:.0f} s); best of {len(ev["seconds"])}: {ev["best"]:.1f} s (detection '
          f'{ev["timings"]["detect"]:.1f} s, identification {ev["timings"]["identify"]:.1f} s, '
          f'{ev["timings"]["identify"] / max(1, ev["found"]):.2f} s per vehicle found), goal ≤ 120 s')
    print(f'  found {ev["found"]}, missed {ev["missed"]} (over 3.5 t: {ev["missed_heavy"]}), false {ev["false"]}')
    print(f'  |mass error| single: {_stats(err["mass_single_rel"])}; '
          f'overlapping: {_stats(err["mass_overlapping_rel"])}')
    print(f'  |speed error| (relative): {_stats(err["speed_rel"])}; |entry error| s: {_stats(err["entry_s"])}')
    print(f'  within the goals: {json.dumps(ev["within_goal"])}; inside ±1σ: {json.dumps(ev["coverage"])}')
    print(load_text())
    footer()
    print(json.dumps({'compare': cmp, 'events': ev}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
