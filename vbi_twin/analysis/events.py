"""Vehicle events in a bag of any length: streaming detection, then identification of every vehicle.

Public API (``vbi-twin bag events`` calls it; the live twin uses the detector)::

    from vbi_twin.analysis.events import EventDetector, DetectedEvent, IdentifiedEvent, find_events, detect_events
    from vbi_twin.analysis.twin import load_built

    built = load_built('config/ss25_sprung_mass.yaml')
    for event in find_events('field_record', built):        # no vehicle/position needed
        print(event.t_enter_s, event.speed_m_s, event.mass_kg, event.sigma_speed_m_s)

- :class:`EventDetector` / :class:`DetectedEvent` (module ``detect``): the streaming detector, fed sample
  by sample (live) or block by block;
- :func:`detect_events` streams a bag's deck IMUs through it (bounded memory, one pass) and returns the
  :class:`DetectedEvent` list on the bag's time base: s after the first IMU stamp (as ``lag_s``);
- :func:`find_events` then reads each event's window again (a time-bounded read) and identifies it:
  by default (``model='moving_load'``, :class:`LoadIdentifier`, module ``moving_load``) every vehicle on
  the deck as moving axle loads (direction, entry time, speed, two axle groups, gross mass, their standard
  deviations; overlapping vehicles fitted jointly, each its own entry with ``overlaps_with``), the load
  model identified, not the scenario's; with ``model='twin'`` (module ``identify``) vehicle 0 of the
  scenario scaled in mass: entry time, speed, gross mass, the bridge nuisance and the identified crossing's
  DAF at the reference point. Both give correlation and NRMSE per sensor over the crossing and ``tail_s``
  after it (:class:`IdentifiedEvent`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vbi_twin.analysis.detect import DetectedEvent, DetectorTuning, EventDetector
from vbi_twin.analysis.identify import CrossingFit, CrossingModel, FitSettings, fit_crossing
from vbi_twin.analysis.imu_streams import gravity_convention, imu_stamps, probe_imus
from vbi_twin.analysis.moving_load import LoadFitSettings, build_model, default_band_hz
from vbi_twin.analysis.synth import vehicle_mass_kg
from vbi_twin.bags.errors import BagCorruptError
from vbi_twin.bags.reader import bag_info, iter_imu_blocks
from vbi_twin.bags.topics import bridge_imu_sensors, imu_topic
from vbi_twin.errors import FieldError
from vbi_twin.numbers import finite_or_none as num
from vbi_twin.signals.dsp import PAPER_LOWPASS_HZ, GridResampler, PairStatistics, StreamFilter, design_band
from vbi_twin.signals.quality import RATE_TOLERANCE, Exclusions, QualityChecker, TopicQuality, settling_time_s

__all__ = ['BagStreams', 'DetectedEvent', 'DetectorTuning', 'EventAlignment', 'EventDetector', 'EventOptions',
           'EventsReport', 'IdentifiedEvent', 'align_to_event', 'detect_events', 'events_csv', 'events_report',
           'excluded_seconds', 'find_events', 'fit_window', 'identify_event', 'twin_start_in_bag']

Progress = Callable[[float, float, int], None]      # (seconds read, record length s, events so far)
_WARMUP_S = 2.0          # filter settling before a fit window, s
_REST_S = 4.0            # rest-level median over at most this long before the window, s
MAX_MISFIT_RATIO = 3.0   # a fit whose residual exceeds 3× the ambient rms before it does not explain the event
EVENT_MODELS = ('moving_load', 'twin')
# moving_load: the sandwich σ of entry time and speed × these (1 where absent). Measured over 12 seeded single
# trucks (test/trafficdata.py, rng seed 2026: 12–40 t, 14–28 m/s, both directions, ISO A/B): the rms of
# error / sandwich σ was 1.9 for the entry, 2.1 for the speed and 1.08 for the gross mass; the residual left by
# the vehicle's own dynamics biases where the axles sit more than the load they carry. The coverage test checks
# the calibrated σ on other seeds.
LOAD_SIGMA_CALIBRATION = {'t_enter_s': 2.0, 'speed_m_s': 2.0, 'spacing_m': 2.0}


@dataclass(frozen=True)
class EventOptions:
    """``find_events`` settings. speed_range: m/s (default 0.5–2 × the scenario speed); mass_range:
    scales of vehicle 0's masses; lowpass_hz / highpass_hz: the fit's filter (compare's, default 32 Hz);
    tail_s: metrics over the crossing and this long after it; detector: DetectorTuning keywords."""

    sensors: tuple[str, ...] | None = None
    speed_range: tuple[float, float] | None = None
    mass_range: tuple[float, float] = (0.5, 2.0)
    n_speeds: int | None = None
    lowpass_hz: float | None = PAPER_LOWPASS_HZ
    highpass_hz: float | None = None
    tail_s: float = 5.0
    gravity: str = 'auto'
    detector: Mapping[str, Any] = field(default_factory=dict)
    allow_partial: bool = False
    block_size: int = 16384
    model: str = 'moving_load'       # 'moving_load' (identified loads, module moving_load) | 'twin' (vehicle 0 scaled)
    band_hz: float | None = None     # moving_load: the fit's low-pass (None: 1.25 × the fundamental)
    max_vehicles: int = 3            # moving_load: vehicles fitted jointly in one event at most
    step_s: float | None = None      # moving_load: the model's step (None: from the IMU rate)
    dynamic_hz: float | None = None  # moving_load: modes up to this integrated dynamically (None: 0.45 × rate)

    def validate(self) -> None:
        """Raise FieldError naming the bad option."""
        if self.model not in EVENT_MODELS:
            raise FieldError('model', f'must be one of {", ".join(EVENT_MODELS)}, got {self.model!r}')


@dataclass
class IdentifiedEvent:
    """One vehicle crossing identified by fitting the twin (times in s after the first IMU stamp)."""

    t_enter_s: float
    speed_m_s: float
    mass_kg: float
    mass_scale: float
    sigma_t_enter_s: float
    sigma_speed_m_s: float
    sigma_mass_kg: float
    correlation: dict[str, float]
    nrmse: dict[str, float]
    daf: float
    detected: DetectedEvent
    fit: CrossingFit | None = field(default=None, repr=False)
    load_fit: Any = field(default=None, repr=False)      # moving_load: the event's TrafficFit
    excluded_s: float = 0.0          # s of the fit window inside excluded stretches (then not fitted: NaN figures)
    misfit_ratio: float = math.nan   # rms(bag − twin) over the crossing + tail / rms of the rest before it (filtered)
    direction: str = 'forward'       # 'forward' (enters at x = 0, drives +x) | 'reverse' (enters at x = L)
    axle_groups: int = 0             # axle groups resolved (moving_load: 1 or 2; 0: the twin's vehicle)
    spacing_m: float = math.nan      # between the two groups, m (NaN: one group)
    sigma_spacing_m: float = math.nan
    group_masses_kg: tuple[float, ...] = ()
    lane_y_m: float = math.nan       # lateral offset of the lane, m (the scenario's; identified only with torsion)
    overlaps_with: tuple[int, ...] = ()   # indices in ``events`` of the vehicles fitted jointly with this one
    model: str = 'twin'

    @property
    def overlap(self) -> bool:
        """True when this vehicle was on the deck with others (fitted jointly: ``overlaps_with``); with
        the twin model, when one vehicle of the scenario does not explain the event."""
        if self.model == 'moving_load':
            return bool(self.overlaps_with)
        return self.misfit_ratio > MAX_MISFIT_RATIO

    @property
    def explained(self) -> bool:
        """False when the fit's residual is more than ``MAX_MISFIT_RATIO`` × the ambient level before the
        event: the model does not explain the data, and the σ are then widened by ``misfit_ratio`` /
        ``MAX_MISFIT_RATIO`` (moving_load)."""
        return not self.misfit_ratio > MAX_MISFIT_RATIO

    @property
    def bridge_frequency_scale(self) -> float:
        """κ, the bridge's frequencies over the scenario's, fitted with the crossing (a nuisance; NaN: not fitted)."""
        return math.nan if self.fit is None else self.fit.frequency_scale

    @property
    def bridge_damping_added(self) -> float:
        """δ, added to every modal damping ratio of the scenario, fitted with the crossing (NaN: not fitted)."""
        return math.nan if self.fit is None else self.fit.damping_added

    @property
    def fitted(self) -> bool:
        """False for an event flagged because its window overlaps an excluded stretch."""
        return self.fit is not None or self.load_fit is not None

    def to_json(self) -> dict[str, Any]:
        """The ``bag events --json`` entry (NaN → null)."""
        return {'t_enter_s': num(self.t_enter_s), 'speed_m_s': num(self.speed_m_s), 'mass_kg': num(self.mass_kg),
                'mass_scale': num(self.mass_scale), 'sigma_t_enter_s': num(self.sigma_t_enter_s),
                'sigma_speed_m_s': num(self.sigma_speed_m_s), 'sigma_mass_kg': num(self.sigma_mass_kg),
                'correlation': {k: num(v) for k, v in self.correlation.items()},
                'nrmse': {k: num(v) for k, v in self.nrmse.items()}, 'daf': num(self.daf),
                'bridge_frequency_scale': num(self.bridge_frequency_scale),
                'bridge_damping_added': num(self.bridge_damping_added),
                'detected': self.detected.to_json(), 'fitted': self.fitted, 'excluded_s': round(self.excluded_s, 6),
                'misfit_ratio': num(self.misfit_ratio), 'overlap': self.overlap, 'explained': self.explained,
                'model': self.model, 'direction': self.direction, 'axle_groups': self.axle_groups,
                'spacing_m': num(self.spacing_m), 'sigma_spacing_m': num(self.sigma_spacing_m),
                'group_masses_kg': [num(m) for m in self.group_masses_kg], 'lane_y_m': num(self.lane_y_m),
                'overlaps_with': list(self.overlaps_with),
                'fit': self._fit_json()}

    def _fit_json(self) -> dict[str, Any] | None:
        if self.load_fit is not None:
            return {'evaluations': self.load_fit.evaluations, 'bic': self.load_fit.bic,
                    'vehicles_in_event': len(self.load_fit.vehicles),
                    'models_tried': [{'model': m, 'bic': b} for m, b in self.load_fit.candidates]}
        if self.fit is not None:
            return {'evaluations': self.fit.evaluations, 'success': self.fit.success}
        return None


class BagStreams:
    """The deck IMUs of a bag on one uniform grid: topics, rate, time base (first IMU stamp), gravity
    convention per sensor (``bag compare``'s: z brought to 'up, no g' up to a constant level)."""

    def __init__(self, bag: str | os.PathLike[str], sensors: Sequence[str], gravity_m_s2: float,
                 gravity: str = 'auto', allow_partial: bool = False, block_size: int = 16384) -> None:
        self.path = Path(bag)
        self.info = bag_info(self.path, verify=True)
        if self.info.warnings and not allow_partial:
            raise BagCorruptError(str(self.path), f'truncated or corrupted: {"; ".join(self.info.warnings)}')
        self.damage: list[BagCorruptError] = []
        self.salvage = allow_partial
        self.block_size = block_size
        in_bag = bridge_imu_sensors(self.info.topics)
        missing = [s for s in sensors if s not in in_bag]
        if missing:
            listed = ', '.join(sorted(self.info.topics)) or '(no topics)'
            raise FieldError(f'bag:{imu_topic(missing[0])}', f'not in the bag (scenario sensor {missing[0]!r}); '
                                                                f'the bag has: {listed}')
        self.sensors = tuple(sensors)
        self.topics = {name: in_bag[name] for name in self.sensors}
        probes = probe_imus(self.path, self.topics, allow_partial, self.damage)
        rates = {name: p.rate_hz for name, p in probes.items()}
        self.rate_hz = float(np.median(list(rates.values())))    # one grid; stamp jitter moves each estimate a little
        if max(abs(r / self.rate_hz - 1.0) for r in rates.values()) > RATE_TOLERANCE:
            raise FieldError(f'bag:{self.topics[self.sensors[0]]}', f'the deck IMUs must share one rate (within '
                                                                    f'{100 * RATE_TOLERANCE:g} %) for event '
                                                                    f'detection, got {rates}')
        self.t0_ns = min(p.first_ns for p in probes.values())
        self.log_offset_ns = {name: p.log_offset_ns for name, p in probes.items()}
        self.duration_s = (self.info.end_ns - self.t0_ns) * 1e-9
        self.quality: dict[str, TopicQuality] = {}       # the content checks of the last full pass, per sensor
        self.convention: dict[str, tuple[float, float]] = {}
        self.warnings: list[str] = []
        for name, p in probes.items():
            offset, sign, _, _, notes = gravity_convention(gravity, p.rest_level, p.rest_norm, gravity_m_s2, name)
            self.convention[name] = (offset, sign)
            self.warnings.extend(notes)

    def blocks(self, start_s: float | None = None, stop_s: float | None = None
               ) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
        """(grid times s, {sensor: sign·(z − offset)}) blocks in time order, every sensor on the same grid
        samples k/rate (resampled linearly from the stamps; log time where a stamp is 0). Samples the quality
        checks refuse (:class:`QualityChecker`: NaN/inf, implausible values, duplicate or backward stamps) are
        left out; a full pass (no bounds) keeps the checks' reports in ``quality``."""
        grids = {name: GridResampler(self.rate_hz) for name in self.sensors}
        queues: dict[str, tuple[int, np.ndarray]] = {}
        by_topic = {topic: name for name, topic in self.topics.items()}
        margin = int(1e9)
        full_pass = start_s is None and stop_s is None
        checkers = {name: QualityChecker(self.topics[name], self.rate_hz, self.t0_ns) for name in self.sensors}
        start_ns = stop_ns = None
        if start_s is not None:
            start_ns = self.t0_ns + min(self.log_offset_ns.values()) + int(start_s * 1e9) - margin
        if stop_s is not None:
            stop_ns = self.t0_ns + max(self.log_offset_ns.values()) + int(stop_s * 1e9) + margin
        for topic, block in iter_imu_blocks(self.path, self.topics.values(), self.block_size, salvage=self.salvage,
                                               damage=self.damage, start_ns=start_ns, stop_ns=stop_ns):
            name = by_topic[topic]
            offset, sign = self.convention[name]
            z = block.linear_acceleration[:, 2]
            stamps = imu_stamps(block)
            usable = checkers[name].push(stamps, block.linear_acceleration)    # x, y, z: as compare
            ks, values = grids[name]((stamps[usable] - self.t0_ns) * 1e-9, sign * (z[usable] - offset))
            if ks.size == 0:
                continue
            if name in queues:
                k0, old = queues[name]
                queues[name] = (k0, np.concatenate([old, values]))
            else:
                queues[name] = (int(ks[0]), values)
            if len(queues) < len(self.sensors):
                continue
            lo = max(k0 for k0, _ in queues.values())
            hi = min(k0 + v.size for k0, v in queues.values())
            if hi <= lo:
                continue
            out = {}
            for key, (k0, v) in queues.items():
                out[key] = v[lo - k0:hi - k0]
                queues[key] = (hi, v[hi - k0:])
            yield np.arange(lo, hi) / self.rate_hz, out
        if full_pass:
            self.quality = {name: checker.finish() for name, checker in checkers.items()}

    def exclusions(self, settle_s: float) -> Exclusions:
        """The stretches excluded in any sensor (the gaps of the last full pass, each followed by ``settle_s``)."""
        gaps = sorted((g for q in self.quality.values() for g in q.gaps), key=lambda g: g.start_s)
        return Exclusions(gaps, settle_s)

    def exclusions_of(self, sensor: str, settle_s: float) -> Exclusions:
        """The stretches excluded in one sensor."""
        return Exclusions(self.quality[sensor].gaps, settle_s)

    def window(self, start_s: float, stop_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(grid times, (n_sensors, n) values) over [start_s, stop_s] (a time-bounded read)."""
        ts, parts = [], []
        for t, values in self.blocks(start_s, stop_s):
            inside = (t >= start_s - 1e-9) & (t <= stop_s + 1e-9)
            if inside.any():
                ts.append(t[inside])
                parts.append(np.vstack([values[name][inside] for name in self.sensors]))
        if not ts:
            return np.zeros(0), np.zeros((len(self.sensors), 0))
        return np.concatenate(ts), np.hstack(parts)


def detect_events(streams: BagStreams, tuning: Mapping[str, Any] | None = None, progress: Progress | None = None,
                  overview: list[tuple[float, float]] | None = None,
                  on_block: Callable[[np.ndarray, dict[str, np.ndarray]], None] | None = None) -> list[DetectedEvent]:
    """Stream every deck IMU of the bag through the detector (one pass, bounded memory). With an
    ``overview`` list, (time s, largest |acceleration − block median| over the sensors, m/s²) is appended
    per detector frame, for a plot of the whole record (8 points per second by default); ``on_block(t,
    values)`` sees every block of the pass (the modal analysis keeps them)."""
    detector = EventDetector(streams.rate_hz, streams.sensors, **dict(tuning or {}))
    events: list[DetectedEvent] = []
    for t, values in streams.blocks():
        if on_block is not None:
            on_block(t, values)
        events.extend(detector.push_block(t, values))
        if overview is not None:
            peak = np.max([np.abs(v - np.median(v)) for v in values.values()], axis=0)
            n = detector.frame_len
            for i in range(0, peak.size, n):
                overview.append((float(t[i]), float(peak[i:i + n].max())))
        if progress is not None:
            progress(float(t[-1]), streams.duration_s, len(events))
    events.extend(detector.flush())
    return events


def _settings(built: Any, opts: EventOptions) -> FitSettings:
    speed = float(built.traffic.paths[0].speed)
    speed_range = opts.speed_range if opts.speed_range is not None else (0.5 * speed, 2.0 * speed)
    settings = FitSettings(speed_range=tuple(speed_range), mass_range=tuple(opts.mass_range),
                           n_speeds=opts.n_speeds, tail_s=opts.tail_s, band_hz=opts.lowpass_hz)
    settings.validate()
    return settings


def _event_window(streams: BagStreams, detected: DetectedEvent, t_lo: float, t_hi: float,
                  sos: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
    """(times, (n_sensors, n) filtered accelerations, their rms over the rest, m/s²) over [t_lo, t_hi] (a
    time-bounded read), the rest level (median over up to 4 s before the detector's onset; else the window's
    start) removed and the filter settled over the 2 s read before ``t_lo``."""
    read_lo = max(0.0, t_lo - max(_WARMUP_S, _REST_S))
    t_all, values = streams.window(read_lo, t_hi)
    if t_all.size < 16:
        raise FieldError('events', f'no data around the event at {detected.t_start_s:.3f} s')
    onset = detected.t_start_s - 0.1
    rest = (t_all >= t_lo - _REST_S) & (t_all < min(onset, t_all[-1]))
    if np.count_nonzero(rest) < max(8, 0.25 * streams.rate_hz):
        rest = t_all < t_lo + 0.25 if np.count_nonzero(t_all < t_lo) < 8 else t_all < t_lo
    level = np.median(values[:, rest], axis=1, keepdims=True)
    filtered = np.vstack([StreamFilter(sos, steady_start=True)(row) for row in values - level])
    inside = t_all >= t_lo
    settled = rest & (t_all >= t_all[0] + _WARMUP_S)
    ambient = float(np.sqrt(np.mean(filtered[:, settled if settled.any() else rest] ** 2)))
    return t_all[inside], filtered[:, inside], ambient


def identify_event(streams: BagStreams, built: Any, detected: DetectedEvent, opts: EventOptions,
                   before_s: float = 0.0, after_s: float = math.inf, with_daf: bool = True) -> IdentifiedEvent:
    """Fit the twin to one detected event. The window runs from the earliest admissible entry (the slowest
    speed's crossing time before the onset) to the later of the detector's end and the slowest crossing plus
    ``tail_s``, clipped to (``before_s``, ``after_s``) (the neighbouring events) and the record."""
    settings = _settings(built, opts)
    sos = design_band(streams.rate_hz, opts.lowpass_hz, opts.highpass_hz)
    entry_lo, t_lo, t_hi = fit_window(streams, built, detected, opts, before_s, after_s)
    entry_hi = detected.t_start_s + 0.25
    t, measured, ambient = _event_window(streams, detected, t_lo, t_hi, sos)
    model = CrossingModel(built, streams.sensors, streams.rate_hz, sos, duration_s=t[-1] - entry_lo + 1.0)
    fit = fit_crossing(model, t, measured, (entry_lo, entry_hi), settings)
    mass = fit.mass_scale * model.nominal_mass_kg
    daf = model.daf(fit.speed_m_s, fit.mass_scale) if with_daf else math.nan
    crossing = (t >= fit.t_enter_s) & (t <= fit.t_enter_s + model.crossing_s(fit.speed_m_s) + settings.tail_s)
    residual = float(np.sqrt(np.mean((fit.measured[:, crossing] - fit.fitted[:, crossing]) ** 2)))
    misfit_ratio = residual / ambient if ambient > 0 else math.nan      # no ambient level: unknown
    return IdentifiedEvent(misfit_ratio=misfit_ratio,
                           t_enter_s=fit.t_enter_s, speed_m_s=fit.speed_m_s, mass_kg=mass, mass_scale=fit.mass_scale,
                           sigma_t_enter_s=fit.sigma_t_enter_s, sigma_speed_m_s=fit.sigma_speed_m_s,
                           sigma_mass_kg=fit.sigma_mass_scale * model.nominal_mass_kg, correlation=fit.correlation,
                           nrmse=fit.nrmse, daf=daf, detected=detected, fit=fit)


def load_settings(built: Any, opts: EventOptions) -> LoadFitSettings:
    """The moving-load fit's settings from the options (speeds: 0.5–2 × the scenario's by default)."""
    speed = float(built.traffic.paths[0].speed)
    speed_range = opts.speed_range if opts.speed_range is not None else (0.5 * speed, 2.0 * speed)
    settings = LoadFitSettings(speed_range=(float(speed_range[0]), float(speed_range[1])),
                               band_hz=opts.band_hz if opts.band_hz is not None else default_band_hz(built),
                               max_vehicles=opts.max_vehicles, step_s=opts.step_s, dynamic_hz=opts.dynamic_hz)
    settings.validate()
    return settings


class LoadIdentifier:
    """The moving-load identification of ``bag events`` for one bag and one built scenario: the model is
    built once (its unit responses cached across events) and each detected event is fitted in its window."""

    def __init__(self, streams: BagStreams, built: Any, opts: EventOptions) -> None:
        self.streams, self.built, self.opts = streams, built, opts
        self.settings = load_settings(built, opts)
        self.model = build_model(built, streams.sensors, streams.rate_hz, self.settings, self.settings.band_hz)
        self.lanes = tuple(sorted({float(p.y) for p in built.traffic.paths}))

    def window(self, detected: DetectedEvent, before_s: float, after_s: float) -> tuple[float, float, float]:
        """(earliest admissible entry, window start, window end), s."""
        slowest = (float(self.built.deck_length) + self.settings.spacing_range[1]) / self.settings.speed_range[0]
        entry_lo = max(0.0, before_s, detected.t_start_s - slowest)
        t_lo = max(0.0, before_s, entry_lo - 0.5)
        t_hi = min(self.streams.duration_s, after_s,
                   max(detected.t_end_s, detected.t_start_s + slowest) + self.opts.tail_s)
        return entry_lo, t_lo, t_hi

    def identify(self, detected: DetectedEvent, before_s: float = 0.0, after_s: float = math.inf
                 ) -> list[IdentifiedEvent]:
        """The vehicles of one detected event (one entry each; ``overlaps_with`` relative to the first)."""
        from vbi_twin.analysis.moving_load import DIRECTIONS, fit_traffic
        entry_lo, t_lo, t_hi = self.window(detected, before_s, after_s)
        t, measured, ambient = _event_window(self.streams, detected, t_lo, t_hi, self.model.sos)
        fastest = float(self.built.deck_length) / self.settings.speed_range[1]
        slowest = (float(self.built.deck_length) + self.settings.spacing_range[1]) / self.settings.speed_range[0]
        # a vehicle of this event enters while an earlier one is still on the deck (or within the detector's
        # merge gap after its response): later entries fitted the ring-down's leftovers (3 false vehicles
        # 9 s into 10 s events of a traffic record)
        latest = detected.t_start_s + slowest + DetectorTuning().merge_gap_s
        entry_hi = max(detected.t_start_s + 0.25, min(detected.t_end_s - fastest, t[-1] - fastest, latest))
        fit = fit_traffic(self.model, t, measured, (entry_lo, entry_hi), self.settings, self.lanes, noise_rms=ambient)
        out = []
        t = fit.t                                   # the fit's (decimated) grid
        for i, v in enumerate(fit.vehicles):
            alone = fit.measured - (fit.fitted - _one(self.model, fit, i))
            crossing = (t >= v.t_enter_s) & (t <= v.t_enter_s + self.model.crossing_s(v.speed_m_s) + self.opts.tail_s)
            residual = float(np.sqrt(np.mean((fit.measured[:, crossing] - fit.fitted[:, crossing]) ** 2)))
            ratio = residual / ambient if ambient > 0 else math.nan
            widen = max(1.0, ratio / MAX_MISFIT_RATIO) if math.isfinite(ratio) else 1.0
            correlation, nrmse = {}, {}
            single = _one(self.model, fit, i)
            for j, name in enumerate(self.streams.sensors):
                stats = PairStatistics()
                stats.update(alone[j, crossing], single[j, crossing])
                correlation[name], nrmse[name] = stats.correlation, stats.nrmse
            nominal = vehicle_mass_kg(self.built.traffic.vehicles[0], float(self.built.gravity))
            sig = {k: value * LOAD_SIGMA_CALIBRATION.get(k, 1.0) for k, value in v.sigma.items()}
            out.append(IdentifiedEvent(
                t_enter_s=v.t_enter_s, speed_m_s=v.speed_m_s, mass_kg=v.mass_kg, mass_scale=v.mass_kg / nominal,
                sigma_t_enter_s=widen * sig['t_enter_s'], sigma_speed_m_s=widen * sig['speed_m_s'],
                sigma_mass_kg=widen * sig['mass_kg'], correlation=correlation, nrmse=nrmse, daf=math.nan,
                detected=detected, misfit_ratio=ratio, direction=DIRECTIONS[v.direction], axle_groups=v.groups,
                spacing_m=v.spacing_m, sigma_spacing_m=widen * sig.get('spacing_m', math.nan),
                group_masses_kg=v.group_masses_kg, lane_y_m=v.lane_y_m,
                overlaps_with=tuple(k for k in range(len(fit.vehicles)) if k != i), model='moving_load',
                load_fit=fit))
        return out


def _one(model: Any, fit: Any, i: int) -> np.ndarray:
    """(n_sensors, n) the filtered response of vehicle ``i`` of a traffic fit alone."""
    v = fit.vehicles[i]
    spacing = None if v.groups == 1 else v.spacing_m
    reg = model.regressors(fit.t, v.direction, v.t_enter_s, v.speed_m_s, spacing, v.lane_y_m)
    return np.einsum('g,gsn->sn', np.array(v.group_masses_kg) / 1000.0, reg)


def fit_window(streams: BagStreams, built: Any, detected: DetectedEvent, opts: EventOptions,
               before_s: float = 0.0, after_s: float = math.inf) -> tuple[float, float, float]:
    """(earliest admissible entry, window start, window end), s: from the slowest speed's crossing time
    before the onset to the later of the detector's end and the slowest crossing plus ``tail_s``, clipped to
    (``before_s``, ``after_s``) and the record."""
    settings = _settings(built, opts)
    vehicle = built.traffic.vehicles[0]
    slowest = float(built.deck_length + np.ptp(vehicle.contact_x)) / settings.speed_range[0]
    entry_lo = max(0.0, before_s, detected.t_start_s - slowest)
    t_lo = max(0.0, before_s, entry_lo - 0.5)
    t_hi = min(streams.duration_s, after_s, max(detected.t_end_s, detected.t_start_s + slowest) + settings.tail_s)
    return entry_lo, t_lo, t_hi


def excluded_seconds(excluded: Exclusions, t_lo: float, t_hi: float, rate_hz: float) -> float:
    """Time within [t_lo, t_hi] (s) that ``excluded`` covers, on the sample grid of ``rate_hz``."""
    if excluded.starts.size == 0 or t_hi <= t_lo:
        return 0.0
    grid = np.arange(math.floor(t_lo * rate_hz), math.ceil(t_hi * rate_hz) + 1) / rate_hz
    return float(np.count_nonzero(excluded(grid))) / rate_hz


@dataclass(frozen=True)
class EventAlignment:
    """Where a twin crossing sits in a bag without vehicle/position: ``lag_s`` is the bag time (s after the
    first IMU stamp ``t0_ns``) of the twin's t = 0, fitted within the first detected event."""

    lag_s: float
    t0_ns: int
    detected: DetectedEvent
    events: int
    sensors: tuple[str, ...]
    index: int = 0                  # which detected event (0: the first)

    def to_json(self) -> dict[str, Any]:
        """The ``alignment`` entry of ``bag compare --json``."""
        return {'method': 'event', 'lag_s': self.lag_s, 'event': self.detected.to_json(), 'event_index': self.index,
                'events_detected': self.events, 'sensors': list(self.sensors)}


def align_to_event(bag: str | os.PathLike[str], twin: Any, sensors: Sequence[str] | None = None,
                   lowpass_hz: float | None = PAPER_LOWPASS_HZ, highpass_hz: float | None = None,
                   gravity: str = 'auto', allow_partial: bool = False, tail_s: float = 5.0,
                   detector: Mapping[str, Any] | None = None, event: int = 0) -> EventAlignment | None:
    """Align the twin ``signals`` (a TwinSignals) with the first vehicle event of ``bag``: the event is found
    first (streaming detector), then the lag is the minimum of the misfit Σ(bag − twin)² over the event
    (the twin continued in free vibration as far as the window needs: the free vibration anchors the
    phase), whole samples by FFT, then refined between samples. Unlike a correlation maximum over a whole
    ringing record, this cannot slip by whole cycles. None when no event is detected."""
    from scipy import optimize

    from vbi_twin.analysis.identify import lag_misfits
    from vbi_twin.signals.dsp import UniformSignal, antialias
    names = list(sensors) if sensors else sorted(twin.sensors)
    streams = BagStreams(bag, names, float(twin.gravity), gravity, allow_partial)
    detected = detect_events(streams, detector)
    if not detected:
        return None
    if event >= len(detected):
        raise FieldError('event', f'the bag has {len(detected)} detected vehicle events (0 to {len(detected) - 1}), '
                                  f'got {event}')
    first = detected[event]
    before = detected[event - 1].t_end_s if event > 0 else 0.0
    sos = design_band(streams.rate_hz, lowpass_hz, highpass_hz)
    fs = streams.rate_hz
    raw = np.vstack([twin.sensors[name] for name in names])
    peak = np.abs(raw).max()
    response_s = float(np.argmax(np.abs(raw).max(axis=0) > 1e-6 * peak)) * twin.dt if peak > 0 else 0.0
    crossing = twin.crossing_duration
    lag_lo = max(-response_s, first.t_start_s - response_s - crossing - 0.5, before - response_s)
    lag_hi = first.t_start_s - response_s + 0.25
    after = detected[event + 1].t_start_s - 0.5 if len(detected) > event + 1 else math.inf
    t_lo = max(0.0, before, lag_lo + response_s - 0.5)
    t_hi = min(streams.duration_s, after, max(first.t_end_s, first.t_start_s + crossing) + tail_s,
               lag_lo + twin.duration)
    t, measured, _ = _event_window(streams, first, t_lo, t_hi, sos)
    curves = [UniformSignal(antialias(twin.sensors[name], twin.fs, fs), twin.fs) for name in names]

    def predicted(lag: float) -> np.ndarray:
        out = np.vstack([c(t - lag) for c in curves])
        return np.vstack([StreamFilter(sos)(row) for row in out])

    # whole samples: the template from a lag before the window start (its part before t_lo is cut off)
    shift = max(0, int(math.floor((t[0] - lag_lo) * fs)) + 1)   # the window may start before the earliest lag
    start = t[0] - shift / fs
    template = np.vstack([StreamFilter(sos)(c(np.arange(t.size + shift) / fs)) for c in curves])
    padded = np.hstack([np.zeros((len(names), shift)), measured])
    lags = np.arange(max(0, int(math.ceil((lag_lo - start) * fs))),
                     min(padded.shape[1] - 2, int(math.floor((lag_hi - start) * fs))) + 1)
    sse, _ = lag_misfits(padded, template, lags)
    best = start + lags[int(np.argmin(sse))] / fs
    sol = optimize.minimize_scalar(lambda lag: float(np.sum((measured - predicted(lag)) ** 2)),
                                   bounds=(best - 1.0 / fs, best + 1.0 / fs), method='bounded',
                                   options={'xatol': 1e-6 / fs})
    return EventAlignment(lag_s=float(sol.x), t0_ns=streams.t0_ns, detected=first, events=len(detected),
                          sensors=tuple(names), index=event)


def twin_start_in_bag(bag: str | os.PathLike[str], built: Any, sensors: Sequence[str] | None = None) -> float | None:
    """Bag stamp (s since the stamps' epoch) of the twin's t = 0 for a bag without vehicle/position: the
    scenario's crossing (continued in free vibration) aligned with the first vehicle event
    (:func:`align_to_event`); None when the bag has no event. For ``twin --replay``."""
    from vbi_twin.analysis.twin import continue_free, signals_from_result
    from vbi_twin.scenario import run
    longer = dataclasses.replace(built, duration=float(built.duration) + 2 * float(built.dt))
    result = run(longer).result
    twin = continue_free(signals_from_result(longer, result), longer, result, longer.duration + 30.0)
    found = align_to_event(bag, twin, sensors)
    return None if found is None else found.t0_ns * 1e-9 + found.lag_s


@dataclass
class EventsReport:
    """``bag events``: what was read and the identified events (times in s after the first IMU stamp)."""

    bag: str
    scenario: str
    synthetic: bool
    storage: str
    rate_hz: float
    duration_s: float
    sensors: tuple[str, ...]
    events: list[IdentifiedEvent]
    nominal_mass_kg: float
    warnings: list[str] = field(default_factory=list)
    overview: list[tuple[float, float]] = field(default_factory=list, repr=False)
    timings: dict[str, float] = field(default_factory=dict)       # s: detect (the streaming pass), identify
    quality: dict[str, TopicQuality] = field(default_factory=dict)  # the content checks per sensor
    excluded_s: dict[str, float] = field(default_factory=dict)      # s of record excluded per sensor

    def to_json(self) -> dict[str, Any]:
        """The ``bag events --json`` object."""
        return {'bag': self.bag, 'scenario': self.scenario, 'synthetic': self.synthetic, 'storage': self.storage,
                'rate_hz': self.rate_hz, 'duration_s': self.duration_s, 'sensors': list(self.sensors),
                'nominal_mass_kg': self.nominal_mass_kg, 'warnings': list(self.warnings),
                'timing_s': {k: round(v, 3) for k, v in self.timings.items()},
                'quality': {name: {**q.to_json(), 'topic': q.topic,
                                   'excluded_s': round(self.excluded_s.get(name, 0.0), 6)}
                            for name, q in self.quality.items()},
                'events': [e.to_json() for e in self.events]}


def find_events(bag: str | os.PathLike[str], built: Any, progress: Progress | None = None,
                **options: Any) -> list[IdentifiedEvent]:
    """Every vehicle crossing of ``bag``, detected (streaming) and identified by fitting the twin of
    ``built``; ``options`` are :class:`EventOptions` fields."""
    return events_report(bag, built, progress, **options).events


def events_report(bag: str | os.PathLike[str], built: Any, progress: Progress | None = None,
                  identified: Callable[[int, int], None] | None = None, **options: Any) -> EventsReport:
    """:func:`find_events` with what was read, the warnings and the record overview for a plot;
    ``identified(i, n)`` is called after each of the n events."""
    opts = EventOptions(**options)
    opts.validate()
    sensors = list(opts.sensors) if opts.sensors else sorted(built.sensors)
    for name in sensors:
        if name not in built.sensors:
            raise FieldError('sensors', f'{name!r} is not a scenario sensor; scenario sensors: '
                                        f'{", ".join(sorted(built.sensors))}')
    streams = BagStreams(bag, sensors, float(built.gravity), opts.gravity, opts.allow_partial, opts.block_size)
    overview: list[tuple[float, float]] = []
    t0 = time.perf_counter()
    detected = detect_events(streams, opts.detector, progress, overview)
    t1 = time.perf_counter()
    for name in sensors:
        streams.quality[name].refuse(opts.allow_partial, 'rerun with --allow-partial to exclude the bad stretches '
                                                         '(events that overlap them are flagged, not fitted)')
    settle = max(settling_time_s(opts.lowpass_hz, opts.highpass_hz, 4), _WARMUP_S)
    excluded = streams.exclusions(settle)
    out = []
    warnings = list(streams.warnings)
    identifier = LoadIdentifier(streams, built, opts) if opts.model == 'moving_load' else None
    for i, event in enumerate(detected):
        before = detected[i - 1].t_end_s if i > 0 else 0.0
        after = detected[i + 1].t_start_s - 0.5 if i + 1 < len(detected) else math.inf
        if identifier is not None:
            _, t_lo, t_hi = identifier.window(event, before, after)
        else:
            _, t_lo, t_hi = fit_window(streams, built, event, opts, before, after)
        lost = excluded_seconds(excluded, max(0.0, t_lo - max(_WARMUP_S, _REST_S)), t_hi, streams.rate_hz)
        if lost > 0:
            out.append(_flagged(event, sensors, lost))
            warnings.append(f'event at {event.t_start_s:.3f} s: {lost:.3f} s of its window lie in excluded '
                            'stretches (gaps or refused samples): flagged, not fitted')
        elif identifier is not None:
            found = identifier.identify(event, before_s=before, after_s=after)
            first = len(out)
            for e in found:
                e.overlaps_with = tuple(first + k for k in e.overlaps_with)
            out.extend(found)
            for e in found:
                if not e.explained:
                    warnings.append(f'vehicle at {e.t_enter_s:.3f} s: the fit residual is {e.misfit_ratio:.1f}× the '
                                    'ambient level before the event: the moving-load model does not explain it; its '
                                    'σ are widened by that ratio / 3')
            if identified is not None:
                identified(i, len(detected))
            continue
        else:
            out.append(identify_event(streams, built, event, opts, before_s=before, after_s=after))
        if out[-1].overlap:
            warnings.append(f'event at {event.t_start_s:.3f} s: the fit residual is {out[-1].misfit_ratio:.1f}× the '
                            'ambient level before it: one vehicle does not explain it (several vehicles on the '
                            'deck at once, or a model that does not fit); its figures are not one vehicle\'s')
        if identified is not None:
            identified(i, len(detected))
    if streams.info.synthetic:
        warnings.append('bag is SYNTHETIC (labelled by vbi-twin bag synth): not a measurement')
    if len(built.traffic.vehicles) > 1 and opts.model == 'twin':
        warnings.append(f'the scenario has {len(built.traffic.vehicles)} vehicles: events are fitted with vehicle 0 '
                        f'({built.traffic.vehicles[0].name!r}) alone')
    warnings.extend(dict.fromkeys(str(err) for err in streams.damage))
    warnings.extend(f'{q.topic}: {q.summary()}: these samples are left out, and the stretches (plus {settle:.3g} s '
                    'of filter settling after each gap) excluded' for q in streams.quality.values() if not q.intact)
    return EventsReport(bag=str(bag), scenario=str(built.scenario.name), synthetic=streams.info.synthetic,
                        storage=streams.info.storage, rate_hz=streams.rate_hz, duration_s=streams.duration_s,
                        sensors=streams.sensors, events=out,
                        nominal_mass_kg=vehicle_mass_kg(built.traffic.vehicles[0], float(built.gravity)),
                        warnings=warnings, overview=overview, quality=dict(streams.quality),
                        excluded_s={name: excluded_seconds(streams.exclusions_of(name, settle), 0.0,
                                                           streams.duration_s, streams.rate_hz) for name in sensors},
                        timings={'detect': t1 - t0, 'identify': time.perf_counter() - t1})


def _flagged(detected: DetectedEvent, sensors: Sequence[str], excluded_s: float) -> IdentifiedEvent:
    """A detected event left unfitted because its window overlaps an excluded stretch (figures NaN)."""
    nan = math.nan
    return IdentifiedEvent(t_enter_s=nan, speed_m_s=nan, mass_kg=nan, mass_scale=nan, sigma_t_enter_s=nan,
                           sigma_speed_m_s=nan, sigma_mass_kg=nan, correlation=dict.fromkeys(sensors, nan),
                           nrmse=dict.fromkeys(sensors, nan), daf=nan, detected=detected, excluded_s=excluded_s)


def events_csv(report: EventsReport) -> str:
    """One row per event: the JSON figures, per-sensor metrics as ``correlation_<sensor>``/``nrmse_<sensor>``."""
    import csv
    import io
    keys = ['t_enter_s', 'sigma_t_enter_s', 'speed_m_s', 'sigma_speed_m_s', 'mass_kg', 'sigma_mass_kg', 'mass_scale',
            'daf', 'bridge_frequency_scale', 'bridge_damping_added']
    head = ['event', *keys, *(f'correlation_{s}' for s in report.sensors), *(f'nrmse_{s}' for s in report.sensors),
            't_start_s', 't_end_s', 'peak_m_s2', 'excluded_s', 'model', 'direction', 'axle_groups', 'spacing_m',
            'overlaps_with']
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator='\n')
    writer.writerow(head)
    for i, e in enumerate(report.events):
        writer.writerow([i, *(repr(float(getattr(e, k))) for k in keys),
                         *(repr(float(e.correlation[s])) for s in report.sensors),
                         *(repr(float(e.nrmse[s])) for s in report.sensors),
                         repr(e.detected.t_start_s), repr(e.detected.t_end_s), repr(e.detected.peak_m_s2),
                         repr(e.excluded_s), e.model, e.direction, e.axle_groups, repr(float(e.spacing_m)),
                         ' '.join(str(k) for k in e.overlaps_with)])
    return buf.getvalue()
