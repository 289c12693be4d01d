"""Benchmark of the ROS 2 twin on config/lab_beam.yaml: real-time factor of the block exchange over DDS.

Measured in one run, on this machine, beside the in-process crossing (``vbi-twin simulate``'s kernel) of
the same scenario at its own step (dt = T_min/20 ≈ 0.646 ms, 1.55 kHz):

- the block exchange (n coupled steps per bridge ⇄ vehicle round trip, forward substitution) at the
  default block (the largest within ``max_latency`` = 20 ms: 24 steps), one step per round trip (the
  per-step exchange, bit-identical to simulate) and 100 steps, in one process (EventsExecutor) and with
  one process per node;
- the partitioned baseline (contact forces iterated over DDS, one step per round trip);
- live: the wall-clock latency of a block's first step behind its instant (``--realtime``; the bridge resizes
  its blocks from the measured overhead, and the shortest block and the overhead budget are printed): median, 99th
  percentile and largest over the crossing's blocks (bound: ``max_latency`` = 20 ms).

The nodes compute and send a streamed output only while someone subscribes to it (``OutputStream``): in the
plain cases only the monitor's ``bridge/state_batch`` is subscribed. The cases "every output subscribed" run
the twin beside a listener process that subscribes to every output topic (``--listen``: ``/clock``, modal
and contact state, deck field, virtual IMUs, state batch, vehicle position and IMU, DAF, diagnostics), as a
monitoring stack or ``ros2 bag record -a`` would; the bridge and vehicle hold step 0 until each of them
has a subscriber (``await_subscribers``), and the table gives the share of the expected messages the listener
received (the least over the topics but /clock, whose QoS keeps only the latest 10).

RTF is the monitor's (first state batch to the end of the crossing: node start-up excluded), best of
``--repeats``; accuracy is the largest modal-coordinate difference to the in-process run, relative to the
largest coordinate. Goals: RTF ≥ 20 in one process and ≥ 10 across processes at the default block. The
load average is printed before and after: the machine is shared, and RTFs fall with its load.
Prints a table on stderr and one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vbi_twin.ros.node_support import domain_id_from_pid  # noqa: E402

os.environ.setdefault('ROS_DOMAIN_ID', str(domain_id_from_pid()))

from bench.timing import best_of  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.launcher import TwinOptions, run_twin  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

LAB = str(ROOT / 'config' / 'lab_beam.yaml')


def output_topics(built) -> dict[str, str]:
    """Every streamed output of the lab-beam twin under its namespace: absolute topic → message type."""
    ns = topics.twin_namespace(built.scenario.name)
    relative = {topics.MODAL_STATE: 'sensor_msgs/msg/JointState', topics.CONTACT_STATE: 'sensor_msgs/msg/JointState',
                topics.DECK_FIELD: 'sensor_msgs/msg/PointCloud2', topics.STATE_BATCH: 'sensor_msgs/msg/PointCloud2',
                topics.VEHICLE_POSITION: 'geometry_msgs/msg/PointStamped', topics.VEHICLE_IMU: 'sensor_msgs/msg/Imu',
                topics.DAF: 'sensor_msgs/msg/JointState',
                **{topics.virtual_imu_topic(s): 'sensor_msgs/msg/Imu' for s in built.sensors}}
    return {topics.CLOCK: 'rosgraph_msgs/msg/Clock', topics.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
            **{f'{ns}/{t}': ty for t, ty in relative.items()}}


def listen(topic_types: dict[str, str]) -> int:
    """``--listen``: subscribe (raw) to every topic of ``topic_types``, print ``ready``, count messages until
    SIGINT, then print the counts as one JSON object."""
    import importlib

    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node('bench_output_listener')
    counts = dict.fromkeys(topic_types, 0)
    for topic, msgtype in topic_types.items():
        package, _, name = msgtype.split('/')
        cls = getattr(importlib.import_module(f'{package}.msg'), name)
        qos = {topics.CLOCK: topics.CLOCK_QOS, topics.DIAGNOSTICS: topics.DIAGNOSTICS_QOS}.get(topic, topics.STATE_QOS)

        def count(_data: bytes, t: str = topic) -> None:
            counts[t] += 1

        node.create_subscription(cls, topic, count, qos, raw=True)
    print('ready', flush=True)
    with contextlib.suppress(KeyboardInterrupt, ExternalShutdownException):
        rclpy.spin(node)
    print(json.dumps(counts), flush=True)
    return 0


@contextlib.contextmanager
def output_listener(built, counts: dict[str, int]) -> Iterator[None]:
    """A ``--listen`` process subscribed to every output of the twin while the block runs; its message counts
    land in ``counts``. Waits a second after it is ready, for discovery."""
    proc = subprocess.Popen([sys.executable, __file__, '--listen', json.dumps(output_topics(built))],
                            stdout=subprocess.PIPE, text=True)
    try:
        if proc.stdout.readline().strip() != 'ready':
            raise RuntimeError('the output listener did not start')
        time.sleep(1.0)
        yield
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        counts.update(json.loads(out.strip().splitlines()[-1]))


def expected_outputs(built) -> dict[str, int]:
    """Messages per crossing of the decimated outputs at their default decimation (every N-th step and the
    last): what a listener should count once per run. Not /clock: its QoS keeps the last 10 (ROS's clock
    profile), so a reader slower than the bridge gets the latest time, not every one."""
    from vbi_twin.ros import topics
    from vbi_twin.ros.params import BRIDGE, VEHICLE

    defaults = {name: p.default for name, p in {**BRIDGE, **VEHICLE}.items()}
    ns = topics.twin_namespace(built.scenario.name)

    def every(n: int) -> int:
        return len(np.union1d(np.arange(0, built.n_steps + 1, n), [built.n_steps]))

    state = every(defaults['state_decimation'])
    out = {f'{ns}/{topics.MODAL_STATE}': state,
           f'{ns}/{topics.CONTACT_STATE}': state, f'{ns}/{topics.DECK_FIELD}': every(defaults['field_decimation']),
           f'{ns}/{topics.VEHICLE_POSITION}': every(defaults['output_decimation']),
           f'{ns}/{topics.VEHICLE_IMU}': every(defaults['output_decimation'])}
    out.update({f'{ns}/{topics.virtual_imu_topic(s)}': every(defaults['imu_decimation']) for s in built.sensors})
    return out


def twin_case(name: str, tmp: Path, reference, repeats: int, listener=None, **options) -> dict:
    """Best-of-``repeats`` RTF of one twin configuration and its accuracy against the in-process run; with
    ``listener`` (the built scenario) every output subscribed by a listener process, and the smallest share
    of the expected messages it got (``outputs_received``: 1 = all)."""
    best: dict | None = None
    for i in range(repeats):
        out = tmp / f'{name.replace(" ", "_")}_{i}'
        counts: dict[str, int] = {}
        if listener is not None:        # step 0 waits for the listener: it gets the whole crossing
            ns = topics.twin_namespace(listener.scenario.name)
            awaited = {'await_subscribers': [t.removeprefix(f'{ns}/') for t in expected_outputs(listener)]}
            options['node_params'] = {'bridge_node': awaited, 'vehicle_node': awaited}
        with output_listener(listener, counts) if listener is not None else contextlib.nullcontext():
            outcome = run_twin(TwinOptions(scenario=LAB, out_dir=str(out), **options))
        s = outcome.summary or {}
        row = {'case': name, 'exit_code': outcome.exit_code, 'real_time_factor': s.get('real_time_factor'),
               'steps_per_s': s.get('steps_per_s'), 'wall_s': outcome.wall_time_s, 'runs': repeats}
        if listener is not None:
            row['outputs_received'] = min(counts.get(t, 0) / n for t, n in expected_outputs(listener).items())
        keys = ('block_steps', 'blocks') + (('latency_median_s', 'latency_p99_s', 'latency_max_s',
                                             'block_steps_shortest', 'overhead_budget_s')
                                            if options.get('realtime') else ())
        row.update({f'bridge.{k}': v for k, v in outcome.node_stats.get('bridge_node', {}).items() if k in keys})
        if outcome.exit_code != 0:
            row['message'] = outcome.message
            return row
        xi = np.load(out / 'history.npz')['xi']
        row['xi_max_rel_diff'] = float(np.max(np.abs(xi - reference.result.xi)) / np.max(np.abs(reference.result.xi)))
        row['bit_identical'] = bool(np.array_equal(xi, reference.result.xi))
        if best is None or row['real_time_factor'] > best['real_time_factor']:
            best = row
    return best


CALLBACKS = {'bridge_node': ('_on_positions', '_on_loads', '_publish_outputs'),
             'vehicle_node': ('_on_prediction', '_publish_block'),
             'monitor_node': ('_on_batch',)}


def callback_times(repeats: int) -> int:
    """Where a round trip's time goes in one process: each node callback of the lock-step timed (perf_counter),
    µs per 24-step block beside the block's whole wall time, from the run with the highest RTF. A callback's
    longest call is left out (the monitor's last batch writes the summary and plot). Nested callbacks
    (``_publish_outputs`` inside ``_on_loads``, ``_publish_block`` inside ``_on_prediction``) are parts."""
    import functools

    from vbi_twin.ros.bridge_node import BridgeNode
    from vbi_twin.ros.monitor_node import MonitorNode
    from vbi_twin.ros.vehicle_node import VehicleNode

    classes = {'bridge_node': BridgeNode, 'vehicle_node': VehicleNode, 'monitor_node': MonitorNode}
    calls: dict[str, list[float]] = {}

    def timed(name: str, method):
        @functools.wraps(method)
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return method(*a, **k)
            finally:
                calls.setdefault(name, []).append(time.perf_counter() - t0)
        return wrapper

    originals = [(cls, m, getattr(cls, m)) for node, cls in classes.items() for m in CALLBACKS[node]]
    for cls, m, method in originals:
        setattr(cls, m, timed(f'{cls.__name__}.{m}', method))
    best = None
    try:
        with tempfile.TemporaryDirectory(prefix='bench_twin_') as d:
            for i in range(repeats):
                calls.clear()
                outcome = run_twin(TwinOptions(scenario=LAB, out_dir=str(Path(d) / str(i))))
                rtf = (outcome.summary or {}).get('real_time_factor') or 0.0
                blocks = outcome.node_stats.get('bridge_node', {}).get('blocks') or 1
                per_block = {k: (sum(v) - max(v)) / blocks * 1e6 for k, v in calls.items()}
                if best is None or rtf > best[0]:
                    block_s = outcome.node_stats['bridge_node']['block_steps'] / outcome.summary['steps_per_s']
                    best = (rtf, blocks, per_block, block_s * 1e6)
    finally:
        for cls, m, method in originals:
            setattr(cls, m, method)
    rtf, blocks, per_block, block_wall = best
    print(f'callback times, lab_beam in one process, best of {repeats} (RTF {rtf:.2f}, {blocks} blocks, '
          f'{block_wall:.0f} µs of wall time per block; load {os.getloadavg()[0]:.2f})', file=sys.stderr)
    for name, us in per_block.items():
        print(f'  {name:36s} {us:8.1f} µs per block', file=sys.stderr)
    print(json.dumps({'callbacks_us_per_block': per_block, 'block_wall_us': block_wall, 'real_time_factor': rtf,
                      'blocks': blocks, 'load_average': os.getloadavg()}, default=float))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=3, help='runs per case, best kept (default 3)')
    parser.add_argument('--callbacks', action='store_true',
                        help='only time each lock-step callback in one process (µs per block), best RTF of the runs')
    parser.add_argument('--listen', metavar='JSON', help=argparse.SUPPRESS)   # the output listener process
    args = parser.parse_args(argv)
    if args.listen:
        return listen(json.loads(args.listen))
    if args.callbacks:
        return callback_times(args.repeats)
    load_before = os.getloadavg()
    built = build(load_scenario(LAB))
    reference = run(built)                       # JIT warm-up and the reference history
    sim_wall = best_of(lambda: run(built), max(args.repeats, 3))
    rows = [{'case': 'in-process simulate', 'real_time_factor': built.duration / sim_wall,
             'steps_per_s': built.n_steps / sim_wall, 'wall_s': sim_wall, 'runs': max(args.repeats, 3)}]
    r = args.repeats
    with tempfile.TemporaryDirectory(prefix='bench_twin_') as d:
        tmp = Path(d)
        rows.append(twin_case('one process, default block', tmp, reference, r))
        rows.append(twin_case('one process, default block, every output subscribed', tmp, reference, r,
                              listener=built))
        rows.append(twin_case('one process, 1 step per round trip', tmp, reference, 1, block_steps=1))
        rows.append(twin_case('one process, 100 steps per round trip', tmp, reference, r, block_steps=100))
        rows.append(twin_case('one process per node, default block', tmp, reference, r, processes=True))
        rows.append(twin_case('one process per node, default block, every output subscribed', tmp, reference, r,
                              listener=built, processes=True))
        rows.append(twin_case('one process per node, 1 step per round trip', tmp, reference, 1, processes=True,
                              block_steps=1))
        rows.append(twin_case('one process per node, 100 steps per round trip', tmp, reference, r, processes=True,
                              block_steps=100))
        rows.append(twin_case('one process, iterate over DDS', tmp, reference, 1, exchange='iterate'))
        rows.append(twin_case('live (realtime), one process, default block', tmp, reference, 1, realtime=True))
        rows.append(twin_case('live (realtime), one process per node, default block', tmp, reference, 1,
                              realtime=True, processes=True))
    load_after = os.getloadavg()
    print(f'ROS twin benchmark, lab_beam ({built.n_steps} steps at {built.dt * 1e3:.3f} ms, '
          f'{built.duration:.2f} s); load average {load_before[0]:.2f} before, {load_after[0]:.2f} after, on '
          f'{os.cpu_count()} cores; best of {r}', file=sys.stderr)
    print(f'{"case":52s} {"RTF":>6s} {"steps/s":>8s} {"block":>5s} {"latency ms: median p99 max":>26s} '
          f'{"max rel diff":>12s} {"bits":>4s}', file=sys.stderr)
    for row in rows:
        lat = ' '.join(_f(row[f'bridge.latency_{q}_s'] * 1e3 if f'bridge.latency_{q}_s' in row else None, 8, 2)
                       for q in ('median', 'p99', 'max'))
        print(f'{row["case"]:52s} {_f(row.get("real_time_factor"), 6, 2)} {_f(row.get("steps_per_s"), 8, 0)} '
              f'{_f(row.get("bridge.block_steps"), 5, 0)} {lat:>26s} '
              f'{_f(row.get("xi_max_rel_diff"), 12, 1, True)} '
              f'{"yes" if row.get("bit_identical") else "-":>4s}'
              + (f'  listener got {row["outputs_received"]:.0%} of the outputs' if 'outputs_received' in row else '')
              + (f'  shortest live block {row["bridge.block_steps_shortest"]:.0f}, overhead budget '
                 f'{row["bridge.overhead_budget_s"] * 1e3:.1f} ms' if 'bridge.block_steps_shortest' in row else ''),
              file=sys.stderr)
    by = {row['case']: row for row in rows}
    goals = {'simulate_rtf': rows[0]['real_time_factor'],
             'one_process_rtf': by['one process, default block']['real_time_factor'],
             'processes_rtf': by['one process per node, default block']['real_time_factor'],
             'goal_one_process': 20.0, 'goal_processes': 10.0}
    print(json.dumps({'rows': rows, 'goals': goals, 'load_average_before': load_before,
                      'load_average_after': load_after, 'time': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())},
                     default=float))
    return 0


def _f(value, width: int, digits: int, sci: bool = False) -> str:
    if value is None:
        return f'{"-":>{width}s}'
    return f'{value:>{width}.{digits}e}' if sci else f'{value:>{width}.{digits}f}'


if __name__ == '__main__':
    raise SystemExit(main())
