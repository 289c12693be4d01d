"""Content checks of a bag topic's samples: gaps, non-finite or implausible values, header stamps that go
backwards or repeat.

A :class:`QualityChecker` is fed a topic's samples block by block in bag order (streaming, O(1) memory
besides the list of gaps) and returns, for each block, which samples are usable; :meth:`finish` gives
the :class:`TopicQuality` report. The rules (docs/bags.md, "Quality checks"):

- a value that is NaN/inf, or beyond ``MAX_ABS_ACCELERATION_M_S2`` (no accelerometer reads that: a
  corrupted sample), is not used;
- a stamp equal to the latest one before it (duplicate) or earlier (backwards) is not used; more than
  ``MAX_BACKWARD_FRACTION`` of samples stamped backwards means the time base cannot be trusted at all;
- between consecutive usable samples, a step longer than ``GAP_FACTOR`` nominal periods is a gap: at
  least one sample is missing (or was not used). Nothing is interpolated across a gap: the stretch
  between the two samples (plus the filter's settling time after it) is excluded from every metric.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbi_twin.bags.errors import BagQualityError

__all__ = [
    'GAP_FACTOR', 'MAX_ABS_ACCELERATION_M_S2', 'MAX_BACKWARD_FRACTION', 'Exclusions', 'Gap', 'QualityChecker',
    'TopicQuality', 'settling_time_s',
]

MAX_ABS_ACCELERATION_M_S2 = 1e4     # ≈ 1000 g: beyond the range of any accelerometer
GAP_FACTOR = 1.5                    # a step > 1.5 nominal periods between usable samples is a gap
MAX_BACKWARD_FRACTION = 0.01        # more samples stamped backwards: the time base is refused
_REPORTED_GAPS = 20                 # gaps listed in the JSON (all are counted and excluded)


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
    samples: int = 0
    usable: int = 0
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
        """True when every sample is usable and none is missing."""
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
                         f'±{MAX_ABS_ACCELERATION_M_S2:g} m/s² (not a physical reading)')
        if self.duplicate_stamps:
            parts.append(f'{self.duplicate_stamps} duplicate header stamp{"s" if self.duplicate_stamps > 1 else ""}')
        if self.backward_stamps:
            parts.append(f'{self.backward_stamps} header stamp{"s" if self.backward_stamps > 1 else ""} going '
                         f'backwards (first at bag time {self.first_backward_s:.3f} s)')
        return '; '.join(parts)

    def to_json(self) -> dict[str, Any]:
        """The ``quality`` entry of a sensor in ``bag compare --json`` / ``calibrate --json``."""
        return {
            'intact': self.intact, 'samples': self.samples, 'usable': self.usable,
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

    ``rate_hz``: nominal sample rate (Hz); ``t0_ns``: the bag's t0 (gaps are reported in s after it).
    """

    def __init__(self, topic: str, rate_hz: float, t0_ns: int,
                 max_abs: float = MAX_ABS_ACCELERATION_M_S2) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise BagQualityError(topic, f'cannot check a topic of rate {rate_hz} Hz')
        self.report = TopicQuality(topic, float(rate_hz))
        self.t0_ns = int(t0_ns)
        self.max_abs = float(max_abs)
        self._gap_ns = GAP_FACTOR * 1e9 / rate_hz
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
            after_gap = np.flatnonzero(steps > self._gap_ns)
            for i in after_gap:
                r.gaps.append(Gap((int(chain[i]) - self.t0_ns) * 1e-9, (int(chain[i + 1]) - self.t0_ns) * 1e-9))
            self.breaks = after_gap + 1 - (chain.size - good.size)
            self._last_usable = int(good[-1])
        else:
            self.breaks = np.zeros(0, np.int64)
        return usable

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
