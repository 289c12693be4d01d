"""The scenario schema: typed, validated specifications read from a YAML mapping.

``validate(data, base_dir)`` turns the mapping into a :class:`Scenario` or raises
:class:`FieldError` naming the dotted field and its allowed range. Every field, type, unit, default
and range is documented in ``docs/scenario.md``; keep the two in step.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import FieldError
from .fields import Fields, as_integer, as_number, join, show
from .road_file import RoadFileInfo, check_road_coverage, inspect_road_file

__all__ = [
    'BRIDGE_TYPES', 'DAMPING_TYPES', 'DIRECTIONS', 'ROAD_CLASSES', 'ROAD_INTERPOLATIONS', 'ROAD_TYPES',
    'SELECTION_METHODS', 'SUPPORT_KINDS',
    'VEHICLE_PARAMS', 'VEHICLE_TYPES',
    'BeamSpec', 'DafSpec', 'DampingSpec', 'ImportedSpec', 'ModesSpec', 'ParamSpec', 'PointMassSpec',
    'RoadSpec', 'Scenario', 'SectionSpec', 'SensorSpec', 'SimulationSpec', 'SupportSpec', 'VehicleSpec',
    'deck_problems', 'find_problems', 'validate', 'vehicle_model_params',
]

BRIDGE_TYPES = ('beam', 'imported')
SUPPORT_KINDS = ('pinned', 'roller', 'clamped', 'rotational_spring', 'vertical_spring')
SELECTION_METHODS = ('mps', 'all', 'list')
DAMPING_TYPES = ('none', 'rayleigh', 'rayleigh_coefficients', 'modal', 'file')
ROAD_TYPES = ('smooth', 'iso8608', 'file')
ROAD_INTERPOLATIONS = ('linear', 'pchip', 'cubic')
COUPLING_METHODS = ('newton', 'fixed_point')
ROAD_CLASSES = ('A', 'B', 'C', 'D', 'E', 'F', 'G', 'H')
MODE_KINDS = ('bending', 'torsion')
SENSOR_NAME = re.compile(r'^[a-z][a-z0-9_]*$')
_TOP_KEYS = ('name', 'description', 'bridge', 'modes', 'vehicles', 'road', 'simulation', 'sensors', 'daf')

# Physical ranges (SI), as keyword bounds of Fields.number. Wide enough for any real bridge, vehicle or
# laboratory model; narrow enough that the products the model forms (stiffness / mass, E·I / length³,
# speed × duration, ...) stay far from float overflow and underflow. docs/scenario.md lists them.
RANGES: dict[str, dict[str, float]] = {
    'modulus': {'ge': 1e3, 'le': 1e13},            # Pa: E, G
    'area': {'ge': 1e-8, 'le': 1e4},                # m²
    'second_moment': {'ge': 1e-20, 'le': 1e6},      # m⁴: I, J, I_polar
    'density': {'ge': 1.0, 'le': 1e5},              # kg/m³
    'length': {'ge': 1e-3, 'le': 1e5},              # m: spans, deck width
    'line_mass': {'ge': 0.0, 'le': 1e8},            # kg/m: added mass
    'point_mass': {'gt': 0.0, 'le': 1e10},          # kg
    'scale': {'ge': 1e-6, 'le': 1e6},               # –: e_scale
    'support_stiffness': {'le': 1e15},              # N/m, N·m/rad (with the kind's lower bound)
    'vehicle_mass': {'ge': 1e-6, 'le': 1e8},        # kg
    'vehicle_inertia': {'ge': 1e-12, 'le': 1e10},   # kg·m²
    'vehicle_stiffness': {'ge': 1e-3, 'le': 1e12},  # N/m
    'vehicle_damping': {'ge': 0.0, 'le': 1e10},     # N·s/m
    'vehicle_length': {'ge': 1e-4, 'le': 100.0},    # m: lever arms, half track
    'offset': {'ge': -100.0, 'le': 100.0},          # m: moving-force load offsets
    'load': {'ge': 1e-6, 'le': 1e10},               # N
    'speed': {'ge': 1e-3, 'le': 1e4},               # m/s
    'accel': {'ge': -100.0, 'le': 100.0},           # m/s²
    'time': {'ge': 0.0, 'le': 1e7},                 # s: entry_time
    'duration': {'gt': 0.0, 'le': 1e7},             # s
    'approach': {'ge': -1e5},                       # m: entry_x (and < the deck length)
    'alpha': {'ge': 0.0, 'le': 1e6},                # 1/s
    'beta': {'ge': 0.0, 'le': 1.0},                 # s
}
SEED_MAX = 2**63 - 1


# --------------------------------------------------------------------------------------------------
# specifications (all SI units)

@dataclass(frozen=True)
class SectionSpec:
    """One span's cross-section: E, G (Pa), A (m²), I, J, I_polar (m⁴), rho (kg/m³), width (m)."""

    E: float
    G: float
    A: float
    I: float
    J: float
    rho: float
    width: float
    I_polar: float | None = None


@dataclass(frozen=True)
class SupportSpec:
    """A support at a span end: kind, k_rot (N·m/rad), k_vert (N/m)."""

    kind: str
    k_rot: float = 0.0
    k_vert: float = 0.0


@dataclass(frozen=True)
class PointMassSpec:
    """A non-structural point mass (kg) at deck position x (m), lateral offset y (m)."""

    x: float
    mass: float
    y: float = 0.0


@dataclass(frozen=True)
class BeamSpec:
    """A built-in FE beam (``bridge.type: beam``)."""

    spans: tuple[float, ...]
    elements_per_span: tuple[int, ...]
    sections: tuple[SectionSpec, ...]
    supports: tuple[SupportSpec, ...]
    point_masses: tuple[PointMassSpec, ...] = ()
    added_mass: tuple[float, ...] = ()      # kg/m per span
    e_scale: float = 1.0
    torsion: bool = True
    type: str = 'beam'

    @property
    def length(self) -> float:
        """Deck length, m."""
        return float(sum(self.spans))

    @property
    def width(self) -> float:
        """Largest deck width, m."""
        return max(s.width for s in self.sections)


@dataclass(frozen=True)
class ImportedSpec:
    """Modes imported from a file (``bridge.type: imported``); ``file`` is absolute."""

    file: Path
    type: str = 'imported'


@dataclass(frozen=True)
class DampingSpec:
    """Bridge damping: type none | rayleigh | rayleigh_coefficients | modal | file.

    modes: the two 0-based mode indices of a Rayleigh fit; ratios: their ζ (rayleigh) or one per mode /
    one for all (modal); mode_kind: count Rayleigh modes among this kind only; alpha (1/s), beta (s).
    """

    type: str = 'none'
    modes: tuple[int, int] = (0, 1)
    ratios: tuple[float, ...] = ()
    mode_kind: str | None = None
    alpha: float = 0.0
    beta: float = 0.0


@dataclass(frozen=True)
class ModesSpec:
    """How many modes to compute, which to keep (mps | all | list, 0-based) and their damping."""

    count: int | None
    selection: str
    threshold: float
    explicit: tuple[int, ...]
    damping: DampingSpec


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle: its model type and factory parameters, and its path on the deck.

    direction forward (drives +x) or reverse (drives −x, entering at x = L); speed (m/s, > 0) and accel
    (m/s²) along the direction of travel, y the lateral offset of its centreline (m, + left of the deck),
    entry_time (s) the time at which its front contact is at entry_x (m, deck coordinate; None: the
    entering end, 0 forward and the deck length reverse).
    """

    type: str
    name: str
    params: dict[str, Any]
    speed: float
    accel: float = 0.0
    y: float = 0.0
    entry_time: float = 0.0
    entry_x: float | None = None
    direction: str = 'forward'

    def entry_x_on(self, deck_length: float) -> float:
        """The front contact's deck position at entry_time, m (the entering end when not given)."""
        if self.entry_x is not None:
            return self.entry_x
        return float(deck_length) if self.direction == 'reverse' else 0.0


@dataclass(frozen=True)
class RoadSpec:
    """Road profile: smooth | iso8608 (class A–H, seed, spatial-frequency band n_min..n_max in cycle/m)
    | file (absolute path of a CSV: x, then one elevation column per track, joined by ``interpolation``:
    linear | pchip | cubic); tracks_y (m) the lateral lines of the tracks (None: one per distinct wheel
    line for iso8608, [0] for a file)."""

    type: str = 'smooth'
    road_class: str = 'A'
    seed: int = 0
    file: Path | None = None
    n_min: float = 0.011
    n_max: float = 2.83
    tracks_y: tuple[float, ...] | None = None
    file_info: RoadFileInfo | None = None      # the checked file's x range and columns (type file)
    interpolation: str = 'linear'              # how the file's samples are joined (type file)


@dataclass(frozen=True)
class SimulationSpec:
    """Time stepping: dt (s) or steps per shortest retained period (default 20 when dt is not given),
    duration (s, None = auto: until the last contact leaves the deck), coupling method, tolerance,
    iteration cap and relaxation (fixed_point only), gravity (m/s²), the estimated peak memory allowed (GB)."""

    dt: float | None = None
    steps_per_period: float | None = None
    duration: float | None = None
    method: str = 'newton'
    tol: float = 1e-10
    max_iter: int = 20
    relax: float = 0.5
    gravity: float = 9.80665
    memory_limit_gb: float = 2.0


@dataclass(frozen=True)
class SensorSpec:
    """A deck sensor (virtual IMU / output point): name, x (m), y (m)."""

    name: str
    x: float
    y: float = 0.0


@dataclass(frozen=True)
class DafSpec:
    """DAF reference point: x (m, None = middle of the longest span), y (m, None = centreline 0)."""

    x: float | None = None
    y: float | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``data`` is the mapping it was read from (overrides applied), ``source``
    the file (None when built from a mapping), ``base_dir`` the folder relative paths start from."""

    name: str
    description: str
    bridge: BeamSpec | ImportedSpec
    modes: ModesSpec
    vehicles: tuple[VehicleSpec, ...]
    road: RoadSpec
    simulation: SimulationSpec
    sensors: tuple[SensorSpec, ...]
    daf: DafSpec
    data: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    source: Path | None = None
    base_dir: Path = Path('.')


# --------------------------------------------------------------------------------------------------
# vehicle parameter tables (names and meaning follow vbi_twin.model.vehicles factories)

@dataclass(frozen=True)
class ParamSpec:
    """One factory parameter: unit, bounds (gt/ge, le), shape (None scalar, N fixed length, -1 any length,
    (1, N) scalar or N values) and default (required when missing)."""

    unit: str
    gt: float | None = None
    ge: float | None = None
    le: float | None = None
    shape: int | tuple[int, int] | None = None
    default: Any = ...
    doc: str = ''


def _mass(doc: str = '') -> ParamSpec:
    return ParamSpec('kg', **RANGES['vehicle_mass'], doc=doc)


def _inertia(doc: str = '') -> ParamSpec:
    return ParamSpec('kg·m²', **RANGES['vehicle_inertia'], doc=doc)


def _stiff(shape=None, doc: str = '') -> ParamSpec:
    return ParamSpec('N/m', **RANGES['vehicle_stiffness'], shape=shape, doc=doc)


def _damp(shape=None, default: Any = ..., doc: str = '') -> ParamSpec:
    return ParamSpec('N·s/m', **RANGES['vehicle_damping'], shape=shape, default=default, doc=doc)


def _length(doc: str = '') -> ParamSpec:
    return ParamSpec('m', **RANGES['vehicle_length'], doc=doc)


VEHICLE_PARAMS: dict[str, dict[str, ParamSpec]] = {
    'moving_force': {
        'loads': ParamSpec('N', **RANGES['load'], shape=-1, doc='downward force of each contact'),
        'x_offsets': ParamSpec('m', **RANGES['offset'], shape=-1, default=None,
                               doc='offset of each load ahead of the reference'),
        'y_offsets': ParamSpec('m', **RANGES['offset'], shape=-1, default=None,
                               doc='lateral offset of each load (+ left)'),
    },
    'sprung_mass': {'mass': _mass(), 'k': _stiff(), 'c': _damp(default=0.0)},
    'quarter_car': {
        'sprung': _mass('body mass'), 'unsprung': _mass('wheel mass'), 'k_suspension': _stiff(),
        'c_suspension': _damp(default=0.0), 'k_tyre': _stiff(), 'c_tyre': _damp(default=0.0),
    },
    'half_car_massless': {
        'mass': _mass(), 'pitch_inertia': _inertia(), 'k_rear': _stiff(), 'k_front': _stiff(),
        'a_rear': _length('rear contact behind the centre of mass'),
        'a_front': _length('front contact ahead of the centre of mass'),
        'c_rear': _damp(default=0.0), 'c_front': _damp(default=0.0),
    },
    'half_car': {
        'body_mass': _mass(), 'pitch_inertia': _inertia(),
        'wheel_masses': ParamSpec('kg', **RANGES['vehicle_mass'], shape=2, doc='(rear, front)'),
        'k_suspension': _stiff(2, '(rear, front)'), 'c_suspension': _damp(2, (0.0, 0.0), '(rear, front)'),
        'k_tyre': _stiff(2, '(rear, front)'), 'c_tyre': _damp(2, (0.0, 0.0), '(rear, front)'),
        'a_rear': _length(), 'a_front': _length(),
    },
    'full_car_3dof': {
        'mass': _mass(), 'pitch_inertia': _inertia(), 'roll_inertia': _inertia(),
        'k_wheel': _stiff((1, 4), 'one for all or (rear-left, rear-right, front-left, front-right)'),
        'c_wheel': _damp((1, 4), 0.0), 'a_rear': _length(), 'a_front': _length(), 'half_track': _length(),
    },
    'full_car_7dof': {
        'body_mass': _mass(), 'pitch_inertia': _inertia(), 'roll_inertia': _inertia(),
        'wheel_masses': ParamSpec('kg', **RANGES['vehicle_mass'], shape=(1, 4)), 'k_suspension': _stiff((1, 4)),
        'c_suspension': _damp((1, 4), 0.0), 'k_tyre': _stiff((1, 4)), 'c_tyre': _damp((1, 4), 0.0),
        'a_rear': _length(), 'a_front': _length(), 'half_track': _length(),
    },
    'truck': {
        'axle_loads': ParamSpec('N', **RANGES['load'], shape=-1, doc='static load of each axle, front to rear '
                                                                    '(2 to 6 axles)'),
        'axle_spacing': ParamSpec('m', **RANGES['vehicle_length'], shape=-1,
                                  doc='distance between consecutive axles, front to rear (axles - 1 values)'),
        'wheel_masses': ParamSpec('kg', **RANGES['vehicle_mass'], shape=-1, doc='unsprung mass of each axle '
                                                                                '(one for all or one per axle)'),
        'k_suspension': _stiff(-1, 'one for all or one per axle'), 'k_tyre': _stiff(-1, 'one for all or one per axle'),
        'c_suspension': _damp(-1, (0.0,), 'one for all or one per axle'),
        'c_tyre': _damp(-1, (0.0,), 'one for all or one per axle'),
        'pitch_inertia': ParamSpec('kg·m²', **RANGES['vehicle_inertia'], default=None,
                                   doc='default: body mass × (0.3 × front-to-rear axle distance)²'),
    },
    'tractor_semitrailer': {
        'axle_loads': ParamSpec('N', **RANGES['load'], shape=-1, doc='static load of each axle, front to rear '
                                                                    '(tractor axles first)'),
        'axle_spacing': ParamSpec('m', **RANGES['vehicle_length'], shape=-1,
                                  doc='distance between consecutive axles, front to rear (axles - 1 values)'),
        'tractor_axles': ParamSpec('-', ge=2, le=3, doc='number of tractor axles (2 or 3)'),
        'kingpin_x': _length('hinge (fifth wheel) behind the front axle'),
        'tractor_mass': _mass('tractor body (sprung) mass'),
        'wheel_masses': ParamSpec('kg', **RANGES['vehicle_mass'], shape=-1, doc='one for all or one per axle'),
        'k_suspension': _stiff(-1, 'one for all or one per axle'), 'k_tyre': _stiff(-1, 'one for all or one per axle'),
        'c_suspension': _damp(-1, (0.0,), 'one for all or one per axle'),
        'c_tyre': _damp(-1, (0.0,), 'one for all or one per axle'),
        'tractor_pitch_inertia': ParamSpec('kg·m²', **RANGES['vehicle_inertia'], default=None,
                                           doc='default: tractor mass × (0.3 × kingpin_x)²'),
        'trailer_pitch_inertia': ParamSpec('kg·m²', **RANGES['vehicle_inertia'], default=None,
                                           doc='default: trailer mass × (0.3 × kingpin to last axle)²'),
    },
    'lab_vehicle': {},
}
VEHICLE_TYPES = tuple(VEHICLE_PARAMS)
_VEHICLE_COMMON = ('type', 'name', 'direction', 'speed', 'accel', 'y', 'entry_time', 'entry_x')
DIRECTIONS = ('forward', 'reverse')


def _param_value(spec: ParamSpec, value: Any, name: str) -> Any:
    """A scalar float or a tuple of floats, checked against ``spec``."""
    if spec.shape is None:
        return as_number(value, name, gt=spec.gt, ge=spec.ge, le=spec.le, unit=spec.unit)
    items = value if isinstance(value, list) else [value]
    if isinstance(spec.shape, int) and spec.shape > 0 and len(items) != spec.shape:
        raise FieldError(name, f'needs {spec.shape} values in {spec.unit} (got {show(value)})')
    if isinstance(spec.shape, tuple) and len(items) not in spec.shape:
        lengths = ' or '.join(str(n) for n in spec.shape)
        raise FieldError(name, f'needs {lengths} values in {spec.unit} (got {show(value)})')
    if not items:
        raise FieldError(name, f'needs at least one value in {spec.unit}')
    return tuple(as_number(v, join(name, i), gt=spec.gt, ge=spec.ge, le=spec.le, unit=spec.unit)
                 for i, v in enumerate(items))


def vehicle_model_params(item: Any, path: str, other_keys: tuple[str, ...] = ('type', 'name')
                         ) -> tuple[str, dict[str, Any], Fields]:
    """A vehicle mapping's model type and checked factory parameters (``other_keys`` the keys allowed beside
    them), and its Fields; FieldError naming the field and its allowed range."""
    if not isinstance(item, dict):
        raise FieldError(path, f'must be a mapping with a type (got {show(item)})')
    kind = Fields({'type': item.get('type')}, path, ('type',)).choice('type', VEHICLE_TYPES)
    table = VEHICLE_PARAMS[kind]
    f = Fields(item, path, other_keys + tuple(table))
    params: dict[str, Any] = {}
    for pname, spec in table.items():
        if f.has(pname):
            params[pname] = _param_value(spec, f.data[pname], f.field(pname))
        elif spec.default is ...:
            raise FieldError(f.field(pname), f'is required for type {kind} ({spec.unit}'
                                                f'{", " + spec.doc if spec.doc else ""})')
        elif spec.default is not None:
            params[pname] = spec.default
    if kind == 'moving_force':
        n = len(params['loads'])
        for key in ('x_offsets', 'y_offsets'):
            if key in params and len(params[key]) != n:
                raise FieldError(f.field(key), f'needs one value per load ({n}), got {len(params[key])}')
    return kind, params, f


def _vehicle(item: Any, path: str, index: int) -> VehicleSpec:
    kind, params, f = vehicle_model_params(item, path, _VEHICLE_COMMON)
    name = f.string('name', f'{kind}_{index}')
    if not SENSOR_NAME.match(name):
        raise FieldError(f.field('name'), f'must match [a-z][a-z0-9_]* (got {show(name)})')
    return VehicleSpec(
        type=kind, name=name, params=params,
        speed=f.number('speed', **RANGES['speed'], unit='m/s'),
        accel=f.number('accel', 0.0, **RANGES['accel'], unit='m/s²'),
        y=f.number('y', 0.0, unit='m'),
        entry_time=f.number('entry_time', 0.0, **RANGES['time'], unit='s'),
        entry_x=f.number('entry_x', None, **RANGES['approach'], unit='m'),
        direction=f.choice('direction', DIRECTIONS, 'forward'),
    )


# --------------------------------------------------------------------------------------------------
# bridge

_SECTION_KEYS = ('E', 'G', 'nu', 'A', 'I', 'J', 'rho', 'width', 'I_polar')


def _section(item: Any, path: str) -> SectionSpec:
    f = Fields(item, path, _SECTION_KEYS)
    E = f.number('E', **RANGES['modulus'], unit='Pa')
    if f.has('G') and f.has('nu'):
        raise FieldError(f.field('nu'), 'give either G or nu, not both')
    if f.has('G'):
        G = f.number('G', **RANGES['modulus'], unit='Pa')
    else:
        nu = f.number('nu', 0.3, gt=-1, le=0.5)
        G = E / (2.0 * (1.0 + nu))
    A = f.number('A', **RANGES['area'], unit='m²')
    width = f.number('width', **RANGES['length'], unit='m')
    depth = A / width
    thin, wide = min(depth, width), max(depth, width)
    J_rect = wide * thin**3 / 3.0 * (1.0 - 0.63 * thin / wide)   # solid rectangle A/width × width
    return SectionSpec(
        E=E, G=G, A=A, I=f.number('I', **RANGES['second_moment'], unit='m⁴'),
        J=f.number('J', J_rect, **RANGES['second_moment'], unit='m⁴'),
        rho=f.number('rho', **RANGES['density'], unit='kg/m³'), width=width,
        I_polar=f.number('I_polar', None, **RANGES['second_moment'], unit='m⁴'),
    )


def _support(item: Any, path: str) -> SupportSpec:
    if isinstance(item, str):
        item = {'kind': item}
    f = Fields(item, path, ('kind', 'k_rot', 'k_vert'))
    kind = f.choice('kind', SUPPORT_KINDS)
    if f.has('k_rot') and kind != 'rotational_spring':
        raise FieldError(f.field('k_rot'), f'applies to kind rotational_spring only (kind is {kind})')
    if f.has('k_vert') and kind != 'vertical_spring':
        raise FieldError(f.field('k_vert'), f'applies to kind vertical_spring only (kind is {kind})')
    stiff = RANGES['support_stiffness']
    k_rot = f.number('k_rot', ge=0, **stiff, unit='N·m/rad') if kind == 'rotational_spring' else 0.0
    k_vert = f.number('k_vert', gt=0, **stiff, unit='N/m') if kind == 'vertical_spring' else 0.0
    return SupportSpec(kind=kind, k_rot=k_rot, k_vert=k_vert)


def _per_span(f: Fields, key: str, n_spans: int, default: Any = ...) -> list[Any]:
    """A value given once for all spans or as a list of one per span."""
    value = f.raw(key) if default is ... else f.raw(key, default)
    if isinstance(value, list):
        if len(value) != n_spans:
            raise FieldError(f.field(key), f'needs one entry per span ({n_spans}) or a single value '
                                              f'(got {len(value)})')
        return [(v, join(f.field(key), i)) for i, v in enumerate(value)]
    return [(value, f.field(key))] * n_spans


def _beam(f: Fields) -> BeamSpec:
    spans_raw = f.raw('spans')
    spans_list = spans_raw if isinstance(spans_raw, list) else [spans_raw]
    if not spans_list:
        raise FieldError(f.field('spans'), 'needs at least one span length (m)')
    spans = tuple(as_number(s, join(f.field('spans'), i) if isinstance(spans_raw, list) else f.field('spans'),
                            **RANGES['length'], unit='m') for i, s in enumerate(spans_list))
    n = len(spans)
    elements = tuple(as_integer(v, name, ge=1, le=100000) for v, name in _per_span(f, 'elements_per_span', n))
    sections = tuple(_section(v, name) for v, name in _per_span(f, 'section', n))
    supports_raw = f.sequence('supports')
    if len(supports_raw) != n + 1:
        raise FieldError(f.field('supports'), f'needs one support per span end: {n + 1} for {n} span(s) '
                                                 f'(got {len(supports_raw)})')
    supports = tuple(_support(s, join(f.field('supports'), i)) for i, s in enumerate(supports_raw))
    added = tuple(as_number(v, name, **RANGES['line_mass'], unit='kg/m')
                  for v, name in _per_span(f, 'added_mass', n, 0.0))
    length = sum(spans)
    width = max(s.width for s in sections)
    points = []
    for i, item in enumerate(f.sequence('point_masses', [])):
        p = Fields(item, join(f.field('point_masses'), i), ('x', 'mass', 'y'))
        points.append(PointMassSpec(x=p.number('x', ge=0, le=length, unit='m'),
                                    mass=p.number('mass', **RANGES['point_mass'], unit='kg'),
                                    y=p.number('y', 0.0, ge=-width / 2, le=width / 2, unit='m')))
    torsion = f.boolean('torsion', True)
    return BeamSpec(spans=spans, elements_per_span=elements, sections=sections, supports=supports,
                    point_masses=tuple(points), added_mass=added,
                    e_scale=f.number('e_scale', 1.0, **RANGES['scale']), torsion=torsion)


def _bridge(data: Any, base_dir: Path) -> BeamSpec | ImportedSpec:
    if data is None:
        raise FieldError('bridge', 'is required: a mapping with type beam or imported')
    kind = Fields({'type': data.get('type') if isinstance(data, dict) else None}, 'bridge',
                  ('type',)).choice('type', BRIDGE_TYPES)
    if kind == 'imported':
        f = Fields(data, 'bridge', ('type', 'file'))
        path = (base_dir / f.string('file')).resolve()
        if not path.is_file():
            raise FieldError('bridge.file', f'no such file: {path} (paths are relative to the scenario file)')
        return ImportedSpec(file=path)
    f = Fields(data, 'bridge', ('type', 'spans', 'elements_per_span', 'section', 'supports', 'added_mass',
                                'point_masses', 'e_scale', 'torsion'))
    return _beam(f)


# --------------------------------------------------------------------------------------------------
# modes

def _mode_numbers(value: Any, name: str, count: int | None, min_len: int = 1) -> tuple[int, ...]:
    """1-based mode numbers in YAML -> 0-based indices."""
    if not isinstance(value, list) or len(value) < min_len:
        raise FieldError(name, f'must be a list of at least {min_len} mode number(s), 1-based '
                                  f'(got {show(value)})')
    upper = count if count is not None else None
    numbers = tuple(as_integer(v, join(name, i), ge=1, le=upper) for i, v in enumerate(value))
    if len(set(numbers)) != len(numbers):
        raise FieldError(name, f'mode numbers must be distinct (got {list(numbers)})')
    return tuple(k - 1 for k in numbers)


def _damping(data: Any, count: int | None, imported: bool) -> DampingSpec:
    path = 'modes.damping'
    default_type = 'file' if imported else 'none'
    if data is None:
        return DampingSpec(type=default_type)
    head = data.get('type') if isinstance(data, dict) else None
    kind = Fields({'type': head}, path, ('type',)).choice('type', DAMPING_TYPES, default_type)
    if kind == 'none':
        Fields(data, path, ('type',))
        return DampingSpec(type='none')
    if kind == 'file':
        Fields(data, path, ('type',))
        if not imported:
            raise FieldError(f'{path}.type', 'file applies to bridge.type imported only; use none, rayleigh, '
                                                'rayleigh_coefficients or modal')
        return DampingSpec(type='file')
    if kind == 'rayleigh':
        f = Fields(data, path, ('type', 'modes', 'ratios', 'mode_kind'))
        modes = _mode_numbers(f.raw('modes', [1, 2]), f.field('modes'), count, 2)
        if len(modes) != 2:
            raise FieldError(f.field('modes'), f'needs exactly two mode numbers (got {len(modes)})')
        ratios = f.sequence('ratios', min_len=2)
        if len(ratios) != 2:
            raise FieldError(f.field('ratios'), f'needs exactly two damping ratios (got {len(ratios)})')
        zeta = tuple(as_number(r, join(f.field('ratios'), i), ge=0, lt=1) for i, r in enumerate(ratios))
        mode_kind = f.choice('mode_kind', MODE_KINDS, None)
        return DampingSpec(type='rayleigh', modes=(modes[0], modes[1]), ratios=zeta, mode_kind=mode_kind)
    if kind == 'rayleigh_coefficients':
        f = Fields(data, path, ('type', 'alpha', 'beta'))
        return DampingSpec(type=kind, alpha=f.number('alpha', 0.0, **RANGES['alpha'], unit='1/s'),
                           beta=f.number('beta', 0.0, **RANGES['beta'], unit='s'))
    f = Fields(data, path, ('type', 'ratios'))
    raw = f.raw('ratios')
    items = raw if isinstance(raw, list) else [raw]
    if count is not None and len(items) not in (1, count):
        raise FieldError(f.field('ratios'), f'needs 1 value (all modes) or {count} (one per mode), '
                                               f'got {len(items)}')
    zeta = tuple(as_number(r, join(f.field('ratios'), i) if isinstance(raw, list) else f.field('ratios'),
                           ge=0, lt=1) for i, r in enumerate(items))
    return DampingSpec(type='modal', ratios=zeta)


def _modes(data: Any, imported: bool) -> ModesSpec:
    f = Fields(data, 'modes', ('count', 'selection', 'threshold', 'list', 'damping'))
    count = f.integer('count', None if imported else 10, ge=1, le=100000)
    selection = f.choice('selection', SELECTION_METHODS, 'mps')
    if f.has('threshold') and selection != 'mps':
        raise FieldError(f.field('threshold'), f'applies to selection mps only (selection is {selection})')
    if f.has('list') and selection != 'list':
        raise FieldError(f.field('list'), f'applies to selection list only (selection is {selection})')
    threshold = f.number('threshold', 0.995, gt=0, le=1)
    explicit = _mode_numbers(f.raw('list'), f.field('list'), count) if selection == 'list' else ()
    return ModesSpec(count=count, selection=selection, threshold=threshold, explicit=explicit,
                     damping=_damping(f.data.get('damping'), count, imported))


# --------------------------------------------------------------------------------------------------
# road, simulation, sensors, DAF point

def _tracks(f: Fields) -> tuple[float, ...] | None:
    if not f.has('tracks_y'):
        return None
    raw = f.sequence('tracks_y', min_len=1)
    tracks = tuple(as_number(v, join(f.field('tracks_y'), i), unit='m') for i, v in enumerate(raw))
    if len(set(tracks)) != len(tracks):
        raise FieldError(f.field('tracks_y'), f'track lines must be distinct (got {list(tracks)})')
    return tracks


def _road(data: Any, base_dir: Path, deck_length: float | None) -> RoadSpec:
    """The road; a profile file is read and checked here, and against ``deck_length`` (m) when known."""
    head = data.get('type') if isinstance(data, dict) else None
    kind = Fields({'type': head}, 'road', ('type',)).choice('type', ROAD_TYPES, 'smooth')
    if kind == 'smooth':
        Fields(data, 'road', ('type',))
        return RoadSpec(type='smooth')
    if kind == 'file':
        f = Fields(data, 'road', ('type', 'file', 'tracks_y', 'interpolation'))
        path = (base_dir / f.string('file')).resolve()
        tracks = _tracks(f)
        info = inspect_road_file(path)
        if info.n_tracks != len(tracks or (0.0,)):
            raise FieldError(f.field('tracks_y'), f'gives {len(tracks or (0.0,))} track line(s) '
                                                     f'({"default [0]" if tracks is None else list(tracks)}) '
                                                     f'but {path.name} has {info.n_tracks} elevation column(s)')
        if deck_length is not None:
            check_road_coverage(info, path.name, deck_length)
        return RoadSpec(type='file', file=path, tracks_y=tracks, file_info=info,
                        interpolation=f.choice('interpolation', ROAD_INTERPOLATIONS, 'linear'))
    f = Fields(data, 'road', ('type', 'class', 'seed', 'n_min', 'n_max', 'tracks_y'))
    road_class = f.raw('class')
    if not isinstance(road_class, str) or road_class.upper() not in ROAD_CLASSES:
        raise FieldError(f.field('class'), f'must be one of {", ".join(ROAD_CLASSES)} '
                                              f'(got {show(road_class)})')
    n_min = f.number('n_min', 0.011, gt=0, unit='cycle/m')
    n_max = f.number('n_max', 2.83, gt=n_min, le=1000, unit='cycle/m')
    return RoadSpec(type='iso8608', road_class=road_class.upper(), seed=f.integer('seed', 0, ge=0, le=SEED_MAX),
                    n_min=n_min, n_max=n_max, tracks_y=_tracks(f))


def _simulation(data: Any) -> SimulationSpec:
    f = Fields(data, 'simulation', ('dt', 'steps_per_period', 'duration', 'method', 'tol', 'max_iter',
                                    'relax', 'gravity', 'memory_limit_gb'))
    if f.has('dt') and f.has('steps_per_period'):
        raise FieldError(f.field('steps_per_period'), 'give either dt or steps_per_period, not both')
    duration_raw = f.raw('duration', 'auto')
    duration = (None if duration_raw == 'auto'
                else as_number(duration_raw, f.field('duration'), **RANGES['duration'], unit='s (or auto)'))
    method = f.choice('method', COUPLING_METHODS, 'newton')
    if f.has('relax') and method != 'fixed_point':
        raise FieldError(f.field('relax'), f'applies to method fixed_point only (method is {method})')
    return SimulationSpec(
        dt=f.number('dt', None, gt=0, le=10, unit='s'),
        steps_per_period=f.number('steps_per_period', None, ge=2, le=1e6),
        duration=duration, method=method,
        tol=f.number('tol', 1e-10, gt=0, lt=1),
        max_iter=f.integer('max_iter', 20, ge=1, le=1000),
        relax=f.number('relax', 0.5, gt=0, le=1),
        gravity=f.number('gravity', 9.80665, ge=0, le=100, unit='m/s²'),
        memory_limit_gb=f.number('memory_limit_gb', 2.0, ge=0.1, le=1e4, unit='GB'),
    )


def _sensor(item: Any, path: str, bridge: BeamSpec | ImportedSpec) -> SensorSpec:
    """One sensor (its place on the deck is checked by :func:`deck_problems`)."""
    f = Fields(item, path, ('name', 'x', 'y'))
    name = f.string('name')
    if not SENSOR_NAME.match(name):
        raise FieldError(f.field('name'), f'must match [a-z][a-z0-9_]* (a ROS topic name; got {show(name)})')
    return SensorSpec(name=name, x=f.number('x', ge=0, unit='m'), y=f.number('y', 0.0, unit='m'))


def _sensors(data: Any, bridge: BeamSpec | ImportedSpec) -> tuple[SensorSpec, ...]:
    items = Fields({'sensors': data}, '', ('sensors',)).sequence('sensors', [])
    sensors = tuple(_sensor(item, f'sensors[{i}]', bridge) for i, item in enumerate(items))
    _unique_names([s.name for s in sensors], 'sensors', 'sensor')
    return sensors


def _unique_names(names: list[str], path: str, what: str) -> None:
    """Refuse a repeated name, naming both items (one pass: linear in the number of names)."""
    first: dict[str, int] = {}
    for i, name in enumerate(names):
        j = first.setdefault(name, i)
        if j != i:
            raise FieldError(f'{path}[{i}].name', f'duplicate {what} name {name!r} (also {path}[{j}])')


def _daf(data: Any, bridge: BeamSpec | ImportedSpec) -> DafSpec:
    f = Fields(data, 'daf', ('x', 'y'))
    return DafSpec(x=f.number('x', None, ge=0, unit='m'), y=f.number('y', None, unit='m'))


def deck_problems(scenario: Scenario, deck_length: float, half_width: float) -> list[FieldError]:
    """Every sensor, the DAF point and each vehicle's entry and centreline checked against the deck
    [0, deck_length] × [−half_width, half_width] (m): the one deck check, run by ``validate`` for a
    built-in beam and by the builder once an imported deck is read."""
    problems = []

    def check(field: str, value: float | None, low: float, high: float) -> None:
        if value is not None and not low <= value <= high + 1e-12 * max(1.0, abs(high)):
            problems.append(FieldError(field, f'must be in [{low:g}, {high:g}] m (got {value:g})'))

    for i, v in enumerate(scenario.vehicles):
        if v.entry_x is not None and v.direction == 'forward' and v.entry_x >= deck_length:
            problems.append(FieldError(f'vehicles[{i}].entry_x', f'must be < {deck_length:g} m, the deck length, '
                                                                   f'for a forward vehicle (got {v.entry_x:g})'))
        if v.entry_x is not None and v.direction == 'reverse' and not 0 < v.entry_x <= deck_length + 1e5:
            problems.append(FieldError(f'vehicles[{i}].entry_x',
                                       f'must be in (0, {deck_length + 1e5:g}] m for a reverse vehicle '
                                       f'(it drives -x; got {v.entry_x:g})'))
        if abs(v.y) > half_width + 1e-12:
            problems.append(FieldError(f'vehicles[{i}].y', f'must be in [{-half_width:g}, {half_width:g}] m '
                                                             f'(within the deck width; got {v.y:g})'))
    for i, sensor in enumerate(scenario.sensors):
        check(f'sensors[{i}].x', sensor.x, 0.0, deck_length)
        check(f'sensors[{i}].y', sensor.y, -half_width, half_width)
    check('daf.x', scenario.daf.x, 0.0, deck_length)
    check('daf.y', scenario.daf.y, -half_width, half_width)
    return problems


# --------------------------------------------------------------------------------------------------

def validate(data: Any, base_dir: Path | str = '.', source: Path | None = None) -> Scenario:
    """Check every field of a scenario mapping and return the typed :class:`Scenario`.

    Raises :class:`FieldError` on the first problem, naming the dotted field and its allowed range.
    """
    scenario = _parse(data, Path(base_dir), source)
    if isinstance(scenario.bridge, BeamSpec):
        problems = deck_problems(scenario, scenario.bridge.length, scenario.bridge.width / 2)
        if problems:
            raise problems[0]
    return scenario


def _parse(data: Any, base_dir: Path, source: Path | None) -> Scenario:
    """Every field checked on its own and the cross-field rules except the deck limits."""
    f = Fields(data, '', _TOP_KEYS)
    bridge = _bridge(f.data.get('bridge'), base_dir)
    imported = isinstance(bridge, ImportedSpec)
    modes = _modes(f.data.get('modes'), imported)
    vehicles_raw = f.sequence('vehicles', min_len=1)
    vehicles = tuple(_vehicle(v, f'vehicles[{i}]', i) for i, v in enumerate(vehicles_raw))
    _unique_names([v.name for v in vehicles], 'vehicles', 'vehicle')
    default_name = source.stem if source is not None else 'scenario'
    return Scenario(
        name=f.string('name', default_name), description=f.string('description', ''),
        bridge=bridge, modes=modes, vehicles=vehicles,
        road=_road(f.data.get('road'), base_dir, bridge.length if isinstance(bridge, BeamSpec) else None),
        simulation=_simulation(f.data.get('simulation')), sensors=_sensors(f.data.get('sensors'), bridge),
        daf=_daf(f.data.get('daf'), bridge), data=data, source=source, base_dir=base_dir,
    )


def find_problems(data: Any, base_dir: Path | str = '.') -> list[FieldError]:
    """Every problem of a scenario mapping that can be found without stopping at the first.

    Sections are checked independently (within a section the first problem is reported; every vehicle
    and sensor on its own); the deck-dependent checks of vehicles, sensors and the DAF point run only
    once the bridge is valid. An empty list means ``validate`` succeeds.
    """
    base_dir = Path(base_dir)
    problems: list[FieldError] = []

    def attempt(check, *args):
        try:
            return check(*args)
        except FieldError as exc:
            problems.append(exc)
            return None

    if not isinstance(data, dict):
        attempt(Fields, data, '', _TOP_KEYS)
        return problems
    for key in data:
        if key not in _TOP_KEYS:
            attempt(Fields, {key: None}, '', _TOP_KEYS)
    known = {k: v for k, v in data.items() if k in _TOP_KEYS}
    f = Fields(known, '', _TOP_KEYS)
    attempt(f.string, 'name', '')
    attempt(f.string, 'description', '')
    bridge = attempt(_bridge, known.get('bridge'), base_dir)
    raw_bridge = known.get('bridge')
    imported = isinstance(raw_bridge, dict) and raw_bridge.get('type') == 'imported'   # even if its file is bad
    attempt(_modes, known.get('modes'), imported)
    vehicles_raw = attempt(lambda: f.sequence('vehicles', min_len=1))
    for i, item in enumerate(vehicles_raw or []):
        attempt(_vehicle, item, f'vehicles[{i}]', i)
    attempt(_road, known.get('road'), base_dir, bridge.length if isinstance(bridge, BeamSpec) else None)
    attempt(_simulation, known.get('simulation'))
    if bridge is not None:
        sensors = known.get('sensors')
        if isinstance(sensors, list):
            for i, item in enumerate(sensors):
                attempt(_sensor, item, f'sensors[{i}]', bridge)
        else:
            attempt(_sensors, sensors, bridge)
        attempt(_daf, known.get('daf'), bridge)
    if not problems:
        scenario = attempt(_parse, data, base_dir, None)      # cross-field rules (unique names)
        if isinstance(bridge, BeamSpec) and scenario is not None:
            problems.extend(deck_problems(scenario, bridge.length, bridge.width / 2))
    return problems
