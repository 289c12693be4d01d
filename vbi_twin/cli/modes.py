"""``vbi-twin bag modes BAG --scenario S [--json] [--plot PNG]``: operational modal analysis of a bag's
ambient stretches (the shell over :func:`vbi_twin.analysis.modes.bag_modes`).

Exit codes: 0 ok, 2 bad input (scenario, options, bag: one line naming the field), 1 runtime failure.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any


def _int_in(name: str, lo: int, hi: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{name}: must be an integer in [{lo}, {hi}], got {text!r}') from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f'{name}: must be in [{lo}, {hi}], got {value}')
        return value
    return parse


def _margins(text: str) -> tuple[float, float]:
    try:
        before, after = (float(p) for p in text.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(f'--event-margin: must be BEFORE,AFTER (s), got {text!r}') from None
    if not all(math.isfinite(v) and 0 <= v <= 3600 for v in (before, after)):
        raise argparse.ArgumentTypeError(f'--event-margin: each must be in [0, 3600] s, got {text}')
    return before, after


def add_oma_arguments(p: argparse.ArgumentParser) -> None:
    """The OMA options shared by ``bag modes``, ``calibrate --bag`` and ``track``."""
    p.add_argument('--max-order', type=_int_in('--max-order', 4, 200), default=40, metavar='N',
                   help='highest model order of the stabilisation diagram (default 40)')
    p.add_argument('--block-rows', type=_int_in('--block-rows', 2, 300), default=None, metavar='S',
                   help='block rows of the Toeplitz matrix, lags up to 2S-1 (default: half a period of half the '
                        'twin\'s fundamental)')
    p.add_argument('--blocks', type=_int_in('--blocks', 2, 100), default=8, metavar='N',
                   help='blocks of the record whose scatter gives the uncertainties (default 8)')
    p.add_argument('--event-margin', type=_margins, default=(2.0, 5.0), metavar='BEFORE,AFTER',
                   help='s left out before each detected vehicle event and after its end (default 2,5)')


def modes_options(args: argparse.Namespace, built: Any, sensors: tuple[str, ...] | None = None) -> Any:
    """ModesOptions from the parsed OMA arguments."""
    from dataclasses import replace

    from vbi_twin.analysis.modes import ModesOptions, default_settings
    settings = replace(default_settings(built), max_order=args.max_order, block_rows=args.block_rows,
                       n_blocks=args.blocks)
    return ModesOptions(sensors=sensors, event_before_s=args.event_margin[0], event_after_s=args.event_margin[1],
                        oma=settings, allow_partial=args.allow_partial)


def add_modes_parser(bag_sub: Any) -> None:
    """Add ``modes`` to the ``bag`` subcommands."""
    p = bag_sub.add_parser(
        'modes', help='operational modal analysis (SSI-cov, FDD) of the ambient stretches of a bag',
        description='Leave out the vehicle events (the bag events detector) and the gaps, identify the modes of '
                    'the ambient vibration by covariance-driven SSI with a clustered stabilisation diagram (FDD as '
                    'a cross-check), with uncertainties from the scatter between blocks, and pair them with the '
                    'twin\'s modes by MAC at the sensors; see docs/bags.md, "Modes".')
    p.add_argument('bag', metavar='BAG', help='rosbag2 directory (or .mcap / .db3 file)')
    p.add_argument('--scenario', required=True, metavar='SCENARIO', help='scenario YAML file')
    p.add_argument('--plot', metavar='PNG', help='write the stabilisation diagram and the mode shapes')
    p.add_argument('--sensor', dest='sensors', action='append', default=None, metavar='NAME',
                   help='use only this scenario sensor (repeatable; default every scenario sensor)')
    p.add_argument('--allow-partial', action='store_true',
                   help='use the readable part of a damaged bag, and IMU topics without their gaps and bad samples '
                        '(reported); without it such a bag is refused')
    add_oma_arguments(p)
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                   help='override a scenario field (repeatable)')
    p.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    p.set_defaults(func=_modes)


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _modes(args: argparse.Namespace) -> int:
    from vbi_twin.analysis.modes import bag_modes
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.bags.errors import BagCorruptError, BagError
    from vbi_twin.bags.reader import bag_info
    from vbi_twin.cli.app import print_json
    from vbi_twin.errors import FieldError
    try:
        info = bag_info(args.bag, verify=True)
        if info.warnings and not args.allow_partial:
            raise BagCorruptError(args.bag, f'truncated or corrupted: {"; ".join(info.warnings)} (rerun with '
                                            '--allow-partial to use the readable part)')
        built = load_built(args.scenario, None, args.overrides)
        report = bag_modes(args.bag, built, modes_options(args, built, tuple(args.sensors) if args.sensors else None))
    except (ValueError, BagError, FieldError) as exc:
        _log(f'error: {exc}')
        return 2
    for w in report.record.warnings:
        _log(f'warning: {w}')
    rec = report.record
    _log(f'{len(report.modes)} modes from {rec.ambient_s:.1f} s of ambient vibration ({len(rec.events)} vehicle '
         f'events, {rec.event_s:.1f} s, left out; {rec.rate_hz:g} Hz, sensors {", ".join(rec.sensors)})')
    for mode, j, m in zip(report.modes, report.twin_mode, report.mac_twin, strict=True):
        twin = 'no twin mode within 30 %' if j is None else (f'twin mode {j + 1} ({report.twin_hz[j]:.4f} Hz, '
                                                           f'MAC {m:.4f})')
        _log(f'  {mode.frequency_hz:9.4f} ± {mode.frequency_std_hz:.4f} Hz  ζ = {100 * mode.damping_ratio:.3f} ± '
             f'{100 * mode.damping_std:.3f} %  FDD {mode.fdd_frequency_hz:.3f} Hz  {twin}')
    if args.plot:
        try:
            from vbi_twin.analysis.modes_plot import plot_modes
            _log(f'plot: {plot_modes(report, built, args.plot)}')
        except OSError as exc:
            _log(f'error: --plot {args.plot}: {exc}')
            return 1
    if args.json:
        print_json(report.to_json())
    return 0
