"""Start the three twin nodes, run one crossing, shut everything down, report.

Two ways, same nodes, topics and parameters:

- :func:`run_in_process` — all nodes in one process on one executor (the rclpy ``EventsExecutor`` by
  default, or the ``SingleThreadedExecutor``), sharing one built scenario;
- :func:`run_processes` — one OS process per node (``python -m vbi_twin.ros.<node>``), each loading
  the scenario itself.

Both hand rcl the same ROS arguments (:func:`ros_arguments`): the twin's namespace
(``-r __ns:=/<ns>``), the user's ``--params-file`` and then the launcher's own file of what its command
line set (one fully qualified section per node, so it wins by rcl's precedence). Either returns a
:class:`TwinOutcome` with the monitor's summary of this run (checked by its session id) and an exit code:
0 clean, 1 a node failed or the crossing is incomplete, 2 bad input, 130/143 stopped by SIGINT/SIGTERM.
``ROS_DOMAIN_ID`` is inherited from the caller.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vbi_twin.errors import FieldError

from .node_support import (
    ACK_TIMEOUT_S,
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    SPIN_SLICE_S,
    Interrupted,
    StopSignals,
    exit_code_for_signal,
    make_executor,
    signal_name,
)
from .params import NODE_SPECS, ROS_BUILTIN, ParamValue, check_params_file, write_params_file
from .topics import twin_namespace
from .twin_model import load_built

NODE_NAMES = ('bridge_node', 'vehicle_node', 'monitor_node')
OUTPUT_FILES = ('summary.json', 'summary.png', 'history.npz')
LAUNCH_PARAMS = 'launch.params.yaml'   # the launcher's parameters of the run, in the output folder
STOP_GRACE_S = 1.0            # wall s a node gets to stop after the stop signal, before SIGKILL
VEHICLE_GRACE_S = 3.0         # after the bridge and monitor are done, wall s for the vehicle to finish
POLL_S = 0.02


@dataclass
class TwinOptions:
    """How to run the twin (scenario, mode, outputs); per-node extras in ``node_params``.

    ``None`` (or 0 for ``speed``) leaves a setting to the params file and the node defaults.
    """

    scenario: str
    speed: float = 0.0
    overrides: list[str] = field(default_factory=list)
    processes: bool = False
    realtime: bool = False
    realtime_factor: float | None = None
    exchange: str | None = None
    block_steps: int = 0                  # steps per bridge-vehicle round trip (0 = the largest within max_latency)
    trigger: str = ''                     # live: '' (start at once), 'auto' or a topic of stamped messages
    max_events: int = 0                   # live with a trigger: events before the run ends (0: until stopped)
    event_tail: float | None = None       # live with a trigger: free vibration compared after each crossing, s
    params_file: str | None = None
    out_dir: str | None = None            # summary.json, summary.png, history.npz written here
    executor: str = 'events'              # 'events' | 'single' (in-process only)
    timeout_s: float = 600.0              # wall-time limit of the whole run
    replay: str | None = None             # rosbag2 to replay beside the twin (realtime)
    bag_clock: bool = False               # with replay: /clock follows bag time (the bridge does not publish it)
    namespace: str | None = None          # ROS namespace of the twin (default: from the scenario name)
    node_params: dict[str, dict[str, ParamValue]] = field(default_factory=dict)
    estimate: bool = False                # also run estimator_node on the external (or replayed) IMUs


@dataclass
class TwinOutcome:
    """Result of one twin run."""

    exit_code: int
    message: str
    summary: dict[str, Any] | None = None
    wall_time_s: float = 0.0
    node_exit_codes: dict[str, int | None] = field(default_factory=dict)
    out_dir: str | None = None
    node_stats: dict[str, dict[str, Any]] = field(default_factory=dict)   # one-process runs only
    namespace: str = '/'
    session: str = ''
    node_pids: dict[str, int] = field(default_factory=dict)            # one-process-per-node runs only


@dataclass(frozen=True)
class TwinRun:
    """One prepared run: its namespace, session id, output folder and the ROS arguments of every node."""

    namespace: str
    session: str
    out_dir: Path
    ros_args: list[str]
    nodes: tuple[str, ...]


def node_values(options: TwinOptions, out_dir: Path, session: str) -> dict[str, dict[str, ParamValue]]:
    """The parameters each node gets from the launcher: what its command line set, the outputs and the
    session id (on top of the params file)."""
    common: dict[str, ParamValue] = {'scenario': str(Path(options.scenario).resolve()), 'session': session}
    if options.speed:
        common['speed'] = float(options.speed)
    if options.overrides:
        common['overrides'] = list(options.overrides)
    if options.exchange is not None:
        common['exchange'] = options.exchange
    if options.block_steps:
        common['block_steps'] = int(options.block_steps)
    if options.trigger:
        common.update(trigger=options.trigger, max_events=int(options.max_events))
        if options.event_tail is not None:
            common['event_tail'] = float(options.event_tail)
    bridge: dict[str, ParamValue] = {}
    if options.realtime:
        bridge['realtime'] = True
    if options.realtime_factor is not None:
        bridge['realtime_factor'] = float(options.realtime_factor)
    # co-simulation: the vehicle and monitor read no ROS time (stamps k·dt, wall timers), so they take no /clock
    # (each subscriber costs every /clock message a delivery and a callback); live: ROS time (the wall clock;
    # with --bag-clock the vehicle and monitor follow the replayed bag's /clock, on which vehicle events are
    # stamped; the bridge paces on the wall clock beside it)
    sim_time = bool(options.realtime and options.bag_clock)
    values = {
        'bridge_node': {**common, **bridge},
        'vehicle_node': {**common, 'use_sim_time': sim_time},
        'monitor_node': {**common, 'use_sim_time': sim_time, 'summary_path': str(out_dir / 'summary.json'),
                         'plot_path': str(out_dir / 'summary.png'), 'history_path': str(out_dir / 'history.npz')},
    }
    for node, extra in options.node_params.items():
        if node not in values:
            raise FieldError(node, f'unknown node, expected one of {list(NODE_NAMES)}')
        for name, value in extra.items():
            spec = NODE_SPECS[node].get(name)
            if spec is None and name not in ROS_BUILTIN:
                raise FieldError(f'{node}.{name}', f'unknown parameter, expected one of {sorted(NODE_SPECS[node])}')
            values[node][name] = spec.check(value, f'{node}.') if spec is not None else value
    return values


def replay_setup(options: TwinOptions, built) -> tuple[dict[str, ParamValue], dict[str, ParamValue]]:
    """(monitor parameters, replay_node parameters) for ``--replay BAG``.

    The monitor compares ``replay/bridge/imu/<sensor>`` for every bag IMU of a scenario sensor; the
    external time offset aligns the bag with the twin from the vehicle-position topic when the bag has
    one (median of stamp − twin time at the recorded position), else from the bag's first vehicle event
    (``vbi_twin.analysis.events.twin_start_in_bag``), else the bag start.
    """

    from vbi_twin import bags as bag_io

    try:
        info = bag_io.bag_info(options.replay)
    except (bag_io.BagError, OSError) as exc:
        raise FieldError('--replay', str(exc)) from None
    sensors = {name: topic for name, topic in bag_io.bridge_imu_sensors(info.topics).items() if name in built.sensors}
    if not sensors:
        raise FieldError('--replay', f'no bridge/imu/<sensor> topic of the scenario sensors '
                                     f'{sorted(built.sensors)}; the bag has {sorted(info.topics)}')
    offset = info.start_ns * 1e-9
    position_topic = next((t for t in info.topics if t.endswith('/' + bag_io.VEHICLE_POSITION_TOPIC)), None)
    if position_topic:
        stamps, xs = bag_io.read_positions(options.replay, position_topic)
        found = position_offset_s(stamps, xs, built.traffic.paths[0])
        if found is not None:
            offset = found
    else:                       # no vehicle/position: the twin's start from the first vehicle event
        from vbi_twin.analysis.events import twin_start_in_bag
        found = twin_start_in_bag(options.replay, built, list(sensors))
        if found is not None:
            offset = found
    prefix = 'replay'
    monitor = {'external_imu_topics': [f'{prefix}/{t.lstrip("/")}' for t in sensors.values()],
               'external_imu_sensors': list(sensors), 'external_time_offset': offset, 'wait_for_external': True}
    # start the replay at the crossing start so the bag and the twin run side by side
    skip = max(0.0, offset - info.start_ns * 1e-9)
    replay = {'bag': str(Path(options.replay).resolve()), 'rate_factor': float(options.realtime_factor or 1.0),
              'prefix': prefix, 'publish_clock': bool(options.bag_clock), 'skip': skip,
              'wait_topics': list(sensors.values())}
    return monitor, replay


def position_offset_s(stamps_ns, xs, path) -> float | None:
    """Bag time (s) of the twin's time 0 from recorded reference positions ``xs`` (m) at ``stamps_ns``:
    the median of stamp − ``path.time_at(x)`` over the samples where the vehicle has moved its own way
    (+x forward, −x reverse) since the previous one; None with fewer than two such samples."""
    import numpy as np

    xs = np.asarray(xs, float)
    moving = np.concatenate([[False], path.sign * np.diff(xs) > 1e-12])
    t_twin = np.array([path.time_at(float(x)) for x in xs[moving]])
    ok = np.isfinite(t_twin)
    if ok.sum() < 2:
        return None
    return float(np.median(np.asarray(stamps_ns)[moving][ok] * 1e-9 - t_twin[ok]))


def validate_inputs(options: TwinOptions, namespace: str) -> None:
    """Check the options and the params file before any node starts (FieldError)."""
    if options.exchange is not None and options.exchange not in ('flexibility', 'iterate'):
        raise FieldError('exchange', f"must be one of ['flexibility', 'iterate'], got {options.exchange!r}")
    if not (options.speed >= 0):
        raise FieldError('speed', f'must be >= 0 m/s, got {options.speed}')
    if options.params_file:
        checked = check_params_file(options.params_file, namespace)
        for key in checked.not_applied:
            leaf = key.rsplit('/', 1)[-1]
            print(f'warning: {options.params_file}: section {key!r} does not apply under namespace {namespace} '
                  f"(write '/**/{leaf}' for every namespace)", file=sys.stderr)


def ros_arguments(namespace: str, params_files: Sequence[str | Path]) -> list[str]:
    """``--ros-args -r __ns:=<ns> --params-file F ...``: the same for every node of the twin."""
    args = ['--ros-args', '-r', f'__ns:={namespace}']
    for path in params_files:
        args += ['--params-file', str(Path(path).resolve())]
    return args


class NamespaceClaim:
    """This run's hold on its namespace: an exclusive lock per (ROS_DOMAIN_ID, namespace) on this host,
    held for the whole run and released when the process ends, however it ends.

    With ``search`` (no ``--namespace`` given) a namespace another twin on this host holds is passed over
    for ``<ns>_2``, ``<ns>_3``, ...; without it the namespace is taken as given, shared or not (the
    session ids still keep the twins' messages apart). DDS discovery takes seconds here, so the graph is
    not asked; twins on different hosts sharing a domain need their own ``--namespace``.
    """

    def __init__(self, preferred: str, session: str, search: bool) -> None:
        import fcntl

        self.session = session
        self.namespace = preferred
        self._handle = None
        folder = Path(tempfile.gettempdir()) / f'vbi_twin-{os.getuid()}'
        folder.mkdir(mode=0o700, exist_ok=True)
        domain = os.environ.get('ROS_DOMAIN_ID', '0')
        for k in range(1, 1000):
            candidate = preferred if k == 1 else f'{preferred}_{k}'
            handle = open(folder / f'domain{domain}{candidate.replace("/", "~")}.lock', 'a')  # noqa: SIM115
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.close()
                if search:
                    continue
            self.namespace, self._handle = candidate, handle
            return
        raise FieldError('namespace', f'no free namespace {preferred}_<k> on this host; give --namespace')

    def release(self) -> None:
        """Give the namespace up (end of the run)."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None


def prepare(options: TwinOptions, claim: NamespaceClaim | None = None, built=None) -> tuple[TwinRun, Any]:
    """Validate, build the scenario, clear stale outputs and write the launcher's params file.

    ``claim`` (its namespace) overrides ``options.namespace`` and the default from the scenario name.
    """
    built = built or load_built(options.scenario, options.speed, options.overrides)   # bad scenario → exit 2
    namespace = claim.namespace if claim else options.namespace or twin_namespace(built.scenario.name)
    validate_inputs(options, namespace)
    out_dir = Path(options.out_dir) if options.out_dir else Path(tempfile.mkdtemp(prefix='vbi_twin_'))
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in OUTPUT_FILES + (LAUNCH_PARAMS,):      # an earlier run's outputs never pass for this run's
        (out_dir / name).unlink(missing_ok=True)
    session = claim.session if claim else secrets.token_hex(4)
    values = node_values(options, out_dir, session)
    nodes = NODE_NAMES
    if options.replay:
        monitor, replay = replay_setup(options, built)
        values['monitor_node'].update(monitor)
        values['replay_node'] = {**replay, 'follow_crossing_start': bool(options.realtime), 'session': session}
        nodes = NODE_NAMES + ('replay_node',)
        if options.bag_clock:
            values['bridge_node']['publish_clock'] = False
    if options.estimate:
        from .estimator_node import launch_values
        values['estimator_node'] = launch_values(values['monitor_node'], options.replay)
        nodes = nodes + ('estimator_node',)
    launch_file = write_params_file(out_dir / LAUNCH_PARAMS, namespace, values)
    files = ([options.params_file] if options.params_file else []) + [launch_file]
    return TwinRun(namespace, session, out_dir, ros_arguments(namespace, files), nodes), built


def run_twin(options: TwinOptions) -> TwinOutcome:
    """Run one crossing as configured (in one process or one process per node), under a namespace this run
    holds (:class:`NamespaceClaim`) for its whole length."""
    claim = None
    try:
        with StopSignals() as stop, stop.raising_now():
            built = load_built(options.scenario, options.speed, options.overrides)
            preferred = options.namespace or twin_namespace(built.scenario.name)
            claim = NamespaceClaim(preferred, secrets.token_hex(4), search=options.namespace is None)
            if claim.namespace != preferred:
                print(f'note: namespace {preferred} is in use by another twin; this one runs under '
                      f'{claim.namespace}', file=sys.stderr)
            run, built = prepare(options, claim, built)
    except (FieldError, Interrupted) as exc:
        if claim is not None:
            claim.release()
        if isinstance(exc, Interrupted):
            return TwinOutcome(exit_code_for_signal(exc.signum), f'twin interrupted by {exc} before it started')
        return TwinOutcome(EXIT_BAD_INPUT, f'error: {exc}')
    try:
        if options.processes:
            return run_processes(options, run)
        return run_in_process(options, run, built)
    finally:
        claim.release()


# --------------------------------------------------------------------------------------------------
# one process, one executor

def run_in_process(options: TwinOptions, run: TwinRun, built=None) -> TwinOutcome:
    """All the nodes on one executor in this process, sharing one built scenario."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    from .bridge_node import BridgeNode
    from .vehicle_node import VehicleNode

    if options.trigger:
        from .live_events import LiveEventsNode as MonitorNode
    else:
        from .monitor_node import MonitorNode

    t0 = time.monotonic()
    built = built or load_built(options.scenario, options.speed, options.overrides)
    # the estimator always runs in its own process: its filter set-up and per-sample work never stall the
    # lock-step exchange of the nodes here
    helpers = {'estimator_node': start_node('estimator_node', run.ros_args)} if 'estimator_node' in run.nodes else {}
    context = Context()
    nodes: dict[str, Any] = {}
    stats: dict[str, dict[str, Any]] = {}
    faults: dict[str, str] = {}
    stopped_by: int | None = None
    timed_out = False
    with StopSignals() as stop:
        rclpy.init(args=run.ros_args, context=context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            try:
                with stop.raising_now():
                    for name, cls in (('monitor_node', MonitorNode), ('bridge_node', BridgeNode),
                                      ('vehicle_node', VehicleNode)):
                        nodes[name] = cls(built, context=context)
                    if 'replay_node' in run.nodes:
                        from .replay_node import BagReplayNode

                        nodes['replay_node'] = BagReplayNode(context=context)
            except FieldError as exc:
                return TwinOutcome(EXIT_BAD_INPUT, f'error: {exc}', namespace=run.namespace, session=run.session)
            except Interrupted as stopped:
                stopped_by = stopped.signum
            executor = make_executor(options.executor, context)
            for node in nodes.values():
                executor.add_node(node)

            settled = Future()      # the bridge and the monitor are done (the crossing is over, or failed)

            def check(_future=None) -> None:
                if all(name in nodes and nodes[name].done.done() for name in ('bridge_node', 'monitor_node')) \
                        and not settled.done():
                    settled.set_result(True)

            for node in nodes.values():
                node.done.add_done_callback(check)
            check()
            deadline = t0 + options.timeout_s
            try:
                # finite slices: the loop notices stop signals and the time limit
                while stopped_by is None and stop.received is None and not settled.done():
                    if time.monotonic() >= deadline:
                        timed_out = True
                        break
                    executor.spin_until_future_complete(settled, timeout_sec=SPIN_SLICE_S)
                grace = time.monotonic() + VEHICLE_GRACE_S     # the vehicle's end-of-crossing handshake
                while settled.done() and 'vehicle_node' in nodes and not nodes['vehicle_node'].done.done() \
                        and stop.received is None and time.monotonic() < grace:
                    executor.spin_until_future_complete(nodes['vehicle_node'].done, timeout_sec=SPIN_SLICE_S)
            except Exception as exc:  # noqa: BLE001 - a callback raised: report it as a runtime failure
                faults['executor'] = f'a node callback raised {type(exc).__name__}: {exc}'
            stopped_by = stopped_by or stop.received
            if stopped_by is not None:
                for node in nodes.values():
                    if not node.done.done():
                        node.interrupt(stopped_by)
            else:
                acked_by = time.monotonic() + ACK_TIMEOUT_S      # the last outputs reach external subscribers
                for node in nodes.values():
                    node.deliver_last_messages(acked_by)
            executor.shutdown()
            for name, node in nodes.items():
                if node.fault and name != 'replay_node':
                    faults.setdefault(name, node.fault)
            unfinished = [name for name, n in nodes.items() if not n.done.done() and name != 'replay_node']
            if timed_out:
                faults['launcher'] = f'timed out after {options.timeout_s:g} s (wall); unfinished: ' \
                                     f'{", ".join(unfinished) or "none"}'
            summary = nodes['monitor_node'].summary if 'monitor_node' in nodes else None
            codes = {name: (n.exit_code if n.done.done() else None) for name, n in nodes.items()}
            if len(nodes) >= 3:
                veh, bri = nodes['vehicle_node'], nodes['bridge_node']
                stats = {'vehicle_node': {'iterations_mean': veh.iterations_total / max(veh.step, 1),
                                          'iterations_max': veh.iterations_max,
                                          'not_converged_steps': veh.not_converged},
                         'bridge_node': {'steps': bri.step, 'trial_replies': bri.trial_replies,
                                         'block_steps': bri.block_steps, 'blocks': bri.blocks_done,
                                         'crossing_wall_s': bri.crossing_wall_s,
                                         'ignored_other_session': bri.other_session,
                                         **bri.latency_stats(),
                                         'free_vibration_steps': bri.free_steps, 'rejected': bri.rejected.total}}
        finally:
            for node in nodes.values():
                node.destroy_node()
            rclpy.try_shutdown(context=context)
            stop_processes(helpers, signal.SIGINT)
    outcome = _outcome(run, summary, faults, codes, time.monotonic() - t0, stopped_by)
    outcome.node_stats = stats
    return outcome


def _outcome(run: TwinRun, summary: dict[str, Any] | None, faults: Mapping[str, str], codes: Mapping[str, int | None],
             wall: float, stopped_by: int | None) -> TwinOutcome:
    """The run's exit code and one-line message from the faults, the summary and the stop signal."""
    def done(code: int, message: str) -> TwinOutcome:
        return TwinOutcome(code, message, summary, wall, dict(codes), str(run.out_dir), namespace=run.namespace,
                           session=run.session)

    problems = [f'{name}: {text}' for name, text in faults.items()]
    if summary is None:
        problems.append('monitor_node wrote no summary of this run')
    elif not summary.get('complete', False) and not summary.get('fault'):
        problems.append(f'crossing incomplete: {summary.get("missing_steps")} steps missing')
    if stopped_by is not None:
        return done(exit_code_for_signal(stopped_by), f'twin interrupted by {signal_name(stopped_by)}: summary of '
                                                      f'what ran marked incomplete; ' + '; '.join(problems))
    if problems:
        return done(EXIT_FAILURE, 'twin failed: ' + '; '.join(problems))
    if summary.get('mode') == 'live_events':
        return done(EXIT_OK, f'live twin done: {summary["n_events"]} vehicle events compared in {wall:.2f} s')
    level = summary.get('daf_level', 'OK')
    flag = f' (DAF level {level})' if level != 'OK' else ''
    return done(EXIT_OK, f'crossing done: DAF {summary["daf"]:.6f} at the reference point{flag}, '
                         f'{summary["n_steps"]} steps in {wall:.2f} s')


# --------------------------------------------------------------------------------------------------
# one process per node

def node_command(name: str, ros_args: Sequence[str]) -> list[str]:
    """Command line of one node process: ``python -m vbi_twin.ros.<name> --ros-args ...``."""
    return [sys.executable, '-m', f'vbi_twin.ros.{name}', *ros_args]


def start_node(name: str, ros_args: Sequence[str], env: Mapping[str, str] | None = None) -> subprocess.Popen:
    """Start one node process in its own session (its stdout and stderr go to this process's stderr)."""
    environment = dict(os.environ if env is None else env)
    root = str(Path(__file__).resolve().parents[2])
    environment['PYTHONPATH'] = root + (os.pathsep + environment['PYTHONPATH'] if environment.get('PYTHONPATH')
                                        else '')
    environment.setdefault('PYTHONUNBUFFERED', '1')
    return subprocess.Popen(node_command(name, ros_args), stdout=sys.stderr, stderr=sys.stderr,
                            env=environment, start_new_session=True, preexec_fn=_die_with_parent)


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM if the launcher dies, so no node outlives it (Linux prctl), and
    ignore SIGINT until the node installs its own handler (no KeyboardInterrupt traceback mid-import)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def stop_processes(procs: Mapping[str, subprocess.Popen], signum: int = signal.SIGTERM,
                   grace_s: float = STOP_GRACE_S) -> None:
    """Send ``signum`` to every running child (a running node stops cleanly on SIGINT or SIGTERM: summary
    of what ran, exit 130 / 143; one still starting up ends at once), then SIGKILL what is left after
    ``grace_s``."""
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signum)
    deadline = time.monotonic() + grace_s
    for proc in procs.values():
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
    for proc in procs.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _exit_reason(code: int) -> str:
    """How a node process ended, in words (``killed by signal 9``, ``interrupted by SIGINT``, ...)."""
    if code < 0:
        return f'killed by signal {-code}'
    if code in (exit_code_for_signal(signal.SIGINT), exit_code_for_signal(signal.SIGTERM)):
        return f'interrupted by {signal_name(code - 128)}'
    return f'exited with code {code}'


def read_summary(path: Path, session: str) -> dict[str, Any] | None:
    """The monitor's summary at ``path`` if it is this run's (same session id), else None."""
    if not path.is_file():
        return None
    summary = json.loads(path.read_text())
    return summary if summary.get('session') == session else None


def run_processes(options: TwinOptions, run: TwinRun) -> TwinOutcome:
    """One OS process per node; waits for the bridge and the monitor, then stops whatever is left."""
    t0 = time.monotonic()
    procs: dict[str, subprocess.Popen] = {}
    stopped_by: int | None = None
    still_running: list[str] | None = None       # at the time limit
    with StopSignals() as stop:
        try:
            for name in run.nodes:
                module = 'live_events' if name == 'monitor_node' and options.trigger else name
                procs[name] = start_node(module, run.ros_args)
            deadline = t0 + options.timeout_s
            while stop.received is None:
                if time.monotonic() >= deadline:
                    still_running = [name for name, p in procs.items() if p.poll() is None]
                    break
                codes = {name: p.poll() for name, p in procs.items()}
                if codes['bridge_node'] is not None and codes['monitor_node'] is not None:
                    vehicle_end = time.monotonic() + VEHICLE_GRACE_S   # the vehicle's end-of-crossing handshake
                    while procs['vehicle_node'].poll() is None and stop.received is None and \
                            time.monotonic() < vehicle_end:
                        time.sleep(POLL_S)
                    break
                if codes['bridge_node'] not in (None, 0) and codes['monitor_node'] is None:
                    # the bridge gave up (e.g. peers never came): the monitor has nothing more to wait for
                    time.sleep(0.5)
                    break
                time.sleep(POLL_S)
            stopped_by = stop.received
        finally:
            stop_processes(procs, stopped_by or signal.SIGTERM)
    codes = {name: p.poll() for name, p in procs.items()}
    summary = read_summary(run.out_dir / 'summary.json', run.session)
    faults: dict[str, str] = {}
    if still_running is not None:
        faults['launcher'] = (f'timed out after {options.timeout_s:g} s (wall); stopped '
                              f'{", ".join(still_running) or "nothing"}')
    if summary and summary.get('fault'):
        faults['monitor_node'] = summary['fault']
    for name, code in codes.items():
        if name in ('replay_node', 'estimator_node') or code in (0, None) or stopped_by is not None or \
                still_running is not None:
            continue
        faults.setdefault(name, _exit_reason(code))
    outcome = _outcome(run, summary, faults, codes, time.monotonic() - t0, stopped_by)
    outcome.node_pids = {name: p.pid for name, p in procs.items()}
    return outcome
