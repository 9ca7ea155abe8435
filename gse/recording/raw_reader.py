"""The raw channels of a gse MCAP log (``/raw/mavlink``, ``/raw/can``) read in bulk: the same ``Received`` items as
``gse.recording.logread.iter_raw``, in the same (file) order, with the same ``truncated``/``error``/``chunks``/``skipped``.

``iter_raw`` (the readable reference) builds a ``Message`` object for every message of the file and parses each
raw message with ``json.loads``. Here:

- the outer records (MCAP spec: magic, then records of u8 opcode + u64 length + body; all integers
  little-endian) are walked over blocks of the file (``BLOCK`` bytes, more when a record is larger, so memory
  stays bounded by a block and one chunk) by a compiled pass (``_walk``) that steps over the Message Index
  records; Python then takes the few others (Chunk, Channel, the summary's records, the Footer);
- a Chunk record is decompressed and CRC-checked exactly as ``mcap.stream_reader.breakup_chunk`` does it, and one
  compiled pass (``_scan_chunk``) walks its message records, keeps the raw channels' messages and matches their
  JSON against the exact forms ``gse.recording.recorder.Recorder.raw`` writes: ``{"rx_time_ns":N,"data":"B64"}`` and
  ``{"rx_time_ns":N,"arbitration_id":N,"is_extended_id":B,"is_fd":B,"bitrate_switch":B,"data":"B64"}``
  (N: an integer, optional minus, at most 19 digits, no leading zero, |N| < 2^63; B: ``true``/``false``; B64:
  canonical padded base64; no white space), decoding the base64 in the same pass.

Anything else takes the reference's own code, so the output is identical by construction:

- a raw message not in that exact form (other key order, spaces, escapes, extra keys — a CAN error frame's
  ``"is_error_frame":true`` among them —, a float or a huge ``rx_time_ns``, bad base64 ...) goes through
  ``json.loads`` + ``gse.recording.logread.raw_to_received`` at its place in the order (so its errors are skipped or raised
  just as there);
- a chunk holding anything but message records (the Schema and Channel records of the first chunk) or any
  malformed inner record is broken up by ``breakup_chunk`` itself, and a chunk that fails to decompress or its CRC
  too (its exception is the reference's);
- from the first outer record the fast walk is not certain of (cut, over-long, undecodable, an unexpected
  layout, a footer not followed by the closing magic) to the end of the file, mcap's ``StreamReader`` reads on, as
  in ``gse.recording.logread._records``, so a cut or damaged file ends with the same items and the same ``error``.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from typing import Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Header, Message, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.stream_reader import StreamReader, breakup_chunk
from numba import njit

from decoders.source import CanFrame, Received

from gse.recording.logread import MCAP_MAGIC, RAW_TOPICS, check_magic, raw_to_received

try:
    import zstandard
except ImportError:  # pragma: no cover - a declared dependency
    zstandard = None
try:
    import lz4.frame as lz4
except ImportError:  # pragma: no cover
    lz4 = None

__all__ = ["BulkRawIterator", "iter_raw_bulk"]

BLOCK = 4 << 20  #: bytes of the file read at a time (a larger record is read whole)
RECORD_LIMIT = 4 * 2**30  #: StreamReader's default record_size_limit (bytes): a longer record is its error

# channel classes in the per-chunk table
_UNKNOWN, _OTHER, _MAV, _CAN = 0, 1, 2, 3
# per-message status of _scan_chunk
_FAST, _SLOW, _SKIP = 0, 1, 2

_HEAD = struct.Struct("<BQ")
_U32, _U64 = struct.Struct("<I"), struct.Struct("<Q")
_CHUNK = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length


def _bytes(s: bytes) -> np.ndarray:
    return np.frombuffer(s, dtype=np.uint8).copy()


_K_RX = _bytes(b'{"rx_time_ns":')
_K_DATA = _bytes(b',"data":"')
_K_ARB = _bytes(b',"arbitration_id":')
_K_EXT = _bytes(b',"is_extended_id":')
_K_FD = _bytes(b',"is_fd":')
_K_BRS = _bytes(b',"bitrate_switch":')
_TRUE = _bytes(b"true")
_FALSE = _bytes(b"false")


def _b64_table() -> np.ndarray:
    t = np.full(256, -1, dtype=np.int16)
    for i, c in enumerate(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"):
        t[c] = i
    return t


_B64 = _b64_table()
_I63 = np.uint64(1 << 63)


# ------------------------------------------------------------------------------------------------ compiled parts
@njit(cache=True, inline="always")
def _u64(buf, p):
    v = np.uint64(0)
    for k in range(8):
        v |= np.uint64(buf[p + k]) << np.uint64(8 * k)
    return v


@njit(cache=True, inline="always")
def _lit(buf, p, e, lit):
    """True if ``buf[p:]`` (before ``e``) starts with ``lit``."""
    n = lit.shape[0]
    if e - p < n:
        return False
    for k in range(n):
        if buf[p + k] != lit[k]:
            return False
    return True


@njit(cache=True)
def _int(buf, p, e):
    """A JSON integer at ``p`` as json.loads reads it, if it has at most 19 digits and |value| < 2^63:
    ``(end, value)``; ``end`` -1 otherwise."""
    neg = False
    if p < e and buf[p] == 45:  # '-'
        neg = True
        p += 1
    q = p
    v = np.uint64(0)
    while q < e and 48 <= buf[q] <= 57:
        v = v * np.uint64(10) + np.uint64(buf[q] - 48)
        q += 1
        if q - p > 19:
            return -1, np.int64(0)
    if q == p or (buf[p] == 48 and q - p > 1) or v >= _I63:
        return -1, np.int64(0)
    x = np.int64(v)
    return q, -x if neg else x


@njit(cache=True)
def _bool(buf, p, e):
    """``(end, 1/0)`` for a JSON ``true``/``false`` at ``p``; end -1 otherwise."""
    if _lit(buf, p, e, _TRUE):
        return p + 4, 1
    if _lit(buf, p, e, _FALSE):
        return p + 5, 0
    return -1, 0


@njit(cache=True)
def _b64(buf, p, e, out, o):
    """Canonical padded base64 from ``p`` up to the closing ``"}`` that ends the message at ``e``, decoded into
    ``out[o:]``: the end of the decoded bytes, or -1 (not that form: the reference decides)."""
    q = e - 2
    if q < p or buf[q] != 34 or buf[q + 1] != 125:  # '"}'
        return -1
    n = q - p
    if n & 3:
        return -1
    pad = 0
    if n and buf[q - 1] == 61:  # '='
        pad = 2 if buf[q - 2] == 61 else 1
    full = n - 4 if pad else n
    for i in range(p, p + full, 4):
        a, b = np.int64(_B64[buf[i]]), np.int64(_B64[buf[i + 1]])
        c, d = np.int64(_B64[buf[i + 2]]), np.int64(_B64[buf[i + 3]])
        if (a | b | c | d) < 0:
            return -1
        v = (a << 18) | (b << 12) | (c << 6) | d
        out[o] = (v >> 16) & 0xFF
        out[o + 1] = (v >> 8) & 0xFF
        out[o + 2] = v & 0xFF
        o += 3
    if pad:
        i = p + full
        a, b = np.int64(_B64[buf[i]]), np.int64(_B64[buf[i + 1]])
        if (a | b) < 0:
            return -1
        if pad == 2:
            if b & 0x0F:
                return -1
            out[o] = ((a << 2) | (b >> 4)) & 0xFF
            o += 1
        else:
            c = np.int64(_B64[buf[i + 2]])
            if c < 0 or c & 0x03:
                return -1
            v = (a << 18) | (b << 12) | (c << 6)
            out[o] = (v >> 16) & 0xFF
            out[o + 1] = (v >> 8) & 0xFF
            o += 2
    return o


#: columns of _scan_chunk's per-message table
_ST, _KIND, _OFF, _LEN, _RX, _ARB, _FLAGS, _D0, _D1 = range(9)


@njit(cache=True)
def _scan_chunk(buf, kinds):
    """One pass over a decompressed chunk ``buf`` (u8). ``kinds``: class of each channel id (u8, 65536).

    Returns ``(ok, m, plain, rec, out)``. ``plain``: every kept message a MAVLink unit parsed here; ``out`` the
    decoded data (u8, its used length). ``ok`` False: the chunk holds something other than well-formed Message records
    and in-bounds unknown records (nothing else is then valid). ``rec[:m]`` (int64), per kept message (raw
    channel or unknown channel, in file order): status (_FAST: parsed here, _SLOW: for the reference's conversion,
    _SKIP: unknown channel), channel class, data offset and length (bytes), and for _FAST ones the rx time (ns),
    arbitration id, flags (bit 0 extended, 1 FD, 2 BRS) and where the decoded data lies in ``out`` (d0, d1)."""
    n = buf.shape[0]
    rec = np.empty((n // 31 + 1, 9), np.int64)
    out = np.empty(n, np.uint8)
    m = 0
    o = 0
    p = 0
    plain = True
    while p < n:
        if n - p < 9:
            return False, m, False, rec, out
        op = buf[p]
        ln = _u64(buf, p + 1)
        if ln > np.uint64(n - p - 9):
            return False, m, False, rec, out
        L = np.int64(ln)
        if op == 5:
            if L < 22:
                return False, m, False, rec, out
            cid = np.int64(buf[p + 9]) | (np.int64(buf[p + 10]) << 8)
            k = np.int64(kinds[cid])
            if k != 1:
                s = p + 31
                e = p + 9 + L
                r = rec[m]
                r[_KIND] = k
                r[_OFF] = s
                r[_LEN] = e - s
                r[_RX] = r[_ARB] = r[_FLAGS] = r[_D0] = r[_D1] = 0
                st = 1
                if k == 0:
                    st = 2
                elif _lit(buf, s, e, _K_RX):
                    q, t = _int(buf, s + _K_RX.shape[0], e)
                    fl = 0
                    a = np.int64(0)
                    if q >= 0 and k == 3:
                        if _lit(buf, q, e, _K_ARB):
                            q, a = _int(buf, q + _K_ARB.shape[0], e)
                        else:
                            q = -1
                        if q >= 0 and _lit(buf, q, e, _K_EXT):
                            q, b = _bool(buf, q + _K_EXT.shape[0], e)
                            fl |= b
                        else:
                            q = -1
                        if q >= 0 and _lit(buf, q, e, _K_FD):
                            q, b = _bool(buf, q + _K_FD.shape[0], e)
                            fl |= b << 1
                        else:
                            q = -1
                        if q >= 0 and _lit(buf, q, e, _K_BRS):
                            q, b = _bool(buf, q + _K_BRS.shape[0], e)
                            fl |= b << 2
                        else:
                            q = -1
                    if q >= 0 and _lit(buf, q, e, _K_DATA):
                        o2 = _b64(buf, q + _K_DATA.shape[0], e, out, o)
                        if o2 >= 0:
                            st = 0
                            r[_RX] = t
                            r[_ARB] = a
                            r[_FLAGS] = fl
                            r[_D0] = o
                            r[_D1] = o2
                            o = o2
                r[_ST] = st
                if st != 0 or k != 2:
                    plain = False
                m += 1
        elif op == 3 or op == 4:  # Schema / Channel inside the chunk: the reference reads those
            return False, m, False, rec, out
        p += 9 + L
    return True, m, plain, rec, out[:o]


_WALK_CAP = 4096  #: records per _walk call


@njit(cache=True)
def _walk(buf, p):
    """The top-level records from ``p`` that lie whole in ``buf`` (u8), up to ``_WALK_CAP`` and up to a footer:
    ``(k, recs, stop)``, ``recs[:k]`` their (position, opcode, length) — Message Index records that mcap reads
    within their length (u32 byte length a multiple of 16, inside the record) left out — and ``stop`` where the
    walk ended (a record not whole in ``buf`` starts there, or the table is full)."""
    n = buf.shape[0]
    recs = np.empty((_WALK_CAP, 3), np.int64)
    k = 0
    while k < _WALK_CAP and n - p >= 9:
        ln = _u64(buf, p + 1)
        if ln > np.uint64(n - p - 9):
            break
        L = np.int64(ln)
        op = buf[p]
        if op == 7 and L >= 6:
            c = np.int64(buf[p + 11]) | (np.int64(buf[p + 12]) << 8) | (np.int64(buf[p + 13]) << 16) | (
                np.int64(buf[p + 14]) << 24)
            if c % 16 == 0 and 6 + c <= L:
                p += 9 + L
                continue
        recs[k, 0] = p
        recs[k, 1] = op
        recs[k, 2] = L
        k += 1
        p += 9 + L
        if op == 2:  # a footer: the reader reads nothing after it but the magic
            break
    return k, recs, p


def warm_up() -> None:
    """Compile (or load from the cache) the compiled parts."""
    data = np.frombuffer(b"", np.uint8)  # read-only, as a file's bytes are
    _scan_chunk(data, np.zeros(65536, np.uint8))
    _walk(data, 0)


# ------------------------------------------------------------------------------------------------ outer records
class _Doubt(Exception):
    """The fast walk cannot vouch for a record: mcap's StreamReader reads from it on."""


class _Exact:
    """A record body as a file for mcap's record readers: a read past the body (which would run into the next
    record in the real stream) or a negative read raises ``_Doubt``."""

    __slots__ = ("_buf", "_pos", "_end")

    def __init__(self, buf: bytes, pos: int, end: int) -> None:
        self._buf, self._pos, self._end = buf, pos, end

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0 or self._pos + n > self._end:
            raise _Doubt
        b = self._buf[self._pos:self._pos + n]
        self._pos += n
        return b


class _Resumed:
    """The file from its current position, the MCAP magic in front (a fresh ``StreamReader`` reads it first)."""

    def __init__(self, f) -> None:
        self._f = f
        self._head = MCAP_MAGIC

    def read(self, n: int = -1) -> bytes:
        head = self._head
        if not head:
            return self._f.read(n)
        if n is None or n < 0:
            self._head = b""
            return head + self._f.read()
        take, self._head = head[:n], head[n:]
        return take + (self._f.read(n - len(take)) if n > len(take) else b"")


_READERS = {
    Opcode.ATTACHMENT: Attachment.read, Opcode.ATTACHMENT_INDEX: AttachmentIndex.read, Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.DATA_END: DataEnd.read, Opcode.HEADER: Header.read,
    Opcode.METADATA: Metadata.read, Opcode.METADATA_INDEX: MetadataIndex.read, Opcode.SCHEMA: Schema.read,
    Opcode.STATISTICS: Statistics.read, Opcode.SUMMARY_OFFSET: SummaryOffset.read,
}


def _parse_exact(op: int, buf: bytes, s: int, e: int):
    """The record ``buf[s:e]`` (body) as mcap's reader gives it, or ``_Doubt`` if that reader would read past it
    or fail. Unknown opcodes give None (skipped, as mcap does)."""
    stream = ReadDataStream(_Exact(buf, s, e))
    try:
        if op == Opcode.MESSAGE:
            return Message.read(stream, e - s)
        read = _READERS.get(op)
        return read(stream) if read is not None else None
    except _Doubt:
        raise
    except Exception:  # e.g. a string that is not UTF-8: the real reader raises it, with its message
        raise _Doubt from None


def _index_ok(op: int, buf: bytes, s: int, e: int) -> bool:
    """True if mcap would read the Message Index or Chunk Index record ``buf[s:e]`` without error and within it
    (the records a long log has per chunk, checked without building them)."""
    if op == Opcode.MESSAGE_INDEX:
        if e - s < 6:
            return False
        k = _U32.unpack_from(buf, s + 2)[0]
        return k % 16 == 0 and 6 + k <= e - s
    if e - s < 36:
        return False
    k = _U32.unpack_from(buf, s + 32)[0]
    p = s + 36 + k
    if k % 10 or p + 12 > e:
        return False
    cl = _U32.unpack_from(buf, p + 8)[0]
    if p + 12 + cl + 16 > e:
        return False
    try:
        buf[p + 12:p + 12 + cl].decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _error_text(e: BaseException) -> str:
    """As ``gse.recording.logread._records`` words a damaged tail."""
    return f"{type(e).__name__}: {e}".rstrip(": ") if str(e) else type(e).__name__


class BulkRawIterator:
    """The raw units of a log as ``Received`` (``samples`` empty), in file order: ``gse.recording.logread.iter_raw``'s items
    and attributes, read in bulk.

    After exhaustion: ``truncated`` (the file did not end in a complete footer and magic, or a chunk was damaged),
    ``error`` (the reason, or None), ``chunks`` (complete chunks read), ``skipped`` (messages before their channel
    or whose JSON did not convert). A missing file raises ``OSError``, a non-MCAP one ``LogReadError``, here.
    How the work went: ``bulk_chunks`` (chunks scanned by the compiled pass; the others were broken up by mcap)
    and ``slow`` (raw messages of those chunks not in the recorder's exact form, converted by ``json.loads``).
    """

    def __init__(self, path: str | os.PathLike, *, block_size: int = BLOCK) -> None:
        self.path = os.fspath(path)
        check_magic(self.path)
        self.truncated = False
        self.error: str | None = None
        self.chunks = 0
        self.skipped = 0
        self.bulk_chunks = 0
        self.slow = 0
        self._block = max(int(block_size), 64)
        self._channels: dict[int, Channel] = {}
        self._kinds = np.zeros(65536, np.uint8)  # channel id -> _UNKNOWN/_OTHER/_MAV/_CAN
        self._zstd = None
        self._gen = self._run()

    def __iter__(self) -> "BulkRawIterator":
        return self

    def __next__(self) -> Received:
        return next(self._gen)

    # -------------------------------------------------------------------------------------------- records
    def _channel(self, ch: Channel) -> None:
        self._channels[ch.id] = ch
        t = RAW_TOPICS.get(ch.topic)
        self._kinds[ch.id] = _OTHER if t is None else _CAN if t == "can" else _MAV

    def _message(self, m: Message) -> Iterator[Received]:
        """A message outside a chunk (or from a chunk the reference broke up): ``LogIterator``'s steps."""
        ch = self._channels.get(m.channel_id)
        if ch is None:
            self.skipped += 1
            return
        if ch.topic in RAW_TOPICS:
            try:
                out = raw_to_received(ch.topic, m.log_time, json.loads(m.data))
            except (ValueError, KeyError, TypeError, OverflowError):  # e.g. rx_time_ns 1e400
                self.skipped += 1
                return
            yield out

    def _run(self) -> Iterator[Received]:
        if not check_magic(self.path):
            self.truncated, self.error = True, "file ends inside the MCAP magic"
            return
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            pos = len(MCAP_MAGIC)
            f.seek(pos)
            buf, base = b"", pos  # buf holds the file from offset `base`
            block = self._block
            head = _HEAD.unpack_from
            try:
                while True:
                    # the records that lie whole in the buffer (well-formed Message Indexes skipped by the walk)
                    k, recs, stop = _walk(np.frombuffer(buf, np.uint8), pos - base)
                    for rp, op, length in recs[:k].tolist():
                        pos = base + rp
                        s, e = rp + 9, rp + 9 + length
                        if op == Opcode.CHUNK:
                            yield from self._chunk(self._chunk_record(buf, s, e))
                            if self.truncated:  # a damaged chunk ends the read, as in the reference
                                return
                        elif op == Opcode.FOOTER:
                            end = base + e
                            if length < 20 or end + 8 > size:
                                raise _Doubt
                            if end + 8 > base + len(buf):
                                buf, base = self._refill(f, buf, base, pos, end + 8, block)
                            if buf[end - base:end - base + 8] != MCAP_MAGIC:
                                raise _Doubt
                            return  # a complete footer and the closing magic: the reader stops there
                        elif op == Opcode.MESSAGE_INDEX or op == Opcode.CHUNK_INDEX:
                            if not _index_ok(op, buf, s, e):
                                raise _Doubt
                        else:
                            record = _parse_exact(op, buf, s, e)
                            if op == Opcode.CHANNEL:
                                self._channel(record)
                            elif op == Opcode.MESSAGE:
                                yield from self._message(record)
                    pos = base + stop
                    if k == _WALK_CAP:
                        continue
                    # the record at pos is not whole in the buffer: read it in, the next walk takes it
                    if size - pos < 9:
                        raise _Doubt
                    if pos + 9 > base + len(buf):
                        buf, base = self._refill(f, buf, base, pos, pos + 9, block)
                    op, length = head(buf, pos - base)
                    if length > RECORD_LIMIT or size - pos - 9 < length:
                        raise _Doubt
                    if pos + 9 + length > base + len(buf):
                        buf, base = self._refill(f, buf, base, pos, pos + 9 + length, block)
            except _Doubt:
                pass
            buf = b""
            f.seek(pos)
            yield from self._stream_from(f)

    @staticmethod
    def _refill(f, buf: bytes, base: int, pos: int, end: int, block: int) -> tuple[bytes, int]:
        """The buffer from ``pos`` on, holding at least up to file offset ``end`` (``_Doubt`` if the file is
        shorter than it said)."""
        have = base + len(buf)
        keep = buf[pos - base:] if pos < have else b""
        start = max(have, pos)
        if f.tell() != start:
            f.seek(start)
        more = f.read(max(block, end - start))
        buf = keep + more
        if pos + len(buf) < end:
            raise _Doubt
        return buf, pos

    @staticmethod
    def _chunk_record(buf: bytes, s: int, e: int) -> Chunk:
        """The Chunk record ``buf[s:e]`` as ``Chunk.read`` gives it (``_Doubt`` if it would read past it)."""
        if e - s < 32:
            raise _Doubt
        t0, t1, usize, crc, cl = _CHUNK.unpack_from(buf, s)
        p = s + 32 + cl
        if p + 8 > e:
            raise _Doubt
        try:
            compression = str(buf[s + 32:p], "utf-8")
        except UnicodeDecodeError:
            raise _Doubt from None
        dl = _U64.unpack_from(buf, p)[0]
        if p + 8 + dl > e:
            raise _Doubt
        return Chunk(compression=compression, data=buf[p + 8:p + 8 + dl], message_end_time=t1,
                     message_start_time=t0, uncompressed_crc=crc, uncompressed_size=usize)

    def _stream_from(self, f) -> Iterator[Received]:
        """The rest of the file through mcap's StreamReader, as ``gse.recording.logread._records`` reads it."""
        it = StreamReader(_Resumed(f), emit_chunks=True).records
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except Exception as e:  # a damaged tail: EndOfFile, bad length, CRC, ...
                self.truncated, self.error = True, _error_text(e)
                return
            if isinstance(record, Chunk):
                yield from self._chunk(record)
                if self.truncated:
                    return
            elif isinstance(record, Channel):
                self._channel(record)
            elif isinstance(record, Message):
                yield from self._message(record)

    # -------------------------------------------------------------------------------------------- chunks
    def _chunk(self, chunk: Chunk) -> Iterator[Received]:
        """One chunk's raw units; a chunk that fails to decompress or its CRC ends the read (``truncated``)."""
        try:
            data = self._decompress(chunk)
        except Exception:
            self._zstd = None  # not reused after a failure
            data = None
        if data is not None:
            ok, m, plain, rec, out = _scan_chunk(np.frombuffer(data, np.uint8), self._kinds)
            if ok:
                self.chunks += 1
                self.bulk_chunks += 1
                if plain:  # every one a MAVLink unit parsed here (the common chunk)
                    out = out.tobytes()
                    yield from [Received(t, "mavlink", out[x:y], [])
                                for t, x, y in zip(rec[:m, _RX].tolist(), rec[:m, _D0].tolist(),
                                                   rec[:m, _D1].tolist())]
                elif m:
                    yield from self._items(data, rec[:m], out)
                return
        try:  # the reference's own break-up: its exception, or its records
            records = breakup_chunk(chunk, validate_crc=True)
        except Exception as e:
            self.truncated, self.error = True, _error_text(e)
            return
        self.chunks += 1
        for record in records:
            if isinstance(record, Message):
                yield from self._message(record)
            elif isinstance(record, Channel):
                self._channel(record)

    def _decompress(self, chunk: Chunk) -> bytes:
        """The chunk's records as ``mcap.stream_reader.get_chunk_data_stream`` gets them (CRC checked; one reused
        ``ZstdDecompressor``, which is what ``zstandard.decompress`` makes per call); any failure raises (the caller
        then lets ``breakup_chunk`` raise the reference's exception)."""
        if chunk.compression == "zstd":
            if self._zstd is None:
                self._zstd = zstandard.ZstdDecompressor()
            data = self._zstd.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            data = lz4.decompress(chunk.data)
        else:
            data = chunk.data
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            raise ValueError("crc")
        return data

    def _items(self, data: bytes, rec: np.ndarray, out: np.ndarray) -> Iterator[Received]:
        """The chunk's raw units from ``_scan_chunk``'s table; the other messages through the reference's steps."""
        out = out.tobytes()
        rxs, a, b = rec[:, _RX].tolist(), rec[:, _D0].tolist(), rec[:, _D1].tolist()
        st, kd, arbs, fl = rec[:, _ST].tolist(), rec[:, _KIND].tolist(), rec[:, _ARB].tolist(), rec[:, _FLAGS].tolist()
        for i in range(len(st)):
            s = st[i]
            if s == _FAST:
                if kd[i] == _CAN:
                    f = fl[i]
                    frame = CanFrame(arbitration_id=arbs[i], data=out[a[i]:b[i]], is_extended_id=bool(f & 1),
                                     is_fd=bool(f & 2), bitrate_switch=bool(f & 4))
                    yield Received(rxs[i], "can", frame, [])
                else:
                    yield Received(rxs[i], "mavlink", out[a[i]:b[i]], [])
            elif s == _SKIP:
                self.skipped += 1
            else:
                self.slow += 1
                p = int(rec[i, _OFF])
                log_time = _U64.unpack_from(data, p - 16)[0]  # Message: ... u64 log time, u64 publish time, data
                topic = "/raw/can" if kd[i] == _CAN else "/raw/mavlink"
                try:
                    r = raw_to_received(topic, log_time, json.loads(data[p:p + int(rec[i, _LEN])]))
                except (ValueError, KeyError, TypeError, OverflowError):  # e.g. rx_time_ns 1e400
                    self.skipped += 1
                    continue
                yield r


def iter_raw_bulk(path: str | os.PathLike, *, block_size: int = BLOCK) -> BulkRawIterator:
    """``gse.recording.logread.iter_raw`` read in bulk: the same items, order and ``truncated``/``error``/``chunks``."""
    return BulkRawIterator(path, block_size=block_size)
