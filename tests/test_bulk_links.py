"""TCP and serial on the block path (``decoders.bulk_sources.BulkTcpSource``, ``BulkSerialSource``) against the
readable per-item references, through real links: TCP on 127.0.0.1 and a pty pair.

A byte stream's chunks are what the kernel's reads return, so the reference is built from the chunks the bulk
source reported: the oracle decoder (tests/mavlink_oracle.py, what ``TcpSource``/``SerialSource`` do per chunk)
fed the same chunks one ``feed`` each, and its ``flush`` at a disconnect. Every item — raw bytes, samples, every
counter after it — must be the reference's; on a clean stream the samples are pymavlink's messages too. The
per-item sources' connection handling (accept, reconnect, a client exhausted at the server's close) is checked
through the bulk ones, which inherit it.
"""

from __future__ import annotations

import os
import socket
import sys
import termios
import time
import tty
from pathlib import Path

import pytest

from decoders import mavlink_dialect as dialect
from decoders.bulk_sources import BulkSerialSource, BulkTcpSource
from decoders.links import open_source
from decoders.mavlink_sources import SerialSource, TcpSource

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_oracle import OracleDecoder  # noqa: E402
from test_bulk_stream import _damaged_pieces, _packets  # noqa: E402

#: A false start before a frame: a marker whose length byte asks for more bytes than follow. Held at the end of the
#: stream, it fails only at the flush, which then decodes the frame behind it.
FALSE_START = b"\xfd\xff\x00"


def _read_all(src, until, timeout: float = 60.0) -> list:
    """Items of ``src`` (raw, samples repr, stats dict) until ``until(src, items)``."""
    got, end = [], time.monotonic() + timeout
    while not until(src, got):
        assert time.monotonic() < end, "only %d items" % len(got)
        item = src.read(timeout=0.1)
        if item is not None:
            assert item.transport == "mavlink" and item.rx_time_ns > 0
            got.append((item.raw, repr(item.samples), src.stats.as_dict()))
    return got


def _reference(items: list, flushed: bool) -> list:
    """The oracle fed each item's raw bytes (the last item, if ``flushed``, is the flush at the disconnect)."""
    dec = OracleDecoder()
    out = []
    for k, (raw, _, _) in enumerate(items):
        samples = dec.flush() if flushed and k == len(items) - 1 else dec.feed(raw)
        out.append((raw, repr(samples), dec.stats.as_dict()))
    return out


def _pymavlink_count(data: bytes) -> int:
    mav = dialect.MAVLink(None)
    return sum(1 for m in mav.parse_buffer(data) or () if m.get_type() != "HEARTBEAT")


@pytest.mark.parametrize("block_size, frame_items", [(256 << 10, True), (256 << 10, False), (1, True)])
def test_tcp_items_and_stats_are_the_per_item_sources(block_size, frame_items):
    """A damaged stream sent in pieces over TCP (some pauses, so the reads return several chunks), ended by a false
    start and a frame: every chunk an item with the reference's samples and stats, then the flush at the close as
    one item without raw bytes (it decodes the last frame); the server then waits for the next client."""
    pieces = _damaged_pieces(_packets(10.0), seed=7)[:-1]  # without the incomplete end: the false start is the end
    tail = FALSE_START + _packets(11.0, heartbeats=False)[-1]  # a frame after the stream's last (valid, not late)
    with BulkTcpSource("127.0.0.1", 0, server=True, block_size=block_size, frame_items=frame_items) as src:
        assert isinstance(src, TcpSource)
        tx = socket.create_connection(src.address)
        tx.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for i, p in enumerate(pieces):
            tx.sendall(p)
            if i % 50 == 0:
                time.sleep(0.002)
        tx.sendall(tail)
        tx.close()
        sent = b"".join(pieces) + tail
        got = _read_all(src, lambda s, items: s.conn is None and s._flush_item and s.unread == 0)
        assert got[-1][0] == b"" and got[-1][1] != "[]", got[-1]  # the flush: the frame behind the false start
        assert b"".join(raw for raw, _, _ in got) == sent
        want = _reference(got, flushed=True)
        assert [k for k, (g, w) in enumerate(zip(got, want)) if g != w] == []
        if frame_items:  # a frame ends an item: one frame per item, but where a false start held several back
            frames = [0] + [d["frames_in"] for _, _, d in got]
            several = sum(1 for a, b in zip(frames, frames[1:]) if b - a > 1)
            assert several < len(got) // 20, (several, len(got))
        st = src.stats
        assert st.crc_failures > 3 and st.bytes_skipped > 100 and st.bytes_pending == 0
        assert st.bytes_in == len(sent) == st.bytes_decoded + st.bytes_skipped
        # the server waits for the next client, and decodes it as the same stream
        assert src.read(timeout=0.1) is None and not src.exhausted
        tx = socket.create_connection(src.address)
        clean = _packets(2.0, heartbeats=False)
        tx.sendall(b"".join(clean))
        frames = got[-1][2]["frames_in"] + len(clean)  # (its samples are late for the validator: rejected)
        more = _read_all(src, lambda s, items: s.stats.frames_in == frames and s.unread == 0)
        tx.close()
        assert b"".join(raw for raw, _, _ in more) == b"".join(clean)


def test_tcp_client_is_exhausted_when_the_server_closes_and_matches_pymavlink():
    """``tcp:`` (a client): a clean stream's samples are pymavlink's messages, one per frame; the server's close
    ends the source (no flush item: nothing held)."""
    clean = _packets(5.0)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    with open_source("tcp:127.0.0.1:%d" % srv.getsockname()[1]) as src:
        assert isinstance(src, BulkTcpSource)
        conn, _ = srv.accept()
        conn.sendall(b"".join(clean))
        conn.close()
        got = _read_all(src, lambda s, items: s.exhausted)
        n = sum(len(eval_count(s)) for _, s, _ in got)
        assert n == _pymavlink_count(b"".join(clean))
        assert got == _reference(got, flushed=False)
        assert src.read(timeout=0.05) is None and src.exhausted
    srv.close()


def eval_count(samples_repr: str) -> list:
    """The sample type names in a list's repr."""
    import re

    return re.findall(r"(GyroSample|AcsAttitude|OnboardEstimate|PayloadStatus)\(", samples_repr)


def test_tcp_block_path_takes_the_chunks_as_a_block():
    """``next_block`` on TCP: one batch of every readable chunk, one item per frame (kinds the block station takes);
    its stats after the last item are the reference's."""
    clean = _packets(3.0, heartbeats=False)
    with BulkTcpSource("127.0.0.1", 0, server=True) as src:
        tx = socket.create_connection(src.address)
        src.read(timeout=1.0)  # accept
        tx.sendall(b"".join(clean))
        time.sleep(0.2)
        blk = src.next_block(timeout=1.0)
        assert blk is not None and blk.n >= 1 and (blk.kind >= 0).all()
        chunks = [src.read() for _ in range(blk.n)]
        ref = _reference([(c.raw, "", {}) for c in chunks], flushed=False)
        assert src.stats.as_dict() == ref[-1][2]
        tx.close()


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    os.set_blocking(master, False)
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_serial_items_and_stats_are_the_per_item_sources(pty_pair):
    """A damaged stream written to a pty in pieces: every chunk read an item with the reference's samples and
    stats (the incomplete frame at the end held, then skipped by ``drain``)."""
    master, name = pty_pair
    pieces = _damaged_pieces(_packets(10.0), seed=9)
    sent = b"".join(pieces)
    with open_source("serial:%s:115200" % name) as src:
        assert isinstance(src, BulkSerialSource) and isinstance(src, SerialSource)
        got = _write_and_read(master, src, pieces)
        assert b"".join(raw for raw, _, _ in got) == sent
        assert got == _reference(got, flushed=False)
        assert src.stats.bytes_pending == 7 and src.stats.crc_failures > 3
        assert src.drain() is None and src.stats.bytes_pending == 0
        st = src.stats
        assert st.bytes_in == st.bytes_decoded + st.bytes_skipped


def test_serial_clean_stream_matches_pymavlink(pty_pair):
    master, name = pty_pair
    clean = _packets(5.0)
    data = b"".join(clean)
    with BulkSerialSource(name, 115200, frame_items=False) as src:
        got = _write_and_read(master, src, clean)
        n = sum(len(eval_count(r)) for _, r, _ in got)
        assert n == _pymavlink_count(data) and src.stats.bytes_skipped == 0 and src.stats.lost_packets == 0


def _write_and_read(master: int, src, pieces: list, timeout: float = 20.0) -> list:
    """Write ``pieces`` to the pty's master, a few at a time, reading ``src`` meanwhile (the pty's buffer is small),
    until every byte was read and handed out as items."""
    data = b"".join(pieces)
    view = memoryview(data)
    got, end, i = [], time.monotonic() + timeout, 0
    while view or src.stats.bytes_in < len(data) or src.unread:
        assert time.monotonic() < end, "%d of %d bytes read" % (src.stats.bytes_in, len(data))
        if view:
            step = sum(len(p) for p in pieces[i:i + 40])
            i += 40
            try:
                view = view[os.write(master, view[:max(step, 1)]):]
            except BlockingIOError:
                pass
        item = src.read(timeout=0.002)
        if item is not None:
            got.append((item.raw, repr(item.samples), src.stats.as_dict()))
    return got
