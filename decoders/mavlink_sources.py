"""MAVLink sources: UDP (listen/send), TCP (client/server), serial (pyserial) and ``.tlog`` files, plus a tlog writer.

Every source owns a ``MavlinkDecoder``; ``source.stats`` is the decoder's ``LinkStats``. Live sources yield one
``Received`` per datagram or per chunk read (``rx_time_ns`` = host time at the read) and have ``send(data)`` for
the uplink on the same link. Datagrams are decoded one by one (MAVLink packets never span datagrams, so a
datagram's unfinished tail is flushed as skipped); byte streams (TCP, serial) are decoded across reads.

tlog format (MAVProxy, mavlogdump): repeated ``[uint64 big-endian µs since the Unix epoch][one raw packet]``.
``TlogSource`` yields one ``Received`` per record (``rx_time_ns`` = the record's time stamp) and one per run of
bytes that is not a record (garbage, a truncated last record), which the decoder counts as skipped. After the end
of the file ``truncated`` says whether it ends in the middle of a record (``tlog_cut_record``).
"""

from __future__ import annotations

import os
import select
import socket
import sys
import struct
import time

from .mavlink import IFLAG_SIGNED, SIGNATURE_LEN, STX_V1, STX_V2, MavlinkDecoder
from .source import Received, Source, SourceError

DEFAULT_HOST = "127.0.0.1"
#: Bytes one read of a link asks for: a stream chunk, or any UDP datagram whole.
READ_SIZE = 65536
_LOOKAHEAD = 8 + 280 + 8 + 10 + 14  # a record, the next record's header: what a record decision looks at
#: Requested receive buffer of a UDP socket, bytes.
UDP_RCVBUF = 8 << 20


class MavlinkSource(Source):
    """Common part of the MAVLink sources: the decoder and the ``Received`` wrapping."""

    transport = "mavlink"

    def __init__(self, limits=None, signing_key=None) -> None:
        super().__init__()
        self.decoder = MavlinkDecoder(limits, signing_key)
        self.stats = self.decoder.stats

    def _received(self, data: bytes, rx_time_ns: int, datagram: bool = False) -> Received:
        samples = self.decoder.feed(data, rx_time_ns)
        if datagram and self.decoder.pending:
            samples += self.decoder.flush()
        return Received(rx_time_ns, self.transport, data, samples)

    def send(self, data: bytes) -> None:
        """Send raw bytes (encoded packets) on the link."""
        raise SourceError("%s cannot send" % type(self).__name__)


def wait_readable(fileobj, timeout: float | None) -> bool:
    """True once ``fileobj`` (a socket, a file descriptor) has something to read within ``timeout`` seconds (None:
    wait); False on a time-out or when it was closed meanwhile."""
    try:
        r, _, _ = select.select([fileobj], [], [], timeout)
    except (OSError, ValueError):  # closed under our feet
        return False
    return bool(r)


_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
#: Ancillary-data space a ``recvmsg`` needs for the SO_RXQ_OVFL drop count (0 where there is none).
RXQ_OVFL_SPACE = socket.CMSG_SPACE(4) if hasattr(socket, "CMSG_SPACE") else 0


def kernel_drops(anc: list, current: int) -> int:
    """The socket's drop count in a ``recvmsg``'s ancillary data (SO_RXQ_OVFL; the kernel sends it only once
    something was dropped), else ``current``."""
    for level, kind, value in anc:
        if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(value) >= 4:
            current = int.from_bytes(value[:4], sys.byteorder)
    return current


class UdpSource(MavlinkSource):
    """``udpin:HOST:PORT`` (``listen=True``: bind, reply to the last peer heard from) or ``udpout:HOST:PORT``
    (send to the target, receive its replies on an ephemeral port)."""

    def __init__(self, host: str, port: int, *, listen: bool, limits=None, signing_key=None) -> None:
        super().__init__(limits, signing_key)
        self.listen = listen
        self.peer = None if listen else (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:  # room for bursts: the kernel caps this at net.core.rmem_max (the default buffer holds ~250 packets)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF)
        except OSError:
            pass
        # Linux: the kernel tells, with every datagram, how many it dropped on this socket (buffer full) — so an
        # overload is counted exactly in stats.dropped, never silent, whatever the 8-bit sequence numbers say.
        self._ovfl = False
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
            self._ovfl = True
        except (OSError, AttributeError, TypeError):  # not Linux: no such option
            pass
        try:
            if listen:
                self.sock.bind((host, port))
            else:
                self.sock.bind((DEFAULT_HOST if host in ("127.0.0.1", "localhost") else "", 0))
            self.sock.setblocking(False)
        except OSError as e:
            self.sock.close()
            raise SourceError("cannot open udp%s:%s:%d: %s" % ("in" if listen else "out", host, port,
                                                              e.strerror or e)) from None

    @property
    def address(self) -> tuple[str, int]:
        """The local (host, port) the socket is bound to."""
        return self.sock.getsockname()

    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped:
            return None
        try:  # the socket is non-blocking: a datagram already queued costs no select() call
            data, addr = self._recv()
        except BlockingIOError:
            if not wait_readable(self.sock, timeout):
                return None
            try:
                data, addr = self._recv()
            except OSError:
                return None
        except OSError:  # e.g. ICMP port unreachable reported on the next recv
            return None
        if self.listen:
            self.peer = addr
        # Datagrams are decoded as one stream, exactly as re-decoding the recorded raw channel does, so a live run
        # and its re-analysis count the same link errors.
        return self._received(data, time.time_ns())

    def _recv(self) -> tuple[bytes, tuple]:
        """One datagram and its sender; with SO_RXQ_OVFL, the kernel's drop count goes to ``stats.dropped``."""
        if self._ovfl:
            data, anc, _flags, addr = self.sock.recvmsg(READ_SIZE, RXQ_OVFL_SPACE)
            if anc:
                self.stats.dropped = kernel_drops(anc, self.stats.dropped)
            return data, addr
        return self.sock.recvfrom(READ_SIZE)

    def send(self, data: bytes) -> None:
        if self.peer is None:
            raise SourceError("udpin: no peer heard from yet, nowhere to send")
        try:
            try:
                self.sock.sendto(data, self.peer)
            except BlockingIOError:  # the (non-blocking) socket's send buffer is full: wait for room once
                select.select([], [self.sock], [], 1.0)
                self.sock.sendto(data, self.peer)
        except OSError as e:
            raise SourceError("udp send to %s:%d failed: %s" % (self.peer[0], self.peer[1], e.strerror or e)) from None

    def close(self) -> None:
        super().close()
        self.sock.close()


class TcpSource(MavlinkSource):
    """``tcp:HOST:PORT`` (client, connects now) or ``tcpin:HOST:PORT`` (server, accepts one client at a time;
    after a disconnect it waits for the next). A client source is exhausted when the server closes."""

    def __init__(self, host: str, port: int, *, server: bool, limits=None, signing_key=None,
                 connect_timeout: float = 5.0) -> None:
        super().__init__(limits, signing_key)
        self.server = server
        self.conn: socket.socket | None = None
        self.listener: socket.socket | None = None
        name = "tcp%s:%s:%d" % ("in" if server else "", host, port)
        try:
            if server:
                self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.listener.bind((host, port))
                self.listener.listen(1)
            else:
                self.conn = socket.create_connection((host, port), timeout=connect_timeout)
                self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as e:
            if self.listener is not None:
                self.listener.close()
            raise SourceError("cannot open %s: %s" % (name, e.strerror or e)) from None

    @property
    def address(self) -> tuple[str, int]:
        """The local (host, port): the listening address of a server."""
        return (self.listener or self.conn).getsockname()

    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped:
            return None
        if self.conn is None:
            if self.listener is None or not wait_readable(self.listener, timeout):
                return None
            self.conn, _ = self.listener.accept()
            self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            timeout = 0
        if not wait_readable(self.conn, timeout):
            return None
        try:
            data = self.conn.recv(READ_SIZE)
        except OSError:
            data = b""
        if not data:  # peer closed
            self.conn.close()
            self.conn = None
            samples = self.decoder.flush()
            if not self.server:
                self._stopped = True
            return Received(time.time_ns(), self.transport, b"", samples, flush=True) if samples else None
        return self._received(data, time.time_ns())

    def send(self, data: bytes) -> None:
        if self.conn is None:
            raise SourceError("tcp: no connection, nowhere to send")
        try:
            self.conn.sendall(data)
        except OSError as e:
            raise SourceError("tcp send failed: %s" % (e.strerror or e)) from None

    def close(self) -> None:
        super().close()
        for s in (self.conn, self.listener):
            if s is not None:
                s.close()


class SerialSource(MavlinkSource):
    """``serial:/dev/ttyX:BAUD`` or ``/dev/ttyX,BAUD``: a serial port through pyserial (8N1, no flow control)."""

    def __init__(self, device: str, baud: int = 115200, *, limits=None, signing_key=None) -> None:
        super().__init__(limits, signing_key)
        import serial

        try:
            self.port = serial.Serial(device, baud, timeout=0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise SourceError("cannot open serial %s at %d baud: %s" % (device, baud, _one_line(e))) from None

    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped:
            return None
        import serial

        try:
            if not self.port.in_waiting and not wait_readable(self.port.fileno(), timeout):
                return None
            data = self.port.read(max(1, self.port.in_waiting))
        except (serial.SerialException, OSError, TypeError, ValueError):
            return None
        if not data:
            return None
        return self._received(data, time.time_ns())

    def send(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except Exception as e:  # pyserial raises several kinds
            raise SourceError("serial send failed: %s" % _one_line(e)) from None

    def close(self) -> None:
        super().close()
        self.port.close()


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _packet_length(buf, i: int) -> int:
    """Length of the MAVLink frame whose marker is at ``buf[i]`` (header bytes must be present), or 0."""
    stx = buf[i]
    if stx == STX_V2:
        flags = buf[i + 2]
        if flags & ~IFLAG_SIGNED:
            return 0
        return 12 + buf[i + 1] + (SIGNATURE_LEN if flags else 0)
    if stx == STX_V1:
        return 8 + buf[i + 1]
    return 0


def tlog_cut_record(tail: bytes) -> bool:
    """True if ``tail``, the bytes from the end of a ``.tlog``'s last record (or its start) to the end of the file,
    is a record cut short: at most its 8-byte time stamp, or a time stamp and a frame header (what the header shows
    of one) whose frame runs past the end of the file. Empty, or anything else (garbage): False."""
    n = len(tail)
    if n == 0:
        return False
    if n <= 8:
        return True
    stx = tail[8]
    if stx != STX_V2 and stx != STX_V1:
        return False
    if n < 8 + (3 if stx == STX_V2 else 2):  # the bytes that give the frame length are cut off
        return True
    flen = _packet_length(tail, 8)
    return bool(flen) and 8 + flen > n


class TlogSource(MavlinkSource):
    """A ``.tlog`` file. A record is taken where a marker sits 8 bytes on, the frame fits in the file, and the
    time stamp is plausible (within ``max_step_s`` after / 1 h before the last record's) or the next record
    follows right behind it (a clock reset); anything else is one byte of garbage, passed to the decoder (which
    counts it as skipped). ``records`` counts the records read: file size = 8 * records + ``stats.bytes_in``.
    ``truncated``: the file ended in the middle of a record (``tlog_cut_record`` of the bytes after the last one),
    set when its end is read."""

    is_file = True

    def __init__(self, path, *, limits=None, signing_key=None, max_step_s: float = 86400.0) -> None:
        super().__init__(limits, signing_key)
        self.path = os.fspath(path)
        try:
            self._f = open(self.path, "rb")
        except OSError as e:
            raise SourceError("cannot open tlog %s: %s" % (self.path, e.strerror or e)) from None
        self._buf = b""
        self._pos = 0
        self._eof = False
        self._last_us: int | None = None
        self._max_step_us = int(max_step_s * 1e6)
        self.records = 0
        self.truncated = False

    def _fill(self) -> None:
        if not self._eof and len(self._buf) - self._pos < _LOOKAHEAD:
            more = self._f.read(1 << 20)
            self._buf = self._buf[self._pos:] + more
            self._pos = 0
            self._eof = len(more) < (1 << 20)

    def _record_at(self, p: int) -> int:
        """Frame length of a record at ``p`` or 0."""
        buf = self._buf
        n = len(buf)
        if p + 9 > n:
            return 0
        stx = buf[p + 8]
        if not ((stx == STX_V2 and p + 18 <= n) or (stx == STX_V1 and p + 14 <= n)):
            return 0
        flen = _packet_length(buf, p + 8)
        if not flen or p + 8 + flen > n:
            return 0
        if self._last_us is not None:
            t = int.from_bytes(buf[p:p + 8], "big")
            if not (self._last_us - 3_600_000_000 <= t <= self._last_us + self._max_step_us):
                # an odd time stamp (clock reset, long pause): still a record if the next one follows it
                q = p + 8 + flen
                if not ((q == n and self._eof) or (q + 8 < n and buf[q + 8] in (STX_V2, STX_V1))):
                    return 0
        return flen

    def read(self, timeout: float | None = None) -> Received | None:
        if self._stopped:
            return None
        buf, p = self._buf, self._pos
        n = len(buf)
        if n - p < _LOOKAHEAD and not self._eof:
            self._fill()
            buf, p = self._buf, self._pos
            n = len(buf)
        if p + 18 <= n and buf[p + 8] == STX_V2 and buf[p + 10] in (0, IFLAG_SIGNED):  # fast path, MAVLink 2
            end = p + 20 + buf[p + 9] + (SIGNATURE_LEN if buf[p + 10] else 0)
            t_us = int.from_bytes(buf[p:p + 8], "big")
            last = self._last_us
            if end <= n and (last is None or last - 3_600_000_000 <= t_us <= last + self._max_step_us):
                self._last_us = t_us
                self._pos = end
                self.records += 1
                dec = self.decoder
                pkt = buf[p + 8:end]
                item = Received(t_us * 1000, "mavlink", pkt, dec.feed(pkt))
                if dec.pending:
                    item.samples += dec.flush()
                return item
        if p >= n:
            self._stopped = True
            tail = self.decoder.flush()
            return Received(self._rx_ns(), self.transport, b"", tail, flush=True) if tail else None
        flen = self._record_at(p)
        if flen:
            t_us = int.from_bytes(buf[p:p + 8], "big")
            self._last_us = t_us
            self._pos = p + 8 + flen
            self.records += 1
            item = self._received(buf[p + 8:self._pos], t_us * 1000)
            if self.decoder.pending:  # a record holds whole frames: nothing may wait for the next one
                item.samples += self.decoder.flush()
            return item
        q = p + 1  # garbage run: up to the next plausible record (refilling as needed)
        while True:
            if q + _LOOKAHEAD > len(self._buf) and not self._eof:
                self._buf, self._pos, p, q = self._buf[p:], 0, 0, q - p
                more = self._f.read(1 << 20)
                self._eof = len(more) < (1 << 20)
                self._buf += more
            if q >= len(self._buf) or self._record_at(q):
                break
            q += 1
        garbage = self._buf[p:q]
        self._pos = q
        if q >= len(self._buf):  # the run reaches the end of the file (a garbage run starts right after a record)
            self.truncated = tlog_cut_record(garbage)
        item = self._received(garbage, self._rx_ns())
        item.samples += self.decoder.flush()
        return item

    def __iter__(self):
        while not self._stopped:
            item = self.read()
            if item is not None:
                yield item

    def _rx_ns(self) -> int:
        return (self._last_us or 0) * 1000

    def close(self) -> None:
        super().close()
        self._f.close()


class TlogWriter:
    """Writes a ``.tlog``: ``write(packet, time_us)`` appends ``[uint64 BE µs][packet]``. A context manager."""

    def __init__(self, path, append: bool = False) -> None:
        self.path = os.fspath(path)
        try:
            self._f = open(self.path, "ab" if append else "wb")
        except OSError as e:
            raise SourceError("cannot write tlog %s: %s" % (self.path, e.strerror or e)) from None
        self.records = 0

    def write(self, packet: bytes, time_us: int | None = None) -> None:
        """Append one record; ``time_us`` defaults to the host clock (µs since the Unix epoch)."""
        t = time.time_ns() // 1000 if time_us is None else time_us
        self._f.write(struct.pack(">Q", t) + bytes(packet))
        self.records += 1

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
