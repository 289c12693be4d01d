"""``vbi-twin bag estimate``: fuse a bag's IMUs into the twin (Kalman filter + RTS smoother) and measure
the bridge's deflection, acceleration and DAF at every scenario point (docs/estimation.md).

Steps, each a function: :func:`read_measurements` (IMU samples on a uniform grid at the IMU rate: sorted,
non-finite samples and duplicates rejected and counted, missing samples left NaN),
:func:`identify_crossing` (entry time and speed from ``vehicle/position``, the events fit or the
options), :func:`twin_input` (the twin's crossing simulated on a step that divides the IMU period,
aligned with the record, and turned into the filter's load input), then :func:`estimate_bag` runs the
filter and the smoother (vbi_twin.model.kalman) and collects the results. Times are seconds after the
first IMU stamp (the time base of ``bag compare``'s ``lag_s``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vbi_twin.bags import reader, topics
from vbi_twin.bags.cdr import TYPESTORE
from vbi_twin.bags.errors import BagCorruptError
from vbi_twin.errors import FieldError
from vbi_twin.model import kalman
from vbi_twin.model.kinematics import entry_time

REST_MIN_S = 0.25            # rest before the entry needed to take the noise floor from it, s
DEFAULT_NOISE_STD = 0.01     # m/s², measurement noise when neither the bag nor the options give one
DAF_POINT = 'daf'
#: measurement noise of a gauge when neither the options nor a rest period give one: a strain gauge's
#: resolution (m/m) and a displacement sensor's (m)
GAUGE_NOISE_STD = {'strain': 1e-6, 'displacement': 1e-4}
#: --speed auto: a fitted bridge frequency scale κ farther than this from 1 (0.5 %: 1 % in stiffness), or an
#: added damping ratio δ larger than this in magnitude (0.2 %), flags a bridge mismatch (the NIS may not:
#: the filter follows a few % of frequency error through its process noise)
BRIDGE_FREQUENCY_TOLERANCE = 0.005
BRIDGE_DAMPING_TOLERANCE = 0.002


@dataclass(frozen=True)
class EstimateOptions:
    """What ``bag estimate`` does.

    speed: m/s, or None (vehicle/position, else the events fit), or 'auto' (the events fit);
    entry_time_s: front contact entering the deck at x = 0, s after the first IMU stamp (None: found);
    sensors: the bag IMUs, strain gauges and displacement sensors fused (None: every scenario sensor the bag
    has); noise_std: measurement noise std of every IMU, m/s² (None: the message covariance, else the rest
    period's scatter); strain_noise_std (m/m), displacement_noise_std (m): the same of every strain gauge /
    displacement sensor (None: the rest period's scatter, else GAUGE_NOISE_STD);
    noise: the filter's process-noise settings; dynamic_band: modes below dynamic_band·rate are in the
    filter state, the others quasi-static; allow_partial: use a damaged bag's readable part and IMUs without
    their bad stretches (as every bag command).
    """

    speed: float | str | None = None
    entry_time_s: float | None = None
    sensors: tuple[str, ...] | None = None
    noise_std: float | None = None
    strain_noise_std: float | None = None
    displacement_noise_std: float | None = None
    noise: kalman.NoiseSettings = field(default_factory=kalman.NoiseSettings)
    dynamic_band: float = kalman.DEFAULT_DYNAMIC_BAND
    overrides: tuple[str, ...] = ()
    allow_partial: bool = False

    def validate(self) -> None:
        """FieldError naming the bad option."""
        if isinstance(self.speed, str):
            if self.speed != 'auto':
                raise FieldError('--speed', f"must be a speed in m/s or 'auto', got {self.speed!r}")
        elif self.speed is not None and not (math.isfinite(self.speed) and self.speed > 0):
            raise FieldError('--speed', f'must be > 0 m/s, got {self.speed}')
        if self.entry_time_s is not None and not math.isfinite(self.entry_time_s):
            raise FieldError('--entry-time', f'must be a finite time in s, got {self.entry_time_s}')
        if self.noise_std is not None and not (math.isfinite(self.noise_std) and self.noise_std > 0):
            raise FieldError('--noise-std', f'must be > 0 m/s², got {self.noise_std}')
        for flag, value, unit in (('--strain-noise-std', self.strain_noise_std, 'm/m'),
                                  ('--displacement-noise-std', self.displacement_noise_std, 'm')):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise FieldError(flag, f'must be > 0 {unit}, got {value}')
        self.noise.validate()


# ----------------------------------------------------------------------------------------------- record
@dataclass
class Measurements:
    """IMU samples on the filter grid: step k at ``k·dt`` s after the first IMU stamp ``t0_ns``."""

    t0_ns: int
    dt: float                              # s, the IMU sample period
    names: list[str]                       # every scenario sensor the bag has
    z: np.ndarray                          # (N, n) z-axis acceleration as recorded (g included), NaN = none
    noise_std: dict[str, float | None]     # from the message covariance (None: not provided)
    rejected: dict[str, int]               # non_finite, out_of_range, duplicate, out_of_order, dropped, gaps
    warnings: list[str] = field(default_factory=list)
    quality: dict[str, Any] = field(default_factory=dict)   # sensor -> signals.quality.TopicQuality

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.z.shape[0]) * self.dt


def _covariance_std(bag: str | os.PathLike[str], topic: str) -> float | None:
    """sqrt(linear_acceleration_covariance[8]) of the topic's first message (None when not > 0)."""
    for msg in reader.iter_raw(bag, [topic]):
        imu = TYPESTORE.deserialize_cdr(msg.data, topics.IMU_TYPE)
        var = float(imu.linear_acceleration_covariance[8])
        return math.sqrt(var) if math.isfinite(var) and var > 0 else None
    return None


def read_measurements(bag: str | os.PathLike[str], sensor_names: list[str], allow_partial: bool = False
                      ) -> Measurements:
    """Read ``bridge/imu/<name>`` of each scenario sensor the bag has onto one uniform grid.

    The measurement quality gate of every bag command (:mod:`vbi_twin.signals.quality`): the rate from the
    stamps (jitter and drops allowed; the sensors within 0.1 % of one rate), samples with a non-finite or
    implausible value (x, y or z) and stamps that repeat or go backwards not used and counted, dropped
    samples interpolated, and a gap left NaN (predict-only filter steps). A sensor that is not intact is
    refused (BagQualityError naming the topic) unless ``allow_partial``. BagError / FieldError on a bag
    without any scenario IMU.
    """
    from vbi_twin.signals.quality import RATE_TOLERANCE, GridStream, QualityChecker, clock_start_ns, nominal_rate_hz
    info = reader.bag_info(bag, verify=True)      # every record checked, as every bag command
    if info.damaged and not allow_partial:
        raise BagCorruptError(str(bag), f'truncated or corrupted: {"; ".join(info.warnings)} (rerun with '
                                        '--allow-partial to use the readable part)')
    available = topics.bridge_imu_sensors(info.topics)
    names = [s for s in sensor_names if s in available]
    if not names:
        raise FieldError('bag', f'no bridge/imu/<sensor> topic of the scenario sensors {sensor_names}; the bag has '
                                f'{sorted(info.topics)}')
    series = {s: reader.read_imu(bag, available[s], salvage=allow_partial) for s in names}
    stamps = {s: np.where(b.stamp_ns != 0, b.stamp_ns, b.log_ns) for s, b in series.items()}
    rates = {s: nominal_rate_hz(st) for s, st in stamps.items()}
    empty = [s for s in names if not math.isfinite(rates[s])]
    if empty:
        raise FieldError(f'bag:{available[empty[0]]}', 'fewer than two IMU messages with advancing stamps')
    rate = float(np.median(list(rates.values())))
    if max(abs(r / rate - 1.0) for r in rates.values()) > RATE_TOLERANCE:
        raise FieldError(f'bag:{available[names[0]]}', f'the fused IMUs must share one rate (within '
                                                       f'{100 * RATE_TOLERANCE:g} %), got {rates}')
    t0 = min(clock_start_ns(st, rate) for st in stamps.values())     # the first stamp, on the sample clock
    grids, quality = {}, {}
    for s in names:
        stream = GridStream(QualityChecker(available[s], rate, t0))
        acc = series[s].linear_acceleration
        grids[s] = stream.push(stamps[s], acc, acc[:, 2])
        quality[s] = stream.checker.finish()
        quality[s].refuse(allow_partial, 'rerun with --allow-partial to leave the bad stretches out (predict-only '
                                         'filter steps)')
    n = max(int(ks[-1]) for ks, _ in grids.values()) + 1
    z = np.full((n, len(names)), np.nan)
    for j, s in enumerate(names):
        ks, values = grids[s]
        z[ks, j] = values
    rejected = {'non_finite': sum(q.non_finite for q in quality.values()),
                'out_of_range': sum(q.out_of_range for q in quality.values()),
                'duplicate': sum(q.duplicate_stamps for q in quality.values()),
                'out_of_order': sum(q.backward_stamps for q in quality.values()),
                'dropped': sum(q.dropped for q in quality.values()),
                'gaps': sum(len(q.gaps) for q in quality.values())}
    warnings = [f'{available[s]}: {q.summary()}: left out (predict-only filter steps)' for s, q in quality.items()
                if not q.intact]
    return Measurements(t0, 1.0 / rate, names, z, {s: _covariance_std(bag, available[s]) for s in names}, rejected,
                        warnings, quality)


@dataclass
class GaugeMeasurements:
    """Strain gauge (m/m) and displacement sensor (m) samples on the IMUs' grid, zero offset not removed."""

    names: list[str]
    kinds: list[str]
    z: np.ndarray                          # (N, n_g), NaN = none
    rejected: dict[str, int]


def read_gauge_measurements(bag: str | os.PathLike[str], gauges: Any, meas: Measurements) -> GaugeMeasurements:
    """Read ``bridge/strain/<name>`` / ``bridge/displacement/<name>`` of each scenario gauge the bag has onto the
    IMU grid of ``meas`` (nearest step; non-finite values and second samples at one step rejected and counted
    into ``meas.rejected``)."""
    if gauges is None:
        return GaugeMeasurements([], [], np.zeros((meas.z.shape[0], 0)), {})
    info = reader.bag_info(bag)
    names, kinds, columns = [], [], []
    n = meas.z.shape[0]
    for name, kind in zip(gauges.names, gauges.kind, strict=True):
        topic = topics.bridge_sensors(info.topics, str(kind)).get(name)
        if topic is None:
            continue
        block = reader.read_sensor(bag, topic, str(kind))
        order = np.argsort(block.stamp_ns, kind='stable')
        meas.rejected['out_of_order'] += int(np.sum(np.diff(block.stamp_ns) < 0))
        k = np.rint((block.stamp_ns[order] - meas.t0_ns) * 1e-9 / meas.dt).astype(np.int64)
        values = block.value[order]
        ok = np.isfinite(values) & (k >= 0) & (k < n)
        meas.rejected['non_finite'] += int(np.sum(~np.isfinite(values)))
        k, values = k[ok], values[ok]
        first = np.concatenate([[True], np.diff(k) != 0])
        meas.rejected['duplicate'] += int(np.sum(~first))
        column = np.full(n, np.nan)
        column[k[first]] = values[first]
        names.append(name)
        kinds.append(str(kind))
        columns.append(column)
    z = np.column_stack(columns) if columns else np.zeros((n, 0))
    return GaugeMeasurements(names, kinds, z, {})


def _gauge_noise_and_offset(gm: GaugeMeasurements, t: np.ndarray, t_enter: float, opts: EstimateOptions,
                            warnings: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per gauge: the measurement noise std (the option, else the white floor of the rest before the entry,
    else GAUGE_NOISE_STD with a warning) and the zero offset (the median of that rest, else 0)."""
    noise, offset = np.zeros(len(gm.names)), np.zeros(len(gm.names))
    rest = t < t_enter
    for j, (name, kind) in enumerate(zip(gm.names, gm.kinds, strict=True)):
        given = opts.strain_noise_std if kind == 'strain' else opts.displacement_noise_std
        values = gm.z[rest, j]
        values = values[np.isfinite(values)]
        enough = values.size * float(t[1] - t[0] if t.size > 1 else 0.0) >= REST_MIN_S
        if enough:
            offset[j] = float(np.median(values))
        if given is not None:
            noise[j] = given
        elif enough:
            noise[j] = max(float(np.std(np.diff(values, 2))) / math.sqrt(6.0), 1e-15)
        else:
            noise[j] = GAUGE_NOISE_STD[kind]
            warnings.append(f'{name}: no rest period before the entry: {kind} noise {GAUGE_NOISE_STD[kind]:g} assumed '
                            f'(set --{kind}-noise-std) and no zero offset removed')
    return noise, offset


# ----------------------------------------------------------------------------------------------- crossing
@dataclass(frozen=True)
class Crossing:
    """The identified crossing: front contact entering x = 0 at ``t_enter_s`` (s after the first IMU
    stamp), at ``speed_m_s``; ``mass_scale`` vehicle 0's mass over the scenario's (the twin's vehicle 0 is
    simulated with it: its own frequencies move with its mass, so a load scale alone cannot stand in for it).
    From the events fit also its bridge nuisance, reported only (the twin keeps the scenario's bridge):
    ``frequency_scale`` κ (the bridge's frequencies over the scenario's) and ``damping_added`` δ."""

    t_enter_s: float
    speed_m_s: float
    mass_scale: float
    source: str
    frequency_scale: float = 1.0
    damping_added: float = 0.0

    @property
    def bridge_mismatch(self) -> bool:
        """Whether the fitted bridge nuisance says the scenario's bridge is off (see
        :data:`BRIDGE_FREQUENCY_TOLERANCE`, :data:`BRIDGE_DAMPING_TOLERANCE`)."""
        return (abs(self.frequency_scale - 1.0) > BRIDGE_FREQUENCY_TOLERANCE
                or abs(self.damping_added) > BRIDGE_DAMPING_TOLERANCE)


def _position_crossing(bag: str | os.PathLike[str], topic: str, t0_ns: int, front_x: float,
                       speed: float | None, sign: float = 1.0, entry_x: float = 0.0,
                       allow_partial: bool = False, warnings: list[str] | None = None) -> Crossing | None:
    """Entry time and speed from vehicle/position (reference point x; front contact = x + sign·front_x, at
    the entering end ``entry_x`` m at the entry; sign +1 forward, −1 reverse: the positions decrease), through
    the quality gate (non-finite x or stamps out of order: refused, or left out and reported)."""
    from vbi_twin.signals.quality import check_positions
    pos = reader.read_positions(bag, topic, salvage=allow_partial)
    usable, _ = check_positions(topic, pos.stamp_ns, pos.x, t0_ns, allow_partial, warnings)
    t = (pos.stamp_ns[usable] - t0_ns) * 1e-9
    x = pos.x[usable]
    moving = np.concatenate([[False], sign * np.diff(x) > 1e-12])
    if moving.sum() < 2:
        return None
    tm, xm = t[moving], x[moving]
    v = float(np.polyfit(tm, xm, 1)[0]) if speed is None else sign * float(speed)    # dx/dt, m/s
    if not sign * v > 0:
        return None
    t_enter = float(np.median(tm - (xm + sign * front_x - entry_x) / v))
    return Crossing(t_enter, abs(v), 1.0, 'vehicle/position')


def _events_crossing(bag: str | os.PathLike[str], built: Any, sensors: tuple[str, ...] | None,
                     allow_partial: bool = False) -> Crossing:
    """The first vehicle event found and identified in the bag (vbi_twin.analysis.events) from the IMUs ``sensors``
    (None: every scenario sensor the bag has): an IMU left out of the fusion stays out of the fit too."""
    try:
        from vbi_twin.analysis.events import find_events
    except ImportError:
        raise FieldError('--speed', 'the bag has no vehicle/position and event identification is not available: '
                                    'give --speed and --entry-time') from None
    events = find_events(bag, built, sensors=sensors, model='twin',     # the scenario's vehicle 0, scaled
                         allow_partial=allow_partial)
    if not events:
        raise FieldError('bag', 'no vehicle event found in the IMU record: give --speed and --entry-time')
    ev = events[0]
    kappa, delta = (1.0, 0.0) if ev.fit is None else (ev.fit.frequency_scale, ev.fit.damping_added)
    return Crossing(float(ev.t_enter_s), float(ev.speed_m_s), float(ev.mass_scale), 'events', float(kappa),
                    float(delta))


def identify_crossing(bag: str | os.PathLike[str], built: Any, t0_ns: int, opts: EstimateOptions,
                      warnings: list[str] | None = None) -> Crossing:
    """Entry time and speed: the options, else vehicle/position, else (or with --speed auto) the events fit."""
    speed = opts.speed if isinstance(opts.speed, float) else None
    if opts.speed == 'auto':
        found = _events_crossing(bag, built, opts.sensors, opts.allow_partial)
        if opts.entry_time_s is not None:
            found = replace(found, t_enter_s=opts.entry_time_s, source='events (entry time given)')
        return found
    if speed is not None and opts.entry_time_s is not None:
        return Crossing(opts.entry_time_s, speed, 1.0, 'given')
    position = topics.find_topic(topics.VEHICLE_POSITION_TOPIC, reader.bag_info(bag).topics)
    if position is not None:
        front = float(np.max(built.traffic.vehicles[0].contact_x))
        path = built.traffic.paths[0]
        found = _position_crossing(bag, position, t0_ns, front, speed, path.sign,
                                   float(built.deck_length) if path.sign < 0 else 0.0,
                                   opts.allow_partial, warnings)
        if found is not None:
            if opts.entry_time_s is not None:
                found = Crossing(opts.entry_time_s, found.speed_m_s, 1.0, 'vehicle/position (entry time given)')
            return found
    found = _events_crossing(bag, built, opts.sensors, opts.allow_partial)
    return replace(found, t_enter_s=found.t_enter_s if opts.entry_time_s is None else opts.entry_time_s,
                   speed_m_s=found.speed_m_s if speed is None else speed)


def _check_crossing_in_record(crossing: Crossing, built: Any, meas: Measurements, opts: EstimateOptions) -> None:
    """FieldError unless vehicle 0 is on the deck during the record (an entry time given or found outside it
    estimates a crossing the record does not hold)."""
    vehicle = built.traffic.vehicles[0]
    on_deck_s = (built.deck_length + float(np.ptp(vehicle.contact_x))) / crossing.speed_m_s
    record_s = meas.z.shape[0] * meas.dt
    if crossing.t_enter_s < record_s and crossing.t_enter_s + on_deck_s > 0.0:
        return
    field_name = '--entry-time' if opts.entry_time_s is not None else 'bag'
    raise FieldError(field_name, f'the crossing (entry at {crossing.t_enter_s:.6g} s, {on_deck_s:.4g} s on the deck) '
                                 f'is not in the record (0 to {record_s:.4g} s after the first IMU stamp)')


# ----------------------------------------------------------------------------------------------- twin
@dataclass
class TwinInput:
    """The twin's crossing aligned with the record: its built scenario and result (step dt/substeps, t = 0
    at filter step k0), and the filter's load input."""

    built: Any
    result: Any
    substeps: int
    k0: int
    dt: float                 # s, the filter step (IMU period)
    t_enter_s: float = math.nan   # s, the crossing's entry on the filter's time base


def twin_input(scenario: str | os.PathLike[str], crossing: Crossing, dt: float, overrides: tuple[str, ...] = ()
               ) -> TwinInput:
    """Simulate the scenario's crossing at the identified speed on a step dividing the IMU period ``dt``,
    with every vehicle's entry shifted so that twin time 0 is a filter step, and vehicle 0's masses and
    inertias × the crossing's ``mass_scale`` (:func:`vbi_twin.analysis.synth.scaled_vehicle`)."""
    from vbi_twin.analysis.twin import load_built
    base = load_built(scenario, crossing.speed_m_s, overrides)
    path0 = base.traffic.paths[0]
    tau_enter = entry_time(path0, base.traffic.vehicles[0].contact_x, base.deck_length)
    offset = crossing.t_enter_s - tau_enter           # filter time of twin time 0 before the shift
    k0 = math.floor(offset / dt)
    shift = offset - k0 * dt                          # in [0, dt)
    substeps = max(1, math.ceil(dt / base.dt - 1e-9))
    step = dt / substeps
    extra = [*overrides, 'simulation.steps_per_period=null', f'simulation.dt={step!r}',
             f'simulation.duration={base.duration + shift!r}']
    extra += [f'vehicles.{i}.entry_time={p.t_start + shift!r}' for i, p in enumerate(base.traffic.paths)]
    built = load_built(scenario, crossing.speed_m_s, extra)
    if crossing.mass_scale != 1.0:
        from vbi_twin.analysis.synth import scaled_vehicle
        vehicles = built.traffic.vehicles
        built.traffic = replace(built.traffic, vehicles=(scaled_vehicle(vehicles[0], crossing.mass_scale),
                                                         *vehicles[1:]))
    from vbi_twin.scenario import run
    return TwinInput(built, run(built).result, substeps, k0, float(dt), float(crossing.t_enter_s))


@dataclass
class FilterSetup:
    """The filter model and its load input for one aligned twin crossing; ``points``: every scenario sensor
    and the DAF point ``daf`` (x, y), m."""

    twin: TwinInput
    model: kalman.ModalFilterModel
    load: kalman.LoadInput
    points: dict[str, tuple[float, float]]


def filter_setup(twin: TwinInput, fused: list[str], opts: EstimateOptions, fused_gauges: Sequence[str] = ()
                 ) -> FilterSetup:
    """The filter model of the twin's bridge at the IMU rate (IMUs ``fused``, then the strain gauges and
    displacement sensors ``fused_gauges``) and the twin's load (each vehicle's load scale, over the twin's
    vehicle, with prior 1)."""
    built, result = twin.built, twin.result
    gauges = (built.gauges.subset(list(fused_gauges), built.bridge, built.all_modes, built.beam)
              if fused_gauges else None)
    points = {name: built.sensors[name] for name in built.sensors}
    points[DAF_POINT] = built.daf_point
    nv = len(built.traffic.vehicles)
    contacts = [v.n_contacts for v in built.traffic.vehicles]
    peak_load = np.max(np.abs(kalman.vehicle_modal_loads(result, contacts).sum(axis=1)), axis=0)
    model = kalman.ModalFilterModel.build(
        built.bridge, twin.dt, {s: built.sensors[s] for s in fused}, points, peak_load, nv, opts.noise, [1.0] * nv,
        opts.dynamic_band, None if gauges is None else dict(zip(gauges.names, gauges.rows, strict=True)))
    xy = np.array(list(points.values()), float)
    phi_all = built.bridge.shapes.values(xy[:, 0], xy[:, 1])
    load = kalman.twin_load_input(model, result, contacts, twin.substeps, twin.k0, phi_all,
                                  built.traffic.combined.static_load, opts.noise.contact_noise_rel, gauges)
    return FilterSetup(twin, model, load, points)


def event_load(scenario: str | os.PathLike[str], setup: FilterSetup, crossing: Crossing,
               opts: EstimateOptions, on_grid: bool = False) -> kalman.LoadInput:
    """The load input of another vehicle event of the same scenario for the filter model of ``setup``: its
    crossing simulated at the event's entry (``crossing``, s on the filter's time base) and turned into the
    filter's input on the model of the first (the live node's events, and the offline filter over them).
    ``on_grid``: the entry moved to the nearest whole number of filter steps from ``setup``'s crossing (at
    most half a step), whose load input is then ``setup``'s shifted, exactly and without a simulation (the
    live node: a simulation would stall its executor while samples queue)."""
    dt = setup.twin.dt
    if on_grid and crossing.speed_m_s == setup.twin.built.traffic.paths[0].speed and crossing.mass_scale == 1.0:
        return replace(setup.load, k0=setup.load.k0 + int(round((crossing.t_enter_s - setup.twin.t_enter_s) / dt)))
    twin = twin_input(scenario, crossing, dt, opts.overrides)
    built, result = twin.built, twin.result
    xy = np.array(list(setup.points.values()), float)
    phi_all = built.bridge.shapes.values(xy[:, 0], xy[:, 1])
    names = list(setup.model.gauge_names)
    gauges = built.gauges.subset(names, built.bridge, built.all_modes, built.beam) if names else None
    return kalman.twin_load_input(setup.model, result, [v.n_contacts for v in built.traffic.vehicles], twin.substeps,
                                  twin.k0, phi_all, built.traffic.combined.static_load, opts.noise.contact_noise_rel,
                                  gauges)


# ----------------------------------------------------------------------------------------------- estimate
@dataclass
class PointEstimate:
    """Smoothed deflection (m, up) and deck acceleration (m/s², up) at one point, with 1-σ, and the
    open-loop twin at the same times."""

    name: str
    x: float
    y: float
    w: np.ndarray
    w_sd: np.ndarray
    a: np.ndarray
    a_sd: np.ndarray
    twin_w: np.ndarray
    twin_a: np.ndarray


@dataclass
class EstimateResult:
    """What ``bag estimate`` reports (see :meth:`to_json`)."""

    bag: str
    scenario: str
    t: np.ndarray                          # s after the first IMU stamp
    points: dict[str, PointEstimate]
    fused: list[str]
    measured: dict[str, np.ndarray]        # sensor -> measured acceleration − g − estimated bias (NaN = none), m/s²
    crossing: Crossing
    rate_hz: float
    load_scale: list[dict[str, Any]]
    nis: dict[str, dict[str, Any]]
    noise_std: dict[str, float]
    rejected: dict[str, int]
    peaks: dict[str, dict[str, Any]]
    dynamic_modes_hz: list[float]
    quasi_static_modes_hz: list[float]
    warnings: list[str]
    synthetic: bool = False
    bias: dict[str, dict[str, float]] = field(default_factory=dict)   # fused sensor -> smoothed bias, m/s²
    vehicles: list[dict[str, Any]] = field(default_factory=list)     # per vehicle: mass, peaks, DAF (to_json)
    quality: dict[str, Any] = field(default_factory=dict)     # sensor -> signals.quality.TopicQuality

    @property
    def mismatch_sources(self) -> list[str]:
        """What flags a model mismatch: ``nis`` (a fused sensor's NIS above its bounds), ``bridge`` (the
        events fit's κ or δ beyond their tolerances, ``--speed auto``); empty: none."""
        return ((['nis'] if any(v['verdict'] == 'mismatch' for v in self.nis.values()) else [])
                + (['bridge'] if self.crossing.bridge_mismatch else []))

    def to_json(self) -> dict[str, Any]:
        """The JSON of ``bag estimate --json``."""
        return {'bag': self.bag, 'scenario': self.scenario, 'synthetic': self.synthetic,
                'rate_hz': self.rate_hz, 'n_samples': int(self.t.size),
                'crossing': {'t_enter_s': self.crossing.t_enter_s, 'speed_m_s': self.crossing.speed_m_s,
                             'mass_scale': self.crossing.mass_scale, 'source': self.crossing.source,
                             'bridge_frequency_scale': self.crossing.frequency_scale,
                             'bridge_damping_added': self.crossing.damping_added},
                'speed_m_s': self.crossing.speed_m_s,
                'fused': self.fused, 'load_scale': self.load_scale, 'points': self.peaks, 'nis': self.nis,
                'mismatch': bool(self.mismatch_sources), 'mismatch_sources': self.mismatch_sources,
                'noise_std_m_s2': self.noise_std, 'rejected': self.rejected,
                'quality': {s: q.to_json() for s, q in self.quality.items()},
                'partial': any(not q.intact for q in self.quality.values()),
                'dynamic_modes_hz': self.dynamic_modes_hz, 'quasi_static_modes_hz': self.quasi_static_modes_hz,
                'bias': self.bias, 'vehicles': self.vehicles, 'warnings': self.warnings}


def _sensor_signs(meas: Measurements, warnings: list[str]) -> np.ndarray:
    """+1 per sensor, −1 for an IMU reading −g (upside down: the median of its record below −g/2).
    The rest of its level (bias, local g) is a filter state (``NoiseSettings.bias_std``)."""
    signs = np.ones(len(meas.names))
    for j, name in enumerate(meas.names):
        level = float(np.nanmedian(meas.z[:, j]))
        if level < -0.5 * 9.80665:
            signs[j] = -1.0
            warnings.append(f'{name}: z reads {level:.3g} m/s² (upside down): sign flipped')
    return signs


def _noise_std(meas: Measurements, acc: np.ndarray, t_enter: float, opts: EstimateOptions,
               warnings: list[str]) -> np.ndarray:
    """Measurement noise std per sensor: the option, else the message covariance, else the white-noise floor
    of the rest before the entry, else DEFAULT_NOISE_STD (with a warning)."""
    out = np.zeros(len(meas.names))
    rest = meas.t < t_enter
    for j, name in enumerate(meas.names):
        if opts.noise_std is not None:
            out[j] = opts.noise_std
        elif meas.noise_std[name] is not None:
            out[j] = meas.noise_std[name]
        elif np.sum(rest & np.isfinite(acc[:, j])) * meas.dt >= REST_MIN_S:
            # the white-noise floor of the rest: second differences (variance 6σ² for white noise) remove
            # the deck's own low-frequency ambient vibration, which is the model's business, not noise
            d2 = np.diff(acc[rest, j], 2)
            out[j] = max(float(np.nanstd(d2)) / math.sqrt(6.0), 1e-9)
        else:
            out[j] = DEFAULT_NOISE_STD
            warnings.append(f'{name}: no covariance in the messages and no rest period: measurement noise '
                            f'{DEFAULT_NOISE_STD:g} m/s² assumed (set --noise-std)')
    return out


def _static_history(twin: TwinInput, point: tuple[float, float], t_twin: np.ndarray) -> np.ndarray:
    """Quasi-static deflection (m, up) of each vehicle's static loads at one point, (nt, n_vehicles)."""
    from vbi_twin.model import response
    from vbi_twin.model.coupling import Traffic
    from vbi_twin.scenario import static_flexibility
    flex = static_flexibility(twin.built.beam, twin.built.all_modes, np.array([point], float))
    tr = twin.built.traffic
    return np.column_stack([response.quasi_static_response(flex, Traffic((v,), (p,), tr.road), t_twin)[:, 0]
                            for v, p in zip(tr.vehicles, tr.paths, strict=True)])


def estimate_bag(bag: str | os.PathLike[str], scenario: str | os.PathLike[str],
                 opts: EstimateOptions | None = None) -> EstimateResult:
    """Fuse the bag's IMUs into the scenario's twin; see the module docstring."""
    from vbi_twin.analysis.twin import load_built
    opts = opts or EstimateOptions()
    opts.validate()
    base = load_built(scenario, opts.speed if isinstance(opts.speed, float) else None, opts.overrides)
    sensor_names = list(base.sensors)
    meas = read_measurements(bag, sensor_names, opts.allow_partial)
    gm = read_gauge_measurements(bag, base.gauges, meas)
    warnings = list(meas.warnings)
    if opts.sensors is not None:
        unknown = [s for s in opts.sensors if s not in meas.names and s not in gm.names]
        if unknown:
            raise FieldError('--sensor', f'{unknown} not among the scenario sensors the bag has: '
                                         f'{meas.names + gm.names}')
        fused = [s for s in meas.names if s in opts.sensors]
        fused_gauges = [s for s in gm.names if s in opts.sensors]
        if not fused:
            raise FieldError('--sensor', f'fuse at least one IMU (of {meas.names}): the filter runs at the IMU rate')
    else:
        fused, fused_gauges = list(meas.names), list(gm.names)
    crossing = identify_crossing(bag, base, meas.t0_ns, opts, warnings)
    _check_crossing_in_record(crossing, base, meas, opts)
    twin = twin_input(scenario, crossing, meas.dt, opts.overrides)
    built, result = twin.built, twin.result

    # measurements: g removed, sign of an upside-down IMU flipped; the sensor bias is a filter state
    acc = meas.z * _sensor_signs(meas, warnings) - float(built.gravity)
    noise = _noise_std(meas, acc, crossing.t_enter_s, opts, warnings)

    gauge_noise, gauge_offset = _gauge_noise_and_offset(gm, meas.t, crossing.t_enter_s, opts, warnings)
    gauge_values = gm.z - gauge_offset

    setup = filter_setup(twin, fused, opts, fused_gauges)
    model, load, points = setup.model, setup.load, setup.points
    nv = len(built.traffic.vehicles)
    cols = [meas.names.index(s) for s in fused]
    g_cols = [gm.names.index(s) for s in fused_gauges]
    z = np.column_stack([acc[:, cols], gauge_values[:, g_cols]])
    r = np.concatenate([noise[cols]**2, gauge_noise[g_cols]**2])
    rec = kalman.filter_record(model, load, z, r)
    kalman.smooth_record(model, load, rec)
    out = kalman.record_outputs(model, load, rec)
    open_loop = kalman.open_loop_outputs(model, load, meas.z.shape[0])
    bias, bias_sd = kalman.record_bias(model, rec)
    acc[:, cols] -= bias

    t = meas.t
    estimates = {}
    for j, (name, (x, y)) in enumerate(points.items()):
        estimates[name] = PointEstimate(name, float(x), float(y), out['w'][:, j], np.sqrt(out['w_var'][:, j]),
                                        out['a'][:, j], np.sqrt(out['a_var'][:, j]), open_loop['w'][:, j],
                                        open_loop['a'][:, j])
    s_idx = 2 * model.m
    scale = rec.x_smooth[:, s_idx:s_idx + nv]
    scale_sd = np.sqrt(np.stack([rec.P_smooth[:, s_idx + i, s_idx + i] for i in range(nv)], axis=1))
    on_deck = _on_deck_steps(result, twin, t.size)
    # each vehicle's load scale (its weight over the twin's vehicle, rel; reported over the scenario's: vehicle
    # 0 is simulated × the crossing's mass scale): the smoothed random walk θ(t) averaged over the vehicle's
    # time on the deck with weights 1/σ²(t) — where the data determine it (a walk drifts where they say
    # little, e.g. at the exit), and averaged over the wheel forces' dynamic swings as weigh-in-motion does;
    # its σ the smallest σ(t) (the steps are correlated: no √N gain is claimed)
    load_scale, rel = [], np.ones(nv)
    for i, v in enumerate(built.traffic.vehicles):
        steps = np.flatnonzero(on_deck[:, i])
        if not steps.size:
            steps = np.array([t.size - 1])
        weights = 1.0 / np.maximum(scale_sd[steps, i], 1e-12)**2
        rel[i] = float(np.sum(weights * scale[steps, i]) / np.sum(weights))
        twin_scale = crossing.mass_scale if i == 0 else 1.0
        load_scale.append({'vehicle': v.name or f'vehicle_{i}', 'scale': float(rel[i] * twin_scale),
                           'sigma': float(np.min(scale_sd[steps, i]) * twin_scale)})
    # the quasi-static response of the estimated load, on the filter grid
    t_twin = (np.arange(t.size) - twin.k0) * meas.dt
    peaks = {}
    for name, est in estimates.items():
        sta = _static_history(twin, (est.x, est.y), np.clip(t_twin, 0.0, result.t[-1]))
        sta = np.where((t_twin >= 0)[:, None] & (t_twin <= result.t[-1])[:, None], sta, 0.0)
        sta_est = sta @ rel
        sta_twin = sta @ np.ones(nv)
        k = int(np.argmax(np.abs(est.w)))
        dyn = float(np.abs(est.w[k]))
        peaks[name] = {'x_m': est.x, 'y_m': est.y, 'fused': name in fused,
                       'peak_deflection_m': dyn, 'peak_deflection_sigma_m': float(est.w_sd[k]),
                       'peak_time_s': float(t[k]),
                       'quasi_static_peak_m': float(np.max(np.abs(sta_est))),
                       'daf': _ratio(dyn, float(np.max(np.abs(sta_est)))),
                       'twin_peak_deflection_m': float(np.max(np.abs(est.twin_w))),
                       'twin_daf': _ratio(float(np.max(np.abs(est.twin_w))), float(np.max(np.abs(sta_twin)))),
                       'peak_acceleration_m_s2': float(np.max(np.abs(est.a)))}
    vehicles = _vehicle_reports(twin, crossing, load_scale, estimates, on_deck, t, t_twin)
    nis = {s: rec.stats[i].to_json() for i, s in enumerate(fused + fused_gauges)}
    for s, v in nis.items():
        if v['verdict'] == 'mismatch':
            lo, hi = v['nis_bounds']
            warnings.append(f'{s}: NIS {v["nis_mean"]:.3g} above its 95 % chi-square bounds [{lo:.3g}, {hi:.3g}]: '
                            'model and bridge disagree (or the measurement noise is set too low)')
    if crossing.bridge_mismatch:
        warnings.append(f'the events fit puts the bridge off the scenario: frequencies × '
                        f'{crossing.frequency_scale:.4f}, damping ratios {crossing.damping_added:+.4f}: calibrate '
                        'the model (vbi-twin calibrate)')
    info = reader.bag_info(bag)
    noise_json = {s: float(noise[j]) for j, s in enumerate(meas.names)}
    noise_json.update({s: float(gauge_noise[j]) for j, s in enumerate(gm.names)})
    return EstimateResult(str(bag), str(scenario), t, estimates, fused + fused_gauges,
                          {s: acc[:, j] for j, s in enumerate(meas.names)}, crossing, 1.0 / meas.dt, load_scale, nis,
                          noise_json, meas.rejected, peaks,
                          [float(f) for f in built.bridge.frequencies_hz[model.dynamic]],
                          [float(f) for f in built.bridge.frequencies_hz[~model.dynamic]], warnings, info.synthetic,
                          {s: kalman.bias_summary(bias[:, i], bias_sd[:, i]) for i, s in enumerate(fused)}, vehicles,
                          meas.quality)


#: a DAF is reported only where its quasi-static reference (the vehicle's weight) is identified: the load
#: scale's 1-σ below this fraction of it (else the DAF would be the prior's, not the record's)
DAF_WEIGHT_SIGMA = 0.05


def _vehicle_reports(twin: TwinInput, crossing: Crossing, load_scale: list[dict[str, Any]],
                     estimates: dict[str, PointEstimate], on_deck: np.ndarray, t: np.ndarray, t_twin: np.ndarray
                     ) -> list[dict[str, Any]]:
    """One entry per twin vehicle: entry, direction, speed, gross mass (load scale × the scenario's vehicle)
    with its σ, and per point its peak deflection while the vehicle is on the deck with σ and the DAF over
    its estimated quasi-static response (``null`` with ``daf_reason`` when the weight is not identified)."""
    from vbi_twin.analysis.synth import vehicle_mass_kg
    built, result = twin.built, twin.result
    out = []
    for i, (vehicle, path) in enumerate(zip(built.traffic.vehicles, built.traffic.paths, strict=True)):
        nominal = vehicle_mass_kg(vehicle, float(built.gravity)) / (crossing.mass_scale if i == 0 else 1.0)
        scale, sigma = load_scale[i]['scale'], load_scale[i]['sigma']
        on = on_deck[:, i]
        identified = scale > 0 and sigma < DAF_WEIGHT_SIGMA * scale
        points = {}
        for name, est in estimates.items():
            if not on.any():
                continue
            k = int(np.flatnonzero(on)[np.argmax(np.abs(est.w[on]))])
            dyn, dyn_sd = float(abs(est.w[k])), float(est.w_sd[k])
            sta = _static_history(twin, (est.x, est.y), np.clip(t_twin, 0.0, result.t[-1]))[:, i]
            sta = np.where((t_twin >= 0) & (t_twin <= result.t[-1]), sta, 0.0)
            reference = float(np.max(np.abs(sta))) * scale / (crossing.mass_scale if i == 0 else 1.0)
            entry: dict[str, Any] = {'peak_deflection_m': dyn, 'peak_deflection_sigma_m': dyn_sd,
                                     'peak_time_s': float(t[k]), 'daf': None, 'daf_sigma': None}
            if identified and reference > 0:
                daf = dyn / reference
                entry['daf'] = daf
                entry['daf_sigma'] = daf * math.hypot(dyn_sd / dyn if dyn > 0 else 0.0, sigma / scale)
            else:
                entry['daf_reason'] = (f'quasi-static reference not identified: the weight (load scale {scale:.3g} '
                                       f'± {sigma:.2g}) is known to no better than {DAF_WEIGHT_SIGMA:.0%}; fuse a '
                                       'strain gauge or identify the weight (bag events)')
            points[name] = entry
        out.append({'vehicle': vehicle.name or f'vehicle_{i}',
                    't_enter_s': float(twin.k0 * twin.dt + path.time_at(-float(np.max(vehicle.contact_x)))),
                    'direction': 'forward',            # the twin's vehicles travel +x
                    'speed_m_s': float(abs(path.speed)), 'mass_kg': float(scale * nominal),
                    'mass_sigma_kg': float(sigma * nominal), 'points': points})
    return out


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def _on_deck_steps(result: Any, twin: TwinInput, n: int) -> np.ndarray:
    """(n, n_vehicles) bool: some contact of the vehicle on the deck at filter step k."""
    counts = np.cumsum([0] + [v.n_contacts for v in twin.built.traffic.vehicles])
    out = np.zeros((n, len(counts) - 1), bool)
    fine = result.on_deck[::twin.substeps]
    for i in range(len(counts) - 1):
        k = np.arange(fine.shape[0]) + twin.k0
        ok = (k >= 0) & (k < n)
        out[k[ok], i] = fine[ok, counts[i]:counts[i + 1]].any(axis=1)
    return out


# ----------------------------------------------------------------------------------------------- outputs
def csv_text(res: EstimateResult) -> str:
    """One row per IMU sample: t_s, then NAME_w_m and NAME_a_m_s2 for every scenario sensor and ``daf``."""
    names = list(res.points)
    header = ['t_s'] + [c for n in names for c in (f'{n}_w_m', f'{n}_a_m_s2')]
    data = np.column_stack([res.t] + [c for n in names for c in (res.points[n].w, res.points[n].a)])
    lines = [','.join(header)] + [','.join(f'{v:.9g}' for v in row) for row in data]
    return '\n'.join(lines) + '\n'


def write_csv(res: EstimateResult, path: str | os.PathLike[str]) -> Path:
    """Write :func:`csv_text` atomically."""
    from vbi_twin.atomic import atomic_write_text
    return atomic_write_text(path, csv_text(res))


def plot_estimate(res: EstimateResult, path: str | os.PathLike[str]) -> Path:
    """Estimated (±2σ) against the open-loop twin: deflection and acceleration at each point (PNG, atomic)."""
    import io as _io

    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from vbi_twin.atomic import atomic_write_bytes
    names = list(res.points)
    fig, axes = plt.subplots(len(names), 2, figsize=(12, 2.6 * len(names)), squeeze=False, sharex=True)
    for row, name in enumerate(names):
        p = res.points[name]
        ax = axes[row, 0]
        ax.fill_between(res.t, (p.w - 2 * p.w_sd) * 1e3, (p.w + 2 * p.w_sd) * 1e3, color='C0', alpha=0.25,
                        label='±2σ')
        ax.plot(res.t, p.w * 1e3, 'C0', lw=1, label='estimated')
        ax.plot(res.t, p.twin_w * 1e3, 'C1--', lw=1, label='open-loop twin')
        ax.set_ylabel(f'{name}\nw (mm)')
        ax = axes[row, 1]
        if name in res.measured:
            ax.plot(res.t, res.measured[name], color='0.6', lw=0.6,
                    label='measured' + (' (fused)' if name in res.fused else ' (not fused)'))
        ax.fill_between(res.t, p.a - 2 * p.a_sd, p.a + 2 * p.a_sd, color='C0', alpha=0.25, label='±2σ')
        ax.plot(res.t, p.a, 'C0', lw=1, label='estimated')
        ax.plot(res.t, p.twin_a, 'C1--', lw=1, label='open-loop twin')
        ax.set_ylabel('a (m/s²)')
    for ax in axes[0]:
        ax.legend(fontsize=7, loc='upper right')
    for ax in axes[-1]:
        ax.set_xlabel('t (s after the first IMU stamp)')
    scales = ', '.join(f'{s["vehicle"]} {s["scale"]:.3f} ± {s["sigma"]:.3f}' for s in res.load_scale)
    fig.suptitle(f'{Path(res.bag).name}: estimated vs open-loop twin (load scale {scales})', fontsize=10)
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format='png', dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
