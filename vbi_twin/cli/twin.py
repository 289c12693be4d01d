"""``vbi-twin twin``: run the ROS 2 twin (bridge, vehicle and monitor nodes) on a scenario.

Registered into the ``vbi-twin`` command line by ``vbi_twin.cli`` (``register(subparsers)``); also
provides the ``demo(out_dir)`` hook that ``vbi-twin demo`` / ``make demo`` call.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path
from typing import Any

from vbi_twin.ros.exit_codes import EXIT_BAD_INPUT, EXIT_OK, EXIT_SIGINT, EXIT_SIGTERM, domain_id_from_pid


def _external_kind(args: argparse.Namespace, sensor: str) -> str:
    """The scenario kind of ``--external``'s SENSOR (FieldError: no such sensor, or a kind not paired live)."""
    from vbi_twin.cli.app import scenario_overrides
    from vbi_twin.errors import FieldError
    from vbi_twin.scenario import load_scenario
    kinds = {s.name: s.kind for s in load_scenario(args.scenario, scenario_overrides(args)).sensors}
    if sensor not in kinds:
        raise FieldError('--external', f'{sensor!r} is no scenario sensor; the scenario has {sorted(kinds)}')
    if kinds[sensor] != 'imu':
        raise FieldError('--external', f'{sensor!r} is a {kinds[sensor]} sensor: live pairing of strain gauges and '
                                       'displacement sensors is not implemented yet (bag compare and bag estimate '
                                       'take them from bags; the twin publishes them on bridge/strain/<name> and '
                                       'bridge/displacement/<name>)')
    return kinds[sensor]

def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def register(subparsers) -> None:
    """Add the ``twin`` command."""
    from vbi_twin.cli import add_scenario_arguments

    p = subparsers.add_parser(
        'twin', help='run the ROS 2 twin: bridge, vehicle and monitor nodes over DDS (co-simulation or live)',
        description='Runs one crossing with the three ROS 2 nodes exchanging contact loads over topics, in one '
                    'process (default) or one process per node, and prints / writes the monitor summary.')
    add_scenario_arguments(p)
    p.add_argument('--speed', type=float, metavar='V',
                   help="speed of every vehicle, m/s: shorthand for --set 'vehicles.*.speed=V'")
    p.add_argument('--processes', action='store_true', help='one OS process per node (default: one process, '
                                                            'one executor)')
    p.add_argument('--realtime', action='store_true', help='pace simulation time to the wall clock (live twin)')
    p.add_argument('--realtime-factor', type=float, default=None, metavar='F',
                   help='simulated seconds per wall second with --realtime (default 1)')
    p.add_argument('--exchange', choices=('flexibility', 'iterate'), default=None,
                   help='contact exchange: one round trip per step with the contact flexibility (default) or '
                        'fixed-point iteration over DDS (the baseline)')
    p.add_argument('--block-steps', type=int, default=0, metavar='N',
                   help='steps per bridge-vehicle round trip (default 0: the largest block within the '
                        'max_latency parameter, 20 ms)')
    p.add_argument('--namespace', metavar='NS',
                   help='ROS namespace of the twin (default: from the scenario name, e.g. /lab_beam); one per '
                        'twin on a shared domain')
    p.add_argument('--trigger', metavar='auto|TOPIC',
                   help="live (implies --realtime): one crossing per vehicle event, detected in the external IMUs "
                        "('auto') or at the header stamp of each message on TOPIC (any stamped type); the deck "
                        'vibrates freely between events')
    p.add_argument('--max-events', type=int, default=0, metavar='N',
                   help='with --trigger: stop after N events (default 0: run until Ctrl-C)')
    p.add_argument('--event-tail', type=float, default=None, metavar='S',
                   help='with --trigger: free vibration compared after each crossing, s (default 5)')
    p.add_argument('--params-file', metavar='YAML', help='ROS 2 params file (see config/twin.params.yaml)')
    p.add_argument('--out', default='out/twin', metavar='DIR',
                   help='folder for summary.json, summary.png and history.npz (default out/twin)')
    p.add_argument('--external-imu', action='append', default=[], metavar='TOPIC=SENSOR',
                   help='compare an external sensor_msgs/Imu topic with the virtual IMU at SENSOR (repeatable)')
    p.add_argument('--external', action='append', default=[], metavar='TOPIC=SENSOR',
                   help='pair an external topic with scenario sensor SENSOR, of the kind the scenario gives it '
                        '(imu: as --external-imu; strain and displacement: not paired live yet); repeatable')
    p.add_argument('--replay', metavar='BAG', help='replay a rosbag2 beside the twin and compare its IMUs')
    p.add_argument('--rate-factor', type=float, default=1.0, metavar='F',
                   help='replay speed: bag seconds per wall second (default 1)')
    p.add_argument('--bag-clock', action='store_true', help='with --replay: /clock follows bag time')
    p.add_argument('--estimate', action='store_true',
                   help='also run estimator_node: fuse the external (or replayed) IMUs into the twin and publish the '
                        'estimated deflection and acceleration at every point (docs/estimation.md)')
    p.add_argument('--record', metavar='BAG', help='record the twin outputs and sensor topics to a rosbag2')
    p.add_argument('-p', '--param', dest='params', action='append', default=[], metavar='[NODE.]NAME:=VALUE',
                   help='a node parameter (as ros2 run -p; VALUE read as YAML): NAME for every node that has it, '
                        'NODE.NAME for one; applied after --params-file and the other options, the later -p wins')
    p.add_argument('--executor', choices=('events', 'single'), default='events',
                   help='executor of the one-process run (default: the rclpy EventsExecutor)')
    p.add_argument('--timeout', type=float, default=None, metavar='S',
                   help='wall-time limit of the run, s (default 600; with --trigger none: until Ctrl-C or '
                        '--max-events)')
    p.add_argument('--domain-id', type=int, metavar='N',
                   help='ROS_DOMAIN_ID for this run (default: the environment; 0 = derive an isolated one from '
                        'the process id)')
    p.set_defaults(func=handle_twin)


def _bad(message: str, as_json: bool) -> int:
    _log(f'error: {message}')
    if as_json:
        from vbi_twin.cli import print_json
        print_json({'error': message, 'exit_code': EXIT_BAD_INPUT})
    return EXIT_BAD_INPUT


def options_from_args(args: argparse.Namespace):
    """TwinOptions from the parsed command line; ValueError naming the option on bad input. ``--speed`` is an
    override (``vehicles.*.speed=V``), checked with the scenario."""
    from vbi_twin.cli import scenario_overrides
    from vbi_twin.ros.launcher import TwinOptions

    if args.bag_clock and not args.replay:
        raise ValueError('--bag-clock: only with --replay BAG (/clock follows the replayed bag\'s time)')
    if args.max_events < 0:
        raise ValueError(f'--max-events: must be >= 0 (0 = until stopped), got {args.max_events}')
    if args.event_tail is not None and not (math.isfinite(args.event_tail) and 0 <= args.event_tail <= 3600):
        raise ValueError(f'--event-tail: must be in [0, 3600] s, got {args.event_tail:g}')
    if args.trigger is not None and not args.trigger.strip():
        raise ValueError("--trigger: 'auto' or a topic name")
    if not 0 <= args.block_steps <= 100_000:
        raise ValueError(f'--block-steps: must be in [0, 100000] (0 = from max_latency), got {args.block_steps}')
    for name in ('realtime_factor', 'rate_factor', 'timeout'):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f'--{name.replace("_", "-")}: must be > 0 (got {value:g})')
    monitor: dict[str, Any] = {}
    topics, sensors = [], []
    for flag, items in (('--external-imu', args.external_imu), ('--external', args.external)):
        for item in items:
            topic, sep, sensor = item.partition('=')
            if not sep or not topic or not sensor:
                raise ValueError(f'{flag}: expected TOPIC=SENSOR, got {item!r}')
            if flag == '--external':
                _external_kind(args, sensor)
            topics.append(topic)
            sensors.append(sensor)
    if topics:
        monitor.update(external_imu_topics=topics, external_imu_sensors=sensors)
    if args.record:
        monitor['record_bag'] = str(args.record)
    node_params: dict[str, dict[str, Any]] = {'monitor_node': monitor} if monitor else {}
    for name, values in param_overrides(args.params).items():
        node_params.setdefault(name, {}).update(values)
    namespace = None
    if args.namespace is not None:
        namespace = '/' + args.namespace.strip('/')
        if not re.fullmatch(r'(/[A-Za-z_][A-Za-z0-9_]*)+', namespace):
            raise ValueError(f'--namespace: must be a ROS namespace such as /lab or /site_a/span_2, got '
                             f'{args.namespace!r}')
    return TwinOptions(scenario=args.scenario, speed=0.0, overrides=scenario_overrides(args),
                       processes=bool(args.processes),
                       realtime=bool(args.realtime or args.replay or args.trigger),
                       trigger=(args.trigger or '').strip(), max_events=int(args.max_events),
                       event_tail=args.event_tail,
                       realtime_factor=args.rate_factor if args.replay else args.realtime_factor,
                       exchange=args.exchange, block_steps=int(args.block_steps), params_file=args.params_file,
                       out_dir=args.out,
                       executor=args.executor,
                       timeout_s=float(args.timeout) if args.timeout is not None else
                       (math.inf if args.trigger else 600.0),
                       node_params=node_params, estimate=bool(args.estimate),
                       replay=args.replay, bag_clock=bool(args.bag_clock), namespace=namespace)


def param_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``-p [NODE.]NAME:=VALUE`` items → {node: {name: value}} (VALUE parsed as YAML, as rcl does); ValueError
    naming the item for a bad form, an unknown node or a parameter no node has."""
    import yaml

    from vbi_twin.ros.launcher import NODE_NAMES
    from vbi_twin.ros.params import NODE_SPECS, ROS_BUILTIN

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition(':=')
        if not sep or not key:
            raise ValueError(f'-p: expected [NODE.]NAME:=VALUE, got {item!r}')
        node, _, name = key.rpartition('.')
        try:
            value = yaml.safe_load(text) if text else ''
        except yaml.YAMLError:
            value = text
        if node:
            if node not in NODE_NAMES:
                raise ValueError(f'-p {item}: unknown node {node!r}, expected one of {list(NODE_NAMES)}')
            targets = [node]
        else:
            targets = [n for n in NODE_NAMES if name in NODE_SPECS[n] or name in ROS_BUILTIN]
        if not targets or any(name not in NODE_SPECS[n] and name not in ROS_BUILTIN for n in targets):
            raise ValueError(f'-p {item}: no twin node has a parameter {name!r}')
        for n in targets:
            out.setdefault(n, {})[name] = value
    return out


def handle_twin(args: argparse.Namespace) -> int:
    """Run the twin; exit 0 after a clean shutdown, 1 on a node failure or an incomplete crossing, 2 on bad
    input, 130 / 143 when stopped by SIGINT / SIGTERM (the summary then says what ran)."""
    import os

    from vbi_twin.cli import print_json
    from vbi_twin.ros.launcher import run_twin

    if args.domain_id is not None:
        if not 0 <= args.domain_id <= 232:
            return _bad(f'--domain-id: must be in [0, 232] (0 = derive one from the process id), got '
                        f'{args.domain_id}', args.json)
        os.environ['ROS_DOMAIN_ID'] = str(args.domain_id or domain_id_from_pid())
    try:
        options = options_from_args(args)
    except ValueError as exc:
        return _bad(str(exc), args.json)
    outcome = run_twin(options)
    _log(outcome.message)
    if outcome.exit_code == EXIT_BAD_INPUT:
        if args.json:
            print_json({'error': outcome.message.removeprefix('error: '), 'exit_code': EXIT_BAD_INPUT})
        return EXIT_BAD_INPUT
    if args.json:
        summary = dict(outcome.summary or {})
        summary['twin'] = {'exit_code': outcome.exit_code, 'message': outcome.message,
                           'mode': 'processes' if options.processes else 'one_process',
                           'namespace': outcome.namespace, 'session': outcome.session,
                           'realtime': options.realtime, 'exchange': options.exchange or 'flexibility',
                           'wall_time_s': outcome.wall_time_s, 'out_dir': outcome.out_dir,
                           'node_exit_codes': outcome.node_exit_codes, 'node_pids': outcome.node_pids}
        print_json(summary)
    elif outcome.exit_code == EXIT_OK and outcome.summary:
        s = outcome.summary
        print(f'twin: DAF {s["daf"]:.4f} at the reference point, level {s["daf_level"]} '
              f'(max dynamic {s["max_dynamic_m"] * 1e3:.4f} mm, static '
              f'{s["max_static_m"] * 1e3:.4f} mm), {s["n_steps"]} steps, RTF {s["real_time_factor"]:.2f}; '
              f'wrote {outcome.out_dir}/summary.json and summary.png')
    if outcome.exit_code in (EXIT_SIGINT, EXIT_SIGTERM):
        from vbi_twin.ros.node_support import exit_now

        exit_now(outcome.exit_code)      # stopped by a signal: skip the slow interpreter teardown
    return outcome.exit_code


def demo(out_dir: Path) -> dict[str, Any] | None:
    """``make demo``: the twin on config/lab_beam.yaml in one process; summary and plot in ``out_dir``.

    Returns ``{'daf', 'in_process_daf', 'files', ...}`` for the demo summary; raises RuntimeError if the
    twin fails.
    """
    import os

    from vbi_twin.cli import CONFIG_DIR
    from vbi_twin.ros.launcher import TwinOptions, run_twin

    os.environ.setdefault('ROS_DOMAIN_ID', str(domain_id_from_pid()))
    target = Path(out_dir) / 'twin'
    outcome = run_twin(TwinOptions(scenario=str(CONFIG_DIR / 'lab_beam.yaml'), out_dir=str(target)))
    if outcome.exit_code != EXIT_OK or not outcome.summary:
        raise RuntimeError(f'ROS twin demo failed: {outcome.message}')
    s = outcome.summary
    return {'daf': s['daf'], 'max_dynamic_m': s['max_dynamic_m'], 'max_static_m': s['max_static_m'],
            'steps': s['n_steps'], 'real_time_factor': s['real_time_factor'],
            'files': [str(target / 'summary.json'), str(target / 'summary.png')]}
