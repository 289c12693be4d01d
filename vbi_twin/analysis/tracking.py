"""Tracking the bridge from record to record: modes, temperature, stiffness, a novelty chart (``vbi-twin track``).

One row per record (:func:`record_row`, a picklable top-level task so an archive runs on the sweep
backends, one task per bag):

- the record's time (its first IMU stamp) and temperature (the median of ``sensor_msgs/Temperature`` on
  ``bridge/temperature``, °C; NaN without the topic);
- the OMA of its ambient stretches (``bag modes``): per tracked bending mode of the model (1..n) the
  frequency, its σ, the damping ratio and its σ, and the MAC with the model's shape at the sensors;
- the identified stiffness scale: ``calibrate`` of ``e_scale`` to those frequencies, σ-weighted, with its σ.

Then over all rows (:func:`novelty_chart`), a **reference period** (the first ``reference`` records) and
the chart's features: the identified stiffness scale (``chart='stiffness'``, the default: one feature that
pools every mode, σ-weighted through the twin, so a change of the whole girder's stiffness stands out
most), or the tracked frequencies (``'frequencies'``, one feature per mode: also a change that does not
move every mode alike):

- per feature, the least-squares line f = a + b·T on temperature over the reference records where that mode
  was identified (b = 0 when a reference record has no temperature), with the residual std s (n − 2
  degrees of freedom);
- for every record, the standardised prediction residual of each mode
  z = (f − a − b·T) / (s·√(1 + 1/n + (T − T̄)²/Sxx)), which is Student-t with n − 2 degrees of freedom
  for a record like the reference ones; the **novelty** is the mean of z² over the features;
- the **threshold** is the (1 − ``false_alarm``) quantile of that mean under the reference model (modes
  independent, Gaussian residuals), by Monte Carlo of independent t variates (seeded): a record of the
  reference population exceeds it with probability ``false_alarm``. ``alarm`` is novelty > threshold;
  the live monitor's ERROR limit is the quantile at ``false_alarm``/100.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vbi_twin.errors import FieldError

MC_DRAWS = 200_000       # Monte Carlo draws of the novelty under the reference model
MC_SEED = 20_260_101


@dataclass(frozen=True)
class TrackTask:
    """One record to reduce to a row (picklable: a worker reloads the scenario, cached per process)."""

    index: int
    bag: str
    scenario: str
    overrides: tuple[str, ...] = ()
    n_modes: int = 3
    temperature_topic: str = 'bridge/temperature'
    max_order: int = 40
    block_rows: int | None = None
    n_blocks: int = 8
    event_margin: tuple[float, float] = (2.0, 5.0)
    allow_partial: bool = False


def columns(n_modes: int) -> dict[str, tuple[type, str]]:
    """The archive table's columns for ``n_modes`` tracked modes (name → (type, description))."""
    cols: dict[str, tuple[type, str]] = {
        'row_id': (str, 'sha256 of the bag path (16 hex digits)'),
        'index': (int, 'position of the bag in the archive (time order of the paths given)'),
        'path': (str, 'the bag'),
        'time_ns': (int, 'first IMU stamp, ns since 1970'),
        'temperature_c': (float, 'median of bridge/temperature over the record, °C (NaN: no topic)'),
    }
    for i in range(1, n_modes + 1):
        cols[f'f{i}_hz'] = (float, f'frequency of bending mode {i}, Hz (NaN: not identified)')
        cols[f'f{i}_std_hz'] = (float, 'its σ from the scatter between blocks, Hz')
        cols[f'zeta{i}'] = (float, f'damping ratio of bending mode {i}')
        cols[f'zeta{i}_std'] = (float, 'its σ')
        cols[f'mac{i}'] = (float, f'MAC of the identified shape with the model\'s mode {i} at the sensors')
    cols['stiffness_scale'] = (float, 'e_scale calibrated to the identified frequencies (σ-weighted)')
    cols['stiffness_std'] = (float, 'its σ')
    cols['ambient_s'] = (float, 'ambient time the OMA used, s')
    cols['events'] = (int, 'vehicle events left out')
    return cols


def row_id(bag: str | os.PathLike[str]) -> str:
    """The row key of a bag: sha256 of its resolved path."""
    return hashlib.sha256(str(Path(bag).resolve()).encode()).hexdigest()[:16]


def read_temperature(bag: str | os.PathLike[str], topic: str) -> float:
    """Median °C of ``sensor_msgs/Temperature`` on ``topic`` over the bag (NaN if the bag has no such topic;
    non-finite readings are left out)."""
    from vbi_twin.bags.cdr import decode_temperature
    from vbi_twin.bags.reader import bag_info, iter_raw
    from vbi_twin.bags.topics import find_topic
    info = bag_info(bag)
    name = find_topic(topic, info.topics)
    if name is None:
        return math.nan
    values = [decode_temperature(m.data, m.topic, m.timestamp_ns)[1] for m in iter_raw(bag, [name])]
    values = [v for v in values if math.isfinite(v)]
    return float(np.median(values)) if values else math.nan


@functools.lru_cache(maxsize=4)
def _scenario(scenario: str, overrides: tuple[str, ...]) -> tuple[Any, dict[str, Any], Path]:
    from vbi_twin.scenario import apply_overrides, build, read_mapping, scenario_from_mapping
    path = Path(scenario)
    mapping = apply_overrides(read_mapping(path), list(overrides))
    base = path.resolve().parent
    return build(scenario_from_mapping(mapping, base)), mapping, base


def record_row(task: TrackTask) -> dict[str, Any]:
    """The archive row of one bag (module docstring)."""
    from dataclasses import replace

    from vbi_twin.analysis.calibrate import calibrate, oma_targets
    from vbi_twin.analysis.modes import ModesOptions, bag_modes, default_settings
    built, mapping, base = _scenario(task.scenario, tuple(task.overrides))
    settings = replace(default_settings(built), max_order=task.max_order, block_rows=task.block_rows,
                       n_blocks=task.n_blocks)
    report = bag_modes(task.bag, built, ModesOptions(event_before_s=task.event_margin[0],
                                                     event_after_s=task.event_margin[1], oma=settings,
                                                     allow_partial=task.allow_partial))
    numbers, modes, macs = oma_targets(report, built, mapping, base, task.n_modes)
    row: dict[str, Any] = {'row_id': row_id(task.bag), 'index': task.index, 'path': str(task.bag),
                           'time_ns': int(report.record.start_ns),
                           'temperature_c': read_temperature(task.bag, task.temperature_topic)}
    by_number = dict(zip(numbers, zip(modes, macs, strict=True), strict=True))
    for i in range(task.n_modes):
        mode, value = by_number.get(i, (None, math.nan))
        row[f'f{i + 1}_hz'] = math.nan if mode is None else float(mode.frequency_hz)
        row[f'f{i + 1}_std_hz'] = math.nan if mode is None else float(mode.frequency_std_hz)
        row[f'zeta{i + 1}'] = math.nan if mode is None else float(mode.damping_ratio)
        row[f'zeta{i + 1}_std'] = math.nan if mode is None else float(mode.damping_std)
        row[f'mac{i + 1}'] = float(value)
    scale = std = math.nan
    if numbers:
        sigmas = [m.frequency_std_hz for m in modes]
        weighted = all(math.isfinite(v) and v > 0 for v in sigmas)
        fit = calibrate(mapping, base, [m.frequency_hz for m in modes], ['e_scale'], mode_numbers=numbers,
                        sigmas_hz=sigmas if weighted else None)
        scale = float(fit.fitted['e_scale'])
        std = float(fit.std.get('e_scale', math.nan))
    row.update(stiffness_scale=scale, stiffness_std=std, ambient_s=float(report.record.ambient_s),
               events=len(report.record.events))
    return row


# ------------------------------------------------------------------------------------------------
# the novelty chart

@dataclass
class NoveltyModel:
    """Per mode, f = a + b·T over the reference records where it was identified, the residual std, and
    what the leverage needs (mean temperature, Sxx, count)."""

    intercept: np.ndarray
    slope: np.ndarray
    residual_std: np.ndarray
    t_mean: np.ndarray
    t_sxx: np.ndarray
    n: np.ndarray
    with_temperature: bool

    @classmethod
    def fit(cls, temperature_c: np.ndarray, frequencies_hz: np.ndarray) -> NoveltyModel:
        """Fit on the reference rows: temperature (n,), frequencies (n, m), NaN where a mode was not identified
        (left out of that mode's line); no slope when a reference record has no temperature."""
        t = np.asarray(temperature_c, float)
        f = np.asarray(frequencies_hz, float)
        with_t = bool(np.all(np.isfinite(t))) and float(np.ptp(t)) > 0
        m = f.shape[1]
        out = cls(*(np.zeros(m) for _ in range(6)), with_t)
        for i in range(m):
            ok = np.isfinite(f[:, i])
            n = int(ok.sum())
            if n < (4 if with_t else 3):
                raise FieldError('reference', f'mode {i + 1} is identified in {n} of the {f.shape[0]} reference '
                                              f'records; the regression needs at least {4 if with_t else 3}')
            ti = t[ok] if with_t else np.zeros(n)
            fi = f[ok, i]
            out.t_mean[i] = ti.mean()
            out.t_sxx[i] = float(np.sum((ti - ti.mean()) ** 2)) if with_t else math.inf
            out.slope[i] = float((ti - ti.mean()) @ (fi - fi.mean())) / out.t_sxx[i] if with_t else 0.0
            out.intercept[i] = fi.mean() - out.slope[i] * ti.mean()
            out.n[i] = n
            resid = fi - out.intercept[i] - out.slope[i] * ti
            out.residual_std[i] = math.sqrt(float(resid @ resid) / (n - (2 if with_t else 1)))
        return out

    @property
    def dof(self) -> np.ndarray:
        """Degrees of freedom of each mode's residual std."""
        return self.n - (2 if self.with_temperature else 1)

    def z(self, temperature_c: float, frequencies_hz: np.ndarray) -> np.ndarray:
        """Standardised prediction residuals of one record's frequencies (NaN for a missing mode, or for
        every mode when the model has a slope and the record no temperature)."""
        t = temperature_c if self.with_temperature else 0.0
        if not math.isfinite(t):
            return np.full(self.intercept.size, np.nan)
        lever = 1.0 + 1.0 / self.n + (((t - self.t_mean) ** 2 / self.t_sxx) if self.with_temperature else 0.0)
        return (np.asarray(frequencies_hz, float) - self.intercept - self.slope * t) / (self.residual_std
                                                                                         * np.sqrt(lever))

    def threshold(self, false_alarm: float, modes: np.ndarray | None = None) -> float:
        """The (1 − false_alarm) quantile of the mean of squared t variates, one per mode in ``modes``
        (default all) with that mode's degrees of freedom."""
        dof = self.dof if modes is None else self.dof[modes]
        rng = np.random.default_rng(MC_SEED)
        draws = np.column_stack([rng.standard_t(d, MC_DRAWS) for d in dof])
        return float(np.quantile(np.mean(draws**2, axis=1), 1.0 - false_alarm))


@dataclass
class TrackReport:
    """The rows (archive columns), the model, the threshold(s) and the options."""

    rows: list[dict[str, Any]]
    n_modes: int
    reference: int
    false_alarm: float
    model: NoveltyModel
    threshold: float
    error_threshold: float
    novelty: list[float] = field(default_factory=list)
    thresholds: list[float] = field(default_factory=list)
    chart: str = 'stiffness'

    def to_json(self) -> dict[str, Any]:
        """The ``track --json`` object."""
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None
        from datetime import datetime, timezone
        records = []
        for row, nov, thr in zip(self.rows, self.novelty, self.thresholds, strict=True):
            records.append({
                'path': row['path'], 'time': datetime.fromtimestamp(row['time_ns'] * 1e-9, timezone.utc).isoformat(),
                'time_ns': row['time_ns'], 'temperature_c': num(row['temperature_c']),
                'frequencies_hz': [num(row[f'f{i}_hz']) for i in range(1, self.n_modes + 1)],
                'frequency_std_hz': [num(row[f'f{i}_std_hz']) for i in range(1, self.n_modes + 1)],
                'damping_ratio': [num(row[f'zeta{i}']) for i in range(1, self.n_modes + 1)],
                'mac': [num(row[f'mac{i}']) for i in range(1, self.n_modes + 1)],
                'stiffness_scale': num(row['stiffness_scale']), 'stiffness_std': num(row['stiffness_std']),
                'ambient_s': row['ambient_s'], 'events': row['events'], 'novelty': num(nov),
                'threshold': num(thr), 'alarm': bool(math.isfinite(nov) and nov > thr),
                'reference': row['index'] < self.reference})
        return {'records': records, 'chart': self.chart, 'threshold': self.threshold,
                'error_threshold': self.error_threshold,
                'false_alarm': self.false_alarm, 'reference': self.reference, 'modes': self.n_modes,
                'regression': {'intercept_hz': self.model.intercept.tolist(),
                               'slope_hz_per_c': self.model.slope.tolist(),
                               'residual_std_hz': self.model.residual_std.tolist(),
                               'dof': self.model.dof.tolist(), 't_mean_c': self.model.t_mean.tolist(),
                               't_sxx': [v if math.isfinite(v) else None for v in self.model.t_sxx.tolist()],
                               'n': self.model.n.tolist(), 'with_temperature': self.model.with_temperature}}


CHARTS = ('frequencies', 'stiffness')


def novelty_chart(rows: Sequence[Mapping[str, Any]], n_modes: int, reference: int | None = None,
                  false_alarm: float = 0.01, chart: str = 'stiffness') -> TrackReport:
    """The chart over rows in time order (module docstring); ``reference`` records (default the first 8, at
    most all but one); ``chart``: the features regressed on temperature, the tracked frequencies or the
    identified stiffness scale (one feature that pools every mode, σ-weighted)."""
    if chart not in CHARTS:
        raise FieldError('chart', f'must be one of {", ".join(CHARTS)}, got {chart!r}')
    rows = sorted((dict(r) for r in rows), key=lambda r: (r['time_ns'], r['path']))
    if not 0 < false_alarm < 0.5:
        raise FieldError('false_alarm', f'must be in (0, 0.5), got {false_alarm}')
    n_ref = min(8, max(len(rows) - 1, 0)) if reference is None else reference
    if not 4 <= n_ref <= len(rows):
        raise FieldError('reference', f'must be in [4, {len(rows)}] records (the number of records), got {n_ref}')
    for i, row in enumerate(rows):
        row['index'] = i
    names = [f'f{i}_hz' for i in range(1, n_modes + 1)] if chart == 'frequencies' else ['stiffness_scale']
    freq = np.array([[row[name] for name in names] for row in rows], float)
    temp = np.array([row['temperature_c'] for row in rows], float)
    model = NoveltyModel.fit(temp[:n_ref], freq[:n_ref])
    threshold = model.threshold(false_alarm)
    report = TrackReport(rows, n_modes, n_ref, false_alarm, model, threshold, model.threshold(false_alarm / 100),
                         chart=chart)
    for row, f in zip(rows, freq, strict=True):
        z = model.z(row['temperature_c'], f)
        present = np.isfinite(z)
        report.novelty.append(float(np.mean(z[present] ** 2)) if present.any() else math.nan)
        report.thresholds.append(threshold if present.all() else
                                 (model.threshold(false_alarm, np.flatnonzero(present)) if present.any() else math.nan))
    return report
