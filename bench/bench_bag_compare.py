"""Benchmark: streaming comparison of a one-hour, 1 kHz, 4-sensor IMU bag in bounded memory.

The bag (mcap, zstd chunks) is generated in a temporary directory: an hour of white noise (σ = 1 mm/s²)
at 1 kHz on four deck IMUs of the lab beam, with one twin crossing injected at t = 1234.567 s, and no
vehicle/position topic, so ``bag compare`` aligns by streaming cross-correlation over the whole hour and
then streams it again for the metrics (``window='full'``); before that, every mcap record is checked once
(``bag_info(verify=True)``, timed apart as ``verify_seconds``). Generation and comparison run in separate
child processes; each reports its own peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``). The same
comparison of a one-minute bag gives the baseline: bounded memory means the two peaks are about equal.
Wall-clock on a shared 2-core machine: noisy. Run:

    .venv/bin/python bench/bench_bag_compare.py [--minutes 60] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from timing import footer, header  # noqa: E402

LAB = ROOT / 'config' / 'lab_beam.yaml'
RATE_HZ = 1000.0
NOISE = 1e-3                  # m/s²
INJECTED_S = 1234.567         # bag time of the twin's t = 0 (clipped into shorter bags)
SENSORS = ('sensors=[{name: eighth_span, x: 0.27}, {name: quarter_span, x: 0.54}, '
           '{name: midspan, x: 1.08}, {name: three_quarter_span, x: 1.62}]')


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0      # Linux: KiB


def _twin():
    from vbi_twin.analysis.twin import twin_signals
    return twin_signals(LAB, overrides=[SENSORS])


def generate(out: Path, minutes: float) -> dict:
    """Write the bag block by block (10 s per block): memory independent of the duration."""
    from vbi_twin import bags
    from vbi_twin.analysis.synth import stamps_ns
    from vbi_twin.signals.dsp import UniformSignal, antialias
    twin = _twin()
    n_total = int(minutes * 60 * RATE_HZ)
    injected = min(INJECTED_S, max(0.0, minutes * 60 - twin.duration - 5.0) / 2)
    signals = {name: UniformSignal(antialias(v, twin.fs, RATE_HZ), twin.fs) for name, v in twin.sensors.items()}
    rng = np.random.default_rng(2024)
    block = int(10 * RATE_HZ)
    t0 = time.perf_counter()
    custom = {bags.SYNTHETIC_KEY: 'true', 'vbi_twin.generator': 'bench/bench_bag_compare.py'}
    with bags.BagRecorder(out, 'mcap', custom_data=custom, compress=True) as rec:
        topics = {name: bags.imu_topic(name) for name in sorted(signals)}
        for start in range(0, n_total, block):
            k = np.arange(start, min(start + block, n_total))
            stamps = stamps_ns(k.size, RATE_HZ, start_ns=int(round(start * 1e9 / RATE_HZ)))
            t = k / RATE_HZ
            payloads = {}
            for name, sig in signals.items():
                acc = np.zeros((k.size, 3))
                acc[:, 2] = sig(t - injected) + rng.normal(0.0, NOISE, k.size) + twin.gravity
                payloads[name] = bags.encode_imu_batch(stamps, acc, f'{name}_imu_synthetic')
            for i in range(k.size):                       # interleaved in time, as a recorder writes
                for name, topic in topics.items():
                    rec.write(topic, bags.IMU_TYPE, int(stamps[i]), payloads[name][i])
    size = sum(p.stat().st_size for p in out.iterdir())
    return {'phase': 'generate', 'messages': n_total * len(signals), 'bag_mb': size / 2**20,
            'seconds': time.perf_counter() - t0, 'injected_lag_s': injected, 'peak_rss_mb': _peak_rss_mb()}


def compare(bag: Path) -> dict:
    """Stream-compare the bag with the twin: cross-correlation pass + full-window metrics pass."""
    from vbi_twin import bags
    from vbi_twin.analysis.compare import CompareOptions, compare_bag
    twin = _twin()
    rss_twin = _peak_rss_mb()
    t0 = time.perf_counter()
    info = bags.bag_info(bag, verify=True)     # compare_bag's own record check, timed apart (then cached)
    verify_seconds = time.perf_counter() - t0
    assert info.verified, info.warnings
    t1 = time.perf_counter()
    quality = _content_pass(bag, info)             # the same pass compare_bag makes, timed apart
    quality_seconds = time.perf_counter() - t1
    t2 = time.perf_counter()
    result = compare_bag(bag, twin, CompareOptions(window='full', align='xcorr'))
    seconds = verify_seconds + time.perf_counter() - t2
    sensors = {name: {'lag_s': s.lag_s, 'samples': s.samples, 'correlation': s.correlation,
                      'xcorr_peak': s.xcorr_peak, 'rms_error': s.rms_error,
                      'dominant_frequencies_hz': s.dominant_frequencies_hz[:3]}
               for name, s in result.sensors.items()}
    assert all(q.intact for q in quality.values())
    return {'phase': 'compare', 'seconds': seconds, 'verify_seconds': verify_seconds,
            'quality_seconds': quality_seconds, 'load_average': os.getloadavg(), 'peak_rss_mb': _peak_rss_mb(),
            'peak_rss_after_twin_mb': rss_twin, 'sensors': sensors}


def _content_pass(bag: Path, info) -> dict:
    """The quality checks of every IMU topic over the whole bag (signals.quality), one streaming pass."""
    from vbi_twin import bags
    from vbi_twin.signals.quality import QualityChecker
    topics = bags.bridge_imu_sensors(info.topics).values()
    checkers = {t: QualityChecker(t, RATE_HZ, info.start_ns) for t in topics}
    for topic, block in bags.iter_imu_blocks(bag, topics):
        checkers[topic].push(block.stamp_ns, block.linear_acceleration[:, 2])
    return {t: c.finish() for t, c in checkers.items()}


def _child(phase: str, bag: Path, minutes: float) -> dict:
    cmd = [sys.executable, __file__, '--phase', phase, '--bag', str(bag), '--minutes', str(minutes)]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--minutes', type=float, default=60.0, help='bag duration, min (default 60)')
    parser.add_argument('--baseline-minutes', type=float, default=1.0, help='baseline bag duration, min')
    parser.add_argument('--phase', choices=('generate', 'compare'), help=argparse.SUPPRESS)
    parser.add_argument('--bag', type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase == 'generate':
        print(json.dumps(generate(args.bag, args.minutes)))
        return 0
    if args.phase == 'compare':
        print(json.dumps(compare(args.bag)))
        return 0
    header('streaming bag compare: a long IMU bag against a short one, time and peak memory (one run each)')
    with tempfile.TemporaryDirectory(prefix='vbi-bench-bags-') as tmp:
        report = {}
        for label, minutes in (('baseline', args.baseline_minutes), ('long', args.minutes)):
            bag = Path(tmp) / f'bag_{label}'
            gen = _child('generate', bag, minutes)
            cmp_ = _child('compare', bag, minutes)
            report[label] = {'minutes': minutes, 'generate': gen, 'compare': cmp_}
            lag_errors = [abs(s['lag_s'] - gen['injected_lag_s']) for s in cmp_['sensors'].values()]
            print(f'{label}: {minutes:g} min, {gen["messages"]} IMU messages, {gen["bag_mb"]:.0f} MiB bag '
                  f'(written in {gen["seconds"]:.0f} s, peak RSS {gen["peak_rss_mb"]:.0f} MiB); compare '
                  f'{cmp_["seconds"]:.0f} s (of which {cmp_["verify_seconds"]:.1f} s checking every record and '
                  f'{cmp_["quality_seconds"]:.1f} s the content checks, '
                  f'{cmp_["quality_seconds"] / cmp_["seconds"]:.0%}; load average {cmp_["load_average"][0]:.1f}), '
                  f'peak RSS {cmp_["peak_rss_mb"]:.0f} MiB '
                  f'(of which {cmp_["peak_rss_after_twin_mb"]:.0f} MiB after the twin simulation); '
                  f'injected crossing at {gen["injected_lag_s"]:.3f} s found within '
                  f'{max(lag_errors) * 1e3:.2f} ms', flush=True)
            shutil.rmtree(bag, ignore_errors=True)          # free the disk before the next bag
        ratio = report['long']['compare']['peak_rss_mb'] / report['baseline']['compare']['peak_rss_mb']
        print(f'peak RSS ratio {args.minutes:g} min / {args.baseline_minutes:g} min bag: {ratio:.2f} '
              '(bounded memory: ≈ 1)')
        print(json.dumps(report))
    footer()
    return 0


if __name__ == '__main__':
    sys.exit(main())
