"""Compare a recorded (or synthetic) IMU bag with the twin, streaming, in bounded memory.

Pipeline per sensor ``bridge/imu/<name>`` (docs/bags.md):

1. **Gravity and sign.** A REP-145 IMU reads ``+g`` on z at rest. ``gravity='auto'`` takes the medians
   of z and of |a| over the bag's first second: |a| ≈ g and z ≈ +g → REP 145; z ≈ -g → the sensor's z
   points down, the sign is flipped; |a| ≈ 0 → gravity was already removed; |a| ≈ g but z not ±g → the
   z axis is not vertical (an error beyond 25°, a warning beyond 5°). The constant level is then the
   median z over the rest period before the crossing (≥ 0.25 s), else a bias fitted against the twin
   (with a warning). ``'scenario'`` subtracts exactly the scenario's g; ``'none'`` nothing. The twin's
   deck acceleration is upward, without gravity.
2. **Time base and resampling.** Header stamps (log time if a stamp is 0), relative to the first IMU
   stamp of the bag, are interpolated onto a uniform grid at the sensor's own rate (median stamp
   spacing); the twin (any dt) is anti-aliased for that rate and evaluated on the same grid by cubic
   interpolation.
3. **Alignment.** ``lag_s`` is the bag time of the twin's t = 0: from ``vehicle/position`` when present
   (median of t_bag − t_twin(x) over the first crossing), otherwise from the first vehicle event the
   streaming detector finds, within which the misfit of the twin (continued in free vibration) is
   minimised (``events.align_to_event``: it cannot slip by whole cycles); ``align='xcorr'`` keeps the
   peak of the cross-correlation over the whole bag.
4. **Filtering.** The paper's 32 Hz low-pass (Butterworth, order 4, causal, state carried across
   blocks) or a configured band, applied identically to both signals (same delay on both).
5. **Metrics** over the window where the twin is defined (``window='twin'``) or the whole bag
   (``'full'``, the twin being 0 outside its crossing): correlation, rms_error, nrmse (= rms_error /
   rms(twin)), peak_ratio (= max|bag| / max|twin|), and Welch-PSD peaks of both signals.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vbi_twin.analysis.imu_streams import ImuProbe as _Probe
from vbi_twin.analysis.imu_streams import gravity_convention as _gravity
from vbi_twin.analysis.imu_streams import imu_stamps as _stamps
from vbi_twin.analysis.imu_streams import probe_imus as _probe
from vbi_twin.analysis.twin import TwinSignals
from vbi_twin.bags.cdr import SensorBlock, decode_point_stamped
from vbi_twin.bags.errors import BagCorruptError, BagError, BagQualityError
from vbi_twin.bags.reader import BagInfo, bag_info, iter_raw, iter_sensor_blocks, read_positions
from vbi_twin.bags.topics import (
    SENSOR_KINDS,
    VEHICLE_IMU_TOPIC,
    VEHICLE_POSITION_TOPIC,
    bridge_imu_sensors,
    bridge_sensors,
    find_topic,
    imu_topic,
    resolve_topic,
)
from vbi_twin.errors import FieldError
from vbi_twin.numbers import finite_or_none as _num
from vbi_twin.signals.dsp import (
    PAPER_LOWPASS_HZ,
    GridResampler,
    PairStatistics,
    StreamFilter,
    StreamingWelch,
    StreamingXcorr,
    UniformSignal,
    antialias,
    design_band,
    dominant_frequencies,
    side_lobe_separation_hz,
)
from vbi_twin.signals.quality import (
    MAX_BACKWARD_FRACTION,
    Exclusions,
    QualityChecker,
    TopicQuality,
    check_positions,
    settling_time_s,
)

LOG = logging.getLogger(__name__)

GRAVITY_MODES = ('auto', 'scenario', 'none')
WINDOW_MODES = ('twin', 'full')
ALIGN_MODES = ('auto', 'position', 'event', 'xcorr', 'none')
_PLOT_POINTS = 4000
_VEHICLE = 'vehicle'           # channel key of the vehicle IMU (reported beside the bridge sensors)


@dataclass(frozen=True)
class CompareOptions:
    """Comparison settings.

    lowpass_hz / highpass_hz: filter band applied to both signals (Hz; None disables that edge);
    gravity: auto | scenario | none; window: twin | full; align: auto | position | event | xcorr | none;
    psd_segment_s: Welch segment length (s); max_peaks: peaks reported per PSD; fmin_hz: lowest
    peak frequency (Hz); sensors: restrict to these names (else every scenario sensor must have its
    bridge/imu topic in the bag); allow_partial: compare the readable part of
    a damaged bag; block_size: messages decoded per block; include_vehicle: also compare vehicle/imu
    with the twin's body bounce acceleration when both exist.
    """

    lowpass_hz: float | None = PAPER_LOWPASS_HZ
    highpass_hz: float | None = None
    filter_order: int = 4
    gravity: str = 'auto'
    window: str = 'twin'
    align: str = 'auto'
    psd_segment_s: float = 8.0
    max_peaks: int = 5
    fmin_hz: float = 0.5
    sensors: tuple[str, ...] | None = None
    allow_partial: bool = False
    block_size: int = 16384
    include_vehicle: bool = True
    event: int = 0                  # without vehicle/position: the detected vehicle event aligned with (0: first)

    def validate(self) -> None:
        """Raise FieldError naming the bad field and its allowed values."""
        if self.gravity not in GRAVITY_MODES:
            raise FieldError('gravity', f'must be one of {", ".join(GRAVITY_MODES)}, got {self.gravity!r}')
        if self.window not in WINDOW_MODES:
            raise FieldError('window', f'must be one of {", ".join(WINDOW_MODES)}, got {self.window!r}')
        if self.align not in ALIGN_MODES:
            raise FieldError('align', f'must be one of {", ".join(ALIGN_MODES)}, got {self.align!r}')
        for name in ('lowpass_hz', 'highpass_hz'):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise FieldError(name.replace('_hz', ''), f'must be > 0 Hz, got {value}')
        if not 1 <= self.filter_order <= 12:
            raise FieldError('filter_order', f'must be in [1, 12], got {self.filter_order}')
        if not (math.isfinite(self.psd_segment_s) and self.psd_segment_s > 0):
            raise FieldError('psd_segment', f'must be > 0 s, got {self.psd_segment_s}')
        if not 1 <= self.max_peaks <= 50:
            raise FieldError('max_peaks', f'must be in [1, 50], got {self.max_peaks}')
        if self.block_size < 16:
            raise FieldError('block_size', f'must be ≥ 16, got {self.block_size}')
        if self.event < 0:
            raise FieldError('event', f'must be ≥ 0, got {self.event}')


@dataclass
class SensorComparison:
    """Comparison of one sensor (accelerations in m/s², times in s, frequencies in Hz)."""

    name: str
    topic: str
    rate_hz: float
    samples: int
    correlation: float
    rms_error: float
    nrmse: float
    peak_ratio: float
    lag_s: float
    lag_method: str
    dominant_frequencies_hz: list[float]
    twin_dominant_frequencies_hz: list[float]
    gravity_convention: str
    rest_level: float
    bias: float = 0.0
    bias_method: str = 'none'        # rest_period | fitted_to_twin | none
    xcorr_peak: float | None = None
    quality: TopicQuality | None = None
    excluded_s: float = 0.0          # time of the compared window left out (gaps and filter settling), s
    kind: str = 'imu'                # imu | strain | displacement: the unit of the values (m/s², m/m, m)
    psd_freqs: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    psd_bag: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    psd_twin: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    plot_t: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    plot_bag: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    plot_twin: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def to_json(self) -> dict[str, Any]:
        """The JSON entry of this sensor (NaN → null); a gauge's levels are in its own unit."""
        entry = self._json()
        if self.kind != 'imu':
            entry['rest_level'] = entry.pop('rest_level_m_s2')
            entry['bias'] = entry.pop('bias_m_s2')
        return {'kind': self.kind, 'unit': SENSOR_KINDS[self.kind].unit, **entry}

    def _json(self) -> dict[str, Any]:
        return {
            'topic': self.topic, 'rate_hz': _num(self.rate_hz), 'samples': self.samples,
            'correlation': _num(self.correlation), 'rms_error': _num(self.rms_error), 'nrmse': _num(self.nrmse),
            'peak_ratio': _num(self.peak_ratio), 'lag_s': _num(self.lag_s), 'lag_method': self.lag_method,
            'dominant_frequencies_hz': [round(f, 4) for f in self.dominant_frequencies_hz],
            'twin_dominant_frequencies_hz': [round(f, 4) for f in self.twin_dominant_frequencies_hz],
            'gravity_convention': self.gravity_convention, 'rest_level_m_s2': _num(self.rest_level),
            'bias_m_s2': _num(self.bias), 'bias_method': self.bias_method,
            'xcorr_peak': _num(self.xcorr_peak) if self.xcorr_peak is not None else None,
            'excluded_s': round(self.excluded_s, 6),
            'quality': self.quality.to_json() if self.quality is not None else None,
        }


@dataclass
class ComparisonResult:
    """All sensors of one bag against one twin crossing."""

    bag: str
    scenario: str
    synthetic: bool
    storage: str
    window: str
    lowpass_hz: float | None
    highpass_hz: float | None
    sensors: dict[str, SensorComparison]
    alignment: dict[str, Any]
    vehicle: SensorComparison | None = None
    partial: bool = False
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The ``bag compare --json`` object."""
        return {
            'bag': self.bag, 'scenario': self.scenario, 'synthetic': self.synthetic, 'storage': self.storage,
            'filter': {'lowpass_hz': self.lowpass_hz, 'highpass_hz': self.highpass_hz},
            'window': self.window, 'alignment': self.alignment, 'partial': self.partial,
            'warnings': list(self.warnings),
            'sensors': {name: s.to_json() for name, s in self.sensors.items()},
            'vehicle': self.vehicle.to_json() if self.vehicle is not None else None,
        }


# ------------------------------------------------------------------------------------------------
# streaming helpers
# ------------------------------------------------------------------------------------------------

_MIN_REST_S = 0.25       # shortest rest period (before the twin's t = 0) whose level is removed


def _rest_level(probe: _Probe, t0_ns: int, lag_s: float) -> float | None:
    """Median z over the rest period: the bag's first second before the twin's t = 0 (None if shorter
    than _MIN_REST_S)."""
    rest = probe.head_z[(probe.head_stamps - t0_ns) * 1e-9 < lag_s]
    if rest.size < max(8, _MIN_REST_S * probe.rate_hz):
        return None
    return float(np.median(rest))


def _twin_on_grid(values: np.ndarray, twin: TwinSignals, fs: float) -> UniformSignal:
    return UniformSignal(antialias(values, twin.fs, fs), twin.fs)


# ------------------------------------------------------------------------------------------------
# the per-channel state, filled in by the steps of compare_bag
# ------------------------------------------------------------------------------------------------

@dataclass
class _Channel:
    """One compared channel (a bridge sensor, or the vehicle IMU) as the steps of compare_bag fill it in.

    The bag's dynamic vertical acceleration is ``sign·(z − offset)`` (m/s²), on the bag time base
    ``(stamp − t0) s``; the twin's t = 0 is at bag time ``lag_s``.
    """

    name: str
    topic: str
    probe: _Probe
    twin: UniformSignal                       # twin prediction, anti-aliased for the channel's rate
    sos: np.ndarray | None = None             # the band filter (step 4), None: unfiltered
    offset: float = 0.0                       # m/s²
    sign: float = 1.0
    convention: str = ''
    level_from_rest: bool = False             # gravity 'auto': the constant level is still to be removed
    fit_bias: bool = False                    # no rest period: bias fitted against the twin after filtering
    bias: float = 0.0                         # m/s²
    bias_method: str = 'none'                 # rest_period | fitted_to_twin | none
    lag_s: float = 0.0
    lag_method: str = 'none'
    xcorr_peak: float | None = None
    window: tuple[float, float] = (0.0, 0.0)  # compared bag-time window, s
    quality: TopicQuality | None = None       # what the content checks found (step 2)
    excluded: Exclusions = field(default_factory=lambda: Exclusions([]))
    kind: str = 'imu'                         # imu | strain | displacement

    def checker(self, t0_ns: int) -> QualityChecker:
        """A fresh content checker for a pass over the channel's topic: it drops the same samples."""
        return QualityChecker(self.topic, self.fs, t0_ns)

    @property
    def fs(self) -> float:
        """Sample rate (Hz) of the channel and of its comparison grid."""
        return self.probe.rate_hz


@dataclass
class _Source:
    """The bag being compared: its info, the channels' topics, the damage found while reading."""

    path: Path
    info: BagInfo
    topics: dict[str, str]                    # channel name -> absolute topic
    salvage: bool
    warnings: list[str] = field(default_factory=list)
    damage: list[BagCorruptError] = field(default_factory=list)
    t0_ns: int = 0                            # first IMU stamp of the compared bridge sensors
    kinds: dict[str, str] = field(default_factory=dict)   # channel name -> sensor kind (imu when absent)

    def kind(self, name: str) -> str:
        """The sensor kind of channel ``name``."""
        return self.kinds.get(name, 'imu')

    def blocks(self, topics, block_size: int, **kw):
        """(topic, SensorBlock) of the channels' ``topics``, each topic's reading of its kind."""
        kind_of_topic = {topic: self.kind(name) for name, topic in self.topics.items()}
        return iter_sensor_blocks(self.path, {t: kind_of_topic[t] for t in topics}, block_size,
                                  salvage=self.salvage, damage=self.damage, **kw)

    @property
    def end_s(self) -> float:
        """Bag time of the last message, s."""
        return (self.info.end_ns - self.t0_ns) * 1e-9


class _SensorStream:
    """Streaming state of one channel's metrics pass: resampling, filters, metrics, PSD, plot decimation."""

    def __init__(self, channel: _Channel, t0_ns: int, opts: CompareOptions) -> None:
        self.channel = channel
        self.fs = channel.fs
        self.t0_ns = t0_ns
        self.grid = GridResampler(self.fs)
        self.filter_bag = StreamFilter(channel.sos, steady_start=True)
        self.filter_twin = StreamFilter(channel.sos)
        self.stats = PairStatistics()
        start, end = channel.window
        n_window = max(8, int((end - start) * self.fs))
        nperseg = int(max(8, min(n_window, round(opts.psd_segment_s * self.fs))))
        nfft = max(4096, 1 << int(math.ceil(math.log2(nperseg))))
        self.welch_bag = StreamingWelch(self.fs, nperseg, nfft)
        self.welch_twin = StreamingWelch(self.fs, nperseg, nfft)
        self.min_separation_hz = side_lobe_separation_hz(self.fs, nperseg)   # Hann main + first side lobe
        self.plot_stride = max(1, n_window // _PLOT_POINTS)
        self.plot: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.checker = channel.checker(t0_ns)
        self.excluded_points = 0
        self._after_exclusion = False     # the last grid point fed was excluded

    def feed(self, block: SensorBlock) -> None:
        """Resample a block's usable samples onto the grid, filter both signals, accumulate the grid points
        inside the window that no gap excludes."""
        ch = self.channel
        stamps = _stamps(block)
        z = block.value
        usable = self.checker.push(stamps, block.checked)        # an IMU: x, y, z (gravity reads all three)
        ks, values = self.grid((stamps[usable] - self.t0_ns) * 1e-9, z[usable])
        if ks.size == 0:
            return
        t_grid = ks / self.fs
        bag = self.filter_bag(ch.sign * (values - ch.offset))
        twin = self.filter_twin(ch.twin(t_grid - ch.lag_s))
        inside = (t_grid >= ch.window[0]) & (t_grid <= ch.window[1])
        if not inside.any():
            return
        excluded = ch.excluded(t_grid) & inside
        self.excluded_points += int(np.count_nonzero(excluded))
        for run in _runs(inside & ~excluded):
            if excluded[run.start - 1] if run.start > 0 else self._after_exclusion:
                self.welch_bag.break_run()            # a PSD segment never spans an excluded stretch
                self.welch_twin.break_run()
            m, tw = bag[run], twin[run]
            self.stats.update(m, tw)
            self.welch_bag.update(m)
            self.welch_twin.update(tw)
        self._after_exclusion = bool(excluded[-1])
        sel = inside & ((ks % self.plot_stride) == 0)
        self.plot.append((t_grid[sel], np.where(excluded[sel], np.nan, bag[sel]), twin[sel]))


def _runs(mask: np.ndarray) -> list[slice]:
    """The runs of consecutive True in a boolean mask, as slices."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [slice(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


# ------------------------------------------------------------------------------------------------
# the steps
# ------------------------------------------------------------------------------------------------

def _open_source(path: Path, twin: TwinSignals, opts: CompareOptions) -> _Source:
    """The bag checked once (every record), and the channels to compare: the scenario sensors (or
    ``opts.sensors``) and the vehicle IMU when both the bag and the twin have it."""
    info = bag_info(path, verify=True)      # every record checked once (cached for the passes below)
    if info.damaged and not opts.allow_partial:
        raise BagCorruptError(str(path), f'truncated or corrupted: {"; ".join(info.warnings)}')
    source = _Source(path, info, {}, opts.allow_partial, warnings=[*info.warnings, *info.notes])
    if info.synthetic:
        source.warnings.append('bag is SYNTHETIC (labelled by vbi-twin bag synth): this is not a validation '
                               'against measurements')
    in_bag = bridge_imu_sensors(info.topics)
    bag_topics = ', '.join(sorted(info.topics)) or '(no topics)'
    if opts.sensors:
        wanted = list(dict.fromkeys(opts.sensors))
    else:
        wanted = sorted(twin.sensors)
        missing = [s for s in wanted if s not in in_bag]
        if missing:
            what = 'none of the twin\'s IMU topics' if len(missing) == len(wanted) else 'no IMU topic for ' + (
                'scenario sensor' if len(missing) == 1 else 'scenario sensors') + ' ' + ', '.join(
                repr(m) for m in missing)
            raise BagError(str(path), f'bag has {what} ({", ".join(imu_topic(m) for m in missing)}); the bag '
                                      f'has: {bag_topics}. Compare only some sensors with --sensor NAME '
                                      '(repeatable)')
    wanted_gauges = [name for name in wanted if name in twin.gauges]
    wanted = [name for name in wanted if name not in twin.gauges]
    for name in wanted:
        if name not in twin.sensors:
            raise BagError(f'--sensor {name}', f'not a scenario sensor; scenario sensors: '
                                               f'{", ".join(sorted([*twin.sensors, *twin.gauges]))}')
        if name not in in_bag:
            resolve_topic(imu_topic(name), info.topics)   # raises, listing the bag's topics
    for name in sorted(set(twin.sensors) - set(wanted)):
        source.warnings.append(f'scenario sensor {name!r} not compared (restricted by --sensor)')
    if opts.sensors and not wanted and wanted_gauges:
        raise BagError('--sensor', 'compare at least one IMU: the alignment and the time base are the IMUs\'')
    source.topics = {name: in_bag[name] for name in wanted}
    for name in sorted(twin.gauges):       # strain gauges and displacement sensors the bag has
        kind = twin.gauge_kinds[name]
        topic = bridge_sensors(info.topics, kind).get(name)
        if opts.sensors and name not in opts.sensors:
            source.warnings.append(f'scenario sensor {name!r} not compared (restricted by --sensor)')
        elif topic is None:
            source.warnings.append(f'scenario {kind} sensor {name!r} not compared: the bag has no '
                                   f'{SENSOR_KINDS[kind].prefix}{name}')
        else:
            source.topics[name], source.kinds[name] = topic, kind
    vehicle_topic = find_topic(VEHICLE_IMU_TOPIC, info.topics)
    if opts.include_vehicle and vehicle_topic is not None and twin.vehicle_az is not None:
        source.topics[_VEHICLE] = vehicle_topic
    return source


def _time_base(source: _Source, twin: TwinSignals) -> list[_Channel]:
    """Step 2 (time base): each channel's rate and first stamp from the start of its topic, the bag's t0
    (first IMU stamp of the bridge sensors), and the twin anti-aliased for the channel's rate."""
    probes = _probe(source.path, source.topics, source.salvage, source.damage, source.kinds)
    source.t0_ns = min(probes[name].first_ns for name in source.topics
                       if name != _VEHICLE and source.kind(name) == 'imu')
    values = {name: twin.vehicle_az if name == _VEHICLE else twin.gauges[name] if name in source.kinds
              else twin.sensors[name] for name in source.topics}
    return [_Channel(name, topic, probes[name], _twin_on_grid(values[name], twin, probes[name].rate_hz),
                     kind=source.kind(name)) for name, topic in source.topics.items()]


def _check_content(source: _Source, channels: list[_Channel], opts: CompareOptions) -> None:
    """Step 2 (time base), continued: gaps, non-finite or implausible values, duplicate and backward
    stamps of each channel's topic over the whole bag (one streaming pass). A topic that is not intact
    is refused (BagQualityError, exit 2) unless ``opts.allow_partial``; then its bad stretches, plus the
    filter's settling time after each, are excluded from every metric and reported."""
    by_topic = {ch.topic: ch for ch in channels}
    checkers = {ch.topic: ch.checker(source.t0_ns) for ch in channels}
    for topic, block in source.blocks(by_topic, opts.block_size):
        checkers[topic].push(_stamps(block), block.checked)     # x, y, z of an IMU: gravity reads all three
    settle = settling_time_s(opts.lowpass_hz, opts.highpass_hz, opts.filter_order)
    for topic, checker in checkers.items():
        ch = by_topic[topic]
        ch.quality = checker.finish()
        ch.quality.refuse(opts.allow_partial)
        ch.excluded = Exclusions(ch.quality.gaps, settle)
        if not ch.quality.intact:
            source.warnings.append(f'{topic}: {ch.quality.summary()}: these samples and stretches (plus '
                                   f'{settle:.3g} s of filter settling after each gap) are left out, nothing is '
                                   'interpolated across them')


def _gravity_and_sign(ch: _Channel, gravity: float, opts: CompareOptions, warnings: list[str]) -> None:
    """Step 1 (gravity and sign): the convention of the channel's z axis, from its first second."""
    ch.offset, ch.sign, ch.convention, ch.level_from_rest, notes = _gravity(
        opts.gravity, ch.probe.rest_level, ch.probe.rest_norm, gravity, ch.name, ch.topic)
    warnings.extend(notes)


def _design_filter(ch: _Channel, opts: CompareOptions) -> None:
    """Step 4 (filtering): the band filter for the channel's rate, applied alike to bag and twin."""
    try:
        ch.sos = design_band(ch.fs, opts.lowpass_hz, opts.highpass_hz, opts.filter_order)
    except FieldError as err:
        raise FieldError(err.field, f'{err.message} (sensor {ch.name!r} is sampled at {ch.fs:g} Hz)') from None


def _align(source: _Source, channels: list[_Channel], twin: TwinSignals, opts: CompareOptions) -> dict[str, Any]:
    """Step 3 (alignment): each channel's ``lag_s`` (bag time of the twin's t = 0), from vehicle/position
    when the bag has it (``auto``), else by cross-correlation; returns the ``alignment`` JSON entry."""
    info = source.info
    method = opts.align
    if method == 'auto':
        method = 'position' if find_topic(VEHICLE_POSITION_TOPIC, info.topics) is not None else 'event'
    if method == 'position':
        topic = resolve_topic(VEHICLE_POSITION_TOPIC, info.topics)     # raises, listing topics
        lag = _position_lag(source.path, topic, source.t0_ns, twin, source.salvage, source.damage, source.warnings)
        if lag is not None:
            for ch in channels:
                ch.lag_s, ch.lag_method = lag, 'vehicle_position'
            return {'method': 'vehicle_position', 'lag_s': lag, 'topic': topic}
        if opts.align == 'position':
            raise BagError(topic, f'no vehicle positions inside the twin\'s travel '
                                  f'[{twin.vehicle_x[0]:.3g}, {twin.vehicle_x[-1]:.3g}] m')
        source.warnings.append(f'{topic}: no usable positions; aligning by the first vehicle event')
        method = 'event'
    partial = [ch.topic for ch in channels if ch.quality is not None and not ch.quality.intact]
    if method == 'event' and partial:            # the event fit reads every sample: keep it to intact topics
        source.warnings.append(f'aligning by cross-correlation, not by the first vehicle event: '
                               f'{", ".join(partial)} {"has" if len(partial) == 1 else "have"} excluded stretches')
        method = 'xcorr'
    if method == 'event':
        from vbi_twin.analysis.events import align_to_event
        found = align_to_event(source.path, twin, [ch.name for ch in channels
                                                   if ch.name != _VEHICLE and source.kind(ch.name) == 'imu'],
                               opts.lowpass_hz, opts.highpass_hz, opts.gravity, source.salvage, event=opts.event)
        if found is not None:
            for ch in channels:
                ch.lag_s, ch.lag_method = found.lag_s, 'event'
            if found.events > 1:
                source.warnings.append(f'{found.events} vehicle events detected; compared with event {found.index} '
                                       f'(at {found.detected.t_start_s:.2f} s); choose another with --event N')
            return found.to_json()
        source.warnings.append('no vehicle event detected in the bag; aligning by cross-correlation')
        method = 'xcorr'
    if method == 'xcorr':
        for ch in channels:
            ch.lag_s, ch.xcorr_peak = _xcorr_lag(source, ch, opts)
            ch.lag_method = 'cross_correlation'
        return {'method': 'cross_correlation', 'lag_s': {ch.name: ch.lag_s for ch in channels}}
    return {'method': 'none', 'lag_s': 0.0}


def first_crossing_positions(bag: Path, topic: str, salvage: bool = False,
                             damage: list[BagCorruptError] | None = None, sign: float = 1.0
                             ) -> tuple[np.ndarray, np.ndarray]:
    """(stamps ns, x m) of the first crossing on a vehicle/position topic: positions while sign·x increases
    (``sign`` +1 a forward vehicle, −1 a reverse one), until it drops (the next crossing). Non-finite
    positions and stamps that repeat or go backwards are not used; stamps going backwards in more than 1 %
    of the messages read are refused (BagQualityError naming the topic), as for the IMUs."""
    stamps: list[int] = []
    xs: list[float] = []
    u_prev = -math.inf                               # sign · x: increasing along the crossing
    latest, seen, backward = -1, 0, 0
    for msg in iter_raw(bag, [topic], salvage=salvage, damage=damage if damage is not None else []):
        stamp, x, _, _ = decode_point_stamped(msg.data, msg.topic, msg.timestamp_ns)
        stamp = stamp or msg.timestamp_ns
        seen += 1
        if stamp <= latest:
            backward += stamp < latest
            continue
        latest = stamp
        if not math.isfinite(x):
            continue
        u = sign * x
        if xs and u < u_prev - 1e-9:
            break                                    # the next crossing starts
        if u > u_prev + 1e-12:
            stamps.append(stamp)
            xs.append(x)
        u_prev = u
    if backward > max(1, MAX_BACKWARD_FRACTION * seen):
        raise BagQualityError(topic, f'{backward} of {seen} header stamps go backwards: the time base cannot be '
                                     'trusted, so the bag cannot be aligned by vehicle position (nothing is '
                                     'sorted or guessed); fix the stamps, or use --align xcorr')
    return np.array(stamps, dtype=np.int64), np.array(xs, dtype=float)


def _position_lag(bag: Path, topic: str, t0_ns: int, twin: TwinSignals, salvage: bool,
                  damage: list[BagCorruptError], warnings: list[str]) -> float | None:
    """Median of t_bag − t_twin(x) over the first crossing in the bag (None if none usable); the crossing
    runs the twin vehicle's way (x increasing forward, decreasing reverse). The positions pass the quality
    gate first (``signals.quality.check_positions``): non-finite or implausible positions and stamps that
    repeat or go backwards are refused (BagQualityError naming the topic), or, with ``salvage``
    (--allow-partial), left out and reported in ``warnings``."""
    all_stamps, all_xs = read_positions(bag, topic, salvage=salvage, damage=damage)
    check_positions(topic, all_stamps, all_xs, t0_ns, salvage, warnings)
    stamps, xs = first_crossing_positions(bag, topic, salvage, damage, twin.direction_sign)
    t_twin = twin.time_at_position(xs)
    ok = np.isfinite(t_twin)
    if np.count_nonzero(ok) < 2:
        return None
    return float(np.median((stamps[ok] - t0_ns) * 1e-9 - t_twin[ok]))


def position_speed(bag: str | os.PathLike[str], salvage: bool = False, deck_length: float | None = None,
                   sign: float = 1.0) -> tuple[float, float, int] | None:
    """(speed m/s, its standard error, positions used) of the first crossing on ``vehicle/position``: the
    least-squares slope of x against the header stamps (over 0 ≤ x ≤ ``deck_length`` when given: the
    crossing itself); None when the bag has no such topic or fewer than 3 usable positions."""
    info = bag_info(bag, verify=False)
    topic = find_topic(VEHICLE_POSITION_TOPIC, info.topics)
    if topic is None:
        return None
    stamps, xs = first_crossing_positions(Path(bag), topic, salvage, sign=sign)
    if deck_length is not None:
        keep = (xs >= 0.0) & (xs <= deck_length)
        stamps, xs = stamps[keep], xs[keep]
    if xs.size < 3:
        return None
    t = (stamps - stamps[0]) * 1e-9
    design = np.column_stack([np.ones_like(t), t])
    coef, *_ = np.linalg.lstsq(design, xs, rcond=None)
    res = xs - design @ coef
    cov = np.linalg.inv(design.T @ design) * float(res @ res) / max(1, xs.size - 2)
    return abs(float(coef[1])), float(np.sqrt(cov[1, 1])), int(xs.size)


def _xcorr_lag(source: _Source, ch: _Channel, opts: CompareOptions) -> tuple[float, float]:
    """(lag s, normalised correlation peak) from a streaming cross-correlation over the whole bag."""
    fs = ch.fs
    n_twin = int(ch.twin.duration * fs) + 1
    template = StreamFilter(ch.sos)(ch.twin(np.arange(n_twin) / fs))
    xcorr = StreamingXcorr(template)
    grid = GridResampler(fs)
    filt = StreamFilter(ch.sos, steady_start=True)
    checker = ch.checker(source.t0_ns)
    first_k: int | None = None
    for _, block in source.blocks([ch.topic], opts.block_size):
        stamps, z = _stamps(block), block.value
        usable = checker.push(stamps, block.checked)
        ks, values = grid((stamps[usable] - source.t0_ns) * 1e-9, z[usable])
        if ks.size:
            if first_k is None:
                first_k = int(ks[0])
            dynamic = ch.sign * (values - ch.offset)
            dynamic[ch.excluded(ks / fs)] = 0.0          # nothing interpolated across a gap: held at rest
            xcorr.update(filt(dynamic))
    # holding the record's final level after its end lets a crossing that ends with the bag (or is cut
    # by it) be found and refined; the level (not zeros) keeps the search blind to a constant offset
    xcorr.update(np.full(xcorr.L // 2, xcorr.tail_level))
    if first_k is None or not math.isfinite(xcorr.best):
        raise BagError(ch.topic, f'bag record shorter than the twin crossing ({ch.twin.duration:.3g} s); '
                                 'cannot align by cross-correlation')
    return (first_k + xcorr.best) / fs, xcorr.best_value


def _constant_level(ch: _Channel, t0_ns: int, warnings: list[str]) -> None:
    """Step 1, completed once the lag is known: the constant level (g and sensor bias) from the rest
    period before the crossing, else a bias fitted against the twin (with a warning)."""
    if not ch.level_from_rest:
        return
    level = _rest_level(ch.probe, t0_ns, ch.lag_s)
    if level is not None:                  # sign·(z − level) is 0 at rest: g and sensor bias removed
        ch.bias = ch.sign * (level - ch.offset)
        ch.offset = level
        ch.bias_method = 'rest_period'
        ch.convention += ', rest-period level removed'
        return
    ch.fit_bias = True
    ch.bias_method = 'fitted_to_twin'
    ch.convention += ', bias fitted against the twin (no rest period)'
    warnings.append(f'sensor {ch.name!r}: no rest period before the crossing (lag {ch.lag_s:.3f} s < '
                    f'{_MIN_REST_S:g} s): its constant bias is fitted against the twin, mean(bag − twin), '
                    'which also absorbs a real offset and lowers rms_error')


_MIN_SAMPLES = 8       # fewest usable grid points in a window for any metric
_WARMUP_S = 2.0        # filter settling read before the window, s (the log-time filter adds 1 s margins)


def _measure(source: _Source, channels: list[_Channel], twin: TwinSignals,
             opts: CompareOptions) -> dict[str, _SensorStream]:
    """Steps 2, 4 and 5 in one streaming pass: resample onto each channel's grid, filter bag and twin
    alike, accumulate the metrics, PSDs and plot points over each channel's window."""
    for ch in channels:
        ch.window = ((max(0.0, ch.lag_s), min(source.end_s, ch.lag_s + twin.crossing_duration))
                     if opts.window == 'twin' else (0.0, source.end_s))
        if ch.window[1] <= ch.window[0]:
            raise BagError(ch.topic, f'the twin crossing (lag {ch.lag_s:.3f} s, {twin.duration:.3f} s long) does '
                                     f'not overlap the bag (0 to {source.end_s:.3f} s)')
    streams = {ch.topic: _SensorStream(ch, source.t0_ns, opts) for ch in channels}
    start_ns = stop_ns = None
    if opts.window == 'twin':
        offsets = [ch.probe.log_offset_ns for ch in channels]
        start_s = max(0.0, min(ch.window[0] for ch in channels) - _WARMUP_S)
        start_ns = source.t0_ns + min(offsets) + int((start_s - 1.0) * 1e9)
        stop_ns = source.t0_ns + max(offsets) + int((max(ch.window[1] for ch in channels) + 1.0) * 1e9)
    for topic, block in source.blocks(source.topics.values(), opts.block_size, start_ns=start_ns, stop_ns=stop_ns):
        streams[topic].feed(block)
    return streams


def _sensor_result(stream: _SensorStream, opts: CompareOptions, warnings: list[str]) -> SensorComparison:
    """Step 5 (metrics) of one channel from its accumulated stream."""
    ch, stats = stream.channel, stream.stats
    fitted = stats.bias if ch.fit_bias else 0.0      # applied after filtering (a constant)
    fmax = opts.lowpass_hz if opts.lowpass_hz is not None else stream.fs / 2
    f, psd_bag = stream.welch_bag.result()
    _, psd_twin = stream.welch_twin.result()
    plot = stream.plot

    def peaks(psd: np.ndarray) -> list[float]:
        return dominant_frequencies(f, psd, opts.fmin_hz, fmax, opts.max_peaks,
                                    min_separation_hz=stream.min_separation_hz)

    if stats.n < _MIN_SAMPLES:
        what = f'only {stats.n} usable samples' if stats.n else 'no usable samples'
        raise BagQualityError(ch.topic, f'{what} inside the comparison window [{ch.window[0]:.3f}, '
                                        f'{ch.window[1]:.3f}] s (bag time); nothing to compare')
    reason = stats.undefined_reason()
    if reason is not None:
        raise BagQualityError(ch.topic, f'no metric can be computed over the window [{ch.window[0]:.3f}, '
                                        f'{ch.window[1]:.3f}] s (bag time): {reason}')
    return SensorComparison(
        name=ch.name, topic=ch.topic, rate_hz=stream.fs, samples=stats.n,
        correlation=stats.correlation, rms_error=stats.rms_error_at(fitted),
        nrmse=stats.nrmse_at(fitted), peak_ratio=stats.peak_ratio_at(fitted), lag_s=ch.lag_s,
        lag_method=ch.lag_method, bias_method=ch.bias_method,
        dominant_frequencies_hz=peaks(psd_bag), twin_dominant_frequencies_hz=peaks(psd_twin),
        gravity_convention=ch.convention, rest_level=ch.probe.rest_level,
        bias=fitted if ch.fit_bias else ch.bias, xcorr_peak=ch.xcorr_peak,
        quality=ch.quality, excluded_s=stream.excluded_points / stream.fs, kind=ch.kind,
        psd_freqs=f, psd_bag=psd_bag, psd_twin=psd_twin,
        plot_t=np.concatenate([x[0] for x in plot]) if plot else np.zeros(0),
        plot_bag=np.concatenate([x[1] for x in plot]) - fitted if plot else np.zeros(0),
        plot_twin=np.concatenate([x[2] for x in plot]) if plot else np.zeros(0))


# ------------------------------------------------------------------------------------------------

def compare_bag(bag: str | os.PathLike[str], twin: TwinSignals, opts: CompareOptions | None = None
                ) -> ComparisonResult:
    """Compare every bag IMU that matches a twin sensor (streaming, bounded memory), in the five steps
    of the module docstring.

    Raises BagError (missing topics, with the bag's topic list; bad content), BagCorruptError (damaged
    bag, unless ``opts.allow_partial``) and ValueError (bad options, naming the field).
    """
    opts = opts or CompareOptions()
    opts.validate()
    source = _open_source(Path(bag), twin, opts)
    channels = _time_base(source, twin)                              # 2. time base
    _check_content(source, channels, opts)                           # 2. ... and what it holds
    for ch in channels:
        if source.kind(ch.name) == 'imu':
            _gravity_and_sign(ch, twin.gravity, opts, source.warnings)   # 1. gravity and sign
        else:                    # a gauge: no gravity; its zero offset is the rest level (step 1, below)
            ch.offset, ch.sign, ch.level_from_rest = 0.0, 1.0, True
            ch.convention = f'{source.kind(ch.name)} gauge: zero offset from the rest period'
        _design_filter(ch, opts)                                     # 4. filtering (design)
    alignment = _align(source, channels, twin, opts)                 # 3. alignment
    for ch in channels:
        _constant_level(ch, source.t0_ns, source.warnings)           # 1. the level, now that the lag is known
    streams = _measure(source, channels, twin, opts)                 # 2, 4, 5 in one streaming pass
    results = {ch.name: _sensor_result(streams[ch.topic], opts, source.warnings) for ch in channels}
    if not source.info.damaged:             # else info.warnings already describes the damage
        source.warnings.extend(dict.fromkeys(str(err) for err in source.damage))
    vehicle = results.pop(_VEHICLE, None)
    return ComparisonResult(bag=str(source.path), scenario=twin.scenario_name, synthetic=source.info.synthetic,
                            storage=source.info.storage, window=opts.window, lowpass_hz=opts.lowpass_hz,
                            highpass_hz=opts.highpass_hz, sensors=results, alignment=alignment,
                            vehicle=vehicle, partial=bool(source.damage or source.info.damaged or any(
                                ch.quality is not None and not ch.quality.intact for ch in channels)),
                            warnings=source.warnings)
