"""The salvage parser: a record-by-record scan of a storage file whose summary or index cannot be trusted
(killed recorder, truncation, overwritten bytes), for mcap and sqlite3.

:func:`scan_storage` yields typed records in file order — :class:`ChannelRecord`, :class:`MessageRecord`
— and ends with one :class:`DamageRecord` at the first damaged record (naming its byte offset) when the
file is damaged. :func:`verify_storage` checks every record of a file without delivering any.
"""

from __future__ import annotations

import shutil
import sqlite3
import struct
import tempfile
from binascii import crc32
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

__all__ = [
    'ChannelRecord', 'DamageRecord', 'MessageRecord', 'ScanRecord', 'StorageCheck', 'check_storage', 'scan_storage',
    'verify_storage',
]


class ChannelRecord(NamedTuple):
    """A channel (topic) definition: id within the file, absolute topic name, message type."""

    channel_id: int
    topic: str
    msgtype: str


class MessageRecord(NamedTuple):
    """One message: its channel id, log time (ns), CDR payload and byte offset in the file (-1: unknown)."""

    channel_id: int
    log_time_ns: int
    data: bytes
    offset: int = -1


class DamageRecord(NamedTuple):
    """The end of the readable part: what is wrong, and where (byte offset)."""

    reason: str


ScanRecord = ChannelRecord | MessageRecord | DamageRecord

_MCAP_MAGIC = b'\x89MCAP0\r\n'
_MCAP_OPCODES = range(0x01, 0x10)     # Header … DataEnd; private opcodes (≥ 0x80) are not written by rosbags
_CHUNK_OPCODES = (0x03, 0x04, 0x05)   # a chunk holds only schemas, channels and messages
_MAX_RECORD = 1 << 40


class _InvalidRecordError(Exception):
    """A record that cannot be what it claims (opcode, length, channel, time or payload)."""


def _str_at(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from('<I', buf, pos)
    if pos + 4 + n > len(buf):
        raise _InvalidRecordError(f'string of {n} bytes runs past the record')
    return buf[pos + 4:pos + 4 + n].decode(), pos + 4 + n


def _decompress(data: bytes, compression: str, size: int) -> tuple[bytes, str | None]:
    """(decompressed bytes, error or None); on an error, the part that could be decompressed."""
    if compression == '':
        return data, None
    if compression == 'zstd':
        from rosbags.rosbag2.storage_mcap import zstd  # the zstd module rosbags itself uses
        try:
            return bytes(zstd.decompress(data)), None
        except Exception as err:  # noqa: BLE001 - any zstd failure: damaged compressed data
            try:
                return bytes(zstd.ZstdDecompressor().decompressobj().decompress(data)), f'zstd data corrupted ({err})'
            except Exception:  # noqa: BLE001 - nothing recoverable
                return b'', f'zstd data corrupted ({err})'
    if compression == 'lz4':
        import lz4.frame
        try:
            return bytes(lz4.frame.decompress(data)), None
        except Exception as err:  # noqa: BLE001
            return b'', f'lz4 data corrupted ({err})'
    return b'', f'unsupported chunk compression {compression!r}'


@dataclass
class _ChunkScan:
    messages: list[MessageRecord] = field(default_factory=list)
    error: str | None = None


def _scan_chunk_records(body: bytes, base: int, start_ns: int, end_ns: int, channels: dict[int, tuple[str, str]],
                        schemas: dict[int, str], cut_short: bool, out: list[ChannelRecord]) -> _ChunkScan:
    """Parse the records of one chunk one by one; stop at the first invalid one.

    ``base`` maps a position in ``body`` to a file offset (exact for uncompressed chunks). Channel and
    schema records are appended to ``out`` as they are found. A message record right before an invalid
    record is dropped too: a contiguous damage that reaches a record header starts inside the record
    before it (or exactly at the header), so that record's payload cannot be trusted.
    """
    scan = _ChunkScan()
    pos = 0
    n = len(body)
    while pos < n:
        at = base + pos
        try:
            if n - pos < 9:
                raise _InvalidRecordError('record header cut short')
            op = body[pos]
            (length,) = struct.unpack_from('<Q', body, pos + 1)
            if op not in _CHUNK_OPCODES:
                raise _InvalidRecordError(f'opcode 0x{op:02x} cannot appear inside a chunk')
            if pos + 9 + length > n:
                if cut_short:
                    scan.error = f'record at byte offset {at} cut short at the end of the file'
                    return scan
                raise _InvalidRecordError(f'length {length} runs past the end of its chunk')
            rec = body[pos + 9:pos + 9 + length]
            if op == 0x03:
                (sid,) = struct.unpack_from('<H', rec, 0)
                schemas[sid] = _str_at(rec, 2)[0]
            elif op == 0x04:
                cid, sid = struct.unpack_from('<HH', rec, 0)
                topic, _ = _str_at(rec, 4)
                channels[cid] = (topic, schemas.get(sid, ''))
                out.append(ChannelRecord(cid, topic, schemas.get(sid, '')))
            else:
                if length < 22:
                    raise _InvalidRecordError(f'message record of {length} bytes (at least 22)')
                cid, _, log_time, _ = struct.unpack_from('<HIQQ', rec, 0)
                if cid not in channels:
                    raise _InvalidRecordError(f'message on unknown channel {cid}')
                if not start_ns <= log_time <= end_ns:
                    raise _InvalidRecordError(f'message log time {log_time} ns outside its chunk '
                                              f'[{start_ns}, {end_ns}] ns')
                data = rec[22:]
                if len(data) >= 4 and not (data[0] == 0 and data[1] in (0, 1) and data[2] == data[3] == 0):
                    raise _InvalidRecordError('message payload does not start with a CDR encapsulation header')
                scan.messages.append(MessageRecord(cid, log_time, data, at))
        except (_InvalidRecordError, struct.error, UnicodeDecodeError) as err:
            reason = str(err) if isinstance(err, _InvalidRecordError) else f'unreadable fields ({err})'
            dropped = ''
            if scan.messages:
                prev = scan.messages.pop()
                dropped = f'; the message record before it (byte offset {prev.offset}) is dropped too'
            scan.error = f'record at byte offset {at} is invalid (corrupted): {reason}{dropped}'
            return scan
        pos += 9 + length
    return scan


def _scan_mcap(mcap: Path) -> Iterator[ScanRecord]:
    """Channel and message records in file order, each record checked (and each chunk's CRC when the
    writer stored one).

    Ends with a DamageRecord at the first damaged record, naming its byte offset; the valid records
    before it (also those of a chunk cut short, uncompressed or zstd) are delivered.
    """
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with mcap.open('rb') as bio:
        if bio.read(8) != _MCAP_MAGIC:
            yield DamageRecord('not an MCAP file (bad magic at byte offset 0)')
            return
        size = mcap.stat().st_size
        while True:
            at = bio.tell()
            head = bio.read(9)
            if not head:
                yield DamageRecord(f'file ends at byte offset {at} without an MCAP footer')
                return
            if len(head) < 9:
                yield DamageRecord(f'record at byte offset {at} cut short at the end of the file')
                return
            op = head[0]
            (length,) = struct.unpack_from('<Q', head, 1)
            if op not in _MCAP_OPCODES or length > _MAX_RECORD:
                yield DamageRecord(f'record at byte offset {at} is invalid (corrupted): opcode 0x{op:02x}, '
                                   f'length {length}')
                return
            rec = bio.read(min(length, max(0, size - at - 9)))
            complete = len(rec) == length
            if op == 0x02 and complete:       # footer
                return
            if op == 0x06:
                out: list[ChannelRecord] = []
                try:
                    if len(rec) < 32:
                        raise _InvalidRecordError('chunk header too short' if complete else 'chunk header cut short')
                    start_ns, end_ns, usize, crc = struct.unpack_from('<QQQI', rec, 0)
                    comp, pos = _str_at(rec, 28)
                    (csize,) = struct.unpack_from('<Q', rec, pos)
                    if start_ns > end_ns or (complete and pos + 8 + csize != length):
                        raise _InvalidRecordError(f'inconsistent chunk header (times {start_ns}..{end_ns}, '
                                       f'{csize} bytes of records in a {length}-byte record)')
                except (_InvalidRecordError, struct.error, UnicodeDecodeError) as err:
                    if not complete:
                        yield DamageRecord(f'chunk at byte offset {at} cut short at the end of the file')
                    else:
                        yield DamageRecord(f'chunk record at byte offset {at} is invalid (corrupted): {err}')
                    return
                body, problem = _decompress(rec[pos + 8:pos + 8 + csize], comp, usize)
                base = at + 9 + pos + 8 if comp == '' else 0
                scan = _scan_chunk_records(body, base, start_ns, end_ns, channels, schemas,
                                           not complete or problem is not None, out)
                where = '' if comp == '' else f' (in the {comp}-compressed chunk at byte offset {at})'
                crc_bad = complete and problem is None and crc != 0 and crc32(body) != crc
                yield from out
                if crc_bad and scan.error is None:
                    yield DamageRecord(f'chunk at byte offset {at} fails its CRC check: corrupted; damage not '
                                       'localised, none of its messages is used')
                    return
                yield from scan.messages
                if scan.error is not None:
                    yield DamageRecord(scan.error.replace(' is invalid', f'{where} is invalid') + (
                        f'; {problem}' if problem else ''))
                    return
                if problem is not None or not complete:
                    yield DamageRecord(f'chunk at byte offset {at} cut short at the end of the file' if not complete
                                       else f'chunk at byte offset {at}: {problem}')
                    return
                continue
            if not complete:
                yield DamageRecord(f'record (opcode 0x{op:02x}) at byte offset {at} cut short at the end of the file')
                return
            out = []
            scan = _scan_chunk_records(bytes(head) + rec, at, 0, 2**64 - 1, channels, schemas, False, out) \
                if op in _CHUNK_OPCODES else _ChunkScan()
            yield from out
            yield from scan.messages
            if scan.error is not None:
                yield DamageRecord(scan.error)
                return


def scan_storage(storage_file: Path) -> Iterator[ScanRecord]:
    """Channel and message records of an mcap or sqlite3 storage file in file order, ending with a
    DamageRecord at the first damaged record (none when the file is intact)."""
    return _scan_mcap(storage_file) if storage_file.suffix == '.mcap' else _scan_sqlite(storage_file)


def _scan_sqlite(db3: Path) -> Iterator[ScanRecord]:
    """Sequential scan of a damaged sqlite3 storage, same records as ``_scan_mcap``.

    A truncated file keeps a page count in its header larger than the file, which makes SQLite refuse
    it whole; a temporary copy cut to whole pages with the count fixed is read row by row (insertion
    order) until the first damaged page.
    """
    with tempfile.TemporaryDirectory(prefix='vbi-twin-salvage-') as tmp:
        copy = Path(tmp) / db3.name
        shutil.copyfile(db3, copy)
        try:
            with copy.open('r+b') as f:
                header = f.read(100)
                if len(header) < 100 or not header.startswith(b'SQLite format 3\x00'):
                    yield DamageRecord('not an SQLite database (bad header)')
                    return
                (page_size,) = struct.unpack('>H', header[16:18])
                page_size = 65536 if page_size == 1 else page_size
                pages = copy.stat().st_size // page_size
                f.truncate(pages * page_size)
                f.seek(28)
                f.write(struct.pack('>I', pages))
            conn = sqlite3.connect(f'file:{copy}?mode=ro', uri=True)
        except (OSError, sqlite3.Error) as err:
            yield DamageRecord(str(err))
            return
        try:
            for tid, name, msgtype in conn.execute('SELECT id, name, type FROM topics ORDER BY id'):
                yield ChannelRecord(int(tid), str(name), str(msgtype))
            for tid, stamp, data in conn.execute('SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
                yield MessageRecord(int(tid), int(stamp), bytes(data))
        except sqlite3.Error as err:
            yield DamageRecord(str(err))
        finally:
            conn.close()

class StorageCheck(NamedTuple):
    """Every record of a storage file checked: the first problem (None: intact) and the messages per
    topic that could be read."""

    problem: str | None
    counts: dict[str, int]


_CHECKED: dict[tuple[str, int, int], StorageCheck] = {}


def check_storage(storage_file: Path) -> StorageCheck:
    """Check every record of a storage file and count its messages per topic (cached per path, size, mtime).

    mcap: every record is parsed (inside chunks too) and checked: opcode, length, channel, log time
    within its chunk, CDR header of the payload, and the chunk CRC when the writer stored one (rosbags
    stores 0, "not computed"). A damage confined to message payloads of a chunk without CRC cannot be
    seen. sqlite3: ``PRAGMA quick_check``, then every message row read the way the readers read them (the
    time-ordered query of ``batchread``, payloads included), counted per topic: a database that quick_check
    passes but whose rows or index cannot be read is damaged here, not in the middle of a command.
    """
    st = storage_file.stat()
    key = (str(storage_file.resolve()), st.st_size, st.st_mtime_ns)
    if key in _CHECKED:
        return _CHECKED[key]
    problem: str | None = None
    counts: dict[str, int] = {}
    if storage_file.suffix == '.mcap':
        channels: dict[int, str] = {}
        for record in _scan_mcap(storage_file):
            if isinstance(record, ChannelRecord):
                channels[record.channel_id] = record.topic
                counts.setdefault(record.topic, 0)
            elif isinstance(record, MessageRecord):
                if record.channel_id in channels:
                    counts[channels[record.channel_id]] += 1
            else:
                problem = record.reason
    else:
        try:
            conn = sqlite3.connect(f'file:{storage_file}?mode=ro', uri=True)
            try:
                rows = [r[0] for r in conn.execute('PRAGMA quick_check')]
                if rows == ['ok']:
                    counts = _sqlite_read_all(conn)
            finally:
                conn.close()
            if rows != ['ok']:
                problem = f'sqlite3 quick_check: {"; ".join(str(r) for r in rows[:3])}'
        except sqlite3.Error as err:
            problem = f'sqlite3 database corrupted: {err}'
    if len(_CHECKED) > 64:
        _CHECKED.clear()
    _CHECKED[key] = StorageCheck(problem, counts)
    return _CHECKED[key]


def _sqlite_read_all(conn: sqlite3.Connection) -> dict[str, int]:
    """Messages per topic, every row and payload read through the readers' time-ordered query."""
    names = {int(tid): str(name) for tid, name in conn.execute('SELECT id, name FROM topics')}
    counts = dict.fromkeys(names.values(), 0)
    per_id = dict.fromkeys(names, 0)
    cursor = conn.execute('SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id')
    while rows := cursor.fetchmany(16384):
        for topic_id, _, _ in rows:
            per_id[int(topic_id)] = per_id.get(int(topic_id), 0) + 1
    for tid, n in per_id.items():
        if tid in names:
            counts[names[tid]] += n
    return counts


def verify_storage(storage_file: Path) -> str | None:
    """None if every record of a storage file is valid, else the first problem (with its byte offset);
    see :func:`check_storage`."""
    return check_storage(storage_file).problem
