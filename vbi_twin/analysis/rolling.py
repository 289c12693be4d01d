"""Live OMA on rolling ambient windows (no ROS: the monitor node feeds it and publishes what it returns).

::

    from vbi_twin.analysis.rolling import RollingModes
    rolling = RollingModes(128.0, ['midspan', 'quarter_span'], settings, window_s=600, step_s=60)
    for update in rolling.push_block(t, {'midspan': a1, 'quarter_span': a2}):    # s, m/s² (any constant level)
        publish(update.frequencies_hz, update.level)

- Every sample goes through the vehicle-event detector of ``bag events`` (:class:`EventDetector`); a
  detected event is masked from ``event_before_s`` before its onset to ``event_after_s`` after its end, and
  an event still under way masks everything from its onset.
- Every ``step_s`` of stream, once ``window_s`` are buffered, the last ``window_s`` go through
  :func:`vbi_twin.analysis.oma.identify_modes` on the ambient samples (at least ``min_ambient_s``), the
  same analysis as ``bag modes``; the modes are paired with the twin's by frequency and MAC when twin
  frequencies and shapes are given.
- **Health**, with a :class:`~vbi_twin.analysis.tracking.NoveltyModel` of the frequencies from a
  reference period (``track --chart frequencies``; the live window has no temperature, so its model is one
  fitted without temperature, or the temperature is passed): OK at or below the chart's threshold, WARN
  above it, ERROR above the error threshold (``false_alarm``/100); without a model, OK with "no reference".

Memory: ``window_s`` × rate samples per sensor.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbi_twin.analysis.detect import EventDetector
from vbi_twin.analysis.oma import Mode, OmaSettings, identify_modes
from vbi_twin.errors import FieldError
from vbi_twin.signals.dsp import GridResampler

LEVELS = ('OK', 'WARN', 'ERROR')


@dataclass
class ModesUpdate:
    """One analysed window: its end (s), the modes (ascending), ambient time used (s), the tracked
    frequencies (Hz, NaN: not found; by twin mode when paired), novelty, level and a one-line message."""

    t_end_s: float
    modes: list[Mode]
    ambient_s: float
    frequencies_hz: list[float] = field(default_factory=list)
    damping: list[float] = field(default_factory=list)
    novelty: float = math.nan
    level: str = 'OK'
    message: str = ''


class AlignedStreams:
    """Samples of several sensors, each at its own pace and stamps, onto one uniform grid k/rate (linear
    interpolation between the stamps, taken as the sampling instants: ``GridResampler(dejitter=False)``;
    one live sample at a time gives the sample-clock lock of ``bag events`` no chunk to follow):
    ``push(sensor, t_s, value)`` returns the grid block that every sensor now covers (or None)."""

    def __init__(self, rate_hz: float, sensors: Sequence[str]) -> None:
        self.rate_hz = float(rate_hz)
        self.sensors = tuple(sensors)
        self._grids = {s: GridResampler(self.rate_hz, dejitter=False) for s in self.sensors}
        self._queues: dict[str, tuple[int, np.ndarray]] = {}

    def push(self, sensor: str, t_s: float | np.ndarray, value: float | np.ndarray
             ) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """Add sample(s) of ``sensor`` (s, m/s²); the newly aligned (grid times, {sensor: values}) or None."""
        ks, values = self._grids[sensor](np.atleast_1d(np.asarray(t_s, float)), np.atleast_1d(np.asarray(value, float)))
        if ks.size:
            if sensor in self._queues:
                k0, old = self._queues[sensor]
                self._queues[sensor] = (k0, np.concatenate([old, values]))
            else:
                self._queues[sensor] = (int(ks[0]), values)
        if len(self._queues) < len(self.sensors):
            return None
        lo = max(k0 for k0, _ in self._queues.values())
        hi = min(k0 + v.size for k0, v in self._queues.values())
        if hi <= lo:
            return None
        out = {}
        for name, (k0, v) in self._queues.items():
            out[name] = v[lo - k0:hi - k0]
            self._queues[name] = (hi, v[hi - k0:])
        return np.arange(lo, hi) / self.rate_hz, out


class RollingModes:
    """OMA of the last ``window_s`` s every ``step_s`` s of a live stream (module docstring)."""

    def __init__(self, rate_hz: float, sensors: Sequence[str], settings: OmaSettings | None = None,
                 window_s: float = 600.0, step_s: float = 60.0, event_before_s: float = 2.0,
                 event_after_s: float = 5.0, min_ambient_s: float = 60.0, twin_hz: np.ndarray | None = None,
                 twin_shapes: np.ndarray | None = None, n_tracked: int = 3, chart: Any = None,
                 false_alarm: float = 0.01, temperature_c: float = math.nan,
                 detector: Mapping[str, Any] | None = None) -> None:
        if not (math.isfinite(window_s) and 30 <= window_s <= 86_400):
            raise FieldError('window_s', f'must be in [30, 86400] s, got {window_s}')
        if not (math.isfinite(step_s) and 0 < step_s <= window_s):
            raise FieldError('step_s', f'must be in (0, window_s = {window_s:g}] s, got {step_s}')
        self.rate_hz = float(rate_hz)
        self.sensors = tuple(sensors)
        self.settings = settings or OmaSettings()
        self.n = int(round(window_s * rate_hz))
        self.step = int(round(step_s * rate_hz))
        self.before, self.after, self.min_ambient_s = event_before_s, event_after_s, min_ambient_s
        self.twin_hz, self.twin_shapes, self.n_tracked = twin_hz, twin_shapes, n_tracked
        self.chart, self.temperature_c, self.false_alarm = chart, temperature_c, false_alarm
        self.thresholds = (chart.threshold(false_alarm), chart.threshold(false_alarm / 100)) if chart else None
        self.detector = EventDetector(rate_hz, self.sensors, **dict(detector or {}))
        self._t = np.zeros(0)
        self._y = np.zeros((len(self.sensors), 0))
        self._events: list[tuple[float, float]] = []          # masked stretches (s)
        self._since = 0                                       # samples since the last analysis
        self._aligned: AlignedStreams | None = None

    def push_block(self, t_s: np.ndarray, values: Mapping[str, np.ndarray]) -> list[ModesUpdate]:
        """Add samples at grid times ``t_s`` (s, uniform at the rate); the windows analysed on the way."""
        t = np.asarray(t_s, float)
        for event in self.detector.push_block(t, values):
            self._events.append((event.t_start_s - self.before, event.t_end_s + self.after))
        self._t = np.concatenate([self._t, t])[-self.n:]
        self._y = np.hstack([self._y, np.vstack([np.asarray(values[s], float) for s in self.sensors])])[:, -self.n:]
        self._events = [e for e in self._events if e[1] >= self._t[0]]
        self._since += t.size
        out: list[ModesUpdate] = []
        if self._t.size >= self.n and self._since >= self.step:
            self._since = 0
            out.append(self.analyse())
        return out

    def push_sample(self, sensor: str, t_s: float, value: float) -> list[ModesUpdate]:
        """One sample of one sensor at its own stamp (s): aligned with the others (:class:`AlignedStreams`)."""
        if self._aligned is None:
            self._aligned = AlignedStreams(self.rate_hz, self.sensors)
        block = self._aligned.push(sensor, t_s, value)
        return [] if block is None else self.push_block(*block)

    def ambient(self) -> np.ndarray:
        """Which buffered samples are ambient (outside masked events and any event under way)."""
        keep = np.ones(self._t.size, bool)
        for lo, hi in self._events:
            keep &= ~((self._t >= lo) & (self._t <= hi))
        open_start = self.detector.open_event_start_s
        if open_start is not None:
            keep &= self._t < open_start - self.before
        return keep & np.all(np.isfinite(self._y), axis=0)

    def analyse(self) -> ModesUpdate:
        """OMA of the buffered window now, its tracked frequencies and health (module docstring)."""
        valid = self.ambient()
        ambient_s = float(np.count_nonzero(valid)) / self.rate_hz
        t_end = float(self._t[-1]) if self._t.size else math.nan
        if ambient_s < self.min_ambient_s:
            return ModesUpdate(t_end, [], ambient_s, [math.nan] * self.n_tracked, [math.nan] * self.n_tracked,
                               level='OK', message=f'{ambient_s:.0f} s ambient in the window: too little for OMA')
        try:
            result = identify_modes(self._y, valid, self.rate_hz, self.settings)
        except FieldError as exc:
            return ModesUpdate(t_end, [], ambient_s, [math.nan] * self.n_tracked, [math.nan] * self.n_tracked,
                               message=str(exc))
        update = ModesUpdate(t_end, result.modes, ambient_s)
        update.frequencies_hz, update.damping = self._tracked(result.modes)
        self._health(update)
        return update

    def _tracked(self, modes: list[Mode]) -> tuple[list[float], list[float]]:
        """Frequencies and damping of twin modes 1..n_tracked (by pairing), else of the first modes found."""
        f = [math.nan] * self.n_tracked
        z = [math.nan] * self.n_tracked
        if self.twin_hz is None or self.twin_shapes is None:
            for i, m in enumerate(modes[:self.n_tracked]):
                f[i], z[i] = m.frequency_hz, m.damping_ratio
            return f, z
        from vbi_twin.analysis.modes import pair_with_twin
        best: dict[int, tuple[float, Mode]] = {}
        for m in modes:
            j, mac = pair_with_twin(m.frequency_hz, m.shape, np.asarray(self.twin_hz)[:self.n_tracked],
                                    np.asarray(self.twin_shapes)[:, :self.n_tracked])
            if j is not None and (j not in best or mac > best[j][0]):
                best[j] = (mac, m)
        for j, (_, m) in best.items():
            f[j], z[j] = m.frequency_hz, m.damping_ratio
        return f, z

    def _health(self, update: ModesUpdate) -> None:
        if self.chart is None or self.thresholds is None:
            update.message = 'no reference chart: modes only'
            return
        z = self.chart.z(self.temperature_c, np.asarray(update.frequencies_hz, float))
        present = np.isfinite(z)
        if not present.any():
            update.message = 'no tracked mode identified in the window'
            return
        update.novelty = float(np.mean(z[present] ** 2))
        warn, error = self.thresholds if present.all() else (
            self.chart.threshold(self.false_alarm, np.flatnonzero(present)), self.thresholds[1])
        update.level = 'ERROR' if update.novelty > error else 'WARN' if update.novelty > warn else 'OK'
        update.message = f'novelty {update.novelty:.2f} (WARN above {warn:.2f}, ERROR above {error:.2f})'
