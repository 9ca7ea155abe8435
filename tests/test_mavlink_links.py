"""MAVLink sources on real links: UDP and TCP loopback, a pty pair as a serial line, tlog files; bad specs."""

from __future__ import annotations

import os
import random
import socket
import time

import pytest
from hypothesis import given, settings, strategies as st

from decoders.links import describe_links, open_source
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.mavlink_sources import SerialSource, TcpSource, TlogSource, TlogWriter, UdpSource
from decoders.samples import DOWNLINK_TYPES, UPLINK_TYPES
from decoders.source import Source, SourceError

try:
    from .mavlink_helpers import SYS, assert_same, every_sample
except ImportError:
    from mavlink_helpers import SYS, assert_same, every_sample

N = 5


def downlink(n: int = N) -> list:
    return [s for i in range(n) for s in every_sample(i) if isinstance(s, DOWNLINK_TYPES)]


def uplink(n: int = 2) -> list:
    return [s for i in range(n) for s in every_sample(i) if isinstance(s, UPLINK_TYPES)]


def collect(src: Source, count: int, timeout: float = 5.0) -> list:
    """Read from ``src`` until ``count`` samples arrived (or fail after ``timeout`` s)."""
    got, end = [], time.monotonic() + timeout
    while len(got) < count:
        assert time.monotonic() < end, "only %d of %d samples arrived" % (len(got), count)
        item = src.read(timeout=0.1)
        if item is not None:
            assert item.transport == "mavlink" and item.rx_time_ns > 0
            got += item.samples
    return got


def check(got, want) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert_same(a, b)


def exchange(station: Source, payload: Source) -> None:
    """Payload -> station downlink, then station -> payload uplink, on the same link."""
    sim, gnd = MavlinkEncoder(SYS, 1), MavlinkEncoder(255, 190)
    down, up = downlink(), uplink()
    for s in down:
        payload.send(sim.encode(s))
    check(collect(station, len(down)), down)
    for s in up:
        station.send(gnd.encode(s))
    check(collect(payload, len(up)), up)
    assert station.stats.lost_packets == 0 and station.stats.bytes_skipped == 0
    assert station.stats.counts["GyroSample"] == N


def test_udp_loopback():
    with open_source("udpin:127.0.0.1:0") as station:
        host, port = station.address
        assert host == "127.0.0.1"
        with open_source("udpout:127.0.0.1:%d" % port) as payload:
            assert isinstance(payload, UdpSource)
            exchange(station, payload)


def test_udpin_send_before_any_peer_is_an_error():
    with open_source("udpin:127.0.0.1:0") as station:
        with pytest.raises(SourceError):
            station.send(b"x")


def test_tcp_loopback():
    with open_source("tcpin:127.0.0.1:0") as station:
        assert isinstance(station, TcpSource)
        port = station.address[1]
        with open_source("tcp:127.0.0.1:%d" % port) as payload:
            station.read(timeout=1.0)  # accept
            exchange(station, payload)
        # the payload went away: the client source is closed, the server waits for the next client
        assert station.read(timeout=0.2) is None
        assert not station.exhausted


@pytest.mark.parametrize("form", ["%s,115200", "serial:%s:57600"])
def test_serial_over_pty_pair(form):
    master, slave = os.openpty()
    try:
        with open_source(form % os.ttyname(slave)) as station:
            assert isinstance(station, SerialSource)
            sim, gnd = MavlinkEncoder(SYS, 1), MavlinkEncoder(255, 190)
            down = downlink()
            os.write(master, b"".join(sim.encode(s) for s in down))
            check(collect(station, len(down)), down)
            up = uplink()
            want = b"".join(gnd.encode(s) for s in up)
            station.send(want)
            got, end = b"", time.monotonic() + 5
            while len(got) < len(want) and time.monotonic() < end:
                got += os.read(master, 4096)
            check(MavlinkDecoder().feed(got, 0), up)
    finally:
        os.close(master)
        os.close(slave)


def write_tlog(path, samples, t0_us: int = 1_765_000_000_000_000):
    enc = MavlinkEncoder(SYS, 1)
    packets = []
    with TlogWriter(path) as w:
        for k, s in enumerate(samples):
            p = enc.encode(s)
            w.write(p, t0_us + 25_000 * k)
            packets.append(p)
    return packets


def test_tlog_round_trip_with_pymavlink_reader(tmp_path, monkeypatch):
    from pymavlink import mavutil

    path = tmp_path / "run.tlog"
    want = [s for i in range(N) for s in every_sample(i)]  # every message, uplink ones too
    write_tlog(path, want)
    with open_source(str(path)) as src:
        assert isinstance(src, TlogSource) and src.is_file
        items = list(src)
    check([s for it in items for s in it.samples], want)
    assert items[1].rx_time_ns - items[0].rx_time_ns == 25_000_000
    assert src.records == len(want) and src.stats.bytes_skipped == 0
    # pymavlink's own tlog reader sees the same messages and time stamps
    monkeypatch.setenv("MAVLINK20", "1")
    mlog = mavutil.mavlink_connection(str(path), dialect="minimal")
    mlog.mav = __import__("decoders.mavlink_dialect", fromlist=["MAVLink"]).MAVLink(mlog)
    first = mlog.recv_match(blocking=False)
    assert first.get_type() == "GSE_GYRO_RAW" and first.time_usec == want[0].time_us


def test_tlog_with_garbage_and_truncated_last_record(tmp_path):
    rng = random.Random(7)
    path = tmp_path / "bad.tlog"
    want = downlink(8)
    write_tlog(path, want)
    raw = path.read_bytes()
    records, pos = [], 0
    dec = MavlinkDecoder()
    while pos < len(raw):  # split the file into its records to damage it
        n = 8 + 12 + raw[pos + 9]
        records.append(raw[pos:pos + n])
        pos += n
    clean = bytes(b for b in range(256) if b not in (0xFD, 0xFE))
    garbage = [bytes(rng.choice(clean) for _ in range(rng.randint(9, 30))) for _ in range(3)]
    cut = 17  # the last record loses its last 17 bytes
    damaged = (records[0] + garbage[0] + records[1] + records[2] + garbage[1] + b"".join(records[3:-1])
               + garbage[2] + records[-1][:-cut])
    path.write_bytes(damaged)
    with open_source(str(path)) as src:
        got = [s for it in src for s in it.samples]
    check(got, want[:-1])
    st = src.stats
    assert st.bytes_skipped == sum(map(len, garbage)) + len(records[-1]) - cut
    assert st.bytes_in == st.bytes_decoded + st.bytes_skipped and st.bytes_pending == 0
    assert src.records == len(want) - 1
    assert dec.stats.bytes_in == 0


def test_tlog_of_pure_garbage_and_empty_file(tmp_path):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(os.urandom(5000))
    with open_source(str(junk)) as src:
        list(src)
    st = src.stats  # every byte is a record time stamp or went through the decoder
    assert 8 * src.records + st.bytes_in == 5000 and st.bytes_in == st.bytes_decoded + st.bytes_skipped
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with open_source(str(empty)) as src:
        assert list(src) == []


@pytest.mark.parametrize("spec", [
    "/nonexistent/dir/run.tlog",
    "udpin:127.0.0.1:99999",
    "udpin:127.0.0.1:notaport",
    "tcp:127.0.0.1:1",
    "serial:/dev/does-not-exist:115200",
    "/dev/does-not-exist,57600",
    "bogus-link",
])
def test_bad_specs_are_one_line_source_errors(spec):
    with pytest.raises(SourceError) as e:
        open_source(spec)
    msg = str(e.value)
    assert msg and "\n" not in msg


def test_port_in_use_is_a_source_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(SourceError) as e:
            open_source("udpin:127.0.0.1:%d" % s.getsockname()[1])
        assert "\n" not in str(e.value)
    finally:
        s.close()


def test_can_specs_go_to_the_can_sources():
    pytest.importorskip("decoders.can_sources")
    with open_source("can:virtual:gse_links_test") as src:
        assert src.transport == "can"


def test_describe_links_names_every_form():
    text = describe_links()
    for form in ("udpin:", "udpout:", "tcp:", "tcpin:", "serial:", ".tlog", "can:", ".log", ".asc", ".blf"):
        assert form in text


def test_tlog_host_clock_jumps_do_not_lose_records(tmp_path):
    path = tmp_path / "jumps.tlog"
    want = downlink(4)
    enc = MavlinkEncoder(SYS, 1)
    times = [10_000_000_000, 10_000_100_000, 1_000, 1_100, 900_000_000_000_000] + [900_000_000_000_000 + k
                                                                                   for k in range(1, 20)]
    with TlogWriter(path) as w:
        for s, t in zip(want, times):
            w.write(enc.encode(s), t)
    with open_source(str(path)) as src:
        items = list(src)
    check([s for it in items for s in it.samples], want)
    assert [it.rx_time_ns // 1000 for it in items] == times[:len(want)]
    assert src.stats.bytes_skipped == 0


def test_tlog_larger_than_the_read_block_with_garbage_everywhere(tmp_path):
    import struct

    rng = random.Random(3)
    enc = MavlinkEncoder(SYS, 1)
    packets = [enc.encode(s) for s in downlink(100)]
    clean = bytes(b for b in range(256) if b not in (0xFD, 0xFE))
    out, garbage, records, t = bytearray(), 0, 0, 1_765_000_000_000_000
    for rep in range(60):
        for k, p in enumerate(packets):
            if rng.random() < 0.01:
                g = bytes(rng.choice(clean) for _ in range(rng.randint(9, 300)))
                out += g
                garbage += len(g)
            t += 50_000
            out += struct.pack(">Q", t) + p
            records += 1
    path = tmp_path / "big.tlog"
    path.write_bytes(bytes(out))
    assert len(out) > (1 << 20)  # more than one read block
    with open_source(str(path)) as src:
        n = sum(len(it.samples) for it in src)
    st = src.stats
    assert src.records == records and st.bytes_skipped == garbage and st.frames_in == records
    assert st.bytes_decoded == 60 * sum(map(len, packets))
    assert n + sum(st.rejected.values()) == records  # repeats go back in payload time: rejected, counted
    assert st.rejected["time_backwards"] > 0


_RECORDS = None


def _some_records() -> list:
    global _RECORDS
    if _RECORDS is None:
        import struct

        enc = MavlinkEncoder(SYS, 1)
        _RECORDS = [struct.pack(">Q", 1_765_000_000_000_000 + 1000 * k) + enc.encode(s)
                    for k, s in enumerate(downlink(3))]
    return _RECORDS



@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=80), st.integers(0, 11)), max_size=20), st.integers(0, 50))
def test_tlog_reader_survives_arbitrary_files(parts, cut):
    import tempfile

    data = b"".join(p if isinstance(p, bytes) else _some_records()[p] for p in parts)
    data = data[:max(0, len(data) - cut)]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "x.tlog")
        with open(path, "wb") as f:
            f.write(data)
        with TlogSource(path) as src:
            list(src)
    s = src.stats
    assert 8 * src.records + s.bytes_in == len(data)
    assert s.bytes_in == s.bytes_decoded + s.bytes_skipped and s.bytes_pending == 0
