"""Reading rosbag2 bags (sqlite3 and mcap) with ``rosbags``; no rclpy needed.

A bag is a directory with ``metadata.yaml``, a bare ``.mcap`` / ``.db3`` file, or a directory whose
``metadata.yaml`` is missing (a recorder killed before writing it): its single storage file is read.

Stamps are integer nanoseconds. Readers stream: memory is bounded by one storage chunk plus the
caller's block size. A truncated or corrupted storage file raises :class:`BagCorruptError` *after*
yielding every message that could be read (or, with ``salvage=True``, ends the stream with a warning);
the readable part is found by the salvage parser (:mod:`vbi_twin.bags.salvage`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from rosbags.rosbag2 import Reader

from vbi_twin.errors import FieldError

from ..bounded import checked_file
from .batchread import iter_payload_batches
from .cdr import ImuBlock, SensorBlock, decode_imu_batch, decode_point_stamped, decode_sensor_batch
from .errors import BagCorruptError, BagError
from .salvage import ChannelRecord, DamageRecord, MessageRecord, check_storage, scan_storage, verify_storage
from .topics import (
    IMU_TYPE,
    POINT_STAMPED_TYPE,
    SENSOR_KINDS,
    SYNTHETIC_KEY,
    SYNTHETIC_TOPIC,
    VEHICLE_POSITION_TOPIC,
    absolute_topic,
    find_topic,
    normalise_msgtype,
    resolve_topic,
)

__all__ = [
    'BagInfo', 'PositionSeries', 'RawMessage', 'TopicInfo', 'bag_info', 'iter_imu_blocks', 'iter_raw',
    'iter_replay', 'iter_sensor_blocks', 'read_imu', 'read_positions', 'read_sensor', 'storage_file_of',
]

LOG = logging.getLogger(__name__)


class RawMessage(NamedTuple):
    """One serialised message: topic (absolute), type, log time (ns), CDR bytes (publishable raw)."""

    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes


class PositionSeries(NamedTuple):
    """A PointStamped topic: header stamps (ns; the log time where a stamp is 0) and x (m)."""

    stamp_ns: np.ndarray
    x: np.ndarray


@dataclass(frozen=True)
class TopicInfo:
    """A topic's type and message count (count from the index; -1 when unknown)."""

    msgtype: str
    count: int


@dataclass(frozen=True)
class BagInfo:
    """What a bag holds.

    ``warnings`` describe damage of the storage (then ``damaged``); ``notes`` describe the metadata
    (``metadata.yaml`` missing, message counts that disagree with the storage) without any message lost.
    """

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
    counts_from: str = 'summary'    # 'summary' (metadata / mcap summary), 'storage' (counted), 'scan' (damaged)
    notes: tuple[str, ...] = ()

    @property
    def damaged(self) -> bool:
        """True when part of the storage cannot be read."""
        return bool(self.warnings)

    @property
    def duration_s(self) -> float:
        """Time between the first and last message, s."""
        return max(0, self.end_ns - self.start_ns) * 1e-9


# ----------------------------------------------------------------------------------------------
# locating the storage
# ----------------------------------------------------------------------------------------------

def _storage_files(path: Path) -> list[Path]:
    return sorted([*path.glob('*.mcap'), *path.glob('*.db3')])


def _regular(storage: Path) -> None:
    """Refuse a storage file that is a device, pipe or folder (it would be read without end or block)."""
    if not storage.is_file():
        raise BagError(str(storage), 'not a regular file (a device, pipe or folder); a bag\'s storage is a file')


def _reader_target(path: Path) -> tuple[Path, list[str]]:
    """The path to give rosbags' Reader and notes about how it was chosen."""
    if not path.exists():
        raise BagError(str(path), 'bag does not exist')
    if not path.is_dir():
        if path.suffix not in ('.mcap', '.db3'):
            raise BagError(str(path), 'bag file storage must be .mcap or .db3')
        _regular(path)
        return path, []
    if (path / 'metadata.yaml').exists():
        checked_file(path / 'metadata.yaml', str(path), 'bag metadata')
        for storage in _storage_files(path):
            _regular(storage)
        return path, []
    files = _storage_files(path)
    for storage in files:
        _regular(storage)
    if len(files) == 1:
        return files[0], [f'metadata.yaml missing, {files[0].name} read directly']
    raise BagError(str(path), f'not a rosbag2 directory: no metadata.yaml and {len(files)} storage files '
                              '(.mcap/.db3)')


def storage_file_of(path: str | os.PathLike[str]) -> Path | None:
    """The single storage file of a bag (a bare file, or the only one in its directory), or None."""
    path = Path(path)
    if path.is_file():
        return path if path.suffix in ('.mcap', '.db3') else None
    files = _storage_files(path) if path.is_dir() else []
    return files[0] if len(files) == 1 else None


def _open_reader(path: Path) -> tuple[Reader, list[str]]:
    """An open rosbags Reader on the bag, and notes on how it was opened.

    A directory whose ``metadata.yaml`` is unreadable or inconsistent but whose single storage file opens
    is read from that file (with a note). Raises whatever the Reader raises when the storage itself does
    not open.
    """
    target, notes = _reader_target(path)
    try:
        return _opened(target), notes
    except Exception as err:  # noqa: BLE001 - rosbags raises many types for bad metadata or storage
        storage = storage_file_of(path)
        if not target.is_dir() or storage is None:
            raise
        try:
            reader = _opened(storage)
        except Exception:  # noqa: BLE001 - the storage is damaged too: report the first failure
            raise err from None
        return reader, [*notes, f'metadata.yaml unusable ({_one_line(err)}); {storage.name} read directly']


def _opened(target: Path) -> Reader:
    reader = Reader(target)
    reader.open()
    return reader


def _one_line(err: BaseException) -> str:
    """An exception as one line: its first line, with its type when that says more than the text."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else ''
    return f'{type(err).__name__}: {text}' if text else type(err).__name__


# ----------------------------------------------------------------------------------------------
# bag_info
# ----------------------------------------------------------------------------------------------

def _with_storage_counts(info: BagInfo, storage_file: Path) -> BagInfo:
    """``info`` with the per-topic counts of the storage; a note for each count the metadata gets wrong."""
    counted = check_storage(storage_file).counts
    notes = list(info.notes)
    topics = dict(info.topics)
    for topic, ti in sorted(info.topics.items()):
        n = counted.get(topic, 0)
        if ti.count != n:
            notes.append(f'{topic}: the metadata lists {ti.count} messages but the storage holds {n}; '
                         'the counts shown are the storage\'s')
            topics[topic] = TopicInfo(ti.msgtype, n)
    total = sum(t.count for t in topics.values())
    return dataclasses.replace(info, topics=topics, message_count=total, notes=tuple(notes), counts_from='storage')


def bag_info(path: str | os.PathLike[str], verify: bool = False) -> BagInfo:
    """Topics, counts, time span and labels of a bag.

    Without ``verify`` only the summary / index and metadata are read: the counts come from there, and a
    bag damaged inside its data section looks healthy. ``verify=True`` also checks every record
    (:func:`verify_storage`) and counts the messages in the storage (a count that disagrees with
    ``metadata.yaml`` is noted); damage found is reported in ``warnings`` and the counts then come from a
    scan of the readable part. A storage whose summary is unreadable is always scanned.
    """
    path = Path(path)
    _, notes = _reader_target(path)
    storage_file = storage_file_of(path)
    warnings: list[str] = []
    try:
        reader, notes = _open_reader(path)
        try:
            topics = {c.topic: TopicInfo(c.msgtype, int(c.msgcount)) for c in reader.connections}
            metadata = getattr(reader.storage, 'metadata', None)
            custom = dict(getattr(metadata, 'custom', None) or {})
            storage = 'mcap' if _is_mcap(path) else 'sqlite3'
            info = BagInfo(path, storage, topics, int(reader.start_time) if reader.message_count else 0,
                           int(reader.end_time) if reader.message_count else 0, int(reader.message_count),
                           {str(k): str(v) for k, v in custom.items()}, notes=tuple(notes))
        finally:
            with contextlib.suppress(Exception):
                reader.close()
    except BagError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags raises many types for a damaged storage or metadata
        if storage_file is None:
            raise BagError(str(path), f'cannot open bag: {_one_line(err)}') from None
        info = _salvage_info(path, storage_file, warnings)
        if not warnings:                  # the scan found nothing wrong, yet the storage does not open
            warnings.append(f'{storage_file.name}: {_one_line(err)}')
        info = dataclasses.replace(info, counts_from='scan', notes=tuple(notes), warnings=tuple(warnings))
    else:
        if verify and storage_file is not None:
            problem = verify_storage(storage_file)
            if problem is None:
                info = dataclasses.replace(_with_storage_counts(info, storage_file), verified=True)
            else:
                warnings.append(f'{storage_file.name}: damaged: {problem}; the summary counts '
                                f'({info.message_count} messages) include unreadable messages')
                scanned = _salvage_info(path, storage_file, [])
                info = dataclasses.replace(scanned, custom_data=info.custom_data, warnings=tuple(warnings),
                                           counts_from='scan', notes=tuple(notes))
    synthetic = info.custom_data.get(SYNTHETIC_KEY, '').lower() == 'true' or find_topic(
        SYNTHETIC_TOPIC, info.topics) is not None
    return dataclasses.replace(info, synthetic=synthetic)


def _is_mcap(target: Path) -> bool:
    if target.is_file():
        return target.suffix == '.mcap'
    return any(f.suffix == '.mcap' for f in _storage_files(target))


# ----------------------------------------------------------------------------------------------
# streaming messages
# ----------------------------------------------------------------------------------------------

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
    _reader_target(path)                  # a missing or foreign path is refused before anything else
    delivered: dict[str, int] = {}
    last: int | None = None
    storage_file = storage_file_of(path)
    if storage_file is not None and storage_file.suffix == '.mcap':
        # rosbags reads a chunk whose payload bytes were overwritten without noticing (it stores no chunk
        # CRC): check every record first (once per file; cached), then read only up to the damage
        problem = verify_storage(storage_file)
        if problem is not None:
            yield from _salvage_messages(path, storage_file, topics, start_ns, stop_ns, salvage, problem, damage)
            return
    try:
        reader, notes = _open_reader(path)
    except Exception as err:  # noqa: BLE001 - rosbags raises many types for a damaged storage or metadata
        if storage_file is None:
            raise BagError(str(path), f'cannot open bag: {_one_line(err)}') from None
        yield from _salvage_messages(path, storage_file, topics, start_ns, stop_ns, salvage, _one_line(err),
                                     damage)
        return
    for note in notes:
        LOG.info('%s: %s', path, note)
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
        _corrupt(path, f'the storage reader failed ({_one_line(failure)})', sum(delivered.values()), last,
                 salvage, damage)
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
        raise FieldError('rate_factor', f'must be in (0, 1000], got {rate_factor}')
    first: int | None = None
    for msg in iter_raw(path, topics, salvage=salvage):
        if first is None:
            first = msg.timestamp_ns
        yield (msg.timestamp_ns - first) * 1e-9 / rate_factor, msg


def _corrupt(path: Path, reason: str, delivered: int, last: int | None, salvage: bool,
             damage: list[BagCorruptError] | None) -> None:
    """Raise (or, with ``salvage``, record and log) the damage found after ``delivered`` messages."""
    where = f'after {delivered} messages' + (f' (last stamp {last} ns)' if last is not None else '')
    error = BagCorruptError(str(path), f'truncated or corrupted {where}: {reason}', delivered, last)
    if salvage:
        if damage is not None:           # the caller reports it
            LOG.info('%s; using the readable part', error)
            damage.append(error)
        else:
            LOG.warning('%s; using the readable part', error)
        return
    raise error


def _salvage_info(path: Path, storage_file: Path, warnings: list[str]) -> BagInfo:
    """BagInfo of a damaged storage file from a sequential scan of its readable part."""
    channels: dict[int, tuple[str, str]] = {}
    counts: dict[str, int] = {}
    start, end, total = 2**63 - 1, 0, 0
    for record in scan_storage(storage_file):
        if isinstance(record, ChannelRecord):
            channels[record.channel_id] = (record.topic, record.msgtype)
            counts.setdefault(record.topic, 0)
        elif isinstance(record, MessageRecord):
            if record.channel_id in channels:
                counts[channels[record.channel_id][0]] += 1
                start, end, total = min(start, record.log_time_ns), max(end, record.log_time_ns), total + 1
        else:
            warnings.append(f'{storage_file.name}: readable up to message {total}: {record.reason}')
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
        raise BagCorruptError(str(path), f'truncated or corrupted ({reason}) and its readable part lacks a '
                                         f'topic: {err}') from None
    channels: dict[int, tuple[str, str]] = {}
    to_skip = dict(skip or {})
    delivered, last = sum(to_skip.values()), None
    for record in scan_storage(storage_file):
        if isinstance(record, ChannelRecord):
            channels[record.channel_id] = (record.topic, record.msgtype)
        elif isinstance(record, MessageRecord):
            if record.channel_id not in channels:
                continue
            topic, msgtype = channels[record.channel_id]
            stamp = int(record.log_time_ns)
            if (wanted is None or topic in wanted) and (start_ns is None or stamp >= start_ns) and (
                    stop_ns is None or stamp < stop_ns):
                if to_skip.get(topic, 0) > 0:
                    to_skip[topic] -= 1
                    last = stamp
                    continue
                delivered += 1
                last = stamp
                yield RawMessage(topic, msgtype, stamp, bytes(record.data))
        elif isinstance(record, DamageRecord):
            _corrupt(path, record.reason, delivered, last, salvage, damage)
            return
    # the scan ended cleanly, yet the normal reader had refused the file: still a damaged bag
    _corrupt(path, reason, delivered, last, salvage, damage)


# ----------------------------------------------------------------------------------------------
# decoded reads
# ----------------------------------------------------------------------------------------------

def _check_type(msg: RawMessage, expected: str) -> None:
    if normalise_msgtype(msg.msgtype) != expected:
        raise BagError(msg.topic, f'has type {msg.msgtype}, expected {expected}')


def iter_imu_blocks(path: str | os.PathLike[str], topics: Iterable[str], block_size: int = 16384,
                    salvage: bool = False, damage: list[BagCorruptError] | None = None,
                    start_ns: int | None = None, stop_ns: int | None = None) -> Iterator[tuple[str, ImuBlock]]:
    """Stream (absolute topic, ImuBlock) blocks of at most ``block_size`` messages per topic, per topic in
    log-time order.

    An intact storage file is read in batches (:mod:`vbi_twin.bags.batchread`: payloads gathered per
    chunk, decoded at fixed offsets); anything else message by message (:func:`iter_raw`, with its damage
    handling). Memory: at most ``block_size`` messages per topic plus one storage chunk. A topic that is not
    an Imu raises BagError naming it, and so does a payload that is not a valid Imu message.
    """
    topics = list(topics)
    yield from _iter_blocks(path, dict.fromkeys(topics, IMU_TYPE), decode_imu_batch, block_size, salvage, damage,
                            start_ns, stop_ns)


def iter_sensor_blocks(path: str | os.PathLike[str], kinds: dict[str, str], block_size: int = 16384,
                       salvage: bool = False, damage: list[BagCorruptError] | None = None,
                       start_ns: int | None = None, stop_ns: int | None = None
                       ) -> Iterator[tuple[str, SensorBlock]]:
    """:func:`iter_imu_blocks` for deck sensors of any kind: ``kinds`` maps each absolute topic to its sensor
    kind (``topics.SENSOR_KINDS``: imu, strain, displacement); yields (topic, SensorBlock) with the reading
    of the kind (an Imu's linear_acceleration.z, a Vector3Stamped's vector.x, a PointStamped's point.z)."""
    types = {topic: SENSOR_KINDS[kind].msgtype for topic, kind in kinds.items()}
    by_topic = {absolute_topic(topic): kind for topic, kind in kinds.items()}

    def decode(payloads, log, topic: str) -> SensorBlock:
        return decode_sensor_batch(payloads, log, by_topic[absolute_topic(topic)], topic)
    yield from _iter_blocks(path, types, decode, block_size, salvage, damage, start_ns, stop_ns)


def _iter_blocks(path: str | os.PathLike[str], types: dict[str, str], decode, block_size: int, salvage: bool,
                 damage: list[BagCorruptError] | None, start_ns: int | None, stop_ns: int | None) -> Iterator:
    """Blocks of the topics of ``types`` (topic → expected message type), decoded by ``decode(payloads, log_ns,
    topic)``: in batches from an intact storage file, else message by message."""
    topics = list(types)
    expected = {absolute_topic(topic): msgtype for topic, msgtype in types.items()}
    _reader_target(Path(path))
    storage_file = storage_file_of(path)
    batches = None
    if storage_file is not None and (Path(path).is_file() or (Path(path) / 'metadata.yaml').exists()):
        batches = iter_payload_batches(storage_file, topics, start_ns, stop_ns, block_size)
    if batches is None:
        yield from _iter_blocks_raw(path, types, decode, block_size, salvage, damage, start_ns, stop_ns)
        return
    checked: set[tuple[str, str]] = set()
    pending: dict[str, list[tuple[np.ndarray, np.ndarray | list[bytes]]]] = {}
    counts: dict[str, int] = {}
    for batch in batches:
        if (batch.topic, batch.msgtype) not in checked:
            _check_type(RawMessage(batch.topic, batch.msgtype, 0, b''), expected[absolute_topic(batch.topic)])
            checked.add((batch.topic, batch.msgtype))
        parts = pending.setdefault(batch.topic, [])
        parts.append((batch.log_ns, batch.payloads))
        counts[batch.topic] = counts.get(batch.topic, 0) + batch.log_ns.size
        while counts[batch.topic] >= block_size:
            yield batch.topic, _decode_parts(parts, batch.topic, block_size, decode)
            counts[batch.topic] -= block_size
    for topic, parts in pending.items():
        if counts[topic]:
            yield topic, _decode_parts(parts, topic, counts[topic], decode)


def _decode_parts(parts: list[tuple[np.ndarray, np.ndarray | list[bytes]]], topic: str, n: int, decode):
    """Decode the first ``n`` messages of ``parts`` (log times, payloads) and drop them from ``parts``."""
    blocks, taken = [], 0
    while taken < n:
        log, payloads = parts[0]
        k = min(n - taken, log.size)
        blocks.append(decode(payloads[:k], log[:k], topic))
        taken += k
        if k == log.size:
            parts.pop(0)
        else:
            parts[0] = (log[k:], payloads[k:])
    if len(blocks) == 1:
        return blocks[0]
    return type(blocks[0])(*(np.concatenate(p) for p in zip(*blocks, strict=True)))


def _iter_blocks_raw(path: str | os.PathLike[str], types: dict[str, str], decode, block_size: int, salvage: bool,
                     damage: list[BagCorruptError] | None, start_ns: int | None, stop_ns: int | None) -> Iterator:
    """:func:`_iter_blocks` message by message through :func:`iter_raw` (damaged or unusual storage)."""
    pending: dict[str, tuple[list[bytes], list[int]]] = {}
    checked: set[tuple[str, str]] = set()
    expected = {absolute_topic(topic): msgtype for topic, msgtype in types.items()}
    for msg in iter_raw(path, list(types), salvage=salvage, damage=damage, start_ns=start_ns, stop_ns=stop_ns):
        if (msg.topic, msg.msgtype) not in checked:
            _check_type(msg, expected[absolute_topic(msg.topic)])
            checked.add((msg.topic, msg.msgtype))
        datas, logs = pending.setdefault(msg.topic, ([], []))
        datas.append(msg.data)
        logs.append(msg.timestamp_ns)
        if len(datas) >= block_size:
            yield msg.topic, decode(datas, logs, msg.topic)
            pending[msg.topic] = ([], [])
    for topic, (datas, logs) in pending.items():
        if datas:
            yield topic, decode(datas, logs, topic)


def read_imu(path: str | os.PathLike[str], topic: str, salvage: bool = False) -> ImuBlock:
    """Whole IMU series of one topic (for small bags; use iter_imu_blocks to stream)."""
    blocks = [b for _, b in iter_imu_blocks(path, [topic], salvage=salvage)]
    if not blocks:
        return ImuBlock.empty()
    return ImuBlock(*(np.concatenate(parts) for parts in zip(*blocks, strict=True)))


def read_sensor(path: str | os.PathLike[str], topic: str, kind: str, salvage: bool = False) -> SensorBlock:
    """Whole series of one deck sensor topic of ``kind`` (imu, strain, displacement)."""
    blocks = [b for _, b in iter_sensor_blocks(path, {topic: kind}, salvage=salvage)]
    if not blocks:
        return SensorBlock(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    return SensorBlock(*(np.concatenate(parts) for parts in zip(*blocks, strict=True)))


def read_positions(path: str | os.PathLike[str], topic: str = VEHICLE_POSITION_TOPIC,
                   salvage: bool = False, max_messages: int | None = None,
                   damage: list[BagCorruptError] | None = None) -> PositionSeries:
    """Header stamps (ns) and x (m) of a PointStamped topic, at most ``max_messages``."""
    stamps: list[int] = []
    xs: list[float] = []
    for msg in iter_raw(path, [topic], salvage=salvage, damage=damage):
        _check_type(msg, POINT_STAMPED_TYPE)
        sample = decode_point_stamped(msg.data, msg.topic, msg.timestamp_ns)
        stamps.append(sample.stamp_ns if sample.stamp_ns else msg.timestamp_ns)
        xs.append(sample.x)
        if max_messages is not None and len(xs) >= max_messages:
            break
    return PositionSeries(np.asarray(stamps, dtype=np.int64), np.asarray(xs))
