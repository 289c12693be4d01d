"""Onset trigger for a live IMU stream: fires at a vehicle's arrival, timed by the samples' stamps (no rclpy).

The seismic trigger (STA/LTA) on the band-limited response energy, fed one stamped sample at a time:

- **time from stamps** — each sample is (stamp s, value m/s²); the stream is interpolated linearly onto a
  uniform grid at ``grid_hz`` (grid point k at ``t_first + k / grid_hz``), so the detector's time is the
  stamps' whatever the sender's rate, jitter or drops. No rate is estimated and no sample is counted. A
  stamp not after the previous one is rejected (counted); a gap longer than ``max_gap_s`` restarts the
  grid at the new sample (counted);
- **band-limited energy** — a causal Butterworth band-pass (``band_hz``, the upper edge at most
  0.4 × ``grid_hz``) removes g, the bias and drift; its square is averaged over ``sta_s`` (STA, sliding);
- **ambient floor (LTA)** — the mean STA of the quiet frames (non-overlapping ``sta_s`` frames) of the last
  ``lta_s`` s, taken as their median / ln 2 (the exponential model's mean, below; robust to the frames of
  a deck still ringing from the previous vehicle, which inflated a plain mean until arrivals 4.5 s apart
  reached only 12–13 × it);
- **false-alarm rate set against the floor** — a lightly damped deck's ambient response is narrow-band:
  within ``sta_s`` (shorter than its envelope's correlation time 1/(ζω)) the STA is its envelope's energy,
  exponential (a gamma variable of shape 1), so P(STA > x · floor) = e^(−x) per frame. The threshold is the
  gamma quantile exceeded by one frame in ``3600 / (false_alarms_per_hour · sta_s)`` (each ``sta_s`` frame
  a trial), with the shape fitted from the floor's frames (k = mean² / variance) but never above 1:
  broadband noise (k ≫ 1) is then over-protected, an intermittent floor (k < 1) gets its heavier tail.
  At 0.1 false alarms per hour and 0.2 s frames that is ln(180 000) = 12.1 × floor. Measured on 1 h of
  the 25 m beam's ambient response (+ sensor noise), the largest STA / floor was 9.0–9.8 (two ambient
  levels), as the exponential tail predicts for 18 000 frames (ln 18 000 = 9.8); never below
  ``min_ratio`` × floor;
- **trigger** when the STA exceeds ``threshold × max(floor, recent)``, where ``recent`` is the smallest STA
  of the last ``recent_s`` s: a deck still ringing from the previous vehicle (a decay, whose STA only
  falls) does not trigger, a new arrival on top of it does. The onset time is picked by the AIC picker
  (Maeda 1985) on the band-passed signal of the ``pick_s`` s before the trigger; the trigger is disarmed
  for ``hold_s`` s after each onset (one vehicle at a time), and only quiet frames feed the floor.

Times are in s on the stamps' time base (ROS time live); the first ``warmup_s`` s only build the floor.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np
from scipy import signal, stats

from vbi_twin.errors import FieldError


@dataclass(frozen=True)
class OnsetTuning:
    """Trigger settings (s, Hz, energy ratios; see the module docstring)."""

    grid_hz: float = 100.0
    band_hz: tuple[float, float] = (1.0, 30.0)
    sta_s: float = 0.2
    lta_s: float = 60.0
    recent_s: float = 1.0
    warmup_s: float = 5.0
    false_alarms_per_hour: float = 0.1
    min_ratio: float = 4.0
    quiet_ratio: float = 6.0      # a frame feeds the floor when its STA < quiet_ratio × floor
    pick_s: float = 1.5
    hold_s: float = 3.0
    max_gap_s: float = 1.0
    floor_min: float = 1e-12      # (m/s²)²

    def validate(self) -> None:
        """Raise FieldError naming the bad setting and its range."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == 'band_hz':
                lo, hi = value
                if not (0 < lo < hi):
                    raise FieldError('onset.band_hz', f'must be 0 < low < high Hz, got {value}')
            elif not (math.isfinite(value) and value > 0):
                raise FieldError(f'onset.{f.name}', f'must be a finite number > 0, got {value}')
        if self.band_hz[0] >= 0.4 * self.grid_hz:
            raise FieldError('onset.band_hz', f'low edge must be below 0.4 × grid_hz = {0.4 * self.grid_hz:g} Hz, '
                                              f'got {self.band_hz[0]:g}')
        if self.lta_s < 10 * self.sta_s:
            raise FieldError('onset.lta_s', f'must be at least 10 × sta_s = {10 * self.sta_s:g} s, got {self.lta_s:g}')


@dataclass(frozen=True)
class Onset:
    """One vehicle arrival (s on the stamps' time base)."""

    t_trigger_s: float        # grid instant at which the STA crossed the threshold
    t_pick_s: float           # AIC onset before it: the first estimate of the arrival
    ratio: float              # STA / reference at the trigger
    threshold: float          # the threshold ratio then

    def to_json(self) -> dict[str, float]:
        return {'t_trigger_s': self.t_trigger_s, 't_pick_s': self.t_pick_s, 'ratio': self.ratio,
                'threshold': self.threshold}


def aic_pick(x: np.ndarray) -> int:
    """Index of the onset in ``x`` by the AIC picker: argmin k·log var(x[:k]) + (n−k−1)·log var(x[k:])."""
    n = x.size
    if n < 8:
        return 0
    x = np.asarray(x, float) - float(np.mean(x[: max(2, n // 4)]))
    c1, c2 = np.cumsum(x), np.cumsum(x * x)
    k = np.arange(2, n - 2)
    var_a = c2[k - 1] / k - (c1[k - 1] / k) ** 2
    m = n - k
    var_b = (c2[-1] - c2[k - 1]) / m - ((c1[-1] - c1[k - 1]) / m) ** 2
    tiny = 1e-30
    aic = k * np.log(np.maximum(var_a, tiny)) + (m - 1) * np.log(np.maximum(var_b, tiny))
    return int(k[int(np.argmin(aic))])


class _Biquads:
    """A causal SOS filter run one sample at a time (direct form II transposed)."""

    def __init__(self, sos: np.ndarray) -> None:
        self.sos = [tuple(float(c) for c in row) for row in sos]
        self.z = [[0.0, 0.0] for _ in self.sos]

    def __call__(self, x: float) -> float:
        for (b0, b1, b2, _a0, a1, a2), z in zip(self.sos, self.z, strict=True):
            y = b0 * x + z[0]
            z[0] = b1 * x - a1 * y + z[1]
            z[1] = b2 * x - a2 * y
            x = y
        return x


class OnsetDetector:
    """STA/LTA onset trigger on one stamped stream (:meth:`push` per sample); bounded memory."""

    def __init__(self, tuning: OnsetTuning | None = None) -> None:
        self.tuning = tu = tuning or OnsetTuning()
        tu.validate()
        self.dt = 1.0 / tu.grid_hz
        hi = min(tu.band_hz[1], 0.4 * tu.grid_hz)
        self._sos = signal.butter(2, [tu.band_hz[0], hi], btype='bandpass', fs=tu.grid_hz, output='sos')
        self._filter = _Biquads(self._sos)
        self.n_sta = max(1, int(round(tu.sta_s * tu.grid_hz)))
        self._sq: deque[float] = deque(maxlen=self.n_sta)
        self._sq_sum = 0.0
        self._recent: deque[float] = deque(maxlen=max(1, int(round(tu.recent_s * tu.grid_hz))))
        self._pick: deque[float] = deque(maxlen=max(8, int(round(tu.pick_s * tu.grid_hz))))
        self._frames: deque[float] = deque(maxlen=max(2, int(round(tu.lta_s / tu.sta_s))))
        self._frame_fill = 0
        self._t_last: float | None = None
        self._v_last = 0.0
        self._t_start: float | None = None     # start of the current grid, s
        self._k = 0                            # index of the next grid instant: t_start + k / grid_hz (never a
                                               # running sum: 0.01 s added 8.6 M times a day to 1.8e9 s drifts)
        self._armed_at = -math.inf
        self.floor = math.nan
        self.shape = math.nan
        self.threshold = math.nan
        self.samples = 0
        self.rejected_stamps = 0
        self.gaps = 0
        self.onsets = 0

    # ------------------------------------------------------------------ input
    def push(self, t_s: float, value: float) -> list[Onset]:
        """One sample stamped ``t_s`` (s); the onsets it completes (at most one)."""
        t_s, value = float(t_s), float(value)
        if not (math.isfinite(t_s) and math.isfinite(value)) or (self._t_last is not None and t_s <= self._t_last):
            self.rejected_stamps += 1
            return []
        self.samples += 1
        out: list[Onset] = []
        if self._t_last is None or t_s - self._t_last > self.tuning.max_gap_s:
            if self._t_last is not None:
                self.gaps += 1
            self._restart(t_s, value)
        else:
            t0, v0 = self._t_last, self._v_last
            slope = (value - v0) / (t_s - t0)
            t_grid = self._t_start + self._k * self.dt
            while t_grid <= t_s:
                onset = self._grid_sample(t_grid, v0 + slope * (t_grid - t0))
                if onset is not None:
                    out.append(onset)
                self._k += 1
                t_grid = self._t_start + self._k * self.dt
        self._t_last, self._v_last = t_s, value
        return out

    def _restart(self, t_s: float, value: float) -> None:
        """A new grid from ``t_s`` (first sample, or after a gap): the filter starts at rest on ``value``."""
        zi = signal.sosfilt_zi(self._sos) * value
        self._filter.z = [[float(a), float(b)] for a, b in zi]
        self._sq.clear()
        self._sq_sum = 0.0
        self._recent.clear()
        self._pick.clear()
        self._frame_fill = 0
        self._t_start = t_s
        self._grid_sample(t_s, value)
        self._k = 1

    # ------------------------------------------------------------------ grid
    def _grid_sample(self, t: float, value: float) -> Onset | None:
        y = self._filter(value)
        self._pick.append(y)
        sq = y * y
        if len(self._sq) == self._sq.maxlen:
            self._sq_sum -= self._sq[0]
        self._sq.append(sq)
        self._sq_sum += sq
        if len(self._sq) < self.n_sta:
            return None
        sta = max(self._sq_sum / self.n_sta, 0.0)
        self._frame_fill += 1
        if self._frame_fill >= self.n_sta:
            self._frame_fill = 0
            self._add_frame(sta, t)
        recent = min(self._recent) if len(self._recent) == self._recent.maxlen else math.inf
        self._recent.append(sta)
        if not math.isfinite(self.threshold) or t < self._armed_at:
            return None
        reference = max(self.floor, recent)
        if sta <= self.threshold * reference:
            return None
        self.onsets += 1
        self._armed_at = t + self.tuning.hold_s
        x = np.fromiter(self._pick, float, len(self._pick))
        t_pick = t - (x.size - 1 - aic_pick(x)) * self.dt
        return Onset(t, t_pick, sta / reference, self.threshold)

    def _add_frame(self, sta: float, t: float) -> None:
        """A completed STA frame: it feeds the floor when quiet (not within an event's hold, below
        ``quiet_ratio`` × floor), and the threshold is set again from the floor's frames."""
        tu = self.tuning
        quiet = t >= self._armed_at and (not math.isfinite(self.floor) or sta < tu.quiet_ratio * self.floor)
        if not quiet:
            return
        self._frames.append(sta)
        if t - self._t_start < tu.warmup_s or len(self._frames) < 8:
            return
        frames = np.fromiter(self._frames, float, len(self._frames))
        # the mean of the exponential model from its median (ln 2 × mean): a deck still ringing from the last
        # vehicle in some of the frames moves it far less than it would move the mean
        self.floor = max(float(np.median(frames)) / math.log(2.0), tu.floor_min)
        mean, var = float(np.mean(frames)), float(np.var(frames))
        self.shape = min(max(mean * mean / var, 0.2), 1.0) if var > 0 else 1.0
        p = min(tu.false_alarms_per_hour * tu.sta_s / 3600.0, 0.5)
        self.threshold = max(float(stats.gamma.isf(p, a=self.shape, scale=1.0 / self.shape)), tu.min_ratio)

    def state(self) -> dict[str, float | int]:
        """Counters and the current floor, shape and threshold (for diagnostics and summaries)."""
        return {'samples': self.samples, 'rejected_stamps': self.rejected_stamps, 'gaps': self.gaps,
                'onsets': self.onsets, 'floor_m2_s4': self.floor, 'gamma_shape': self.shape,
                'threshold_ratio': self.threshold}
