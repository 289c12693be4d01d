"""Recording rosbag2 bags (sqlite3 and mcap), atomically: :class:`BagRecorder`.

``BagRecorder(path).write_message(topic, msg)`` … ``close()``; no rclpy is needed unless rclpy messages
are passed. The bag is built in a temporary sibling directory (:func:`vbi_twin.atomic.atomic_directory`)
and appears at its path only when closed.
"""

from __future__ import annotations

import contextlib
import os
from collections import defaultdict
from collections.abc import Sequence
from contextlib import ExitStack
from io import BytesIO
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from vbi_twin.atomic import atomic_directory

from .cdr import TYPESTORE
from .errors import BagError
from .topics import STORAGES, absolute_topic, normalise_msgtype

__all__ = ['BagRecorder', 'rclpy_msgtype']


def rclpy_msgtype(msg: Any) -> str:
    """rosbag2 type name (``sensor_msgs/msg/Imu``) of an rclpy (or rosbags) message object."""
    if hasattr(msg, '__msgtype__'):
        return normalise_msgtype(str(msg.__msgtype__))
    package = type(msg).__module__.split('.')[0]
    return f'{package}/msg/{type(msg).__name__}'


class _AbortedError(Exception):
    """Passed to the atomic directory to discard the bag being written."""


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
            raise BagError(str(out), f'storage {storage!r} not supported; allowed: {", ".join(STORAGES)}')
        self.out = Path(out)
        self.storage = storage
        self.overwrite = overwrite
        self.custom_data = dict(custom_data or {})
        self.compress = compress
        self._stack: ExitStack | None = None
        self._staging: Path | None = None       # the temporary directory that becomes ``out``
        self._writer: Writer | None = None
        self._connections: dict[tuple[str, str], Any] = {}
        self._closed = False
        self._last_ns = 0
        self.count = 0

    def open(self) -> BagRecorder:
        """Create the temporary bag; returns self."""
        if self._closed or self._writer is not None:
            raise BagError(str(self.out), f'BagRecorder already {"closed" if self._closed else "open"}')
        stack = ExitStack()
        try:
            staging = stack.enter_context(atomic_directory(self.out, overwrite=self.overwrite))
        except FileExistsError:
            raise BagError(str(self.out), 'output exists; choose another path or overwrite') from None
        plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
        # rosbags creates the bag directory itself and names the storage file after it: write into a
        # subdirectory named like ``out``, whose files move up into the staging directory on close
        writer = Writer(staging / self.out.name, version=9, storage_plugin=plugin)
        try:
            if self.compress:
                from rosbags.rosbag2 import CompressionFormat, CompressionMode
                writer.set_compression(CompressionMode.STORAGE if self.storage == 'mcap'
                                       else CompressionMode.MESSAGE, CompressionFormat.ZSTD)
            for key, value in self.custom_data.items():
                writer.set_custom_data(key, value)
            writer.open()
        except BaseException:
            stack.__exit__(_AbortedError, _AbortedError(), None)
            raise
        self._stack, self._staging, self._writer = stack, staging, writer
        return self

    def _connection(self, topic: str, msgtype: str, qos: Sequence[Qos] = ()) -> Any:
        key = (absolute_topic(topic), normalise_msgtype(msgtype))
        conn = self._connections.get(key)
        if conn is None:
            if self._writer is None:
                if self._closed:
                    raise BagError(str(self.out), 'BagRecorder closed')
                self.open()
            assert self._writer is not None
            if key[1] not in TYPESTORE.types:
                raise BagError(key[0], f'message type {msgtype!r} unknown to the ROS 2 Jazzy type store')
            conn = self._writer.add_connection(key[0], key[1], typestore=TYPESTORE, offered_qos_profiles=tuple(qos))
            self._connections[key] = conn
        return conn

    def write(self, topic: str, msgtype: str, t_ns: int, payload: Any, qos: Sequence[Qos] = ()) -> None:
        """Write one message at log time ``t_ns`` (int ns); ``qos``: the publisher's QoS profiles, stored in the
        metadata (``offered_qos_profiles``) with the topic's first message."""
        if self._closed:
            raise BagError(str(self.out), 'BagRecorder closed')
        conn = self._connection(topic, msgtype, qos)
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

    def write_many(self, topic: str, msgtype: str, stamps_ns: Any, payloads: Any) -> None:
        """Write pre-serialised messages of one topic (stamps int ns, payloads CDR bytes)."""
        if self._closed:
            raise BagError(str(self.out), 'BagRecorder closed')
        conn = self._connection(topic, msgtype)
        assert self._writer is not None
        for stamp, data in zip(stamps_ns, payloads, strict=True):
            self._writer.write(conn, int(stamp), data)
            self.count += 1

    def write_rows(self, parts: Sequence[tuple[str, str, Any, Any]]) -> None:
        """Write pre-serialised messages of several topics, merged by log time: ``parts`` are (topic, msgtype,
        stamps_ns (n,) int ns, rows (n, size) uint8 CDR, one message a row), e.g. from
        ``cdr.encode_imu_rows``. The bag is the one :meth:`write` would make message by message in that
        order (stable on equal stamps: earlier parts first), written block-wise: an mcap chunk's message
        records are assembled with numpy (``_McapRows``), sqlite3 inserts with one ``executemany``."""
        import numpy as np

        if self._closed:
            raise BagError(str(self.out), 'BagRecorder closed')
        stamps = [np.asarray(st, np.int64).reshape(-1) for _, _, st, _ in parts]
        rows = [np.ascontiguousarray(r, np.uint8) for _, _, _, r in parts]
        for (topic, _, _, _), st, r in zip(parts, stamps, rows, strict=True):
            if r.ndim != 2 or r.shape[0] != st.size:
                raise ValueError(f'{topic}: rows must be (n, size) with n = {st.size} stamps, got {r.shape}')
        all_stamps = np.concatenate(stamps) if stamps else np.zeros(0, np.int64)
        part = np.concatenate([np.full(st.size, i) for i, st in enumerate(stamps)]) if stamps else all_stamps
        index = np.concatenate([np.arange(st.size) for st in stamps]) if stamps else all_stamps
        order = np.argsort(all_stamps, kind='stable')
        all_stamps, part, index = all_stamps[order], part[order], index[order]
        # a topic met for the first time gets its connection just before its first message, as message-by-
        # message writing gives it (mcap: the channel record sits there in the chunk); the messages between
        # are written at once; a topic without a message here is registered at the end
        present, first_at = np.unique(part, return_index=True)
        conns: list[Any] = [None] * len(parts)
        cuts: list[tuple[int, int]] = []
        for i, at in sorted(zip(present.tolist(), first_at.tolist(), strict=True), key=lambda c: c[1]):
            if (absolute_topic(parts[i][0]), normalise_msgtype(parts[i][1])) in self._connections:
                conns[i] = self._connection(parts[i][0], parts[i][1])
            else:
                cuts.append((at, i))
        lo = 0
        for at, i in [*cuts, (all_stamps.size, -1)]:
            if at > lo:
                self._write_segment([c.id if c is not None else -1 for c in conns], all_stamps[lo:at], part[lo:at],
                                    index[lo:at], rows, conns)
            if i >= 0:
                conns[i] = self._connection(parts[i][0], parts[i][1])
            lo = at
        for i, (topic, msgtype, _, _) in enumerate(parts):
            if conns[i] is None:
                conns[i] = self._connection(topic, msgtype)

    def _write_segment(self, channel_ids: list[int], stamps: Any, part: Any, index: Any, rows: Sequence[Any],
                       conns: list[Any]) -> None:
        """Messages (stamps, which part, row index) of ``write_rows``, all of topics already connected."""
        import numpy as np

        writer = self._writer
        assert writer is not None
        storage = writer.storage
        if writer.compression_mode.name != 'MESSAGE' and _McapRows.fits(storage):
            _McapRows(storage).write(channel_ids, stamps, part, index, rows)
        elif writer.compression_mode.name != 'MESSAGE' and hasattr(storage, 'cursor'):
            ids = np.asarray(channel_ids)[part].tolist()
            blobs = [rows[p][i].tobytes() for p, i in zip(part.tolist(), index.tolist(), strict=True)]
            storage.cursor.executemany('INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)',
                                       zip(ids, stamps.tolist(), blobs, strict=True))
        else:                                   # compressed messages: rosbags' own path
            for p, i, stamp in zip(part.tolist(), index.tolist(), stamps.tolist(), strict=True):
                writer.write(conns[p], stamp, rows[p][i].tobytes())
            self.count += stamps.size
            self._last_ns = int(stamps[-1])
            return
        for p in np.unique(part).tolist():      # what rosbags' Writer.write keeps per message
            writer.counts[channel_ids[p]] += int(np.count_nonzero(part == p))
        writer.min_timestamp = min(writer.min_timestamp, int(stamps[0]))
        writer.max_timestamp = max(writer.max_timestamp, int(stamps.max()))
        self.count += stamps.size
        self._last_ns = int(stamps[-1])

    def close(self) -> Path:
        """Finish the bag (an empty one if nothing was written) and move it to ``out``; returns ``out``."""
        if self._closed:
            raise BagError(str(self.out), 'BagRecorder already closed')
        if self._writer is None:
            self.open()
        assert self._writer is not None and self._stack is not None and self._staging is not None
        try:
            self._writer.close()
        except (WriterError, OSError) as err:
            self.abort()
            raise BagError(str(self.out), f'could not finish bag: {err}') from err
        self._writer = None
        built = self._staging / self.out.name
        for item in built.iterdir():
            os.replace(item, self._staging / item.name)
        built.rmdir()
        self._closed = True
        stack, self._stack, self._staging = self._stack, None, None
        stack.close()                          # renames the staging directory to ``out``
        return self.out

    def abort(self) -> None:
        """Discard the bag being written."""
        self._closed = True
        if self._writer is not None:
            with contextlib.suppress(Exception):  # best effort on an already failing path
                self._writer.abort()
            self._writer = None
        if self._stack is not None:
            stack, self._stack, self._staging = self._stack, None, None
            with contextlib.suppress(_AbortedError):
                stack.__exit__(_AbortedError, _AbortedError(), None)

    def __enter__(self) -> BagRecorder:
        return self.open()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class _McapRows:
    """Message records of rosbags' mcap writer (rosbags 0.11: ``McapWriter.write``) assembled with numpy,
    chunk by chunk: the same bytes, chunk boundaries (a chunk is closed after the message that takes it past
    ``CHUNK_BYTES``), message indexes and statistics as one ``write`` per message."""

    CHUNK_BYTES = 2**20
    HEADER = 31                 # opcode u8, record length u64, channel u16, sequence u32, log and publish time u64

    def __init__(self, storage: Any) -> None:
        self.storage = storage

    @staticmethod
    def fits(storage: Any) -> bool:
        """Whether ``storage`` is the mcap writer whose state this class keeps up to date."""
        return type(storage).__name__ == 'McapWriter' and all(
            hasattr(storage, a) for a in ('chunk', 'chunks', 'bio', 'compressor', 'compression', 'channel_stats',
                                          'message_start_time', 'message_end_time'))

    def write(self, channel_ids: Sequence[int], stamps: Any, part: Any, index: Any, rows: Sequence[Any]) -> None:
        import numpy as np

        st = self.storage
        sizes = np.array([r.shape[1] for r in rows], np.int64)[part] + self.HEADER
        cids = np.asarray(channel_ids, np.int64)[part]
        header = np.zeros(stamps.size, np.dtype([('op', 'u1'), ('length', '<u8'), ('channel', '<u2'),
                                                 ('sequence', '<u4'), ('log', '<u8'), ('publish', '<u8')]))
        header['op'], header['length'], header['channel'] = 0x05, sizes - 1 - 8, cids
        header['log'] = header['publish'] = stamps
        head = header.view(np.uint8).reshape(-1, self.HEADER)
        lo = 0
        while lo < stamps.size:
            start = st.chunk.bio.tell()
            ends = start + np.cumsum(sizes[lo:lo + self.CHUNK_BYTES // self.HEADER + 1])   # enough to fill it
            over = np.flatnonzero(ends > self.CHUNK_BYTES)
            hi = lo + (int(over[0]) + 1 if over.size else ends.size)   # the message that fills the chunk ends it
            offsets = np.concatenate([[start], ends[:hi - lo - 1]])
            pieces: list[Any] = [None] * (hi - lo)      # each message's record, a view of its part's records
            for p in np.unique(part[lo:hi]).tolist():
                sel = np.flatnonzero(part[lo:hi] == p)
                width = self.HEADER + rows[p].shape[1]
                records = memoryview(np.concatenate([head[lo + sel], rows[p][index[lo + sel]]], axis=1).tobytes())
                for j, at in enumerate(sel.tolist()):
                    pieces[at] = records[j * width:(j + 1) * width]
            st.chunk.bio.write(b''.join(pieces))
            seg = stamps[lo:hi]
            first, last = int(seg.min()), int(seg.max())
            st.message_start_time = min(first, st.message_start_time)
            st.message_end_time = max(last, st.message_end_time)
            st.chunk.message_start_time = min(first, st.chunk.message_start_time)
            st.chunk.message_end_time = max(last, st.chunk.message_end_time)
            present, first_at = np.unique(cids[lo:hi], return_index=True)
            for cid in present[np.argsort(first_at)].tolist():      # the chunk's index in first-message order
                sel = np.flatnonzero(cids[lo:hi] == cid)
                st.channel_stats[cid] += sel.size
                st.chunk.msgs[cid].extend(zip(seg[sel].tolist(), offsets[sel].tolist(), strict=True))
            if st.chunk.bio.tell() > self.CHUNK_BYTES:
                self.close_chunk()
            lo = hi

    def close_chunk(self) -> None:
        """``McapWriter.close_chunk`` with its per-message index written by numpy: the same records (chunk,
        one message index per channel, the chunk index kept for the summary)."""
        import numpy as np
        from rosbags.rosbag2.storage_mcap import PendingChunk, write_record, write_string, write_uint32, write_uint64

        st = self.storage
        chunk = st.chunk
        rec = BytesIO()
        write_uint64(rec, chunk.message_start_time)
        write_uint64(rec, chunk.message_end_time)
        write_uint64(rec, chunk.bio.tell())
        write_uint32(rec, 0)
        compressed = st.compressor(chunk.bio.getvalue())
        write_string(rec, st.compression)
        write_uint64(rec, len(compressed))
        rec.write(compressed)
        chunk_start = st.bio.tell()
        write_record(st.bio, 0x06, rec)
        chunk_end = st.bio.tell()
        offsets: list[tuple[int, int]] = []
        for cid, msgs in chunk.msgs.items():
            offsets.append((cid, st.bio.tell()))
            rec = BytesIO()
            rec.write(int(cid).to_bytes(2, 'little'))
            rec.write((len(msgs) * 16).to_bytes(4, 'little'))
            rec.write(np.array(msgs, '<u8').reshape(-1, 2).tobytes())
            write_record(st.bio, 0x07, rec)
        rec = BytesIO()
        write_uint64(rec, chunk.message_start_time)
        write_uint64(rec, chunk.message_end_time)
        write_uint64(rec, chunk_start)
        write_uint64(rec, chunk_end - chunk_start)
        write_uint32(rec, len(offsets) * 10)
        for cid, offset in offsets:
            rec.write(int(cid).to_bytes(2, 'little'))
            write_uint64(rec, offset)
        write_uint64(rec, st.bio.tell() - chunk_end)
        write_string(rec, st.compression)
        write_uint64(rec, len(compressed))
        write_uint64(rec, chunk.bio.tell())
        st.chunks.append(rec)
        st.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
