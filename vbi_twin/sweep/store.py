"""Resumable sweep table: atomic part files keyed by row id, consolidated into CSV or Parquet.

Layout for ``--out results.parquet``::

    results.parquet.parts/manifest.json      sweep fingerprint (scenario + overrides)
    results.parquet.parts/chunk-000012.json  rows of one finished chunk (written to a temp file, then
                                             os.replace: a part is either complete or absent)
    results.parquet                          the consolidated table (atomic replace), written at the end

An interrupted sweep leaves complete parts only; on restart the rows whose ids are already in a part
(or in an existing consolidated table of the same fingerprint) are skipped, so no row is lost or
duplicated. Floats survive the JSON parts bit for bit (``repr`` round-trip).
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

TABLE_SUFFIXES = ('.csv', '.parquet')

# Column name -> (type, description). The documented table schema (docs/sweeps.md repeats it).
COLUMNS: dict[str, tuple[type, str]] = {
    'row_id': (str, 'deterministic row key: sha256 of scenario fingerprint, speed, class, seed, vehicle'),
    'index': (int, 'position of the row in grid order (vehicle, road class, seed, speed)'),
    'scenario': (str, 'scenario name'),
    'vehicle': (str, 'vehicle variant name ("" = the scenario\'s vehicles)'),
    'road_class': (str, 'ISO 8608 class A-H, "smooth", or "" = the scenario\'s road'),
    'seed': (int, 'replicate seed as given by --seeds'),
    'profile_seed': (int, 'seed handed to the roughness generator, derived from (road_class, seed)'),
    'speed_mps': (float, 'vehicle speed, m/s'),
    'daf': (float, 'dynamic amplification factor at midspan (Eq. 12)'),
    'max_dynamic_m': (float, 'largest |w| at midspan during the crossing, m'),
    'max_static_m': (float, 'largest |w| at midspan under the same loads moved quasi-statically, m'),
    'n_modes': (int, 'number of bridge modes in the crossing'),
    'n_steps': (int, 'number of time steps of the crossing'),
    'dt_s': (float, 'time step, s'),
    'max_iterations': (int, 'largest number of coupling iterations in one step'),
}


class StoreError(RuntimeError):
    """The output table or its parts directory cannot be used (names the path)."""


def parts_dir_for(out: Path) -> Path:
    return out.with_name(out.name + '.parts')


def publish(tmp: str | Path, path: Path) -> None:
    """Give the temp file the usual permissions (0666 less the umask; mkstemp makes it 0600), then
    rename it over ``path`` atomically."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, path)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        publish(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=True, separators=(',', ':'))


class TableStore:
    """Completed rows of one sweep on disk, appended chunk by chunk, atomically."""

    def __init__(self, out: Path, fingerprint: str) -> None:
        out = Path(out)
        if out.suffix.lower() not in TABLE_SUFFIXES:
            raise StoreError(f'--out {out}: the table must end in .csv or .parquet')
        self.out = out
        self.fingerprint = fingerprint
        self.parts = parts_dir_for(out)

    # -- reading -----------------------------------------------------------------------------------
    def load(self) -> dict[str, dict[str, Any]]:
        """Rows already completed, by row id (from the parts, else from a finished table)."""
        rows: dict[str, dict[str, Any]] = {}
        manifest = self.parts / 'manifest.json'
        if self.parts.is_dir() and manifest.is_file():
            meta = json.loads(manifest.read_text())
            if meta.get('fingerprint') != self.fingerprint:
                raise StoreError(
                    f'{self.parts}: holds a partial sweep of a different scenario or overrides; '
                    'remove it (or pass --fresh) to start over')
            for part in sorted(self.parts.glob('chunk-*.json')):
                for row in json.loads(part.read_text())['rows']:
                    rows[row['row_id']] = row
        elif self.out.is_file():
            sidecar = self.out.with_name(self.out.name + '.meta.json')
            if sidecar.is_file() and json.loads(sidecar.read_text()).get('fingerprint') == self.fingerprint:
                for row in read_table(self.out):
                    rows[row['row_id']] = row
        return rows

    # -- writing -----------------------------------------------------------------------------------
    def start(self) -> None:
        """Create the parts directory and its manifest (idempotent)."""
        self.parts.mkdir(parents=True, exist_ok=True)
        manifest = self.parts / 'manifest.json'
        if not manifest.is_file():
            atomic_write_bytes(manifest, _json_dumps({'fingerprint': self.fingerprint}).encode())

    def append(self, chunk_index: int, rows: Sequence[dict[str, Any]]) -> None:
        """Persist the rows of one finished chunk as one atomic part file."""
        path = self.parts / f'chunk-{chunk_index:06d}.json'
        atomic_write_bytes(path, _json_dumps({'rows': list(rows)}).encode())

    def finalize(self, rows: Sequence[dict[str, Any]]) -> None:
        """Write the consolidated table and its metadata, then drop the parts."""
        write_table(self.out, rows)
        sidecar = self.out.with_name(self.out.name + '.meta.json')
        atomic_write_bytes(sidecar, _json_dumps({'fingerprint': self.fingerprint,
                                                 'columns': list(COLUMNS)}).encode())
        if self.parts.is_dir():
            for part in self.parts.iterdir():
                part.unlink()
            self.parts.rmdir()

    def discard(self) -> None:
        """Remove earlier results of this output (``--fresh``)."""
        if self.parts.is_dir():
            for part in self.parts.iterdir():
                part.unlink()
            self.parts.rmdir()
        for path in (self.out, self.out.with_name(self.out.name + '.meta.json')):
            path.unlink(missing_ok=True)


# -- table files -----------------------------------------------------------------------------------
def _cell(value: Any) -> str:
    if value is None:
        return ''
    if isinstance(value, float):
        return repr(value)  # shortest repr round-trips exactly
    return str(value)


def write_table(path: Path, rows: Iterable[dict[str, Any]]) -> None:
    """Write ``rows`` (dicts with the COLUMNS keys) to CSV or Parquet, atomically."""
    path = Path(path)
    rows = list(rows)
    names = list(COLUMNS)
    if path.suffix.lower() == '.csv':
        import io
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator='\n')
        writer.writerow(names)
        for row in rows:
            writer.writerow([_cell(row.get(name)) for name in names])
        atomic_write_bytes(path, buffer.getvalue().encode())
    elif path.suffix.lower() == '.parquet':
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise StoreError(f'--out {path}: Parquet needs pyarrow (pip install "vbi_twin[scale]"); '
                             'or write .csv') from exc
        arrow_types = {str: pa.string(), int: pa.int64(), float: pa.float64()}
        schema = pa.schema([(name, arrow_types[kind]) for name, (kind, _) in COLUMNS.items()])
        columns = {name: [row.get(name) for row in rows] for name in names}
        table = pa.table(columns, schema=schema)
        fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent or '.')
        os.close(fd)
        try:
            pq.write_table(table, tmp)
            publish(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    else:
        raise StoreError(f'--out {path}: the table must end in .csv or .parquet')


def read_table(path: Path) -> list[dict[str, Any]]:
    """Read a table written by :func:`write_table` back into row dicts with the documented types."""
    path = Path(path)
    if path.suffix.lower() == '.parquet':
        import pyarrow.parquet as pq
        return pq.read_table(path).to_pylist()
    rows = []
    with path.open(newline='') as handle:
        for raw in csv.DictReader(handle):
            row: dict[str, Any] = {}
            for name, (kind, _) in COLUMNS.items():
                text = raw.get(name, '')
                if kind is str:
                    row[name] = text
                elif text == '':
                    row[name] = math.nan if kind is float else None
                else:
                    row[name] = kind(text)
            rows.append(row)
    return rows
