"""``vbi-twin bag estimate BAG --scenario S [--speed V|auto] [--sensor NAME]... --out EST.csv [--json]
[--plot PNG]``: the command-line shell over :func:`vbi_twin.analysis.estimate.estimate_bag`.

Exit codes: 0 ok, 2 bad input (scenario, options, bag: one line naming the field), 1 runtime failure.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from vbi_twin.cli.app import check_outputs
from vbi_twin.cli.arguments import speed_or_auto


def _number(name: str, low: float = 0.0, strict: bool = False):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{name}: not a number: {text!r}') from None
        if not math.isfinite(value) or value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f'{name}: must be {">" if strict else "≥"} {low:g}, got {text}')
        return value
    return parse


def add_estimate_parser(bag_sub: Any) -> None:
    """Add ``estimate`` to the ``bag`` subcommands."""
    from vbi_twin.model.kalman_settings import DEFAULT_DYNAMIC_BAND, NoiseSettings
    d = NoiseSettings()
    p = bag_sub.add_parser(
        'estimate', help='fuse the bag IMUs into the twin: deflection, acceleration and DAF at every point',
        description='Kalman filter + RTS smoother on the modal state, with the twin\'s vehicle load on the identified '
                    'crossing and a load scale per vehicle estimated jointly (docs/estimation.md). Writes one CSV row '
                    'per IMU sample: t_s (s after the first IMU stamp), NAME_w_m (deflection, + up) and NAME_a_m_s2 '
                    '(deck acceleration, + up) for every scenario sensor and the DAF point "daf".')
    p.add_argument('bag', metavar='BAG', help='rosbag2 directory (sqlite3 or mcap)')
    p.add_argument('--scenario', required=True, metavar='S', help='scenario YAML file')
    p.add_argument('--speed', type=speed_or_auto, metavar='V|auto',
                   help="vehicle speed, m/s, or 'auto' (the events fit); default: from vehicle/position, else the "
                        'events fit')
    p.add_argument('--entry-time', type=_number('--entry-time', -math.inf), metavar='T',
                   help='time the front contact enters the deck (x = 0), s after the first IMU stamp (default: found)')
    p.add_argument('--sensor', dest='sensors', action='append', metavar='NAME',
                   help='fuse this bag IMU, strain gauge or displacement sensor (repeatable; default: every scenario '
                        'sensor the bag has)')
    p.add_argument('--out', required=True, metavar='EST.csv', help='CSV of the smoothed estimates (atomic)')
    p.add_argument('--plot', metavar='PNG', help='estimated (±2σ) against the open-loop twin at each point')
    p.add_argument('--noise-std', type=_number('--noise-std', 0.0, True), metavar='M_S2',
                   help='measurement noise std of every IMU, m/s² (default: the message covariance, else the scatter '
                        'of the rest before the entry)')
    p.add_argument('--strain-noise-std', type=_number('--strain-noise-std', 0.0, True), metavar='STRAIN',
                   help='measurement noise std of every strain gauge, m/m (default: the scatter of the rest before '
                        'the entry, else 1e-6)')
    p.add_argument('--displacement-noise-std', type=_number('--displacement-noise-std', 0.0, True), metavar='M',
                   help='measurement noise std of every displacement sensor, m (default: the scatter of the rest '
                        'before the entry, else 1e-4)')
    p.add_argument('--contact-noise', type=_number('--contact-noise'), default=d.contact_noise_rel, metavar='REL',
                   help='unmodelled contact force per filter step / static wheel load '
                        f'(default {d.contact_noise_rel:g})')
    p.add_argument('--load-noise', type=_number('--load-noise'), default=d.load_noise_rel, metavar='REL',
                   help=f'unmodelled modal load per filter step / peak modal load (default {d.load_noise_rel:g})')
    p.add_argument('--scale-std', type=_number('--scale-std', 0.0, True), default=d.scale_std, metavar='S',
                   help=f'prior std of each vehicle\'s load scale (default {d.scale_std:g})')
    p.add_argument('--scale-walk', type=_number('--scale-walk'), default=d.scale_walk, metavar='S',
                   help=f'random-walk std of a load scale, 1/√s (default {d.scale_walk:g})')
    p.add_argument('--bias-std', type=_number('--bias-std'), default=d.bias_std, metavar='M_S2',
                   help='prior std of each fused IMU\'s constant bias (reading at rest − g), m/s²; 0: no bias '
                        f'states (default {d.bias_std:g})')
    p.add_argument('--bias-walk', type=_number('--bias-walk'), default=d.bias_walk, metavar='M_S2',
                   help=f'random-walk std (drift) of a bias, m/s²/√s (default {d.bias_walk:g})')
    p.add_argument('--dynamic-band', type=_number('--dynamic-band', 0.0, True), default=DEFAULT_DYNAMIC_BAND,
                   metavar='F', help='modes below F·rate are filter states, the others quasi-static (default '
                                     f'{DEFAULT_DYNAMIC_BAND:g})')
    p.add_argument('--allow-partial', action='store_true',
                   help='use the readable part of a damaged bag, and IMUs without their gaps and bad samples (left '
                        'out: predict-only filter steps; reported); without it such a bag is refused, as in every '
                        'bag command')
    p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                   help='override a scenario field (repeatable)')
    p.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    p.set_defaults(func=handle_estimate)


def handle_estimate(args: argparse.Namespace) -> int:
    """Run ``bag estimate``; exit 0, 2 on bad input (one line), 1 on a runtime failure."""
    from vbi_twin.analysis.estimate import EstimateOptions, estimate_bag, plot_estimate, write_csv
    from vbi_twin.errors import FieldError
    from vbi_twin.model.kalman import NoiseSettings

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    noise = NoiseSettings(contact_noise_rel=args.contact_noise, load_noise_rel=args.load_noise,
                          scale_std=args.scale_std, scale_walk=args.scale_walk, bias_std=args.bias_std,
                          bias_walk=args.bias_walk)
    opts = EstimateOptions(speed=args.speed, entry_time_s=args.entry_time,
                           sensors=tuple(args.sensors) if args.sensors else None, noise_std=args.noise_std,
                           strain_noise_std=args.strain_noise_std, displacement_noise_std=args.displacement_noise_std,
                           noise=noise, dynamic_band=args.dynamic_band, overrides=tuple(args.overrides),
                           allow_partial=args.allow_partial)
    try:
        check_outputs(args.out, args.plot)
        result = estimate_bag(args.bag, args.scenario, opts)
    except FieldError as exc:     # bad input (BagError is one); anything else: exit 1 (cli.app.exit_code)
        log(f'error: {exc}')
        return 2
    for w in result.warnings:
        log(f'warning: {w}')
    if result.synthetic:
        log(f'warning: {args.bag} is a SYNTHETIC bag: the estimate is of a simulation, not of a bridge')
    try:
        csv_path = write_csv(result, args.out)
        plot_path = plot_estimate(result, args.plot) if args.plot else None
    except OSError as exc:
        log(f'error: cannot write output: {exc}')
        return 1
    c = result.crossing
    fitted = (f', mass × {c.mass_scale:.3f} (bridge frequencies × {c.frequency_scale:.3f}, damping '
              f'+{c.damping_added:.4f})' if c.source.startswith('events') else '')
    log(f'crossing ({c.source}): entry {c.t_enter_s:.4f} s, speed {c.speed_m_s:.4g} m/s{fitted}; '
        f'fused {", ".join(result.fused)}')
    for s in result.load_scale:
        log(f'load scale {s["vehicle"]}: {s["scale"]:.3f} ± {s["sigma"]:.3f}')
    for name, pk in result.peaks.items():
        daf = f'{pk["daf"]:.4f}' if pk['daf'] is not None else 'n/a'
        log(f'{name:>14}: peak deflection {pk["peak_deflection_m"] * 1e3:.4f} '
            f'± {pk["peak_deflection_sigma_m"] * 1e3:.4f} mm'
            f'  DAF {daf}  (open-loop twin {pk["twin_peak_deflection_m"] * 1e3:.4f} mm)')
    for name, v in result.nis.items():
        log(f'{name:>14}: NIS {v["nis_mean"]:.3g} (95 % bounds {v["nis_bounds"][0]:.3g}–{v["nis_bounds"][1]:.3g}: '
            f'{v["verdict"]}), {v["fused"]} fused, {v["missing"]} missing')
    log(f'wrote {csv_path}' + (f' and {plot_path}' if plot_path else ''))
    if args.json:
        from vbi_twin.cli import print_json
        print_json({**result.to_json(), 'out': str(csv_path), 'plot': str(plot_path) if plot_path else None})
    return 0
