"""``vbi-twin sweep``: DAF over speed × road class × seed × vehicle, with table, statistics and plot.

Registered into the ``vbi-twin`` CLI by ``register(subparsers)``. Exit codes: 0 ok, 2 bad input
(scenario, options, output table of another sweep), 1 runtime failure or interruption (rerun the
same command to resume). ``--json`` prints exactly one JSON object on stdout; logs and the progress
bar go to stderr.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from pathlib import Path
from typing import Any

from vbi_twin.bounded import checked_file
from vbi_twin.errors import FieldError
from vbi_twin.numbers import finite_or_none as _finite
from vbi_twin.sweep.grid import (
    DEFAULT_CHUNK_SIZE,
    MAX_CHUNK_SIZE,
    SweepGrid,
    parse_road_classes,
    parse_seeds,
    parse_speeds,
    parse_vehicles,
)
from vbi_twin.sweep.stats import DEFAULT_CODE_DAF, daf_statistics, grouped_statistics

log = logging.getLogger('vbi_twin.sweep')

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``vbi-twin sweep`` (SCENARIO, --set and --json shared with the other commands)."""
    from vbi_twin.cli import add_scenario_arguments

    add_scenario_arguments(parser)
    parser.add_argument('--speeds', required=True, metavar='V1,V2,...|START:STOP:COUNT',
                        help='speeds in m/s: a list "10,20,30" or a range "START:STOP:COUNT" (inclusive)')
    parser.add_argument('--road-classes', default=None, metavar='A,B,...',
                        help='ISO 8608 classes "A,B,C" (A-H, or smooth); default: the scenario\'s road')
    parser.add_argument('--seeds', default=None, metavar='N|S1,S2,...',
                        help='roughness replicates: a count N (seeds 0..N-1) or a list "3,7,11"; default 0')
    parser.add_argument('--vehicles', default=None, metavar='NAME,...',
                        help='vehicle variants: names of the scenario\'s vehicles, preset types '
                             '(lab_vehicle) or NAME=FILE.yaml; default: the scenario\'s vehicles')
    parser.add_argument('--out', type=Path, default=None, metavar='TABLE',
                        help='result table TABLE.csv or TABLE.parquet; makes the sweep resumable')
    parser.add_argument('--fresh', action='store_true',
                        help='discard the parts of --out and start over (the old table is replaced when the new '
                             'one is complete)')
    parser.add_argument('--plot', type=Path, default=None, metavar='PNG',
                        help='PNG of DAF against speed with percentile bands')
    parser.add_argument('--code-daf', type=float, default=DEFAULT_CODE_DAF, metavar='DAF',
                        help='code DAF for the exceedance probability (default 1.33: AASHTO IM = 0.33)')
    parser.add_argument('--scheduler', default=None, metavar='ADDRESS|local',
                        help='Dask scheduler address (tcp://host:8786), or "local" to start a LocalCluster')
    parser.add_argument('--workers', type=int, default=2, metavar='N',
                        help='local worker processes (default 2; 1 = in this process); LocalCluster size')
    parser.add_argument('--chunk-size', type=int, default=DEFAULT_CHUNK_SIZE, metavar='N',
                        help=f'rows per batch (default {DEFAULT_CHUNK_SIZE}); rows of a batch share bridge '
                             'and vehicle and are stepped together')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def register(subparsers: Any) -> None:
    """Add ``sweep`` to the ``vbi-twin`` sub-commands."""
    parser = subparsers.add_parser(
        'sweep', help='DAF over speed x road class x seed x vehicle (table, statistics, plot)',
        description='DAF at midspan over a grid of speed x road class x seed x vehicle; '
        'table (CSV/Parquet, resumable), statistics, plot; local processes or Dask.')
    add_arguments(parser)
    parser.set_defaults(func=handle_sweep)


def _parse_vehicle_items(text: str | None) -> tuple[tuple[str | None, ...], dict[str, str]]:
    """Names and NAME=FILE.yaml variants of ``--vehicles``."""
    names = parse_vehicles(text)
    files: dict[str, str] = {}
    plain: list[str | None] = []
    for item in names:
        if item is not None and '=' in item:
            name, _, file = item.partition('=')
            name, path = name.strip(), Path(file.strip())
            if not name or not path.exists():
                raise FieldError('--vehicles', f'{item!r}: need NAME=FILE.yaml with an existing file')
            checked_file(path, '--vehicles', 'vehicles')
            files[name] = str(path.resolve())
            plain.append(name)
        else:
            plain.append(item)
    return tuple(plain), files


def build_grid(args: argparse.Namespace) -> tuple[SweepGrid, dict[str, str]]:
    """The grid and vehicle files of the options, checked (FieldError names the option)."""
    if args.workers < 1 or args.workers > 256:
        raise FieldError('--workers', f'must be in 1..256, got {args.workers}')
    if not 1 <= args.chunk_size <= MAX_CHUNK_SIZE:
        raise FieldError('--chunk-size', f'must be in 1..{MAX_CHUNK_SIZE}, got {args.chunk_size}')
    if not math.isfinite(args.code_daf) or args.code_daf <= 0:
        raise FieldError('--code-daf', f'must be finite and > 0, got {args.code_daf}')
    vehicles, files = _parse_vehicle_items(args.vehicles)
    grid = SweepGrid(speeds=parse_speeds(args.speeds), road_classes=parse_road_classes(args.road_classes),
                     seeds=parse_seeds(args.seeds), vehicles=vehicles)
    grid.check_size()
    return grid, files


def check_against_scenario(args: argparse.Namespace, grid: SweepGrid, files: dict[str, str]) -> str:
    """Validate the scenario and every vehicle variant, and the worker processes against the memory limit,
    before any work; returns the scenario name."""
    from vbi_twin.scenario import load_scenario, scenario_from_mapping
    from vbi_twin.sweep.backends import backend_from_options, check_workers_memory
    from vbi_twin.sweep.crossing import _base_mapping, resolve_vehicle, road_is_random
    from vbi_twin.sweep.runner import sweep_fingerprint

    scenario = load_scenario(args.scenario, args.overrides)
    groups = len(grid.road_classes) * len(grid.vehicles)        # chunks never mix (vehicle, road class)
    n_chunks = groups * math.ceil(len(grid.speeds) * len(grid.seeds) / args.chunk_size)
    check_workers_memory(backend_from_options(args.scheduler, args.workers), scenario.simulation.memory_limit_gb,
                         n_chunks)
    path = str(Path(args.scenario).resolve())
    fingerprint = sweep_fingerprint(path, args.overrides, sorted(files.items()))
    base = _base_mapping(path, tuple(args.overrides), fingerprint)
    random_road = any(c not in (None, 'smooth') for c in grid.road_classes) or (
        None in grid.road_classes and road_is_random(base))
    if len(grid.seeds) > 1 and not random_road:
        raise FieldError('--seeds', 'several seeds need a random road: give ISO 8608 --road-classes or use '
                                         'a scenario with road.type iso8608')
    for vehicle in grid.vehicles:
        vehicles = resolve_vehicle(vehicle, base, files, fingerprint)
        if vehicles is not None:
            scenario_from_mapping(dict(base, vehicles=vehicles), base_dir=Path(path).parent)
    return scenario.name




def sweep_report(outcome: Any, grid: SweepGrid, args: argparse.Namespace, name: str) -> dict[str, Any]:
    """The JSON object of a sweep (``speeds`` and ``daf`` per row, grid order; statistics)."""
    rows = outcome.rows
    daf = [r['daf'] for r in rows]
    finite_rows = [r for r in rows if math.isfinite(r['daf'])]
    report: dict[str, Any] = {
        'scenario': name,
        'scenario_file': str(args.scenario),
        'n_rows': len(rows),
        'computed_rows': outcome.computed,
        'resumed_rows': outcome.resumed,
        'speeds': [r['speed_mps'] for r in rows],
        'daf': [_finite(d) for d in daf],
        'max_dynamic_m': [r['max_dynamic_m'] for r in rows],
        'max_static_m': [r['max_static_m'] for r in rows],
        'grid': {'speeds': list(grid.speeds), 'road_classes': [c or '' for c in grid.road_classes],
                 'seeds': list(grid.seeds), 'vehicles': [v or '' for v in grid.vehicles]},
        'code_daf': args.code_daf,
        'summary': daf_statistics([r['daf'] for r in finite_rows], args.code_daf).to_dict()
        if finite_rows else None,
        'by_speed': grouped_statistics(finite_rows, ('speed_mps',), args.code_daf) if finite_rows else [],
        'out': str(args.out) if args.out else None,
        'plot': str(args.plot) if args.plot else None,
        'backend': outcome.backend,
        'timing': {'wall_s': outcome.wall_s, 'compute_s': outcome.compute_s,
                   'crossings_per_s': outcome.computed / outcome.wall_s if outcome.wall_s > 0 else None,
                   'mode_steps': outcome.mode_steps},
    }
    if len(grid.vehicles) > 1 or len(grid.road_classes) > 1:
        report['by_group'] = grouped_statistics(finite_rows, ('vehicle', 'road_class', 'speed_mps'),
                                                args.code_daf) if finite_rows else []
    return report


def _print_human(report: dict[str, Any]) -> None:
    print(f'sweep of {report["scenario"]}: {report["n_rows"]} crossings '
          f'({report["computed_rows"]} computed, {report["resumed_rows"]} resumed) on {report["backend"]}, '
          f'{report["timing"]["wall_s"]:.2f} s')
    print(f'{"speed (m/s)":>12s} {"n":>5s} {"mean DAF":>9s} {"std":>7s} {"p95":>7s} '
          f'{"P(DAF>" + format(report["code_daf"], "g") + ")":>12s}')
    for s in report['by_speed']:
        print(f'{s["speed_mps"]:12.4g} {s["n"]:5d} {s["mean"]:9.4f} {s["std"]:7.4f} {s["p95"]:7.4f} '
              f'{s["exceedance_probability"]:12.3f}')
    if report['summary']:
        s = report['summary']
        print(f'all: mean {s["mean"]:.4f}, std {s["std"]:.4f}, p95 {s["p95"]:.4f}, '
              f'P(DAF > {s["code_daf"]:g}) = {s["exceedance_probability"]:.3f}')
    for key in ('out', 'plot'):
        if report[key]:
            print(f'{key}: {report[key]}')


def _traceback_wanted() -> bool:
    """``VBI_TWIN_TRACEBACK=1`` shows tracebacks (as for the other commands)."""
    return os.environ.get('VBI_TWIN_TRACEBACK', '') not in ('', '0')


def handle_sweep(args: argparse.Namespace) -> int:
    """Run ``vbi-twin sweep``; returns the exit code."""

    from vbi_twin.sweep.backends import backend_from_options
    from vbi_twin.sweep.runner import run_sweep

    try:
        grid, files = build_grid(args)
        if args.out is not None and args.out.suffix.lower() not in ('.csv', '.parquet'):
            raise FieldError('--out', f'{args.out}: the table must end in .csv or .parquet')
        name = check_against_scenario(args, grid, files)
        backend = backend_from_options(args.scheduler, args.workers)
        outcome = run_sweep(args.scenario, grid, overrides=args.overrides, vehicle_files=sorted(files.items()),
                            backend=backend, out=args.out, fresh=args.fresh, chunk_size=args.chunk_size,
                            progress=not args.no_progress)
        if outcome.resumed:
            print(f'resumed: {outcome.resumed} of {len(outcome.rows)} rows were already in {args.out}',
                  file=sys.stderr)
        report = sweep_report(outcome, grid, args, name)
        if args.plot is not None:
            from vbi_twin.sweep.plot import plot_daf_vs_speed
            plot_daf_vs_speed(outcome.rows, args.plot, code_daf=args.code_daf, title=name)
    except FieldError as exc:   # bad input, or an --out that cannot be used (StoreError)
        if _traceback_wanted():
            raise
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        where = f'; finished rows are kept in {args.out}.parts, rerun the same command to resume' \
            if args.out else ''
        print(f'interrupted{where}', file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:  # a runtime failure: one line, no traceback unless VBI_TWIN_TRACEBACK=1
        if _traceback_wanted():
            raise
        print(f'error: sweep failed: {type(exc).__name__}: {exc}', file=sys.stderr)
        return EXIT_FAILURE
    if args.json:
        from vbi_twin.cli import print_json
        print_json(report)
    else:
        _print_human(report)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """Standalone entry: ``python -m vbi_twin.cli.sweep sweep ...`` (same as ``vbi-twin sweep``)."""
    parser = argparse.ArgumentParser(prog='vbi-twin')
    sub = parser.add_subparsers(dest='command', required=True)
    register(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format='%(levelname)s %(name)s: %(message)s')
    return args.func(args)


if __name__ == '__main__':
    raise SystemExit(main())
