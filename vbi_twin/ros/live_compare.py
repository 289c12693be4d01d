"""What the live twin compares per vehicle event (no rclpy).

- :class:`SampleBuffer`: a bounded, time-ordered buffer of (stamp s, value) samples of one signal;
- :func:`compare_window`: measured samples against the twin's per-step series over a time window
  (linear in time between steps, the mean offset removed as in the monitor): correlation, ``nrmse_raw``,
  pairs. **One name, one metric:** ``nrmse_raw`` is unfiltered with the mean offset removed; ``bag compare``'s
  ``nrmse`` is low-passed (32 Hz) with the rest level removed, so the live metric has its own name;
- :class:`EventLog`: the append-only ``events.jsonl`` of a live twin (one line per vehicle).

Times are seconds on ROS time, accelerations m/s² (z up, gravity removed).
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from vbi_twin.atomic import append_line, read_lines
from vbi_twin.signals.dsp import PairStatistics


class SampleBuffer:
    """Samples (t s, value) of one signal, oldest dropped beyond ``horizon_s`` behind the newest."""

    def __init__(self, horizon_s: float) -> None:
        self.horizon_s = float(horizon_s)
        self._t: deque[float] = deque()
        self._v: deque[float] = deque()

    def add(self, t: float, value: float) -> None:
        self._t.append(float(t))
        self._v.append(float(value))
        while self._t and self._t[0] < self._t[-1] - self.horizon_s:
            self._t.popleft()
            self._v.popleft()

    @property
    def latest(self) -> float:
        """Stamp of the newest sample (−inf when empty), s."""
        return self._t[-1] if self._t else -math.inf

    def window(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) with t0 ≤ t ≤ t1."""
        t = np.fromiter(self._t, float, len(self._t))
        v = np.fromiter(self._v, float, len(self._v))
        keep = (t >= t0) & (t <= t1)
        return t[keep], v[keep]

    def __len__(self) -> int:
        return len(self._t)


@dataclass(frozen=True)
class TwinSeries:
    """The twin's signal at one sensor on a uniform step grid: value k at ``t0 + k·dt`` (s)."""

    t0: float
    dt: float
    values: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mask of times inside the series, values there, linear between steps)."""
        x = (np.asarray(t, float) - self.t0) / self.dt
        inside = (x >= 0) & (x <= self.values.size - 1)
        k = np.clip(np.floor(x[inside]).astype(int), 0, max(self.values.size - 2, 0))
        frac = x[inside] - k
        nxt = np.minimum(k + 1, self.values.size - 1)
        return inside, self.values[k] + frac * (self.values[nxt] - self.values[k])


def compare_window(twin: TwinSeries, measured: SampleBuffer, t0: float, t1: float) -> dict[str, Any]:
    """Measured samples in [t0, t1] against the twin series (``PairStatistics.summary``)."""
    t, m = measured.window(t0, t1)
    inside, v = twin.at(t)
    stats = PairStatistics()
    stats.update(m[inside], v)
    return stats.summary()


def refine_entry(buffers: list[SampleBuffer], template: np.ndarray, template_dt: float, guess: float,
                 rate_hz: float, search: tuple[float, float] = (-0.75, 0.25), after_s: float = 3.0,
                 amplitude: tuple[float, float] | None = (0.5, 2.0)) -> float:
    """Entry instant (s) of a detected vehicle, refined from the detector's ``guess``: the twin's crossing
    response from rest (``template`` (n_sensors, nt) at ``template_dt``, entry at its t = 0) placed at each
    whole-sample lag within ``guess + search`` that minimises the misfit to the measured samples (rest
    level removed), as the offline alignment does (``vbi_twin.analysis.identify.lag_misfits``), scaled by the
    best amplitude within ``amplitude`` (a heavier or lighter vehicle than the scenario's); ``after_s`` s of
    data after the latest lag are used (1 s: the first refinement, live, as soon as that second is in)."""
    from vbi_twin.analysis.identify import lag_misfits

    fs = float(rate_hz)
    t_lo = guess + search[0]
    n = int(round((search[1] - search[0] + after_s) * fs))
    grid = t_lo + np.arange(n) / fs
    measured = np.zeros((len(buffers), n))
    for j, buf in enumerate(buffers):
        t_rest, a_rest = buf.window(t_lo - 1.0, t_lo)
        t, a = buf.window(t_lo, grid[-1])
        if t.size < 2:
            return guess
        rest = float(np.median(a_rest)) if a_rest.size else float(np.median(a))
        measured[j] = np.interp(grid, t, a) - rest
    t_tpl = np.arange(template.shape[1]) * template_dt
    tpl = np.array([np.interp(np.arange(n) / fs, t_tpl, row, right=0.0) for row in template])
    lags = np.arange(0, int(round((search[1] - search[0]) * fs)) + 1)
    misfit, _ = lag_misfits(measured, tpl, lags, amplitude)
    return float(t_lo + lags[int(np.argmin(misfit))] / fs)


class EventLog:
    """The append-only event log of a live twin (``events.jsonl``): one JSON object per line, one line per
    vehicle, appended and fsync'd as each event closes (``vbi_twin.atomic.append_line``), so a killed twin
    loses at most the event in progress. Lines of earlier runs stay (each carries its ``session``)."""

    def __init__(self, path: str) -> None:
        self.path = str(path)
        self.lines = 0

    def append(self, record: dict[str, Any]) -> None:
        """One event (plain JSON values; NaN/inf written as null)."""
        append_line(self.path, json.dumps(_finite(record), separators=(',', ':')))
        self.lines += 1

    @staticmethod
    def read(path: str) -> list[dict[str, Any]]:
        """Every complete event of a log: a partial last line (a kill mid-write) and a partial line that a later
        run's append closed are dropped."""
        events = []
        for line in read_lines(path):
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return events


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, np.generic):
        return _finite(value.item())
    return value
