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

from .bulk_mavlink import TLOG_LOOKAHEAD, _FrameState, _reject, _segment_tlog, _validate, samples_of, scan_segments
from .mavlink_sources import TlogSource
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
        self._fs = samples_of(arr, tab, accepted)
        self._fsys = tab.sysid.tolist()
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
            if f1 - f0 == 1:  # a record: one frame (the loop of _validate, inlined)
                s = self._fs[f0]
                if s is not None:
                    reason = self._check(s)
                    if reason is None:
                        st.counts[type(s).__name__] += 1
                        out.append(s)
                    else:
                        _reject(st, type(s).__name__, self._fsys[f0], s, reason)
            else:
                _validate(st, self._check, self._fs, self._fsys, f0, f1, out)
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
            _validate(st, self._check, self._fs, self._fsys, f0, self._f1[last], out)
            self._advance(last)
            self._k = self._ni
            yield out

    def read_samples(self) -> list:
        """Every remaining sample in one list (``sample_batches`` joined)."""
        out: list = []
        for batch in self.sample_batches():
            out += batch
        return out
