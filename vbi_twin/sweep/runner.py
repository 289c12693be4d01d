"""Sweep runner: plan chunks of rows, run them on a backend, persist each finished chunk, resume.

Chunks are a pure function of the grid (rows in grid order, grouped by (vehicle, road class), cut
every ``chunk_size`` rows), never of the backend or of what is already done, so every row is always
computed inside the same batch and results are bit-identical between backends and across resumes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vbi_twin.bounded import read_bytes
from vbi_twin.errors import FieldError

from .backends import Backend, run_tasks
from .grid import DEFAULT_CHUNK_SIZE, MAX_CHUNK_SIZE, ChunkResult, ChunkTask, SweepGrid, SweepRow, expand
from .store import StoreError, TableStore

log = logging.getLogger(__name__)


@dataclass
class SweepOutcome:
    rows: list[dict[str, Any]]          # every row of the grid, grid order
    computed: int                       # rows computed in this run
    resumed: int                        # rows found already done
    compute_s: float                    # Σ worker compute time of this run, s
    wall_s: float                       # wall time of this run, s
    mode_steps: int
    chunks: int
    backend: str
    extras: dict[str, Any] = field(default_factory=dict)


def sweep_fingerprint(scenario_path: str | Path, overrides: Sequence[str],
                      vehicle_files: Sequence[tuple[str, str]] = ()) -> str:
    """sha256 of the scenario file, the overrides and any vehicle variant files (16 hex digits)."""
    digest = hashlib.sha256()
    digest.update(read_bytes(scenario_path, 'scenario', 'scenario'))
    digest.update(json.dumps(list(overrides)).encode())
    for name, path in vehicle_files:
        digest.update(name.encode())
        digest.update(read_bytes(path, '--vehicles', 'vehicles'))
    return digest.hexdigest()[:16]


def plan_chunks(rows: Sequence[SweepRow], chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[tuple[SweepRow, ...]]:
    """Rows grouped by (vehicle, road class) in grid order, each group cut every ``chunk_size`` rows."""
    if not 1 <= chunk_size <= MAX_CHUNK_SIZE:
        raise FieldError('--chunk-size', f'must be in 1..{MAX_CHUNK_SIZE}, got {chunk_size}')
    groups: dict[tuple, list[SweepRow]] = {}
    for row in rows:
        groups.setdefault(row.group_key, []).append(row)
    chunks = []
    for members in groups.values():
        for start in range(0, len(members), chunk_size):
            chunks.append(tuple(members[start:start + chunk_size]))
    return chunks


def run_sweep(scenario_path: str | Path, grid: SweepGrid, *, overrides: Sequence[str] = (),
              vehicle_files: Sequence[tuple[str, str]] = (), backend: Backend | None = None,
              out: Path | None = None, fresh: bool = False, chunk_size: int = DEFAULT_CHUNK_SIZE,
              evaluator: Callable[[ChunkTask], ChunkResult] | None = None,
              progress: bool = True) -> SweepOutcome:
    """Run (or resume) a sweep. With ``out`` every finished chunk is persisted before the next is
    awaited, so an interruption loses at most the chunks in flight; rerunning resumes."""
    if evaluator is None:
        from .crossing import evaluate_chunk as evaluator
    backend = backend or Backend()
    scenario_path = str(Path(scenario_path).resolve())
    fingerprint = sweep_fingerprint(scenario_path, overrides, vehicle_files)
    grid.check_size()
    rows = expand(grid, fingerprint)
    store = TableStore(Path(out), fingerprint) if out is not None else None
    with store.locked() if store is not None else nullcontext():
        done: dict[str, dict[str, Any]] = {}
        if store is not None:
            done = store.load(fresh=fresh)
            _refuse_dropping_rows(store, done, rows)
            store.start()
        chunks = plan_chunks(rows, chunk_size)
        tasks = [ChunkTask(i, scenario_path, tuple(overrides), chunk, tuple(vehicle_files), grid.speeds[0],
                           fingerprint)
                 for i, chunk in enumerate(chunks) if not all(r.row_id in done for r in chunk)]
        resumed = sum(1 for r in rows if r.row_id in done)
        if resumed:
            log.info('resuming: %d of %d rows already done', resumed, len(rows))

        bar = _progress_bar(len(rows), resumed, progress)
        t0 = time.perf_counter()
        compute_s, mode_steps, computed = 0.0, 0, 0
        try:
            for _, result in run_tasks(evaluator, tasks, backend):
                if result.error is not None:   # returned, not raised: exceptions with fields do not pickle
                    raise FieldError(*result.error)
                new_rows = [r for r in result.rows if r['row_id'] not in done]
                if store is not None:
                    store.append(result.index, result.rows)
                for r in new_rows:
                    done[r['row_id']] = r
                computed += len(new_rows)
                compute_s += result.compute_s
                mode_steps += result.mode_steps
                if bar is not None:
                    bar.update(len(new_rows))
        finally:
            if bar is not None:
                bar.close()
        wall_s = time.perf_counter() - t0
        ordered = [dict(done[r.row_id], index=r.index) for r in rows]   # index: position in this grid
        if store is not None:
            store.finalize(ordered)
    return SweepOutcome(rows=ordered, computed=computed, resumed=resumed, compute_s=compute_s,
                        wall_s=wall_s, mode_steps=mode_steps, chunks=len(tasks),
                        backend=backend.describe())


def _refuse_dropping_rows(store: TableStore, done: dict[str, dict[str, Any]], rows: Sequence[SweepRow]) -> None:
    """StoreError when the store holds rows outside this grid: the new table would silently drop them."""
    wanted = {r.row_id for r in rows}
    extra = sum(1 for row_id in done if row_id not in wanted)
    if extra:
        raise StoreError(f'{store.out}: holds {extra} row(s) of the same scenario that are not in this grid; '
                         'the new table would drop them: include their speeds, classes, seeds and vehicles, '
                         'choose another --out, or pass --fresh to replace the table')


def _progress_bar(total: int, initial: int, enabled: bool):
    """A tqdm bar on stderr for sweeps of more than one row (None when disabled)."""
    if not enabled or total <= 1:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit='crossing', desc='sweep', dynamic_ncols=True,
                mininterval=0.5)
