"""``BulkTlogSource``: a ``.tlog`` read in large blocks through the bulk MAVLink path (``decoders.bulk_mavlink``).

It yields the same ``Received`` items as ``TlogSource`` (the readable per-record reference), in the same order, with
the same ``rx_time_ns``, raw bytes and samples, and after every ``read()`` the same ``LinkStats`` (every counter,
``rejected_log`` entries included) and ``records``. Per block (``block_size`` bytes, default 256 KiB, plus the few
hundred bytes a record decision looks ahead; a garbage run longer than a block is held whole, as ``TlogSource``
holds it) the compiled segmenter cuts the items exactly where ``TlogSource.read`` would (records, plausible time
stamps, clock resets, garbage runs), the compiled scanner frames each item as one ``feed`` + ``flush`` of the
decoder, and the payloads become samples per message type; ``read()`` then hands out one item at a time, moving the
stats to their running totals at that item and validating its samples.
"""

from __future__ import annotations

import numpy as np

from .bulk_mavlink import (LAYOUTS, SAMPLE_FIELDS, TLOG_LOOKAHEAD, _FrameState, _reject, _segment_tlog, _validate,
                           payload_records, samples_of, scan_segments)
from .mavlink_sources import TlogSource
from .samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus
from .source import Received

DEFAULT_BLOCK = 256 << 10


class BulkTlogSource(TlogSource):
    """A ``.tlog`` file, item for item like ``TlogSource`` (same arguments, same items and stats), decoded a block at
    a time. ``block_size``: bytes read per block."""

    def __init__(self, path, *, limits=None, signing_key=None, max_step_s: float = 86400.0,
                 block_size: int = DEFAULT_BLOCK) -> None:
        super().__init__(path, limits=limits, signing_key=signing_key, max_step_s=max_step_s)
        self._block = max(int(block_size), TLOG_LOOKAHEAD)
        self._state = _FrameState(self.decoder)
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
        self._k = self._ni = 0

    # -------------------------------------------------------------------------------------------- batches
    def _next_batch(self) -> bool:
        """Cut and decode the next items; False at the end of the file."""
        self._fs = self._fsys = self._sig = None  # the last batch's samples: consumed, not to be held twice
        while not self._done:
            avail = len(self._data) - self._dpos
            cap = avail // 8 + 3  # records take >= 16 bytes, garbage runs lie between records
            s_start, s_end = np.empty(cap, np.int64), np.empty(cap, np.int64)
            s_time, s_kind = np.empty(cap, np.uint64), np.empty(cap, np.uint8)
            ni, pos, gq, has_last, last, done = _segment_tlog(
                self._arr, self._eof, self._dpos, self._gq, self._has_last, np.uint64(self._last), self._step_mag,
                self._step_neg, s_start, s_end, s_time, s_kind)
            self._dpos, self._gq, self._has_last, self._last = int(pos), int(gq), bool(has_last), int(last)
            self._done = bool(done)
            if ni:
                self._batch(ni, s_start[:ni], s_end[:ni], s_time[:ni], s_kind[:ni])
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
        return False

    def _batch(self, ni, starts, ends, times, kinds) -> None:
        st = self.stats
        arr = self._arr
        tab, sf, sc, su = scan_segments(arr, starts, ends, True)
        accepted, reasons, gaps = self._state.accept(self._data, tab)
        self._tab, self._accepted, self._sf = tab, accepted, sf
        self._fs = None  # the sample objects, made when an item is read (``_samples``): a block may not need them
        self._fsys = None
        self._sig = reasons
        cum_dec = np.concatenate((np.zeros(1, np.int64), np.cumsum(np.where(accepted, tab.length, 0))))
        cum_gap = np.concatenate((np.zeros(1, np.int64), np.cumsum(gaps)))
        f1 = sf.tolist()
        self._f1 = f1
        self._f0 = [0] + f1[:-1]
        self._bin = (st.bytes_in + np.cumsum(ends - starts)).tolist()
        self._bdec = (st.bytes_decoded + cum_dec[sf]).tolist()
        self._fin = (st.frames_in + sf).tolist()
        self._crc = (st.crc_failures + sc).tolist()
        self._unk = (st.unknown_ids + su).tolist()
        self._lost = (st.lost_packets + cum_gap[sf]).tolist()
        self._rec = (self.records + np.cumsum(kinds, dtype=np.int64)).tolist()
        self._rx = times.tolist()
        self._rx_arr, self._starts_arr, self._ends_arr = times, starts, ends
        self._starts = starts.tolist()
        self._ends = ends.tolist()
        gapped = {}  # item -> [(stream, lost)]
        gf = np.flatnonzero(gaps)
        if len(gf):
            items = np.searchsorted(sf, gf, side="right")
            for k, f, g in zip(items.tolist(), gf.tolist(), gaps[gf].tolist()):
                gapped.setdefault(k, []).append(("%d/%d" % (int(tab.sysid[f]), int(tab.compid[f])), g))
        self._gapped = gapped
        self._k, self._ni = 0, ni

    def _samples(self) -> list:
        """The batch's sample objects (one entry per frame, None for frames without one), made once."""
        if self._fs is None:
            self._fs = samples_of(self._arr, self._tab, self._accepted)
            self._fsys = self._tab.sysid.tolist()
        return self._fs

    def _advance(self, k: int) -> None:
        """The stats and ``records`` as ``TlogSource`` leaves them after its item ``k`` of this batch."""
        st = self.stats
        b_in, b_dec = self._bin[k], self._bdec[k]
        st.bytes_in = b_in
        st.bytes_decoded = b_dec
        st.bytes_skipped = b_in - b_dec
        st.frames_in = self._fin[k]
        st.crc_failures = self._crc[k]
        st.unknown_ids = self._unk[k]
        st.lost_packets = self._lost[k]
        self.records = self._rec[k]

    # -------------------------------------------------------------------------------------------- blocks
    def next_block(self) -> "SampleBlock | None":
        """The next batch as columns, for ``gse.block_station`` (None at the end of the file). The station either
        takes it whole (``commit_block``) or reads its items one by one with ``read()`` — the same items as if
        ``next_block`` had not been called. Only between batches: ``read()`` must have used up the last one."""
        if self._stopped or self._k < self._ni:
            raise RuntimeError("next_block between batches only")
        if not self._next_batch():
            self._stopped = True
            return None
        return SampleBlock(self)

    @property
    def block_pos(self) -> int:
        """The next item of the current batch that ``read()`` would return (``SampleBlock.n`` when used up)."""
        return self._k

    def stats_at(self, k: int, counts: dict, start: int = 0) -> dict:
        """``stats.as_dict()`` as it will be after item ``k`` of the current batch, the source being at item
        ``start`` now (``block_pos``), given the samples accepted per type name in items ``start..k``
        (``counts``). Without signing only."""
        st = self.stats
        d = st.as_dict()
        b_in, b_dec = self._bin[k], self._bdec[k]
        d.update(bytes_in=b_in, bytes_decoded=b_dec, bytes_skipped=b_in - b_dec, frames_in=self._fin[k],
                 crc_failures=self._crc[k], unknown_ids=self._unk[k], lost_packets=self._lost[k])
        if counts:
            c = st.counts.copy()
            c.update(counts)
            d["counts"] = dict(sorted(c.items()))
        if self._gapped:
            lb = st.lost_by_stream.copy()
            for i, gs in self._gapped.items():
                if start <= i <= k:
                    for stream, g in gs:
                        lb[stream] += g
            d["lost_by_stream"] = dict(sorted(lb.items()))
        return d

    def commit_block(self, start: int, end: int, counts: dict) -> None:
        """The station took items ``start..end-1`` of the current batch (``start`` = ``block_pos`` < ``end``):
        move the stats and ``records`` to their values after item ``end-1``, as reading those items would
        (``counts``: samples accepted per type name); ``read()`` goes on from item ``end``."""
        st = self.stats
        for i in sorted(self._gapped):
            if start <= i < end:
                for stream, g in self._gapped[i]:
                    st.lost_by_stream[stream] += g
        st.counts.update(counts)
        self._advance(end - 1)
        self._k = end

    # -------------------------------------------------------------------------------------------- Source
    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped:
            return None
        k = self._k
        if k >= self._ni:
            if not self._next_batch():
                self._stopped = True
                return None
            k = 0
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
            if f1 - f0 == 1:  # a record: one frame (the loop of _validate, inlined)
                s = fs[f0]
                if s is not None:
                    reason = self._check(s)
                    if reason is None:
                        st.counts[type(s).__name__] += 1
                        out.append(s)
                    else:
                        _reject(st, type(s).__name__, self._fsys[f0], s, reason)
            else:
                _validate(st, self._check, fs, self._fsys, f0, f1, out)
        self._advance(k)
        return Received(self._rx[k] * 1000, "mavlink", self._data[self._starts[k]:self._ends[k]], out)

    def sample_batches(self):
        """The remaining samples a block at a time, as lists, without ``Received`` items (the fast way to decode a
        whole file). After each list the stats and ``records`` are those after the block's last item; at the end
        the source is exhausted."""
        while not self._stopped:
            k = self._k
            if k >= self._ni:
                if not self._next_batch():
                    self._stopped = True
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
            _validate(st, self._check, self._samples(), self._fsys, f0, self._f1[last], out)
            self._advance(last)
            self._k = self._ni
            yield out

    def read_samples(self) -> list:
        """Every remaining sample in one list (``sample_batches`` joined)."""
        out: list = []
        for batch in self.sample_batches():
            out += batch
        return out


#: Item kinds of a ``SampleBlock``: the sample type codes of ``gse.block_station`` (its payload-time rank).
KIND_OF_MSG = {}
for _cls, _code in ((GyroSample, 0), (AcsAttitude, 1), (OnboardEstimate, 2), (PayloadStatus, 3)):
    KIND_OF_MSG[next(m for m, lay in LAYOUTS.items() if lay.name == SAMPLE_FIELDS[_cls][0])] = _code


class SampleBlock:
    """One batch of a ``BulkTlogSource`` as columns, without sample objects.

    Per item ``k``: ``rx_us`` (record time stamp, µs), ``kind`` (0 gyro, 1 ACS attitude, 2 onboard estimate,
    3 status; −1 when the item is not exactly one accepted frame of one of those), ``sysid``, ``row`` (its row in
    ``records[kind]``, the payloads as the message's structured dtype, wire values as the decoder reads them),
    the raw unit ``buf[starts[k]:ends[k]]``, and the link counters after it: ``frames_in``, ``lost``, ``crc``
    (``malformed`` does not change inside a batch). ``signed``: the link checks signatures (items carry signing
    outcomes the block station does not model)."""

    def __init__(self, src: BulkTlogSource) -> None:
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
        else:
            self.sysid = np.zeros(n, np.int64)
        self.kind, self.row = kind, row
        self.rx_us = src._rx_arr
        self.buf = src._arr
        self.starts, self.ends = src._starts_arr, src._ends_arr
        self.frames_in = np.asarray(src._fin, np.int64)
        self.lost = np.asarray(src._lost, np.int64)
        self.crc = np.asarray(src._crc, np.int64)
        self.malformed = src.stats.malformed
        self.signed = src._sig is not None


def _frame_mask(n: int, frames: np.ndarray) -> np.ndarray:
    m = np.zeros(n, np.bool_)
    m[frames] = True
    return m
