"""Building model objects from a validated scenario, and running one crossing.

``build(scenario)`` makes the FE beam (or reads imported modes), the modal basis, the mode selection
(MPS over a moving-force pre-run, an explicit list, or all), then the crossing: the vehicles, their
paths, the duration, the time step and the road. ``with_traffic(built, scenario)`` redoes only the
crossing part for a scenario that differs in its vehicles or road (a sweep row), by the same steps.
``run(built)`` simulates the crossing and derives the
quasi-static response, the DAF at the reference point and the DAF / DAC / corrected-DAF field along
the deck (definitions in ``vbi_twin.model.response``). Bad input raises
:class:`vbi_twin.errors.FieldError` naming the scenario field (the model's own FieldErrors re-prefixed
with ``within``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml

from ..errors import FieldError
from ..model import jit
from ..model import response as resp
from ..model import vehicles as veh
from ..model.beam import BeamModel, Section, Support, build_beam
from ..model.coupling import SimulationResult, Traffic, segments, simulate
from ..model.gauges import DeckGauges
from ..model.influence import static_influence_lines
from ..model.kinematics import VehiclePath, crossing_duration
from ..model.modes import Damping, ModalBasis, modal_analysis
from ..model.roughness import RoadProfile, iso8608_profile, profile_from_file, smooth_profile
from .memory import CrossingSize, MemoryEstimate, check_memory, estimate_memory, modal_analysis_bytes
from .road_file import check_road_coverage
from .schema import BeamSpec, ImportedSpec, Scenario, VehicleSpec, deck_problems
from .yaml_input import describe_yaml_error

__all__ = ['MAX_STEPS', 'BuiltScenario', 'CrossingOutcome', 'FieldResponse', 'build', 'mode_participation',
           'moving_force_pre_run', 'run', 'vehicle_model', 'with_traffic']

MAX_STEPS = 5_000_000          # steps of one crossing; more is a scenario error (memory)
DEFAULT_STEPS_PER_PERIOD = 20.0
PRE_RUN_MAX_STEPS = 20_000     # the moving-force pre-run for MPS uses at most this many (PIM is exact per step)

_VEHICLE_FACTORIES = {
    'moving_force': veh.moving_forces,
    'sprung_mass': veh.sprung_mass,
    'quarter_car': veh.quarter_car,
    'half_car_massless': veh.half_car_massless,
    'half_car': veh.half_car,
    'full_car_3dof': veh.full_car_3dof,
    'full_car_7dof': veh.full_car_7dof,
    'truck': veh.truck,
    'tractor_semitrailer': veh.tractor_semitrailer,
    'lab_vehicle': veh.lab_vehicle,
}


@dataclass
class BuiltScenario:
    """Model objects of one scenario, ready to simulate (see docs/ARCHITECTURE.md)."""

    scenario: Scenario
    beam: BeamModel | None                  # None for imported modes
    all_modes: ModalBasis                   # every computed / imported mode
    bridge: ModalBasis                      # the selected modes
    selected: np.ndarray                    # 0-based indices of ``bridge`` in ``all_modes``
    traffic: Traffic
    static: Any                             # static flexibility: .at(x_load, y_load) -> (n_load, n_out)
    static_points: np.ndarray               # (n_out, 2) x, y of the flexibility's outputs
    dt: float
    duration: float
    gravity: float
    sensors: dict[str, tuple[float, float]]     # the IMUs (kind imu): name -> (x, y) m
    daf_point: tuple[float, float]          # (x, y) m, the DAF reference point (daf.x/y or mid longest span)
    deck_length: float
    half_width: float                       # m, lateral extent of the deck grid (|y| <= half_width)
    field_x: np.ndarray                     # deck points of the DAF field (nodes + reference point), m
    participation: resp.Participation | None = None   # MPS pre-run (selection mps) over all modes
    pre_run: SimulationResult | None = None           # the moving-force pre-run (selection mps)
    memory: MemoryEstimate | None = None              # estimated peak memory of the build and the crossing
    timings: dict[str, float] = field(default_factory=dict)
    gauges: DeckGauges | None = None                  # strain gauges and displacement sensors (None: none)

    @property
    def vehicle_omega(self) -> np.ndarray:
        """Natural circular frequencies of every vehicle on rigid ground, rad/s."""
        parts = [2 * np.pi * v.frequencies_hz() for v in self.traffic.vehicles]
        return np.concatenate(parts) if parts else np.zeros(0)

    @property
    def n_steps(self) -> int:
        """Number of time steps of the crossing."""
        return int(round(self.duration / self.dt))


@dataclass(frozen=True)
class FieldResponse:
    """DAF field along the deck on line y: peaks (m), DAF (Eq. 12; NaN where no static response),
    DAC (Eq. 13–14, reference = the DAF point) and the corrected DAF (1 + (DAF − 1)·DAC)."""

    x: np.ndarray
    y: float
    max_dynamic: np.ndarray
    max_static: np.ndarray
    daf: np.ndarray
    dac: np.ndarray
    corrected_daf: np.ndarray
    mpn: np.ndarray                  # (m,) MPN of the selected modes over the field points


@dataclass
class CrossingOutcome:
    """One simulated crossing and its DAF at the reference point and along the deck."""

    built: BuiltScenario
    result: SimulationResult
    daf: float
    max_dynamic_m: float
    max_static_m: float
    field: FieldResponse
    static_history: np.ndarray       # (nt,) quasi-static displacement at the reference point, m
    dynamic_history: np.ndarray      # (nt,) dynamic displacement at the reference point, m
    timings: dict[str, float]
    history_t: np.ndarray | None = None     # times of the two histories (s); None: result.t
    streamed: dict[str, Any] | None = None  # a streamed run (result None): its running 'coupling' statistics,
    #                                         'sensors' peaks and 'n_steps' (scenario/streamed.py)

    def sensor_peaks(self) -> dict[str, dict[str, Any]]:
        """Largest |displacement| (m) and |acceleration| (m/s², gravity excluded) at each IMU (sampled); the
        largest |value| of each strain gauge (m/m, ``max_abs_strain``) and displacement sensor (m)."""
        if self.result is None:
            return self.streamed['sensors']
        peaks = SensorPeaks(self.built)
        for sl in crossing_segments(self.built, self.result.t.size):
            seg = segment_of(self.result, sl)
            peaks.fold(sensor_histories(self.built, seg), gauge_values(self.built, seg))
        return peaks.values()

    def gauge_history(self) -> np.ndarray:
        """(nt, n_gauges) strain (m/m) / displacement (m) at the strain gauges and displacement sensors,
        the omitted modes' static share included (``model.gauges``); (nt, 0) without any. Evaluated on
        the pieces of ``crossing_segments``, as a streamed crossing evaluates them."""
        if self.built.gauges is None:
            return np.zeros((self.result.t.size, 0))
        return np.concatenate([gauge_values(self.built, segment_of(self.result, sl))
                               for sl in crossing_segments(self.built, self.result.t.size)])

    @property
    def daf_reason(self) -> str | None:
        """Why the DAF is undefined (None when it is a number)."""
        if math.isfinite(self.daf):
            return None
        x, y = self.built.daf_point
        return (f'no quasi-static deflection at the reference point (daf.x = {x:g} m, y = {y:g} m: a support), so '
                'the DAF (Eq. 12, dynamic over static peak) and the DAC field relative to it are undefined; put '
                'daf.x inside a span')

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (plain floats / lists; NaN as None; ``daf_reason`` says why the DAF is None)."""
        built, res = self.built, self.result
        if res is None:
            coupling, n_steps = self.streamed['coupling'], self.streamed['n_steps']
        else:
            stats = res.iteration_stats()
            coupling = {'method': res.method, 'iterations_mean': stats['mean'],
                        'iterations_max': int(stats['max']),
                        'not_converged_steps': int(stats['not_converged_steps']),
                        'lift_off_steps': res.lift_off_steps, 'converged': bool(res.converged)}
            n_steps = int(res.t.size - 1)
        return {
            'scenario': built.scenario.name,
            'speed_m_s': [v.speed for v in built.scenario.vehicles],
            'direction': [v.direction for v in built.scenario.vehicles],
            'daf': self.daf,
            'daf_reason': self.daf_reason,
            'max_dynamic_m': self.max_dynamic_m,
            'max_static_m': self.max_static_m,
            'reference_point_m': list(built.daf_point),
            'n_modes': int(built.bridge.n_modes),
            'modes_selected': [int(i) + 1 for i in built.selected],
            'frequencies_hz': _floats(built.bridge.frequencies_hz),
            'dt_s': built.dt,
            'duration_s': built.duration,
            'n_steps': n_steps,
            'coupling': coupling,
            'sensors': self.sensor_peaks(),
            'field': {'x_m': _floats(self.field.x), 'daf': _floats(self.field.daf),
                      'dac': _floats(self.field.dac), 'corrected_daf': _floats(self.field.corrected_daf),
                      'max_corrected_daf': _nanmax(self.field.corrected_daf)},
            'timing_s': {k: round(v, 6) for k, v in {**built.timings, **self.timings}.items()},
        }


HISTORY_BYTES = 32 * 2**20    # scratch of the sensor and vehicle histories evaluated at once


def crossing_segments(built: BuiltScenario, nt: int) -> list[slice]:
    """The sample segments the engine fills in turn (``coupling.segments``), each cut in pieces whose
    per-sample histories (sensors, contacts, vehicle DOFs) take at most HISTORY_BYTES: the histories and the
    sensor peaks are evaluated on these, so a whole crossing and a streamed one give the same numbers bit
    for bit."""
    vehicle = built.traffic.combined
    n_gauges = built.gauges.n if built.gauges is not None else 0
    columns = 4 + 3 * len(built.sensors) + n_gauges * (1 + 4 * vehicle.n_contacts) + 2 * vehicle.n_contacts \
        + 3 * vehicle.n_dof         # a gauge's static share takes (contacts × gauges) scratch per row
    rows = max(1, HISTORY_BYTES // (4 * 8 * columns))
    return [slice(lo, min(seg.stop, lo + rows))
            for seg in segments(nt, 1, vehicle.n_contacts, built.bridge.n_modes)
            for lo in range(seg.start, seg.stop, rows)]


def segment_of(result: SimulationResult, sl: slice) -> SimulationResult:
    """Samples ``sl`` of a crossing's result (views)."""
    per_sample = ('t', 'xi', 'xi_dot', 'xi_ddot', 'vehicle_d', 'vehicle_v', 'vehicle_a', 'contact_x',
                  'contact_speed', 'contact_force', 'contact_deck_w', 'on_deck', 'iterations')
    return dataclasses.replace(result, **{name: getattr(result, name)[sl] for name in per_sample})


def sensor_histories(built: BuiltScenario, seg: SimulationResult) -> dict[str, tuple[np.ndarray, ...]]:
    """Displacement (m), velocity (m/s) and acceleration (m/s², gravity excluded) at each sensor over a
    segment of a crossing."""
    return {name: (seg.displacement([x], y)[:, 0], seg.velocity([x], y)[:, 0], seg.acceleration([x], y)[:, 0])
            for name, (x, y) in built.sensors.items()}


def gauge_values(built: BuiltScenario, seg: SimulationResult) -> np.ndarray:
    """(rows, n_gauges) strain (m/m) / displacement (m) at the strain gauges and displacement sensors over a
    segment of a crossing ((rows, 0) without any)."""
    if built.gauges is None:
        return np.zeros((seg.t.size, 0))
    return built.gauges.values(seg.xi, seg.contact_x, seg.contact_y, seg.contact_force)


class SensorPeaks:
    """Running largest |displacement| and |acceleration| at each IMU and largest |value| at each gauge,
    segment by segment."""

    def __init__(self, built: BuiltScenario) -> None:
        self.sensors, self.gauges = built.sensors, built.gauges
        self.peaks = {name: [0.0, 0.0] for name in built.sensors}
        self.gauge_peaks = np.zeros(built.gauges.n if built.gauges is not None else 0)

    def fold(self, histories: dict[str, tuple[np.ndarray, ...]], gauges: np.ndarray) -> None:
        """Fold one segment's :func:`sensor_histories` and :func:`gauge_values` in."""
        for name, (w, _, a) in histories.items():
            peak = self.peaks[name]
            peak[0] = max(peak[0], float(np.max(np.abs(w))))
            peak[1] = max(peak[1], float(np.max(np.abs(a))))
        if gauges.size:
            self.gauge_peaks = np.maximum(self.gauge_peaks, np.max(np.abs(gauges), axis=0))

    def values(self) -> dict[str, dict[str, Any]]:
        """The peaks as :meth:`CrossingOutcome.sensor_peaks` reports them."""
        peaks: dict[str, dict[str, Any]] = {
            name: {'kind': 'imu', 'x_m': x, 'y_m': y, 'max_abs_displacement_m': self.peaks[name][0],
                   'max_abs_acceleration_m_s2': self.peaks[name][1]}
            for name, (x, y) in self.sensors.items()}
        gauges = self.gauges
        if gauges is not None:
            for j, name in enumerate(gauges.names):
                entry: dict[str, Any] = {'kind': str(gauges.kind[j]), 'x_m': float(gauges.x[j]),
                                         'y_m': float(gauges.y[j])}
                if gauges.kind[j] == 'strain':
                    entry.update(z_m=float(gauges.z[j]), max_abs_strain=float(self.gauge_peaks[j]))
                else:
                    entry['max_abs_displacement_m'] = float(self.gauge_peaks[j])
                peaks[name] = entry
        return peaks


def _floats(values: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else float(v) for v in np.asarray(values, float).ravel()]


def _nanmax(values: np.ndarray) -> float | None:
    finite = np.asarray(values, float)
    finite = finite[np.isfinite(finite)]
    return float(finite.max()) if finite.size else None


# --------------------------------------------------------------------------------------------------
# bridge

def beam_model(spec: BeamSpec) -> BeamModel:
    """The FE beam of a scenario's ``bridge`` (type beam); bad values raise FieldError naming the field."""
    one_section = all(s == spec.sections[0] for s in spec.sections)   # given once for all spans

    def section_key(i: int) -> str:
        return 'bridge.section' if one_section else f'bridge.section[{i}]'

    sections = []
    for i, s in enumerate(spec.sections):
        try:
            sections.append(Section(E=s.E, G=s.G, A=s.A, I=s.I, J=s.J, rho=s.rho, width=s.width, I_polar=s.I_polar))
        except FieldError as exc:
            raise exc.within(section_key(i)) from None
    ends = np.concatenate([[0.0], np.cumsum(spec.spans)])
    supports = [Support(x=float(ends[i]), kind=s.kind, k_rot=s.k_rot, k_vert=s.k_vert)
                for i, s in enumerate(spec.supports)]
    points = list(spec.point_masses)
    try:
        return build_beam(list(spec.spans), list(spec.elements_per_span), sections, supports, points,
                          added_mass=list(spec.added_mass), e_scale=spec.e_scale, torsion=spec.torsion)
    except FieldError as exc:
        if exc.field.startswith('sections['):                 # the scenario key is bridge.section
            index, _, rest = exc.field[len('sections['):].partition(']')
            raise FieldError(section_key(int(index)) + rest, exc.message) from None
        raise exc.within('bridge') from None


def _damping(scenario: Scenario) -> Damping:
    d = scenario.modes.damping
    if d.type == 'none':
        return Damping.none()
    if d.type == 'rayleigh':
        return Damping.rayleigh(d.ratios[0], d.ratios[1], d.modes, mode_kind=d.mode_kind)
    if d.type == 'rayleigh_coefficients':
        return Damping.rayleigh_ab(d.alpha, d.beta)
    return Damping.modal(d.ratios)


def _beam_modes(scenario: Scenario, beam: BeamModel) -> ModalBasis:
    count = scenario.modes.count
    assert count is not None
    if count > beam.n_dof - 1:
        raise FieldError('modes.count', f'must be <= {beam.n_dof - 1} for this beam ({beam.n_dof} free DOFs; '
                                           f'got {count}); refine bridge.elements_per_span')
    check_memory(MemoryEstimate({'modal analysis': {'modal analysis': modal_analysis_bytes(beam.n_dof, count)}}),
                 scenario.simulation.memory_limit_gb)
    try:
        return modal_analysis(beam, count, _damping(scenario))
    except np.linalg.LinAlgError:
        raise FieldError('bridge.supports', 'the beam is (nearly) a mechanism: its stiffness matrix is singular '
                                            'to working precision; stiffen the support springs (k_vert, k_rot) '
                                            'or add a pinned support') from None
    except FieldError as exc:
        raise exc.within('modes') from None


def _check_damping_ratios(scenario: Scenario, basis: ModalBasis) -> None:
    """Refuse negative modal damping (a Rayleigh fit through two ratios can give it to other modes):
    those modes would grow without bound."""
    negative = np.flatnonzero(np.asarray(basis.zeta) < 0)
    if negative.size:
        k = int(negative[0])
        d = scenario.modes.damping
        ratios = ', '.join(f'{r:g}' for r in d.ratios)
        raise FieldError('modes.damping', f'gives mode {k + 1} ({basis.frequencies_hz[k]:.4g} Hz) the damping ratio '
                                          f'{basis.zeta[k]:.3g} < 0 ({d.type} with ratios {ratios}); '
                                          'choose ratios whose fit stays >= 0 for every mode')


def _imported_modes(scenario: Scenario) -> tuple[ModalBasis, float, float, tuple[float, float]]:
    """(modes, deck length, deck half-width, default reference point) from an imported-modes file.

    The reference point defaults to the middle of the longest span (spans from the file's support_x,
    else the whole deck) on the centreline line y = 0 (clamped into the file's lateral lines).
    """
    from .modes_file import load_modes

    spec = scenario.bridge
    assert isinstance(spec, ImportedSpec)
    d = scenario.modes.damping
    try:
        basis = load_modes(spec.file, None if d.type == 'file' else _damping(scenario))
    except FieldError as exc:
        if exc.field.startswith('damping'):
            raise exc.within('modes') from None
        cause = exc.__cause__
        text = f'{spec.file}: {describe_yaml_error(cause)}' if isinstance(cause, yaml.YAMLError) else str(exc)
        raise FieldError('bridge.file', text) from None
    count = scenario.modes.count
    if count is not None:
        if count > basis.n_modes:
            raise FieldError('modes.count', f'must be <= {basis.n_modes}, the modes in {spec.file.name} '
                                               f'(got {count})')
        basis = basis.select(range(count))
    shapes = basis.shapes
    node_x = np.asarray(shapes.node_x, float)
    ends = np.asarray(getattr(shapes, 'support_x', (node_x[0], node_x[-1])), float)
    k = int(np.argmax(np.diff(ends)))
    line_y = np.asarray(getattr(shapes, 'line_y', (0.0,)), float)
    half_width = float(np.max(np.abs(line_y)))
    y_ref = float(np.clip(0.0, line_y.min(), line_y.max()))
    return basis, float(node_x[-1]), half_width, (float(0.5 * (ends[k] + ends[k + 1])), y_ref)


# --------------------------------------------------------------------------------------------------
# traffic

def vehicle_model(spec: VehicleSpec, index: int, gravity: float) -> veh.VehicleModel:
    """The model of a scenario vehicle (its path keys unused); the factory's FieldErrors named vehicles[index]."""
    factory = _VEHICLE_FACTORIES[spec.type]
    kwargs: dict[str, Any] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.params.items()}
    if spec.type != 'moving_force':
        kwargs['gravity'] = gravity
    try:
        return factory(**kwargs, name=spec.name)
    except FieldError as exc:
        if exc.field.split('[')[0] in spec.params:
            raise exc.within(f'vehicles[{index}]') from None
        raise FieldError(f'vehicles[{index}]', str(exc)) from None


_PATH_FIELDS = {'x0': 'entry_x', 't_start': 'entry_time'}   # VehiclePath field -> scenario vehicle key


def _models_and_paths(scenario: Scenario, deck_length: float, half_width: float
                      ) -> tuple[list[veh.VehicleModel], list[VehiclePath]]:
    """Each vehicle's model and its path along the deck (contacts checked to lie within the deck width)."""
    models, paths = [], []
    for i, spec in enumerate(scenario.vehicles):
        model = vehicle_model(spec, i, scenario.simulation.gravity)
        wheel_y = spec.y + model.contact_y * (-1.0 if spec.direction == 'reverse' else 1.0)
        if np.any(np.abs(wheel_y) > half_width + 1e-12):
            raise FieldError(f'vehicles[{i}].y', f'puts a contact at y = {wheel_y[np.argmax(np.abs(wheel_y))]:g} m, '
                                                   f'off the deck [{-half_width:g}, {half_width:g}] m '
                                                   f'(got y = {spec.y:g})')
        sign = -1.0 if spec.direction == 'reverse' else 1.0
        x0 = spec.entry_x_on(deck_length) - sign * float(np.max(model.contact_x))
        try:
            path = VehiclePath(x0=x0, speed=spec.speed, accel=spec.accel, y=spec.y, t_start=spec.entry_time,
                               direction=spec.direction)
        except FieldError as exc:
            name = _PATH_FIELDS.get(exc.field, exc.field)
            raise FieldError(f'vehicles[{i}].{name}', exc.message) from None
        models.append(model)
        paths.append(path)
    return models, paths


def _duration(scenario: Scenario, models: list[veh.VehicleModel], paths: list[VehiclePath],
              deck_length: float) -> float:
    """The crossing's duration, s: the scenario's, or until the last contact leaves the deck."""
    if scenario.simulation.duration is not None:
        return scenario.simulation.duration
    ends = []
    for i, (model, path) in enumerate(zip(models, paths, strict=True)):
        try:
            ends.append(crossing_duration(path, model.contact_x, deck_length))
        except FieldError:
            raise FieldError(f'vehicles[{i}].accel', f'the vehicle stops on the deck (accel {path.accel:g} m/s²); '
                                                       'give simulation.duration explicitly') from None
    return float(max(ends))


def _road(scenario: Scenario, models: list[veh.VehicleModel], paths: list[VehiclePath], duration: float,
          deck_length: float) -> RoadProfile:
    spec = scenario.road
    if spec.type == 'smooth':
        return smooth_profile()
    lines = sorted({round(float(p.y + p.sign * y), 9) for m, p in zip(models, paths, strict=True)
                    for y in m.contact_y})
    tracks = list(spec.tracks_y) if spec.tracks_y is not None else (lines if spec.type == 'iso8608' else [0.0])
    if spec.type == 'file':
        if spec.file_info is not None:          # an imported deck's length is known only now
            check_road_coverage(spec.file_info, spec.file.name, deck_length)
        try:
            return profile_from_file(spec.file, tracks, spec.interpolation)
        except FieldError as exc:
            raise FieldError(exc.field, f'{spec.file}: {exc.message}') from None
        except (ValueError, OSError) as exc:
            raise FieldError('road.file', f'{spec.file}: {exc}') from None
    ends = [p.contact_positions(np.array([0.0, duration]), m.contact_x, m.contact_y)[0]
            for m, p in zip(models, paths, strict=True)]
    x_start = min(float(e.min()) for e in ends) - 1.0
    x_end = max(float(e.max()) for e in ends) + 1.0
    return iso8608_profile(spec.road_class, x_start, x_end, spec.seed, tracks, n_min=spec.n_min,
                           n_max=spec.n_max)


# --------------------------------------------------------------------------------------------------
# time step and mode selection

def _time_step(scenario: Scenario, basis: ModalBasis, models: list[veh.VehicleModel]) -> float:
    sim = scenario.simulation
    if sim.dt is not None:
        return sim.dt
    freqs = [basis.frequencies_hz] + [m.frequencies_hz() for m in models]
    f_max = max((float(np.max(f)) for f in freqs if np.size(f)), default=0.0)
    if not f_max > 0:
        raise FieldError('simulation.dt', 'cannot be derived (no positive natural frequency); give dt in s')
    return 1.0 / (f_max * (sim.steps_per_period or DEFAULT_STEPS_PER_PERIOD))


STEPS_PER_VEHICLE_PERIOD_MIN = 8
MIN_STEPS = 10                 # steps of one crossing; fewer cannot resolve it (a scenario error)


def _check_step_count(scenario: Scenario, dt: float, duration: float) -> None:
    """Refuse a crossing of fewer than MIN_STEPS steps of dt (s), naming the field that sets it."""
    n_steps = int(round(duration / dt))
    if n_steps >= MIN_STEPS:
        return
    sim = scenario.simulation
    if sim.dt is not None:
        field, fix = 'simulation.dt', f'use dt <= {duration / MIN_STEPS:.3g} s'
    elif sim.duration is not None:
        field, fix = 'simulation.duration', f'use a duration >= {MIN_STEPS * dt:.3g} s'
    else:
        fastest = max(range(len(scenario.vehicles)), key=lambda i: scenario.vehicles[i].speed)
        field, fix = f'vehicles[{fastest}].speed', 'a slower vehicle, or a larger simulation.steps_per_period'
    raise FieldError(field, f'the crossing lasts {duration:.3g} s, {n_steps} step(s) of dt = {dt:.3g} s; '
                               f'at least {MIN_STEPS} are needed ({fix})')


def _warn_coarse_step(dt: float, models: Sequence[veh.VehicleModel], paths: Sequence[VehiclePath],
                      duration: float, node_x: np.ndarray) -> None:
    """Refuse (fewer than 2 steps per vehicle period: the coupled step is unstable) or warn (fewer than 8;
    a wheel crossing more than one element per step) when dt cannot resolve the coupling: PIM is exact for
    every bridge mode at any step, but the contact forces vary linearly within a step."""
    f_vehicle = max((float(np.max(m.frequencies_hz(), initial=0.0)) for m in models), default=0.0)
    if f_vehicle > 0 and dt * f_vehicle > 0.5:
        # the coupled step (contact forces linear within the step) is unstable below 2 steps per period
        raise FieldError('simulation.dt', f'must be <= {0.5 / f_vehicle:.4g} s (half the period of the fastest '
                                             f'vehicle mode, {f_vehicle:.3g} Hz) for a stable coupled step '
                                             f'(got {dt:g} s)')
    if f_vehicle > 0 and dt * f_vehicle > 1.0 / STEPS_PER_VEHICLE_PERIOD_MIN:
        warnings.warn(f'simulation.dt = {dt:g} s resolves the fastest vehicle mode ({f_vehicle:.3g} Hz) with only '
                      f'{1 / (dt * f_vehicle):.1f} steps per period (use <= {1 / (8 * f_vehicle):.3g} s)',
                      RuntimeWarning, stacklevel=3)
    h = float(np.min(np.diff(node_x))) if node_x.size > 1 else np.inf
    v_max = max((float(np.max(np.abs(p.velocity(np.array([0.0, duration]))))) for p in paths), default=0.0)
    if v_max * dt > h:
        warnings.warn(f'simulation.dt = {dt:g} s: a wheel crosses {v_max * dt / h:.1f} deck elements per step; '
                      'the contact load is interpolated linearly across the step', RuntimeWarning, stacklevel=3)


def _check_deck(scenario: Scenario, deck_length: float, half_width: float) -> None:
    """Raise the first of :func:`deck_problems` (sensors, DAF point, vehicle entries and lines on the deck)."""
    problems = deck_problems(scenario, deck_length, half_width)
    if problems:
        raise problems[0]


def _vehicles_and_duration(scenario: Scenario, deck_length: float, half_width: float
                           ) -> tuple[list[veh.VehicleModel], list[VehiclePath], float]:
    """Crossing step 1: the vehicle models, their paths and the duration (s)."""
    _check_deck(scenario, deck_length, half_width)
    models, paths = _models_and_paths(scenario, deck_length, half_width)
    return models, paths, _duration(scenario, models, paths, deck_length)


def _time_step_and_traffic(scenario: Scenario, bridge: ModalBasis, models: list[veh.VehicleModel],
                           paths: list[VehiclePath], duration: float, deck_length: float, beam: BeamModel | None,
                           all_modes: ModalBasis, streamed: bool = False) -> tuple[float, Traffic, MemoryEstimate]:
    """Crossing step 2: the time step over the selected modes (refused below MIN_STEPS or past MAX_STEPS
    steps, or below 2 steps per vehicle period; warned when coarse), the memory estimate (refused above
    simulation.memory_limit_gb) and the traffic on its road."""
    dt = _time_step(scenario, bridge, models)
    _check_step_count(scenario, dt, duration)
    n_steps = int(round(duration / dt))
    if n_steps > MAX_STEPS:
        raise FieldError('simulation.dt', f'gives {n_steps} steps for {duration:g} s; at most {MAX_STEPS} '
                                          f'(use a larger dt, fewer steps_per_period or a higher speed; '
                                          f'got dt = {dt:g} s)')
    memory = estimate_memory(_crossing_size(scenario, beam, all_modes, bridge, models, duration, dt), streamed)
    check_memory(memory, scenario.simulation.memory_limit_gb, dt_given=scenario.simulation.dt is not None)
    road = _road(scenario, models, paths, duration, deck_length)
    _warn_coarse_step(dt, models, paths, duration, np.asarray(bridge.shapes.node_x, float))
    return dt, Traffic(tuple(models), tuple(paths), road), memory


def with_traffic(built: BuiltScenario, scenario: Scenario) -> BuiltScenario:
    """``built`` with the vehicles, paths, duration, time step and road of ``scenario``, keeping its bridge,
    modes, mode selection and static flexibility: for a scenario that differs from ``built.scenario`` in
    its vehicles or road only (a sweep row). Same checks and steps as :func:`build`, without the modal
    analysis and the pre-run."""
    models, paths, duration = _vehicles_and_duration(scenario, built.deck_length, built.half_width)
    dt, traffic, memory = _time_step_and_traffic(scenario, built.bridge, models, paths, duration, built.deck_length,
                                                 built.beam, built.all_modes)
    return dataclasses.replace(built, scenario=scenario, traffic=traffic, dt=float(dt), duration=float(duration),
                               memory=memory, timings={})


def _deck_grid(basis: ModalBasis, half_width: float) -> np.ndarray:
    """(3·n_nodes, m) unity-scaled ordinates on the centreline and both deck edges (the lines of an
    imported grid)."""
    shapes = basis.shapes
    lines = getattr(shapes, 'line_y', None)
    ys = list(np.asarray(lines, float)) if lines is not None else [0.0, half_width, -half_width]
    return np.vstack([shapes.node_values(float(y)) for y in ys])


def _pre_run_dt(scenario: Scenario, basis: ModalBasis, duration: float) -> float:
    """Time step (s) of the moving-force pre-run: the scenario's rule, but at least duration / PRE_RUN_MAX_STEPS."""
    return max(_time_step(scenario, basis, []), duration / PRE_RUN_MAX_STEPS)


def _crossing_size(scenario: Scenario, beam: BeamModel | None, all_modes: ModalBasis, bridge: ModalBasis | None,
                   models: Sequence[veh.VehicleModel], duration: float, dt: float | None) -> CrossingSize:
    """The sizes the memory estimate needs; before the mode selection (bridge None) only the pre-run's."""
    contacts = sum(m.n_contacts for m in models)
    node_x = np.asarray(all_modes.shapes.node_x, float)
    road = scenario.road
    road_samples = 0
    if road.type == 'iso8608':          # sampled over the travelled length (model/roughness.py)
        travelled = duration * max(v.speed for v in scenario.vehicles) + float(node_x[-1] - node_x[0]) + 2.0
        road_samples = int(travelled / min(0.05, 1 / (20 * road.n_max))) * len(road.tracks_y or (0,) * contacts)
    pre_run = scenario.modes.selection == 'mps' and bridge is None
    return CrossingSize(
        n_dof=beam.n_dof if beam is not None else 0, n_modes_all=all_modes.n_modes,
        n_modes=bridge.n_modes if bridge is not None else 0,
        n_samples=int(round(duration / dt)) + 1 if dt else 0, n_contacts=contacts,
        n_states=2 * sum(m.n_dof for m in models), n_points=node_x.size + 2 if dt else 0,
        n_sensors=len(scenario.sensors),
        pre_run_samples=int(round(duration / _pre_run_dt(scenario, all_modes, duration))) + 1 if pre_run else 0,
        road_samples=road_samples if dt else 0)


def moving_force_pre_run(scenario: Scenario, basis: ModalBasis, models: Sequence[veh.VehicleModel],
                         paths: Sequence[VehiclePath], duration: float) -> SimulationResult:
    """Each vehicle replaced by its static contact loads moving along its own path, over ``basis``.

    The step is the scenario's (dt or steps_per_period on the fastest mode), but at least
    duration / PRE_RUN_MAX_STEPS: PIM is exact per step for the piecewise-linear load.
    """
    forces = [veh.moving_forces(m.static_load, m.contact_x, m.contact_y, name=f'{m.name}_forces') for m in models]
    pre = Traffic(tuple(forces), tuple(paths), smooth_profile())
    dt = _pre_run_dt(scenario, basis, duration)
    sim = scenario.simulation
    return simulate(basis, pre, dt, duration, tol=sim.tol, max_iter=sim.max_iter)


def _select_modes(scenario: Scenario, basis: ModalBasis, pre_run: SimulationResult | None, half_width: float
                  ) -> tuple[np.ndarray, resp.Participation | None]:
    """Indices of the kept modes (MPS threshold over the pre-run, an explicit list, or all) and the MPS."""
    ms = scenario.modes
    if ms.selection == 'all':
        return np.arange(basis.n_modes), None
    if ms.selection == 'list':
        bad = [k + 1 for k in ms.explicit if k >= basis.n_modes]
        if bad:
            raise FieldError('modes.list', f'mode numbers must be in [1, {basis.n_modes}] (got {bad})')
        return np.asarray(sorted(ms.explicit)), None
    assert pre_run is not None
    try:
        part = resp.modal_participation(pre_run.xi, _deck_grid(basis, half_width))
    except ValueError:          # no load ever on the deck: nothing to select by
        raise FieldError('simulation.duration', 'no vehicle is on the deck during the crossing (check entry_time, '
                                                   'entry_x and duration)') from None
    return resp.select_modes(part.mps, ms.threshold), part


def mode_participation(built: BuiltScenario, mpn_range: tuple[float, float] | None = None
                       ) -> dict[str, np.ndarray]:
    """MPS over the deck grid and MPN at the DAF reference point for every mode of ``built.all_modes``,
    from the moving-force pre-run (run here when the selection did not need it); with ``mpn_range``
    (x0, x1 in m) also MPN over the deck-grid nodes in that part of the deck (Eq. 8's chosen node set)."""
    pre = built.pre_run
    if pre is None:
        pre = moving_force_pre_run(built.scenario, built.all_modes, built.traffic.vehicles, built.traffic.paths,
                                   built.duration)
    half_width = built.half_width
    grid = _deck_grid(built.all_modes, half_width)
    mps = resp.modal_participation(pre.xi, grid).mps
    x_ref, y_ref = built.daf_point
    at_ref = built.all_modes.shapes.values(np.array([x_ref]), np.array([y_ref]))
    out = {'mps': mps, 'mpn_reference': resp.modal_participation(pre.xi, at_ref).mpn,
           'cumulative_mps': np.cumsum(mps)}
    if mpn_range is not None:
        x0, x1 = (float(v) for v in mpn_range)
        node_x = np.asarray(built.all_modes.shapes.node_x, float)
        lines = grid.shape[0] // node_x.size
        in_range = np.tile((node_x >= x0) & (node_x <= x1), lines)
        if not np.any(in_range):
            raise FieldError('--mpn-range', f'no deck node in [{x0:g}, {x1:g}] m (deck: 0 to {node_x[-1]:g} m)')
        out['mpn_range'] = resp.modal_participation(pre.xi, grid, node_set=np.flatnonzero(in_range)).mpn
    return out


# --------------------------------------------------------------------------------------------------

def static_flexibility(beam: BeamModel | None, all_modes: ModalBasis, points: np.ndarray) -> Any:
    """Static flexibility (``.at(x_load, y_load) -> (n_load, n_out)``, m/N) at output points (n, 2) m: FE
    influence lines for a built-in beam, the modal sum over every computed mode for imported modes."""
    if beam is not None:
        return static_influence_lines(beam, points[:, 0], points[:, 1])
    return resp.ModalStaticFlexibility(all_modes, points[:, 0], points[:, 1])


def reference_point_only(built: Any) -> Any:
    """``built`` with its static flexibility cut down to the DAF reference point (the first of
    ``static_points``): a sweep needs the DAF there only, and the quasi-static response of every field
    point costs more than the rest of a small crossing. Same numbers as the full flexibility's column."""
    static = built.static
    fields = {f.name for f in dataclasses.fields(static)} if dataclasses.is_dataclass(static) else set()
    if not {'x_out', 'y_out'} <= fields:
        return built
    cut = {'x_out': static.x_out[:1], 'y_out': static.y_out[:1]}
    if 'U' in fields:
        cut['U'] = static.U[:, :1]
    return dataclasses.replace(built, static=dataclasses.replace(static, **cut),
                               static_points=built.static_points[:1])


def load_built(scenario: str | os.PathLike[str], speed: float | None = None, overrides: Sequence[str] = ()
               ) -> BuiltScenario:
    """Load and build a scenario file (FieldError on bad input); ``speed`` (m/s) puts every vehicle at it,
    None keeps the scenario's speeds. The one loader of the commands and the nodes."""
    from .loader import load_scenario
    from .overrides import speed_override
    if not str(scenario):
        raise FieldError('scenario', 'required: the path of a scenario YAML file')
    speed_set = [speed_override(speed)] if speed is not None else []
    return build(load_scenario(scenario, speed_set + list(overrides)))


def build(scenario: Scenario, streamed: bool = False) -> BuiltScenario:
    """Model objects of ``scenario`` (its speeds are its vehicles'; ``--speed`` is an override applied
    before validation, see ``vbi_twin.scenario.speed_override``). ``streamed``: the crossing will be run
    by ``scenario.streamed.run_streamed`` (the memory estimate and its limit count one segment of the
    histories, not the whole)."""
    t0 = time.perf_counter()
    beam: BeamModel | None = None
    if isinstance(scenario.bridge, BeamSpec):
        beam = beam_model(scenario.bridge)
        all_modes = _beam_modes(scenario, beam)
        deck_length = beam.length
        half_width = beam.width / 2
        ends = beam.span_ends
        k = int(np.argmax(np.diff(ends)))
        default_ref = (float(0.5 * (ends[k] + ends[k + 1])), 0.0)
    else:
        all_modes, deck_length, half_width, default_ref = _imported_modes(scenario)
    _check_damping_ratios(scenario, all_modes)
    t1 = time.perf_counter()

    models, paths, duration = _vehicles_and_duration(scenario, deck_length, half_width)
    _check_step_count(scenario, _time_step(scenario, all_modes, models), duration)   # a bound before the pre-run
    check_memory(estimate_memory(_crossing_size(scenario, beam, all_modes, None, models, duration, None)),
                 scenario.simulation.memory_limit_gb)
    ref = (scenario.daf.x if scenario.daf.x is not None else default_ref[0],
           scenario.daf.y if scenario.daf.y is not None else default_ref[1])
    pre_run = (moving_force_pre_run(scenario, all_modes, models, paths, duration)
               if scenario.modes.selection == 'mps' else None)
    selected, participation = _select_modes(scenario, all_modes, pre_run, half_width)
    bridge = all_modes.select(selected)
    t2 = time.perf_counter()
    dt, traffic, memory = _time_step_and_traffic(scenario, bridge, models, paths, duration, deck_length, beam,
                                                 all_modes, streamed)

    node_x = np.asarray(bridge.shapes.node_x, float)
    field_x = np.unique(np.concatenate([node_x, [ref[0]]]))
    points = np.column_stack([np.concatenate([[ref[0]], field_x]), np.full(field_x.size + 1, ref[1])])
    static = static_flexibility(beam, all_modes, points)
    t3 = time.perf_counter()
    vehicle = traffic.combined       # how the crossing's kernels run (the nodes step it): model/jit.py
    jit.plan(jit.crossing_work(int(round(duration / dt)), vehicle.n_contacts, bridge.n_modes, 2 * vehicle.n_dof))
    return BuiltScenario(
        scenario=scenario, beam=beam, all_modes=all_modes, bridge=bridge, selected=np.asarray(selected),
        traffic=traffic, static=static, static_points=points, dt=float(dt), duration=float(duration),
        gravity=scenario.simulation.gravity,
        sensors={s.name: (s.x, s.y) for s in scenario.sensors if s.kind == 'imu'},
        gauges=deck_gauges(scenario, bridge, all_modes, beam),
        daf_point=(float(ref[0]), float(ref[1])), deck_length=float(deck_length),
        half_width=float(half_width), field_x=field_x,
        participation=participation, pre_run=pre_run, memory=memory,
        timings={'modal_analysis': t1 - t0, 'mode_selection': t2 - t1, 'build_rest': t3 - t2},
    )


def deck_gauges(scenario: Scenario, bridge: ModalBasis, all_modes: ModalBasis, beam: BeamModel | None
                ) -> DeckGauges | None:
    """The scenario's strain gauges and displacement sensors on the retained modes (None without any)."""
    specs = [s for s in scenario.sensors if s.kind != 'imu']
    if not specs:
        return None
    return DeckGauges.build([s.name for s in specs], [s.kind for s in specs], [s.x for s in specs],
                            [s.y for s in specs], [s.z for s in specs], bridge, all_modes, beam)


def run(built: BuiltScenario, progress: bool = False) -> CrossingOutcome:
    """Simulate the crossing, then the quasi-static response, DAF at the reference point and the field."""
    sim = built.scenario.simulation
    t0 = time.perf_counter()
    result = simulate(built.bridge, built.traffic, built.dt, built.duration, method=sim.method, tol=sim.tol,
                      max_iter=sim.max_iter, relax=sim.relax, progress=progress)
    t1 = time.perf_counter()
    pts = built.static_points
    point = resp.point_response(result, built.static, pts[:, 0], pts[:, 1], history_points=1)
    x_ref, y_ref = built.daf_point
    dynamic_history = point.history[:, 0]  # modal + static share of the omitted modes, as the DAF uses
    n_out = pts.shape[0]
    static_history = np.concatenate([resp.quasi_static_response(built.static, built.traffic, result.t[b])[:, 0]
                                     for b in resp.time_blocks(result.t.size, 8 * n_out * 8)])

    field_x = built.field_x
    y_field = float(pts[0, 1])
    part = resp.modal_participation(result.xi, built.bridge.shapes.values(field_x, np.full(field_x.size, y_field)))
    amplitude = resp.displacement_amplitude(part.mpn_field, built.bridge.modal_mass, built.bridge.omega,
                                            built.vehicle_omega, built.bridge.zeta)
    ref_index = int(np.argmin(np.abs(field_x - x_ref)))
    dac = resp.dac(amplitude, ref_index)
    field_daf = point.daf[1:]
    t2 = time.perf_counter()
    return CrossingOutcome(
        built=built, result=result, daf=float(point.daf[0]), max_dynamic_m=float(point.max_dynamic[0]),
        max_static_m=float(point.max_static[0]),
        field=FieldResponse(x=field_x, y=y_field, max_dynamic=point.max_dynamic[1:],
                            max_static=point.max_static[1:], daf=field_daf, dac=dac,
                            corrected_daf=resp.corrected_daf(field_daf, dac), mpn=part.mpn),
        static_history=static_history, dynamic_history=dynamic_history,
        timings={'simulate': t1 - t0, 'post': t2 - t1},
    )
