"""An archive of records reduced to one row each on the sweep backends, resumable as sweeps are.

One task per bag (:class:`vbi_twin.analysis.tracking.TrackTask`, the worker reloads the scenario once per
process); in this process (serial), local processes, a Dask ``LocalCluster`` (``scheduler='local'``) or a
distributed scheduler at an address. With ``out`` (``.csv``/``.parquet``) every finished bag is persisted
at once as a checksummed part (:class:`vbi_twin.sweep.store.TableStore`, the archive's own columns), so a
run that is killed resumes with the bags it had not finished; the table is written at the end. Rows do
not depend on the backend (each bag is the same pure computation).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vbi_twin.analysis.tracking import TrackTask, columns, record_row, row_id

from .backends import Backend, run_tasks
from .store import TableStore


@dataclass
class ArchiveOutcome:
    """Rows (archive columns, the order of the tasks), bags skipped with their error, what this run did."""

    rows: list[dict[str, Any]]
    skipped: list[dict[str, str]] = field(default_factory=list)
    computed: int = 0
    resumed: int = 0
    wall_s: float = 0.0
    backend: str = ''


def archive_task(task: TrackTask) -> tuple[int, dict[str, Any] | None, str]:
    """(index, row or None, error): a bag that cannot be reduced (bad input) is reported, not fatal."""
    from vbi_twin.bags.errors import BagError
    from vbi_twin.errors import FieldError
    try:
        return task.index, record_row(task), ''
    except (FieldError, BagError, ValueError) as exc:
        return task.index, None, str(exc)


def archive_fingerprint(tasks: Sequence[TrackTask]) -> str:
    """sha256 of the scenario file and every setting but the bag (16 hex digits): a resume must match it."""
    digest = hashlib.sha256()
    if tasks:
        digest.update(Path(tasks[0].scenario).read_bytes())
        settings = {k: v for k, v in asdict(tasks[0]).items() if k not in ('index', 'bag')}
        digest.update(json.dumps(settings, sort_keys=True, default=list).encode())
    return digest.hexdigest()[:16]


def run_archive(tasks: Sequence[TrackTask], backend: Backend, out: str | Path | None = None, fresh: bool = False,
                progress: Callable[[int, int], None] | None = None) -> ArchiveOutcome:
    """Reduce every bag of ``tasks`` to its row on ``backend``; resumable through ``out`` (module docstring)."""
    t0 = time.perf_counter()
    n_modes = tasks[0].n_modes if tasks else 3
    store = TableStore(Path(out), archive_fingerprint(tasks), columns(n_modes)) if out is not None else None
    outcome = ArchiveOutcome([], backend=backend.describe())
    with store.locked() if store is not None else nullcontext():
        done = store.load(fresh) if store is not None else {}
        todo = [t for t in tasks if row_id(t.bag) not in done]
        outcome.resumed = len(tasks) - len(todo)
        if store is not None and todo:
            store.start()
        rows = dict(done)
        for count, (_, (index, row, error)) in enumerate(run_tasks(archive_task, todo, backend), start=1):
            if row is None:
                outcome.skipped.append({'path': tasks[index].bag, 'error': error})
            else:
                rows[row['row_id']] = row
                if store is not None:
                    store.append(index, [row])
                outcome.computed += 1
            if progress is not None:
                progress(count + outcome.resumed, len(tasks))
        ordered = [rows[row_id(t.bag)] for t in tasks if row_id(t.bag) in rows]
        for i, row in enumerate(ordered):
            row['index'] = i
        if store is not None and not outcome.skipped:
            store.finalize(ordered)
    outcome.rows = ordered
    outcome.wall_s = time.perf_counter() - t0
    return outcome
