"""Bulk sources: MAVLink read in batches through the bulk path (``decoders.bulk_mavlink``), handed out item for
item like their readable per-item twins, or whole as ``SampleBlock`` columns for ``gse.station.block_station``.

- ``BulkTlogSource``: a ``.tlog`` file, the same ``Received`` items as ``TlogSource`` (the readable per-record
  reference), in the same order, with the same ``rx_time_ns``, raw bytes and samples, and after every ``read()`` the
  same ``LinkStats`` (every counter, ``rejected_log`` entries included) and ``records``. Per block (``block_size``
  bytes, default 256 KiB, plus the few hundred bytes a record decision looks ahead; a garbage run longer than a
  block is held whole, as ``TlogSource`` holds it) the compiled segmenter cuts the items exactly where
  ``TlogSource.read`` would (records, plausible time stamps, clock resets, garbage runs) and the compiled scanner
  frames each item as one ``feed`` + ``flush`` of the decoder.
- ``BulkUdpSource``: a live UDP link, the same items as ``UdpSource``: one per datagram, received with the host
  clock (ns), decoded as one stream (a frame may span datagrams, exactly as the recorded raw channel is decoded
  again). Each batch is every datagram already queued (at most ``block_size`` bytes): one compiled stream scan
  (``bulk_mavlink.scan_stream``) decides each candidate frame in the datagram whose bytes complete its decision,
  as ``MavlinkDecoder.feed`` one datagram at a time would.
- ``BulkTcpSource``, ``BulkSerialSource``: a TCP or serial byte stream, ``TcpSource``'s and ``SerialSource``'s
  connection handling; each batch every chunk already readable (serial: and those within ``coalesce_s``), cut
  after every frame that ends inside a chunk (one item per frame, received when its chunk was read; ``frame_items
  =False``: one item per chunk, as the per-item ``read`` returns them), decoded by the same stream scan; a
  disconnect's flush is one more item.

In all the payloads become samples per message type, and ``read()`` hands out one item at a time, moving the stats
to their running totals at that item and validating its samples.
"""

from __future__ import annotations

import socket
import time

import numpy as np

from .bulk_mavlink import (LAYOUTS, SAMPLE_FIELDS, SAMPLE_MAKERS, TLOG_LOOKAHEAD,
                           count_rejected, payload_records, samples_of, scan_segments, scan_stream, segment_tlog,
                           validate_frames)
from .mavlink_sources import (READ_SIZE, RXQ_OVFL_SPACE, SerialSource, TcpSource, TlogSource, UdpSource,
                              kernel_drops, tlog_cut_record, wait_readable)
from .samples import KIND
from .source import Received

DEFAULT_BLOCK = 256 << 10
#: Most datagrams a live batch takes (``BulkUdpSource``).
MAX_DATAGRAMS = 4096
_NS_LIMIT = np.uint64(1 << 63)


class Batched:
    """What the bulk sources share: one decoded batch, handed out item by item (``read``) or whole
    (``next_block``, ``commit_block``). A subclass fills the batch with ``_take`` and reads more with
    ``_next_batch``."""

    _k = _ni = 0
    _fs = _fsys = _sig = None
    _rec = _drop = _bpend = None
    _rx_mul = 1  # receive time unit of ``_rx``, in ns

    def _take(self, data: bytes, arr: np.ndarray, tab, sf, sc, su, accepted, reasons, gaps, rx, starts, ends,
              consumed=None, rx_list=None) -> None:
        """The batch: ``tab`` (the frames, offsets into ``data``), per item ``sf``/``sc``/``su`` (running frames,
        CRC failures, unknown ids), ``rx`` (receive times, units of ``_rx_mul`` ns) and its bytes
        ``data[starts:ends]``; per frame ``accepted``, signing ``reasons``, sequence ``gaps``. ``consumed``: a
        stream's scan position after each item (bytes after it are pending); None: every item was flushed.
        ``rx_list``: the receive times as the items give them (Python ints), if ``rx`` is not exact."""
        st = self.stats
        self._data, self._arr = data, arr
        self._tab, self._accepted, self._sf = tab, accepted, sf
        self._fs = self._fsys = None  # the sample objects, made when an item is read: a block may not need them
        self._sig = reasons
        cum_dec = np.concatenate((np.zeros(1, np.int64), np.cumsum(np.where(accepted, tab.length, 0))))
        cum_gap = np.concatenate((np.zeros(1, np.int64), np.cumsum(gaps)))
        dec = cum_dec[sf]
        f1 = sf.tolist()
        self._f1 = f1
        self._f0 = [0] + f1[:-1]
        b_in = st.bytes_in + np.cumsum(ends - starts)
        self._bin = b_in.tolist()
        self._bdec = (st.bytes_decoded + dec).tolist()
        if consumed is None:
            self._bskip = (b_in - st.bytes_decoded - dec).tolist()
            self._bpend = None
        else:
            self._bskip = (st.bytes_skipped + consumed - dec).tolist()
            self._bpend = (ends - consumed).tolist()
        self._fin = (st.frames_in + sf).tolist()
        self._crc = (st.crc_failures + sc).tolist()
        self._unk = (st.unknown_ids + su).tolist()
        self._lost = (st.lost_packets + cum_gap[sf]).tolist()
        self._rx = rx.tolist() if rx_list is None else rx_list
        self._rx_arr, self._starts_arr, self._ends_arr = rx, starts, ends
        self._starts = starts.tolist()
        self._ends = ends.tolist()
        gapped = {}  # item -> [(stream, lost)]
        gf = np.flatnonzero(gaps)
        if len(gf):
            items = np.searchsorted(sf, gf, side="right")
            for k, f, g in zip(items.tolist(), gf.tolist(), gaps[gf].tolist()):
                gapped.setdefault(k, []).append(("%d/%d" % (int(tab.sysid[f]), int(tab.compid[f])), g))
        self._gapped = gapped
        self._k, self._ni = 0, len(f1)

    def _samples(self) -> list:
        """The batch's sample objects (one entry per frame, None for frames without one), made once."""
        if self._fs is None:
            self._fs = samples_of(self._arr, self._tab, self._accepted)
            self._fsys = self._tab.sysid.tolist()
        return self._fs

    def _advance(self, k: int) -> None:
        """The stats (and a tlog's ``records``) as the per-item source leaves them after item ``k`` of this batch."""
        st = self.stats
        st.bytes_in = self._bin[k]
        st.bytes_decoded = self._bdec[k]
        st.bytes_skipped = self._bskip[k]
        if self._bpend is not None:
            st.bytes_pending = self._bpend[k]
        st.frames_in = self._fin[k]
        st.crc_failures = self._crc[k]
        st.unknown_ids = self._unk[k]
        st.lost_packets = self._lost[k]
        if self._rec is not None:
            self.records = self._rec[k]
        if self._drop is not None:
            st.dropped = self._drop[k]

    def rx_ns(self) -> np.ndarray:
        """The batch's receive times as int64 ns (-1 where they do not fit)."""
        rx = self._rx_arr
        if self._rx_mul == 1:
            return rx.astype(np.int64)
        ok = rx < _NS_LIMIT // np.uint64(self._rx_mul)
        out = np.where(ok, rx, 0).astype(np.int64) * self._rx_mul
        out[~ok] = -1
        return out

    def _item(self) -> Received:
        """Item ``_k`` of the batch (which must have one left): its samples validated, the stats moved past it."""
        k = self._k
        self._k = k + 1
        out: list = []
        f0, f1 = self._f0[k], self._f1[k]
        if f1 > f0:
            st = self.stats
            if self._sig is not None:
                st.signing.update(self._sig[f0:f1])
            if self._gapped:
                for stream, g in self._gapped.get(k, ()):
                    st.lost_by_stream[stream] += g
            fs = self._fs if self._fs is not None else self._samples()
            if f1 - f0 == 1:  # one frame (the loop of validate_frames, inlined)
                s = fs[f0]
                if s is not None:
                    reason = self._check(s)
                    if reason is None:
                        st.counts[type(s).__name__] += 1
                        out.append(s)
                    else:
                        count_rejected(st, type(s).__name__, self._fsys[f0], s, reason)
            else:
                validate_frames(st, self._check, fs, self._fsys, f0, f1, out)
        self._advance(k)
        return Received(self._rx[k] * self._rx_mul, "mavlink", self._data[self._starts[k]:self._ends[k]], out)

    # -------------------------------------------------------------------------------------------- blocks
    def next_block(self, timeout: float | None = None) -> "SampleBlock | None":
        """The next batch as columns, for ``gse.station.block_station`` (None at the end of a file, or when nothing
        arrived on a live link within ``timeout`` s). The station either takes it whole (``commit_block``) or
        reads its items one by one with ``read()`` — the same items as if ``next_block`` had not been called.
        Only between batches: ``read()`` must have used up the last one."""
        if self._k < self._ni:
            raise RuntimeError("next_block between batches only")
        if self._stopped or not self._next_batch(timeout):
            return None
        return SampleBlock(self)

    @property
    def block_pos(self) -> int:
        """The next item of the current batch that ``read()`` would return (``SampleBlock.n`` when used up)."""
        return self._k

    @property
    def unread(self) -> int:
        """Items of the current batch not handed out yet (a live run processes them before it ends)."""
        return self._ni - self._k

    def stats_at(self, k: int, counts: dict, start: int = 0, rejected=None) -> dict:
        """``stats.as_dict()`` as it will be after item ``k`` of the current batch, the source being at item
        ``start`` now (``block_pos``), given the samples accepted per type name in items ``start..k``
        (``counts``) and those the value checks rejected there (``rejected``: their counts by reason and by source,
        ``"type name/system id"``, as ``count_rejected`` keys them)."""
        st = self.stats
        d = st.as_dict()
        b_in, b_dec = self._bin[k], self._bdec[k]
        d.update(bytes_in=b_in, bytes_decoded=b_dec, bytes_skipped=self._bskip[k], frames_in=self._fin[k],
                 crc_failures=self._crc[k], unknown_ids=self._unk[k], lost_packets=self._lost[k])
        if self._bpend is not None:
            d["bytes_pending"] = self._bpend[k]
        if self._drop is not None:
            d["dropped"] = self._drop[k]
        if counts:
            c = st.counts.copy()
            c.update(counts)
            d["counts"] = dict(sorted(c.items()))
        if self._sig is not None:  # the signing outcomes of the frames of items start..k
            sg = st.signing.copy()
            sg.update(self._sig[self._f0[start]:self._f1[k]])
            d["signing"] = dict(sorted(sg.items()))
        if rejected:
            rj, by = st.rejected.copy(), st.rejected_by_source.copy()
            rj.update(rejected[0])
            by.update(rejected[1])
            d["rejected"], d["rejected_by_source"] = dict(sorted(rj.items())), dict(sorted(by.items()))
        if self._gapped:
            lb = st.lost_by_stream.copy()
            for i, gs in self._gapped.items():
                if start <= i <= k:
                    for stream, g in gs:
                        lb[stream] += g
            d["lost_by_stream"] = dict(sorted(lb.items()))
        return d

    def commit_block(self, start: int, end: int, counts: dict, rejected=()) -> None:
        """The station took items ``start..end-1`` of the current batch (``start`` = ``block_pos`` < ``end``):
        move the stats to their values after item ``end-1``, as reading those items would (``counts``: samples
        accepted per type name; ``rejected``: those the value checks rejected, ``(type name, system id, reason)``,
        counted as ``count_rejected`` counts them, without the log entry the station would take at once);
        ``read()`` goes on from item ``end``."""
        st = self.stats
        if self._sig is not None:
            st.signing.update(self._sig[self._f0[start]:self._f1[end - 1]])
        for name, sysid, reason in rejected:
            st.rejected[reason] += 1
            st.rejected_by_source["%s/%d" % (name, sysid)] += 1
        for i in sorted(self._gapped):
            if start <= i < end:
                for stream, g in self._gapped[i]:
                    st.lost_by_stream[stream] += g
        st.counts.update(counts)
        self._advance(end - 1)
        self._k = end


class BulkTlogSource(Batched, TlogSource):
    """A ``.tlog`` file, item for item like ``TlogSource`` (same arguments, same items and stats), decoded a block at
    a time. ``block_size``: bytes read per block."""

    _rx_mul = 1000  # record time stamps are µs

    def __init__(self, path, *, limits=None, signing_key=None, max_step_s: float = 86400.0,
                 block_size: int = DEFAULT_BLOCK) -> None:
        super().__init__(path, limits=limits, signing_key=signing_key, max_step_s=max_step_s)
        self._block = max(int(block_size), TLOG_LOOKAHEAD)
        self._state = self.decoder.frame_state
        self._check = self.decoder.validator.check
        self._data = b""
        self._arr = np.frombuffer(self._data, np.uint8)
        self._dpos = 0  # where the next item starts in _data
        self._gq = -1  # >= 0: a garbage run starts at _dpos, its record search resumes here
        self._has_last = False
        self._last = 0  # time stamp of the last record, µs
        m = self._max_step_us
        self._step_mag = np.uint64(min(abs(m), (1 << 64) - 1))
        self._step_neg = m < 0
        self._done = False

    # -------------------------------------------------------------------------------------------- batches
    def _next_batch(self, timeout: float | None = None) -> bool:
        """Cut and decode the next items; False at the end of the file (the source is then exhausted)."""
        self._fs = self._fsys = self._sig = None  # the last batch's samples: consumed, not to be held twice
        while not self._done:
            avail = len(self._data) - self._dpos
            cap = avail // 8 + 3  # records take >= 16 bytes, garbage runs lie between records
            s_start, s_end = np.empty(cap, np.int64), np.empty(cap, np.int64)
            s_time, s_kind = np.empty(cap, np.uint64), np.empty(cap, np.uint8)
            ni, pos, gq, has_last, last, done = segment_tlog(
                self._arr, self._eof, self._dpos, self._gq, self._has_last, np.uint64(self._last), self._step_mag,
                self._step_neg, s_start, s_end, s_time, s_kind)
            self._dpos, self._gq, self._has_last, self._last = int(pos), int(gq), bool(has_last), int(last)
            self._done = bool(done)
            if ni:
                last = ni - 1
                if s_kind[last] == 0 and self._eof and s_end[last] == len(self._data):  # TlogSource.truncated
                    self.truncated = tlog_cut_record(self._data[int(s_start[last]):int(s_end[last])])
                self._batch(s_start[:ni], s_end[:ni], s_time[:ni], s_kind[:ni])
                return True
            if self._done:
                break
            more = self._f.read(self._block)
            self._eof = len(more) < self._block
            if self._gq >= 0:
                self._gq -= self._dpos
            self._data = self._data[self._dpos:] + more
            self._arr = np.frombuffer(self._data, np.uint8)
            self._dpos = 0
        self._stopped = True
        return False

    def _batch(self, starts, ends, times, kinds) -> None:
        tab, sf, sc, su = scan_segments(self._arr, starts, ends, True)
        accepted, reasons, gaps = self._state.accept(self._data, tab)
        self._rec = (self.records + np.cumsum(kinds, dtype=np.int64)).tolist()
        self._take(self._data, self._arr, tab, sf, sc, su, accepted, reasons, gaps, times, starts, ends)

    # -------------------------------------------------------------------------------------------- Source
    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped or (self._k >= self._ni and not self._next_batch()):
            return None
        return self._item()

    def sample_batches(self):
        """The remaining samples a block at a time, as lists, without ``Received`` items (the fast way to decode a
        whole file). After each list the stats and ``records`` are those after the block's last item; at the end
        the source is exhausted."""
        while not self._stopped:
            k = self._k
            if k >= self._ni:
                self._next_batch()
                continue
            st = self.stats
            f0, last = self._f0[k], self._ni - 1
            if self._sig is not None:
                st.signing.update(self._sig[f0:])
            for i in sorted(self._gapped):
                if i >= k:
                    for stream, g in self._gapped[i]:
                        st.lost_by_stream[stream] += g
            out: list = []
            validate_frames(st, self._check, self._samples(), self._fsys, f0, self._f1[last], out)
            self._advance(last)
            self._k = self._ni
            yield out

    def read_samples(self) -> list:
        """Every remaining sample in one list (``sample_batches`` joined)."""
        out: list = []
        for batch in self.sample_batches():
            out += batch
        return out


class StreamBatched(Batched):
    """Raw units decoded as one MAVLink stream, a batch at a time: ``decoder`` (a ``MavlinkDecoder``) holds the
    bytes of an incomplete frame from one batch to the next."""

    def _stream_batch(self, rx: list, datas: list, final: bool = False) -> None:
        """Decode the raw units ``datas`` (received at ``rx``, ns) as the continuation of the stream: the bytes held
        for an incomplete frame first; ``final``: then flushed (``MavlinkDecoder.flush`` after the last unit)."""
        try:
            rx_arr = np.array(rx, np.int64)
        except OverflowError:  # a recorded time that is no time: the block station hands it to Python
            rx_arr = np.array([t if -(1 << 63) <= t < (1 << 63) else -1 for t in rx], np.int64)
        dec = self.decoder
        held = dec.held
        data = held + b"".join(datas) if held else b"".join(datas)
        arr = np.frombuffer(data, np.uint8)
        lens = np.fromiter(map(len, datas), np.int64, len(datas))
        ends = len(held) + np.cumsum(lens)
        starts = ends - lens
        tab, sf, sc, su, consumed = scan_stream(arr, ends, final)
        accepted, reasons, gaps = dec.frame_state.accept(data, tab)
        self._take(data, arr, tab, sf, sc, su, accepted, reasons, gaps, rx_arr, starts, ends, consumed, rx)
        dec.held = data[int(consumed[-1]):]

    def read(self, timeout: float | None = None) -> Received | None:
        if self._k >= self._ni and (self._stopped or not self._next_batch(timeout)):
            return None
        return self._item()

    def drain(self) -> Received | None:
        """End of a live run: the held bytes flushed (``Source.drain``), once every received item was read."""
        if self._k < self._ni:
            raise RuntimeError("drain with received items unread")
        return super().drain()


class _ChunkBatched(StreamBatched):
    """A byte stream (TCP, serial) read a batch at a time: every chunk already readable (``_read_chunks``). Items:
    with ``frame_items`` (the default) one per frame a chunk completes (a chunk cut after each frame that ends
    inside it, the rest of the chunk its last item), so that the block station takes them as it takes datagrams;
    without, one per chunk read, as the per-item source's ``read`` returns them. Either way the items are pieces of
    the stream as the kernel delivered it, received when their chunk was read, and their samples and counters are
    what ``MavlinkDecoder.feed`` of each piece gives. After a disconnect, once its items are read, the decoder's
    flush is one more item (no raw bytes), handed out by ``read`` only if it gives samples, as the per-item
    source's ``read`` does."""

    frame_items = True
    _flush_due = False  # the link closed: the flush is the next batch
    _flush_item = False  # the current batch is that flush

    def _next_batch(self, timeout: float | None = None) -> bool:
        self._fs = self._fsys = self._sig = None
        self._flush_item = False
        if self._flush_due:
            self._flush_due = False
            self._flush_item = True
            self._closed()
            self._stream_batch([time.time_ns()], [b""], final=True)
            return True
        times, datas = self._read_chunks(timeout)
        if not datas:
            return self._next_batch() if self._flush_due else False
        if self.frame_items:
            times, datas = self._frame_pieces(times, datas)
        self._stream_batch(times, datas)
        return True

    def _frame_pieces(self, times: list, datas: list) -> tuple[list, list]:
        """The chunks cut after every frame that ends inside one (the stream's frames do not depend on where it is
        cut: one scan finds them), each piece with its chunk's receive time."""
        held = self.decoder.held
        data = held + b"".join(datas)
        lens = np.fromiter(map(len, datas), np.int64, len(datas))
        ends = len(held) + np.cumsum(lens)
        tab = scan_stream(np.frombuffer(data, np.uint8), ends)[0]
        cuts = np.union1d(tab.offset + tab.length, ends)
        cuts = cuts[cuts > len(held)]
        if len(cuts) == len(ends):
            return times, datas
        chunk = np.searchsorted(ends, cuts).tolist()
        cl = cuts.tolist()
        starts = [len(held)] + cl[:-1]
        return [times[c] for c in chunk], [data[a:b] for a, b in zip(starts, cl)]

    def _closed(self) -> None:
        """The link closed and its flush is made."""

    def read(self, timeout: float | None = None) -> Received | None:
        item = super().read(timeout)
        if item is not None and self._flush_item:
            if not item.samples:
                return None
            item.flush = True
        return item


class BulkTcpSource(_ChunkBatched, TcpSource):
    """``tcp:`` / ``tcpin:`` like ``TcpSource`` (same arguments and connection handling: a disconnect flushes the
    decoder, then a client source is exhausted and a server waits for the next client; ``rx_time_ns`` the host clock
    when a chunk was read), read and decoded a batch at a time: every chunk already readable, up to ``block_size``
    bytes; items as ``_ChunkBatched`` says (``frame_items=False``: one per chunk ``recv`` returns, TcpSource's)."""

    def __init__(self, host: str, port: int, *, server: bool, limits=None, signing_key=None,
                 connect_timeout: float = 5.0, block_size: int = DEFAULT_BLOCK, frame_items: bool = True) -> None:
        super().__init__(host, port, server=server, limits=limits, signing_key=signing_key,
                         connect_timeout=connect_timeout)
        self._check = self.decoder.validator.check
        self._block = max(int(block_size), READ_SIZE)
        self.frame_items = frame_items

    def _read_chunks(self, timeout):
        times, datas, total = [], [], 0
        if self.conn is None:
            if self.listener is None or not wait_readable(self.listener, timeout):
                return times, datas
            self.conn, _ = self.listener.accept()
            self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            timeout = 0
        conn, now = self.conn, time.time_ns
        while total < self._block and wait_readable(conn, timeout):
            timeout = 0
            try:
                data = conn.recv(READ_SIZE)
            except OSError:
                data = b""
            if not data:  # peer closed: the flush follows the items read so far
                conn.close()
                self.conn = None
                self._flush_due = True
                break
            times.append(now())
            datas.append(data)
            total += len(data)
        return times, datas

    def _closed(self) -> None:
        if not self.server:
            self._stopped = True


class BulkSerialSource(_ChunkBatched, SerialSource):
    """A serial port like ``SerialSource`` (same arguments; ``rx_time_ns`` the host clock when a chunk was read),
    read and decoded a batch at a time: every chunk already waiting, and those that follow within ``coalesce_s``
    seconds of the last (a tty hands over a few KiB at a time), up to ``block_size`` bytes; items as
    ``_ChunkBatched`` says (``frame_items=False``: one per chunk read, SerialSource's)."""

    def __init__(self, device: str, baud: int = 115200, *, limits=None, signing_key=None,
                 block_size: int = DEFAULT_BLOCK, frame_items: bool = True, coalesce_s: float = 0.001) -> None:
        super().__init__(device, baud, limits=limits, signing_key=signing_key)
        self._check = self.decoder.validator.check
        self._block = max(int(block_size), READ_SIZE)
        self.frame_items = frame_items
        self.coalesce_s = max(0.0, float(coalesce_s))

    def _read_chunks(self, timeout):
        import serial

        times, datas, total = [], [], 0
        port, now = self.port, time.time_ns
        try:
            waiting = port.in_waiting
            if not waiting and not wait_readable(port.fileno(), timeout):
                return times, datas
            while total < self._block:
                data = port.read(max(1, min(waiting, self._block - total)))
                if not data:
                    break
                times.append(now())
                datas.append(data)
                total += len(data)
                waiting = port.in_waiting
                if not waiting and not (self.coalesce_s and wait_readable(port.fileno(), self.coalesce_s)):
                    break
        except (serial.SerialException, OSError, TypeError, ValueError):
            pass
        return times, datas


class BulkUdpSource(StreamBatched, UdpSource):
    """``udpin:`` / ``udpout:`` like ``UdpSource`` (same arguments, same items and stats: one item per datagram,
    ``rx_time_ns`` the host clock when it was read, the kernel's drop count in ``stats.dropped``), received and
    decoded a batch at a time: every datagram already queued, up to ``block_size`` bytes or ``max_datagrams``."""

    def __init__(self, host: str, port: int, *, listen: bool, limits=None, signing_key=None,
                 block_size: int = DEFAULT_BLOCK, max_datagrams: int = MAX_DATAGRAMS) -> None:
        super().__init__(host, port, listen=listen, limits=limits, signing_key=signing_key)
        self._check = self.decoder.validator.check
        self._block = max(int(block_size), READ_SIZE)
        self._max_units = max(1, int(max_datagrams))
        self._drop = []

    def _next_batch(self, timeout: float | None = None) -> bool:
        """Receive every datagram already queued (waiting up to ``timeout`` s for the first) and decode them; False
        if none came."""
        self._fs = self._fsys = self._sig = None
        times, datas, drops = [], [], []
        total, dropped, addr = 0, self.stats.dropped, None
        recv, now = self.sock.recvmsg, time.time_ns
        while total < self._block and len(datas) < self._max_units:
            try:
                data, anc, _flags, addr = recv(READ_SIZE, RXQ_OVFL_SPACE)
            except BlockingIOError:
                if datas or not wait_readable(self.sock, timeout):
                    break
                timeout = 0
                continue
            except OSError:  # e.g. ICMP port unreachable reported on the next recv
                break
            times.append(now())
            if anc:
                dropped = kernel_drops(anc, dropped)
            drops.append(dropped)
            datas.append(data)
            total += len(data)
        if not datas:
            return False
        if self.listen:
            self.peer = addr
        self._drop = drops
        self._stream_batch(times, datas)
        return True

#: Item kinds of a ``SampleBlock``: the kind codes of ``decoders.samples.KIND``, per message id.
KIND_OF_MSG = {}
for _cls, _code in KIND.items():
    KIND_OF_MSG[next(m for m, lay in LAYOUTS.items() if lay.name == SAMPLE_FIELDS[_cls][0])] = _code
#: Message ids that give a sample.
_SAMPLE_MSGS = np.array(sorted(SAMPLE_MAKERS), np.int64)


#: ``SampleBlock.kind`` of an item that carries no sample (only frames without one — a heartbeat —, garbage, part of
#: a frame) and nothing rejected: the station only records its raw bytes.
NO_SAMPLE = -2


class SampleBlock:
    """One batch of a bulk source as columns, without sample objects.

    Per item ``k``: ``rx_ns`` (receive time, ns since the Unix epoch; −1 where it does not fit in int64),
    ``kind`` (0 gyro, 1 ACS attitude, 2 onboard estimate, 3 status; ``NO_SAMPLE`` for raw bytes without a sample;
    −1 otherwise: several frames, a frame the block station does not model, an empty unit, a decoder's flush
    (``Received.flush``: no raw unit, so ``Station.process``'s), ``sysid``, ``row``
    (its row in ``records[kind]``, the payloads as the message's structured dtype, wire values as the decoder reads
    them), the raw unit ``buf[starts[k]:ends[k]]``, and the link counters after it: ``frames_in``, ``lost``,
    ``crc`` (``malformed`` does not change inside a batch). ``signed``: the link checks signatures (items carry
    signing outcomes the block station does not model)."""

    transport = "mavlink"
    raw_topic = "/raw/mavlink"
    validated = False  # the station checks the samples' values and times (the kernel, or Station.process)

    def __init__(self, src: Batched) -> None:
        self.source = src
        n = self.n = src._ni
        tab = src._tab
        sf = src._sf
        f0 = np.concatenate((np.zeros(1, np.int64), sf[:-1]))
        single = (sf - f0) == 1
        fr = np.where(single, f0, 0)
        kind = np.full(n, -1, np.int64)
        row = np.zeros(n, np.int64)
        self.records = {}
        if len(tab):
            msgid = tab.msgid[fr]
            ok = single & src._accepted[fr]
            for mid, code in KIND_OF_MSG.items():
                sel = ok & (msgid == mid)
                idx = np.flatnonzero(sel)
                kind[idx] = code
                row[idx] = np.arange(len(idx))
                self.records[code] = payload_records(src._arr, tab, mid, _frame_mask(len(tab), fr[idx]))
            self.sysid = tab.sysid[fr].astype(np.int64)
            gives = src._accepted & np.isin(tab.msgid, _SAMPLE_MSGS)
            cum = np.concatenate((np.zeros(1, np.int64), np.cumsum(gives)))
            none = cum[sf] == cum[f0]
        else:
            self.sysid = np.zeros(n, np.int64)
            none = np.ones(n, np.bool_)
        self.starts, self.ends = src._starts_arr, src._ends_arr
        kind[none & (self.ends > self.starts)] = NO_SAMPLE
        if getattr(src, "_flush_item", False):  # a link's flush after a disconnect (_ChunkBatched): not a raw unit
            kind[:] = -1
        self.kind, self.row = kind, row
        self.rx_ns = src.rx_ns()
        self.buf = src._arr
        self.frames_in = np.asarray(src._fin, np.int64)
        self.lost = np.asarray(src._lost, np.int64)
        self.crc = np.asarray(src._crc, np.int64)
        self.malformed = src.stats.malformed
        self.signed = src._sig is not None

    def first_sample(self) -> tuple[int, int] | None:
        """(receive time ns, payload time µs) of the batch's first payload sample (as decoded, not yet validated),
        or None: what a HIL stimulus anchors its clock on."""
        idx = np.flatnonzero(self.kind >= 0)
        if not len(idx):
            return None
        k = int(idx[0])
        return int(self.rx_ns[k]), int(self.records[int(self.kind[k])]["time_usec"][self.row[k]])


def _frame_mask(n: int, frames: np.ndarray) -> np.ndarray:
    m = np.zeros(n, np.bool_)
    m[frames] = True
    return m
