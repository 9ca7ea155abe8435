"""A batch MCAP chunk builder: messages are queued as Python tuples and packed into the chunk's records in one
compiled pass when the chunk closes.

``BatchChunkBuilder`` stands in for ``mcap._chunk_builder.ChunkBuilder`` inside an ``mcap.writer.Writer``: the
writer's own ``__finalize_chunk`` still compresses the chunk, writes the Chunk record, the Message Index records
and the Chunk Index, so the file is the one mcap writes message by message — byte for byte
(``tests/test_recorder.py::test_fast_record_packing_gives_the_same_bytes``). What changes is the cost per message:
one ``list.append`` instead of a ``Message`` object, a ``struct`` call and two buffer writes.

Records (MCAP spec): Message = opcode 0x05, u64 record length, u16 channel id, u32 sequence, u64 log time,
u64 publish time, data; Message Index = opcode 0x07, u64 record length, u16 channel id, u32 byte length of the
(u64 log time, u64 offset) pairs, the pairs in the order the messages were added. All integers little-endian.
The builder also keeps the writer's file statistics (message count, start/end time, per-channel counts), which
``Writer.add_message`` would otherwise update per message.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
from mcap._chunk_builder import ChunkBuilder
from mcap.records import MessageIndex
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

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
    u8 / int64 arrays, ``gse.block_record`` parts) — the records straight from the parts, with no copy of the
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


class _PackedIndex(MessageIndex):
    """One channel's Message Index record, already packed (what ``MessageIndex.write`` would write)."""

    def __init__(self, channel_id: int, data: memoryview) -> None:
        self.channel_id = channel_id
        self.records = ()  # not kept: the packed bytes are the index
        self._data = data

    def write(self, stream) -> None:
        stream.write(self._data)


class BatchChunkBuilder(ChunkBuilder):
    """``ChunkBuilder`` that queues messages (``add``) and packs them with ``pack_messages`` (before a Schema or
    Channel record and at ``end()``) and ``pack_index`` (at ``end()``).

    ``statistics``: the writer's ``Statistics`` record, kept up to date at each chunk's end (``Writer.finish``
    closes the open chunk before it writes the statistics, so the summary is complete).
    """

    def __init__(self, statistics) -> None:
        super().__init__()
        self._stats = statistics
        #: queued ``(channel id, sequence, log time, publish time, data)`` tuples; callers may append directly
        self.queue: list = []
        self._packed: list = []  # (channel ids, log times, offsets) of the messages packed so far in this chunk
        self._n_packed = 0

    def add_message(self, message) -> None:
        """Queue one ``mcap.records.Message`` (what ``Writer.add_message`` calls; the recorder appends to ``queue``)."""
        self.queue.append((message.channel_id, message.sequence, message.log_time, message.publish_time, message.data))

    # -- what the writer reads ---------------------------------------------------------------------------------------
    @property
    def count(self) -> int:
        """Bytes of the chunk's records so far."""
        return self.record_writer.count + sum(MESSAGE_HEAD + len(m[4]) for m in self.queue)

    @property
    def num_messages(self) -> int:
        return self._n_packed + len(self.queue)

    @num_messages.setter
    def num_messages(self, value) -> None:  # ChunkBuilder.__init__/reset assign it; the queue is the count
        pass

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
                                         lens, data, self.record_writer.count)
        self.record_writer.write(records)
        self._packed.append((cid, log, offsets))
        t0, t1 = min(logs), max(logs)
        if self._n_packed == 0 or t0 < self.message_start_time:
            self.message_start_time = t0
        if self._n_packed == 0 or t1 > self.message_end_time:
            self.message_end_time = t1
        self._n_packed += len(q)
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
        records, offsets = pack_messages(cid, seq, log, pub, ln, buf, self.record_writer.count)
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
                                      np.ascontiguousarray(row, dtype=np.int64), self.record_writer.count)
        self._took(records, offsets, cid, log, t0, t1)

    def _took(self, records, offsets, cid, log, t0, t1) -> None:
        """Packed records of messages (channel ids ``cid``, log times ``log`` spanning ``t0..t1``) onto the chunk."""
        self.record_writer.write(records)
        self._packed.append((cid, log, offsets))
        if self._n_packed == 0 or t0 < self.message_start_time:
            self.message_start_time = t0
        if self._n_packed == 0 or t1 > self.message_end_time:
            self.message_end_time = t1
        self._n_packed += cid.shape[0]

    def add_schema(self, schema) -> None:
        self._pack_queue()
        super().add_schema(schema)

    def add_channel(self, channel) -> None:
        self._pack_queue()
        super().add_channel(channel)

    def end(self) -> bytes:
        self._pack_queue()
        self.message_indices = {}
        if self._packed:
            parts = self._packed
            cid, log, offsets = (np.concatenate(x) for x in zip(*parts)) if len(parts) > 1 else parts[0]
            index, order, starts = pack_index(cid, log, offsets)
            view = memoryview(index)
            order = order.tolist()
            self.message_indices = {c: _PackedIndex(c, view[starts[j]:starts[j + 1]]) for j, c in enumerate(order)}
            st = self._stats
            t0, t1 = self.message_start_time, self.message_end_time
            if st.message_count == 0 or t0 < st.message_start_time:
                st.message_start_time = t0
            if t1 > st.message_end_time:
                st.message_end_time = t1
            st.message_count += self._n_packed
            counts = st.channel_message_counts
            for c, k in zip(order, np.bincount(cid)[order].tolist()):
                counts[c] += k
        return self.record_writer.end()

    def reset(self) -> None:
        self.queue.clear()  # in place: the recorder holds this list
        self._packed = []
        self._n_packed = 0
        self.message_indices = {}
        self.message_start_time = 0
        self.message_end_time = 0


#: zstd level of the chunks: level 1 compresses the station's JSON as well as zstd's default level 3 (ratio 3.23
#: both on the 1-h static run) in 45 % of the time (bench/recorder_floor.py); any level decodes with any zstd reader.
ZSTD_LEVEL = 1

_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")  # opcode, length, start, end, uncompressed size, crc, "zstd", data length
_INDEX_HEAD = struct.Struct("<BQQQQQI")  # opcode, length, start, end, chunk offset, chunk length, offsets' length
_INDEX_TAIL = struct.Struct("<QI4sQQ")  # message index length, "zstd", compressed size, uncompressed size


class PackedChunkIndexes:
    """The Chunk Index records of every closed chunk, already packed (the bytes ``ChunkIndex.write`` gives), as
    the single item of the writer's chunk-index list (``Writer.finish`` only calls ``write`` on its items).

    About 230 bytes a one-second chunk — 20 MB a day — so past ``spill_bytes`` they go to an anonymous temporary
    file (deleted when closed) and memory stays flat however long a run is; ``finish_streaming`` copies them from
    there to the summary section without holding them in memory."""

    __slots__ = ("data", "_spill", "_spill_bytes")

    def __init__(self, spill_bytes: int = 1 << 20) -> None:
        self.data = bytearray()  # records not yet spilled
        self._spill = None
        self._spill_bytes = spill_bytes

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

    def write(self, stream) -> None:
        for piece in self.pieces():
            stream.write(piece)

    def close(self) -> None:
        if self._spill is not None:
            self._spill.close()
            self._spill = None


class ChunkFinalizer:
    """Stands in for ``writer``'s private ``__finalize_chunk`` (used by ``add_message``, ``flush`` and ``finish``):
    the same steps and the same records — Chunk, Message Indexes, Chunk Index, file statistics — but the Chunk and
    Chunk Index records packed with one ``struct`` call each, the Chunk Index kept packed (``PackedChunkIndexes``),
    and one reused ``zstandard.ZstdCompressor`` at ``level`` (default ``ZSTD_LEVEL``) instead of a new compressor at
    zstd's default level 3 per chunk. Use ``install_finalizer``, which checks the writer's private layout first.

    ``threaded``: compression and writing happen on one writer thread, chunk after chunk, while the caller goes on
    (zstd releases the GIL; ``drain`` before anything else writes to the stream). With one-second chunks and the
    per-item station holding the GIL this cost more than it saved (18.7k against 20.2k msg/s, 2026-12-15); a
    recorded file's run has 60-s / 1 MiB chunks and a compiled station, and uses it (docs/performance.md).
    """

    def __init__(self, writer, builder: BatchChunkBuilder, level: int | None, threaded: bool = False) -> None:
        import zstandard

        w = "_Writer__"
        self._builder = builder
        self._stats = getattr(writer, w + "statistics")
        self._stream = getattr(writer, w + "stream")
        self._rb = getattr(writer, w + "record_builder")
        self._flush = getattr(writer, w + "flush")
        self.indexes = PackedChunkIndexes()
        getattr(writer, w + "chunk_indices").append(self.indexes)
        self._compress = zstandard.ZstdCompressor(level=ZSTD_LEVEL if level is None else level).compress
        setattr(writer, w + "finalize_chunk", self)
        self._jobs = None  # threaded: the queue of closed chunks the writer thread compresses and writes, in order
        self._error: BaseException | None = None
        if threaded:
            import queue
            import threading

            self._jobs = queue.Queue(maxsize=2)
            self._thread = threading.Thread(target=self._work, name="gse-mcap-chunks", daemon=True)
            self._thread.start()

    def __call__(self) -> None:
        """Close the open chunk (nothing if it is empty): its records and indexes now, its compression and writing
        now or, threaded, on the writer thread (in order; ``drain`` waits for them)."""
        b = self._builder
        if b.num_messages == 0:
            return
        self._stats.chunk_count += 1
        data = b.end()
        job = (data, b.message_start_time, b.message_end_time, list(b.message_indices.items()))
        b.reset()
        if self._jobs is None:
            self._write_chunk(*job)
            return
        if self._error is not None:
            self._raise()
        self._jobs.put(job)

    def _write_chunk(self, data, t0, t1, indices) -> None:
        rb, stream, flush = self._rb, self._stream, self._flush
        packed = self._compress(data)
        flush()
        start = stream.tell()
        chunk_length = 53 + len(packed)
        rb.write(_CHUNK_HEAD.pack(0x06, chunk_length - 9, t0, t1, len(data), zlib.crc32(data), 4, b"zstd",
                                  len(packed)))
        rb.write(packed)
        flush()
        base = stream.tell()
        offsets = []
        for cid, mi in indices:
            offsets.append(struct.pack("<HQ", cid, base + rb.count))
            mi.write(rb)
        index_length = rb.count
        flush()
        k = 10 * len(offsets)
        self.indexes.add(_INDEX_HEAD.pack(0x08, 68 + k, t0, t1, start, chunk_length, k) + b"".join(offsets)
                         + _INDEX_TAIL.pack(index_length, 4, b"zstd", len(packed), len(data)))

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
            except BaseException as e:  # noqa: BLE001 - handed to the recorder's thread (disk full, ...)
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

    def stop(self) -> None:
        """End the writer thread (after ``drain``); idempotent."""
        if self._jobs is not None:
            self._jobs.put(None)
            self._thread.join()
            self._jobs = None


def install_finalizer(writer, builder: BatchChunkBuilder, level: int | None = None,
                      threaded: bool = False) -> ChunkFinalizer | None:
    """A ``ChunkFinalizer`` installed in ``writer``, or None (nothing changed) if the writer's private layout is not
    the expected one or it does not write zstd chunks with message indexes and CRCs."""
    from mcap.writer import CompressionType, IndexType

    w = "_Writer__"
    names = ("statistics", "stream", "record_builder", "chunk_indices", "flush", "enable_crcs", "index_types",
             "compression", "chunk_builder", "finalize_chunk",  # and what finish_streaming reads:
             "data_section_crc", "schemas", "channels", "repeat_schemas", "repeat_channels", "use_statistics",
             "attachment_indexes", "metadata_indexes", "use_summary_offsets", "summary_offsets")
    if not all(hasattr(writer, w + n) for n in names):
        return None
    if (getattr(writer, w + "compression") != CompressionType.ZSTD or getattr(writer, w + "chunk_builder") is not builder
            or not getattr(writer, w + "enable_crcs") or getattr(writer, w + "index_types") != IndexType.ALL
            or getattr(writer, w + "chunk_indices")):
        return None
    return ChunkFinalizer(writer, builder, level, threaded)


def finish_streaming(writer, finalizer: ChunkFinalizer) -> None:
    """``writer.finish()`` with a ``ChunkFinalizer`` installed: the same records in the same order (DataEnd, the
    summary section — schemas, channels, statistics, chunk indexes, attachment and metadata indexes, summary
    offsets —, footer with the summary CRC, magic), but the summary is written to the file group by group and the
    chunk indexes are copied from ``PackedChunkIndexes`` piece by piece, so a long run's indexes are never all in
    memory (``Writer.finish`` builds the whole summary in one buffer first). Does not close the stream."""
    from mcap.data_stream import RecordBuilder
    from mcap.opcode import Opcode
    from mcap.records import DataEnd, Footer, SummaryOffset
    from mcap.writer import MCAP0_MAGIC, IndexType

    w = "_Writer__"
    g = lambda name: getattr(writer, w + name)  # noqa: E731
    finalizer()
    finalizer.drain()
    rb, stream = g("record_builder"), g("stream")
    DataEnd(g("data_section_crc")).write(rb)
    g("flush")()
    summary_start = stream.tell()
    crc = 0
    length = 0
    crcs = g("enable_crcs")

    def emit(data) -> None:
        nonlocal crc, length
        if crcs:
            crc = zlib.crc32(data, crc)
        length += len(data)
        stream.write(data)

    offsets = g("summary_offsets")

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

    index_types = g("index_types")
    if g("repeat_schemas"):
        group(Opcode.SCHEMA, g("schemas").values())
    if g("repeat_channels"):
        group(Opcode.CHANNEL, g("channels").values())
    if g("use_statistics"):
        group(Opcode.STATISTICS, [g("statistics")])
    if index_types & IndexType.CHUNK:
        group(Opcode.CHUNK_INDEX, pieces=finalizer.indexes.pieces())
    if index_types & IndexType.ATTACHMENT:
        group(Opcode.ATTACHMENT_INDEX, g("attachment_indexes"))
    if index_types & IndexType.METADATA:
        group(Opcode.METADATA_INDEX, g("metadata_indexes"))
    offset_start = summary_start + length if g("use_summary_offsets") else 0
    if g("use_summary_offsets"):
        builder = RecordBuilder()
        for o in offsets:
            o.write(builder)
        emit(builder.end())
    summary_crc = 0
    if crcs:
        summary_crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, 0 if length == 0 else summary_start,
                                             offset_start), crc)
    Footer(summary_start=0 if length == 0 else summary_start, summary_offset_start=offset_start,
           summary_crc=summary_crc).write(rb)
    g("flush")()
    stream.write(MCAP0_MAGIC)
