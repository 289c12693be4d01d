"""Batched reads of intact storage files: many payloads of a topic at once, no Python object per message.

:func:`iter_payload_batches` walks an intact mcap file chunk by chunk (one chunk in memory at a time; the
message records' headers are parsed in a tight loop, the payloads of a topic are gathered into one
``(n, size)`` uint8 array when they share a size) or an intact sqlite3 file by a time-ordered query read
``block`` rows at a time. It returns None when the file cannot be read that way (damaged, unindexed or
time-overlapping mcap chunks, several storage files): the caller then takes the generic message-by-message
reader (:func:`vbi_twin.bags.reader.iter_raw`), which handles damage and salvage.
"""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from .errors import BagCorruptError
from .salvage import verify_storage
from .topics import resolve_topic

__all__ = ['PayloadBatch', 'iter_payload_batches']

_MESSAGE_HEADER = struct.Struct('<BQHIQ')      # opcode, record length, channel id, sequence, log time
_RECORD_HEADER = struct.Struct('<BQ')          # opcode, record length
_MESSAGE_OP = 0x05
_INDEX_OP = 0x07
_INDEX_HEADER = struct.Struct('<BQHI')          # opcode, record length, channel id, bytes of (time, offset)
_MESSAGE_FIXED = 22                            # channel id 2, sequence 4, log time 8, publish time 8


class PayloadBatch(NamedTuple):
    """Consecutive messages of one topic in log-time order: type, log times (ns) and payloads, either an
    ``(n, size)`` uint8 array (all the same size) or a list of bytes."""

    topic: str
    msgtype: str
    log_ns: np.ndarray
    payloads: np.ndarray | list[bytes]


def iter_payload_batches(storage_file: Path, topics: Iterable[str], start_ns: int | None = None,
                         stop_ns: int | None = None, block: int = 16384) -> Iterator[PayloadBatch] | None:
    """Batches of the messages of ``topics`` with ``start_ns`` ≤ log time < ``stop_ns``, per topic in log-time
    order (topics interleaved chunk by chunk), or None when the file is not an intact, indexed storage file."""
    if storage_file.suffix not in ('.mcap', '.db3') or verify_storage(storage_file) is not None:
        return None
    lo = -(2**63) if start_ns is None else int(start_ns)
    hi = 2**63 - 1 if stop_ns is None else int(stop_ns)
    if storage_file.suffix == '.mcap':
        return _mcap_batches(storage_file, list(topics), lo, hi)
    return _sqlite_batches(storage_file, list(topics), lo, hi, block)


def _mcap_batches(path: Path, topics: list[str], lo: int, hi: int) -> Iterator[PayloadBatch] | None:
    from rosbags.rosbag2.storage_mcap import McapReader, decompress
    reader = McapReader(path)
    try:
        reader.open()
    except Exception:  # noqa: BLE001 - rosbags raises many types; the generic reader reports it
        return None
    chunks = sorted(reader.chunks, key=lambda c: c.message_start_time)
    if not chunks or any(a.message_end_time > b.message_start_time for a, b in zip(chunks, chunks[1:], strict=False)):
        reader.close()
        return None
    available = {c.topic for c in reader.connections}
    wanted = {resolve_topic(t, available) for t in topics}
    channels = {c.id: (c.topic, c.msgtype) for c in reader.connections if c.topic in wanted}
    reader.close()

    def batches() -> Iterator[PayloadBatch]:
        with path.open('rb') as f:
            for chunk in chunks:
                if chunk.message_end_time < lo or chunk.message_start_time >= hi:
                    continue
                if not channels.keys() & chunk.channel_count.keys():
                    continue
                f.seek(chunk.chunk_start_offset + 9 + 24)
                (crc,) = struct.unpack('<I', f.read(4))
                f.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
                body = decompress(f.read(chunk.compressed_size), chunk.compression, chunk.uncompressed_size, crc)
                indexed = _indexed_batches(f, chunk.message_index_offsets, body, channels, lo, hi)
                yield from indexed if indexed is not None else _chunk_batches(body, channels, lo, hi)

    return batches()


def _indexed_batches(f: BinaryIO, index_offsets: dict[int, int], body: bytes, channels: dict[int, tuple[str, str]],
                     lo: int, hi: int) -> list[PayloadBatch] | None:
    """The wanted messages of one decompressed chunk located through the chunk's MessageIndex records
    (log time, offset per message; vectorised), or None when an index disagrees with the chunk."""
    raw = np.frombuffer(body, dtype=np.uint8)
    out = []
    for cid, (topic, msgtype) in channels.items():
        if cid not in index_offsets:
            continue
        f.seek(index_offsets[cid])
        head = f.read(15)
        if len(head) != 15:
            return None
        op, length, index_cid, nbytes = _INDEX_HEADER.unpack(head)
        if op != _INDEX_OP or index_cid != cid or nbytes % 16 or nbytes + 6 != length:
            return None
        pairs = np.frombuffer(f.read(nbytes), dtype='<u8')
        if pairs.size * 8 != nbytes:
            return None
        log = pairs[0::2].astype(np.int64)
        offset = pairs[1::2].astype(np.int64)
        keep = (log >= lo) & (log < hi)
        log, offset = log[keep], offset[keep]
        if offset.size == 0:
            continue
        if offset.max() + 9 + _MESSAGE_FIXED > raw.size:
            return None
        head_rows = raw[offset[:, None] + np.arange(9 + 2 + 4 + 8)]
        sizes = np.ascontiguousarray(head_rows[:, 1:9]).view('<u8')[:, 0].astype(np.int64) - _MESSAGE_FIXED
        if not (np.all(head_rows[:, 0] == _MESSAGE_OP) and np.all(sizes >= 0)
                and np.all(np.ascontiguousarray(head_rows[:, 9:11]).view('<u2')[:, 0] == cid)
                and np.all(np.ascontiguousarray(head_rows[:, 15:23]).view('<u8')[:, 0].astype(np.int64) == log)
                and np.all(offset + 9 + _MESSAGE_FIXED + sizes <= raw.size)):
            return None
        out.append(_batch(topic, msgtype, log, offset + 9 + _MESSAGE_FIXED, sizes, body, raw))
    return out


def _batch(topic: str, msgtype: str, log: np.ndarray, first: np.ndarray, size: np.ndarray, body: bytes,
           raw: np.ndarray) -> PayloadBatch:
    """The batch of payloads ``body[first:first + size]``, sorted by log time (stable)."""
    order = np.argsort(log, kind='stable')
    log, first, size = log[order], first[order], size[order]
    if np.all(size == size[0]):
        payloads: np.ndarray | list[bytes] = raw[first[:, None] + np.arange(int(size[0]))]
    else:
        payloads = [body[a:a + b] for a, b in zip(first.tolist(), size.tolist(), strict=True)]
    return PayloadBatch(topic, msgtype, log, payloads)


def _chunk_batches(body: bytes, channels: dict[int, tuple[str, str]], lo: int, hi: int
                   ) -> Iterator[PayloadBatch]:
    """The wanted messages of one decompressed chunk, found by walking its records (no usable index)."""
    starts: dict[int, list[int]] = {cid: [] for cid in channels}
    sizes: dict[int, list[int]] = {cid: [] for cid in channels}
    logs: dict[int, list[int]] = {cid: [] for cid in channels}
    unpack_message, unpack_record = _MESSAGE_HEADER.unpack_from, _RECORD_HEADER.unpack_from
    end, pos = len(body), 0
    while pos < end:
        op, length = unpack_record(body, pos)
        if op == _MESSAGE_OP:
            _, _, cid, _, log = unpack_message(body, pos)
            if cid in starts and lo <= log < hi:
                starts[cid].append(pos + 9 + _MESSAGE_FIXED)
                sizes[cid].append(length - _MESSAGE_FIXED)
                logs[cid].append(log)
        pos += 9 + length
    raw = np.frombuffer(body, dtype=np.uint8)
    for cid, (topic, msgtype) in channels.items():
        if starts[cid]:
            yield _batch(topic, msgtype, np.array(logs[cid], dtype=np.int64), np.array(starts[cid], dtype=np.int64),
                         np.array(sizes[cid], dtype=np.int64), body, raw)


def _sqlite_batches(path: Path, topics: list[str], lo: int, hi: int, block: int) -> Iterator[PayloadBatch] | None:
    try:
        conn = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
        rows = conn.execute('SELECT id, name, type FROM topics').fetchall()
    except sqlite3.Error:
        return None
    available = {str(name) for _, name, _ in rows}
    wanted = {resolve_topic(t, available) for t in topics}
    channels = {int(tid): (str(name), str(msgtype)) for tid, name, msgtype in rows if name in wanted}

    def batches() -> Iterator[PayloadBatch]:
        try:
            marks = ','.join('?' * len(channels))
            cursor = conn.execute(f'SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) '
                                  'AND timestamp >= ? AND timestamp < ? ORDER BY timestamp, id',
                                  (*channels, lo, hi))
            while rows := cursor.fetchmany(block):
                ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
                log = np.fromiter((r[1] for r in rows), dtype=np.int64, count=len(rows))
                for cid, (topic, msgtype) in channels.items():
                    pick = np.flatnonzero(ids == cid)
                    if pick.size:
                        yield PayloadBatch(topic, msgtype, log[pick], [rows[i][2] for i in pick.tolist()])
        except sqlite3.Error as err:         # a damage the record check did not see: one line, exit 2
            raise BagCorruptError(str(path), f'sqlite3 database corrupted while reading: {err}') from None
        finally:
            conn.close()

    return batches() if channels else iter(())
