"""Streaming detection of vehicle crossings in bridge accelerations: bounded memory, no position topic.

The detector is fed the vertical accelerations of one or more deck sensors on a common uniform grid
(sample by sample with :meth:`EventDetector.push`, live, or in blocks with :meth:`EventDetector.push_block`,
offline) and returns each event once it is over. Per sensor the signal is band-passed (Butterworth,
0.5–30 Hz by default, causal, state carried across calls: it removes g, the sensor bias and drift); the
energy is the mean of the squares over the sensors, averaged in frames of ``frame_s``:

- **STA** (short-term average): the mean frame energy over the last ``sta_s`` s;
- **ambient floor**: the median frame energy over the last ``floor_s`` s of frames outside events
  (robust: a crossing, a spike or a short burst does not move it), never below ``floor_min``;
- **trigger** when STA > ``on_ratio`` × floor (an energy ratio: 25 is 5× the RMS amplitude); the onset
  ``t_start_s`` is the first of the frames just before the trigger whose energy exceeds
  ``onset_ratio`` × floor; ``t_enter_guess_s`` is that onset (the response builds up from the entry);
- **end** when STA stays below ``off_ratio`` × floor for ``quiet_s`` (hysteresis), or after
  ``max_duration_s`` (an undamped deck rings for ever);
- events shorter than ``min_duration_s`` are dropped; an event starting within ``merge_gap_s`` of the
  previous one's end is merged into it (one vehicle whose response dipped).

Ambient vibration of a lightly damped deck is narrow-band: its energy envelope fluctuates with a
correlation time of about 1/(ζω). With an exponential (Rayleigh-envelope) energy distribution, the
probability that STA exceeds 25× the median is about e^(−25·ln 2) ≈ 3·10⁻⁸ per independent envelope
period, so an hour of ambient vibration gives no event. Times are in s on the caller's time base (the
offline reader uses s after the first IMU stamp), accelerations in m/s².
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
from scipy import signal

from vbi_twin.errors import FieldError
from vbi_twin.signals.dsp import StreamFilter


@dataclass(frozen=True)
class DetectedEvent:
    """One vehicle event from the streaming detector, before any fit (s on the detector's time base)."""

    t_start_s: float          # detector onset
    t_end_s: float            # detector end (the response back near the ambient floor)
    t_enter_guess_s: float    # first estimate of the front contact entering the deck at x = 0
    peak_m_s2: float          # largest band-passed |acceleration| over the sensors during the event

    def to_json(self) -> dict[str, float]:
        """Plain floats."""
        return {'t_start_s': self.t_start_s, 't_end_s': self.t_end_s, 't_enter_guess_s': self.t_enter_guess_s,
                'peak_m_s2': self.peak_m_s2}


@dataclass(frozen=True)
class DetectorTuning:
    """Detector settings (s, Hz, energy ratios; ``floor_min`` in (m/s²)²). See the module docstring."""

    band_hz: tuple[float, float] = (0.5, 30.0)
    frame_s: float = 0.125
    sta_s: float = 0.5
    floor_s: float = 120.0
    on_ratio: float = 25.0
    off_ratio: float = 3.0
    onset_ratio: float = 3.0
    quiet_s: float = 1.0
    min_duration_s: float = 0.5
    merge_gap_s: float = 2.0
    max_duration_s: float = 120.0
    floor_min: float = 1e-8
    floor_frames_min: int = 2

    def validate(self, rate_hz: float) -> None:
        """Raise FieldError naming the bad setting and its range."""
        lo, hi = self.band_hz
        if not (0 < lo < hi):
            raise FieldError('detector.band_hz', f'must be 0 < low < high Hz, got {self.band_hz}')
        for name in ('frame_s', 'sta_s', 'floor_s', 'quiet_s', 'max_duration_s', 'floor_min'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise FieldError(f'detector.{name}', f'must be > 0, got {value}')
        for name in ('min_duration_s', 'merge_gap_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise FieldError(f'detector.{name}', f'must be ≥ 0 s, got {value}')
        if not 1 < self.off_ratio < self.on_ratio:
            raise FieldError('detector.off_ratio', f'must be in (1, on_ratio = {self.on_ratio:g}), '
                                                   f'got {self.off_ratio}')
        if not 1 < self.onset_ratio <= self.on_ratio:
            raise FieldError('detector.onset_ratio', f'must be in (1, on_ratio], got {self.onset_ratio}')
        if self.frame_s * rate_hz < 2:
            raise FieldError('detector.frame_s', f'must hold ≥ 2 samples at {rate_hz:g} Hz, got {self.frame_s} s')
        if self.floor_frames_min < 1:
            raise FieldError('detector.floor_frames_min', f'must be ≥ 1, got {self.floor_frames_min}')


class EventDetector:
    """Streaming vehicle-event detector over several sensors sampled together at ``rate_hz``.

    ``tuning`` keywords are the fields of :class:`DetectorTuning`. Memory is bounded by
    ``floor_s / frame_s`` frame energies, whatever the record length.
    """

    def __init__(self, rate_hz: float, sensors: Sequence[str], **tuning: object) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise FieldError('detector.rate_hz', f'must be > 0 Hz, got {rate_hz}')
        if not sensors:
            raise FieldError('detector.sensors', 'need at least one sensor')
        known = {f.name for f in fields(DetectorTuning)}
        unknown = sorted(set(tuning) - known)
        if unknown:
            raise FieldError(f'detector.{unknown[0]}', f'unknown setting; allowed: {", ".join(sorted(known))}')
        self.tuning = DetectorTuning(**tuning)     # type: ignore[arg-type]
        self.tuning.validate(rate_hz)
        self.rate_hz = float(rate_hz)
        self.sensors = tuple(sensors)
        tun = self.tuning
        high = min(tun.band_hz[1], 0.45 * self.rate_hz)
        if not tun.band_hz[0] < high:
            raise FieldError('detector.band_hz', f'low edge {tun.band_hz[0]:g} Hz must be below '
                                                 f'0.45 × {rate_hz:g} Hz')
        sos = signal.butter(2, [tun.band_hz[0], high], btype='bandpass', fs=self.rate_hz, output='sos')
        self._filters = {name: StreamFilter(sos, steady_start=True) for name in self.sensors}
        self.frame_len = max(2, int(round(tun.frame_s * self.rate_hz)))
        self.frame_dt = self.frame_len / self.rate_hz
        self._sta = deque(maxlen=max(1, int(round(tun.sta_s / self.frame_dt))))
        self._floor = deque(maxlen=max(1, int(round(tun.floor_s / self.frame_dt))))
        self._history = deque(maxlen=self._sta.maxlen + 8)     # (t, energy) of the latest frames
        self._part_t: float | None = None
        self._part_energy = np.zeros(0)
        self._part_abs = np.zeros(0)
        self._active: dict[str, float] | None = None        # t_start, t_enter, peak, t_quiet (nan: loud)
        self._pending: DetectedEvent | None = None
        self._last_t = -math.inf
        self.frames = 0

    # -------------------------------------------------------------------------------------- input
    def push(self, t_s: float, values: Mapping[str, float]) -> list[DetectedEvent]:
        """One sample of every sensor at time ``t_s`` (s); returns the events completed now."""
        return self.push_block(np.array([float(t_s)]), {name: np.array([float(values[name])])
                                                        for name in self._require(values)})

    def push_block(self, t_s: np.ndarray, values: Mapping[str, np.ndarray]) -> list[DetectedEvent]:
        """Consecutive samples (times ``t_s`` s, uniform at ``rate_hz``) of every sensor; the events completed."""
        self._require(values)
        t = np.asarray(t_s, dtype=float)
        if t.size == 0:
            return []
        energy = np.zeros(t.size)
        peak = np.zeros(t.size)
        for name in self.sensors:
            x = np.asarray(values[name], dtype=float)
            if x.shape != t.shape:
                raise FieldError(f'detector.{name}', f'needs {t.size} samples like the times, got {x.shape}')
            if not np.all(np.isfinite(x)):
                raise FieldError(f'detector.{name}', 'non-finite acceleration (NaN or inf)')
            y = self._filters[name](x)
            energy += y * y
            np.maximum(peak, np.abs(y), out=peak)
        energy /= len(self.sensors)
        if self._part_t is None:
            self._part_t = float(t[0])
        energy = np.concatenate([self._part_energy, energy])
        peak = np.concatenate([self._part_abs, peak])
        n_frames = energy.size // self.frame_len
        out: list[DetectedEvent] = []
        t0 = self._part_t
        for i in range(n_frames):
            sl = slice(i * self.frame_len, (i + 1) * self.frame_len)
            out.extend(self._frame(t0 + i * self.frame_dt, float(energy[sl].mean()), float(peak[sl].max())))
        used = n_frames * self.frame_len
        self._part_energy, self._part_abs = energy[used:], peak[used:]
        self._part_t = t0 + n_frames * self.frame_dt
        self._last_t = float(t[-1])
        return out

    def flush(self) -> list[DetectedEvent]:
        """End of the stream: the event in progress (ended at the last sample) and any pending one."""
        out: list[DetectedEvent] = []
        if self._active is not None:
            self._close(self._last_t, out)
        if self._pending is not None:
            out.append(self._pending)
            self._pending = None
        return out

    @property
    def open_event_start_s(self) -> float | None:
        """Onset (s) of an event not yet returned (under way, or ended and held for a merge), or None."""
        if self._active is not None:
            return float(self._active['t_start'])
        return None if self._pending is None else float(self._pending.t_start_s)

    @property
    def floor(self) -> float:
        """Current ambient energy floor, (m/s²)² (``floor_min`` before any quiet frame)."""
        if not self._floor:
            return self.tuning.floor_min
        return max(float(np.median(self._floor)), self.tuning.floor_min)

    # ------------------------------------------------------------------------------------ internals
    def _require(self, values: Mapping[str, object]) -> Sequence[str]:
        missing = [name for name in self.sensors if name not in values]
        if missing:
            raise FieldError(f'detector.{missing[0]}', f'no value for sensor {missing[0]!r}; sensors: '
                                                       f'{", ".join(self.sensors)}')
        return self.sensors

    def _frame(self, t: float, energy: float, peak: float) -> list[DetectedEvent]:
        tun = self.tuning
        self.frames += 1
        out: list[DetectedEvent] = []
        self._sta.append(energy)
        self._history.append((t, energy))
        sta = float(np.mean(self._sta))
        if self._pending is not None and self._active is None and t - self._pending.t_end_s > tun.merge_gap_s:
            out.append(self._pending)
            self._pending = None
        floor = self.floor
        if self._active is None:
            ready = len(self._floor) >= tun.floor_frames_min
            if ready and sta > tun.on_ratio * floor:
                onset = t
                for t_h, e_h in reversed(self._history):
                    if e_h <= tun.onset_ratio * floor:
                        break
                    onset = t_h
                if self._pending is not None:      # within the merge gap: the same event goes on
                    start, enter, peak0 = (self._pending.t_start_s, self._pending.t_enter_guess_s,
                                           self._pending.peak_m_s2)
                    self._pending = None
                else:
                    start, enter, peak0 = onset, onset, 0.0
                self._active = {'t_start': start, 't_enter': enter, 'peak': max(peak0, peak), 't_quiet': math.nan}
            else:
                self._floor.append(energy)
            return out
        active = self._active
        active['peak'] = max(active['peak'], peak)
        if sta < tun.off_ratio * floor:
            if math.isnan(active['t_quiet']):
                active['t_quiet'] = t
            elif t + self.frame_dt - active['t_quiet'] >= tun.quiet_s:
                self._close(active['t_quiet'], out)
        else:
            active['t_quiet'] = math.nan
        if self._active is not None and t + self.frame_dt - active['t_start'] >= tun.max_duration_s:
            self._close(t + self.frame_dt, out)
        return out

    def _close(self, t_end: float, out: list[DetectedEvent]) -> None:
        active = self._active
        self._active = None
        assert active is not None
        if t_end - active['t_start'] < self.tuning.min_duration_s:
            return
        self._pending = DetectedEvent(t_start_s=active['t_start'], t_end_s=t_end, t_enter_guess_s=active['t_enter'],
                                      peak_m_s2=active['peak'])
        if t_end - active['t_start'] >= self.tuning.max_duration_s:
            out.append(self._pending)          # a forced end is not merged with what follows
            self._pending = None
