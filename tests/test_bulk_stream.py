"""The live UDP bulk path (``decoders.bulk_sources.BulkUdpSource``, ``bulk_mavlink.scan_stream``) against the
readable per-item reference: the oracle decoder (tests/mavlink_oracle.py) fed one datagram at a time, and the
per-item ``Station``.

Real datagrams on 127.0.0.1: a stream with CRC failures, garbage, heartbeats, frames split across datagrams, empty
datagrams and a frame left incomplete at the end is sent, and every item the bulk source hands out (its raw bytes,
its samples, the stats after it) must be what the reference decoder gives for the same datagram. At station
level, a live run through the block path must write the same records as the per-item station re-decoding the
run's own raw channel.
"""

from __future__ import annotations

import dataclasses
import random
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from decoders.bulk_mavlink import scan_stream
from decoders.bulk_sources import NO_SAMPLE, BulkUdpSource
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from gse.recording.mcap_source import McapRawSource
from gse.cli.run import run_station
from replay.payload import simulate
from replay.scenario import load_scenario
from replay.session import replay_scenario, station_config_for

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_oracle import OracleDecoder  # noqa: E402


def _packets(seconds: float = 20.0, seed: int = 3, heartbeats: bool = True) -> list[bytes]:
    scn = dataclasses.replace(load_scenario("static"), duration_s=seconds)
    enc = MavlinkEncoder(1, 191)
    out = []
    for i, s in enumerate(simulate(scn, seed=seed)):
        out.append(enc.encode(s))
        if heartbeats and i % 37 == 0:
            out.append(enc.heartbeat())
    return out


def _damaged_pieces(packets: list[bytes], seed: int) -> list[bytes]:
    """The packets as one byte stream, damaged (flipped bytes, garbage, cut-out stretches), cut into datagrams at
    random points: most whole packets, some split, some several together, some empty."""
    rng = random.Random(seed)
    stream = bytearray()
    for p in packets:
        r = rng.random()
        if r < 0.03:
            p = bytearray(p)
            p[rng.randrange(len(p))] ^= 1 << rng.randrange(8)  # a CRC failure (or a false marker)
        elif r < 0.05:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))  # garbage, maybe markers
        elif r < 0.06:
            p = p[: rng.randrange(1, len(p))]  # a frame cut short: the next one is found behind it
        stream += p
    stream += packets[0][:7]  # an incomplete frame at the end: held, never decided
    pieces, i = [], 0
    while i < len(stream):
        r = rng.random()
        n = 0 if r < 0.02 else rng.randrange(1, 30) if r < 0.3 else rng.randrange(30, 400)
        pieces.append(bytes(stream[i:i + n]))
        i += n
    return pieces


def _reference(pieces: list[bytes]):
    """Per datagram: the samples and ``stats.as_dict()`` of the oracle's ``feed`` one datagram at a time."""
    dec = OracleDecoder()
    out = []
    for p in pieces:
        samples = dec.feed(p)
        out.append((repr(samples), dec.stats.as_dict()))
    return out


def test_scan_stream_decides_each_candidate_where_feed_does():
    """The compiled stream scan's running totals per piece against the oracle's ``feed`` piece by piece."""
    pieces = _damaged_pieces(_packets(40.0), seed=11)
    data = b"".join(pieces)
    ends = np.cumsum([len(p) for p in pieces]).astype(np.int64)
    tab, frames, crc, unknown, pos = scan_stream(np.frombuffer(data, np.uint8), ends)
    dec = OracleDecoder()
    for k, p in enumerate(pieces):
        dec.feed(p)
        st = dec.stats
        assert (frames[k], crc[k], unknown[k]) == (st.frames_in, st.crc_failures, st.unknown_ids), k
        assert ends[k] - pos[k] == st.bytes_pending, k
    assert tab.held == len(data) - dec.stats.bytes_pending
    assert dec.stats.crc_failures > 10 and dec.stats.bytes_skipped > 500 and dec.stats.bytes_pending == 7


def _send(port: int, pieces: list[bytes]) -> None:
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for p in pieces:
        tx.sendto(p, ("127.0.0.1", port))
    tx.close()


@pytest.mark.parametrize("max_datagrams", [4096, 7])
def test_items_and_stats_are_those_of_udp_source(max_datagrams):
    """Item for item (raw bytes, samples, every counter after it) what ``UdpSource``'s decoder gives, also when
    batches end inside a frame (7 datagrams a batch)."""
    pieces = _damaged_pieces(_packets(20.0), seed=5)
    want = _reference(pieces)
    with BulkUdpSource("127.0.0.1", 0, listen=True, max_datagrams=max_datagrams) as src:
        _send(src.address[1], pieces)  # fewer than the receive buffer holds: nothing dropped
        got, last_rx = [], 0
        while len(got) < len(pieces):
            item = src.read(timeout=2.0)
            assert item is not None, "datagram %d never arrived" % len(got)
            assert item.raw == pieces[len(got)]
            assert item.rx_time_ns >= last_rx and item.rx_time_ns > 0
            last_rx = item.rx_time_ns
            got.append((repr(item.samples), src.stats.as_dict()))
        assert src.read(timeout=0.05) is None
        for k, (g, w) in enumerate(zip(got, want)):
            assert g == w, "item %d" % k
        tail = src.drain()  # the held incomplete frame: skipped at the end, as UdpSource's drain does
        assert tail is None and src.stats.bytes_pending == 0
        st = src.stats
        assert st.bytes_in == st.bytes_decoded + st.bytes_skipped


def test_block_columns_and_stats_at():
    """A batch as a ``SampleBlock``: the kinds (a heartbeat datagram only records its bytes), and ``stats_at`` /
    ``commit_block`` give the stats reading the items would."""
    enc = MavlinkEncoder(1, 191)
    pkts = _packets(3.0, heartbeats=False)
    pieces = pkts[:20] + [enc.heartbeat(), b"\x00garbage", pkts[20][:9], pkts[20][9:]] + pkts[21:40]
    want = _reference(pieces)
    with BulkUdpSource("127.0.0.1", 0, listen=True) as src:
        _send(src.address[1], pieces)
        blk = None
        for _ in range(50):
            blk = src.next_block(timeout=1.0)
            if blk is not None and blk.n == len(pieces):
                break
            while blk is not None and src.unread:  # a partial batch: not the case under test, read it away
                src.read()
        assert blk is not None and blk.n == len(pieces)
        assert (blk.kind[20], blk.kind[21], blk.kind[22]) == (NO_SAMPLE, NO_SAMPLE, NO_SAMPLE)
        assert blk.kind[23] >= 0  # the frame completed by this datagram
        assert (blk.kind[:20] >= 0).all() and (blk.rx_ns[1:] >= blk.rx_ns[:-1]).all()
        assert blk.first_sample() == (blk.rx_ns[0], MavlinkDecoder().feed(pkts[0])[0].time_us)
        for k in (0, 19, 22, 23, len(pieces) - 1):
            d = src.stats_at(k, {}, 0)
            w = dict(want[k][1])
            d.pop("counts"), w.pop("counts")
            assert d == w, k
        src.commit_block(0, 30, want[29][1]["counts"])  # what the station took: items 0..29, their samples
        assert src.block_pos == 30
        item = src.read()
        assert repr(item.samples) == want[30][0]
        assert src.stats.as_dict() == want[30][1]


def _messages(path):
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.publish_time, m.data)
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.parametrize("name", ["static", "onboard_bias_sign"])
def test_live_block_path_records_what_the_per_item_station_does(tmp_path, name):
    """A scenario replayed over UDP (the simulated payload on a real link; the station takes batches through the
    block kernel) writes the records the per-item station writes when it re-decodes that run's raw channel."""
    scn = dataclasses.replace(load_scenario(name), duration_s=120.0)
    live = replay_scenario(scn, tmp_path / "live", link="udp", write_report=False)
    info = live.summary["block_path"]
    assert info["kernel_items"] > 0.3 * live.summary["raw_units"], info  # a fault: kernel, Python, kernel again
    again = run_station(McapRawSource(tmp_path / "live" / "run.mcap"), tmp_path / "again", station_config_for(scn),
                        source_desc="re-decode", write_report=False, block=False)
    got, want = _messages(tmp_path / "live" / "run.mcap"), _messages(tmp_path / "again" / "run.mcap")
    assert len(got) == len(want) > 1000
    for k, (g, w) in enumerate(zip(got, want)):
        assert g == w, "message %d (%s) differs" % (k, g[0])
    assert again.summary["flags"] == live.summary["flags"]



@pytest.mark.parametrize("block", [True, False], ids=["block", "per_item"])
def test_frame_held_at_the_end_is_decoded_and_no_raw_unit_is_added(tmp_path, block):
    """A live run that ends on garbage whose false marker holds a real frame behind it (the marker announces more
    bytes than came): the decoder's flush at the end (``Source.drain``) decodes the frame, and ``raw_units`` stays
    the number of datagrams received (the flush reads none), as the recorded raw channel has them."""
    from gse.cli.run import StopFlag

    pkts = _packets(3.0, heartbeats=False)
    held = pkts[-1]
    pieces = pkts[:-1] + [b"\xfd\xff\x00\x00"] + [held]  # MAVLink 2 marker, length 255: decided only at the flush
    cfg = station_config_for(dataclasses.replace(load_scenario("static"), duration_s=3.0))
    src = BulkUdpSource("127.0.0.1", 0, listen=True)
    _send(src.address[1], pieces)  # queued in the socket before the station reads
    stop = StopFlag()

    def watch(station, item):  # (the block path calls it once a batch)
        if item is None and station.raw_units >= len(pieces):
            stop.set(interrupted=False)

    res = run_station(src, tmp_path / "run", cfg, stop=stop, on_item=watch, duration_s=30.0, write_report=False,
                      block=block)
    s = res.summary
    assert s["raw_units"] == len(pieces) == s["recorded"]["/raw/mavlink"]
    assert sum(s["counts"].values()) == len(pkts)  # the held frame too, decoded by the flush
    assert s["link"]["frames_in"] == len(pkts) and s["link"]["bytes_skipped"] == 4


def test_frame_held_at_a_tcp_disconnect_is_decoded_and_no_raw_unit_is_added(tmp_path):
    """The same on ``tcp:`` (a client): the server sends the stream with the false start before its last frame and
    closes; the disconnect's flush is one more item with that frame's sample, and no raw unit."""
    from decoders.links import open_source

    pkts = _packets(3.0, heartbeats=False)
    stream = b"".join(pkts[:-1]) + b"\xfd\xff\x00\x00" + pkts[-1]
    cfg = station_config_for(dataclasses.replace(load_scenario("static"), duration_s=3.0))
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    src = open_source("tcp:127.0.0.1:%d" % srv.getsockname()[1])
    conn, _ = srv.accept()
    conn.sendall(stream)
    conn.close()
    res = run_station(src, tmp_path / "run", cfg, duration_s=30.0, write_report=False)
    srv.close()
    s = res.summary
    assert sum(s["counts"].values()) == len(pkts)  # the held frame too, decoded by the disconnect's flush
    assert s["raw_units"] == s["recorded"]["/raw/mavlink"] == s["block_path"]["kernel_items"] + \
        s["block_path"]["python_items"] - 1  # the flush item is an item, not a raw unit
    assert s["link"]["frames_in"] == len(pkts) and s["link"]["bytes_skipped"] == 4

# ------------------------------------------------------------------------------------------------ MCAP replay
def _raw_log(path, pieces, t0=1_765_000_000_000_000_000):
    """An MCAP log whose raw channel holds ``pieces`` as received raw units, 1 ms apart."""
    from decoders.source import Received
    from gse.recording.recorder import Recorder

    with Recorder(path, transport="mavlink") as rec:
        for k, p in enumerate(pieces):
            rec.raw(Received(t0 + k * 1_000_000, "mavlink", p, []))
    return path


def _items(src):
    out = []
    while True:
        r = src.read()
        if r is None:
            return out
        out.append((r.rx_time_ns, r.raw, repr(r.samples), src.stats.as_dict()))


@pytest.mark.parametrize("max_units", [4096, 7])
def test_mcap_stream_source_is_item_for_item_mcap_raw_source(tmp_path, max_units):
    """A log's raw channel re-decoded in batches: the items, samples and stats of the per-unit reference
    (``McapRawSource`` over ``iter_raw``), the incomplete frame at the end flushed as the last item."""
    from gse.recording.mcap_source import McapStreamSource

    pieces = _damaged_pieces(_packets(20.0), seed=9)
    pieces[-1] = pieces[-1] + b"\xfd\x09"  # an incomplete frame at the end
    path = _raw_log(tmp_path / "raw.mcap", pieces)
    want = _items(McapRawSource(path, bulk=False))
    got = _items(McapStreamSource(path, max_units=max_units))
    assert len(got) == len(want) >= len(pieces)
    for k, (g, w) in enumerate(zip(got, want)):
        assert g == w, "item %d" % k


def test_mcap_of_can_opens_unit_by_unit(tmp_path):
    from gse.recording.mcap_source import McapStreamSource, open_mcap
    from replay.recordings import write_can

    from decoders.can_sources import open_can_source

    scn = dataclasses.replace(load_scenario("static"), duration_s=5.0)
    write_can(tmp_path / "a.log", simulate(scn, seed=1))
    run_station(open_can_source(str(tmp_path / "a.log")), tmp_path / "can", station_config_for(scn),
                write_report=False)
    src = open_mcap(tmp_path / "can" / "run.mcap")
    assert src.transport == "can" and not isinstance(src, McapStreamSource)
    assert sum(len(r.samples) for r in iter(src.read, None)) > 100
