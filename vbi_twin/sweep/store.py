"""Resumable sweep table: checksummed part files keyed by row id, consolidated into CSV or Parquet.

Layout for ``--out results.parquet``::

    results.parquet.lock                     lock file: one sweep at a time writes this table (flock)
    results.parquet.parts/manifest.json      sweep fingerprint (scenario + overrides + vehicle files)
    results.parquet.parts/chunk-000012.json  rows of one finished chunk and the sha256 of those rows
    results.parquet                          the consolidated table, written at the end
    results.parquet.meta.json                fingerprint, columns, row count and sha256 of the table

Every file is written through :mod:`vbi_twin.atomic` (complete or absent). On resume every part and a
finished table are checked against their checksums and the column schema before any row is trusted;
anything that does not check out stops the run with a :class:`StoreError` naming the file and the way
to recover, and nothing is deleted. The parts are removed only after the new table and its metadata are
in place. Floats survive the JSON parts and the CSV bit for bit (``repr`` round-trip).
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import json
import os
import shutil
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from vbi_twin.atomic import atomic_directory, atomic_write_bytes
from vbi_twin.bounded import read_bytes
from vbi_twin.errors import FieldError

TABLE_SUFFIXES = ('.csv', '.parquet')
STORE_FORMAT = 2   # 2: checksummed parts and table; 1 (no checksums) is refused on resume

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


Columns = dict[str, tuple[type, str]]   # column name -> (type, description)


class StoreError(FieldError):
    """The output table, its parts or its lock cannot be used; the message names the file and the way
    to recover (field ``--out``)."""

    def __init__(self, message: str) -> None:
        super().__init__('--out', message)


def parts_dir_for(out: Path) -> Path:
    return out.with_name(out.name + '.parts')


def _json_dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=True, separators=(',', ':'))


def rows_checksum(rows: Sequence[dict[str, Any]]) -> str:
    """sha256 (hex) of the rows' canonical JSON: any changed value, NaN included, changes it."""
    return hashlib.sha256(_json_dumps(list(rows)).encode()).hexdigest()


def check_row(row: Any, where: str, recover: str = '', columns: Columns | None = None) -> dict[str, Any]:
    """``row`` if it has exactly the columns keys with their types (a float column takes an int too,
    returned as float); else StoreError naming ``where`` (and ``recover``, the way out)."""
    columns = COLUMNS if columns is None else columns
    tail = f'; {recover}' if recover else ''
    if not isinstance(row, dict):
        raise StoreError(f'{where}: a row must be a mapping, got {type(row).__name__}{tail}')
    missing = [name for name in columns if name not in row]
    unknown = [name for name in row if name not in columns]
    if missing or unknown:
        raise StoreError(f'{where}: columns differ from the sweep table (missing {missing}, unknown {unknown})'
                         + tail)
    checked: dict[str, Any] = {}
    for name, (kind, _) in columns.items():
        value = row[name]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not kind:
            raise StoreError(f'{where}: column {name!r} must be {kind.__name__}, got {value!r}{tail}')
        checked[name] = value
    return checked


# -------------------------------------------------------------------------------------------------
class TableStore:
    """Completed rows of one sweep on disk, appended chunk by chunk, checked on every resume."""

    def __init__(self, out: Path, fingerprint: str, columns: Columns | None = None) -> None:
        out = Path(out)
        self.columns = COLUMNS if columns is None else columns
        if out.suffix.lower() not in TABLE_SUFFIXES:
            raise StoreError(f'{out}: the table must end in .csv or .parquet')
        self.out = out
        self.fingerprint = fingerprint
        self.parts = parts_dir_for(out)
        self.manifest_path = self.parts / 'manifest.json'
        self.meta_path = out.with_name(out.name + '.meta.json')
        self.lock_path = out.with_name(out.name + '.lock')
        self.replaces_table = False   # True when the parts are a --fresh run that will replace the table

    # -- lock --------------------------------------------------------------------------------------
    @contextmanager
    def locked(self) -> Iterator[None]:
        """Hold an exclusive lock on the table for the whole run; a second sweep on the same ``--out``
        is refused at once (StoreError). The lock file stays: removing it would race a waiting run."""
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise StoreError(f'{self.lock_path}: cannot create the lock file ({exc.strerror}); '
                             'choose a writable --out') from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise StoreError(f'{self.out}: another sweep is writing this table now (lock {self.lock_path} '
                                 'is held); wait for it to finish, or choose another --out') from None
            yield
        finally:
            os.close(fd)

    # -- reading -----------------------------------------------------------------------------------
    def load(self, fresh: bool = False) -> dict[str, dict[str, Any]]:
        """Rows already completed, by row id: from a finished table of this sweep and from the parts,
        each checked first. ``fresh`` drops the parts and ignores the table (replaced at the end)."""
        if fresh:
            if self.parts.exists():
                shutil.rmtree(self.parts)
            self.replaces_table = True
            return {}
        manifest = self._read_manifest()
        self.replaces_table = bool(manifest and manifest.get('replaces_table'))
        rows: dict[str, dict[str, Any]] = {}
        if self.out.exists() and not self.replaces_table:
            rows.update((row['row_id'], row) for row in self._read_finished_table(manifest))
        if manifest is not None:
            for part in sorted(self.parts.glob('chunk-*.json')):
                rows.update((row['row_id'], row) for row in self._read_part(part))
        return rows

    def _read_json(self, path: Path, recover: str) -> Any:
        try:
            return json.loads(read_bytes(path, '--out', 'sweep_part').decode('utf-8'))
        except FieldError as exc:
            raise StoreError(f'{exc.message}; {recover}') from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise StoreError(f'{path}: unreadable ({type(exc).__name__}); {recover}') from None

    def _read_manifest(self) -> dict[str, Any] | None:
        if not self.parts.exists():
            return None
        recover = f'remove {self.parts} (its rows are recomputed) or pass --fresh'
        if not self.manifest_path.is_file():
            raise StoreError(f'{self.parts}: no manifest.json, so its parts cannot be matched to a sweep; {recover}')
        meta = self._read_json(self.manifest_path, recover)
        if not isinstance(meta, dict) or meta.get('format') != STORE_FORMAT:
            raise StoreError(f'{self.manifest_path}: not a sweep manifest of format {STORE_FORMAT}; {recover}')
        if meta.get('fingerprint') != self.fingerprint:
            raise StoreError(f'{self.parts}: holds a partial sweep of a different scenario, overrides or vehicle '
                             f'files; remove it (or pass --fresh) to start over, or choose another --out')
        return meta

    def _read_part(self, path: Path) -> list[dict[str, Any]]:
        recover = f'remove {path.name} from {self.parts} to recompute its rows (the other parts are kept)'
        data = self._read_json(path, recover)
        if not isinstance(data, dict) or not isinstance(data.get('rows'), list) or 'sha256' not in data:
            raise StoreError(f'{path}: not a sweep part with a checksum; {recover}')
        if data.get('fingerprint') != self.fingerprint:
            raise StoreError(f'{path}: belongs to another sweep (fingerprint differs); {recover}')
        if rows_checksum(data['rows']) != data['sha256']:
            raise StoreError(f'{path}: changed since it was written (sha256 differs); {recover}')
        return [check_row(row, f'{path} row {i}', recover, self.columns) for i, row in enumerate(data['rows'])]

    def _read_finished_table(self, manifest: dict[str, Any] | None) -> list[dict[str, Any]]:
        """The rows of a finished table of this sweep, checked against its metadata (or against the
        checksum the manifest recorded just before the table was written)."""
        recover = 'restore it, or move it away (or pass --fresh) to recompute'
        try:
            data = read_bytes(self.out, '--out', 'sweep_table')
        except FieldError as exc:
            raise StoreError(f'{exc.message}; {recover}') from None
        digest = hashlib.sha256(data).hexdigest()
        if manifest is None or manifest.get('table_sha256') != digest:
            if not self.meta_path.is_file():
                raise StoreError(f'{self.out}: exists but has no {self.meta_path.name}, so it is not known to be '
                                 'a table of this sweep; choose another --out, or pass --fresh to replace it')
            meta = self._read_json(self.meta_path, f'restore it, or choose another --out (or --fresh to replace '
                                                   f'{self.out.name})')
            if not isinstance(meta, dict) or meta.get('fingerprint') != self.fingerprint:
                raise StoreError(f'{self.out}: holds a finished sweep of a different scenario, overrides or '
                                 'vehicle files; choose another --out, or pass --fresh to replace it')
            if meta.get('sha256') != digest:
                raise StoreError(f'{self.out}: changed since the sweep wrote it (sha256 differs from '
                                 f'{self.meta_path.name}); {recover}')
        return decode_table(self.out, data, self.columns)

    # -- writing -----------------------------------------------------------------------------------
    def start(self) -> None:
        """Create the parts folder with its manifest, atomically (nothing to do if it exists)."""
        if self.parts.exists():
            return
        manifest = {'format': STORE_FORMAT, 'fingerprint': self.fingerprint, 'columns': list(self.columns),
                    'replaces_table': self.replaces_table}
        with atomic_directory(self.parts) as tmp:
            atomic_write_bytes(tmp / 'manifest.json', _json_dumps(manifest).encode())

    def append(self, chunk_index: int, rows: Sequence[dict[str, Any]]) -> None:
        """Persist the rows of one finished chunk as one atomic, checksummed part file."""
        path = self.parts / f'chunk-{chunk_index:06d}.json'
        rows = [check_row(row, f'chunk {chunk_index} row {i}', columns=self.columns) for i, row in enumerate(rows)]
        part = {'format': STORE_FORMAT, 'fingerprint': self.fingerprint, 'chunk': int(chunk_index),
                'sha256': rows_checksum(rows), 'rows': rows}
        atomic_write_bytes(path, _json_dumps(part).encode())

    def finalize(self, rows: Sequence[dict[str, Any]]) -> None:
        """Write the table and its metadata, then drop the parts. The manifest records the table's
        checksum first, so a run killed between the two writes still resumes."""
        rows = [check_row(row, f'row {i}', columns=self.columns) for i, row in enumerate(rows)]
        data = encode_table(self.out, rows, self.columns)
        digest = hashlib.sha256(data).hexdigest()
        if self.parts.exists():
            manifest = self._read_manifest() or {}
            atomic_write_bytes(self.manifest_path, _json_dumps(dict(manifest, table_sha256=digest)).encode())
        atomic_write_bytes(self.out, data)
        meta = {'format': STORE_FORMAT, 'fingerprint': self.fingerprint, 'columns': list(self.columns),
                'n_rows': len(rows), 'sha256': digest}
        atomic_write_bytes(self.meta_path, _json_dumps(meta).encode())
        if self.parts.exists():
            shutil.rmtree(self.parts)


# -- table files -----------------------------------------------------------------------------------
def _cell(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)  # shortest repr round-trips exactly
    return str(value)


def encode_table(path: Path, rows: Iterable[dict[str, Any]], columns: Columns | None = None) -> bytes:
    """The bytes of a CSV or Parquet table (by ``path``'s suffix) of ``rows`` (dicts with the columns keys)."""
    columns = COLUMNS if columns is None else columns
    path = Path(path)
    rows = list(rows)
    names = list(columns)
    suffix = path.suffix.lower()
    if suffix == '.csv':
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator='\n')
        writer.writerow(names)
        for row in rows:
            writer.writerow([_cell(row[name]) for name in names])
        return buffer.getvalue().encode()
    if suffix == '.parquet':
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise StoreError(f'{path}: Parquet needs pyarrow (pip install "vbi_twin[scale]"); or write .csv') from exc
        arrow_types = {str: pa.string(), int: pa.int64(), float: pa.float64()}
        schema = pa.schema([(name, arrow_types[kind]) for name, (kind, _) in columns.items()])
        table = pa.table({name: [row[name] for row in rows] for name in names}, schema=schema)
        sink = io.BytesIO()
        pq.write_table(table, sink)
        return sink.getvalue()
    raise StoreError(f'{path}: the table must end in .csv or .parquet')


def write_table(path: Path, rows: Iterable[dict[str, Any]], columns: Columns | None = None) -> None:
    """Write ``rows`` to CSV or Parquet atomically (every row checked against columns first)."""
    checked = [check_row(row, f'row {i}', columns=columns) for i, row in enumerate(rows)]
    atomic_write_bytes(Path(path), encode_table(path, checked, columns))


def decode_table(path: Path, data: bytes, columns: Columns | None = None) -> list[dict[str, Any]]:
    """Rows of a table's bytes, with the documented types; StoreError naming the file, line and column
    for anything else (wrong header, unparsable cell, bad encoding)."""
    columns = COLUMNS if columns is None else columns
    path = Path(path)
    recover = 'restore it, or move it away (or pass --fresh) to recompute'
    if path.suffix.lower() == '.parquet':
        import pyarrow as pa
        import pyarrow.parquet as pq
        try:
            raw_rows = pq.read_table(pa.BufferReader(data)).to_pylist()
        except (pa.ArrowException, OSError) as exc:
            raise StoreError(f'{path}: not a readable Parquet table ({type(exc).__name__}); {recover}') from None
        return [check_row(row, f'{path} row {i}', recover, columns) for i, row in enumerate(raw_rows)]
    try:
        text = data.decode('utf-8')
    except UnicodeDecodeError as exc:
        raise StoreError(f'{path}: not UTF-8 text (byte {exc.start}); {recover}') from None
    reader = csv.reader(io.StringIO(text, newline=''))
    header = next(reader, [])
    if header != list(columns):
        missing = [name for name in columns if name not in header]
        unknown = [name for name in header if name not in columns]
        raise StoreError(f'{path}: header differs from the sweep table (missing {missing}, unknown {unknown}); '
                         f'{recover}')
    rows = []
    for line, cells in enumerate(reader, start=2):
        if len(cells) != len(columns):
            raise StoreError(f'{path} line {line}: {len(cells)} cells, expected {len(columns)}; {recover}')
        row: dict[str, Any] = {}
        for (name, (kind, _)), text_value in zip(columns.items(), cells, strict=True):
            try:
                row[name] = kind(text_value)
            except ValueError:
                raise StoreError(f'{path} line {line}: column {name!r} = {text_value!r} is not a {kind.__name__}; '
                                 f'{recover}') from None
        rows.append(row)
    return rows


def read_table(path: Path, columns: Columns | None = None) -> list[dict[str, Any]]:
    """Read a table written by :func:`write_table` back into row dicts with the documented types."""
    path = Path(path)
    try:
        data = read_bytes(path, '--out', 'sweep_table')
    except FieldError as exc:
        raise StoreError(exc.message) from None
    return decode_table(path, data, columns)

