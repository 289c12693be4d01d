"""Sweep grids: speed × road class × seed × vehicle, expanded to rows with deterministic ids and seeds."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

from vbi_twin.errors import FieldError
from vbi_twin.scenario.schema import RANGES

ROAD_CLASSES = ('A', 'B', 'C', 'D', 'E', 'F', 'G', 'H')
# Bounds of the grid: each axis and the whole grid (rows, tasks and results are held in memory,
# about 2 kB per row, so 10^6 rows stay near 2 GB).
MAX_SPEEDS = 100_000
MAX_SEEDS = 1_000_000
MAX_VEHICLES = 1_000
MAX_ROWS = 1_000_000
DEFAULT_CHUNK_SIZE = 16   # rows per batch: enough to amortise a batch, small enough to balance 2 workers
MAX_CHUNK_SIZE = 10_000   # rows per batch at most (a batch's crossings are stepped together in memory)


@dataclass(frozen=True)
class SweepGrid:
    """The axes of a sweep. ``None`` in ``road_classes``/``vehicles`` means "as in the scenario"."""

    speeds: tuple[float, ...]                       # m/s, > 0
    road_classes: tuple[str | None, ...] = (None,)  # ISO 8608 class letters, or None
    seeds: tuple[int, ...] = (0,)                   # replicate seeds (roughness realisations)
    vehicles: tuple[str | None, ...] = (None,)      # vehicle variant names, or None

    @property
    def n_rows(self) -> int:
        return len(self.speeds) * len(self.road_classes) * len(self.seeds) * len(self.vehicles)

    def check_size(self) -> None:
        """FieldError unless every axis and the whole grid are within the bounds (MAX_*)."""
        for field, values, bound in (('--speeds', self.speeds, MAX_SPEEDS), ('--seeds', self.seeds, MAX_SEEDS),
                                     ('--vehicles', self.vehicles, MAX_VEHICLES)):
            if len(values) > bound:
                raise FieldError(field, f'at most {bound} values, got {len(values)}')
        if self.n_rows > MAX_ROWS:
            raise FieldError('--speeds', f'the grid has {self.n_rows} rows (speeds {len(self.speeds)} x classes '
                                         f'{len(self.road_classes)} x seeds {len(self.seeds)} x vehicles '
                                         f'{len(self.vehicles)}); at most {MAX_ROWS}: split the sweep over '
                                         'several --out tables')


@dataclass(frozen=True)
class SweepRow:
    """One crossing of the sweep."""

    index: int            # position in grid order (vehicle, road class, seed, speed; speed fastest)
    row_id: str           # deterministic key: hash of the scenario fingerprint and the row's axes
    speed: float          # m/s
    road_class: str | None
    seed: int             # replicate seed as given on the command line
    vehicle: str | None
    profile_seed: int     # seed handed to the roughness generator (derived, see derive_profile_seed)

    @property
    def group_key(self) -> tuple[str | None, str | None]:
        """Rows with the same key share bridge and vehicle and can be stepped in one batch."""
        return (self.vehicle, self.road_class)


def derive_profile_seed(road_class: str | None, seed: int) -> int:
    """Roughness seed of a row, a pure function of (road class, replicate seed).

    It does not depend on the speed or the vehicle, so one replicate seed is the same road at every
    speed and for every vehicle (common random numbers), and it does not depend on the backend.
    """
    digest = hashlib.sha256(f'vbi_twin.sweep/profile/{road_class}/{int(seed)}'.encode()).digest()
    return int.from_bytes(digest[:8], 'little') & (2**63 - 1)


def make_row_id(fingerprint: str, speed: float, road_class: str | None, seed: int,
                vehicle: str | None) -> str:
    """Deterministic row key (16 hex digits). ``repr(speed)`` keeps every bit of the float."""
    key = json.dumps([fingerprint, repr(float(speed)), road_class, int(seed), vehicle])
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def expand(grid: SweepGrid, fingerprint: str) -> list[SweepRow]:
    """All rows of ``grid`` in grid order; ``fingerprint`` identifies the scenario (+ overrides)."""
    rows: list[SweepRow] = []
    for vehicle in grid.vehicles:
        for road_class in grid.road_classes:
            for seed in grid.seeds:
                for speed in grid.speeds:
                    rows.append(SweepRow(
                        index=len(rows),
                        row_id=make_row_id(fingerprint, speed, road_class, seed, vehicle),
                        speed=float(speed), road_class=road_class, seed=int(seed), vehicle=vehicle,
                        profile_seed=derive_profile_seed(road_class, seed)))
    return rows


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(',') if item.strip()]


SPEED_RANGE = RANGES['speed']                   # m/s, the scenario's vehicle speed range


def parse_speeds(text: str) -> tuple[float, ...]:
    """``"10,20.5,30"`` or a range ``"START:STOP:COUNT"`` (inclusive, like numpy.linspace), m/s."""
    field = '--speeds'
    text = text.strip()
    if not text:
        raise FieldError(field, 'empty; give speeds in m/s, e.g. 10,20,30 or 5:30:26')
    if ':' in text:
        parts = text.split(':')
        if len(parts) != 3:
            raise FieldError(field, f'range {text!r} must be START:STOP:COUNT, e.g. 5:30:26')
        try:
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise FieldError(field, f'range {text!r} must be START:STOP:COUNT with a whole COUNT') \
                from None
        if not 1 <= count <= MAX_SPEEDS:
            raise FieldError(field, f'COUNT must be in 1..{MAX_SPEEDS}, got {count}')
        step = (stop - start) / (count - 1) if count > 1 else 0.0
        speeds = [start + step * i for i in range(count)]
    else:
        speeds = []
        items = _split(text)
        if len(items) > MAX_SPEEDS:
            raise FieldError(field, f'at most {MAX_SPEEDS} speeds, got {len(items)}')
        for item in items:
            try:
                speeds.append(float(item))
            except ValueError:
                raise FieldError(field, f'{item!r} is not a number (m/s)') from None
    low, high = SPEED_RANGE['ge'], SPEED_RANGE['le']
    for v in speeds:
        if not (math.isfinite(v) and low <= v <= high):
            raise FieldError(field, f'every speed must be in [{low:g}, {high:g}] m/s (a vehicle speed), got {v!r}')
    if len(set(speeds)) != len(speeds):
        raise FieldError(field, 'speeds must be distinct')
    return tuple(speeds)


def parse_road_classes(text: str | None) -> tuple[str | None, ...]:
    """``"A,B,C"`` (ISO 8608 A–H), ``"smooth"`` allowed too; None keeps the scenario's road."""
    if text is None:
        return (None,)
    classes: list[str | None] = []
    for item in _split(text):
        name = item.lower() if item.lower() == 'smooth' else item.upper()
        if name != 'smooth' and name not in ROAD_CLASSES:
            raise FieldError('--road-classes',
                                  f'{item!r} is not an ISO 8608 class; allowed: A-H or smooth')
        classes.append(name)
    if not classes:
        raise FieldError('--road-classes', 'empty; give classes A-H, e.g. A,B,C')
    if len(set(classes)) != len(classes):
        raise FieldError('--road-classes', 'classes must be distinct')
    return tuple(classes)


def parse_seeds(text: str | None) -> tuple[int, ...]:
    """``"N"`` (a single whole number: seeds 0..N-1) or a list ``"3,7,11"`` (integers >= 0)."""
    field = '--seeds'
    if text is None:
        return (0,)
    items = _split(text)
    try:
        values = [int(item) for item in items]
    except ValueError:
        raise FieldError(field, f'{text!r} must be a count N or a comma list of integers >= 0') \
            from None
    if not values:
        raise FieldError(field, 'empty; give a count N or a list of integers >= 0')
    if len(values) == 1 and ',' not in text:
        count = values[0]
        if not 1 <= count <= MAX_SEEDS:
            raise FieldError(field, f'count must be in 1..{MAX_SEEDS}, got {count}')
        return tuple(range(count))
    if any(not 0 <= v < 2**63 for v in values):
        raise FieldError(field, f'seeds must be integers in 0..2**63-1, got {values}')
    if len(set(values)) != len(values):
        raise FieldError(field, 'seeds must be distinct')
    return tuple(values)


def parse_vehicles(text: str | None) -> tuple[str | None, ...]:
    """Comma list of vehicle variant names; None keeps the scenario's vehicles."""
    if text is None:
        return (None,)
    names = _split(text)
    if not names:
        raise FieldError('--vehicles', 'empty; give variant names, e.g. half_car,quarter_car')
    if len(names) > MAX_VEHICLES:
        raise FieldError('--vehicles', f'at most {MAX_VEHICLES} variants, got {len(names)}')
    if len(set(names)) != len(names):
        raise FieldError('--vehicles', 'vehicle names must be distinct')
    return tuple(names)


@dataclass(frozen=True)
class ChunkTask:
    """What a worker needs to compute one chunk (picklable; the worker reloads the scenario)."""

    index: int
    scenario_path: str
    overrides: tuple[str, ...]
    rows: tuple[SweepRow, ...]
    vehicle_files: tuple[tuple[str, str], ...] = ()   # (variant name, absolute YAML path)
    reference_speed: float = 0.0   # m/s: the bridge (mode selection) is built once at this speed
    fingerprint: str = ''          # the sweep's fingerprint (keys the worker-side caches)


@dataclass
class ChunkResult:
    """Rows of one chunk (table dicts, grid order) and the worker's cost."""

    index: int
    rows: list[dict[str, Any]]
    compute_s: float          # wall time inside the worker, s
    mode_steps: int           # Σ over crossings of n_modes × n_steps actually stepped
    error: tuple[str, str] | None = None   # (field, message) of a bad-input error met by the worker
