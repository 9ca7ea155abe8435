"""The recorder's MCAP file writer: the file layout of the MCAP spec written with mcap's public record classes, and
a chunk builder that queues messages as Python tuples and packs a chunk's records in one compiled pass.

``McapWriter`` writes what ``mcap.writer.Writer(stream, chunk_size=..., compression=CompressionType.ZSTD)`` writes
with its other options at their defaults (every index, repeated schemas and channels, statistics, summary offsets,
CRCs; no data-section CRC), record for record and byte for byte at the same zstd level
(``tests/test_recorder.py`` writes the same run through both and compares the files): the magic and Header; the
Metadata and Attachment records where they are added; Schema and Channel records inside the open chunk; each
closed chunk as a zstd Chunk record followed by its Message Index records; at the end DataEnd, the summary section
(Schema, Channel, Statistics, Chunk Index, Attachment Index and Metadata Index groups, then Summary Offsets) and the
Footer with the summary CRC. Records come from ``mcap.records`` (written through ``mcap.data_stream.RecordBuilder``)
except the three per-message and per-chunk ones, which are packed here to the same bytes: Message and Message Index
(compiled, ``pack_messages``/``pack_index``), Chunk and Chunk Index (one ``struct`` call each). What changes is the
cost: per message one ``list.append`` of ``(channel id, sequence, log time, publish time, data)`` instead of a
``Message`` object, a ``struct`` call and two buffer writes; one reused zstd compressor (at ``ZSTD_LEVEL``) instead
of a new one per chunk; Chunk Index records kept packed and spilled to a temporary file in a long run; the summary
written group by group, never built whole in memory; and, ``threaded``, chunks compressed and written on a writer
thread.

Records (MCAP spec, all integers little-endian): Message = opcode 0x05, u64 record length, u16 channel id,
u32 sequence, u64 log time, u64 publish time, data; Message Index = opcode 0x07, u64 record length, u16 channel id,
u32 byte length of the (u64 log time, u64 offset) pairs, the pairs in the order the messages were added; Chunk =
opcode 0x06, u64 length, u64 start and end time, u64 uncompressed size, u32 uncompressed CRC, compression string,
u64 data length, data; Chunk Index = opcode 0x08, u64 length, u64 start and end time, u64 chunk offset and length,
the (u16 channel id, u64 offset) of each Message Index, u64 message index length, compression string, u64
compressed and uncompressed size.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
from llvmlite import ir
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, DataEnd, Footer, Header, Metadata, MetadataIndex,
                          Schema, Statistics, SummaryOffset)
from numba import njit, types
from numba.extending import intrinsic

from gse.recording.logread import MCAP_MAGIC

MESSAGE_HEAD = 31  # bytes of a Message record before its data
_EMPTY = np.zeros(0, dtype=np.uint8)


@intrinsic
def load8(typingctx, arr, idx):
    """The 8 bytes ``arr[idx:idx+8]`` as one little-endian u64 (an unaligned load; no bounds check)."""
    sig = types.uint64(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), ir.IntType(64).as_pointer())
        return builder.load(ptr, align=1)
    return sig, codegen


@intrinsic
def store8(typingctx, arr, idx, val):
    """Store the u64 ``val`` at ``arr[idx:idx+8]``, little-endian (an unaligned store; no bounds check)."""
    sig = types.void(arr, idx, val)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), ir.IntType(64).as_pointer())
        builder.store(args[2], ptr, align=1)
        return context.get_dummy_value()
    return sig, codegen


@njit(cache=True, inline="always")
def _put(out, p, value, nbytes):
    for k in range(nbytes):
        out[p + k] = (value >> (8 * k)) & 0xFF


@njit(cache=True)
def _put_message(out, p, cid, seq, log, pub, src, q, ln):
    """One Message record at ``out[p:]``: header (channel ``cid``, ``seq``, ``log``/``pub`` times) and the ``ln``
    data bytes ``src[q:q+ln]``, copied 8 at a time where ``src`` has the bytes (a slice assignment costs ~7 ns a
    byte); writes up to 7 bytes past the record, which ``out`` must have as slack. Returns the record's end."""
    out[p] = 0x05
    _put(out, p + 1, np.int64(22) + ln, 8)
    _put(out, p + 9, np.int64(cid), 2)
    _put(out, p + 11, np.int64(seq), 4)
    _put(out, p + 15, np.int64(log), 8)
    _put(out, p + 23, np.int64(pub), 8)
    h = p + MESSAGE_HEAD
    nd = src.shape[0]
    k = 0
    while k + 8 <= ln or (k < ln and q + k + 8 <= nd):
        store8(out, h + k, load8(src, q + k))
        k += 8
    while k < ln:  # the last bytes of ``src``
        out[h + k] = src[q + k]
        k += 1
    return h + ln


@njit(cache=True)
def pack_messages(cids, seqs, logs, pubs, lens, data, base):
    """Message records (u8) and each one's offset (``base`` + position), from ``cids`` u16 channel ids,
    ``seqs`` sequence numbers, ``logs``/``pubs`` times (ns, ≥ 0), ``lens`` data lengths and ``data`` the
    messages' data concatenated (u8)."""
    n = cids.shape[0]
    total = 0
    for i in range(n):
        total += MESSAGE_HEAD + lens[i]
    out = np.empty(total + 8, dtype=np.uint8)  # 8 bytes of slack for the word copies
    offsets = np.empty(n, dtype=np.int64)
    p = 0
    q = 0
    for i in range(n):
        offsets[i] = base + p
        p = _put_message(out, p, cids[i], seqs[i], logs[i], pubs[i], data, q, lens[i])
        q += lens[i]
    return out[:total], offsets


@njit(cache=True)
def pack_parts(cids, seqs, logs, pubs, datas, offs, which, row, base):
    """``pack_messages`` of messages that are rows of rendered parts: message j's data is
    ``datas[w][offs[w][r]:offs[w][r + 1]]`` with ``w = which[j]``, ``r = row[j]`` (``datas``/``offs`` tuples of
    u8 / int64 arrays, ``gse.recording.block_record`` parts) — the records straight from the parts, with no copy of the
    messages in between. Returns (records u8, offsets int64)."""
    n = cids.shape[0]
    total = 0
    for i in range(n):
        o = offs[which[i]]
        total += MESSAGE_HEAD + o[row[i] + 1] - o[row[i]]
    out = np.empty(total + 8, dtype=np.uint8)
    offsets = np.empty(n, dtype=np.int64)
    p = 0
    for i in range(n):
        o = offs[which[i]]
        q = o[row[i]]
        offsets[i] = base + p
        p = _put_message(out, p, cids[i], seqs[i], logs[i], pubs[i], datas[which[i]], q, o[row[i] + 1] - q)
    return out[:total], offsets


@njit(cache=True)
def pack_index(cids, logs, offsets):
    """The Message Index records of a chunk's messages: ``(index, order, starts)`` — the records of every channel
    in order of first appearance (u8), those channel ids, and where each channel's record starts in ``index``
    (one more entry: the end)."""
    n = cids.shape[0]
    top = 0
    for i in range(n):
        if cids[i] > top:
            top = cids[i]
    count = np.zeros(top + 1, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        c = cids[i]
        if count[c] == 0:
            order[m] = c
            m += 1
        count[c] += 1
    starts = np.empty(m + 1, dtype=np.int64)
    size = 0
    for j in range(m):
        starts[j] = size
        size += 15 + 16 * count[order[j]]
    starts[m] = size
    index = np.empty(size, dtype=np.uint8)
    fill = np.empty(top + 1, dtype=np.int64)  # next pair position per channel
    for j in range(m):
        c = order[j]
        s = starts[j]
        k = count[c]
        index[s] = 0x07
        _put(index, s + 1, np.int64(6) + 16 * k, 8)
        _put(index, s + 9, c, 2)
        _put(index, s + 11, 16 * k, 4)
        fill[c] = s + 15
    for i in range(n):
        c = cids[i]
        f = fill[c]
        _put(index, f, np.int64(logs[i]), 8)
        _put(index, f + 8, offsets[i], 8)
        fill[c] = f + 16
    return index, order[:m].copy(), starts


@njit(cache=True)
def _span(logs, lens):
    """``(min log, max log, total length)`` of messages (``logs`` u64, ``lens`` i64, not empty); total -1 if a
    length is negative."""
    t0 = logs[0]
    t1 = logs[0]
    total = 0
    bad = False
    for i in range(logs.shape[0]):
        t = logs[i]
        if t < t0:
            t0 = t
        if t > t1:
            t1 = t
        ln = lens[i]
        if ln < 0:
            bad = True
        total += ln
    return int(t0), int(t1), -1 if bad else total



class BatchChunkBuilder:
    """The open chunk: its Schema and Channel records (written by mcap's record classes), its messages queued as
    tuples (``queue``: ``(channel id, sequence, log time, publish time, data)``; callers may append directly) or
    given as arrays (``add_packed``, ``add_parts``), packed onto the chunk's records in order with
    ``pack_messages`` (before a Schema or Channel record and at ``end``); ``end`` gives the chunk's records and
    builds its Message Index records with ``pack_index``."""

    def __init__(self) -> None:
        self.records = RecordBuilder()  # the chunk's records so far (packed messages, schemas, channels)
        self.queue: list = []
        self._packed: list = []  # (channel ids, log times, offsets) of the messages packed so far in this chunk
        self._n_packed = 0
        self.message_start_time = 0
        self.message_end_time = 0
        #: after ``end``: the Message Index records of every channel of the chunk, in order of its first message (u8),
        #: those channel ids, where each one's record starts in ``index`` (one more entry: the end), its messages
        self.index = _EMPTY
        self.order: list[int] = []
        self.starts: list[int] = [0]
        self.counts: list[int] = []

    @property
    def count(self) -> int:
        """Bytes of the chunk's records so far (what mcap's writer compares with ``chunk_size``)."""
        return self.records.count + sum(MESSAGE_HEAD + len(m[4]) for m in self.queue)

    @property
    def num_messages(self) -> int:
        return self._n_packed + len(self.queue)

    def add_record(self, record) -> None:
        """A Schema or Channel record (``mcap.records``) at this point of the chunk."""
        self._pack_queue()
        record.write(self.records)

    def _pack_queue(self) -> None:
        """Pack the queued messages onto the chunk's records (before a Schema or Channel record, and at the end)."""
        q = self.queue
        if not q:
            return
        cids, seqs, logs, pubs, datas = zip(*q)
        cid = np.array(cids, dtype=np.uint16)
        log = np.array(logs, dtype=np.uint64)
        lens = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
        data = np.frombuffer(b"".join(datas), dtype=np.uint8) if lens.sum() else _EMPTY
        records, offsets = pack_messages(cid, np.array(seqs, dtype=np.uint32), log, np.array(pubs, dtype=np.uint64),
                                         lens, data, self.records.count)
        self._took(records, offsets, cid, log, min(logs), max(logs))
        q.clear()

    def add_packed(self, cids, seqs, logs, pubs, data, lens) -> None:
        """Add messages given as arrays — ``cids`` u16 channel ids, ``seqs`` u32 sequence numbers, ``logs``/``pubs``
        u64 times (ns), ``data`` u8 the messages' data concatenated (exactly ``lens.sum()`` bytes), ``lens`` i64 —
        with the effect of appending their tuples to ``queue`` and packing it: the queued tuples are packed first,
        then these messages, in order, onto the chunk's records (``pack_messages``). The channel ids and log times
        are copied (the chunk's message indexes are built from them at ``end()``)."""
        cid = np.array(cids, dtype=np.uint16)  # copies
        if cid.ndim != 1:
            raise ValueError("add_packed: cids must be 1-D")
        n = cid.shape[0]
        if n == 0:
            return
        log = np.array(logs, dtype=np.uint64)
        seq = np.ascontiguousarray(seqs, dtype=np.uint32)
        pub = np.ascontiguousarray(pubs, dtype=np.uint64)
        ln = np.ascontiguousarray(lens, dtype=np.int64)
        buf = np.ascontiguousarray(data, dtype=np.uint8)
        if not (cid.ndim == log.ndim == seq.ndim == pub.ndim == ln.ndim == buf.ndim == 1
                and n == log.shape[0] == seq.shape[0] == pub.shape[0] == ln.shape[0]):
            raise ValueError("add_packed: cids, seqs, logs, pubs and lens must be 1-D of the same length")
        t0, t1, size = _span(log, ln)
        if size != buf.shape[0]:
            raise ValueError("add_packed: data must be exactly the messages' bytes (len(data) == lens.sum())")
        self._pack_queue()
        records, offsets = pack_messages(cid, seq, log, pub, ln, buf, self.records.count)
        self._took(records, offsets, cid, log, t0, t1)

    def add_parts(self, cids, seqs, logs, pubs, lens, datas, offs, which, row) -> None:
        """``add_packed`` of messages that are rows of rendered parts (``pack_parts``): no copy of their data
        first. ``lens`` their data lengths (i64), the rest as ``pack_parts`` takes them."""
        n = cids.shape[0]
        if n == 0:
            return
        cid = np.array(cids, dtype=np.uint16)  # copies (the chunk's message indexes are built from them)
        log = np.array(logs, dtype=np.uint64)
        t0, t1, _ = _span(log, np.ascontiguousarray(lens, dtype=np.int64))
        self._pack_queue()
        records, offsets = pack_parts(cid, np.ascontiguousarray(seqs, dtype=np.uint32), log,
                                      np.ascontiguousarray(pubs, dtype=np.uint64), datas, offs,
                                      np.ascontiguousarray(which, dtype=np.int64),
                                      np.ascontiguousarray(row, dtype=np.int64), self.records.count)
        self._took(records, offsets, cid, log, t0, t1)

    def _took(self, records, offsets, cid, log, t0, t1) -> None:
        """Packed records of messages (channel ids ``cid``, log times ``log`` spanning ``t0..t1``) onto the chunk."""
        self.records.write(records)
        self._packed.append((cid, log, offsets))
        if self._n_packed == 0 or t0 < self.message_start_time:
            self.message_start_time = t0
        if self._n_packed == 0 or t1 > self.message_end_time:
            self.message_end_time = t1
        self._n_packed += cid.shape[0]

    def end(self) -> bytes:
        """The chunk's records (uncompressed); ``index``, ``order``, ``starts`` and ``counts`` describe its
        Message Index records. ``reset`` before the next chunk."""
        self._pack_queue()
        if self._packed:
            parts = self._packed
            cid, log, offsets = (np.concatenate(x) for x in zip(*parts)) if len(parts) > 1 else parts[0]
            self.index, order, starts = pack_index(cid, log, offsets)
            self.order = order.tolist()
            self.starts = starts.tolist()
            self.counts = np.bincount(cid)[order].tolist()
        return self.records.end()

    def reset(self) -> None:
        self.queue.clear()  # in place: the recorder holds this list
        self._packed = []
        self._n_packed = 0
        self.index, self.order, self.starts, self.counts = _EMPTY, [], [0], []
        self.message_start_time = 0
        self.message_end_time = 0


#: zstd level of the chunks: level 1 compresses the station's JSON as well as zstd's default level 3 (ratio 3.23
#: both on the 1-h static run) in 45 % of the time (bench/recorder_floor.py); any level decodes with any zstd reader.
ZSTD_LEVEL = 1

_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")  # opcode, length, start, end, uncompressed size, crc, "zstd", data length
_CHUNK_HEAD_SIZE = _CHUNK_HEAD.size  # 53
_INDEX_HEAD = struct.Struct("<BQQQQQI")  # opcode, length, start, end, chunk offset, chunk length, offsets' length
_INDEX_TAIL = struct.Struct("<QI4sQQ")  # message index length, "zstd", compressed size, uncompressed size
_INDEX_OFFSET = struct.Struct("<HQ")  # channel id, message index offset


class PackedChunkIndexes:
    """The Chunk Index records of every closed chunk, already packed (the bytes ``ChunkIndex.write`` gives).

    About 230 bytes a one-second chunk — 20 MB a day — so past ``spill_bytes`` they go to an anonymous temporary
    file (deleted when closed) and memory stays flat however long a run is; ``McapWriter.finish`` copies them from
    there to the summary section without holding them in memory."""

    __slots__ = ("data", "_spill", "_spill_bytes")

    def __init__(self, spill_bytes: int = 1 << 20) -> None:
        self.data = bytearray()  # records not yet spilled
        self._spill = None
        self._spill_bytes = spill_bytes

    @property
    def spilled(self) -> bool:
        """True while some records are in the temporary file."""
        return self._spill is not None

    def add(self, record: bytes) -> None:
        self.data += record
        if len(self.data) >= self._spill_bytes:
            if self._spill is None:
                import tempfile

                self._spill = tempfile.TemporaryFile(prefix="gse-chunk-index-")
            self._spill.write(self.data)
            self.data = bytearray()

    def pieces(self, block: int = 1 << 20):
        """The records in order, in pieces of at most ``block`` bytes (spilled ones first)."""
        if self._spill is not None:
            self._spill.flush()
            self._spill.seek(0)
            while True:
                piece = self._spill.read(block)
                if not piece:
                    break
                yield piece
        if self.data:
            yield bytes(self.data)

    def close(self) -> None:
        """Remove the temporary file; idempotent."""
        if self._spill is not None:
            self._spill.close()
            self._spill = None


class McapWriter:
    """Writes an MCAP file to ``stream`` (binary, seekable position: ``tell``) as mcap's ``Writer`` with zstd chunks
    of ``chunk_size`` does (the module docstring), with the same methods for what the recorder uses — ``start``,
    ``add_metadata``, ``add_attachment``, ``register_schema``, ``register_channel``, ``flush``, ``finish`` — and the
    fast path for messages: ``queue`` (append ``(channel id, sequence, log time, publish time, data)`` tuples; the
    caller keeps the chunk-size rule, ``close_chunk`` when ``chunk_bytes`` passes ``chunk_size``, as
    ``Writer.add_message`` does), ``add_packed`` and ``add_parts`` (arrays), ``close_chunk`` and ``flush``.

    ``level``: zstd level of the chunks (default ``ZSTD_LEVEL``; mcap's writer uses zstd's default, 3).
    ``threaded``: compression and writing of each closed chunk happen on one writer thread, chunk after chunk, while
    the caller goes on (zstd releases the GIL; at most two closed chunks wait); every other record waits for it
    (``drain``), so the file is the same byte for byte. With one-second chunks and the per-item station holding the
    GIL this cost more than it saved (18.7k against 20.2k msg/s, 2026-12-15); a recorded file's run has 60-s / 1 MiB
    chunks and a compiled station, and uses it (docs/performance.md). ``stop`` (after ``finish``, or on an error)
    ends the thread and removes the chunk indexes' temporary file. Not thread-safe otherwise: one caller thread.
    """

    def __init__(self, stream, *, chunk_size: int = 1024 * 1024, level: int | None = None,
                 threaded: bool = False) -> None:
        import zstandard

        self._stream = stream
        self._rb = RecordBuilder()  # records outside chunks, written to the stream by _flush
        self._builder = BatchChunkBuilder()
        self.queue = self._builder.queue
        self.add_packed = self._builder.add_packed
        self.add_parts = self._builder.add_parts
        self._chunk_size = chunk_size
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self.statistics = Statistics(attachment_count=0, channel_count=0, channel_message_counts={}, chunk_count=0,
                                     message_count=0, message_end_time=0, message_start_time=0, metadata_count=0,
                                     schema_count=0)
        self.indexes = PackedChunkIndexes()
        self._compress = zstandard.ZstdCompressor(level=ZSTD_LEVEL if level is None else level).compress
        self._jobs = None  # threaded: the queue of closed chunks the writer thread compresses and writes, in order
        self._error: BaseException | None = None
        if threaded:
            import queue
            import threading

            self._jobs = queue.Queue(maxsize=2)
            self._thread = threading.Thread(target=self._work, name="gse-mcap-chunks", daemon=True)
            self._thread.start()

    # -- records outside chunks -----------------------------------------------------------------------------------
    def _flush(self) -> None:
        self._stream.write(self._rb.end())

    def start(self, profile: str = "", library: str = "") -> None:
        """The magic and the Header record."""
        self._stream.write(MCAP_MAGIC)
        Header(profile=profile, library=library).write(self._rb)
        self._flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record here (after every chunk closed so far) and its index."""
        self.drain()
        offset = self._stream.tell()
        self.statistics.metadata_count += 1
        Metadata(name=name, metadata=data).write(self._rb)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._rb.count, name=name))
        self._flush()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        """An Attachment record here and its index."""
        self.drain()
        offset = self._stream.tell()
        self.statistics.attachment_count += 1
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._rb)
        self._attachment_indexes.append(AttachmentIndex(offset=offset, length=self._rb.count,
                                                        create_time=create_time, log_time=log_time,
                                                        data_size=len(data), name=name, media_type=media_type))
        self._flush()

    # -- records inside chunks ------------------------------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A Schema record in the open chunk; its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self.statistics.schema_count += 1
        self._builder.add_record(schema)
        if self._builder.count > self._chunk_size:  # as Writer.register_schema
            self.close_chunk()
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """A Channel record in the open chunk; its id (1, 2, ...)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          metadata=metadata or {}, schema_id=schema_id)
        self._channels.append(channel)
        self.statistics.channel_count += 1
        self._builder.add_record(channel)
        if self._builder.count > self._chunk_size:  # as Writer.register_channel
            self.close_chunk()
        return channel.id

    @property
    def chunk_bytes(self) -> int:
        """Bytes of the open chunk's records (what mcap's writer compares with ``chunk_size``)."""
        return self._builder.count

    @property
    def chunk_messages(self) -> int:
        """Messages in the open chunk."""
        return self._builder.num_messages

    def close_chunk(self) -> None:
        """Close the open chunk (nothing if it has no message): its records, indexes and statistics now, its
        compression and writing now or, threaded, on the writer thread (in order; ``drain`` waits for them)."""
        b = self._builder
        if b.num_messages == 0:
            return
        data = b.end()
        t0, t1 = b.message_start_time, b.message_end_time
        st = self.statistics
        st.chunk_count += 1
        if st.message_count == 0 or t0 < st.message_start_time:
            st.message_start_time = t0
        if t1 > st.message_end_time:
            st.message_end_time = t1
        st.message_count += b.num_messages
        counts = st.channel_message_counts
        for c, k in zip(b.order, b.counts):
            counts[c] = counts.get(c, 0) + k
        job = (data, t0, t1, b.index, b.order, b.starts)
        b.reset()
        if self._jobs is None:
            self._write_chunk(*job)
            return
        if self._error is not None:
            self._raise()
        self._jobs.put(job)

    def flush(self) -> None:
        """Close the open chunk and flush the stream to the OS (threaded: the writer thread flushes after each
        chunk it writes), as ``Writer.flush``."""
        self.close_chunk()
        if self._jobs is None:
            self._stream.flush()

    def _write_chunk(self, data, t0, t1, index, order, starts) -> None:
        stream = self._stream
        packed = self._compress(data)
        start = stream.tell()
        chunk_length = _CHUNK_HEAD_SIZE + len(packed)
        stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, chunk_length - 9, t0, t1, len(data), zlib.crc32(data), 4, b"zstd",
                                      len(packed)))
        stream.write(packed)
        base = start + chunk_length  # the Message Index records follow the chunk
        stream.write(index)
        offsets = b"".join(_INDEX_OFFSET.pack(c, base + s) for c, s in zip(order, starts))
        k = len(offsets)
        self.indexes.add(_INDEX_HEAD.pack(Opcode.CHUNK_INDEX, 68 + k, t0, t1, start, chunk_length, k) + offsets
                         + _INDEX_TAIL.pack(len(index), 4, b"zstd", len(packed), len(data)))

    # -- threaded -------------------------------------------------------------------------------------------------
    def _work(self) -> None:
        jobs = self._jobs
        while True:
            job = jobs.get()
            try:
                if job is None:
                    return
                if self._error is None:
                    self._write_chunk(*job)
                    self._stream.flush()  # to the OS, as Writer.flush does for a live run's chunk
            except BaseException as e:  # noqa: BLE001 - handed to the caller's thread (disk full, ...)
                self._error = e
            finally:
                jobs.task_done()

    def _raise(self) -> None:
        e, self._error = self._error, None
        raise OSError(f"writing an MCAP chunk failed: {e}") from e

    def drain(self) -> None:
        """Wait until every closed chunk is written (before anything else writes to the stream); re-raise a
        failure of the writer thread."""
        if self._jobs is not None:
            self._jobs.join()
            if self._error is not None:
                self._raise()

    @property
    def thread_running(self) -> bool:
        """True while the writer thread (``threaded``) runs: until ``stop``."""
        return self._jobs is not None

    def stop(self) -> None:
        """End the writer thread (what it has is written first) and remove the chunk indexes' temporary file;
        idempotent. Does not close the stream."""
        if self._jobs is not None:
            self._jobs.put(None)
            self._thread.join()
            self._jobs = None
        self.indexes.close()

    # -- the end --------------------------------------------------------------------------------------------------
    def finish(self) -> None:
        """Close the open chunk and write DataEnd, the summary section, the Footer and the magic (``Writer.finish``'s
        records in its order). The summary is written group by group and the Chunk Index records are copied from
        ``PackedChunkIndexes`` piece by piece, so a long run's indexes are never all in memory (``Writer.finish``
        builds the whole summary in one buffer first). Does not close the stream (``stop`` ends the thread)."""
        self.close_chunk()
        self.drain()
        stream = self._stream
        DataEnd(data_section_crc=0).write(self._rb)
        self._flush()
        summary_start = stream.tell()
        crc = 0
        length = 0

        def emit(data) -> None:
            nonlocal crc, length
            crc = zlib.crc32(data, crc)
            length += len(data)
            stream.write(data)

        offsets: list[SummaryOffset] = []

        def group(opcode, records=None, pieces=None) -> None:
            start = summary_start + length
            if records is not None:
                builder = RecordBuilder()
                for r in records:
                    r.write(builder)
                emit(builder.end())
            else:
                for piece in pieces:
                    emit(piece)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start,
                                         group_length=summary_start + length - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [self.statistics])
        group(Opcode.CHUNK_INDEX, pieces=self.indexes.pieces())
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + length
        builder = RecordBuilder()
        for o in offsets:
            o.write(builder)
        emit(builder.end())
        summary_crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start), crc)
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=summary_crc).write(self._rb)
        self._flush()
        stream.write(MCAP_MAGIC)
