"""The measurement quality gate: content checks of a topic's samples (gaps, dropped samples, non-finite or
implausible values, header stamps that go backwards or repeat), for every command that reads measurements
(``bag compare``, ``bag events``, ``bag estimate``, ``calibrate --bag``) and for the live nodes.

A :class:`QualityChecker` is fed a topic's samples block by block in bag order (streaming, O(1) memory
besides the list of gaps; a live node feeds one sample at a time with :meth:`QualityChecker.accept`) and
returns, for each block, which samples are usable; :meth:`finish` gives the :class:`TopicQuality` report.
:class:`GridStream` puts the usable samples on the uniform grid k/rate (linear interpolation from the
stamps, never across a gap). :func:`nominal_rate_hz` finds a topic's rate from its stamps (jitter and
drops allowed). The rules (docs/bags.md, "Quality checks"):

- a sample with a value that is NaN/inf, or beyond ``max_abs`` (``MAX_ABS_ACCELERATION_M_S2`` for an IMU:
  no accelerometer reads that, a corrupted sample), is not used; every axis a command reads is checked
  (x, y and z of an IMU: the gravity detection reads all three);
- a stamp equal to the latest one before it (duplicate) or earlier (backwards) is not used; more than
  ``MAX_BACKWARD_FRACTION`` of samples stamped backwards means the time base cannot be trusted at all;
- between consecutive usable samples, a step of up to ``MAX_FILLED_SAMPLES`` missing samples is bridged by
  the resampling (the samples are *dropped*, counted, and filled by band-limited interpolation,
  :class:`vbi_twin.signals.dsp.GridResampler`); a longer step (more than
  ``GAP_PERIODS`` nominal periods) is a *gap*: nothing is interpolated across it, and the stretch between
  the two samples (plus the filter's settling time after it) is excluded from every metric.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbi_twin.bags.errors import BagQualityError
from vbi_twin.signals.dsp import CLOCK_CHUNK, MAX_FILLED_SAMPLES, GridResampler

__all__ = [
    'GAP_PERIODS', 'MAX_ABS_ACCELERATION_M_S2', 'MAX_BACKWARD_FRACTION', 'MAX_FILLED_SAMPLES', 'Exclusions', 'Gap',
    'GridStream', 'MAX_ABS_POSITION_M', 'QualityChecker', 'RATE_TOLERANCE', 'TopicQuality', 'check_positions',
    'clock_start_ns', 'nominal_rate_hz', 'settling_time_s',
]

MAX_ABS_ACCELERATION_M_S2 = 1e4     # ≈ 1000 g: beyond the range of any accelerometer
GAP_PERIODS = MAX_FILLED_SAMPLES + 1.5   # a longer step between usable samples (nominal periods) is a gap
MAX_BACKWARD_FRACTION = 0.01        # more samples stamped backwards: the time base is refused
_REPORTED_GAPS = 20                 # gaps listed in the JSON (all are counted and excluded)
_RATE_SNAP = 1e-4                   # a rate within this (relative) of a whole number of Hz is that number
RATE_TOLERANCE = 1e-3               # IMUs put on one grid: their rates (from the stamps) agree within 0.1 %
MAX_ABS_POSITION_M = 1e6            # a vehicle/position x beyond ±1000 km is not a position on a bridge


def nominal_rate_hz(stamps_ns: np.ndarray) -> float:
    """A topic's sample rate (Hz) from its stamps (ns, bag order), robust to stamp jitter and drops.

    The median step is the first guess of the period; each step is then counted as a whole number of
    periods (a dropped sample makes a step of two) and the period is the least-squares slope of the stamps
    over those counts. A rate within 1e-4 of a whole number of Hz is snapped to it. Stamps that repeat or
    go backwards are skipped; NaN when fewer than two stamps advance.
    """
    t = np.asarray(stamps_ns, dtype=np.int64)
    if t.size < 2:
        return math.nan
    keep = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
    t = t[keep]
    steps = np.diff(t)
    if steps.size == 0:
        return math.nan
    p0 = float(np.median(steps))
    counts = np.maximum(1.0, np.rint(steps / p0))
    k = np.concatenate([[0.0], np.cumsum(counts)])
    y = (t - t[0]).astype(float)
    kc = k - k.mean()
    period = float(kc @ (y - y.mean())) / float(kc @ kc)
    rate = 1e9 / period if period > 0 else 1e9 / p0
    nearest = round(rate)
    return float(nearest) if nearest > 0 and abs(rate - nearest) < _RATE_SNAP * rate else float(rate)


def clock_start_ns(stamps_ns: np.ndarray, rate_hz: float) -> int:
    """The first stamp moved onto the sample clock (ns): the first stamp plus the median residual of the
    first samples' stamps from a uniform clock of ``rate_hz`` through it (stamp jitter removed; the bag's
    time origin, so the resampling grid falls on the samples)."""
    t = np.sort(np.asarray(stamps_ns, dtype=np.int64))[:CLOCK_CHUNK]
    period = 1e9 / rate_hz
    offsets = (t - t[0]).astype(float)
    return int(t[0] + round(float(np.median(offsets - np.rint(offsets / period) * period))))


@dataclass(frozen=True)
class Gap:
    """An excluded stretch between two usable samples, bag time (s after the bag's t0)."""

    start_s: float
    end_s: float

    @property
    def duration_s(self) -> float:
        """Length of the stretch, s."""
        return self.end_s - self.start_s


@dataclass
class TopicQuality:
    """What the checks found in one topic. Counts are samples; ``gaps`` are bag-time stretches."""

    topic: str
    rate_hz: float
    max_abs: float = MAX_ABS_ACCELERATION_M_S2
    unit: str = 'm/s²'
    samples: int = 0
    usable: int = 0
    dropped: int = 0            # missing samples bridged by the resampling (at most MAX_FILLED_SAMPLES in a row)
    resampled: int = 0          # grid points k/rate the usable stretches cover (outside the gaps)
    non_finite: int = 0
    out_of_range: int = 0
    duplicate_stamps: int = 0
    backward_stamps: int = 0
    first_backward_s: float | None = None
    gaps: list[Gap] = field(default_factory=list)

    @property
    def missing_s(self) -> float:
        """Total length of the gaps, s."""
        return float(sum(g.duration_s for g in self.gaps))

    @property
    def intact(self) -> bool:
        """True when every sample is usable and no stretch is missing (dropped samples, interpolated, are
        allowed: counted in ``dropped``)."""
        return not (self.non_finite or self.out_of_range or self.duplicate_stamps or self.backward_stamps
                    or self.gaps)

    @property
    def time_base_broken(self) -> bool:
        """True when so many stamps go backwards that no stretch of the topic can be trusted."""
        return self.backward_stamps > max(1, MAX_BACKWARD_FRACTION * self.samples)

    def summary(self) -> str:
        """The problems found, on one line (empty when intact)."""
        parts = []
        if self.gaps:
            longest = max(self.gaps, key=lambda g: g.duration_s)
            parts.append(f'{len(self.gaps)} gap{"s" if len(self.gaps) > 1 else ""} in its stamps '
                         f'({self.missing_s:.3f} s in all; longest {longest.duration_s:.3f} s at bag time '
                         f'{longest.start_s:.3f}–{longest.end_s:.3f} s)')
        if self.non_finite:
            parts.append(f'{self.non_finite} non-finite value{"s" if self.non_finite > 1 else ""} (NaN/inf)')
        if self.out_of_range:
            parts.append(f'{self.out_of_range} value{"s" if self.out_of_range > 1 else ""} beyond '
                         f'±{self.max_abs:g} {self.unit} (not a physical reading)')
        if self.duplicate_stamps:
            parts.append(f'{self.duplicate_stamps} duplicate header stamp{"s" if self.duplicate_stamps > 1 else ""}')
        if self.backward_stamps:
            parts.append(f'{self.backward_stamps} header stamp{"s" if self.backward_stamps > 1 else ""} going '
                         f'backwards (first at bag time {self.first_backward_s:.3f} s)')
        return '; '.join(parts)

    def to_json(self) -> dict[str, Any]:
        """The ``quality`` entry of a sensor in ``bag compare --json`` / ``calibrate --json``."""
        return {
            'intact': self.intact, 'samples': self.samples, 'usable': self.usable, 'dropped': self.dropped,
            'resampled': self.resampled,
            'non_finite': self.non_finite, 'out_of_range': self.out_of_range,
            'duplicate_stamps': self.duplicate_stamps, 'backward_stamps': self.backward_stamps,
            'gap_count': len(self.gaps), 'missing_s': round(self.missing_s, 6),
            'gaps': [[round(g.start_s, 6), round(g.end_s, 6)] for g in self.gaps[:_REPORTED_GAPS]],
        }

    def refuse(self, allow_partial: bool, how: str = 'rerun with --allow-partial to exclude the bad stretches') -> None:
        """Raise BagQualityError (field: the topic) unless the topic is intact, or it may be used in part
        (``allow_partial``) and its time base holds."""
        if self.intact:
            return
        if self.time_base_broken:
            raise BagQualityError(self.topic, f'{self.summary()}: {self.backward_stamps} of {self.samples} '
                                              'samples out of order, the time base cannot be trusted (nothing '
                                              'is sorted or guessed); fix the stamps of the recording')
        if self.usable < 2:
            raise BagQualityError(self.topic, f'no usable samples: {self.summary()}')
        if not allow_partial:
            raise BagQualityError(self.topic, f'{self.summary()}; {how}')


class QualityChecker:
    """Streaming checks of one topic (see the module docstring).

    ``rate_hz``: nominal sample rate (Hz; None: no gap or drop checks, e.g. an event-driven position topic);
    ``t0_ns``: the bag's t0 (gaps are reported in s after it); ``max_abs``: the largest plausible |value|
    (``unit`` in the messages).
    """

    def __init__(self, topic: str, rate_hz: float | None, t0_ns: int,
                 max_abs: float = MAX_ABS_ACCELERATION_M_S2, unit: str = 'm/s²') -> None:
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
            raise BagQualityError(topic, f'cannot check a topic of rate {rate_hz} Hz')
        self.report = TopicQuality(topic, math.nan if rate_hz is None else float(rate_hz), float(max_abs), unit)
        self.t0_ns = int(t0_ns)
        self.max_abs = float(max_abs)
        self._period_ns = math.inf if rate_hz is None else 1e9 / rate_hz
        self._gap_ns = GAP_PERIODS * self._period_ns
        self.breaks = np.zeros(0, np.int64)      # last push: usable-sample indices that follow a gap
        self._latest: int | None = None          # latest stamp seen (usable or not)
        self._last_usable: int | None = None     # stamp of the last usable sample

    def push(self, stamps_ns: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Check the next samples (bag order; ``values`` (n,) or (n, k)); returns the usable mask (n,)."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        n = stamps.size
        r = self.report
        r.samples += n
        if n == 0:
            return np.zeros(0, bool)
        vals = np.asarray(values, dtype=float).reshape(n, -1)
        finite = np.isfinite(vals).all(axis=1)
        with np.errstate(invalid='ignore'):
            in_range = (np.abs(np.where(np.isfinite(vals), vals, 0.0)) <= self.max_abs).all(axis=1)
        r.non_finite += int(np.count_nonzero(~finite))
        r.out_of_range += int(np.count_nonzero(finite & ~in_range))
        before = np.empty(n, np.int64)              # latest stamp before each sample
        before[0] = self._latest if self._latest is not None else np.iinfo(np.int64).min
        if n > 1:
            np.maximum.accumulate(stamps[:-1], out=before[1:])
            np.maximum(before[1:], before[0], out=before[1:])
        duplicate = stamps == before
        backward = stamps < before
        r.duplicate_stamps += int(np.count_nonzero(duplicate))
        n_back = int(np.count_nonzero(backward))
        if n_back and r.first_backward_s is None:
            r.first_backward_s = (int(stamps[np.argmax(backward)]) - self.t0_ns) * 1e-9
        r.backward_stamps += n_back
        self._latest = int(max(int(before[-1]), int(stamps[-1])))
        usable = finite & in_range & ~duplicate & ~backward
        good = stamps[usable]
        r.usable += good.size
        if good.size:
            chain = good if self._last_usable is None else np.concatenate([[self._last_usable], good])
            steps = np.diff(chain)
            gap = steps > self._gap_ns
            after_gap = np.flatnonzero(gap)
            if math.isfinite(self._period_ns):
                periods = np.rint(steps[~gap] / self._period_ns)
                r.dropped += int(np.maximum(periods - 1, 0).sum())
                r.resampled += int(periods.sum()) + (1 if self._last_usable is None else 0) + after_gap.size
            for i in after_gap:
                r.gaps.append(Gap((int(chain[i]) - self.t0_ns) * 1e-9, (int(chain[i + 1]) - self.t0_ns) * 1e-9))
            self.breaks = after_gap + 1 - (chain.size - good.size)
            self._last_usable = int(good[-1])
        else:
            self.breaks = np.zeros(0, np.int64)
        return usable

    def accept(self, stamp_ns: int, values: Any) -> bool:
        """One sample (a live node's message): True when it is usable (see :meth:`push`)."""
        return bool(self.push(np.array([stamp_ns], np.int64), np.asarray(values, dtype=float).reshape(1, -1))[0])

    def finish(self) -> TopicQuality:
        """The report of everything pushed."""
        return self.report


def settling_time_s(lowpass_hz: float | None, highpass_hz: float | None, order: int) -> float:
    """Time after a gap during which a causal filter of that band still remembers it, s
    (``order / f`` of its lowest edge; 0 unfiltered)."""
    edges = [f for f in (lowpass_hz, highpass_hz) if f]
    return order / min(edges) if edges else 0.0


class Exclusions:
    """Which bag times are excluded: inside a gap (open interval) or within ``settle_s`` after its end."""

    def __init__(self, gaps: list[Gap], settle_s: float = 0.0) -> None:
        self.starts = np.array([g.start_s for g in gaps], dtype=float)      # ascending (stream order)
        self.ends = np.array([g.end_s + settle_s for g in gaps], dtype=float)

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        """Boolean mask over ``t_s`` (s), True where excluded."""
        t = np.asarray(t_s, dtype=float)
        if self.starts.size == 0:
            return np.zeros(t.shape, bool)
        idx = np.searchsorted(self.starts, t, side='left') - 1       # the last gap starting before t
        return (idx >= 0) & (t < self.ends[np.maximum(idx, 0)])


class GridStream:
    """A topic's usable samples on the uniform grid t_k = k/rate (s after ``checker.t0_ns``): the checks of
    ``checker``, then linear interpolation from the stamps (:class:`vbi_twin.signals.dsp.GridResampler`),
    which bridges dropped samples; a gap restarts it, so no grid point lies inside a gap (the grid indices
    jump over it)."""

    def __init__(self, checker: QualityChecker, rate_hz: float | None = None) -> None:
        self.checker = checker
        self.rate_hz = float(rate_hz if rate_hz is not None else checker.report.rate_hz)
        self.grid = GridResampler(self.rate_hz)

    def push(self, stamps_ns: np.ndarray, values: np.ndarray, signal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Check the samples (``values`` (n, k): every axis read) and resample ``signal`` (n,) of the usable
        ones; returns (grid indices k, values at k/rate), in order."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        usable = self.checker.push(stamps, values)
        t = (stamps[usable] - self.checker.t0_ns) * 1e-9
        v = np.asarray(signal, dtype=float)[usable]
        bounds = [0, *(int(b) for b in self.checker.breaks), t.size]
        ks, vs = [], []
        for i in range(len(bounds) - 1):
            if i > 0:
                self.grid.break_run()
            k, x = self.grid(t[bounds[i]:bounds[i + 1]], v[bounds[i]:bounds[i + 1]])
            ks.append(k)
            vs.append(x)
        return np.concatenate(ks), np.concatenate(vs)


def check_positions(topic: str, stamps_ns: np.ndarray, x_m: np.ndarray, t0_ns: int, allow_partial: bool,
                    warnings: list[str] | None = None) -> tuple[np.ndarray, TopicQuality]:
    """The gate for a ``vehicle/position`` series (event-driven: no gap checks): (usable mask, report).

    Non-finite or implausible x and stamps that repeat or go backwards are not used; the topic is refused
    (BagQualityError) unless intact or ``allow_partial``; then what was left out is appended to ``warnings``.
    """
    checker = QualityChecker(topic, None, t0_ns, MAX_ABS_POSITION_M, 'm')
    usable = checker.push(np.asarray(stamps_ns, np.int64), np.asarray(x_m, float))
    report = checker.finish()
    report.refuse(allow_partial, 'rerun with --allow-partial to leave these positions out')
    if not report.intact and warnings is not None:
        warnings.append(f'{topic}: {report.summary()}: these positions are left out')
    return usable, report
