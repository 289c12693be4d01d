"""Checking a road-profile CSV (``road.type: file``) before it is used: one pass, constant memory.

The file is a header line, then rows ``x, elevation_track_1, ...`` (m) with x strictly increasing.
:func:`inspect_road_file` reads it once, row by row, and returns what validation needs (the x range,
the column count); :func:`check_road_coverage` refuses a profile that leaves part of the deck
uncovered (the road would be flat there). Errors are one-line FieldErrors on ``road.file``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..bounded import checked_file
from ..errors import FieldError

__all__ = ['MIN_ROWS', 'RoadFileInfo', 'check_road_coverage', 'inspect_road_file']

MIN_ROWS = 4          # samples needed by the cubic spline through the profile
FIELD = 'road.file'
MAX_ABS_ELEVATION_M = 1.0     # a road irregularity beyond ±1 m is not a road (and overflows the coupling)


@dataclass(frozen=True)
class RoadFileInfo:
    """Summary of a valid road CSV: x of the first and last sample (m), rows, elevation columns."""

    x_first: float
    x_last: float
    n_rows: int
    n_tracks: int


def _number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FieldError(FIELD, f'{where}: {text.strip()[:30]!r} is not a number') from None
    if not math.isfinite(value):
        raise FieldError(FIELD, f'{where}: {text.strip()!r} is not finite')
    return value


def inspect_road_file(path: Path) -> RoadFileInfo:
    """Check a road CSV: a header, at least MIN_ROWS rows of the same width (x and >= 1 elevation, m,
    finite), x strictly increasing. Blank lines and lines starting with ``#`` are skipped."""
    name = path.name
    n_rows, n_columns = 0, 0
    x_first = x_prev = math.nan
    if not path.exists():
        raise FieldError(FIELD, f'no such file: {path} (relative to the scenario file)')
    checked_file(path, FIELD, 'road')
    try:
        with path.open(encoding='utf-8', newline='') as handle:
            header = next((line for line in handle if line.strip() and not line.lstrip().startswith('#')), None)
            if header is None:
                raise FieldError(FIELD, f'{name} is empty: it needs a header line, then at least {MIN_ROWS} rows '
                                           '"x, elevation" (m)')
            for number, line in enumerate(handle, start=2):
                if not line.strip() or line.lstrip().startswith('#'):
                    continue
                cells = line.split(',')
                where = f'{name} line {number}'
                if n_columns == 0:
                    n_columns = len(cells)
                    if n_columns < 2:
                        raise FieldError(FIELD, f'{where}: needs x and at least one elevation column, '
                                                   'comma-separated')
                elif len(cells) != n_columns:
                    raise FieldError(FIELD, f'{where}: {len(cells)} columns, the rows before have {n_columns}')
                values = [_number(c, where) for c in cells]
                tall = [v for v in values[1:] if abs(v) > MAX_ABS_ELEVATION_M]
                if tall:
                    raise FieldError(FIELD, f'{where}: elevation {tall[0]:g} m is beyond ±{MAX_ABS_ELEVATION_M:g} m '
                                            '(the file holds the road irregularity in m, not levels or mm)')
                if n_rows and not values[0] > x_prev:
                    raise FieldError(FIELD, f'{where}: x = {values[0]:g} m does not increase (previous '
                                               f'{x_prev:g} m)')
                if not n_rows:
                    x_first = values[0]
                x_prev = values[0]
                n_rows += 1
    except FileNotFoundError:
        raise FieldError(FIELD, f'no such file: {path} (relative to the scenario file)') from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FieldError(FIELD, f'cannot read {path}: {exc}') from None
    if n_rows < MIN_ROWS:
        raise FieldError(FIELD, f'{name} has {n_rows} data row(s) after its header; at least {MIN_ROWS} are '
                                   'needed')
    return RoadFileInfo(x_first=x_first, x_last=x_prev, n_rows=n_rows, n_tracks=n_columns - 1)


def check_road_coverage(info: RoadFileInfo, name: str, deck_length: float) -> None:
    """Refuse a profile that does not reach over the whole deck [0, deck_length] (m)."""
    tol = 1e-9 * max(deck_length, 1.0)
    gaps = []
    if info.x_first > tol:
        gaps.append(f'0 to {info.x_first:g} m')
    if info.x_last < deck_length - tol:
        gaps.append(f'{info.x_last:g} to {deck_length:g} m')
    if gaps:
        raise FieldError(FIELD, f'{name} covers x = {info.x_first:g} to {info.x_last:g} m but the deck runs '
                                   f'from 0 to {deck_length:g} m: {" and ".join(gaps)} would be flat; extend '
                                   'the profile over the whole deck')
