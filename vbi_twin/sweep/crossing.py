"""Worker side of a sweep: turn a chunk of rows into crossings, run them as one batch, tabulate.

A row's scenario is the base scenario (file + ``--set`` overrides) with its vehicle variant, its road
(class and derived seed) and its speed applied. Rows of a chunk share bridge and vehicle, so the
bridge modes are computed once and the crossings are stepped together by the batched PIM kernel
(``vbi_twin.model.coupling.simulate_batch``); rows with different time steps form separate batches.
"""

from __future__ import annotations

import copy
import functools
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vbi_twin.errors import FieldError

from .grid import SweepRow
from .runner import ChunkResult, ChunkTask


# -------------------------------------------------------------------------------- scenario variants
# The caches below live as long as a worker process (a Dask worker may serve many sweeps): their keys
# hold the sweep fingerprint (a hash of the files' contents), so an edited file is never served stale.
@functools.lru_cache(maxsize=8)
def _base_mapping(scenario_path: str, overrides: tuple[str, ...], fingerprint: str = '') -> dict[str, Any]:
    """The scenario mapping with the overrides applied (not validated); do not modify it."""
    from vbi_twin.scenario import apply_overrides, read_mapping
    return apply_overrides(read_mapping(scenario_path), overrides)


@functools.lru_cache(maxsize=16)
def _vehicle_file(path: str, fingerprint: str = '') -> tuple[dict[str, Any], ...]:
    import yaml
    try:
        data = yaml.safe_load(Path(path).read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise FieldError('--vehicles', f'{path}: cannot read a vehicle from it ({type(exc).__name__})') \
            from None
    items = data if isinstance(data, list) else [data]
    if not items or not all(isinstance(item, dict) for item in items):
        raise FieldError('--vehicles', f'{path}: must hold a vehicle mapping or a list of them')
    return tuple(items)


def preset_vehicle_types() -> tuple[str, ...]:
    """Vehicle types usable by name alone (every factory parameter has a default)."""
    from vbi_twin.scenario.schema import VEHICLE_PARAMS
    return tuple(name for name, table in VEHICLE_PARAMS.items()
                 if all(spec.default is not ... for spec in table.values()))


def vehicle_variant_names(mapping: dict[str, Any]) -> tuple[str, ...]:
    """Names of the scenario's own vehicles (each can cross alone as a variant)."""
    return tuple(str(v.get('name', f'{v.get("type")}_{i}')) for i, v in enumerate(mapping.get('vehicles', []))
                 if isinstance(v, dict))


def resolve_vehicle(name: str | None, mapping: dict[str, Any], vehicle_files: dict[str, str],
                    fingerprint: str = '') -> list[dict[str, Any]] | None:
    """The vehicles list of a variant (None: keep the scenario's). Raises FieldError if unknown.

    Lookup order: a ``NAME=FILE.yaml`` variant, a vehicle of the scenario by name (it crosses alone),
    a preset vehicle type (e.g. ``lab_vehicle``). Path fields (speed, y, entry) come from the
    scenario's first vehicle unless the variant sets them.
    """
    if name is None:
        return None
    own = [v for v in mapping.get('vehicles', []) if isinstance(v, dict)]
    path_keys = ('direction', 'speed', 'accel', 'y', 'entry_time', 'entry_x')
    template = {k: own[0][k] for k in path_keys if own and k in own[0]}
    if name in vehicle_files:
        items = [dict(template, **item) for item in _vehicle_file(vehicle_files[name], fingerprint)]
        return [dict(item, name=item.get('name', f'{name}_{i}')) for i, item in enumerate(items)]
    names = vehicle_variant_names(mapping)
    if name in names:
        return [copy.deepcopy(own[names.index(name)])]
    if name in preset_vehicle_types():
        return [dict(template, type=name, name=name)]
    raise FieldError('--vehicles', f'unknown vehicle {name!r}; allowed: the scenario\'s vehicles '
                          f'{list(names)}, presets {list(preset_vehicle_types())}, or NAME=FILE.yaml')


def row_mapping(base: dict[str, Any], row: SweepRow, vehicle_files: dict[str, str],
                fingerprint: str = '') -> dict[str, Any]:
    """The scenario mapping of one row (its speed is applied as an override, ``speed_override``)."""
    data = copy.deepcopy(base)
    vehicles = resolve_vehicle(row.vehicle, data, vehicle_files, fingerprint)
    if vehicles is not None:
        data['vehicles'] = vehicles
    road = data.get('road') if isinstance(data.get('road'), dict) else {'type': 'smooth'}
    if row.road_class == 'smooth':
        data['road'] = {'type': 'smooth'}
    elif row.road_class is not None:
        kept = {k: road[k] for k in ('n_min', 'n_max', 'tracks_y') if k in road and road.get('type') == 'iso8608'}
        data['road'] = dict(kept, type='iso8608', **{'class': row.road_class, 'seed': row.profile_seed})
    elif road.get('type') == 'iso8608':
        data['road'] = dict(road, seed=row.profile_seed)
    return data


def road_is_random(base: dict[str, Any]) -> bool:
    road = base.get('road')
    return isinstance(road, dict) and road.get('type') == 'iso8608'


# -------------------------------------------------------------------------------- evaluation
def _row_record(row: SweepRow, scenario_name: str, built: Any, result: Any, response: Any) -> dict[str, Any]:
    iterations = result.iterations[1:]
    return {
        'row_id': row.row_id, 'index': row.index, 'scenario': scenario_name,
        'vehicle': row.vehicle or '', 'road_class': row.road_class or '', 'seed': row.seed,
        'profile_seed': row.profile_seed, 'speed_mps': row.speed,
        'daf': float(response.daf[0]), 'max_dynamic_m': float(response.max_dynamic[0]),
        'max_static_m': float(response.max_static[0]),
        'n_modes': int(built.bridge.omega.size), 'n_steps': int(result.t.size - 1), 'dt_s': float(built.dt),
        'max_iterations': int(abs(iterations).max()) if iterations.size else 0,
    }


@functools.lru_cache(maxsize=4)
def _reference_build(scenario_path: str, overrides: tuple[str, ...], vehicle: str | None,
                     vehicle_files: tuple[tuple[str, str], ...], speed: float, fingerprint: str = '') -> Any:
    """The group's bridge (FE beam, modes, mode selection, static flexibility), built once per worker
    process at the sweep's reference speed and reused by every row of the group."""
    from vbi_twin.scenario import build, scenario_from_mapping, speed_override

    base = _base_mapping(scenario_path, overrides, fingerprint)
    data = copy.deepcopy(base)
    vehicles = resolve_vehicle(vehicle, data, dict(vehicle_files), fingerprint)
    if vehicles is not None:
        data['vehicles'] = vehicles
    data['road'] = {'type': 'smooth'}   # the bridge does not depend on the road
    scenario = scenario_from_mapping(data, base_dir=Path(scenario_path).parent, overrides=[speed_override(speed)])
    return reference_point_only(build(scenario))


def reference_point_only(built: Any) -> Any:
    """``built`` with its static flexibility cut down to the DAF reference point (the first of
    ``static_points``): a sweep needs the DAF there only, and the quasi-static response of every field
    point costs more than the rest of a small crossing. Same numbers as the full flexibility's column."""
    import dataclasses

    static = built.static
    fields = {f.name for f in dataclasses.fields(static)} if dataclasses.is_dataclass(static) else set()
    if not {'x_out', 'y_out'} <= fields:
        return built
    cut = {'x_out': static.x_out[:1], 'y_out': static.y_out[:1]}
    if 'U' in fields:
        cut['U'] = static.U[:, :1]
    return dataclasses.replace(built, static=dataclasses.replace(static, **cut),
                               static_points=built.static_points[:1])


def row_build(reference: Any, scenario: Any) -> Any:
    """``reference`` with the traffic, road, time step and duration of ``scenario`` (the builder's
    ``with_traffic``: the same checks and steps as ``build``, without repeating the modal analysis and
    the mode selection)."""
    from vbi_twin.scenario import with_traffic

    return with_traffic(reference, scenario)


def evaluate_rows(scenario_path: str, overrides: Sequence[str], rows: Sequence[SweepRow],
                  vehicle_files: dict[str, str], reference_speed: float, fingerprint: str = ''
                  ) -> tuple[list[dict[str, Any]], int]:
    """Rows of one (vehicle, road class) group → table records (grid order), Σ mode-steps."""
    from vbi_twin.model.coupling import simulate_batch
    from vbi_twin.model.response import point_response
    from vbi_twin.scenario import scenario_from_mapping, speed_override

    overrides = tuple(overrides)
    files = tuple(sorted(vehicle_files.items()))
    base = _base_mapping(scenario_path, overrides, fingerprint)
    base_dir = Path(scenario_path).parent
    builts = []
    for row in rows:
        try:
            reference = _reference_build(scenario_path, overrides, row.vehicle, files, reference_speed,
                                         fingerprint)
        except FieldError as exc:
            raise FieldError(exc.field, f'{exc.message} (building the bridge at the first speed, '
                                             f'{reference_speed:g} m/s, which sets the mode selection)') from None
        try:
            scenario = scenario_from_mapping(row_mapping(base, row, vehicle_files, fingerprint), base_dir=base_dir,
                                             overrides=[speed_override(row.speed)])
            builts.append(row_build(reference, scenario))
        except FieldError as exc:
            raise FieldError(exc.field, f'{exc.message} (at {row.speed:g} m/s)') from None
    batches: dict[tuple[int, float], list[int]] = {}
    for i, built in enumerate(builts):
        batches.setdefault((id(built.bridge), built.dt), []).append(i)
    records: dict[int, dict[str, Any]] = {}
    mode_steps = 0
    for (_, dt), members in batches.items():
        first = builts[members[0]]
        sim = first.scenario.simulation
        results = simulate_batch(first.bridge, [builts[i].traffic for i in members], dt,
                                 [builts[i].duration for i in members], method=sim.method, tol=sim.tol,
                                 max_iter=sim.max_iter, relax=sim.relax)
        for i, result in zip(members, results, strict=True):
            built = builts[i]
            x, y = built.daf_point
            response = point_response(result, built.static, [x], y)
            records[i] = _row_record(rows[i], built.scenario.name, built, result, response)
            mode_steps += int(built.bridge.omega.size) * int(result.t.size - 1)
    return [records[i] for i in range(len(rows))], mode_steps


def evaluate_chunk(task: ChunkTask) -> ChunkResult:
    """Top-level worker entry (picklable by reference): compute every row of ``task``.

    Bad input met here (e.g. a speed so low that the crossing exceeds the step limit) comes back as
    ``ChunkResult.error`` = (field, message naming the speed), for the caller to report."""

    t0 = time.perf_counter()
    try:
        rows, mode_steps = evaluate_rows(task.scenario_path, task.overrides, task.rows, dict(task.vehicle_files),
                                         task.reference_speed, task.fingerprint)
    except FieldError as exc:
        return ChunkResult(index=task.index, rows=[], compute_s=time.perf_counter() - t0, mode_steps=0,
                           error=(exc.field, exc.message))
    return ChunkResult(index=task.index, rows=rows, compute_s=time.perf_counter() - t0, mode_steps=mode_steps)
