"""CAN sources and writers: any python-can bus, and candump ``.log`` / Vector ``.asc`` / ``.blf`` files.

Specs (``open_can_source``):

- ``can:<interface>:<channel>[:<bitrate>]`` — a live python-can bus, e.g. ``can:virtual:chan0``,
  ``can:socketcan:can0``, ``can:pcan:PCAN_USBBUS1:500000``. The bus is opened with CAN FD on (``fd=True``);
  further keyword arguments go to ``can.Bus`` (``data_bitrate=...``). A bus source can ``send`` (the uplink, or a
  simulated payload on the other end of the same bus). ``rx_time_ns`` is the interface's receive time stamp
  when it is wall-clock time (within a day of the host clock), else the host clock at ``read``.
- ``path.log`` / ``path.asc`` / ``path.blf`` (optionally prefixed ``can:``) — a recorded file
  (``bulk_can.BulkCanFileSource``, also named ``CanFileSource`` here); ``rx_time_ns`` is the file's time stamp
  (``.asc``: the header date plus the offset).

Error frames reported by a bus or file are items like any frame (``CanFrame.is_error_frame``, so the station records
them on ``/raw/can``) and the decoder counts them as ``crc_failures`` (the bus's own frame check failed); remote
frames count as ``malformed`` (the payload protocol uses none) and are skipped.
"""

from __future__ import annotations

import time
from pathlib import Path

import can

from .bulk_can import EV_MALFORMED, BLOCK_FRAMES, BulkCanDecoder, BulkCanFileSource, FrameBlock, CanItems, from_message
from .can_files import FILE_SUFFIXES, WRITERS
from .source import CanFrame, Source, SourceError

_DAY_NS = 86_400 * 10**9

#: A recorded CAN file (``.log``, ``.asc``, ``.blf``) as a source: the one file source, read a block at a time.
CanFileSource = BulkCanFileSource


def to_message(frame: CanFrame, rx_time_ns: int | None = None) -> can.Message:
    """A python-can Message for ``frame`` (timestamp in s from ``rx_time_ns``, else 0)."""
    return can.Message(timestamp=0.0 if rx_time_ns is None else rx_time_ns / 1e9,
                       arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                       is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch, data=frame.data,
                       is_error_frame=frame.is_error_frame)


class CanBusSource(CanItems, Source):
    """A live python-can bus. ``read`` blocks up to ``timeout`` s; ``send`` puts a frame on the same bus.

    When a frame arrives, every frame queued behind it (and, with ``coalesce_s``, those arriving within that time
    of it) is taken too, up to ``max_block``, and decoded as one block; ``read`` then hands the items out one at a
    time, each with the statistics of its moment. (A block costs about as much as a few hundred frames in it: on a
    busy bus a few milliseconds of ``coalesce_s`` keep the cost per frame low, at the price of that latency; the
    default 0 adds none, so an uplink frame is acted on as soon as it is read.) ``next_block`` hands a decoded block
    to the block station whole (``decoders.bulk_can.CanSampleBlock``)."""

    transport = "can"

    def __init__(self, bus: can.BusABC, limits=None, name: str = "", *, max_block: int = BLOCK_FRAMES,
                 coalesce_s: float = 0.0) -> None:
        super().__init__()
        self.coalesce_s = max(0.0, float(coalesce_s))
        self.decoder = BulkCanDecoder(limits)
        self.stats = self.decoder.stats
        self.bus = bus
        self.name = name
        self.max_block = max(1, int(max_block))
        self._init_items()

    def _next(self, timeout) -> bool:
        return self._receive(timeout)

    def _recv(self, wait: float):
        try:
            return self.bus.recv(wait)
        except (can.CanError, OSError, ValueError) as e:
            if self._stopped:
                return None
            raise SourceError(f"CAN bus {self.name}: read failed: {e}") from None

    def _receive(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` for a frame, take the frames behind it, decode them as one block."""
        deadline = None if timeout is None else time.monotonic() + timeout
        first = True
        msg = None
        while msg is None:
            if self._stopped:
                return False
            wait = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if wait < 0:
                if not first:
                    return False
                wait = 0.0  # timeout=0 still takes a frame that is already waiting
            first = False
            msg = self._recv(wait)
        queue = []
        until = time.monotonic() + self.coalesce_s
        while msg is not None:
            now = time.time_ns()
            rx = int(msg.timestamp * 1e9) if msg.timestamp else now
            if abs(rx - now) > _DAY_NS:  # an interface clock that is not the host's wall clock
                rx = now
            remote = msg.is_remote_frame and not msg.is_error_frame
            queue.append((rx, None if remote else from_message(msg)))
            msg = None
            if len(queue) < self.max_block and not self._stopped:
                msg = self._recv(0.0)
                if msg is None and (wait := until - time.monotonic()) > 0:
                    msg = self._recv(wait)
        frames = [f for _, f in queue if f is not None]
        self._result = self.decoder.decode(FrameBlock.from_frames(frames, self.decoder.width))
        events: list = []  # per queued frame its index among the decoded ones; a remote frame: malformed
        j = 0
        for _, f in queue:
            if f is None:
                events.append(EV_MALFORMED)
            else:
                events.append(j)
                j += 1
        self._events, self._pos = events, 0
        self._rx = [rx for rx, f in queue if f is not None]
        self._frames, self._fields = frames, None
        return True

    def send(self, frame: CanFrame, timeout: float | None = 1.0) -> None:
        """Transmit ``frame`` (uplink: stimulus, reset; or a simulated payload's downlink)."""
        try:
            self.bus.send(to_message(frame), timeout)
        except (can.CanError, OSError, ValueError) as e:
            raise SourceError(f"CAN bus {self.name}: send failed: {e}") from None

    def close(self) -> None:
        if not getattr(self, "_closed", False):
            self._closed = True
            self.bus.shutdown()
        super().close()


def parse_bus_spec(spec: str) -> tuple[str, str, int | None]:
    """``can:<interface>:<channel>[:<bitrate>]`` -> (interface, channel, bitrate or None)."""
    body = _strip_scheme(spec)
    interface, _, rest = body.partition(":")
    bitrate = None
    head, sep, tail = rest.rpartition(":")
    if sep and tail.isdigit():
        rest, bitrate = head, int(tail)
    if not interface or not rest:
        raise SourceError(f"bad CAN spec {spec!r}: expected can:<interface>:<channel>[:<bitrate>]")
    return interface, rest, bitrate


def open_can_bus(spec: str, *, fd: bool = True, receive_own_messages: bool = False, **bus_kw) -> can.BusABC:
    """Open the python-can bus of a ``can:<interface>:<channel>[:<bitrate>]`` spec; SourceError if impossible."""
    interface, channel, bitrate = parse_bus_spec(spec)
    if bitrate is not None:
        bus_kw["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, fd=fd, receive_own_messages=receive_own_messages,
                       **bus_kw)
    except Exception as e:  # noqa: BLE001 - CanInterfaceNotImplementedError, CanInitializationError, OSError, ...
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SourceError(f"cannot open CAN bus {spec}: {msg}") from None


def _strip_scheme(spec: str) -> str:
    return spec[4:] if spec[:4].lower() == "can:" else spec


def is_can_file(spec: str) -> bool:
    """True if ``spec`` names a CAN log file by its suffix."""
    return spec.lower().endswith(FILE_SUFFIXES)


def open_can_source(spec: str, *, limits=None, **kw) -> Source:
    """A CAN Source for ``spec`` (see the module docstring). Raises SourceError with a one-line message."""
    spec = spec.strip()
    if is_can_file(spec):
        path = _strip_scheme(spec)
        if kw:
            raise SourceError(f"{path}: unexpected options for a CAN file: {', '.join(sorted(kw))}")
        return BulkCanFileSource(path, limits)
    if spec[:4].lower() != "can:":
        raise SourceError(f"bad CAN spec {spec!r}: expected can:<interface>:<channel> or a .log/.asc/.blf file")
    return CanBusSource(open_can_bus(spec, **kw), limits, name=spec)


class CanFileWriter:
    """Writes frames to a ``.log`` (candump -L), ``.asc`` or ``.blf`` file through python-can's writers.

    ``write(frame, rx_time_ns)``; ``close()`` (or use as a context manager) finishes the file.
    """

    def __init__(self, path: str | Path, channel: str | int | None = None) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in WRITERS:
            raise SourceError(f"{path}: not a CAN log name (expected {', '.join(FILE_SUFFIXES)})")
        kw = {} if channel is None else {"channel": channel}
        try:
            self._writer = WRITERS[suffix](str(self.path), **kw)
        except OSError as e:
            raise SourceError(f"{path}: cannot write: {e.strerror or e}") from None

    def write(self, frame: CanFrame, rx_time_ns: int) -> None:
        """Append ``frame`` with its receive time (ns since the Unix epoch)."""
        self._writer.on_message_received(to_message(frame, rx_time_ns))

    def close(self) -> None:
        """Flush and close the file. Idempotent."""
        if self._writer is not None:
            self._writer.stop()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_can_file(path: str | Path, items) -> int:
    """Write ``(frame, rx_time_ns)`` pairs to ``path``; returns the number of frames written."""
    n = 0
    with CanFileWriter(path) as w:
        for frame, rx_time_ns in items:
            w.write(frame, rx_time_ns)
            n += 1
    return n
