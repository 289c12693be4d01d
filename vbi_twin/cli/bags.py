"""``vbi-twin bag synth | compare | info`` and ``vbi-twin calibrate`` (registered by vbi_twin.cli).

Exit codes: 0 ok, 2 bad input (scenario, options, bag), 1 runtime failure. ``--json`` prints exactly one
JSON object on stdout; logs go to stderr.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vbi_twin.bags.errors import BagCorruptError, BagError
from vbi_twin.bags.topics import STORAGES, VEHICLE_POSITION_TOPIC, resolve_topic
from vbi_twin.cli.app import check_outputs
from vbi_twin.cli.arguments import bounded_float as _bounded_float
from vbi_twin.cli.arguments import speed_or_auto
from vbi_twin.errors import FieldError

if TYPE_CHECKING:
    from vbi_twin.bags.reader import BagInfo

MIN_FREE_VIBRATION_S = 4.0    # shortest free-vibration record calibrate --bag uses on its own, s
EVENT_FREE_S = 120.0          # bag compare --window twin: free vibration of the twin after its crossing, s

SAMPLE_BAG_COMMAND = ('vbi-twin bag synth config/lab_beam.yaml --out data/lab_beam_synthetic_128hz '
                      '--rate 128 --noise 0.001 --seed 1 --delay 1 --storage mcap --overwrite')


def sample_bag_path() -> Path:
    """The shipped synthetic sample bag: ``data/`` of the source tree, else ``share/vbi_twin/data``."""
    name = 'lab_beam_synthetic_128hz'
    source = Path(__file__).resolve().parents[2] / 'data' / name
    if (source / 'metadata.yaml').is_file():
        return source
    return Path(sys.prefix) / 'share' / 'vbi_twin' / 'data' / name


def demo(out_dir: str | Path, scenario: str | Path | None = None) -> dict[str, Any]:
    """Compare the sample bag with the twin of ``scenario`` (default: the shipped config/lab_beam.yaml);
    writes ``bag_compare.png`` and ``bag_compare.json`` in ``out_dir``; returns the comparison JSON."""
    import json

    from vbi_twin.analysis.compare import compare_bag
    from vbi_twin.analysis.compare_plot import plot_comparison
    from vbi_twin.analysis.twin import twin_signals
    from vbi_twin.atomic import atomic_write_text
    if scenario is None:
        from vbi_twin.cli import CONFIG_DIR
        scenario = CONFIG_DIR / 'lab_beam.yaml'
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = compare_bag(sample_bag_path(), twin_signals(scenario))
    plot_comparison(result, out / 'bag_compare.png')
    data = result.to_json()
    atomic_write_text(out / 'bag_compare.json', json.dumps(data, indent=1))
    return {**data, 'files': [str(out / 'bag_compare.png'), str(out / 'bag_compare.json')]}


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _print_json(obj: dict[str, Any]) -> None:
    from vbi_twin.cli import print_json
    print_json(obj)


def _bad_input(exc: BaseException) -> int:
    _log(f'error: {exc}')
    return 2


def _positive_float(name: str):
    return lambda text: _bounded_float(name, text, strict=True)


def _non_negative_float(name: str):
    return lambda text: _bounded_float(name, text, strict=False)


def _non_negative_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{name}: must be an integer ≥ 0, got {text!r}') from None
        if value < 0:
            raise argparse.ArgumentTypeError(f'{name}: must be an integer ≥ 0, got {value}')
        return value
    return parse


def _range(name: str):
    def parse(text: str) -> tuple[float, float]:
        parts = text.split(',')
        try:
            lo, hi = (float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{name}: must be LO,HI (two numbers), got {text!r}') from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise argparse.ArgumentTypeError(f'{name}: must be 0 < LO ≤ HI, got {text}')
        return lo, hi
    return parse


def _optional_hz(name: str):
    def parse(text: str) -> float | None:
        if text.strip().lower() in ('none', 'off'):      # 0 is refused: a 0 Hz edge is no filter edge
            return None
        return _positive_float(name)(text)
    return parse


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                        help='override a scenario field (repeatable), e.g. --set vehicles.0.speed=0.4')
    parser.add_argument('--json', action='store_true', help='print one JSON object on stdout')


def register(subparsers: Any) -> None:
    """Add ``bag`` (synth, compare, info) and ``calibrate`` to the vbi-twin command."""
    bag = subparsers.add_parser('bag', help='IMU rosbag2 bags: synthesise, compare with the twin, inspect')
    bag_sub = bag.add_subparsers(dest='bag_command', metavar='BAG_COMMAND')
    bag_sub.required = True

    p = bag_sub.add_parser('synth', help='write a synthetic (labelled) IMU bag from a scenario crossing',
                           description='Simulate SCENARIO and write its virtual IMUs (bridge/imu/<sensor>), '
                                       'vehicle/position and vehicle/imu to a rosbag2, labelled SYNTHETIC. '
                                       f'The shipped sample bag is made with: {SAMPLE_BAG_COMMAND}')
    p.add_argument('scenario', metavar='SCENARIO', help='scenario YAML file')
    p.add_argument('--out', required=True, metavar='DIR', help='bag directory to create')
    p.add_argument('--speed', type=_positive_float('--speed'), help='vehicle speed, m/s (default: scenario)')
    p.add_argument('--storage', choices=STORAGES, default='mcap', help='rosbag2 storage (default mcap)')
    p.add_argument('--rate', type=_positive_float('--rate'), default=128.0, metavar='HZ',
                   help='sample rate of every topic, Hz (default 128, as the paper\'s IMUs)')
    p.add_argument('--noise', type=_non_negative_float('--noise'), default=0.0, metavar='STD',
                   help='white noise std on each IMU linear acceleration, m/s² (default 0)')
    p.add_argument('--strain-noise', type=_non_negative_float('--strain-noise'), default=0.0, metavar='STD',
                   help='white noise std on each strain gauge (bridge/strain/<name>), m/m (default 0)')
    p.add_argument('--displacement-noise', type=_non_negative_float('--displacement-noise'), default=0.0,
                   metavar='STD', help='white noise std on each displacement sensor (bridge/displacement/<name>), '
                                       'm (default 0)')
    p.add_argument('--seed', type=int, default=0, help='noise seed (default 0)')
    p.add_argument('--band', type=_positive_float('--band'), default=None, metavar='HZ',
                   help='sensor band limit: zero-phase low-pass of signal + noise, Hz (< rate/2)')
    p.add_argument('--delay', type=_non_negative_float('--delay'), default=0.0, metavar='S',
                   help='rest time before the vehicle enters, s (default 0)')
    p.add_argument('--tail', type=_non_negative_float('--tail'), default=0.0, metavar='S',
                   help='simulate S seconds more after the scenario\'s duration (free vibration)')
    p.add_argument('--no-vehicle', action='store_true', help='omit vehicle/position and vehicle/imu')
    p.add_argument('--no-position', action='store_true',
                   help='omit vehicle/position (as a field record: nobody publishes it)')
    p.add_argument('--epoch', default='0', metavar='NS|now',
                   help='stamp of the first sample: integer ns since 1970, or "now" (wall clock); default 0')
    p.add_argument('--event', dest='events', action='append', default=None,
                   metavar='T_ENTER[,SPEED[,MASS_SCALE[,DIRECTION]]]',
                   help='a record: vehicle 0 of the scenario enters the deck at T_ENTER s (after the first '
                        'stamp), at SPEED m/s (default --speed or the scenario\'s) with its masses × MASS_SCALE '
                        '(default 1), driving DIRECTION forward (+x, from x = 0) or reverse (-x, from x = L; '
                        'default the scenario vehicle\'s); repeatable, one vehicle on the deck at a time')
    p.add_argument('--ambient-rms', type=_non_negative_float('--ambient-rms'), default=None, metavar='M_S2',
                   help='a record: ambient vibration (white-noise modal loads on the selected modes below '
                        '0.4 × rate), scaled to this RMS deck acceleration at the DAF reference point, m/s²')
    p.add_argument('--temperature', type=float, default=None, metavar='C',
                   help='a record: write the deck temperature on bridge/temperature (sensor_msgs/Temperature, '
                        '°C) at 1 Hz')
    p.add_argument('--bias', dest='biases', action='append', default=[], metavar='SENSOR=VALUE[,DRIFT]',
                   help='add a sensor bias to bridge/imu/SENSOR: VALUE m/s² at the first sample, plus DRIFT '
                        'm/s²/s × t (default 0); repeatable')
    p.add_argument('--duration', type=_positive_float('--duration'), default=None, metavar='S',
                   help='a record: its length, s (default: the last vehicle leaves the deck, then --tail)')
    p.add_argument('--overwrite', action='store_true', help='replace DIR if it exists')
    t = p.add_argument_group('traffic records (realistic test data; docs/bags.md "Traffic records")')
    t.add_argument('--traffic', metavar='FILE.yaml', default=None,
                   help='a traffic record: the vehicles of FILE (vehicles: [{t_enter, speed, direction, lane_y, '
                        'vehicle, load_scale}]) on the bridge, modes and sensors of SCENARIO (default --duration: '
                        'the last vehicle off the deck + 5 s + --tail)')
    t.add_argument('--arrival-rate', type=_non_negative_float('--arrival-rate'), default=None, metavar='PER_H',
                   help='a traffic record of seeded Poisson traffic, vehicles per hour (both directions); '
                        'needs --duration')
    t.add_argument('--vehicle-mix', default=None, metavar='PRESET=W,...',
                   help='generator vehicle mix, e.g. car=0.35,truck2=0.2,truck3=0.15,truck4=0.1,truck5=0.05,'
                        'semi5=0.15 (the default)')
    t.add_argument('--reverse-fraction', type=_non_negative_float('--reverse-fraction'), default=0.5,
                   metavar='F', help='generator: share of vehicles driving -x (default 0.5)')
    t.add_argument('--pair-fraction', type=_non_negative_float('--pair-fraction'), default=0.0, metavar='F',
                   help='generator: share of arrivals that bring a second vehicle onto the deck with them (half '
                        'meeting pairs, half platoons; default 0)')
    t.add_argument('--mean-speed', type=_positive_float('--mean-speed'), default=22.0, metavar='M_S',
                   help='generator: mean speed, m/s (default 22; std 2.5)')
    t.add_argument('--lane', dest='lanes', action='append', default=[], metavar='DIRECTION,Y[,CLASS]',
                   help='a lane: forward|reverse, centreline y (m), road smooth|A..H (default --road-class); '
                        'repeatable (default: forward at -W/4, reverse at +W/4)')
    t.add_argument('--road-class', default='A', metavar='CLASS',
                   help='ISO 8608 road class of the lanes without one (smooth, A..H; default A)')
    t.add_argument('--road-seed', type=int, default=None, help='road seed (default --seed)')
    t.add_argument('--jitter-ms', type=_non_negative_float('--jitter-ms'), default=0.0, metavar='MS',
                   help='stamp jitter, std in ms (normal, clipped at 4 std; default 0)')
    t.add_argument('--drop-fraction', type=_non_negative_float('--drop-fraction'), default=0.0, metavar='F',
                   help='probability of a dropped sample, per IMU (default 0)')
    t.add_argument('--gap', dest='gaps', action='append', default=[], metavar='START,LENGTH[,SENSOR]',
                   help='no samples from START s for LENGTH s (every IMU, or SENSOR); repeatable')
    t.add_argument('--tilt', dest='tilts', action='append', default=[], metavar='SENSOR=DEG',
                   help='IMU mounted tilted by DEG about its y axis; repeatable')
    t.add_argument('--truth', metavar='FILE.json', default=None,
                   help='truth sidecar of every vehicle (default <out>.truth.json)')
    t.add_argument('--runup', type=_non_negative_float('--runup'), default=3.0, metavar='S',
                   help='seconds each vehicle drives on the approach before the deck (default 3)')
    t.add_argument('--position-vehicle', type=int, default=None, metavar='I',
                   help='write vehicle/position of vehicle I (its truth index, in entry order) from its run-up '
                        'to its exit (default: no position topic, as a field record)')
    _add_common(p)
    p.set_defaults(func=_synth)

    p = bag_sub.add_parser('compare', help='compare a recorded IMU bag with the twin (streaming)',
                           description='Align, filter, resample and compare each bridge/imu/<sensor> of BAG '
                                       'with the twin of SCENARIO; see docs/bags.md.')
    p.add_argument('bag', metavar='BAG', help='rosbag2 directory (or .mcap / .db3 file)')
    p.add_argument('--scenario', required=True, metavar='SCENARIO', help='scenario YAML file')
    p.add_argument('--speed', type=speed_or_auto, metavar='V|auto',
                   help='vehicle speed, m/s (default: scenario); "auto" identifies it from the bag\'s first vehicle '
                        'event as bag events does')
    p.add_argument('--plot', metavar='PNG', help='write time-history and PSD overlays per sensor')
    p.add_argument('--lowpass', type=_optional_hz('--lowpass'), default=32.0, metavar='HZ',
                   help='low-pass applied to both signals, Hz (default 32, the paper\'s; "none" disables)')
    p.add_argument('--highpass', type=_optional_hz('--highpass'), default=None, metavar='HZ',
                   help='high-pass edge of a band, Hz (default none)')
    p.add_argument('--gravity', choices=('auto', 'scenario', 'none'), default='auto',
                   help='gravity/sign handling of the bag z axis (default auto; docs/bags.md)')
    p.add_argument('--window', choices=('twin', 'full'), default='twin',
                   help='compare over the twin crossing (default) or the whole bag (twin 0 outside)')
    p.add_argument('--align', choices=('auto', 'position', 'event', 'xcorr', 'none'), default='auto',
                   help='time alignment: vehicle/position if present, else vehicle event --event (default auto)')
    p.add_argument('--event', type=_non_negative_int('--event'), default=0, metavar='N',
                   help='without vehicle/position: align with (and take --speed auto from) the N-th detected '
                        'vehicle event, 0 the first (default 0)')
    p.add_argument('--sensor', dest='sensors', action='append', default=None, metavar='NAME',
                   help='compare only this sensor (repeatable)')
    p.add_argument('--psd-segment', type=_positive_float('--psd-segment'), default=8.0, metavar='S',
                   help='Welch segment length, s (default 8, or the window if shorter)')
    p.add_argument('--allow-partial', action='store_true',
                   help='compare the readable part of a truncated or corrupted bag')
    _add_common(p)
    p.set_defaults(func=_compare)

    p = bag_sub.add_parser('events', help='find every vehicle crossing in a bag and identify each vehicle',
                           description='Stream the deck IMUs bridge/imu/<sensor> of BAG (any length, no '
                                       'vehicle/position needed) through the event detector, then identify the '
                                       'vehicles of each event (--model): direction, entry time, speed, axle groups '
                                       'and gross mass, with their uncertainties; see docs/bags.md.')
    p.add_argument('bag', metavar='BAG', help='rosbag2 directory (or .mcap / .db3 file)')
    p.add_argument('--scenario', required=True, metavar='SCENARIO', help='scenario YAML file')
    p.add_argument('--plot', metavar='PNG', help='write the record with the events marked and each event\'s fit')
    p.add_argument('--csv', metavar='FILE', help='write one row per event (atomic)')
    p.add_argument('--speed-range', type=_range('--speed-range'), default=None, metavar='LO,HI',
                   help='speeds searched, m/s (default 0.5–2 × the scenario\'s)')
    p.add_argument('--mass-range', type=_range('--mass-range'), default=(0.5, 2.0), metavar='LO,HI',
                   help='--model twin: scales of vehicle 0\'s masses searched (default 0.5,2)')
    p.add_argument('--lowpass', type=_optional_hz('--lowpass'), default=32.0, metavar='HZ',
                   help='--model twin: low-pass of the fit, applied to bag and twin alike, Hz (default 32; "none")')
    p.add_argument('--model', choices=('moving_load', 'twin'), default='moving_load',
                   help='moving_load (default): identify every vehicle as moving axle loads (direction, entry, '
                        'speed, axle groups, gross mass; overlapping vehicles fitted jointly); twin: fit vehicle 0 '
                        'of SCENARIO scaled in mass (one vehicle per event; DAF and bridge nuisance)')
    p.add_argument('--band', type=_positive_float('--band'), default=None, metavar='HZ',
                   help='--model moving_load: the fit\'s quasi-static band, Hz (default 0.25 × the fundamental)')
    p.add_argument('--max-vehicles', type=int, choices=range(1, 5), default=3, metavar='N',
                   help='--model moving_load: at most N vehicles fitted jointly in one event (1 to 4, default 3)')
    p.add_argument('--tail', type=_non_negative_float('--tail'), default=5.0, metavar='S',
                   help='correlation and NRMSE over the crossing and S seconds after it (default 5)')
    p.add_argument('--sensor', dest='sensors', action='append', default=None, metavar='NAME',
                   help='use only this scenario sensor (repeatable; default every scenario sensor)')
    p.add_argument('--allow-partial', action='store_true',
                   help='use the readable part of a damaged bag, and IMU topics without their gaps and bad samples '
                        '(reported; an event that overlaps them is flagged, not fitted); without it such a bag '
                        'is refused')
    _add_common(p)
    p.set_defaults(func=_events)

    p = bag_sub.add_parser('info', help='topics, counts, time span and labels of a bag; checks every record')
    p.add_argument('bag', metavar='BAG')
    p.add_argument('--no-verify', dest='verify', action='store_false',
                   help='read only the summary/index (fast; a bag damaged inside its data looks healthy)')
    p.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    p.set_defaults(func=_info)

    from vbi_twin.cli.bag_estimate import add_estimate_parser
    add_estimate_parser(bag_sub)
    from vbi_twin.cli.modes import add_modes_parser
    add_modes_parser(bag_sub)

    p = subparsers.add_parser('calibrate', help='fit beam parameters to measured natural frequencies',
                              description='Bounded least squares (log-parametrised k_rot) of support '
                                          'rotational stiffness, E scale and/or added mass to measured '
                                          'frequencies, given or identified from a bag; docs/bags.md.')
    p.add_argument('scenario', metavar='SCENARIO', help='scenario YAML file (bridge type beam)')
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--frequencies', metavar='F1,F2,...', help='measured natural frequencies, Hz, ascending')
    src.add_argument('--bag', metavar='BAG', help='identify the frequencies from a bag (--method)')
    p.add_argument('--params', default='k_rot', metavar='P1,P2',
                   help='parameters to fit, from k_rot,e_scale,added_mass (default k_rot)')
    p.add_argument('--match', choices=('mac', 'order'), default='mac',
                   help='pair measured and model modes by MAC with the initial bending modes, or by order')
    p.add_argument('--modes', type=int, default=3, metavar='N',
                   help='with --bag: number of bending modes to identify (default 3)')
    record = p.add_mutually_exclusive_group()
    record.add_argument('--free-vibration', action='store_true',
                        help='with --bag: use only the record after the vehicle has left the deck (needs '
                             'vehicle/position), so the PSD holds the unloaded bridge\'s frequencies; this is '
                             f'the default when vehicle/position shows it and at least {MIN_FREE_VIBRATION_S:g} s '
                             'follow')
    record.add_argument('--whole-record', action='store_true',
                        help='with --bag: use the whole record even if a free vibration is available (with a '
                             'vehicle on the deck the PSD holds the loaded bridge\'s frequencies)')
    p.add_argument('--allow-partial', action='store_true',
                   help='with --bag: use the readable part of a damaged bag, and IMU topics without their gaps '
                        'and bad samples (reported); without it such a bag is refused')
    p.add_argument('--method', choices=('auto', 'oma', 'psd'), default='auto',
                   help='with --bag: frequencies from the OMA of the ambient stretches (vehicle events and gaps '
                        'left out; σ weight the fit), or the PSD peaks; auto: OMA when the bag holds at least 30 s '
                        'of ambient vibration and neither --free-vibration nor --whole-record is given')
    from vbi_twin.cli.modes import add_oma_arguments
    add_oma_arguments(p)
    p.add_argument('--out', metavar='NEW.yaml', help='write the scenario with the fitted fields (atomic)')
    _add_common(p)
    p.set_defaults(func=_calibrate)


# ------------------------------------------------------------------------------------------------

def _vehicle_mix(text: str | None) -> dict[str, float] | None:
    from vbi_twin.errors import FieldError
    if text is None:
        return None
    mix = {}
    for part in text.split(','):
        name, sep, value = part.partition('=')
        try:
            mix[name.strip()] = float(value)
        except ValueError:
            raise FieldError('--vehicle-mix', f'must be PRESET=WEIGHT,... got {text!r}') from None
        if not sep:
            raise FieldError('--vehicle-mix', f'must be PRESET=WEIGHT,... got {text!r}')
    return mix


def _synth_traffic(args: argparse.Namespace, opts: Any, out: Path) -> int:
    from vbi_twin.analysis.synth_traffic import (
        DEFAULT_MIX,
        Gap,
        Lane,
        LoggerOptions,
        SensorTilt,
        TrafficGenerator,
        default_lanes,
        read_traffic_file,
        synth_traffic_record,
    )
    from vbi_twin.analysis.twin import load_built
    if args.traffic is not None and args.arrival_rate is not None:
        raise FieldError('--traffic', 'give a traffic list or --arrival-rate, not both')
    if args.duration is None and args.traffic is None:
        raise FieldError('--duration', 'a generated traffic record needs its length, s')
    if args.events:
        raise FieldError('--event', 'not used with --traffic / --arrival-rate (the traffic gives the vehicles)')
    built = load_built(args.scenario, None, args.overrides)
    road_class = 'smooth' if args.road_class.lower() == 'smooth' else args.road_class.upper()
    lanes = ([Lane.parse(text, i, road_class) for i, text in enumerate(args.lanes)] if args.lanes
             else list(default_lanes(built.half_width, road_class)))
    if args.traffic is not None:
        traffic = read_traffic_file(args.traffic)
        if args.duration is None:         # the last vehicle off the deck (40 m of vehicle at most), + 5 s + --tail
            args.duration = max(v.t_enter_s + (built.deck_length + 40.0) / v.speed_m_s for v in traffic) + 5.0 \
                + args.tail
    else:
        gen = TrafficGenerator(duration_s=args.duration, arrival_rate_per_h=args.arrival_rate,
                               vehicle_mix=_vehicle_mix(args.vehicle_mix) or dict(DEFAULT_MIX),
                               reverse_fraction=args.reverse_fraction, speed_mean_m_s=args.mean_speed,
                               pair_fraction=args.pair_fraction, seed=args.seed)
        traffic = gen.vehicles(built)
    logger = LoggerOptions(jitter_ms=args.jitter_ms, drop_fraction=args.drop_fraction,
                           gaps=tuple(Gap.parse(text, i) for i, text in enumerate(args.gaps)),
                           tilt=tuple(SensorTilt.parse(text, i) for i, text in enumerate(args.tilts)))
    _log(f'traffic record: {len(traffic)} vehicles over {args.duration:g} s on {args.scenario} ...')
    report = synth_traffic_record(built, traffic, out, opts, args.duration, logger, lanes, args.road_seed,
                                  args.truth, args.runup, overwrite=args.overwrite,
                                  position_vehicle=args.position_vehicle)
    _log(f'wrote SYNTHETIC traffic bag {report.path} ({report.storage}, {report.rate_hz:g} Hz, '
         f'{report.duration_s:.3f} s, {len(report.vehicles)} vehicles, {report.timings_s["total"]:.1f} s); '
         f'truth: {report.truth_path}')
    if args.json:
        _print_json({'bag': report.path, 'truth': report.truth_path, 'storage': report.storage,
                     'rate_hz': report.rate_hz, 'duration_s': report.duration_s, 'epoch_ns': report.epoch_ns,
                     'topics': report.topics, 'synthetic': True, 'vehicles': list(report.vehicles),
                     'dt_s': report.dt_s, 'coupled_steps': report.coupled_steps, 'timing_s': report.timings_s})
    return 0


def _synth(args: argparse.Namespace) -> int:
    from vbi_twin.analysis.synth import SensorBias, SynthOptions, VehicleEvent, epoch_from_text, synth_bag, synth_record
    from vbi_twin.analysis.twin import load_built, twin_signals
    if args.traffic is not None or args.arrival_rate is not None:
        try:
            opts = SynthOptions(rate_hz=args.rate, noise_std=args.noise, seed=args.seed, storage=args.storage,
                                include_vehicle=False, epoch_ns=epoch_from_text(args.epoch),
                                ambient_rms=args.ambient_rms or 0.0,
                                bias=tuple(SensorBias.parse(text, i) for i, text in enumerate(args.biases)))
            if args.band is not None or args.delay or args.speed is not None or args.temperature is not None:
                raise FieldError('--traffic', '--band, --delay, --speed and --temperature are not used by a '
                                              'traffic record')
            out = Path(args.out)
            if out.exists() and not args.overwrite:
                raise BagError(f'--out {out}', 'exists; choose another directory or pass --overwrite')
            return _synth_traffic(args, opts, out)
        except FieldError as exc:     # bad input (BagError is one); anything else: exit 1 (cli.app.exit_code)
            return _bad_input(exc)
    record = (args.events is not None or args.ambient_rms is not None or args.duration is not None
              or args.temperature is not None)
    try:
        opts = SynthOptions(rate_hz=args.rate, noise_std=args.noise, seed=args.seed, band_hz=args.band,
                            delay_s=args.delay, include_vehicle=not args.no_vehicle, storage=args.storage,
                            speed=args.speed, include_position=not args.no_position,
                            epoch_ns=epoch_from_text(args.epoch), ambient_rms=args.ambient_rms or 0.0,
                            bias=tuple(SensorBias.parse(text, i) for i, text in enumerate(args.biases)),
                            temperature_c=args.temperature,
                            strain_noise_std=args.strain_noise, displacement_noise_std=args.displacement_noise)
        opts.validate()
        out = Path(args.out)
        if out.exists() and not args.overwrite:
            raise BagError(f'--out {out}', 'exists; choose another directory or pass --overwrite')
        _log(f'simulating {args.scenario} ...')
        if record:
            if args.delay:
                raise FieldError('--delay', 'a record places its vehicles with --event T_ENTER,SPEED[,MASS_SCALE]')
            built = load_built(args.scenario, args.speed, args.overrides)
            speed = float(built.traffic.paths[0].speed)
            events = [VehicleEvent.parse(text, speed, i) for i, text in enumerate(args.events or [])]
            duration = args.duration
            if duration is None:
                if not events:
                    raise FieldError('--duration', 'needed for a record without --event (ambient vibration only)')
                vehicle = built.traffic.vehicles[0]
                length = built.deck_length + float(np.ptp(vehicle.contact_x))
                duration = max(e.t_enter_s + length / e.speed_m_s for e in events) + args.tail
            from vbi_twin.scenario.memory import check_record_memory
            check_record_memory(duration, built.dt, opts.rate_hz,
                                len(built.sensors) + (built.gauges.n if built.gauges is not None else 0),
                                built.bridge.n_modes,
                                built.scenario.simulation.memory_limit_gb)
            report = synth_record(built, events, out, opts, duration, overwrite=args.overwrite)
        else:
            signals = twin_signals(args.scenario, args.speed, args.overrides, tail_s=args.tail)
            report = synth_bag(signals, out, opts, overwrite=args.overwrite)
    except FieldError as exc:
        return _bad_input(exc)
    _log(f'wrote SYNTHETIC bag {report.path} ({report.storage}, {report.rate_hz:g} Hz, '
         f'{report.duration_s:.3f} s, {len(report.events)} vehicle events, topics: {", ".join(sorted(report.topics))})'
         if record else f'wrote SYNTHETIC bag {report.path} ({report.storage}, {report.rate_hz:g} Hz, '
         f'{report.duration_s:.3f} s, topics: {", ".join(sorted(report.topics))})')
    if args.json:
        data = {'bag': report.path, 'storage': report.storage, 'rate_hz': report.rate_hz,
                'duration_s': report.duration_s, 'topics': report.topics, 'synthetic': True,
                'epoch_ns': report.epoch_ns}
        if record:
            data['events'] = list(report.events)
        _print_json(data)
    return 0


def _compare(args: argparse.Namespace) -> int:
    from vbi_twin.analysis.compare import CompareOptions, compare_bag
    from vbi_twin.analysis.twin import at_speed, crossing_signals, load_built
    from vbi_twin.bags.reader import bag_info  # rosbags only when a bag is read (start-up of the other commands)
    opts = CompareOptions(lowpass_hz=args.lowpass, highpass_hz=args.highpass, gravity=args.gravity,
                          window=args.window, align=args.align, psd_segment_s=args.psd_segment,
                          sensors=tuple(args.sensors) if args.sensors else None, allow_partial=args.allow_partial,
                          event=args.event)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format='warning: %(message)s')
    try:
        opts.validate()
        check_outputs(args.plot)
        info = bag_info(args.bag, verify=True)  # a missing / damaged bag fails before simulating
        if info.damaged and not args.allow_partial:
            raise BagCorruptError(args.bag, f'truncated or corrupted: {"; ".join(info.warnings)}')
        auto = args.speed == 'auto'
        _log(f'building {args.scenario} ...')
        built = load_built(args.scenario, None if auto else args.speed, args.overrides)   # the one build
        speed_source = 'given' if args.speed is not None else 'scenario'
        if auto:
            speed, speed_source = _identified_speed(args, built)
            built = at_speed(built, speed)
        _log(f'simulating {args.scenario} ...')
        # the twin continues in free vibration: over the whole bag for --window full (at most twin.MAX_FREE_S
        # beyond its crossing), else as far as the event alignment's window needs (EVENT_FREE_S)
        signals = crossing_signals(built, free_until_s=info.duration_s + 1.0,
                                   max_free_s=None if args.window == 'full' else EVENT_FREE_S,
                                   source=str(args.scenario))
        result = compare_bag(args.bag, signals, opts)
    except BagCorruptError as exc:
        hint = '' if args.allow_partial else ' (rerun with --allow-partial to compare the readable part)'
        return _bad_input(f'{exc}{hint}')
    except FieldError as exc:     # bad input (BagError is one); anything else: exit 1 (cli.app.exit_code)
        return _bad_input(exc)
    for w in result.warnings:
        _log(f'warning: {w}')
    rows = list(result.sensors.values()) + ([result.vehicle] if result.vehicle is not None else [])
    for s in rows:
        peaks = ', '.join(f'{f:.2f}' for f in s.dominant_frequencies_hz[:3])
        twin_peaks = ', '.join(f'{f:.2f}' for f in s.twin_dominant_frequencies_hz[:3])
        _log(f'{s.name:>14}: r = {s.correlation:.4f}  rms = {s.rms_error:.3e} m/s²  nrmse = {s.nrmse:.3f}  '
             f'peak ratio = {s.peak_ratio:.3f}  lag = {s.lag_s:.4f} s ({s.lag_method})  '
             f'peaks bag [{peaks}] twin [{twin_peaks}] Hz')
    if args.plot:
        from vbi_twin.analysis.compare_plot import plot_comparison
        _log(f'plot: {plot_comparison(result, args.plot)}')
    if args.json:
        _print_json({'speed_m_s': signals.speed_m_s, 'speed_source': speed_source, **result.to_json()})
    return 0


def _identified_speed(args: argparse.Namespace, built: Any) -> tuple[float, str]:
    """``--speed auto``: (speed m/s, source): from ``vehicle/position`` when the bag has it (the slope of
    x over the stamps while the vehicle is on the deck), else identified from the bag's event ``--event``
    by fitting the twin's vehicle 0 (``bag events --model twin``), on the one built scenario."""
    from vbi_twin.analysis.compare import position_speed
    from vbi_twin.analysis.events import events_report
    found = position_speed(args.bag, args.allow_partial, float(built.deck_length), built.traffic.paths[0].sign)
    if found is not None:
        speed, sigma, n = found
        _log(f'speed from vehicle/position: {speed:.5f} ± {sigma:.1g} m/s ({n} positions on the deck)')
        return speed, 'vehicle_position'
    _log(f'identifying the speed from vehicle event {args.event} of {args.bag} ...')
    report = events_report(args.bag, built, progress=_Progress(), model='twin',
                           sensors=tuple(args.sensors) if args.sensors else None, lowpass_hz=args.lowpass,
                           highpass_hz=args.highpass, allow_partial=args.allow_partial)
    if not report.events:
        raise BagError(args.bag, '--speed auto: no vehicle event detected in the bag; give --speed V')
    if args.event >= len(report.events):
        raise BagError('--event', f'the bag has {len(report.events)} vehicle events (0 to '
                                  f'{len(report.events) - 1}), got {args.event}')
    chosen = report.events[args.event]
    if len(report.events) > 1:
        _log(f'warning: {len(report.events)} vehicle events in the bag; the speed is that of event {args.event}')
    _log(f'identified speed {chosen.speed_m_s:.4f} ± {chosen.sigma_speed_m_s:.2g} m/s '
         f'(event at {chosen.t_enter_s:.3f} s)')
    return float(chosen.speed_m_s), 'identified'


class _Progress:
    """Progress of a long bag on stderr: at most every 5 s of wall time, and at the end."""

    def __init__(self, enabled: bool = True) -> None:
        import time
        self._clock = time.monotonic
        self._last = self._clock()
        self.enabled = enabled

    def __call__(self, done_s: float, total_s: float, events: int) -> None:
        now = self._clock()
        if self.enabled and now - self._last >= 5.0:
            self._last = now
            share = 100.0 * done_s / total_s if total_s > 0 else 100.0
            _log(f'detecting: {done_s:.0f} of {total_s:.0f} s of record ({share:.0f} %), {events} events so far')


def _events(args: argparse.Namespace) -> int:
    from vbi_twin.analysis.events import events_csv, events_report
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.bags.reader import bag_info
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format='warning: %(message)s')
    try:
        check_outputs(args.csv, args.plot)
        info = bag_info(args.bag, verify=True)   # a missing / damaged bag fails before building
        if info.warnings and not args.allow_partial:
            raise BagCorruptError(args.bag, f'truncated or corrupted: {"; ".join(info.warnings)}')
        _log(f'building {args.scenario} ...')
        built = load_built(args.scenario, None, args.overrides)
        report = events_report(args.bag, built, progress=_Progress(),
                               identified=lambda i, n: _log(f'identified event {i + 1} of {n}'),
                               sensors=tuple(args.sensors) if args.sensors else None,
                               speed_range=args.speed_range, mass_range=args.mass_range,
                               lowpass_hz=args.lowpass, tail_s=args.tail, allow_partial=args.allow_partial,
                               model=args.model, band_hz=args.band, max_vehicles=args.max_vehicles)
    except BagCorruptError as exc:
        hint = '' if args.allow_partial else ' (rerun with --allow-partial to use the readable part)'
        return _bad_input(f'{exc}{hint}')
    except FieldError as exc:     # bad input (BagError is one); anything else: exit 1 (cli.app.exit_code)
        return _bad_input(exc)
    for w in report.warnings:
        _log(f'warning: {w}')
    _log(f'{len(report.events)} events in {report.duration_s:.1f} s of record ({report.rate_hz:g} Hz, sensors '
         f'{", ".join(report.sensors)})')
    for i, e in enumerate(report.events):
        if not e.fitted:
            _log(f'  event {i}: detected at {e.detected.t_start_s:.3f}–{e.detected.t_end_s:.3f} s, not fitted: '
                 f'{e.excluded_s:.3f} s of its window excluded')
            continue
        metrics = '  '.join(f'{s}: r = {e.correlation[s]:.4f} nrmse = {e.nrmse[s]:.3f}' for s in report.sensors)
        if e.model == 'moving_load':
            together = f'  with {", ".join(str(k) for k in e.overlaps_with)}' if e.overlaps_with else ''
            _log(f'  vehicle {i}: {e.direction}  t_enter = {e.t_enter_s:.3f} ± {e.sigma_t_enter_s:.2g} s  speed = '
                 f'{e.speed_m_s:.2f} ± {e.sigma_speed_m_s:.2g} m/s  mass = {e.mass_kg:.4g} ± {e.sigma_mass_kg:.2g} kg  '
                 f'groups {e.axle_groups} (spacing {e.spacing_m:.2f} ± {e.sigma_spacing_m:.2g} m)  misfit '
                 f'{e.misfit_ratio:.2f} × ambient{together}')
            continue
        _log(f'  event {i}: t_enter = {e.t_enter_s:.4f} ± {e.sigma_t_enter_s:.1e} s  speed = {e.speed_m_s:.3f} ± '
             f'{e.sigma_speed_m_s:.1e} m/s  mass = {e.mass_kg:.4g} ± {e.sigma_mass_kg:.2g} kg  DAF = {e.daf:.4f}  '
             f'bridge: frequencies × {e.bridge_frequency_scale:.4f}, damping + {e.bridge_damping_added:.4f}  {metrics}')
    try:
        if args.csv:
            from vbi_twin.atomic import atomic_write_text
            _log(f'csv: {atomic_write_text(args.csv, events_csv(report))}')
        if args.plot:
            from vbi_twin.analysis.events_plot import plot_events
            _log(f'plot: {plot_events(report, args.plot)}')
    except OSError as exc:
        _log(f'error: {exc}')
        return 1
    if args.json:
        _print_json(report.to_json())
    return 0


def _info(args: argparse.Namespace) -> int:
    from vbi_twin.bags.reader import bag_info
    try:
        info = bag_info(args.bag, verify=args.verify)
    except BagError as exc:
        return _bad_input(exc)
    data = {'bag': str(info.path), 'storage': info.storage, 'synthetic': info.synthetic,
            'verified': info.verified, 'damaged': info.damaged,
            'counts_from': info.counts_from,
            'start_ns': info.start_ns, 'end_ns': info.end_ns, 'duration_s': info.duration_s,
            'message_count': info.message_count,
            'topics': {t: {'type': i.msgtype, 'count': i.count} for t, i in sorted(info.topics.items())},
            'custom_data': info.custom_data, 'warnings': list(info.warnings), 'notes': list(info.notes)}
    for w in info.warnings:
        _log(f'warning: {w}')
    for note in info.notes:
        _log(f'note: {note}')
    if args.json:
        _print_json(data)
    else:
        label = ' SYNTHETIC' if info.synthetic else ''
        if info.counts_from == 'scan':
            state = 'DAMAGED: counts of the readable part'
        elif info.verified and info.notes:
            state = 'every record checked; the metadata disagrees with the storage, see the notes'
        elif info.verified:
            state = 'every record checked'
        else:
            state = 'counts from the summary, records not checked'
        print(f'{info.path} ({info.storage}{label}): {info.message_count} messages, {info.duration_s:.3f} s '
              f'({state})')
        for topic, i in sorted(info.topics.items()):
            print(f'  {topic}  {i.msgtype}  {i.count}')
    return 0


def _parse_frequencies(text: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(' ', '').split(',') if x]
    except ValueError:
        raise FieldError('--frequencies', f'must be numbers separated by commas (Hz), got {text!r}') from None


def _off_deck_position(mapping: dict[str, Any], base_dir: Path) -> float:
    """Reference position (m) of vehicle 0 when its rearmost contact leaves the deck (either direction)."""
    from vbi_twin.model.kinematics import off_deck_position
    from vbi_twin.scenario import build, scenario_from_mapping
    built = build(scenario_from_mapping(mapping, base_dir))
    return off_deck_position(built.traffic.paths[0], built.traffic.vehicles[0].contact_x, built.deck_length)


def _free_vibration_s(bag: str, info: BagInfo, x_off: float, salvage: bool) -> tuple[float | None, str]:
    """(seconds of record after vehicle/position first reaches x_off, or None; the position topic)."""
    from vbi_twin.bags.reader import read_positions
    from vbi_twin.model.kinematics import past_position
    topic = resolve_topic(VEHICLE_POSITION_TOPIC, info.topics)
    from vbi_twin.signals.quality import check_positions
    stamps, xs = read_positions(bag, topic, salvage=salvage, damage=[])
    usable, _ = check_positions(topic, stamps, xs, info.start_ns, salvage)     # refused, or left out
    beyond = np.intersect1d(np.flatnonzero(usable), past_position(xs, x_off))   # either way
    if beyond.size == 0:
        return None, topic
    return max(0.0, (info.end_ns - int(stamps[beyond[0]])) * 1e-9), topic


def _choose_record(args: argparse.Namespace, info: BagInfo, mapping: dict[str, Any],
                   base_dir: Path) -> tuple[float | None, str]:
    """(after_position_m for bag_frequencies, description): the free vibration after the vehicle has left
    the deck when asked, or by default when vehicle/position shows it and enough record follows; else the
    whole record, with a warning when it may hold the loaded bridge's frequencies."""
    if args.whole_record:
        _log('warning: --whole-record: with a vehicle on the deck the PSD holds the frequencies of the loaded '
             'bridge (lower than the empty bridge\'s), which biases the fit')
        return None, 'whole record'
    x_off = _off_deck_position(mapping, base_dir)
    if args.free_vibration:
        return x_off, 'free vibration'
    has_position = any(t.rstrip('/').endswith('/' + VEHICLE_POSITION_TOPIC) for t in info.topics)
    if not has_position:
        _log('warning: the bag has no vehicle/position topic, so the record cannot be limited to the free '
             'vibration: if a vehicle is on the deck during the record, the PSD holds the loaded bridge\'s '
             'frequencies and the fit is biased (give --frequencies of a free vibration instead)')
        return None, 'whole record, no vehicle/position'
    free_s, topic = _free_vibration_s(args.bag, info, x_off, args.allow_partial)
    if free_s is not None and free_s >= MIN_FREE_VIBRATION_S:
        _log(f'using the free vibration only: {free_s:.2f} s of record after {topic} shows the vehicle has left '
             f'the deck (past x = {x_off:.4g} m); --whole-record uses everything')
        return x_off, 'free vibration'
    if free_s is None:
        why = f'{topic} never shows the vehicle leaving the deck (past x = {x_off:.4g} m)'
    else:
        why = (f'only {free_s:.2f} s of record follow the vehicle leaving the deck (past x = {x_off:.4g} m; '
               f'at least {MIN_FREE_VIBRATION_S:g} s are needed)')
    _log(f'warning: {why}: the PSD holds the frequencies of the bridge loaded by the vehicle (lower than the '
         'empty bridge\'s), so the fitted parameters are biased; record the free vibration after the '
         'crossing, or give --frequencies')
    return None, 'whole record, vehicle on the deck'


def _calibrated_name(mapping: dict[str, Any], source: Path) -> str:
    name = str(mapping.get('name') or source.stem)
    return name if name.endswith('_calibrated') else f'{name}_calibrated'


def _calibrated_yaml(mapping: dict[str, Any], source: Path, result: Any, origin: str) -> str:
    """The calibrated scenario as YAML: name suffixed ``_calibrated``, a header saying what was fitted."""
    import datetime

    data = {'name': _calibrated_name(mapping, source), **{k: v for k, v in mapping.items() if k != 'name'}}
    units = {'k_rot': ' N·m/rad', 'e_scale': '', 'added_mass': ' kg/m'}
    fitted = ', '.join(f'{k} = {v:.6g}{units[k]} (was {result.initial[k]:.6g})' for k, v in result.fitted.items())
    hz = ' / '.join(f'{f:.3f}' for f in result.targets_hz)
    after = ' / '.join(f'{e:+.2f}' for e in result.errors_after_pct)
    modes = ', '.join(str(n + 1) for n in result.bending_modes)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')
    header = (f'# Calibrated by `vbi-twin calibrate` from {source} ({stamp}).\n'
              f'# Fitted by bounded least squares: {fitted}.\n'
              f'# Targets ({origin}): {hz} Hz, bending modes {modes}; errors after the fit: {after} %.\n'
              '# Only the fitted fields and the name differ from the source; its comments are not kept.\n')
    from vbi_twin.scenario.loader import scenario_yaml
    return header + scenario_yaml(data)


def _wants_oma(args: argparse.Namespace) -> bool:
    """calibrate --bag: OMA unless --method psd, or --free-vibration / --whole-record (PSD choices)."""
    if args.method == 'oma' and (args.free_vibration or args.whole_record):
        raise FieldError('--method', 'oma: --free-vibration and --whole-record choose the PSD\'s record; drop them')
    return args.method == 'oma' or (args.method == 'auto' and not (args.free_vibration or args.whole_record))


def _oma_targets(args: argparse.Namespace, mapping: dict[str, Any], base_dir: Path) -> tuple[Any, ...] | None:
    """(targets Hz, σ Hz or None, bending numbers 0-based, source, what was read) from the OMA of the bag's
    ambient stretches, modes paired with the model's bending modes by MAC at the sensors; None (with
    --method auto) when the ambient stretches are too short, so the PSD path runs."""
    from types import SimpleNamespace

    from vbi_twin.analysis.calibrate import MIN_OMA_MAC, CalibrationError, oma_targets
    from vbi_twin.analysis.modes import MIN_AMBIENT_S, modes_of_record, read_ambient
    from vbi_twin.cli.modes import modes_options
    from vbi_twin.scenario import build, scenario_from_mapping
    built = build(scenario_from_mapping(mapping, base_dir))
    opts = modes_options(args, built)
    record = read_ambient(args.bag, built, opts)
    if record.ambient_s < MIN_AMBIENT_S and args.method == 'auto':
        _log(f'note: only {record.ambient_s:.1f} s of ambient vibration once the {len(record.events)} vehicle '
             f'event(s) are left out (OMA needs {MIN_AMBIENT_S:g} s): using the PSD peaks')
        return None
    report = modes_of_record(record, built, opts.oma, args.bag)
    numbers, modes, macs = oma_targets(report, built, mapping, base_dir, args.modes)
    if not numbers:
        listed = ', '.join(f'{m.frequency_hz:.3f}' for m in report.modes) or 'none'
        raise CalibrationError('--bag', f'no identified mode ({listed} Hz) pairs with a model bending mode (MAC ≥ '
                                        f'{MIN_OMA_MAC} within 30 %)')
    sigmas = [m.frequency_std_hz for m in modes]
    for w in record.warnings:
        _log(f'warning: {w}')
    if not all(math.isfinite(v) and v > 0 for v in sigmas):
        _log('warning: a mode was found in fewer than 3 blocks: no σ, the fit is unweighted and reports none')
        sigmas = None
    for j, m, mac in zip(numbers, modes, macs, strict=True):
        _log(f'OMA: bending mode {j + 1}: {m.frequency_hz:.4f} ± {m.frequency_std_hz:.4f} Hz (MAC {mac:.4f})')
    source = (f'bag {args.bag} (OMA of {record.ambient_s:.1f} s of ambient vibration, {len(record.events)} vehicle '
              'events left out)')
    found = SimpleNamespace(partial=report.to_json()['partial'], quality=record.quality, warnings=record.warnings,
                            oma={'ambient_s': record.ambient_s, 'events': len(record.events),
                                 'modes': report.to_json()['modes']})
    return [m.frequency_hz for m in modes], sigmas, numbers, source, found


def _calibrate(args: argparse.Namespace) -> int:
    from vbi_twin.analysis.calibrate import CalibrationError, apply_params, bag_frequencies, calibrate, model_modes
    from vbi_twin.bags.reader import bag_info
    from vbi_twin.scenario import apply_overrides, read_mapping
    try:
        check_outputs(args.out)
        path = Path(args.scenario)
        original = read_mapping(path)
        mapping = apply_overrides(original, args.overrides)
        base_dir = path.resolve().parent
        sigmas = None
        if args.frequencies is not None:
            targets = _parse_frequencies(args.frequencies)
            numbers = None
            source = 'given'
        else:
            if not 1 <= args.modes <= 20:
                raise CalibrationError('--modes', f'must be in [1, 20], got {args.modes}')
            modes = model_modes(mapping, base_dir, 3 * args.modes + 8)
            bending = [f for f, k in zip(modes.frequencies_hz, modes.kinds, strict=True) if k == 'bending']
            info = bag_info(args.bag, verify=True)
            if info.damaged and not args.allow_partial:
                raise BagCorruptError(args.bag, f'truncated or corrupted: {"; ".join(info.warnings)} (rerun with '
                                                '--allow-partial to use the readable part)')
            if info.synthetic:
                _log(f'warning: {args.bag} is a SYNTHETIC bag: this calibrates the model to a simulation, '
                     'not to measurements')
            oma = _oma_targets(args, mapping, base_dir) if _wants_oma(args) else None
            if oma is not None:
                targets, sigmas, numbers, source, found = oma
            else:
                after, record = _choose_record(args, info, mapping, base_dir)
                found = bag_frequencies(args.bag, bending[:args.modes], after_position_m=after,
                                        allow_partial=args.allow_partial)
                matched, peaks = found.matched, found.peaks
                for w in found.warnings:
                    _log(f'warning: {w}')
                _log(f'bag PSD peaks: {", ".join(f"{f:.3f}" for f in peaks)} Hz')
                numbers = [i for i, f in enumerate(matched) if f is not None]
                targets = [float(matched[i]) for i in numbers]
                if len(numbers) < len(matched):
                    missing = [i + 1 for i, f in enumerate(matched) if f is None]
                    _log(f'warning: no bag peak within 25 % of model bending mode(s) {missing}; fitting '
                         f'{len(targets)} frequencies')
                if not targets:
                    raise CalibrationError('--bag', 'no PSD peak near any model bending frequency')
                source = f'bag {args.bag} ({record})'
        params = [p for p in args.params.split(',') if p.strip()]
        result = calibrate(mapping, base_dir, targets, params, match=args.match, mode_numbers=numbers,
                           sigmas_hz=sigmas)
    except FieldError as exc:     # CalibrationError and BagError are FieldErrors
        return _bad_input(exc)
    for w in result.warnings:
        _log(f'warning: {w}')
    _log(f'targets ({source}): {", ".join(f"{f:.3f}" for f in result.targets_hz)} Hz')
    _log('fitted: ' + ', '.join(f'{k} = {v:.6g}' + (f' ± {result.std[k]:.2g}' if k in result.std else '')
                                for k, v in result.fitted.items())
         + '  (initial: ' + ', '.join(f'{k} = {v:.6g}' for k, v in result.initial.items()) + ')')
    for i, t in enumerate(result.targets_hz):
        _log(f'  bending mode {result.bending_modes[i] + 1}: target {t:8.3f} Hz  before {result.before_hz[i]:8.3f} Hz '
             f'({result.errors_before_pct[i]:+.2f} %)  after {result.after_hz[i]:8.3f} Hz '
             f'({result.errors_after_pct[i]:+.2f} %)  MAC {result.mac_after[i]:.4f}')
    data = result.to_json()
    data['source'] = source
    if args.bag is not None:
        data['partial'] = found.partial
        data['quality'] = {topic: q.to_json() for topic, q in found.quality.items()}
        data['warnings'] = [*data['warnings'], *found.warnings]
        if oma is not None:
            data['oma'] = found.oma
    if args.out:
        try:
            from vbi_twin.atomic import atomic_write_text
            text = _calibrated_yaml(apply_params(original, result.fitted), path, result, source)
            written = atomic_write_text(args.out, text)
        except OSError as exc:
            _log(f'error: --out {args.out}: {exc}')
            return 1
        _log(f'wrote {written} (name {_calibrated_name(original, path)}; fitted fields only; --set overrides are '
             'not written)')
        data['out'] = str(written)
    if args.json:
        _print_json(data)
    return 0
