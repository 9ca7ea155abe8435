"""An MCAP log as a source: its raw packet channel (``/raw/mavlink`` or ``/raw/can``) decoded again.

The recorder stores every raw unit exactly as it arrived, so feeding them to a fresh decoder reproduces the
original samples and link statistics. A truncated log is read up to its last complete record and says so in
``truncated``.

The raw units come from ``gse.recording.raw_reader.iter_raw_bulk`` (chunks scanned in bulk); ``bulk=False`` reads them with
``gse.recording.logread.iter_raw``, the readable reference (the same items, order and ``truncated``/``read_error``).
"""

from __future__ import annotations

import os
from collections import deque
from itertools import islice

from decoders.bulk_can import CanDecoder, FrameBlock, CanItems
from decoders.bulk_mavlink import BulkMavlinkDecoder
from decoders.bulk_sources import DEFAULT_BLOCK, StreamBatched
from decoders.mavlink import MavlinkDecoder
from decoders.source import Received, Source, SourceError

from gse.recording.logread import iter_raw
from gse.recording.raw_reader import iter_raw_bulk


#: CAN raw units decoded per block
CAN_BLOCK = 4096


class McapRawSource(Source):
    """Re-decodes the raw channel of a gse MCAP log. ``transport`` is known after the first raw unit.

    ``bulk``: read the raw units with the bulk reader (default) or, False, with the reference ``iter_raw``."""

    is_file = True

    def __init__(self, path, *, limits=None, signing_key=None, bulk: bool = True) -> None:
        super().__init__()
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise SourceError(f"{self.path}: no such file")
        self._limits = limits
        self._signing_key = signing_key
        self._decoder = None
        self._can_queue: deque = deque()
        try:
            self._it = iter_raw_bulk(self.path) if bulk else iter_raw(self.path)
        except Exception as e:  # an unreadable header: one line, exit 2 at the command
            raise SourceError(f"{self.path}: not a readable MCAP log ({e})") from None
        self._peek = next(self._it, None)  # the first raw unit: the log's transport, known now
        if self._peek is not None:
            self.transport = self._peek.transport

    @property
    def truncated(self) -> bool:
        return bool(self._it.truncated)

    @property
    def read_error(self) -> str | None:
        return self._it.error

    def _decoder_for(self, transport: str):
        if self._decoder is None:
            self.transport = transport
            if transport == "can":
                self._decoder = CanDecoder(self._limits)
            else:
                self._decoder = MavlinkDecoder(self._limits, self._signing_key)
            self.stats = self._decoder.stats
        return self._decoder

    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped:
            return None
        if self._can_queue:
            return self._can_next()
        try:
            r, self._peek = (self._peek, None) if self._peek is not None else (next(self._it), None)
        except StopIteration:
            if self._decoder is not None:
                tail = self._decoder.flush()
                self._stopped = True
                if tail:
                    return Received(rx_time_ns=0, transport=self.transport, raw=b"", samples=tail, flush=True)
            self._stopped = True
            return None
        dec = self._decoder_for(r.transport)
        if self.transport == "can":  # the CAN decoder takes the raw units a block at a time
            return self._can_item(r)
        r.samples = dec.feed(r.raw, r.rx_time_ns)
        return r

    def _can_item(self, r: Received) -> Received:
        """``r`` and up to ``CAN_BLOCK - 1`` raw units after it decoded as one block; the items are handed out one
        per ``read``, each with the statistics of its moment (``BlockResult.apply``)."""
        batch = [r, *islice(self._it, CAN_BLOCK - 1)]
        res = self._decoder.decode(FrameBlock.from_frames([x.raw for x in batch], self._decoder.width))
        self._can_queue = deque(zip(batch, res.samples))
        self._can_result, self._can_j = res, 0
        return self._can_next()

    def _can_next(self) -> Received:
        item, smp = self._can_queue.popleft()
        self._can_result.apply(self.stats, self._can_j)
        self._can_j += 1
        item.samples = [] if smp is None else [smp]
        return item


class McapStreamSource(StreamBatched, McapRawSource):
    """The raw channel of a MAVLink log re-decoded a batch at a time (``block_size`` bytes or ``max_units`` raw
    units), as one stream: item for item what ``McapRawSource`` gives (same items, samples and stats, the held
    frame flushed at the end), and whole batches (``next_block``) for ``gse.station.block_station``."""

    def __init__(self, path, *, limits=None, signing_key=None, block_size: int = DEFAULT_BLOCK,
                 max_units: int = 4096) -> None:
        super().__init__(path, limits=limits, signing_key=signing_key)
        if self.transport not in ("", "mavlink"):
            self.close()
            raise SourceError(f"{self.path}: a {self.transport} log, not MAVLink")
        self.transport = "mavlink"
        self.decoder = BulkMavlinkDecoder(limits, signing_key)
        self.stats = self.decoder.stats
        self._check = self.decoder.validator.check
        self._block = max(int(block_size), 1)
        self._max_units = max(1, int(max_units))
        self._eof = False  # the log was read to its end (not stopped): the held frame is flushed then
        self._tail_done = False

    def _next_batch(self, timeout: float | None = None) -> bool:
        self._fs = self._fsys = self._sig = None
        rx, datas, total = [], [], 0
        while total < self._block and len(datas) < self._max_units:
            if self._peek is not None:
                r, self._peek = self._peek, None
            else:
                r = next(self._it, None)
                if r is None:
                    self._eof = True
                    break
            rx.append(r.rx_time_ns)
            datas.append(r.raw)
            total += len(r.raw)
        if not datas:
            self._stopped = True
            return False
        self._stream_batch(rx, datas)
        return True

    def _tail(self) -> Received | None:
        """At the end of the log, once: what the decoder still holds, flushed (``McapRawSource``'s last item)."""
        if not self._eof or self._tail_done:
            return None
        self._tail_done = True
        samples = self.decoder.flush()
        return Received(rx_time_ns=0, transport="mavlink", raw=b"", samples=samples, flush=True) if samples else None

    def read(self, timeout: float | None = None) -> Received | None:
        if self._k < self._ni:
            return self._item()
        if not self._stopped and self._next_batch():
            return self._item()
        return self._tail()

    def drain(self) -> Received | None:
        """After the block path's last batch: the flushed tail (what ``read`` gives at the end)."""
        return self._tail()


class McapCanSource(CanItems, McapRawSource):
    """The raw channel of a CAN log re-decoded ``CAN_BLOCK`` raw units at a time: item for item what
    ``McapRawSource`` gives, and whole blocks (``next_block``, ``decoders.bulk_can.CanSampleBlock``) for
    ``gse.station.block_station``."""

    def __init__(self, path, *, limits=None) -> None:
        super().__init__(path, limits=limits)
        if self.transport != "can":
            self.close()
            raise SourceError(f"{self.path}: not a CAN log")
        self.decoder = self._decoder_for("can")
        self._init_items()

    def _next(self, timeout) -> bool:
        if self._stopped:
            return False
        batch = [] if self._peek is None else [self._peek]
        self._peek = None
        batch += islice(self._it, CAN_BLOCK - len(batch))
        if not batch:
            self.decoder.flush()
            self._stopped = True  # read to the end: exhausted
            return False
        frames = [x.raw for x in batch]
        self._result = self.decoder.decode(FrameBlock.from_frames(frames, self.decoder.width))
        self._events, self._pos = list(range(len(batch))), 0
        self._rx = [x.rx_time_ns for x in batch]
        self._frames, self._fields = frames, None
        return True


def open_mcap(path, *, limits=None, signing_key=None) -> McapRawSource:
    """A gse MCAP log as a source, in blocks the block station takes: a MAVLink log in batches
    (``McapStreamSource``), a CAN log a block of raw units at a time (``McapCanSource``); a log without raw units
    through ``McapRawSource``."""
    try:
        return McapStreamSource(path, limits=limits, signing_key=signing_key)
    except SourceError:
        if not os.path.isfile(os.fspath(path)):
            raise
    try:
        return McapCanSource(path, limits=limits)
    except SourceError:
        pass
    return McapRawSource(path, limits=limits, signing_key=signing_key)
