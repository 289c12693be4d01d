"""Benchmark: the cost of ``bag modes`` (OMA) against the record's duration, and archive throughput.

Records: ``config/ss25_sprung_mass.yaml`` with three IMUs (1/4, 1/2, 3/4 span), ``synth_record`` at 100 Hz,
5 mm/s² ambient, 2 mm/s² noise, one vehicle per 2 minutes, mcap. For each duration: the read and detection
pass (``read_ambient``) and the modal analysis (``identify_modes`` with the twin pairing), best of
``--repeats`` run round-robin over the durations, as ratios against the shortest record's in the same run.
``--archive N``: N two-minute records reduced by ``track``'s archive runner (``run_archive``) in this
process, on a 1-worker and on a 2-worker Dask LocalCluster (cluster start-up included), in bags per minute. Run:

    .venv/bin/python bench/bench_modes.py [--minutes 2.5,5,10,20] [--repeats 2] [--archive 8]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

for _name in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_name, '1')

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.timing import footer, header, time_interleaved  # noqa: E402

SS25 = ROOT / 'config' / 'ss25_sprung_mass.yaml'
THREE_IMUS = 'sensors=[{name: a_quarter, x: 6.25}, {name: b_mid, x: 12.5}, {name: c_three_quarter, x: 18.75}]'


def _record(out: Path, minutes: float, seed: int, built) -> Path:
    import numpy as np

    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_record
    duration = 60.0 * minutes
    events = [VehicleEvent(float(t), 20.0 + 5 * (i % 3)) for i, t in enumerate(np.arange(30.0, duration - 20, 120.0))]
    synth_record(built, events, out, SynthOptions(rate_hz=100.0, noise_std=2e-3, ambient_rms=5e-3, seed=seed,
                                                  include_position=False, epoch_ns=1_765_000_000 * 10**9 + seed),
                 duration)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--minutes', default='2.5,5,10,20')
    parser.add_argument('--repeats', type=int, default=2)
    parser.add_argument('--archive', type=int, default=8, metavar='N', help='bags of the archive case (0: skip)')
    args = parser.parse_args()
    from vbi_twin.analysis.modes import ModesOptions, modes_of_record, read_ambient
    from vbi_twin.analysis.twin import load_built
    header('bag modes: OMA cost against the record duration; archive throughput')
    built = load_built(SS25, overrides=[THREE_IMUS])
    minutes = [float(m) for m in args.minutes.split(',')]
    with tempfile.TemporaryDirectory() as tmp:
        records = {}
        for i, m in enumerate(minutes):
            bag = _record(Path(tmp) / f'rec_{i}', m, 10 + i, built)
            records[m] = read_ambient(bag, built, ModesOptions())
        # round-robin over the durations, so a change of the machine's load hits them alike
        read = time_interleaved({m: (lambda b=Path(tmp) / f'rec_{i}': read_ambient(b, built, ModesOptions()))
                                 for i, m in enumerate(minutes)}, args.repeats)
        oma = time_interleaved({m: (lambda r=records[m]: modes_of_record(r, built)) for m in minutes}, args.repeats)
        base_read, base_oma = min(read[minutes[0]].seconds), min(oma[minutes[0]].seconds)
        print(f'{"minutes":>8} {"read+detect s":>14} {"ratio":>6} {"OMA s":>7} {"ratio":>6} {"ambient s":>9} modes')
        for m in minutes:
            r, o = min(read[m].seconds), min(oma[m].seconds)
            n_modes = len(modes_of_record(records[m], built).modes)
            print(f'{m:8.1f} {r:14.2f} {r / base_read:6.2f} {o:7.2f} {o / base_oma:6.2f} {records[m].ambient_s:9.0f} '
                  f'{n_modes:5d}')
        if args.archive:
            from vbi_twin.analysis.tracking import TrackTask
            from vbi_twin.sweep.archive import run_archive
            from vbi_twin.sweep.backends import Backend
            bags = [_record(Path(tmp) / f'arch_{k}', 2.0, 100 + k, built) for k in range(args.archive)]
            tasks = [TrackTask(k, str(b), str(SS25), (THREE_IMUS,)) for k, b in enumerate(bags)]
            for backend in (Backend('serial', 1), Backend('dask', 1, 'local'), Backend('dask', 2, 'local')):
                t0 = time.perf_counter()
                out = run_archive(tasks, backend)
                wall = time.perf_counter() - t0
                assert len(out.rows) == len(tasks), out.skipped
                print(f'archive of {len(tasks)} two-minute bags on {backend.describe()}: {wall:.1f} s, '
                      f'{60 * len(tasks) / wall:.1f} bags/min')
    footer()


if __name__ == '__main__':
    main()
