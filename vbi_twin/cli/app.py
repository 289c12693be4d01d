"""The ``vbi-twin`` command line: simulate, modes, validate, demo (+ groups registered by other modules).

Exit codes: 0 ok, 2 bad input (scenario, parameters, bag), 1 runtime failure. ``--json`` prints exactly
one JSON object on stdout; logs and progress go to stderr. Bad input prints one line
``error: <field>: <message>`` and no traceback (``VBI_TWIN_TRACEBACK=1`` shows it).

The one error mapping (:func:`exit_code`): :class:`vbi_twin.errors.FieldError` (bad input: a scenario field,
an option, a bag; argparse's own errors too, through :class:`ArgumentParser`) exits 2; anything else (a
plain ``ValueError`` from numpy included) is a runtime failure, exit 1, one line; SIGINT 130.

Other command groups live beside their code: each of ``vbi_twin.cli.sweep``,
``vbi_twin.cli.bags`` and ``vbi_twin.cli.twin`` defines ``register(subparsers)``, whose parsers
``set_defaults(func=handler)`` with ``handler(args) -> int``. :func:`add_scenario_arguments` and
:func:`scenario_from_args` give them the shared SCENARIO / ``--set`` / ``--json`` handling. A group may
also define ``demo(out_dir: Path) -> dict | None``: ``vbi-twin demo`` calls it after the benchmark and
adds the returned mapping to its summary (``files``: paths it wrote); an exception fails the demo.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import math
import os
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from vbi_twin import __version__
from vbi_twin.config_dir import CONFIG_DIR
from vbi_twin.errors import FieldError
from vbi_twin.scenario import Scenario, load_scenario, speed_override
from vbi_twin.scenario.loader import atomic_write

__all__ = ['PLUGIN_MODULES', 'ArgumentParser', 'add_scenario_arguments', 'build_parser', 'check_outputs', 'exit_code',
           'log', 'main', 'print_json', 'scenario_from_args', 'scenario_overrides']

PLUGIN_MODULES = ('vbi_twin.cli.sweep', 'vbi_twin.cli.bags', 'vbi_twin.cli.twin', 'vbi_twin.cli.track')



# Paper Tab. 3 (reference [29], Lin & Trethewey 1990), the column the project matches (docs/paper.md).
TAB3_SPEEDS = (103.8, 334.8, 502.2, 669.6, 837.1, 1004.5)
TAB3_REFERENCE = {
    'case 1 (undamped)': (1.246, 1.381, 1.582, 1.665, 1.651, 1.590),
    'case 2 (damped)': (1.173, 1.342, 1.535, 1.616, 1.601, 1.550),
}
TAB3_TOLERANCE = {'case 1 (undamped)': 0.005, 'case 2 (damped)': 0.025}   # relative
TAB3_CONFIGS = {'case 1 (undamped)': 'lin_trethewey_1990_undamped.yaml',
                'case 2 (damped)': 'lin_trethewey_1990_damped.yaml'}


# --------------------------------------------------------------------------------------------------
# shared helpers (also for the command groups of other modules)

class ArgumentParser(argparse.ArgumentParser):
    """argparse with the project's error shape: a bad option or value prints one ``error:`` line (no usage
    block) and exits 2. Subparsers get the same class (``add_subparsers`` uses ``type(self)``)."""

    def error(self, message: str) -> NoReturn:   # argparse's hook for every parse error
        text = ' '.join(str(message).split())
        text = re.sub(r'^argument ([^:]+): \1: ', r'\1: ', text)     # "argument --rate: --rate: ..." once
        self.exit(2, f'error: {text} (see {self.prog} --help)\n')


def check_outputs(*paths: str | os.PathLike[str] | None) -> None:
    """Refuse, before any work, an output path that is a directory, pipe or device (FieldError naming it)."""
    from vbi_twin.atomic import check_target
    for path in paths:
        if path is not None:
            check_target(path)


def exit_code(exc: BaseException) -> int:
    """The exit code of an exception that ends a command: 2 bad input (FieldError), 130 SIGINT, else 1."""
    if isinstance(exc, FieldError):
        return 2
    if isinstance(exc, KeyboardInterrupt):
        return 130
    return 1


def error_line(exc: BaseException) -> str:
    """The one ``error:`` line of an exception (a runtime failure names its type)."""
    if isinstance(exc, FieldError):
        text = str(exc)
    elif isinstance(exc, KeyboardInterrupt):
        text = 'interrupted'
    else:
        text = f'{type(exc).__name__}: {exc}'
    return 'error: ' + ' '.join(text.split())

def log(message: str) -> None:
    """A progress / log line on stderr."""
    print(message, file=sys.stderr, flush=True)


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    return value


def print_json(obj: dict[str, Any]) -> None:
    """Exactly one JSON object on stdout (NaN/inf as null)."""
    sys.stdout.write(json.dumps(_json_ready(obj), allow_nan=False) + '\n')
    sys.stdout.flush()


def add_scenario_arguments(parser: argparse.ArgumentParser, json_flag: bool = True) -> None:
    """SCENARIO, --set (repeatable) and --json."""
    parser.add_argument('scenario', metavar='SCENARIO', help='scenario YAML file (see docs/scenario.md)')
    parser.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                        help='override a scenario field, e.g. --set vehicles.0.speed=2.5 (repeatable; '
                             'the value is parsed as YAML)')
    if json_flag:
        parser.add_argument('--json', action='store_true', help='print one JSON object on stdout')


def scenario_overrides(args: argparse.Namespace) -> list[str]:
    """The overrides of the command line: ``--speed V`` (every vehicle, ``vehicles.*.speed=V``) first,
    then each ``--set`` (so ``--set vehicles.0.speed=...`` refines it)."""
    speed = getattr(args, 'speed', None)
    return ([speed_override(speed)] if speed is not None else []) + list(getattr(args, 'overrides', ()))


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The validated scenario named by ``args.scenario`` with ``--speed`` and the ``--set`` overrides applied
    before validation (a bad speed is named ``vehicles[i].speed``, like any field)."""
    return load_scenario(args.scenario, scenario_overrides(args))


# --------------------------------------------------------------------------------------------------
# simulate

def _histories(outcome) -> dict[str, np.ndarray]:
    """Named time histories of one crossing held whole (SI units), as a streamed run writes them."""
    from vbi_twin.scenario.builder import crossing_segments, segment_of
    from vbi_twin.scenario.streamed import history_columns

    parts = [history_columns(outcome.built, segment_of(outcome.result, sl), outcome.dynamic_history[sl],
                             outcome.static_history[sl])
             for sl in crossing_segments(outcome.built, outcome.result.t.size)]
    return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}


def _npz_extra(outcome) -> dict[str, np.ndarray]:
    """The arrays an NPZ holds besides the histories: modes, deck nodes and the DAF field."""
    shapes = outcome.built.bridge.shapes
    return {'frequencies_hz': outcome.built.bridge.frequencies_hz,
            'node_x_m': shapes.node_x, 'mode_shapes_at_nodes': shapes.node_values(),
            'field_x_m': outcome.field.x, 'field_daf': outcome.field.daf,
            'field_corrected_daf': outcome.field.corrected_daf, 'field_dac': outcome.field.dac}


def write_histories(outcome, path: Path) -> Path:
    """Time histories of a crossing held whole to CSV (header with units in the names) or NPZ (plus the
    modal coordinates); ``simulate`` streams the same files (:func:`run_to_file`)."""
    cols = _histories(outcome)
    suffix = path.suffix.lower()
    if suffix == '.csv':
        names = list(cols)
        table = np.column_stack([cols[n] for n in names])
        return atomic_write(path, lambda out: np.savetxt(out, table, delimiter=',', header=','.join(names),
                                                          comments='', fmt='%.10g'))
    if suffix == '.npz':
        extra = {'xi': outcome.result.xi, 'xi_dot': outcome.result.xi_dot, 'xi_ddot': outcome.result.xi_ddot,
                 **_npz_extra(outcome)}
        safe = {k.replace('.', '_'): v for k, v in {**cols, **extra}.items()}
        return atomic_write(path, lambda out: np.savez_compressed(out, **safe))
    raise FieldError('--out', f'must end in .csv or .npz (got {path.name})')


def run_to_file(built, path: Path | None, decimate: int = 1, progress: bool = False):
    """Run the crossing streamed (``scenario.streamed.run_streamed``), its histories at every
    ``decimate``-th step written to ``path`` (.csv or .npz, atomic) as they are computed; the outcome."""
    import tempfile

    from vbi_twin.scenario.streamed import CsvSink, NpzSink, run_streamed

    if path is None:
        return run_streamed(built, decimate=decimate, progress=progress)
    npz = path.suffix.lower() == '.npz'
    done: list[Any] = []

    def writer(handle) -> None:
        with tempfile.TemporaryDirectory(prefix='.histories-', dir=path.parent) as scratch:
            sink = NpzSink(handle, scratch) if npz else CsvSink(handle)
            outcome = run_streamed(built, sink, decimate=decimate, modal=npz, progress=progress)
            sink.close(_npz_extra(outcome) if npz else None)
            done.append(outcome)

    atomic_write(path, writer)
    return done[0]


def _decimate(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'must be an integer >= 1 (got {text!r})') from None
    if not 1 <= value <= 10**9:
        raise argparse.ArgumentTypeError(f'must be in [1, 1e9] (got {text})')
    return value


def _cmd_simulate(args: argparse.Namespace) -> int:
    from vbi_twin.scenario import build

    scenario = scenario_from_args(args)
    check_outputs(args.out, args.plot)
    if args.out is not None and Path(args.out).suffix.lower() not in ('.csv', '.npz'):
        raise FieldError('--out', f'must end in .csv or .npz (got {Path(args.out).name})')
    log(f'building {scenario.name} ...')
    built = build(scenario, streamed=True)
    log(f'{built.bridge.n_modes} modes (of {built.all_modes.n_modes}), dt = {built.dt:.4g} s, '
        f'{built.n_steps} steps, duration {built.duration:.4g} s')
    out = Path(args.out) if args.out is not None else None
    outcome = run_to_file(built, out, args.decimate, progress=not args.json and sys.stderr.isatty())
    summary = outcome.summary()
    if summary['coupling']['lift_off_steps']:
        log(f'warning: a wheel would pull on the deck (contact force < 0, lift-off) in '
            f'{summary["coupling"]["lift_off_steps"]} step(s); the linear model does not separate wheels, '
            'so results there are not physical (rougher road or higher speed than the model supports)')
    if summary['coupling']['not_converged_steps']:
        log(f'warning: the contact iteration did not converge in {summary["coupling"]["not_converged_steps"]} '
            f'step(s) (simulation.tol {scenario.simulation.tol:g}, max_iter {scenario.simulation.max_iter})')
    if out is not None:
        log(f'time histories -> {out}' + (f' (every {args.decimate}th step)' if args.decimate > 1 else ''))
        summary['out'] = str(out)
        summary['decimate'] = args.decimate
    if args.plot is not None:
        from vbi_twin import plots  # matplotlib only when a plot is asked for (start-up time)
        title = f'{scenario.name}: reference point x = {built.daf_point[0]:.4g} m, DAF = {outcome.daf:.4f}'
        path = plots.save_crossing(args.plot, outcome.history_t, outcome.dynamic_history, outcome.static_history,
                                   outcome.field.x, outcome.field.daf, outcome.field.corrected_daf,
                                   outcome.field.dac, built.deck_length, title)
        log(f'plot -> {path}')
        summary['plot'] = str(path)
    if args.json:
        print_json(summary)
    else:
        coupling = summary['coupling']
        print(f'{scenario.name}: speed {", ".join(f"{v:g}" for v in summary["speed_m_s"])} m/s')
        print(f'  DAF at x = {built.daf_point[0]:.4g} m: {outcome.daf:.4f}'
              + (f' ({outcome.daf_reason})' if outcome.daf_reason else ''))
        print(f'  max dynamic deflection {1e3 * outcome.max_dynamic_m:.6g} mm, '
              f'max static {1e3 * outcome.max_static_m:.6g} mm')
        peak = summary['field']['max_corrected_daf']
        print(f'  max corrected DAF along the deck: {"n/a" if peak is None else f"{peak:.4f}"}')
        print(f'  {summary["n_modes"]} modes {summary["modes_selected"]}, dt {built.dt:.4g} s, '
              f'{summary["n_steps"]} steps; coupling iterations mean {coupling["iterations_mean"]:.2f}, '
              f'max {coupling["iterations_max"]}, not converged {coupling["not_converged_steps"]}')
        timing = summary['timing_s']
        print(f'  time: simulate {timing["simulate"]:.3f} s, modes {timing["modal_analysis"]:.3f} s, '
              f'selection {timing["mode_selection"]:.3f} s')
    return 0


# --------------------------------------------------------------------------------------------------
# modes

def _x_range(text: str) -> tuple[float, float]:
    try:
        x0, x1 = (float(v) for v in text.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected X0,X1 in m (got {text!r})') from None
    if not (math.isfinite(x0) and math.isfinite(x1) and 0 <= x0 < x1):
        raise argparse.ArgumentTypeError(f'need 0 <= X0 < X1 (m), got {text!r}')
    return x0, x1


def _cmd_modes(args: argparse.Namespace) -> int:
    from vbi_twin.scenario import build
    from vbi_twin.scenario.builder import mode_participation

    scenario = scenario_from_args(args)
    check_outputs(args.plot)
    built = build(scenario)
    part = mode_participation(built, args.mpn_range)
    basis = built.all_modes
    selected = set(int(i) for i in built.selected)
    rows = [{'mode': r + 1, 'frequency_hz': float(basis.frequencies_hz[r]), 'modal_mass_kg': float(basis.modal_mass[r]),
             'dmx': float(basis.dmx[r]), 'kind': basis.kind[r], 'zeta': float(basis.zeta[r]),
             'mps': float(part['mps'][r]), 'cumulative_mps': float(part['cumulative_mps'][r]),
             'mpn_reference': float(part['mpn_reference'][r]), 'selected': r in selected,
             **({'mpn_range': float(part['mpn_range'][r])} if 'mpn_range' in part else {})}
            for r in range(basis.n_modes)]
    if args.plot is not None:
        from vbi_twin import plots
        path = plots.save_mpn(args.plot, {'MPS (whole deck)': part['mps'],
                                          f'MPN at x = {built.daf_point[0]:.3g} m': part['mpn_reference']},
                              sorted(selected), basis.frequencies_hz, basis.kind,
                              title=f'{scenario.name}: modal participation (moving-force pre-run)')
        log(f'plot -> {path}')
    summary = {'scenario': scenario.name, 'selection': scenario.modes.selection,
               'threshold': scenario.modes.threshold if scenario.modes.selection == 'mps' else None,
               'selected': sorted(r + 1 for r in selected), 'reference_point_m': list(built.daf_point),
               'modes': rows}
    if args.json:
        print_json(summary)
        return 0
    how = {'mps': f'cumulative MPS >= {scenario.modes.threshold:g}', 'all': 'all modes',
           'list': 'explicit list'}[scenario.modes.selection]
    print(f'{scenario.name}: {basis.n_modes} modes, {len(selected)} selected ({how}); '
          f'MPN at x = {built.daf_point[0]:.4g} m; * = selected')
    print(f'{"":1} {"mode":>4} {"f (Hz)":>11} {"modal mass (kg)":>15} {"DMX":>10} {"kind":>8} {"zeta":>7} '
          f'{"MPS %":>8} {"cum. %":>7} {"MPN %":>8}' + (f' {"MPN range %":>11}' if args.mpn_range else ''))
    for row in rows:
        extra = f' {100 * row["mpn_range"]:>11.3f}' if 'mpn_range' in row else ''
        print(f'{"*" if row["selected"] else " "} {row["mode"]:>4} {row["frequency_hz"]:>11.5g} '
              f'{row["modal_mass_kg"]:>15.5g} {row["dmx"]:>10.4g} {row["kind"]:>8} {row["zeta"]:>7.4f} '
              f'{100 * row["mps"]:>8.3f} {100 * row["cumulative_mps"]:>7.2f} {100 * row["mpn_reference"]:>8.3f}'
              + extra)
    return 0


# --------------------------------------------------------------------------------------------------
# validate

def _describe(scenario: Scenario) -> dict[str, Any]:
    bridge = scenario.bridge
    if bridge.type == 'beam':
        text = (f'beam, {len(bridge.spans)} span(s) {list(bridge.spans)} m, '
                f'{sum(bridge.elements_per_span)} elements, supports {[s.kind for s in bridge.supports]}')
    else:
        text = f'imported modes from {bridge.file}'
    ms = scenario.modes
    return {
        'scenario': scenario.name, 'bridge': text,
        'modes': {'count': ms.count, 'selection': ms.selection, 'damping': ms.damping.type},
        'vehicles': [{'name': v.name, 'type': v.type, 'speed_m_s': v.speed, 'y_m': v.y} for v in scenario.vehicles],
        'road': scenario.road.type,
        'sensors': {s.name: [s.x, s.y] for s in scenario.sensors},
    }


def _cmd_validate(args: argparse.Namespace) -> int:
    from vbi_twin.scenario import apply_overrides, find_problems, read_mapping

    path = Path(args.scenario)
    problems = find_problems(apply_overrides(read_mapping(path), args.overrides), path.resolve().parent)
    if problems:
        if args.json:
            print_json({'ok': False, 'problems': [{'field': p.field, 'message': p.message} for p in problems]})
        for problem in problems:
            log(f'error: {problem}')
        return 2
    scenario = scenario_from_args(args)
    built_info: dict[str, Any] = {}
    if not args.no_build:
        from vbi_twin.scenario import build
        built = build(scenario, streamed=True)      # the estimate of simulate, which streams the crossing
        memory = built.memory
        built_info = {'modes_selected': [int(i) + 1 for i in built.selected],
                      'frequencies_hz': built.bridge.frequencies_hz.round(6).tolist(), 'dt_s': built.dt,
                      'duration_s': built.duration, 'n_steps': built.n_steps,
                      'reference_point_m': list(built.daf_point),
                      'memory_estimate_gb': memory.peak_gb, 'memory_limit_gb': scenario.simulation.memory_limit_gb,
                      'memory_parts_gb': {k: v / 1e9 for k, v in memory.parts.items()}}
    info = {'ok': True, **_describe(scenario), **built_info}
    if args.json:
        print_json(info)
        return 0
    print(f'ok: {scenario.name}')
    print(f'  bridge: {info["bridge"]}')
    print(f'  modes: {scenario.modes.count or "all"} computed, selection {scenario.modes.selection}, '
          f'damping {scenario.modes.damping.type}')
    for v in scenario.vehicles:
        print(f'  vehicle {v.name}: {v.type} at {v.speed:g} m/s (accel {v.accel:g} m/s², y {v.y:g} m)')
    sensor_names = ', '.join(s.name for s in scenario.sensors) or 'none'
    print(f'  road: {scenario.road.type}; sensors: {sensor_names}')
    if built_info:
        freqs = ', '.join(f'{f:.4g}' for f in built_info['frequencies_hz'][:6])
        print(f'  selected modes {built_info["modes_selected"]} ({freqs} Hz ...), dt {built_info["dt_s"]:.4g} s, '
              f'{built_info["n_steps"]} steps over {built_info["duration_s"]:.4g} s')
        print(f'  memory: about {built_info["memory_estimate_gb"]:.2g} GB peak (limit '
              f'{built_info["memory_limit_gb"]:g} GB; largest part: {memory.largest})')
    return 0


# --------------------------------------------------------------------------------------------------
# demo

def run_benchmark(speeds: Sequence[float] = TAB3_SPEEDS, config_dir: Path = CONFIG_DIR) -> dict[str, Any]:
    """The paper's Tab. 3: DAF at midspan for both cases at ``speeds``, with the crossings."""
    from vbi_twin.scenario import build, run

    cases: dict[str, Any] = {}
    for case, file in TAB3_CONFIGS.items():
        scenario = load_scenario(config_dir / file)
        outcomes = []
        for v in speeds:
            t0 = time.perf_counter()
            outcome = run(build(load_scenario(config_dir / file, [speed_override(v)])))
            log(f'{case}: v = {v:g} m/s  DAF {outcome.daf:.4f}  ({time.perf_counter() - t0:.2f} s)')
            outcomes.append(outcome)
        cases[case] = {'scenario': scenario.name, 'outcomes': outcomes, 'daf': [o.daf for o in outcomes]}
    return cases


def _cmd_demo(args: argparse.Namespace) -> int:
    from vbi_twin import plots
    from vbi_twin.scenario import build, run

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cases = run_benchmark(TAB3_SPEEDS)
    speeds = list(TAB3_SPEEDS)
    table: dict[str, Any] = {'speeds_m_s': speeds, 'cases': {}}
    all_ok = True
    lines = ['Lin & Trethewey half-vehicle benchmark (paper Tab. 3), DAF at midspan',
             f'{"v (m/s)":>8} | {"case 1":>7} {"ref":>6} {"err %":>6} | {"case 2":>7} {"ref":>6} {"err %":>6}']
    for case, data in cases.items():
        ref = TAB3_REFERENCE[case]
        err = [d / r - 1 for d, r in zip(data['daf'], ref, strict=True)]
        ok = all(abs(e) <= TAB3_TOLERANCE[case] for e in err)
        all_ok &= ok
        table['cases'][case] = {'scenario': data['scenario'], 'daf': data['daf'], 'reference': list(ref),
                                'relative_error': err, 'tolerance': TAB3_TOLERANCE[case], 'within_tolerance': ok}
    c1, c2 = (table['cases'][k] for k in TAB3_REFERENCE)
    for i, v in enumerate(speeds):
        cells = [f'{c["daf"][i]:>7.4f} {c["reference"][i]:>6.3f} {100 * c["relative_error"][i]:>+6.2f}'
                 for c in (c1, c2)]
        lines.append(f'{v:>8.1f} | {cells[0]} | {cells[1]}')
    lines.append(f'tolerance: case 1 {100 * TAB3_TOLERANCE["case 1 (undamped)"]:g} %, '
                 f'case 2 {100 * TAB3_TOLERANCE["case 2 (damped)"]:g} % -> {"PASS" if all_ok else "FAIL"}')

    files = [plots.save_daf_vs_speed(out / 'daf_vs_speed.png', speeds, {f'twin, {k}': v['daf'] for k, v in
                                                                       cases.items()},
                                     {f'Lin & Trethewey, {k}': v for k, v in TAB3_REFERENCE.items()},
                                     title='Half-vehicle benchmark: DAF at midspan (paper Tab. 3)')]
    for case, data in cases.items():
        tag = 'case1' if case.startswith('case 1') else 'case2'
        panels = []
        for v, o in zip(speeds, data['outcomes'], strict=True):
            length = o.built.deck_length
            x_front = o.result.contact_x[:, int(np.argmax(o.built.traffic.combined.contact_x))]
            panels.append({'t': o.result.t, 'dynamic': o.dynamic_history, 'static': o.static_history,
                           'x_axis': x_front / length, 'x_label': 'front contact position x / L',
                           'title': f'v = {v:g} m/s, DAF {o.daf:.3f}'})
        files.append(plots.save_deflection_panels(out / f'deflection_{tag}.png', panels,
                                                  suptitle=f'Midspan deflection, {case}'))
        fastest = data['outcomes'][3]
        files.append(plots.save_daf_field(out / f'daf_field_{tag}.png', fastest.field.x, fastest.field.daf,
                                          fastest.field.corrected_daf, fastest.field.dac, fastest.built.deck_length,
                                          title=f'DAF along the span, {case}, v = {speeds[3]:g} m/s'))
    # the lab case: mode participation and the corrected DAF field (paper Fig. 8, 13)
    from vbi_twin.scenario.builder import mode_participation
    lab = build(load_scenario(CONFIG_DIR / 'lab_beam.yaml'))
    lab_outcome = run(lab)
    part = mode_participation(lab)
    eccentric = mode_participation(build(load_scenario(CONFIG_DIR / 'lab_beam.yaml', ['vehicles.0.y=0.05'])))
    n_show = min(lab.all_modes.n_modes, 15)
    files.append(plots.save_mpn(out / 'lab_mpn.png', {'MPS, centred': part['mps'][:n_show],
                                                      'MPN at midspan, centred': part['mpn_reference'][:n_show],
                                                      'MPS, eccentric (y = 0.05 m)': eccentric['mps'][:n_show]},
                                [i for i in lab.selected if i < n_show], lab.all_modes.frequencies_hz[:n_show],
                                lab.all_modes.kind[:n_show],
                                title='Lab beam: modal participation, moving-force pre-run (cf. paper Fig. 8)'))
    files.append(plots.save_crossing(out / 'lab_crossing.png', lab_outcome.result.t, lab_outcome.dynamic_history,
                                     lab_outcome.static_history, lab_outcome.field.x, lab_outcome.field.daf,
                                     lab_outcome.field.corrected_daf, lab_outcome.field.dac, lab.deck_length,
                                     title=f'Lab beam, 3-DOF vehicle at 0.5 m/s: midspan DAF {lab_outcome.daf:.4f}'))
    table['lab_beam'] = lab_outcome.summary()
    for module in _LOADED_PLUGINS:          # e.g. the ROS twin on the lab beam, when its group provides one
        hook = getattr(module, 'demo', None)
        if callable(hook):
            log(f'demo: {module.__name__} ...')
            part = hook(out)
            if part:
                table.setdefault('plugins', {})[module.__name__] = part
                files.extend(Path(f) for f in part.get('files', ()))
    table['wall_time_s'] = time.perf_counter() - t0
    table['files'] = [str(f) for f in files]
    summary_path = atomic_write(out / 'demo_summary.json',
                                 lambda f: f.write(json.dumps(_json_ready(table), indent=1).encode()))
    if args.json:
        print_json({**table, 'summary_file': str(summary_path)})
    else:
        print('\n'.join(lines))
        print(f'lab beam: midspan DAF {lab_outcome.daf:.4f}, max corrected DAF '
              f'{table["lab_beam"]["field"]["max_corrected_daf"]:.4f}')
        print(f'wrote {len(files)} plots and {summary_path.name} to {out}/ in {table["wall_time_s"]:.1f} s')
    return 0 if all_ok else 1


# --------------------------------------------------------------------------------------------------

_LOADED_PLUGINS: list[Any] = []


def _register_plugins(subparsers) -> None:
    _LOADED_PLUGINS.clear()
    for name in PLUGIN_MODULES:
        if name not in sys.modules:
            try:
                if importlib.util.find_spec(name) is None:
                    continue          # not written yet: silently absent
            except (ModuleNotFoundError, ValueError):
                continue
        try:
            module = importlib.import_module(name)
            module.register(subparsers)
            _LOADED_PLUGINS.append(module)
        except Exception as exc:  # a broken group must not break the other commands
            log(f'warning: {name} not available: {type(exc).__name__}: {exc}')


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser with every command."""
    parser = ArgumentParser(prog='vbi-twin', description='Vehicle–bridge interaction digital twin '
                                     '(modal FE bridge + PIM, vehicles, DAF; ROS 2 nodes; IMU bags).')
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True

    p = sub.add_parser('simulate', help='simulate one crossing: DAF, peaks, histories')
    add_scenario_arguments(p)
    p.add_argument('--speed', type=float, metavar='V',
                   help="speed of every vehicle, m/s: shorthand for --set 'vehicles.*.speed=V'")
    p.add_argument('--plot', metavar='PNG', help='write histories and the DAF field to this PNG')
    p.add_argument('--out', metavar='FILE', help='write time histories to FILE.csv or FILE.npz, streamed as the '
                   'crossing runs (memory does not grow with its length)')
    p.add_argument('--decimate', type=_decimate, default=1, metavar='N',
                   help='write every N-th step to --out (default 1: every step)')
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser('modes', help='frequencies, modal masses, DMX and the MPS/MPN table')
    add_scenario_arguments(p)
    p.add_argument('--speed', type=float, metavar='V',
                   help="speed of every vehicle in the pre-run, m/s (--set 'vehicles.*.speed=V')")
    p.add_argument('--plot', metavar='PNG', help='write the MPN bar chart to this PNG')
    p.add_argument('--mpn-range', type=_x_range, metavar='X0,X1',
                   help='also MPN over the deck nodes with X0 <= x <= X1 (m): Eq. 8 over a chosen part of the deck')
    p.set_defaults(func=_cmd_modes)

    p = sub.add_parser('validate', help='check a scenario file and explain what is wrong (every problem, '
                                        'one line each)')
    add_scenario_arguments(p)
    p.add_argument('--no-build', action='store_true', help='check the file only (no modal analysis)')
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser('demo', help='the paper half-vehicle benchmark (Tab. 3) with plots')
    p.add_argument('--out', default='out/demo', metavar='DIR', help='output folder (default out/demo)')
    p.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    p.set_defaults(func=_cmd_demo)

    _register_plugins(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code (:func:`exit_code`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    traceback_wanted = os.environ.get('VBI_TWIN_TRACEBACK', '') not in ('', '0')
    try:
        return int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as exc:   # one line, the code of its kind
        if traceback_wanted and not isinstance(exc, KeyboardInterrupt):
            raise
        log(error_line(exc))
        return exit_code(exc)


if __name__ == '__main__':
    sys.exit(main())
