"""DAF statistics of a sweep: mean, std, percentiles and exceedance of a code value."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

AASHTO_IM = 0.33                    # AASHTO LRFD dynamic load allowance (IM) for truck loads
DEFAULT_CODE_DAF = 1.0 + AASHTO_IM  # a DAF above this exceeds the code allowance
DEFAULT_BAND = (5.0, 95.0)          # percentile band of the plots, %


@dataclass(frozen=True)
class DafStatistics:
    """Summary of a DAF sample (dimensionless)."""

    n: int
    mean: float
    std: float                      # sample standard deviation (ddof = 1; 0 for n = 1)
    min: float
    max: float
    p05: float                      # percentiles by linear interpolation (numpy's default)
    p50: float
    p95: float
    code_daf: float                 # the code value compared against, e.g. 1.33
    exceedance_probability: float   # fraction of the sample with DAF > code_daf

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def daf_statistics(daf: Sequence[float] | np.ndarray, code_daf: float = DEFAULT_CODE_DAF) -> DafStatistics:
    """Statistics of ``daf`` (NaNs are rejected: a crossing without a DAF is a failed row)."""
    values = np.asarray(daf, dtype=float).ravel()
    if values.size == 0:
        raise ValueError('daf: empty sample; at least one crossing is needed for statistics')
    if not np.all(np.isfinite(values)):
        raise ValueError('daf: sample contains NaN or inf')
    if not np.isfinite(code_daf) or code_daf <= 0:
        raise ValueError(f'code_daf: must be finite and > 0, got {code_daf!r}')
    p05, p50, p95 = np.percentile(values, [5.0, 50.0, 95.0])
    return DafStatistics(
        n=int(values.size), mean=float(values.mean()),
        std=float(values.std(ddof=1)) if values.size > 1 else 0.0,
        min=float(values.min()), max=float(values.max()),
        p05=float(p05), p50=float(p50), p95=float(p95), code_daf=float(code_daf),
        exceedance_probability=float(np.count_nonzero(values > code_daf) / values.size))


def grouped_statistics(rows: Iterable[dict[str, Any]], by: Sequence[str],
                       code_daf: float = DEFAULT_CODE_DAF) -> list[dict[str, Any]]:
    """Statistics of the ``daf`` column per distinct value of the ``by`` columns, in first-seen order."""
    groups: dict[tuple, list[float]] = {}
    for row in rows:
        groups.setdefault(tuple(row[name] for name in by), []).append(row['daf'])
    out = []
    for key, values in groups.items():
        entry: dict[str, Any] = dict(zip(by, key, strict=True))
        entry.update(daf_statistics(values, code_daf).to_dict())
        out.append(entry)
    return out


def speed_bands(speeds: Sequence[float], daf: Sequence[float],
                band: tuple[float, float] = DEFAULT_BAND) -> dict[str, np.ndarray]:
    """Per distinct speed (sorted): mean, median and the ``band`` percentiles of DAF, for plots."""
    speeds_arr = np.asarray(speeds, dtype=float)
    daf_arr = np.asarray(daf, dtype=float)
    unique = np.unique(speeds_arr)
    lo, mid, hi, mean = (np.empty(unique.size) for _ in range(4))
    for i, v in enumerate(unique):
        sample = daf_arr[speeds_arr == v]
        lo[i], mid[i], hi[i] = np.percentile(sample, [band[0], 50.0, band[1]])
        mean[i] = sample.mean()
    return {'speed': unique, 'mean': mean, 'p50': mid, 'low': lo, 'high': hi}
