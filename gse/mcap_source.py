"""An MCAP log as a source: its raw packet channel (``/raw/mavlink`` or ``/raw/can``) decoded again.

The recorder stores every raw unit exactly as it arrived, so feeding them to a fresh decoder reproduces the
original samples and link statistics. A truncated log is read up to its last complete record and says so in
``truncated``.

The raw units come from ``gse.raw_reader.iter_raw_bulk`` (chunks scanned in bulk); ``bulk=False`` reads them with
``gse.logread.iter_raw``, the readable reference (the same items, order and ``truncated``/``read_error``).
"""

from __future__ import annotations

import os

from decoders.can import CanDecoder
from decoders.mavlink import MavlinkDecoder
from decoders.source import Received, Source, SourceError

from .logread import iter_raw
from .raw_reader import iter_raw_bulk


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
        try:
            self._it = iter_raw_bulk(self.path) if bulk else iter_raw(self.path)
        except Exception as e:  # an unreadable header: one line, exit 2 at the command
            raise SourceError(f"{self.path}: not a readable MCAP log ({e})") from None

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
        try:
            r = next(self._it)
        except StopIteration:
            if self._decoder is not None:
                tail = self._decoder.flush()
                self._stopped = True
                if tail:
                    return Received(rx_time_ns=0, transport=self.transport, raw=b"", samples=tail)
            self._stopped = True
            return None
        dec = self._decoder_for(r.transport)
        r.samples = dec.feed(r.raw, r.rx_time_ns)
        return r
