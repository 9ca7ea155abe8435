"""The one face every source shows: live links and recorded files alike.

A source reads raw units from somewhere (a datagram or a chunk of a byte stream for MAVLink, one frame for CAN),
hands each to its decoder, and yields ``Received`` items: the raw unit with its ground receive time and the
samples decoded from it (possibly none: garbage, a partial frame, a rejected value). Keeping the raw unit next to
its samples lets the recorder store exactly what arrived, so a log can always be decoded again with the same
result and the same statistics.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field
from typing import Iterator

from .stats import LinkStats


class SourceError(Exception):
    """A source cannot be opened or read (bad path, port in use, no such interface). One-line message."""


@dataclass(frozen=True, slots=True)
class CanFrame:
    """A raw CAN (FD) frame as received. ``is_error_frame``: an error frame the bus or a log file reported (the
    decoder counts it as a CRC failure; it is recorded like any frame)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_fd: bool = False
    bitrate_switch: bool = False
    is_error_frame: bool = False


@dataclass(slots=True)
class Received:
    """One raw unit and what was decoded from it.

    ``rx_time_ns``: ground receive time (host clock, ns since the Unix epoch; for files, the time stamp the file
    recorded). ``transport``: ``"mavlink"`` or ``"can"``. ``raw``: the bytes as read (MAVLink) or the frame (CAN).
    ``flush``: the decoder's flush at the end of a link, connection or log (frames it held back, e.g. behind a false
    start): samples, but no raw unit read (``raw`` empty; the station's ``raw_units`` does not count it).
    """

    rx_time_ns: int
    transport: str
    raw: bytes | CanFrame
    samples: list = field(default_factory=list)
    flush: bool = False


class Source(abc.ABC):
    """A link or file that yields ``Received`` items and keeps ``LinkStats``.

    Iterating ends at the end of a file, at ``close()``, or (live links) when ``stop()`` is called from another
    thread; ``read(timeout)`` returns the next item or ``None`` on timeout. Sources are context managers.
    """

    #: ``"mavlink"`` or ``"can"``.
    transport: str = ""
    #: True for recorded files (iteration ends at the end of the file).
    is_file: bool = False

    def __init__(self) -> None:
        self.stats = LinkStats()
        self._stopped = False

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> Received | None:
        """The next item; ``None`` on timeout or when the source is exhausted (then ``exhausted`` is True)."""

    @property
    def exhausted(self) -> bool:
        """True once a file has been read to its end or the source was stopped/closed."""
        return self._stopped

    def drain(self) -> Received | None:
        """End of a live run: what the decoder still holds (an incomplete frame is counted as skipped, a frame held
        back by a false start is decoded), as one last item without raw bytes; None if nothing. Files do this
        themselves at their end."""
        dec = getattr(self, "decoder", None)
        if dec is None or self.is_file:
            return None
        samples = dec.flush()
        return Received(time.time_ns(), self.transport, b"", samples, flush=True) if samples else None

    def stop(self) -> None:
        """Ask a blocking ``read`` / the iterator to finish (safe from another thread or a signal handler)."""
        self._stopped = True

    def close(self) -> None:
        """Release the link or file. Idempotent."""
        self._stopped = True

    def __iter__(self) -> Iterator[Received]:
        while not self.exhausted:
            item = self.read(timeout=0.2)
            if item is not None:
                yield item

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
