"""``vbi-twin track BAGS_OR_DIR... --scenario S [--temperature TOPIC] [--json] [--plot PNG]``: the bridge
followed from record to record (modes, temperature, stiffness, novelty chart), on the sweep backends.

Exit codes: 0 ok, 2 bad input (one line naming the field), 1 runtime failure.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _is_bag(path: Path) -> bool:
    return path.is_file() and path.suffix in ('.mcap', '.db3') or path.is_dir() and (
        (path / 'metadata.yaml').is_file() or any(p.suffix in ('.mcap', '.db3') for p in path.iterdir()))


def find_bags(paths: list[str]) -> list[str]:
    """Each path that is a bag, and the bags directly inside each other directory (sorted by name)."""
    from vbi_twin.errors import FieldError
    out: list[str] = []
    for text in paths:
        path = Path(text)
        if not path.exists():
            raise FieldError('BAGS_OR_DIR', f'{text}: no such file or directory')
        if _is_bag(path):
            out.append(str(path))
            continue
        inside = sorted(str(p) for p in path.iterdir() if not p.name.startswith('.') and _is_bag(p))
        if not inside:
            raise FieldError('BAGS_OR_DIR', f'{text}: neither a bag nor a directory of bags')
        out.extend(inside)
    return list(dict.fromkeys(out))


def register(subparsers: Any) -> None:
    """Add ``track`` to the vbi-twin command."""
    from vbi_twin.bags.topics import TEMPERATURE_TOPIC
    from vbi_twin.cli.modes import _int_in, add_oma_arguments
    p = subparsers.add_parser(
        'track', help='follow the bridge over many records: modes, temperature, stiffness, novelty alarm',
        description='One row per record (OMA of its ambient stretches, temperature, identified stiffness scale), '
                    'a regression of the frequencies on temperature over a reference period and a novelty chart '
                    'with an alarm threshold from its false-alarm rate; the records run on the sweep backends '
                    '(resumable with --out); see docs/bags.md, "Tracking", and docs/sweeps.md.')
    p.add_argument('paths', nargs='+', metavar='BAGS_OR_DIR', help='bags, or directories holding bags')
    p.add_argument('--scenario', required=True, metavar='SCENARIO', help='scenario YAML file (bridge type beam)')
    p.add_argument('--temperature', default=TEMPERATURE_TOPIC, metavar='TOPIC',
                   help=f'sensor_msgs/Temperature topic (default {TEMPERATURE_TOPIC})')
    p.add_argument('--modes', type=_int_in('--modes', 1, 10), default=3, metavar='N',
                   help='bending modes tracked (default 3)')
    p.add_argument('--reference', type=_int_in('--reference', 4, 100_000), default=None, metavar='N',
                   help='the first N records (in time) are the reference period (default 8, or all but one)')
    p.add_argument('--chart', choices=('stiffness', 'frequencies'), default='stiffness',
                   help='features of the novelty chart: the identified stiffness scale (default; pools every mode) '
                        'or the tracked frequencies (one per mode)')
    p.add_argument('--false-alarm', type=float, default=0.01, metavar='P',
                   help='false-alarm rate per record of the chart\'s threshold, in (0, 0.5) (default 0.01)')
    p.add_argument('--workers', type=_int_in('--workers', 1, 256), default=1, metavar='N',
                   help='1: in this process (default); more: a Dask LocalCluster of N single-threaded workers')
    p.add_argument('--scheduler', metavar='ADDRESS', default=None,
                   help='run on the Dask scheduler at ADDRESS (tcp://host:8786), or "local" (LocalCluster)')
    p.add_argument('--out', metavar='TABLE', default=None,
                   help='the archive table (.csv or .parquet); makes the run resumable (rerun the same command)')
    p.add_argument('--fresh', action='store_true', help='with --out: recompute every record')
    p.add_argument('--plot', metavar='PNG', help='write the trend and the chart')
    p.add_argument('--allow-partial', action='store_true', help='use bags with gaps or damage, without them')
    add_oma_arguments(p)
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                   help='override a scenario field (repeatable)')
    p.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    p.set_defaults(func=_track)


def _track(args: argparse.Namespace) -> int:
    from vbi_twin.analysis.tracking import TrackTask, novelty_chart
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.cli.app import print_json
    from vbi_twin.errors import FieldError
    from vbi_twin.sweep.archive import run_archive
    from vbi_twin.sweep.backends import Backend
    try:
        if not (math.isfinite(args.false_alarm) and 0 < args.false_alarm < 0.5):
            raise FieldError('--false-alarm', f'must be in (0, 0.5), got {args.false_alarm}')
        bags = find_bags(args.paths)
        load_built(args.scenario, None, args.overrides)          # bad scenario: exit 2 before any work
        tasks = [TrackTask(i, bag, str(Path(args.scenario).resolve()), tuple(args.overrides), args.modes,
                           args.temperature, args.max_order, args.block_rows, args.blocks, tuple(args.event_margin),
                           args.allow_partial) for i, bag in enumerate(bags)]
        if args.scheduler:
            backend = Backend('dask', args.workers, args.scheduler)
        elif args.workers > 1:
            backend = Backend('dask', args.workers, 'local')
        else:
            backend = Backend('serial', 1)
        _log(f'{len(tasks)} records on {backend.describe()}')
        outcome = run_archive(tasks, backend, args.out, args.fresh,
                              progress=lambda done, total: _log(f'  {done} of {total} records'))
        for skip in outcome.skipped:
            _log(f'warning: {skip["path"]} skipped: {skip["error"]}')
        report = novelty_chart(outcome.rows, args.modes, args.reference, args.false_alarm, args.chart)
    except (ValueError, FieldError) as exc:
        _log(f'error: {exc}')
        return 2
    data = report.to_json()
    data.update(skipped=outcome.skipped, computed=outcome.computed, resumed=outcome.resumed,
                wall_s=outcome.wall_s, backend=outcome.backend)
    for rec in data['records']:
        freqs = ', '.join('-' if f is None else f'{f:.4f}' for f in rec['frequencies_hz'])
        temp = '-' if rec['temperature_c'] is None else f'{rec["temperature_c"]:.1f}'
        _log(f'  {rec["time"]}  T {temp} °C  f [{freqs}] Hz  stiffness {rec["stiffness_scale"] or float("nan"):.4f}'
             f'  novelty {rec["novelty"] or float("nan"):.2f}{"  ALARM" if rec["alarm"] else ""}')
    _log(f'threshold {report.threshold:.3f} (false-alarm rate {args.false_alarm:g} per record, reference: first '
         f'{report.reference} records)')
    if args.plot:
        try:
            from vbi_twin.analysis.tracking_plot import plot_tracking
            _log(f'plot: {plot_tracking(report, args.plot)}')
        except OSError as exc:
            _log(f'error: --plot {args.plot}: {exc}')
            return 1
    if args.json:
        print_json(data)
    return 0
