"""rosbag2 reading and writing (sqlite3 and mcap) with ``rosbags``; no rclpy needed.

Topics (relative names; bags store them absolute, e.g. ``/bridge/imu/midspan``):

- ``bridge/imu/<sensor>``: ``sensor_msgs/msg/Imu``, REP 103/145, linear_acceleration.z = a_z + g (m/s²),
  covariance[0] = -1 for orientation and angular velocity (not provided);
- ``vehicle/position``: ``geometry_msgs/msg/PointStamped``, point.x = vehicle reference position along
  the deck (m);
- ``vehicle/imu``: ``sensor_msgs/msg/Imu`` of the vehicle body;
- ``synthetic``: ``std_msgs/msg/String``, present only in synthetic bags (their label).

Stamps are integer nanoseconds. Readers stream: memory is bounded by one storage chunk plus the
caller's block size. A truncated or corrupted storage file raises :class:`BagCorruptError` *after*
yielding every message that could be read (or, with ``salvage=True``, ends the stream with a warning).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import shutil
import struct
import tempfile
from binascii import crc32
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

LOG = logging.getLogger(__name__)

IMU_TYPE = 'sensor_msgs/msg/Imu'
POINT_STAMPED_TYPE = 'geometry_msgs/msg/PointStamped'
STRING_TYPE = 'std_msgs/msg/String'
BRIDGE_IMU_PREFIX = 'bridge/imu/'
VEHICLE_POSITION_TOPIC = 'vehicle/position'
VEHICLE_IMU_TOPIC = 'vehicle/imu'
SYNTHETIC_TOPIC = 'synthetic'
SYNTHETIC_KEY = 'vbi_twin.synthetic'
STORAGES = ('mcap', 'sqlite3')

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

_CDR_LE = b'\x00\x01\x00\x00'
_IMU_DOUBLES = 37          # orientation 4, cov 9, angular velocity 3, cov 9, linear acceleration 3, cov 9
_LIN_ACC = slice(25, 28)   # linear_acceleration x, y, z within the 37 doubles
_ANG_VEL = slice(13, 16)


class BagError(ValueError):
    """A bag that cannot be used as asked (missing, wrong topics, bad content)."""


class BagCorruptError(BagError):
    """A truncated or corrupted bag; ``messages_read`` messages were delivered before the damage."""

    def __init__(self, message: str, messages_read: int = 0, last_stamp_ns: int | None = None) -> None:
        super().__init__(message)
        self.messages_read = messages_read
        self.last_stamp_ns = last_stamp_ns


class RawMessage(NamedTuple):
    """One serialised message: topic (absolute), type, log time (ns), CDR bytes (publishable raw)."""

    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes


@dataclass(frozen=True)
class TopicInfo:
    """A topic's type and message count (count from the index; -1 when unknown)."""

    msgtype: str
    count: int


@dataclass(frozen=True)
class BagInfo:
    """What a bag holds. ``storage_files`` are read directly when ``metadata.yaml`` is missing."""

    path: Path
    storage: str
    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int
    message_count: int
    custom_data: dict[str, str] = field(default_factory=dict)
    synthetic: bool = False
    warnings: tuple[str, ...] = ()
    verified: bool = False          # every record was checked (bag_info(verify=True)) and none is damaged
    counts_from: str = 'summary'    # 'summary' (mcap summary / sqlite3 index) or 'scan' (damaged storage)

    @property
    def duration_s(self) -> float:
        """Time between the first and last message, s."""
        return max(0, self.end_ns - self.start_ns) * 1e-9


def normalise_msgtype(msgtype: str) -> str:
    """``sensor_msgs/Imu`` → ``sensor_msgs/msg/Imu``."""
    parts = msgtype.strip('/').split('/')
    if len(parts) == 2:
        return f'{parts[0]}/msg/{parts[1]}'
    return '/'.join(parts)


def absolute_topic(topic: str) -> str:
    """Relative ROS name → absolute (bags store absolute names)."""
    return topic if topic.startswith('/') else '/' + topic


def imu_topic(sensor: str) -> str:
    """Absolute bridge IMU topic of a sensor name."""
    return absolute_topic(BRIDGE_IMU_PREFIX + sensor)


def resolve_topic(wanted: str, available: Iterable[str]) -> str:
    """Find ``wanted`` (relative or absolute) among a bag's topics; a namespaced match counts.

    Raises BagError listing the bag's topics when it is absent or ambiguous.
    """
    names = sorted(available)
    target = absolute_topic(wanted)
    if target in names:
        return target
    suffix = target
    matches = [n for n in names if n.endswith(suffix)]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise BagError(f'topic {wanted!r} not in bag; the bag has: {", ".join(names) or "(no topics)"}')
    raise BagError(f'topic {wanted!r} is ambiguous in bag: {", ".join(matches)}')


def bridge_imu_sensors(topics: Iterable[str]) -> dict[str, str]:
    """Sensor name → absolute topic for every ``.../bridge/imu/<name>`` topic."""
    found: dict[str, str] = {}
    for name in sorted(topics):
        marker = '/' + BRIDGE_IMU_PREFIX
        if marker in name:
            sensor = name.rsplit(marker, 1)[1]
            if sensor and '/' not in sensor:
                found[sensor] = name
    return found


# ----------------------------------------------------------------------------------------------
# Opening bags (directory with metadata.yaml, a bare .mcap/.db3 file, or a directory whose
# metadata.yaml is missing, e.g. after a recorder crash)
# ----------------------------------------------------------------------------------------------

def _storage_files(path: Path) -> list[Path]:
    return sorted([*path.glob('*.mcap'), *path.glob('*.db3')])


def _reader_target(path: Path) -> tuple[Path, list[str]]:
    """The path to give rosbags' Reader and any warnings about how it was chosen."""
    if not path.exists():
        raise BagError(f'bag {str(path)!r} does not exist')
    if path.is_file():
        if path.suffix not in ('.mcap', '.db3'):
            raise BagError(f'bag file {str(path)!r}: storage must be .mcap or .db3')
        return path, []
    if (path / 'metadata.yaml').exists():
        return path, []
    files = _storage_files(path)
    if len(files) == 1:
        return files[0], [f'{path}: metadata.yaml missing, reading {files[0].name} directly']
    raise BagError(f'{str(path)!r} is not a rosbag2 directory: no metadata.yaml and '
                   f'{len(files)} storage files (.mcap/.db3)')


def _storage_file(path: Path) -> Path | None:
    """The single storage file of a bag (for sequential salvage reads), or None."""
    if path.is_file():
        return path if path.suffix in ('.mcap', '.db3') else None
    files = _storage_files(path)
    return files[0] if len(files) == 1 else None


def bag_info(path: str | os.PathLike[str], verify: bool = False) -> BagInfo:
    """Topics, counts, time span and labels of a bag.

    Without ``verify`` only the summary / index and metadata are read: the counts come from there, and a
    bag damaged inside its data section looks healthy. ``verify=True`` also checks every record
    (:func:`verify_storage`); damage found is reported in ``warnings`` and the counts then come from a
    scan of the readable part. A storage whose summary is unreadable is always scanned.
    """
    path = Path(path)
    target, warnings = _reader_target(path)
    storage_file = _storage_file(path)
    try:
        with Reader(target) as reader:
            topics = {c.topic: TopicInfo(c.msgtype, int(c.msgcount)) for c in reader.connections}
            metadata = getattr(reader.storage, 'metadata', None)
            custom = dict(getattr(metadata, 'custom', None) or {})
            storage = 'mcap' if _is_mcap(target) else 'sqlite3'
            info = BagInfo(path, storage, topics, int(reader.start_time) if reader.message_count else 0,
                           int(reader.end_time) if reader.message_count else 0, int(reader.message_count),
                           {str(k): str(v) for k, v in custom.items()}, False, tuple(warnings))
    except (ReaderError, OSError, ValueError, KeyError) as err:
        if storage_file is None:
            raise BagError(f'cannot open bag {str(path)!r}: {err}') from err
        warnings.append(f'{storage_file.name}: {err}; scanning the readable part')
        info = _salvage_info(path, storage_file, warnings)
        info = dataclasses.replace(info, counts_from='scan')
    else:
        if verify and storage_file is not None:
            problem = verify_storage(storage_file)
            if problem is None:
                info = dataclasses.replace(info, verified=True)
            else:
                warnings.append(f'{storage_file.name}: damaged: {problem}; the summary counts '
                                f'({info.message_count} messages) include unreadable messages')
                scanned = _salvage_info(path, storage_file, [])
                info = dataclasses.replace(scanned, custom_data=info.custom_data, warnings=tuple(warnings),
                                           counts_from='scan')
    synthetic = info.custom_data.get(SYNTHETIC_KEY, '').lower() == 'true' or any(
        t.rstrip('/').endswith('/' + SYNTHETIC_TOPIC) for t in info.topics)
    return dataclasses.replace(info, synthetic=synthetic)


def _is_mcap(target: Path) -> bool:
    if target.is_file():
        return target.suffix == '.mcap'
    return any(f.suffix == '.mcap' for f in _storage_files(target))


def iter_raw(path: str | os.PathLike[str], topics: Iterable[str] | None = None, *,
             start_ns: int | None = None, stop_ns: int | None = None,
             salvage: bool = False, damage: list[BagCorruptError] | None = None) -> Iterator[RawMessage]:
    """Stream a bag's messages in log-time order as (topic, msgtype, timestamp_ns, raw CDR bytes).

    ``topics`` (relative or absolute names) filters; unknown names raise BagError listing the bag's
    topics. ``data`` is ``bytes``, so ``rclpy`` ``Publisher.publish(data)`` re-publishes it raw.
    A damaged storage raises BagCorruptError after the readable messages, naming the byte offset of the
    first damaged record (``salvage=True``: warn, append the error to ``damage`` if given, and stop
    instead). An mcap file is checked record by record first (:func:`verify_storage`, once per file), so
    nothing from or after a damaged record is delivered.
    """
    path = Path(path)
    target, warnings = _reader_target(path)
    for w in warnings:
        LOG.warning(w)
    delivered: dict[str, int] = {}
    last: int | None = None
    storage_file = _storage_file(path)
    if storage_file is not None and storage_file.suffix == '.mcap':
        # rosbags reads a chunk whose payload bytes were overwritten without noticing (it stores no chunk
        # CRC): check every record first (once per file; cached), then read only up to the damage
        problem = verify_storage(storage_file)
        if problem is not None:
            yield from _salvage_messages(path, storage_file, topics, start_ns, stop_ns, salvage, problem, damage)
            return
    try:
        reader = Reader(target)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as err:
        if storage_file is None:
            raise BagError(f'cannot open bag {str(path)!r}: {err}') from err
        yield from _salvage_messages(path, storage_file, topics, start_ns, stop_ns, salvage, str(err), damage)
        return
    failure: BaseException | None = None
    try:
        available = {c.topic for c in reader.connections}
        if topics is None:
            conns = list(reader.connections)
        else:
            wanted = {resolve_topic(t, available) for t in topics}
            conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:
            return
        try:
            for conn, stamp, data in reader.messages(conns, start=start_ns, stop=stop_ns):
                delivered[conn.topic] = delivered.get(conn.topic, 0) + 1
                last = int(stamp)
                yield RawMessage(conn.topic, conn.msgtype, last, bytes(data))
        except Exception as err:  # noqa: BLE001 - any storage failure mid-stream means damage
            failure = err
    finally:
        with contextlib.suppress(Exception):  # closing a damaged storage must not hide the real error
            reader.close()
    if failure is None:
        return
    if storage_file is None:
        _corrupt(path, f'the storage reader failed ({type(failure).__name__}: {failure})',
                 sum(delivered.values()), last, salvage, damage)
        return
    # locate the damage: scan the file record by record, skip what was delivered, deliver the rest up to it
    yield from _salvage_messages(path, storage_file, topics, start_ns, stop_ns, salvage,
                                 f'the storage reader failed ({type(failure).__name__})', damage, skip=delivered)


def iter_replay(path: str | os.PathLike[str], topics: Iterable[str] | None = None, rate_factor: float = 1.0,
                salvage: bool = False) -> Iterator[tuple[float, RawMessage]]:
    """(wall-clock offset s, message) for replaying a bag with its recorded timing.

    The offset is (log time − first log time) / rate_factor: publish each message that long after the
    replay started (rate_factor 2 plays twice as fast); ``message.timestamp_ns`` is the bag time for
    ``/clock``. Raises ValueError unless 0 < rate_factor ≤ 1000.
    """
    if not (math.isfinite(rate_factor) and 0 < rate_factor <= 1000):
        raise ValueError(f'rate_factor: must be in (0, 1000], got {rate_factor}')
    first: int | None = None
    for msg in iter_raw(path, topics, salvage=salvage):
        if first is None:
            first = msg.timestamp_ns
        yield (msg.timestamp_ns - first) * 1e-9 / rate_factor, msg


def _corrupt(path: Path, err: BaseException | str, delivered: int, last: int | None, salvage: bool,
             damage: list[BagCorruptError] | None) -> None:
    where = f'after {delivered} messages' + (f' (last stamp {last} ns)' if last is not None else '')
    error = BagCorruptError(f'bag {str(path)!r} is truncated or corrupted {where}: {err}', delivered, last)
    if salvage:
        if damage is not None:           # the caller reports it
            LOG.info('%s; using the readable part', error)
            damage.append(error)
        else:
            LOG.warning('%s; using the readable part', error)
        return
    raise error


# ----------------------------------------------------------------------------------------------
# Sequential MCAP scan (for files without a valid footer/summary: killed recorder, truncation)
# ----------------------------------------------------------------------------------------------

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
    messages: list[tuple[int, int, bytes, int]] = field(default_factory=list)   # (channel, log ns, data, offset)
    error: str | None = None


def _scan_chunk_records(body: bytes, base: int, start_ns: int, end_ns: int, channels: dict[int, tuple[str, str]],
                        schemas: dict[int, str], cut_short: bool, out: list[tuple[str, Any]]) -> _ChunkScan:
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
                out.append(('channel', (cid, topic, schemas.get(sid, ''))))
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
                scan.messages.append((cid, log_time, data, at))
        except (_InvalidRecordError, struct.error, UnicodeDecodeError) as err:
            reason = str(err) if isinstance(err, _InvalidRecordError) else f'unreadable fields ({err})'
            dropped = ''
            if scan.messages:
                prev = scan.messages.pop()
                dropped = f'; the message record before it (byte offset {prev[3]}) is dropped too'
            scan.error = f'record at byte offset {at} is invalid (corrupted): {reason}{dropped}'
            return scan
        pos += 9 + length
    return scan


def _scan_mcap(mcap: Path) -> Iterator[tuple[str, Any]]:
    """Yield ('channel', (id, topic, msgtype)) and ('message', (channel_id, log_time, data)) records in
    file order, checking each record (and each chunk's CRC when the writer stored one).

    Ends with ('error', message) at the first damaged record, naming its byte offset; the valid records
    before it (also those of a chunk cut short, uncompressed or zstd) are delivered.
    """
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with mcap.open('rb') as bio:
        if bio.read(8) != _MCAP_MAGIC:
            yield 'error', 'not an MCAP file (bad magic at byte offset 0)'
            return
        size = mcap.stat().st_size
        while True:
            at = bio.tell()
            head = bio.read(9)
            if not head:
                yield 'error', f'file ends at byte offset {at} without an MCAP footer'
                return
            if len(head) < 9:
                yield 'error', f'record at byte offset {at} cut short at the end of the file'
                return
            op = head[0]
            (length,) = struct.unpack_from('<Q', head, 1)
            if op not in _MCAP_OPCODES or length > _MAX_RECORD:
                yield 'error', (f'record at byte offset {at} is invalid (corrupted): opcode 0x{op:02x}, '
                                f'length {length}')
                return
            rec = bio.read(min(length, max(0, size - at - 9)))
            complete = len(rec) == length
            if op == 0x02 and complete:       # footer
                return
            if op == 0x06:
                out: list[tuple[str, Any]] = []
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
                        yield 'error', f'chunk at byte offset {at} cut short at the end of the file'
                    else:
                        yield 'error', f'chunk record at byte offset {at} is invalid (corrupted): {err}'
                    return
                body, problem = _decompress(rec[pos + 8:pos + 8 + csize], comp, usize)
                base = at + 9 + pos + 8 if comp == '' else 0
                scan = _scan_chunk_records(body, base, start_ns, end_ns, channels, schemas,
                                           not complete or problem is not None, out)
                where = '' if comp == '' else f' (in the {comp}-compressed chunk at byte offset {at})'
                crc_bad = complete and problem is None and crc != 0 and crc32(body) != crc
                yield from out
                if crc_bad and scan.error is None:
                    yield 'error', (f'chunk at byte offset {at} fails its CRC check: corrupted; damage not '
                                    'localised, none of its messages is used')
                    return
                for cid, log_time, data, _ in scan.messages:
                    yield 'message', (cid, log_time, data)
                if scan.error is not None:
                    yield 'error', scan.error.replace(' is invalid', f'{where} is invalid') + (
                        f'; {problem}' if problem else '')
                    return
                if problem is not None or not complete:
                    yield 'error', (f'chunk at byte offset {at} cut short at the end of the file' if not complete
                                    else f'chunk at byte offset {at}: {problem}')
                    return
                continue
            if not complete:
                yield 'error', f'record (opcode 0x{op:02x}) at byte offset {at} cut short at the end of the file'
                return
            out = []
            scan = _scan_chunk_records(bytes(head) + rec, at, 0, 2**64 - 1, channels, schemas, False, out) \
                if op in _CHUNK_OPCODES else _ChunkScan()
            yield from out
            for cid, log_time, data, _ in scan.messages:
                yield 'message', (cid, log_time, data)
            if scan.error is not None:
                yield 'error', scan.error
                return


def _scan(storage_file: Path) -> Iterator[tuple[str, Any]]:
    return _scan_mcap(storage_file) if storage_file.suffix == '.mcap' else _scan_sqlite(storage_file)


def _scan_sqlite(db3: Path) -> Iterator[tuple[str, Any]]:
    """Sequential scan of a damaged sqlite3 storage, same records as ``_scan_mcap``.

    A truncated file keeps a page count in its header larger than the file, which makes SQLite refuse
    it whole; a temporary copy cut to whole pages with the count fixed is read row by row (insertion
    order) until the first damaged page.
    """
    import sqlite3
    with tempfile.TemporaryDirectory(prefix='vbi-twin-salvage-') as tmp:
        copy = Path(tmp) / db3.name
        shutil.copyfile(db3, copy)
        try:
            with copy.open('r+b') as f:
                header = f.read(100)
                if len(header) < 100 or not header.startswith(b'SQLite format 3\x00'):
                    yield 'error', 'not an SQLite database (bad header)'
                    return
                (page_size,) = struct.unpack('>H', header[16:18])
                page_size = 65536 if page_size == 1 else page_size
                pages = copy.stat().st_size // page_size
                f.truncate(pages * page_size)
                f.seek(28)
                f.write(struct.pack('>I', pages))
            conn = sqlite3.connect(f'file:{copy}?mode=ro', uri=True)
        except (OSError, sqlite3.Error) as err:
            yield 'error', str(err)
            return
        try:
            for tid, name, msgtype in conn.execute('SELECT id, name, type FROM topics ORDER BY id'):
                yield 'channel', (int(tid), str(name), str(msgtype))
            for tid, stamp, data in conn.execute('SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
                yield 'message', (int(tid), int(stamp), bytes(data))
        except sqlite3.Error as err:
            yield 'error', str(err)
        finally:
            conn.close()


def _salvage_info(path: Path, storage_file: Path, warnings: list[str]) -> BagInfo:
    """BagInfo of a damaged storage file from a sequential scan of its readable part."""
    channels: dict[int, tuple[str, str]] = {}
    counts: dict[str, int] = {}
    start, end, total = 2**63 - 1, 0, 0
    for kind, value in _scan(storage_file):
        if kind == 'channel':
            channels[value[0]] = (value[1], value[2])
            counts.setdefault(value[1], 0)
        elif kind == 'message' and value[0] in channels:
            counts[channels[value[0]][0]] += 1
            start, end, total = min(start, value[1]), max(end, value[1]), total + 1
        elif kind == 'error':
            warnings.append(f'{storage_file.name}: readable up to message {total}: {value}')
    topics = {topic: TopicInfo(msgtype, counts[topic]) for topic, msgtype in channels.values()}
    storage = 'mcap' if storage_file.suffix == '.mcap' else 'sqlite3'
    return BagInfo(path, storage, topics, start if total else 0, end + 1 if total else 0, total, {},
                   False, tuple(warnings))


def _salvage_messages(path: Path, storage_file: Path, topics: Iterable[str] | None, start_ns: int | None,
                      stop_ns: int | None, salvage: bool, reason: str, damage: list[BagCorruptError] | None,
                      skip: dict[str, int] | None = None) -> Iterator[RawMessage]:
    """Messages of a damaged storage file from a sequential scan, up to the first damaged record.

    ``skip``: per topic, how many (matching) messages were already delivered by the normal reader; the
    messages of each topic are taken to be stored in log-time order, as recorders write them.
    """
    LOG.info('%s: %s; scanning the file sequentially', storage_file, reason)
    info = _salvage_info(path, storage_file, [])
    try:
        wanted = None if topics is None else {resolve_topic(t, info.topics) for t in topics}
    except BagError as err:
        raise BagCorruptError(f'bag {str(path)!r} is truncated or corrupted ({reason}) and its readable '
                              f'part lacks a topic: {err}') from None
    channels: dict[int, tuple[str, str]] = {}
    to_skip = dict(skip or {})
    delivered, last = sum(to_skip.values()), None
    for kind, value in _scan(storage_file):
        if kind == 'channel':
            channels[value[0]] = (value[1], value[2])
        elif kind == 'message' and value[0] in channels:
            topic, msgtype = channels[value[0]]
            stamp = int(value[1])
            if (wanted is None or topic in wanted) and (start_ns is None or stamp >= start_ns) and (
                    stop_ns is None or stamp < stop_ns):
                if to_skip.get(topic, 0) > 0:
                    to_skip[topic] -= 1
                    last = stamp
                    continue
                delivered += 1
                last = stamp
                yield RawMessage(topic, msgtype, stamp, bytes(value[2]))
        elif kind == 'error':
            _corrupt(path, value, delivered, last, salvage, damage)
            return
    # the scan ended cleanly, yet the normal reader had refused the file: still a damaged bag
    _corrupt(path, reason, delivered, last, salvage, damage)


_VERIFIED: dict[tuple[str, int, int], str | None] = {}


def verify_storage(storage_file: Path) -> str | None:
    """None if every record of a storage file is valid, else the first problem (with its byte offset).

    mcap: every record is parsed (inside chunks too) and checked: opcode, length, channel, log time
    within its chunk, CDR header of the payload, and the chunk CRC when the writer stored one (rosbags
    stores 0, "not computed"). A damage confined to message payloads of a chunk without CRC cannot be
    seen. sqlite3: ``PRAGMA quick_check``. Results are cached per (path, size, mtime).
    """
    st = storage_file.stat()
    key = (str(storage_file.resolve()), st.st_size, st.st_mtime_ns)
    if key in _VERIFIED:
        return _VERIFIED[key]
    problem: str | None = None
    if storage_file.suffix == '.mcap':
        for kind, value in _scan_mcap(storage_file):
            if kind == 'error':
                problem = str(value)
                break
    else:
        import sqlite3
        try:
            conn = sqlite3.connect(f'file:{storage_file}?mode=ro', uri=True)
            try:
                rows = [r[0] for r in conn.execute('PRAGMA quick_check')]
            finally:
                conn.close()
            if rows != ['ok']:
                problem = f'sqlite3 quick_check: {"; ".join(str(r) for r in rows[:3])}'
        except sqlite3.Error as err:
            problem = f'sqlite3 database corrupted: {err}'
    if len(_VERIFIED) > 64:
        _VERIFIED.clear()
    _VERIFIED[key] = problem
    return problem


# ----------------------------------------------------------------------------------------------
# CDR codecs: sensor_msgs/Imu vectorised (fixed layout for a given frame_id), others via rosbags
# ----------------------------------------------------------------------------------------------

def _imu_layout(frame_id_len: int) -> tuple[int, int]:
    """(offset of the 37 doubles, total size) of a little-endian Imu CDR with that frame_id length."""
    pos = 16 + frame_id_len + 1                 # header(4) sec(4) nsec(4) strlen(4) chars + NUL
    start = 4 + -(-(pos - 4) // 8) * 8          # 8-byte alignment relative to the CDR payload
    return start, start + 8 * _IMU_DOUBLES


def encode_imu_batch(stamps_ns: np.ndarray, linear_acceleration: np.ndarray, frame_id: str,
                     angular_velocity: np.ndarray | None = None) -> list[bytes]:
    """Serialise sensor_msgs/Imu messages (CDR, little endian), vectorised.

    stamps_ns (n,) int ns; linear_acceleration (n, 3) m/s² (REP 145: include +g on z);
    angular_velocity (n, 3) rad/s or None (then covariance[0] = -1 marks it not provided).
    Orientation is never provided (identity quaternion, covariance[0] = -1).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    acc = np.asarray(linear_acceleration, dtype=np.float64)
    n = stamps.shape[0]
    if acc.shape != (n, 3):
        raise ValueError(f'linear_acceleration must have shape ({n}, 3), got {acc.shape}')
    name = frame_id.encode()
    start, size = _imu_layout(len(name))
    template = bytearray(size)
    template[0:4] = _CDR_LE
    struct.pack_into('<I', template, 12, len(name) + 1)
    template[16:16 + len(name)] = name
    doubles = np.zeros(_IMU_DOUBLES)
    doubles[3] = 1.0                     # orientation w
    doubles[4] = -1.0                    # orientation covariance[0]: not provided
    if angular_velocity is None:
        doubles[16] = -1.0               # angular velocity covariance[0]: not provided
    template[start:size] = doubles.tobytes()
    buf = np.tile(np.frombuffer(bytes(template), dtype=np.uint8), (n, 1))
    sec, nsec = np.divmod(stamps, 1_000_000_000)
    buf[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
    buf[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
    vals = buf[:, start:size].copy().view('<f8')
    vals[:, _LIN_ACC] = acc
    if angular_velocity is not None:
        vals[:, _ANG_VEL] = np.asarray(angular_velocity, dtype=np.float64)
    buf[:, start:size] = vals.view(np.uint8)
    return [row.tobytes() for row in buf]


class ImuBlock(NamedTuple):
    """Decoded Imu messages: header stamps (ns), log times (ns), linear acceleration (n, 3) m/s²."""

    stamp_ns: np.ndarray
    log_ns: np.ndarray
    linear_acceleration: np.ndarray


def decode_imu_batch(datas: list[bytes], log_ns: Iterable[int]) -> ImuBlock:
    """Decode Imu CDR messages: vectorised when they share one layout, else message by message."""
    log = np.fromiter(log_ns, dtype=np.int64, count=len(datas))
    n = len(datas)
    if n == 0:
        return ImuBlock(np.zeros(0, np.int64), log, np.zeros((0, 3)))
    first = datas[0]
    uniform = len(first) >= 16 and first[:4] == _CDR_LE and all(len(d) == len(first) for d in datas)
    if uniform:
        (strlen,) = struct.unpack_from('<I', first, 12)
        start, size = _imu_layout(strlen - 1)
        arr = np.frombuffer(b''.join(datas), dtype=np.uint8).reshape(n, len(first))
        same = np.all(arr[:, 12:16] == arr[0, 12:16]) and np.all(arr[:, :4] == arr[0, :4])
        if same and size == len(first):
            sec = arr[:, 4:8].copy().view('<i4')[:, 0].astype(np.int64)
            nsec = arr[:, 8:12].copy().view('<u4')[:, 0].astype(np.int64)
            vals = arr[:, start:size].copy().view('<f8')
            return ImuBlock(sec * 1_000_000_000 + nsec, log, vals[:, _LIN_ACC].copy())
    stamps = np.empty(n, np.int64)
    acc = np.empty((n, 3))
    for i, data in enumerate(datas):
        msg = TYPESTORE.deserialize_cdr(data, IMU_TYPE)
        stamps[i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        la = msg.linear_acceleration
        acc[i] = (la.x, la.y, la.z)
    return ImuBlock(stamps, log, acc)


def encode_point_stamped(stamp_ns: int, x: float, y: float = 0.0, z: float = 0.0,
                         frame_id: str = 'bridge') -> bytes:
    """Serialise a geometry_msgs/PointStamped (m)."""
    T = TYPESTORE.types
    msg = T[POINT_STAMPED_TYPE](
        header=T['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=frame_id),
        point=T['geometry_msgs/msg/Point'](x=float(x), y=float(y), z=float(z)))
    return bytes(TYPESTORE.serialize_cdr(msg, POINT_STAMPED_TYPE))


def decode_point_stamped(data: bytes) -> tuple[int, float, float, float]:
    """(header stamp ns, x, y, z) of a PointStamped."""
    msg = TYPESTORE.deserialize_cdr(data, POINT_STAMPED_TYPE)
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    return stamp, msg.point.x, msg.point.y, msg.point.z


def encode_string(text: str) -> bytes:
    """Serialise a std_msgs/String."""
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[STRING_TYPE](data=text), STRING_TYPE))


def decode_string(data: bytes) -> str:
    """Text of a std_msgs/String."""
    return str(TYPESTORE.deserialize_cdr(data, STRING_TYPE).data)


def _time(stamp_ns: int) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return TYPESTORE.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


# ----------------------------------------------------------------------------------------------
# Streaming IMU reads
# ----------------------------------------------------------------------------------------------

def iter_imu_blocks(path: str | os.PathLike[str], topics: Iterable[str], block_size: int = 16384,
                    salvage: bool = False, damage: list[BagCorruptError] | None = None,
                    start_ns: int | None = None, stop_ns: int | None = None) -> Iterator[tuple[str, ImuBlock]]:
    """Stream (absolute topic, ImuBlock) blocks of at most ``block_size`` messages per topic.

    Memory: at most ``block_size`` raw messages per topic plus one storage chunk.
    """
    pending: dict[str, tuple[list[bytes], list[int]]] = {}
    try:
        for msg in iter_raw(path, topics, salvage=salvage, damage=damage, start_ns=start_ns, stop_ns=stop_ns):
            if normalise_msgtype(msg.msgtype) != IMU_TYPE:
                raise BagError(f'topic {msg.topic!r} has type {msg.msgtype}, expected {IMU_TYPE}')
            datas, logs = pending.setdefault(msg.topic, ([], []))
            datas.append(msg.data)
            logs.append(msg.timestamp_ns)
            if len(datas) >= block_size:
                yield msg.topic, decode_imu_batch(datas, logs)
                pending[msg.topic] = ([], [])
    finally:
        blocks = [(t, decode_imu_batch(d, lg)) for t, (d, lg) in pending.items() if d]
        pending.clear()
    yield from blocks


def read_imu(path: str | os.PathLike[str], topic: str, salvage: bool = False) -> ImuBlock:
    """Whole IMU series of one topic (for small bags; use iter_imu_blocks to stream)."""
    blocks = [b for _, b in iter_imu_blocks(path, [topic], salvage=salvage)]
    if not blocks:
        return ImuBlock(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))
    return ImuBlock(*(np.concatenate(parts) for parts in zip(*blocks, strict=True)))


def read_positions(path: str | os.PathLike[str], topic: str = VEHICLE_POSITION_TOPIC,
                   salvage: bool = False, max_messages: int | None = None,
                   damage: list[BagCorruptError] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(header stamps ns, x m) of a PointStamped topic, at most ``max_messages``."""
    stamps: list[int] = []
    xs: list[float] = []
    for msg in iter_raw(path, [topic], salvage=salvage, damage=damage):
        if normalise_msgtype(msg.msgtype) != POINT_STAMPED_TYPE:
            raise BagError(f'topic {msg.topic!r} has type {msg.msgtype}, expected {POINT_STAMPED_TYPE}')
        stamp, x, _, _ = decode_point_stamped(msg.data)
        stamps.append(stamp if stamp else msg.timestamp_ns)
        xs.append(x)
        if max_messages is not None and len(xs) >= max_messages:
            break
    return np.asarray(stamps, dtype=np.int64), np.asarray(xs)


# ----------------------------------------------------------------------------------------------
# Writing: BagRecorder (atomic: written into a temporary sibling directory, renamed on close)
# ----------------------------------------------------------------------------------------------

def rclpy_msgtype(msg: Any) -> str:
    """rosbag2 type name (``sensor_msgs/msg/Imu``) of an rclpy (or rosbags) message object."""
    if hasattr(msg, '__msgtype__'):
        return normalise_msgtype(str(msg.__msgtype__))
    package = type(msg).__module__.split('.')[0]
    return f'{package}/msg/{type(msg).__name__}'


class BagRecorder:
    """Record messages to a rosbag2 directory, atomically.

    ``write(topic, msgtype, t_ns, payload)`` accepts raw CDR bytes, a rosbags message or an rclpy
    message (serialised with ``rclpy.serialization``, imported only then); ``write_message(topic, msg)``
    takes the type and log time from the message itself. The bag opens on ``open()`` or the first write,
    is written into a temporary sibling directory and renamed to ``out`` by ``close()``; ``abort()`` (or
    an exception in a ``with`` block) removes it. ``out`` must not exist unless ``overwrite``.
    """

    def __init__(self, out: str | os.PathLike[str], storage: str = 'mcap', *, overwrite: bool = False,
                 custom_data: dict[str, str] | None = None, compress: bool = False) -> None:
        if storage not in STORAGES:
            raise BagError(f'storage {storage!r} not supported; allowed: {", ".join(STORAGES)}')
        self.out = Path(out)
        self.storage = storage
        self.overwrite = overwrite
        self.custom_data = dict(custom_data or {})
        self.compress = compress
        self._tmpdir: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[tuple[str, str], Any] = {}
        self._closed = False
        self._last_ns = 0
        self.count = 0

    def open(self) -> BagRecorder:
        """Create the temporary bag; returns self."""
        if self._closed or self._writer is not None:
            raise BagError(f'BagRecorder {self.out}: already {"closed" if self._closed else "open"}')
        if self.out.exists() and not self.overwrite:
            raise BagError(f'output {str(self.out)!r} exists; choose another path or overwrite')
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f'.{self.out.name}.tmp-', dir=self.out.parent))
        plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
        self._writer = Writer(self._tmpdir / self.out.name, version=9, storage_plugin=plugin)
        if self.compress:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode
            self._writer.set_compression(CompressionMode.STORAGE if self.storage == 'mcap'
                                         else CompressionMode.MESSAGE, CompressionFormat.ZSTD)
        for key, value in self.custom_data.items():
            self._writer.set_custom_data(key, value)
        self._writer.open()
        return self

    def _connection(self, topic: str, msgtype: str) -> Any:
        key = (absolute_topic(topic), normalise_msgtype(msgtype))
        conn = self._connections.get(key)
        if conn is None:
            if self._writer is None:
                if self._closed:
                    raise BagError(f'BagRecorder {self.out}: closed')
                self.open()
            assert self._writer is not None
            if key[1] not in TYPESTORE.types:
                raise BagError(f'message type {msgtype!r} unknown to the ROS 2 Jazzy type store')
            conn = self._writer.add_connection(key[0], key[1], typestore=TYPESTORE)
            self._connections[key] = conn
        return conn

    def write(self, topic: str, msgtype: str, t_ns: int, payload: Any) -> None:
        """Write one message at log time ``t_ns`` (int ns)."""
        if self._closed:
            raise BagError(f'BagRecorder {self.out}: closed')
        conn = self._connection(topic, msgtype)
        if isinstance(payload, (bytes, bytearray, memoryview)):
            data = bytes(payload)
        elif hasattr(payload, '__msgtype__'):
            data = bytes(TYPESTORE.serialize_cdr(payload, normalise_msgtype(msgtype)))
        else:
            from rclpy.serialization import serialize_message  # only for rclpy messages
            data = serialize_message(payload)
        assert self._writer is not None
        self._writer.write(conn, int(t_ns), data)
        self._last_ns = int(t_ns)
        self.count += 1

    def write_message(self, topic: str, msg: Any, t_ns: int | None = None) -> None:
        """Write an rclpy or rosbags message; log time = ``t_ns``, else its header stamp, else the
        previous message's time (so a sim-time recording replays on sim time)."""
        if t_ns is None:
            header = getattr(msg, 'header', None)
            stamp = getattr(header, 'stamp', None)
            t_ns = (int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)) if stamp is not None else self._last_ns
        self.write(topic, rclpy_msgtype(msg), t_ns, msg)

    def write_many(self, topic: str, msgtype: str, stamps_ns: Iterable[int],
                   payloads: Iterable[bytes]) -> None:
        """Write pre-serialised messages of one topic."""
        if self._closed:
            raise BagError(f'BagRecorder {self.out}: closed')
        conn = self._connection(topic, msgtype)
        assert self._writer is not None
        for stamp, data in zip(stamps_ns, payloads, strict=True):
            self._writer.write(conn, int(stamp), data)
            self.count += 1

    def close(self) -> Path:
        """Finish the bag (an empty one if nothing was written) and move it to ``out``; returns ``out``."""
        if self._closed:
            raise BagError(f'BagRecorder {self.out}: already closed')
        if self._writer is None:
            self.open()
        assert self._writer is not None and self._tmpdir is not None
        try:
            self._writer.close()
        except (WriterError, OSError) as err:
            self.abort()
            raise BagError(f'could not finish bag {self.out}: {err}') from err
        self._writer = None
        self._closed = True
        built = self._tmpdir / self.out.name
        old = None
        if self.out.exists():
            old = self._tmpdir / (self.out.name + '.old')
            os.replace(self.out, old)
        os.replace(built, self.out)
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        self._tmpdir = None
        return self.out

    def abort(self) -> None:
        """Discard the bag being written."""
        self._closed = True
        if self._writer is not None:
            with contextlib.suppress(Exception):  # best effort on an already failing path
                self._writer.abort()
            self._writer = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def __enter__(self) -> BagRecorder:
        return self.open()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
