"""Synthetic IMU bags: one twin crossing, or a long record of several vehicles in ambient vibration.

Both are resampled, band-limited, noisy and labelled SYNTHETIC three ways so they can never pass for a
measurement: a ``/synthetic`` std_msgs/String topic (one message at the first stamp describing the
origin), ``custom_data`` in ``metadata.yaml`` (``vbi_twin.synthetic: 'true'`` and the generation settings,
which for a record hold the true events) and frame ids ending in ``_synthetic``.

Python API (what the ``bag synth`` command calls; tests of other modules can call it too)::

    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_bag, synth_record
    from vbi_twin.analysis.twin import load_built, twin_signals

    # one crossing (the scenario's), 1 s of rest before it, stamps from a wall-clock epoch
    synth_bag(twin_signals('config/ss25_sprung_mass.yaml', tail_s=10), 'out/one',
              SynthOptions(noise_std=2e-3, delay_s=0.5, include_position=False, epoch_ns=1_765_000_000 * 10**9))

    # a long record: vehicle 0 of the scenario at chosen entry times, speeds and mass scales, in ambient
    # vibration of RMS 5 mm/s² at the DAF reference point, no vehicle/position
    built = load_built('config/ss25_sprung_mass.yaml')
    synth_record(built, [VehicleEvent(5.0, 20.0), VehicleEvent(30.0, 28.0, 1.5)], 'out/many',
                 SynthOptions(noise_std=2e-3, ambient_rms=5e-3, include_position=False, epoch_ns=EPOCH),
                 duration_s=60.0)

A record (``synth_record``) is the sum of two linear responses of the deck:

- **the vehicles**: the deck is stepped with the engine's time step through the whole record, in free
  vibration between vehicles (exact PIM steps of the modal equations) and coupled to the vehicle while it
  is on the deck (``BridgeStepper``/``VehicleStepper``, the step-wise API of the engine, the same numbers
  as ``simulate``), **starting from the deck state the previous stretch left**: a vehicle entering a deck
  that still rings from the previous one meets that motion, and the ring-down continues across events.
  One vehicle is on the deck at a time (a later entry before the earlier vehicle has left is an error);
- **the ambient vibration**: independent white-noise modal loads of equal level on every selected mode
  below the anti-alias band (0.4 × rate), linear within each sample period and stepped exactly at the
  bag rate from a stationary start; its level is scaled so that the deck acceleration at the DAF
  reference point has RMS ``ambient_rms`` (m/s²) over the record. The ambient part is the bare bridge's,
  superposed: the vehicles do not feel it (their effect on it is of the order of the vehicle-to-bridge
  mass ratio times the ambient level, far below the crossing response). An undamped mode cannot carry
  stationary ambient vibration and is refused.

Then sensor noise, the optional band limit and g (REP 145) are added as for one crossing.

Realistic traffic records (multi-axle trucks and cars both ways, overlapping, ISO roads per lane, logger
imperfections, a truth sidecar) are ``vbi_twin.analysis.synth_traffic.synth_traffic_record``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from vbi_twin.analysis.twin import TwinSignals
from vbi_twin.bags.cdr import (
    encode_imu_batch,
    encode_point_stamped,
    encode_string,
)
from vbi_twin.bags.reader import bag_info
from vbi_twin.bags.recorder import BagRecorder
from vbi_twin.bags.topics import (
    IMU_TYPE,
    POINT_STAMPED_TYPE,
    STORAGES,
    STRING_TYPE,
    SYNTHETIC_KEY,
    SYNTHETIC_TOPIC,
    VEHICLE_IMU_TOPIC,
    VEHICLE_POSITION_TOPIC,
    absolute_topic,
    imu_topic,
)
from vbi_twin.errors import FieldError
from vbi_twin.model.kinematics import DIRECTIONS
from vbi_twin.signals.dsp import UniformSignal, antialias

AMBIENT_BAND = 0.4        # ambient vibration: modes below this fraction of the bag rate
AMBIENT_WARMUP_TAU = 5.0  # ambient starts stationary: simulated this many decay times 1/(ζω) before the record
_WRITE_BLOCK = 4096       # messages per topic encoded at a time


def epoch_from_text(text: str) -> int:
    """``--epoch`` value: integer nanoseconds since 1970 (≥ 0) or ``now`` (the wall clock)."""
    if text.strip().lower() == 'now':
        return time.time_ns()
    try:
        value = int(text)
    except ValueError:
        raise FieldError('epoch', f'must be integer nanoseconds since 1970 or "now", got {text!r}') from None
    if value < 0:
        raise FieldError('epoch', f'must be ≥ 0 ns, got {value}')
    return value


@dataclass(frozen=True)
class SynthOptions:
    """Bag synthesis settings.

    rate_hz: sample rate of every topic (Hz, > 0); noise_std: white noise added to each IMU's linear
    acceleration (m/s², ≥ 0); seed: noise (and ambient) seed; band_hz: sensor band limit (zero-phase
    low-pass, Hz, below rate/2) or None; delay_s: rest time before the vehicle enters (s, ≥ 0; one
    crossing only); include_vehicle: write vehicle/position and vehicle/imu; include_position: write
    vehicle/position (``--no-position`` clears it); storage: mcap | sqlite3; epoch_ns: stamp of the first
    sample (ns since 1970; 0: stamps start at 0); ambient_rms: ambient deck acceleration RMS at the DAF
    reference point (m/s², ≥ 0; records only); bias: a sensor bias per bridge IMU, ``SensorBias`` (name,
    m/s² at the first sample, drift m/s²/s) added to its linear_acceleration.z (after noise and band
    limit: a constant offset of the sensor, as a MEMS zero-g offset).
    """

    rate_hz: float = 128.0
    noise_std: float = 0.0
    seed: int = 0
    band_hz: float | None = None
    delay_s: float = 0.0
    include_vehicle: bool = True
    storage: str = 'mcap'
    speed: float | None = None
    include_position: bool = True
    epoch_ns: int = 0
    ambient_rms: float = 0.0
    bias: tuple[SensorBias, ...] = ()

    def validate(self) -> None:
        """Raise FieldError naming the bad field and its allowed range."""
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 100_000):
            raise FieldError('rate', f'must be in (0, 100000] Hz, got {self.rate_hz}')
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise FieldError('noise', f'must be ≥ 0 m/s², got {self.noise_std}')
        if self.band_hz is not None and not (0 < self.band_hz < self.rate_hz / 2):
            raise FieldError('band', f'must be in (0, {self.rate_hz / 2:g}) Hz (below rate/2), got {self.band_hz}')
        if not (math.isfinite(self.delay_s) and 0 <= self.delay_s <= 86_400):
            raise FieldError('delay', f'must be in [0, 86400] s, got {self.delay_s}')
        if self.storage not in STORAGES:
            raise FieldError('storage', f'must be one of {", ".join(STORAGES)}, got {self.storage!r}')
        if self.seed < 0:
            raise FieldError('seed', f'must be ≥ 0, got {self.seed}')
        if self.epoch_ns < 0:
            raise FieldError('epoch', f'must be ≥ 0 ns, got {self.epoch_ns}')
        if not (math.isfinite(self.ambient_rms) and self.ambient_rms >= 0):
            raise FieldError('ambient_rms', f'must be ≥ 0 m/s², got {self.ambient_rms}')
        for i, b in enumerate(self.bias):
            b.validate(f'bias[{i}]')

    def bias_series(self, sensors: Sequence[str], n: int) -> dict[str, np.ndarray]:
        """The bias (m/s²) of each sensor at samples k = 0..n-1 (absent: none); FieldError naming an
        unknown sensor."""
        out: dict[str, np.ndarray] = {}
        t = np.arange(n) / self.rate_hz
        for i, b in enumerate(self.bias):
            if b.sensor not in sensors:
                raise FieldError(f'bias[{i}].sensor', f'{b.sensor!r} is no scenario sensor: {sorted(sensors)}')
            out[b.sensor] = out.get(b.sensor, 0.0) + b.value_m_s2 + b.drift_m_s3 * t
        return out


@dataclass(frozen=True)
class SensorBias:
    """A bias on one bridge IMU's z axis: ``value_m_s2`` at the first sample plus ``drift_m_s3``·t."""

    sensor: str
    value_m_s2: float
    drift_m_s3: float = 0.0

    @classmethod
    def parse(cls, text: str, index: int = 0) -> SensorBias:
        """``SENSOR=VALUE[,DRIFT]`` (m/s², m/s²/s), e.g. ``midspan=0.03`` or ``midspan=0.03,1e-4``."""
        field = f'bias[{index}]'
        name, sep, rest = text.partition('=')
        parts = [p.strip() for p in rest.split(',')]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if not sep or not name.strip() or not 1 <= len(values) <= 2:
            raise FieldError(field, f'must be SENSOR=VALUE[,DRIFT] (m/s², m/s²/s), got {text!r}')
        bias = cls(name.strip(), *values)
        bias.validate(field)
        return bias

    def validate(self, field: str = 'bias') -> None:
        """FieldError for a value outside [−100, 100] m/s² or a drift outside [−10, 10] m/s²/s."""
        if not (math.isfinite(self.value_m_s2) and abs(self.value_m_s2) <= 100):
            raise FieldError(f'{field}.value', f'must be in [-100, 100] m/s², got {self.value_m_s2}')
        if not (math.isfinite(self.drift_m_s3) and abs(self.drift_m_s3) <= 10):
            raise FieldError(f'{field}.drift', f'must be in [-10, 10] m/s²/s, got {self.drift_m_s3}')


@dataclass(frozen=True)
class VehicleEvent:
    """One vehicle of a synthetic record: vehicle 0 of the scenario with its masses × ``mass_scale``,
    whose front contact enters the deck at ``t_enter_s`` (s after the first IMU stamp) and crosses at
    ``speed_m_s`` (m/s), ``direction`` ``forward`` (entering at x = 0, driving +x) or ``reverse``
    (entering at x = L, driving −x); None: the scenario vehicle's own direction."""

    t_enter_s: float
    speed_m_s: float
    mass_scale: float = 1.0
    direction: str | None = None

    @classmethod
    def parse(cls, text: str, default_speed: float, index: int = 0) -> VehicleEvent:
        """``T_ENTER[,SPEED[,MASS_SCALE[,DIRECTION]]]`` (s, m/s, −, forward|reverse), e.g. ``12.5,22,1.3`` or
        ``40,25,1,reverse``."""
        field = f'event[{index}]'
        parts = [p.strip() for p in text.split(',')]
        direction = parts.pop() if len(parts) == 4 else None
        if not 1 <= len(parts) <= 3 or not all(parts):
            raise FieldError(field, f'must be T_ENTER[,SPEED[,MASS_SCALE[,DIRECTION]]] (s, m/s, -, forward|reverse), '
                                    f'got {text!r}')
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise FieldError(field, f'must be numbers T_ENTER[,SPEED[,MASS_SCALE]], then forward|reverse, got '
                                    f'{text!r}') from None
        t, v, s = (values + [default_speed, 1.0][len(values) - 1:])[:3]
        event = cls(t, v, s, direction)
        event.validate(field)
        return event

    def validate(self, field: str = 'event') -> None:
        """Raise FieldError for a negative entry time, a speed ≤ 0, a mass scale outside (0, 100] or a
        direction other than forward/reverse."""
        if self.direction is not None and self.direction not in DIRECTIONS:
            raise FieldError(f'{field}.direction', f'must be one of {", ".join(DIRECTIONS)}, got {self.direction!r}')
        if not (math.isfinite(self.t_enter_s) and self.t_enter_s >= 0):
            raise FieldError(f'{field}.t_enter_s', f'must be ≥ 0 s, got {self.t_enter_s}')
        if not (math.isfinite(self.speed_m_s) and 0 < self.speed_m_s <= 1000):
            raise FieldError(f'{field}.speed_m_s', f'must be in (0, 1000] m/s, got {self.speed_m_s}')
        if not (math.isfinite(self.mass_scale) and 0 < self.mass_scale <= 100):
            raise FieldError(f'{field}.mass_scale', f'must be in (0, 100], got {self.mass_scale}')


@dataclass(frozen=True)
class SynthReport:
    """What was written: bag path, topics with message counts, rate (Hz), duration (s), first stamp (ns)."""

    path: str
    storage: str
    rate_hz: float
    duration_s: float
    topics: dict[str, int]
    synthetic: bool = True
    epoch_ns: int = 0
    events: tuple[dict[str, float], ...] = ()


def stamps_ns(n: int, rate_hz: float, start_ns: int = 0) -> np.ndarray:
    """Integer-nanosecond stamps of samples k = 0..n-1 at t = k/rate (s)."""
    return start_ns + np.rint(np.arange(n, dtype=np.float64) * (1e9 / rate_hz)).astype(np.int64)


def scaled_vehicle(vehicle: Any, mass_scale: float) -> Any:
    """``vehicle`` (a VehicleModel) with every mass and inertia × ``mass_scale``, and so its static loads;
    stiffness and damping unchanged (a heavier vehicle of the same suspension)."""
    if mass_scale == 1.0:
        return vehicle
    return replace(vehicle, M=vehicle.M * mass_scale, static_load=vehicle.static_load * mass_scale)


def vehicle_mass_kg(vehicle: Any, gravity: float) -> float:
    """Gross mass of a vehicle model (kg): the weight its contacts carry over g."""
    return float(vehicle.weight / gravity)


# ------------------------------------------------------------------------------------------------
# signals

def _delayed(values: np.ndarray, fs_twin: float, opts: SynthOptions, n: int) -> np.ndarray:
    """Twin signal (sample k at k/fs_twin) at bag times k/rate − delay: anti-aliased for the bag rate,
    cubic interpolation, 0 before the vehicle enters (delay need not be a whole number of samples)."""
    t = np.arange(n) / opts.rate_hz - opts.delay_s
    return UniformSignal(antialias(values, fs_twin, opts.rate_hz), fs_twin)(t)


def _finish(series: np.ndarray, opts: SynthOptions, rng: np.random.Generator) -> np.ndarray:
    """Noise added, band-limited (bag rate)."""
    if opts.noise_std > 0:
        series = series + rng.normal(0.0, opts.noise_std, series.shape)
    if opts.band_hz is not None:
        series = antialias(series, opts.rate_hz, opts.rate_hz, opts.band_hz)
    return series


def _sensor_series(values: np.ndarray, fs_twin: float, opts: SynthOptions, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Twin signal at the bag rate, delayed, noise added, band-limited."""
    return _finish(_delayed(values, fs_twin, opts, n), opts, rng)


Encoder = Callable[[int, int], list[bytes]]


def _imu_encoder(stamps: np.ndarray, z: np.ndarray, frame: str, rates: np.ndarray | None = None) -> Encoder:
    """Messages lo..hi-1 of an IMU topic whose linear_acceleration.z is ``z`` (m/s², g included)."""
    def encode(lo: int, hi: int) -> list[bytes]:
        acc = np.zeros((hi - lo, 3))
        acc[:, 2] = z[lo:hi]
        return encode_imu_batch(stamps[lo:hi], acc, frame, None if rates is None else rates[lo:hi])
    return encode


def _position_encoder(stamps: np.ndarray, x: np.ndarray) -> Encoder:
    def encode(lo: int, hi: int) -> list[bytes]:
        return [encode_point_stamped(int(s), float(xi), frame_id='deck_synthetic')
                for s, xi in zip(stamps[lo:hi], x[lo:hi], strict=True)]
    return encode


def _write_bag(out: str | os.PathLike[str], opts: SynthOptions, channels: dict[str, tuple[str, Encoder]],
               stamps: np.ndarray, settings: dict[str, Any], label: str, overwrite: bool) -> dict[str, int]:
    """Write the labelled bag (atomic), messages interleaved in time so storage chunks never overlap."""
    text = json.dumps(settings, sort_keys=True)
    description = ('SYNTHETIC bag, not a measurement: generated by vbi-twin bag synth from the twin '
                   f'simulation of scenario {settings.get("scenario")!r}. {label}'.strip() + ' ' + text)
    custom = {SYNTHETIC_KEY: 'true', 'vbi_twin.generator': 'vbi-twin bag synth', 'vbi_twin.settings': text}
    n = len(stamps)
    items = sorted(channels.items())
    with BagRecorder(out, opts.storage, overwrite=overwrite, custom_data=custom) as rec:
        rec.write(absolute_topic(SYNTHETIC_TOPIC), STRING_TYPE, int(opts.epoch_ns),
                  encode_string(description))
        for lo in range(0, n, _WRITE_BLOCK):
            hi = min(n, lo + _WRITE_BLOCK)
            payloads = [(topic, msgtype, encode(lo, hi)) for topic, (msgtype, encode) in items]
            for k in range(hi - lo):
                stamp = int(stamps[lo + k])
                for topic, msgtype, data in payloads:
                    rec.write(topic, msgtype, stamp, data[k])
    counts = {topic: n for topic in channels}
    counts[absolute_topic(SYNTHETIC_TOPIC)] = 1
    return counts


def synth_bag(signals: TwinSignals, out: str | os.PathLike[str], opts: SynthOptions,
              overwrite: bool = False, label: str = '') -> SynthReport:
    """Write a synthetic rosbag2 of one twin crossing ``signals`` to ``out`` (atomic; BagError if it
    exists): rest for ``opts.delay_s``, then the crossing (and whatever free vibration ``signals`` hold)."""
    opts.validate()
    if opts.ambient_rms > 0:
        raise FieldError('ambient_rms', 'needs a record (synth_record / bag synth --event or --duration)')
    rng = np.random.default_rng(opts.seed)
    fs = signals.fs
    n = int(np.floor((signals.duration + opts.delay_s) * opts.rate_hz + 1e-9)) + 1
    g = signals.gravity
    stamps = stamps_ns(n, opts.rate_hz, opts.epoch_ns)
    channels: dict[str, tuple[str, Encoder]] = {}
    bias = opts.bias_series(list(signals.sensors), n)
    for name in sorted(signals.sensors):
        a = _sensor_series(signals.sensors[name], fs, opts, n, rng) + bias.get(name, 0.0)
        channels[imu_topic(name)] = (IMU_TYPE, _imu_encoder(stamps, a + g, f'{name}_imu_synthetic'))
    if opts.include_vehicle:
        if opts.include_position:
            t_bag = np.arange(n) / opts.rate_hz
            x = np.interp(t_bag - opts.delay_s, signals.t, signals.vehicle_x)
            channels[absolute_topic(VEHICLE_POSITION_TOPIC)] = (POINT_STAMPED_TYPE,
                                                                       _position_encoder(stamps, x))
        if signals.vehicle_az is not None:
            az = _sensor_series(signals.vehicle_az, fs, opts, n, rng)
            rates = None
            if signals.vehicle_rates is not None:
                rates = np.column_stack([_delayed(signals.vehicle_rates[:, i], fs, opts, n) for i in range(3)])
            channels[absolute_topic(VEHICLE_IMU_TOPIC)] = (
                IMU_TYPE, _imu_encoder(stamps, az + g, 'vehicle_imu_synthetic', rates))
    settings = {'scenario': signals.scenario_name, 'source': signals.source, **asdict(opts)}
    counts = _write_bag(out, opts, channels, stamps, settings, label, overwrite)
    return SynthReport(str(Path(out)), opts.storage, opts.rate_hz, (n - 1) / opts.rate_hz if n else 0.0, counts,
                       epoch_ns=opts.epoch_ns)


# ------------------------------------------------------------------------------------------------
# long records: several vehicles, ambient vibration

@njit(cache=True)
def _propagate_modal(T, g0, g1, p, xi0, xid0, xi, xid):
    """Exact PIM steps of uncoupled modes under modal loads p (n, m) linear within each step: fills
    xi, xid (n, m) from the state (xi0, xid0) at row 0 (rows 1.. are the later steps)."""
    n, m = p.shape
    for r in range(m):
        a, b = xi0[r], xid0[r]
        xi[0, r], xid[0, r] = a, b
        for k in range(1, n):
            a, b = (T[r, 0, 0] * a + T[r, 0, 1] * b + g0[r, 0] * p[k - 1, r] + g1[r, 0] * p[k, r],
                    T[r, 1, 0] * a + T[r, 1, 1] * b + g0[r, 1] * p[k - 1, r] + g1[r, 1] * p[k, r])
            xi[k, r], xid[k, r] = a, b


@functools.lru_cache(maxsize=16)
def _step_matrices(omega: bytes, zeta: bytes, dt: float) -> Any:
    """Contiguous PIM step matrices of the modes (ω, ζ as bytes: a cache key), cached."""
    from vbi_twin.model.pim import StepMatrices, modal_step_matrices
    sm = modal_step_matrices(np.frombuffer(omega), np.frombuffer(zeta), dt)
    return StepMatrices(np.ascontiguousarray(sm.T), np.ascontiguousarray(sm.g0), np.ascontiguousarray(sm.g1), dt)


def modal_response(bridge: Any, dt: float, p: np.ndarray, xi0: np.ndarray | None = None,
                   xid0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ξ, ξ', ξ'') (n, m) of the bare deck (no vehicle) from the state (ξ0, ξ'0) at row 0 under modal
    loads ``p`` (n, m; m/s² per unit modal coordinate, linear within each step of ``dt`` s): exact."""
    sm = _step_matrices(bridge.omega.tobytes(), np.asarray(bridge.zeta, float).tobytes(), float(dt))
    m = bridge.omega.size
    p = np.ascontiguousarray(p, dtype=float)
    xi, xid = np.zeros_like(p), np.zeros_like(p)
    _propagate_modal(sm.T, sm.g0, sm.g1, p,
                     np.zeros(m) if xi0 is None else np.asarray(xi0, float),
                     np.zeros(m) if xid0 is None else np.asarray(xid0, float), xi, xid)
    xidd = p - 2 * bridge.zeta * bridge.omega * xid - bridge.omega**2 * xi
    return xi, xid, xidd


def event_path(built: Any, event: VehicleEvent, t_start: float) -> Any:
    """The path of ``event``'s vehicle (vehicle 0 of ``built``, its lateral offset), moving from ``t_start``
    (s, at most its entry) so that its front contact reaches the entering end at ``t_enter_s``."""
    from vbi_twin.model.kinematics import VehiclePath, direction_sign
    base = built.traffic.paths[0]
    direction = event.direction or base.direction
    sign = direction_sign(direction)
    entry_end = float(built.deck_length) if sign < 0 else 0.0
    x0 = entry_end - sign * (float(np.max(built.traffic.vehicles[0].contact_x))
                             + event.speed_m_s * (event.t_enter_s - t_start))
    return VehiclePath(x0=x0, speed=event.speed_m_s, y=base.y, t_start=float(t_start), direction=direction)


def _coupled_stretch(built: Any, vehicle: Any, event: VehicleEvent, k0: int, k1: int, xi0: np.ndarray,
                     xid0: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Deck accelerations (k1 − k0 + 1, n_sensors) at steps k0..k1 while ``vehicle`` crosses, from the deck
    state (ξ0, ξ'0) at step k0, and the state at k1. The vehicle starts off the deck in quasi-static
    equilibrium on the road (its front contact reaches the entering end at t_enter)."""
    from vbi_twin.model.coupling import BridgeStepper, VehicleStepper
    dt = built.dt
    sim = built.scenario.simulation
    t = np.arange(k0, k1 + 1) * dt
    path = event_path(built, event, float(t[0]))
    xs, ys = path.contact_positions(t, vehicle.contact_x, vehicle.contact_y)
    speeds = np.broadcast_to(path.velocity(t)[:, None], xs.shape)      # dx/dt, signed
    road = built.traffic.road
    if road.is_smooth:
        r = rd = np.zeros_like(xs)
    else:
        yy = np.broadcast_to(ys, xs.shape)
        r, rd = road.elevation(xs, yy), road.slope(xs, yy) * speeds
    bridge_step = BridgeStepper(built.bridge, dt)
    vehicle_step = VehicleStepper(vehicle, dt, method=sim.method, tol=sim.tol, max_iter=sim.max_iter,
                                  relax=sim.relax)
    q = vehicle_step.initialize(r[0], rd[0])
    bridge_step.initialize(xs[0], ys, q)
    bridge_step.xi, bridge_step.xi_dot = np.asarray(xi0, float).copy(), np.asarray(xid0, float).copy()
    acc = np.zeros((len(t), phi.shape[0]))
    acc[0] = phi @ bridge_step.xi_ddot
    for i in range(1, len(t)):
        pred = bridge_step.predict(xs[i], ys, speeds[i])
        bridge_step.commit(vehicle_step.solve(pred, r[i], rd[i]))
        acc[i] = phi @ bridge_step.xi_ddot
    return acc, bridge_step.xi.copy(), bridge_step.xi_dot.copy()


def _check_events(built: Any, events: Sequence[VehicleEvent], duration_s: float) -> list[VehicleEvent]:
    """Events sorted by entry; FieldError when two vehicles would share the deck or one leaves too late."""
    vehicle = built.traffic.vehicles[0]
    length = float(built.deck_length + np.ptp(vehicle.contact_x))
    ordered = sorted(events, key=lambda e: e.t_enter_s)
    for i, event in enumerate(ordered):
        event.validate(f'events[{i}]')
        leaves = event.t_enter_s + length / event.speed_m_s
        if leaves > duration_s:
            raise FieldError(f'events[{i}].t_enter_s', f'the vehicle entering at {event.t_enter_s:g} s leaves the '
                                                       f'deck at {leaves:.3f} s, after the record ends '
                                                       f'({duration_s:g} s)')
        if i + 1 < len(ordered) and ordered[i + 1].t_enter_s <= leaves:
            raise FieldError(f'events[{i + 1}].t_enter_s',
                             f'enters at {ordered[i + 1].t_enter_s:g} s, before the previous vehicle has left the '
                             f'deck ({leaves:.3f} s): one vehicle on the deck at a time')
    return ordered


def vehicle_record(built: Any, events: Sequence[VehicleEvent], duration_s: float) -> np.ndarray:
    """Deck acceleration (m/s², up, no g) at each scenario sensor, (n_steps + 1, n_sensors) at t = k·dt over
    ``duration_s``, for the vehicles of ``events`` (see the module docstring)."""
    dt = built.dt
    bridge = built.bridge
    names = sorted(built.sensors)
    pos = np.array([built.sensors[n] for n in names], float).reshape(-1, 2)
    phi = bridge.shapes.values(pos[:, 0], pos[:, 1])
    n = int(math.floor(duration_s / dt + 1e-9)) + 1
    acc = np.zeros((n, len(names)))
    m = bridge.omega.size
    xi, xid = np.zeros(m), np.zeros(m)
    base = built.traffic.vehicles[0]
    length = float(built.deck_length + np.ptp(base.contact_x))
    k = 0
    for event in _check_events(built, events, duration_s):
        k0 = max(0, int(math.floor(event.t_enter_s / dt)) - 1)
        k1 = min(n - 1, int(math.ceil((event.t_enter_s + length / event.speed_m_s) / dt)) + 1)
        xi, xid = _free_stretch(bridge, dt, k, k0, xi, xid, phi, acc)     # free vibration up to the entry
        k = max(k, k0)
        stretch, xi, xid = _coupled_stretch(built, scaled_vehicle(base, event.mass_scale), event, k, k1, xi, xid,
                                            phi)
        acc[k:k1 + 1] = stretch
        k = k1
    _free_stretch(bridge, dt, k, n - 1, xi, xid, phi, acc)
    return acc


_FREE_CHUNK = 1 << 18      # steps of free vibration stepped at a time (bounded scratch memory)


def _free_stretch(bridge: Any, dt: float, k0: int, k1: int, xi: np.ndarray, xid: np.ndarray, phi: np.ndarray,
                  acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Free vibration from the state (ξ, ξ') at step k0 to step k1: fills acc[k0..k1]; the state at k1."""
    m = bridge.omega.size
    while k0 < k1:
        hi = min(k1, k0 + _FREE_CHUNK)
        free_xi, free_xid, free_xidd = modal_response(bridge, dt, np.zeros((hi - k0 + 1, m)), xi, xid)
        acc[k0:hi + 1] = free_xidd @ phi.T
        xi, xid, k0 = free_xi[-1], free_xid[-1], hi
    return xi, xid


def ambient_record(built: Any, n: int, rate_hz: float, rms: float, rng: np.random.Generator) -> np.ndarray:
    """Ambient deck acceleration (m/s²) at each scenario sensor, (n, n_sensors) at k/rate: white-noise modal
    loads on the selected modes below 0.4·rate, stationary, RMS ``rms`` at the DAF reference point."""
    bridge = built.bridge
    keep = np.flatnonzero(bridge.frequencies_hz < AMBIENT_BAND * rate_hz)
    if rms == 0 or keep.size == 0:
        if rms > 0:
            raise FieldError('ambient_rms', f'no selected mode below {AMBIENT_BAND} × rate = '
                                            f'{AMBIENT_BAND * rate_hz:g} Hz to carry the ambient vibration')
        return np.zeros((n, len(built.sensors)))
    sub = bridge.select(keep)
    zeta_omega = np.asarray(sub.zeta, float) * sub.omega
    if np.any(zeta_omega <= 0):
        raise FieldError('ambient_rms', 'needs damped modes (ζ > 0): an undamped mode under white noise has no '
                                        'stationary level; set modes.damping')
    warm = int(math.ceil(min(AMBIENT_WARMUP_TAU / float(zeta_omega.min()), 300.0) * rate_hz))
    p = rng.standard_normal((warm + n, keep.size))
    _, _, xidd = modal_response(sub, 1.0 / rate_hz, p)
    names = sorted(built.sensors)
    pos = np.array([built.sensors[name] for name in names], float).reshape(-1, 2)
    acc = xidd[warm:] @ sub.shapes.values(pos[:, 0], pos[:, 1]).T
    ref = xidd[warm:] @ sub.shapes.values(np.array([built.daf_point[0]]), built.daf_point[1])[0]
    level = float(np.sqrt(np.mean(ref**2)))
    if level == 0:
        raise FieldError('ambient_rms', f'the DAF reference point x = {built.daf_point[0]:g} m is a node of every '
                                        'mode below the anti-alias band: its ambient RMS cannot be set')
    return acc * (rms / level)


def synth_record(built: Any, events: Sequence[VehicleEvent], out: str | os.PathLike[str], opts: SynthOptions,
                 duration_s: float, overwrite: bool = False, label: str = '') -> SynthReport:
    """Write a synthetic record of ``duration_s`` s: vehicle 0 of ``built`` at each of ``events``, ambient
    vibration of RMS ``opts.ambient_rms`` at the reference point, noise; stamps from ``opts.epoch_ns``;
    vehicle/position (of the vehicle that entered last, or the first one before it) unless
    ``opts.include_position`` is false; no vehicle/imu. The true events are in the bag's settings."""
    opts.validate()
    if not (math.isfinite(duration_s) and 0 < duration_s <= 86_400):
        raise FieldError('duration', f'must be in (0, 86400] s, got {duration_s}')
    if opts.delay_s:
        raise FieldError('delay', 'a record places its vehicles with events (T_ENTER,SPEED[,MASS_SCALE]), not delay')
    ordered = _check_events(built, events, duration_s)
    n = int(math.floor(duration_s * opts.rate_hz + 1e-9)) + 1
    t_bag = np.arange(n) / opts.rate_hz
    names = sorted(built.sensors)
    vehicles = vehicle_record(built, ordered, duration_s)
    ambient = ambient_record(built, n, opts.rate_hz, opts.ambient_rms, np.random.default_rng([opts.seed, 1]))
    noise_rng = np.random.default_rng([opts.seed, 2])
    stamps = stamps_ns(n, opts.rate_hz, opts.epoch_ns)
    fs = 1.0 / built.dt
    g = float(built.gravity)
    channels: dict[str, tuple[str, Encoder]] = {}
    bias = opts.bias_series(names, n)
    for j, name in enumerate(names):
        deck = UniformSignal(antialias(vehicles[:, j], fs, opts.rate_hz), fs)(t_bag) + ambient[:, j]
        channels[imu_topic(name)] = (IMU_TYPE, _imu_encoder(stamps, _finish(deck, opts, noise_rng) + g
                                                            + bias.get(name, 0.0), f'{name}_imu_synthetic'))
    base = built.traffic.vehicles[0]
    if opts.include_vehicle and opts.include_position and ordered:
        enters = np.array([e.t_enter_s for e in ordered])
        current = np.clip(np.searchsorted(enters, t_bag, side='right') - 1, 0, None)
        x = np.empty(n)
        for i, event in enumerate(ordered):
            rows = current == i
            x[rows] = event_path(built, event, 0.0).position(t_bag[rows])
        channels[absolute_topic(VEHICLE_POSITION_TOPIC)] = (POINT_STAMPED_TYPE, _position_encoder(stamps, x))
    nominal = vehicle_mass_kg(base, g)
    own = built.traffic.paths[0].direction
    truth = tuple({'t_enter_s': e.t_enter_s, 'speed_m_s': e.speed_m_s, 'mass_scale': e.mass_scale,
                   'mass_kg': e.mass_scale * nominal, 'direction': e.direction or own} for e in ordered)
    settings = {'scenario': str(built.scenario.name), **asdict(opts), 'duration_s': duration_s,
                'events': list(truth), 'ambient': 'white-noise modal loads, RMS at the DAF reference point '
                                                  f'x = {built.daf_point[0]:g} m'}
    counts = _write_bag(out, opts, channels, stamps, settings, label, overwrite)
    return SynthReport(str(Path(out)), opts.storage, opts.rate_hz, (n - 1) / opts.rate_hz, counts,
                       epoch_ns=opts.epoch_ns, events=truth)


def record_settings(bag: str | os.PathLike[str]) -> dict[str, Any]:
    """The generation settings stored in a synthetic bag's metadata (``{}`` for other bags): for a record,
    ``events`` lists the true entry times (s after the first IMU stamp), speeds and masses."""
    info = bag_info(bag, verify=False)
    text = info.custom_data.get('vbi_twin.settings')
    return json.loads(text) if text else {}
