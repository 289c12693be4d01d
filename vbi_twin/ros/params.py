"""Parameters of the twin nodes: one table of :class:`NodeParameter` specs, declared with ranges, and the
check of a ROS 2 params file against it.

Each spec becomes a declared ROS parameter with a typed default (empty string arrays included, so
``GetParameters``/``ros2 param dump`` read every one back) and a ``ParameterDescriptor`` (description,
``FloatingPointRange``/``IntegerRange``, ``read_only``). A parameter the node reads only at start-up is
``read_only``: a runtime ``set_parameters`` is refused with rclpy's reason. The others (``dynamic``) are
tracked: the dict :func:`declare` returns is updated after every accepted set, and the nodes read it
when they use the value.

Where values come from is rcl's business (``--params-file`` and ``-p`` in order; see
:func:`check_params_file` for its precedence). :func:`check_params_file` validates a file before any
node starts, accepting every node-name form rcl accepts (``/**``,
``/**/monitor_node``, ``/*/monitor_node``, ``/lab/monitor_node``, nested namespace mappings), so a bad
file is one line naming ``section.field`` and exit code 2.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from vbi_twin.bounded import read_text
from vbi_twin.errors import FieldError

ParamValue = bool | int | float | str | list[str]


@dataclass(frozen=True)
class NodeParameter:
    """One ROS parameter of a twin node: typed default, unit-bearing description, numeric range or string
    choices, and whether a runtime change takes effect (``dynamic``) or is refused (read-only)."""

    name: str
    default: ParamValue
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    dynamic: bool = False

    def allowed(self) -> str:
        """Human-readable allowed range."""
        if self.choices:
            return f'one of {list(self.choices)}'
        if self.low is not None:
            return f'in [{self.low:g}, {self.high:g}]'
        return f'a {type(self.default).__name__}'

    def descriptor(self) -> ParameterDescriptor:
        """Description, range and read-only flag as rcl_interfaces/ParameterDescriptor."""
        desc = ParameterDescriptor(description=self.description, read_only=not self.dynamic)
        if isinstance(self.default, list):
            desc.type = ParameterType.PARAMETER_STRING_ARRAY
        if self.low is not None and isinstance(self.default, float):
            desc.floating_point_range = [FloatingPointRange(from_value=float(self.low), to_value=float(self.high),
                                                            step=0.0)]
        elif self.low is not None and isinstance(self.default, int) and not isinstance(self.default, bool):
            desc.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
        if self.choices:
            desc.additional_constraints = f'one of {list(self.choices)}'
        return desc

    def check(self, value: Any, where: str) -> ParamValue:
        """The value converted to the spec's type, or FieldError naming ``<where><name>``."""
        field = f'{where}{self.name}'
        default = self.default
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise FieldError(field, f'must be true or false, got {value!r}')
            return value
        if isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise FieldError(field, f'must be an integer {self.allowed()}, got {value!r}')
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise FieldError(field, f'must be a number {self.allowed()}, got {value!r}')
            value = float(value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise FieldError(field, f'must be a string, got {value!r}')
            if self.choices and value not in self.choices:
                raise FieldError(field, f'must be {self.allowed()}, got {value!r}')
            return value
        else:
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise FieldError(field, f'must be a list of strings, got {value!r}')
            return list(value)
        if self.low is not None and not (self.low <= value <= self.high):
            raise FieldError(field, f'must be {self.allowed()}, got {value!r}')
        return value


def parameter_table(*specs: NodeParameter) -> dict[str, NodeParameter]:
    """``{name: spec}`` of one node's parameters."""
    return {s.name: s for s in specs}


COMMON = (
    NodeParameter('scenario', '', 'scenario YAML file (path)'),
    NodeParameter('speed', 0.0, 'vehicle speed override, m/s (0 = the scenario speed)', 0.0, 1000.0),
    NodeParameter('overrides', [], "scenario overrides 'dotted.key=value', as vbi-twin --set"),
    NodeParameter('peer_timeout', 15.0, 'wall time to wait for the other nodes at start-up, s', 0.1, 600.0),
    NodeParameter('step_timeout', 2.0, 'wall time to wait for a peer within one step before declaring it lost, s',
                  0.01, 600.0),
    NodeParameter('exchange', 'flexibility', 'contact exchange: flexibility (one round trip per step) or iterate '
                  '(fixed-point iteration over DDS)', choices=('flexibility', 'iterate')),
    NodeParameter('exit_when_done', True, 'leave spin after the crossing (co-simulation); false keeps the node up'),
    NodeParameter('diagnostics_period', 0.5, 'wall period of /diagnostics, s', 0.01, 60.0),
    NodeParameter('session', '', 'id of one twin run, shared by its nodes and carried by the lock-step and the '
                  'summary; messages of another session are ignored (empty = accept any)'),
    NodeParameter('block_steps', 0, 'steps per bridge-vehicle round trip (0 = the largest block within '
                  'max_latency)', 0, 100_000),
    NodeParameter('max_latency', 0.02, 'live latency bound that sets the default block: (n - 1)·dt + 5 ms <= it, s',
                  0.0, 60.0),
    NodeParameter('trigger', '', "live: '' starts the crossing at once; 'auto' (vehicle events detected in the "
                  "external IMUs) or a topic of stamped messages (entry instants) starts one crossing per event"),
    NodeParameter('max_events', 0, 'live with a trigger: stop after this many events (0 = run until stopped)',
                  0, 1_000_000),
    NodeParameter('event_tail', 5.0, 'live with a trigger: free vibration after each crossing, compared too, s',
                  0.0, 3600.0),
)

#: Bridge and vehicle: each holds the start for the listed topics it publishes (the vehicle by subscribing to
#: bridge/crossing_start only then), the bridge for the others too.
AWAIT_SUBSCRIBERS = NodeParameter(
    'await_subscribers', [], "hold step 0 until each of these topics (relative: under the twin's namespace) has "
    'a subscriber, so a recorder or dashboard started first gets the whole crossing (outputs nobody '
    'subscribes to are not sent)')

BRIDGE = parameter_table(
    *COMMON,
    NodeParameter('realtime', False, 'live twin: run on ROS time (the wall clock, or /clock with use_sim_time), '
                  'stamp the outputs in it and publish no /clock'),
    NodeParameter('realtime_factor', 1.0, 'simulated seconds per wall second when realtime', 0.01, 1000.0),
    NodeParameter('publish_clock', True, 'publish /clock (false when a replayed bag owns /clock)'),
    NodeParameter('wait_for_monitor', True, 'hold step 0 until monitor_node subscribes to bridge/state_batch'),
    AWAIT_SUBSCRIBERS,
    NodeParameter('clock_decimation', 10, 'publish /clock every N steps (and at the last step)', 1, 1_000_000),
    NodeParameter('state_decimation', 10, 'publish contact_state and modal_state every N steps', 1, 1_000_000),
    NodeParameter('field_decimation', 50, 'publish the deck field every N steps', 1, 1_000_000),
    NodeParameter('imu_decimation', 10, 'publish the virtual IMUs every N steps', 1, 1_000_000),
    NodeParameter('batch_steps', 100, 'steps per bridge/state_batch message (every step is in one batch)',
                  1, 100_000),
)

VEHICLE = parameter_table(
    *COMMON,
    AWAIT_SUBSCRIBERS,
    NodeParameter('position_horizon', 100, 'steps of contact points announced per vehicle/wheel_positions message',
                  1, 100_000),
    NodeParameter('output_decimation', 10, 'publish vehicle/position and vehicle/imu every N steps', 1, 1_000_000),
    NodeParameter('iterate_tol', 1e-10, 'iterate exchange: relative convergence tolerance on the contact force',
                  1e-15, 1e-2),
    NodeParameter('iterate_max', 50, 'iterate exchange: maximum iterations per step', 1, 10_000),
    NodeParameter('iterate_relax', 0.5, 'iterate exchange: relaxation of the fixed-point update', 1e-3, 1.0),
)

MONITOR = parameter_table(
    *COMMON,
    NodeParameter('daf_points', [], "points of the running DAF: 'reference' (the scenario's DAF reference "
                  "point) and/or sensor names (empty = all)"),
    NodeParameter('daf_warn', 1.3, 'running DAF at or above which the level is WARN', 0.0, 100.0, dynamic=True),
    NodeParameter('daf_error', 1.6, 'running DAF at or above which the level is ERROR', 0.0, 100.0, dynamic=True),
    NodeParameter('stale_warn', 0.25, 'input lag (simulation s, or wall s without messages) for WARN', 0.0, 600.0,
                  dynamic=True),
    NodeParameter('stale_error', 1.0, 'input lag (simulation s, or wall s without messages) for ERROR', 0.0, 600.0,
                  dynamic=True),
    NodeParameter('mismatch_warn', 0.3, 'model-measurement NRMSE (rms error / rms measured) for WARN', 0.0, 1e3,
                  dynamic=True),
    NodeParameter('mismatch_error', 0.6, 'model-measurement NRMSE for ERROR', 0.0, 1e3, dynamic=True),
    NodeParameter('external_imu_topics', [], 'external (measured or replayed) sensor_msgs/Imu topics'),
    NodeParameter('external_imu_sensors', [], 'scenario sensor name of each external IMU topic (same order)'),
    NodeParameter('external_time_offset', 0.0, 'subtracted from external stamps to get twin time, s', -1e10, 1e10),
    NodeParameter('wait_for_external', False, 'start the twin (subscribe to bridge/state_batch, which the bridge '
                  'waits for) once every external IMU topic has a publisher (a replay); at most peer_timeout / 2'),
    NodeParameter('external_gravity', 9.80665, 'gravity on z in the external IMUs (REP 145), m/s²', 0.0, 20.0,
                  dynamic=True),
    NodeParameter('summary_path', '', 'end-of-crossing summary JSON file (empty = none)', dynamic=True),
    NodeParameter('history_path', '', 'end-of-crossing NPZ of the received histories (empty = none)', dynamic=True),
    NodeParameter('plot_path', '', 'end-of-crossing plot PNG file (empty = none)', dynamic=True),
    NodeParameter('record_bag', '', 'record twin outputs and external sensors to this rosbag2 directory'),
    NodeParameter('oma_window_s', 0.0, 'live OMA of the external IMUs over this rolling window, s (0 = off)', 0.0,
                  86400.0),
    NodeParameter('oma_step_s', 60.0, 'live OMA: a window analysed every this many s of stream', 1.0, 86400.0),
    NodeParameter('oma_rate_hz', 100.0, 'live OMA: the grid the external IMUs are resampled to, Hz', 1.0, 10000.0),
    NodeParameter('oma_reference', '', 'live OMA health: a track --chart frequencies --json output (empty: modes '
                  'only, level OK)'),
    NodeParameter('events_path', '', 'live with a trigger: append-only event log, one JSON line per vehicle '
                  '(empty = none)'),
)

THRESHOLD_PAIRS = (('daf_warn', 'daf_error'), ('stale_warn', 'stale_error'), ('mismatch_warn', 'mismatch_error'))


def check_thresholds(values: Mapping[str, ParamValue]) -> None:
    """The monitor's cross-field rule: each WARN threshold must not exceed its ERROR threshold (FieldError
    naming the WARN one)."""
    for lo, hi in THRESHOLD_PAIRS:
        if values[lo] > values[hi]:
            raise FieldError(f'monitor_node.{lo}', f'must be <= {hi} ({values[hi]:g}), got {values[lo]:g}')

REPLAY = parameter_table(
    NodeParameter('bag', '', 'rosbag2 directory or file to replay'),
    NodeParameter('rate_factor', 1.0, 'bag seconds per wall second', 0.001, 1000.0),
    NodeParameter('prefix', 'replay', 'namespace prefix of the re-published topics'),
    NodeParameter('publish_clock', False, 'publish /clock = bag time'),
    NodeParameter('start_delay', 0.0, 'wall time to wait before the first message, s', 0.0, 600.0),
    NodeParameter('skip', 0.0, 'bag seconds to skip from the start (e.g. to the crossing start)', 0.0, 1e9),
    NodeParameter('wait_for_subscribers', True, 'start when the wait_topics have subscribers (the monitor)'),
    NodeParameter('wait_topics', [], 'bag topics that must have a subscriber first (empty: any bridge/imu topic)'),
    NodeParameter('peer_timeout', 30.0, 'wall time to wait for those subscribers, s', 0.0, 600.0),
    NodeParameter('follow_crossing_start', False, 'start with the twin: at the stamp of its bridge/crossing_start '
                  '(ROS time; seen late, what is already due is sent at once, so bag and twin stay side by side)'),
    NodeParameter('session', '', "the twin's session id: crossing starts of another session are ignored"),
    NodeParameter('exit_when_done', True, 'leave spin after the last message'),
)

#: The parameter table of each twin node, by node name.
NODE_SPECS: dict[str, dict[str, NodeParameter]] = {
    'bridge_node': BRIDGE, 'vehicle_node': VEHICLE, 'monitor_node': MONITOR, 'replay_node': REPLAY,
}
#: Parameters every node also accepts (rclpy's own).
ROS_BUILTIN = {'use_sim_time': False, 'start_type_description_service': True}


def declare(node: Node, specs: Mapping[str, NodeParameter],
            cross_check: Callable[[Mapping[str, ParamValue]], None] | None = None) -> dict[str, ParamValue]:
    """Declare every spec on ``node``; return the values (kept current for the ``dynamic`` ones).

    Raises FieldError naming ``<node>.<name>`` on a bad value from the command line or a params file, or
    from ``cross_check(values)`` (rules between parameters). Runtime sets are checked by the same specs
    and ``cross_check`` (refused with the reason); read-only ones are refused by rclpy (``Trying to set a
    read-only parameter``).
    """
    values: dict[str, ParamValue] = {}
    where = f'{node.get_name()}.'
    _integers_as_doubles(node, specs)
    for spec in specs.values():
        try:
            if isinstance(spec.default, list):
                # rclpy infers an empty list as a byte array: declare the type, then give the empty value
                param = node.declare_parameter(spec.name, Parameter.Type.STRING_ARRAY,
                                               ParameterDescriptor(description=spec.description))
                if param.type_ == Parameter.Type.NOT_SET:
                    node.set_parameters([Parameter(spec.name, Parameter.Type.STRING_ARRAY, [])])
                node.set_descriptor(spec.name, spec.descriptor())
                value = node.get_parameter(spec.name).value
            else:
                value = node.declare_parameter(spec.name, spec.default, spec.descriptor()).value
        except ParameterException as exc:
            found = re.search(r'value: ([^:]+)', str(exc)) or re.search(r"to '([^']*)'", str(exc))
            got = f', got {found.group(1).strip()}' if found else ''
            raise FieldError(f'{where}{spec.name}', f'must be {spec.allowed()}{got}') from None
        values[spec.name] = spec.check(value, where)
    if cross_check is not None:
        cross_check(values)

    def on_set(params: list[Parameter]) -> SetParametersResult:
        proposed = dict(values)
        try:
            for p in params:
                if p.name in specs:
                    proposed[p.name] = specs[p.name].check(p.value, where)
            if cross_check is not None:
                cross_check(proposed)
        except FieldError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def after_set(params: list[Parameter]) -> None:
        for p in params:
            if p.name in specs and specs[p.name].dynamic:
                values[p.name] = specs[p.name].check(p.value, where)

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(after_set)
    return values


def string_list(values: Sequence[str]) -> list[str]:
    """Strip and drop empty entries of a string-array parameter."""
    return [v.strip() for v in values if v.strip()]


def external_imus(values: Mapping[str, Any], sensors: Mapping[str, object]) -> list[tuple[str, str]]:
    """(topic, sensor) pairs of the monitor's ``external_imu_topics`` / ``external_imu_sensors``; FieldError
    when the lists differ in length or name a sensor the scenario does not have."""
    topics = string_list(values['external_imu_topics'])
    names = string_list(values['external_imu_sensors'])
    if len(topics) != len(names):
        raise FieldError('monitor_node.external_imu_sensors',
                         f'needs one sensor per external topic ({len(topics)}), got {len(names)}')
    bad = [s for s in names if s not in sensors]
    if bad:
        raise FieldError('monitor_node.external_imu_sensors',
                         f'unknown sensor(s) {bad}; scenario sensors: {sorted(sensors)}')
    return list(zip(topics, names, strict=True))


# --------------------------------------------------------------------------------------------------
# params files

def node_name_pattern(section: str) -> re.Pattern[str]:
    """The fully qualified node names a params-file section applies to, as rcl reads the key.

    A key without a leading ``/`` is under the root namespace; ``**`` stands for any number of
    namespace levels (``/**`` is every node) and ``*`` for exactly one name.
    """
    key = section if section.startswith('/') else '/' + section
    parts = []
    for token in key.strip('/').split('/'):
        if token == '**':
            parts.append(r'(?:/[^/]+)*')
        elif token == '*':
            parts.append(r'/[^/]+')
        else:
            parts.append('/' + re.escape(token))
    return re.compile('^' + ''.join(parts) + '$')


def fully_qualified(namespace: str, node_name: str) -> str:
    """``/ns/node`` (``/node`` under the root namespace)."""
    ns = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{ns}/{node_name}'


def _sections(data: Mapping[Any, Any], prefix: str = '') -> Iterator[tuple[str, Any]]:
    """(node key, ros__parameters body) of a params file, nested namespace mappings flattened."""
    for key, body in data.items():
        name = f'{prefix}/{str(key).strip("/")}' if prefix else str(key)
        if isinstance(body, Mapping) and 'ros__parameters' in body:
            extra = sorted(set(body) - {'ros__parameters'})
            if extra:
                raise FieldError(name, f'unexpected keys {extra} beside ros__parameters')
            yield name, body['ros__parameters']
        elif isinstance(body, Mapping) and body:
            yield from _sections(body, name)
        else:
            raise FieldError(name, 'must map to ros__parameters (a node section) or to node sections (a namespace)')


def _flatten(params: Mapping[Any, Any], prefix: str = '') -> Iterator[tuple[str, Any]]:
    """Parameter names as rcl flattens nested mappings (``a: {b: 1}`` is ``a.b``)."""
    for key, value in params.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            yield from _flatten(value, name + '.')
        else:
            yield name, value


def read_params_file(path: str | Path) -> list[tuple[str, dict[str, Any]]]:
    """The sections of a ROS 2 params file in order: ``[(node key, {parameter: value})]``."""
    path = Path(path)
    text = read_text(path, 'params_file', 'params')
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' (line {mark.line + 1})' if mark is not None else ''
        raise FieldError('params_file', f'{path} is not valid YAML{where}') from None
    if data is None:
        return []
    if not isinstance(data, Mapping):
        raise FieldError('params_file', f'{path}: top level must map node names to ros__parameters')
    out = []
    for key, body in _sections(data):
        if body is None:
            body = {}
        if not isinstance(body, Mapping):
            raise FieldError(key, 'ros__parameters must be a mapping of parameter names to values')
        out.append((key, dict(_flatten(body))))
    return out


@dataclass(frozen=True)
class ParamsFileCheck:
    """What a params file gives the twin nodes under one namespace.

    ``values``: ``{node: {name: value}}`` as rcl gives them to the node (below);
    ``not_applied``: sections naming a twin node that do not apply under this namespace (rcl reads
    ``monitor_node:`` as ``/monitor_node``), e.g. sections for another twin.
    """

    values: dict[str, dict[str, ParamValue]]
    not_applied: tuple[str, ...]


def check_params_file(path: str | Path, namespace: str = '/',
                      nodes: Sequence[str] = ('bridge_node', 'vehicle_node', 'monitor_node')) -> ParamsFileCheck:
    """Validate a params file for the twin nodes under ``namespace``.

    rcl keeps one entry per section key, in order of first appearance, and applies every entry that
    matches a node in that order, so the later entry wins (``-p name:=value`` joins the ``/**`` entry).
    A section must name a twin node (by name or wildcard); a section for a twin node in another
    namespace is valid (it may be for another twin) and listed in ``not_applied``. Every parameter of a
    section must be a parameter of a node it addresses, with a value in range. Raises FieldError naming
    ``section.name``.
    """
    known = set(NODE_SPECS)
    merged: dict[str, dict[str, Any]] = {}      # rcl's entries: one per node key, in order of first appearance
    for key, params in read_params_file(path):
        leaf = key.rstrip('/').rsplit('/', 1)[-1]
        if leaf not in ('*', '**') and leaf not in known:
            raise FieldError(key, f'unknown node, expected one of {sorted(known)} (or a wildcard)')
        addressed = [n for n in NODE_SPECS if leaf in ('*', '**') or leaf == n]
        for name, value in params.items():
            if name in ROS_BUILTIN:
                continue
            owners = [n for n in addressed if name in NODE_SPECS[n]]
            if not owners:
                allowed = sorted(set().union(*(NODE_SPECS[n] for n in addressed)) | set(ROS_BUILTIN))
                raise FieldError(f'{key}.{name}', f'unknown parameter, expected one of {allowed}')
            for owner in owners:
                NODE_SPECS[owner][name].check(value, f'{key}.')
        merged.setdefault('/' + key.lstrip('/'), {}).update(params)
    values: dict[str, dict[str, ParamValue]] = {n: {} for n in nodes}
    not_applied = []
    for key, params in merged.items():
        matched = [n for n in nodes if node_name_pattern(key).match(fully_qualified(namespace, n))]
        if not matched and key.rsplit('/', 1)[-1] in nodes:
            not_applied.append(key)
        for node in matched:
            for name, value in params.items():
                if name in NODE_SPECS[node] or name in ROS_BUILTIN:
                    values[node][name] = value
    return ParamsFileCheck(values, tuple(not_applied))


def write_params_file(path: str | Path, namespace: str, values: Mapping[str, Mapping[str, ParamValue]]) -> Path:
    """Write ``values`` as a params file with one fully qualified section per node (atomically).

    Empty string arrays are left out (rcl cannot read an empty YAML sequence; the default is empty).
    """
    from vbi_twin.atomic import atomic_write_text

    doc = {fully_qualified(namespace, node): {'ros__parameters': {
        k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in params.items()
        if not (isinstance(v, (list, tuple)) and not v)}}
        for node, params in values.items()}
    return atomic_write_text(path, yaml.dump(doc, Dumper=_QuotedStringDumper, sort_keys=False))


class _QuotedStringDumper(yaml.SafeDumper):
    """A YAML dumper that single-quotes every string value, so rcl never reads a string such as a
    session id ``064014e7`` or ``12345678`` as a number (rcl's YAML typing differs from PyYAML's)."""


def _quoted_string(dumper: yaml.SafeDumper, value: str) -> yaml.ScalarNode:
    return dumper.represent_scalar('tag:yaml.org,2002:str', value, style="'")


_QuotedStringDumper.add_representer(str, _quoted_string)


def _integers_as_doubles(node: Node, specs: Mapping[str, NodeParameter]) -> None:
    """A YAML or command-line integer given for a double parameter (``daf_warn: 1``) taken as that double:
    rcl types ``1`` as an integer, and rclpy would refuse it for a parameter declared double."""
    overrides = getattr(node, '_parameter_overrides', None)
    if not isinstance(overrides, dict):
        return
    for spec in specs.values():
        given = overrides.get(spec.name)
        if isinstance(spec.default, float) and given is not None and given.type_ == Parameter.Type.INTEGER:
            overrides[spec.name] = Parameter(spec.name, Parameter.Type.DOUBLE, float(given.value))
