"""The bulk raw-channel reader (gse.recording.raw_reader) against the reference (gse.recording.logread.iter_raw) on real MCAP files:
station logs (MAVLink and CAN, written by `gse analyze` of simulated logs), hand-made odd raw messages, files cut
or damaged anywhere, files of mcap's stock writer (zstd, lz4, uncompressed, chunk-less, no CRCs); McapRawSource
per read (items, samples, LinkStats) and the `gse analyze` summary through both paths."""

from __future__ import annotations

import base64
import json
import random
import struct
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

from decoders.source import CanFrame, Received
from gse.cli.commands import main as gse_main
from gse.cli.commands import recorded_config
from gse.station.config import StationConfig
from gse.recording.logread import iter_raw
from gse.recording.mcap_source import McapRawSource
from gse.recording.raw_reader import iter_raw_bulk
from gse.recording.recorder import Recorder
from gse.cli.run import run_station
from replay.payload import simulate
from replay.recordings import write_can, write_tlog
from replay.scenario import load_scenario

T0 = 1_765_000_000_000_000_000  # ns


# ------------------------------------------------------------------------------------------------ helpers
def _key(r: Received):
    """Everything of an item, types included (True == 1, but a bool is not an int here)."""
    raw = r.raw
    if isinstance(raw, CanFrame):
        raw = tuple((type(v).__name__, v) for v in (raw.arbitration_id, raw.data, raw.is_extended_id, raw.is_fd,
                                                   raw.bitrate_switch))
    else:
        raw = (type(raw).__name__, raw)
    return type(r.rx_time_ns).__name__, r.rx_time_ns, r.transport, raw, repr(r.samples)


def _drain(it) -> tuple[list, str | None]:
    out = []
    try:
        for r in it:
            out.append(_key(r))
    except Exception as e:  # noqa: BLE001 - an exception the reference raises is part of its output
        return out, f"{type(e).__name__}: {e}"
    return out, None


def same(path, **kw):
    """Both readers over ``path``: identical items (in order), exceptions and attributes; the bulk iterator."""
    try:
        ref = iter_raw(path)
    except Exception as e:  # noqa: BLE001
        with pytest.raises(type(e)):
            iter_raw_bulk(path, **kw)
        return None
    new = iter_raw_bulk(path, **kw)
    a, ea = _drain(ref)
    b, eb = _drain(new)
    assert b == a
    assert eb == ea
    assert (new.truncated, new.error, new.chunks, new.skipped) == (ref.truncated, ref.error, ref.chunks,
                                                                   ref.skipped)
    return new


def _analyze(out: Path, log: Path) -> Path:
    code = gse_main(["analyze", str(log), "--out", str(out), "--quiet", "--no-report", "--chunk-interval", "1"])
    assert code in (0, 1)
    return out / "run.mcap"


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Station logs of the static scenario (100 s): MAVLink (.tlog) and CAN (candump .log) analysed to MCAP."""
    d = tmp_path_factory.mktemp("rawlogs")
    smp = list(simulate(load_scenario("static")))
    write_tlog(d / "s.tlog", smp)
    write_can(d / "s.log", smp)
    return {"mavlink": _analyze(d / "m", d / "s.tlog"), "can": _analyze(d / "c", d / "s.log"), "dir": d}


# ------------------------------------------------------------------------------------------------ station logs
@pytest.mark.parametrize("transport", ["mavlink", "can"])
def test_station_log_same_items_and_the_bulk_path_does_the_work(logs, transport):
    it = same(logs[transport])
    assert not it.truncated and it.error is None and it.skipped == 0
    n = sum(1 for _ in iter_raw(logs[transport]))
    assert n > 2000
    # every raw message parsed in the compiled pass; only the first chunk (schemas, channels) went to mcap
    assert it.slow == 0 and it.bulk_chunks == it.chunks - 1 > 50


@pytest.mark.parametrize("block", [64, 1000, 50_000])
def test_small_read_blocks(logs, block):
    """Records spanning read blocks (every refill case) give the same items."""
    same(logs["mavlink"], block_size=block)
    same(logs["can"], block_size=block)


@pytest.mark.parametrize("transport", ["mavlink", "can"])
def test_source_same_items_and_stats_after_every_read(logs, transport):
    n, src = _same_source(logs[transport])
    assert n > 2000 and src.transport == transport
    assert (src.truncated, src.read_error) == (False, None)


@pytest.mark.parametrize("transport", ["mavlink", "can"])
def test_gse_analyze_summary_is_the_same_through_both_paths(logs, transport, tmp_path):
    path = str(logs[transport])
    s_bulk = json.loads((_analyze(tmp_path / "bulk", Path(path)).parent / "summary.json").read_text())
    cfg = StationConfig.from_json(recorded_config(path))  # what `gse analyze` does, with the reference reader
    res = run_station(McapRawSource(path, limits=cfg.limits(), bulk=False), tmp_path / "ref", cfg,
                      source_desc=path, write_report=False)
    s_ref = json.loads(Path(res.paths["summary"]).read_text())
    for s in (s_bulk, s_ref):
        s.pop("outputs")
        s.pop("wall_clock")
    info = s_bulk.pop("block_path", None)  # both logs go through the block station: how, not what
    assert info is not None and info["kernel_items"] > 0 and "block_path" not in s_ref
    assert s_bulk == s_ref
    assert s_bulk["raw_units"] > 2000


def _same_source(path):
    ref, new = McapRawSource(path, bulk=False), McapRawSource(path)
    n = 0
    while True:
        a, b = ref.read(), new.read()
        assert (b is None) == (a is None)
        if a is None:
            break
        assert _key(b) == _key(a)
        assert new.stats.as_dict() == ref.stats.as_dict()
        n += 1
    assert new.transport == ref.transport
    assert (new.truncated, new.read_error) == (ref.truncated, ref.read_error)
    return n, new


def test_source_on_cut_station_logs(logs, tmp_path):
    data = logs["mavlink"].read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in random.Random(2).sample(range(len(data) // 10, len(data)), 6):
        cut.write_bytes(data[:n])
        k, src = _same_source(cut)
        assert src.truncated and src.read_error and k > 100


def test_file_order_not_log_time_order(tmp_path):
    """Units recorded with log times going backwards (and forwards again) come back in the order written, as
    iter_raw gives them (mcap's iter_messages would sort them by log time)."""
    path = tmp_path / "order.mcap"
    times = [T0 + 5_000_000_000 - i * 250_000_000 for i in range(20)] + [T0 + i for i in range(5)]
    with Recorder(path, transport="mavlink") as rec:
        for i, t in enumerate(times):
            rec.raw(Received(t, "mavlink", bytes([i]), []))
            if i == 3:
                rec.flush()  # the first chunk holds the channels; the next is scanned in bulk
    it = same(path)
    assert [r.rx_time_ns for r in iter_raw_bulk(path)] == times and it.bulk_chunks >= 1


# ------------------------------------------------------------------------------------------------ odd messages
B = base64.b64encode
MAV_ODD = [
    b'{"rx_time_ns":%d,"data":"%s"}' % (T0, B(b"\xfd\x01\x02")),  # the exact form, between odd ones
    b'{"data":"%s","rx_time_ns":%d}' % (B(b"ab"), T0),  # other key order
    b'{"rx_time_ns": %d, "data": "%s"}' % (T0, B(b"abc")),  # spaces
    b'{"rx_time_ns":%d,"data":"%s"}\n' % (T0, B(b"x")),  # trailing white space
    b'{"rx_time_ns":%d,"data":"AAE\\u003d"}' % T0,  # an escape in the data
    b'{"rx_time_ns":%d,"data":"ab\\/c"}' % T0,  # an escaped slash in the base64
    b'{"rx\\u005ftime_ns":%d,"data":"AAEC"}' % T0,  # an escaped key
    b'{"rx_time_ns":%d,"data":"AAEC","extra":[1,2]}' % T0,  # extra key
    b'{"rx_time_ns":%d,"data":"AAEC","data":"AQID"}' % T0,  # duplicate key: the last wins
    b'{"rx_time_ns":1.765e18,"data":"AAEC"}',  # float
    b'{"rx_time_ns":%d,"data":"AAEC"}' % (2**64 + 5),  # beyond 64 bits
    b'{"rx_time_ns":%d,"data":"AAEC"}' % 2**63,  # just beyond int64
    b'{"rx_time_ns":%d,"data":"AAEC"}' % (2**63 - 1),  # the largest the compiled pass takes
    b'{"rx_time_ns":9999999999999999999,"data":"AAEC"}',  # 19 digits, too large
    b'{"rx_time_ns":99999999999999999999,"data":"AAEC"}',  # 20 digits
    b'{"rx_time_ns":-9223372036854775807,"data":"AAEC"}',
    b'{"rx_time_ns":-%d,"data":"AAEC"}' % 2**63,
    b'{"rx_time_ns":-5,"data":""}',  # negative, empty data
    b'{"rx_time_ns":-0,"data":"AA=="}',
    b'{"rx_time_ns":0,"data":"AAA="}',
    b'{"rx_time_ns":007,"data":"AAEC"}',  # leading zeros: not JSON, skipped
    b'{"rx_time_ns":-,"data":"AAEC"}',
    b'{"rx_time_ns":NaN,"data":"AAEC"}',  # NaN: int() fails, skipped
    b'{"rx_time_ns":"123","data":"AAEC"}',  # a string rx: int("123")
    b'{"rx_time_ns":true,"data":"AAEC"}',  # a bool rx: int(True)
    b'{"rx_time_ns":null,"data":"AAEC"}',
    b'{"data":"AAEC"}',  # no rx: the log time
    b'{"rx_time_ns":1,"data":"AB=="}',  # non-canonical padding bits (base64 still decodes it)
    b'{"rx_time_ns":1,"data":"AAF="}',
    b'{"rx_time_ns":1,"data":"AAE"}',  # unpadded: skipped
    b'{"rx_time_ns":1,"data":"AA*="}',  # bad character
    b'{"rx_time_ns":1,"data":"A==="}',
    b'{"rx_time_ns":1,"data":"AA=A"}',
    b'{"rx_time_ns":1,"data":"=AAA"}',
    b'{"rx_time_ns":1,"data":5}',
    b'{"rx_time_ns":1,"data":"AAEC"',  # cut
    b'{"rx_time_ns":1,"data":"AAEC"}}',
    b'{"rx_time_ns":1,"data":"AAEC"} ',
    b'[1,2]', b'"x"', b'5', b'null', b'{}', b'', b'\xff\xfe',
    '{"rx_time_ns":7,"data":"AAEC"}'.encode("utf-16"),  # json.loads reads UTF-16 too
    b'\xef\xbb\xbf{"rx_time_ns":7,"data":"AAEC"}',  # UTF-8 BOM
    b'{"rx_time_ns":%d,"arbitration_id":5,"is_extended_id":true,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AAEC"}' % T0,  # the CAN form on the MAVLink channel: bytes, extra keys ignored
    b'{"rx_time_ns":%d,"data":"%s"}' % (T0 + 1, B(bytes(range(256)))),
]

CAN_ODD = [
    b'{"rx_time_ns":%d,"arbitration_id":291,"is_extended_id":false,"is_fd":true,"bitrate_switch":true,'
    b'"data":"%s"}' % (T0, B(bytes(64))),  # the exact form
    b'{"rx_time_ns":%d,"arbitration_id":536870911,"is_extended_id":true,"is_fd":false,"bitrate_switch":false,'
    b'"data":""}' % T0,
    b'{"arbitration_id":1,"rx_time_ns":%d,"is_extended_id":false,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % T0,  # other order
    b'{"rx_time_ns":%d,"arbitration_id":1,"is_extended_id":1,"is_fd":0,"bitrate_switch":null,"data":"AQ=="}' % T0,
    b'{"rx_time_ns":%d,"arbitration_id":1.0,"is_extended_id":false,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % T0,
    b'{"rx_time_ns":%d,"arbitration_id":"0x10","is_extended_id":false,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % T0,  # int("0x10") fails: skipped
    b'{"rx_time_ns":%d,"arbitration_id":%d,"is_extended_id":false,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % (T0, 2**70),
    b'{"rx_time_ns":%d,"arbitration_id":1,"is_extended_id":false,"is_fd":false,"data":"AQ=="}' % T0,  # no BRS
    b'{"rx_time_ns":%d,"arbitration_id":1,"is_extended_id":false,"is_fd":false,"bitrate_switch":False,'
    b'"data":"AQ=="}' % T0,  # not JSON
    b'{"rx_time_ns":%d,"arbitration_id":1,"is_extended_id":tru,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % T0,
    b'{"rx_time_ns":%d,"data":"AQ=="}' % T0,  # the MAVLink form on the CAN channel: skipped (no arbitration_id)
    b'{"rx_time_ns":%d,"arbitration_id":-1,"is_extended_id":false,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % (2**63 + 9),
    b'{"rx_time_ns":%d,"arbitration_id":01,"is_extended_id":false,"is_fd":false,"bitrate_switch":false,'
    b'"data":"AQ=="}' % T0,
]


def _odd_with_recorder(path):
    """The odd messages through the recorder's own writer (fast chunk builder), one chunk a second, interleaved
    with exact-form units from ``Recorder.raw`` (huge and negative receive times included) and other topics."""
    with Recorder(path, transport="mavlink", chunk_interval_s=1.0) as rec:
        t = T0
        for i, d in enumerate(MAV_ODD + CAN_ODD):
            topic = "/raw/mavlink" if i < len(MAV_ODD) else "/raw/can"
            rec._write(topic, t, d, t)
            rec.link_stats({"bytes_in": i}, t)
            rec.raw(Received(t + 1, "mavlink", bytes([i % 256]) * (i % 5), []))
            rec.raw(Received(t + 2, "can", CanFrame(i, bytes([i % 256]) * (i % 9), bool(i & 1), bool(i & 2),
                                                     bool(i & 4)), []))
            t += 300_000_000
        for rx in (2**63, 2**64 + 7, -1, 2**63 - 1, 10**30):  # the station records such units at a good log time
            rec.raw(Received(rx, "mavlink", b"\xfd\x00", []), t)
            rec.raw(Received(rx, "can", CanFrame(7, b"\x01"), []), t)


def test_odd_raw_messages_through_the_recorder(tmp_path):
    path = tmp_path / "odd.mcap"
    _odd_with_recorder(path)
    it = same(path)
    assert it.skipped > 10 and it.slow > 40 and it.bulk_chunks > 5
    got = list(iter_raw_bulk(path))
    assert Received(2**63 - 1, "mavlink", b"\x00\x01\x02", []) in got
    assert Received(2**64 + 7, "mavlink", b"\xfd\x00", []) in got


def _stock_file(path, *, compression=CompressionType.ZSTD, chunking=True, crcs=True, chunk_size=2048):
    """The odd and exact messages through mcap's own Writer, plus a message on a channel never declared."""
    with open(path, "wb") as f:
        w = Writer(f, compression=compression, use_chunking=chunking, enable_crcs=crcs, chunk_size=chunk_size)
        w.start(profile="", library="test")
        sid = w.register_schema(name="raw", encoding="jsonschema", data=b"{}")
        other = w.register_channel(topic="/other", message_encoding="json", schema_id=sid)
        mav = w.register_channel(topic="/raw/mavlink", message_encoding="json", schema_id=sid)
        t = T0
        for i, d in enumerate(MAV_ODD * 3):
            w.add_message(mav, log_time=t, data=d, publish_time=t, sequence=i)
            w.add_message(other, log_time=t, data=b'{"rx_time_ns":1,"data":"AAEC"}', publish_time=t)
            t += 1000
        w.add_message(99, log_time=t, data=b'{"rx_time_ns":1,"data":"AAEC"}', publish_time=t)  # no channel
        can = w.register_channel(topic="/raw/can", message_encoding="json", schema_id=sid)  # mid-file
        for i, d in enumerate(CAN_ODD * 3):
            w.add_message(can, log_time=t, data=d, publish_time=t, sequence=i)
            t += 1000
        w.finish()


@pytest.mark.parametrize("compression,chunking,crcs", [
    (CompressionType.ZSTD, True, True), (CompressionType.LZ4, True, True), (CompressionType.NONE, True, True),
    (CompressionType.NONE, True, False), (CompressionType.ZSTD, False, True)])
def test_stock_writer_files(tmp_path, compression, chunking, crcs):
    path = tmp_path / "stock.mcap"
    _stock_file(path, compression=compression, chunking=chunking, crcs=crcs)
    it = same(path)
    assert it.skipped > 10
    assert (it.bulk_chunks > 3) if chunking else (it.chunks == 0)


def test_an_overflowing_rx_time_is_skipped_and_counted_as_in_the_reference(tmp_path):
    """int(inf) raises OverflowError in raw_to_received: both readers count the message as skipped (a bad JSON
    message) and read on, and ``gse analyze`` of such a log completes."""
    path = tmp_path / "inf.mcap"
    with Recorder(path, transport="mavlink") as rec:
        for i in range(5):
            rec.raw(Received(T0 + i, "mavlink", b"\x01", []))
        rec._write("/raw/mavlink", T0 + 9, b'{"rx_time_ns":1e400,"data":"AAEC"}', T0 + 9)
        rec.raw(Received(T0 + 10, "mavlink", b"\x02", []))
    ia, ib = iter_raw(path), iter_raw_bulk(path)
    a, ea = _drain(ia)
    b, eb = _drain(ib)
    assert b == a and len(a) == 6 and ea is None and eb is None
    assert ia.skipped == ib.skipped == 1
    # it completes; the log holds no payload telemetry, so the run is inconclusive (exit 3), never a pass
    assert gse_main(["analyze", str(path), "--out", str(tmp_path / "out"), "--quiet", "--no-report"]) == 3


# ------------------------------------------------------------------------------------------------ damaged files
def _chunk_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every top-level record (offsets into the file)."""
    spans, p = [], 8
    while p + 9 <= len(data):
        n = int.from_bytes(data[p + 1:p + 9], "little")
        spans.append((p, p + 9 + n))
        if data[p] == 0x02:
            break
        p += 9 + n
    return spans


def test_files_cut_anywhere(tmp_path):
    src = tmp_path / "odd.mcap"
    _odd_with_recorder(src)
    data = src.read_bytes()
    cuts = set(random.Random(11).sample(range(len(data)), 120)) | set(range(0, 12)) | set(range(len(data) - 40,
                                                                                                 len(data) + 1))
    for s, e in _chunk_spans(data):
        cuts |= {s, s + 1, s + 8, s + 9, s + 40, e - 1, e, e + 1}
    cut = tmp_path / "cut.mcap"
    seen = set()
    for n in sorted(c for c in cuts if c <= len(data)):
        cut.write_bytes(data[:n])
        it = same(cut)
        if it is not None:
            assert it.truncated == (n < len(data)), n
            seen.add(it.error)
    assert len(seen) >= 3  # several ways of ending (EndOfFile, struct error, the magic ...)


def test_stock_file_cut_anywhere(tmp_path):
    src = tmp_path / "stock.mcap"
    _stock_file(src, compression=CompressionType.NONE, crcs=False, chunk_size=512)
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in sorted(set(random.Random(5).sample(range(len(data)), 150))):
        cut.write_bytes(data[:n])
        same(cut)


def _mutate(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(len(b))
        kind = rng.choice(("flip", "set", "insert", "delete"))
        if kind == "flip":
            b[i] ^= 1 << rng.randrange(8)
        elif kind == "set":
            b[i] = rng.randrange(256)
        elif kind == "insert":
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 9)))
        else:
            del b[i:i + rng.randint(1, 9)]
    return bytes(b)


@pytest.mark.parametrize("kind", ["recorder", "stock_plain"])
def test_damaged_files(tmp_path, kind):
    """Bytes flipped, set, inserted, deleted anywhere: in compressed chunks (CRC and zstd errors), in plain chunks
    without CRCs (the records and JSON the compiled pass reads), in indexes, the summary, the footer."""
    src = tmp_path / "src.mcap"
    if kind == "recorder":
        _odd_with_recorder(src)
    else:
        _stock_file(src, compression=CompressionType.NONE, crcs=False, chunk_size=700)
    data = src.read_bytes()
    rng = random.Random(kind)
    bad = tmp_path / "bad.mcap"
    for _ in range(250):
        bad.write_bytes(_mutate(data, rng))
        same(bad)


def test_a_corrupt_chunk_ends_the_read_with_the_reference_error(tmp_path):
    path = tmp_path / "run.mcap"
    _odd_with_recorder(path)
    data = bytearray(path.read_bytes())
    chunks = [(s, e) for s, e in _chunk_spans(bytes(data)) if data[s] == 0x06]
    s, e = chunks[3]
    data[(s + e) // 2] ^= 0x40
    path.write_bytes(bytes(data))
    it = same(path)
    assert it.truncated and it.chunks == 3 and it.error


def test_not_mcap_and_missing(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"definitely not an mcap file")
    same(bad)
    from gse.recording.logread import LogReadError
    with pytest.raises(LogReadError):
        iter_raw_bulk(bad)
    with pytest.raises(FileNotFoundError):
        iter_raw_bulk(tmp_path / "missing.mcap")
    short = tmp_path / "short.mcap"
    short.write_bytes(b"\x89MCA")
    it = same(short)
    assert it.truncated and it.error == "file ends inside the MCAP magic"


# ------------------------------------------------------------------------------------------------ hand-made files
def _rec(op: int, body: bytes, length: int | None = None) -> bytes:
    return struct.pack("<BQ", op, len(body) if length is None else length) + body


def _s(x: bytes) -> bytes:
    return struct.pack("<I", len(x)) + x


def _channel(cid: int, topic: bytes) -> bytes:
    return _rec(0x04, struct.pack("<HH", cid, 0) + _s(topic) + _s(b"json") + struct.pack("<I", 0))


def _message(cid: int, data: bytes, t: int = T0, length: int | None = None) -> bytes:
    body = struct.pack("<HIQQ", cid, 0, t, t) + data
    return _rec(0x05, body, length)


def _chunk(inner: bytes, *, compression: bytes = b"", crc: bool = True, usize: int | None = None) -> bytes:
    import zlib
    body = struct.pack("<QQQI", T0, T0, len(inner) if usize is None else usize, zlib.crc32(inner) if crc else 0)
    return _rec(0x06, body + _s(compression) + struct.pack("<Q", len(inner)) + inner)


def _file(*records: bytes, footer: bytes | None = None, tail: bytes = b"\x89MCAP0\r\n") -> bytes:
    head = b"\x89MCAP0\r\n" + _rec(0x01, _s(b"") + _s(b"hand"))
    foot = _rec(0x02, struct.pack("<QQI", 0, 0, 0)) if footer is None else footer
    return head + b"".join(records) + _rec(0x0F, struct.pack("<I", 0)) + foot + tail


GOOD = b'{"rx_time_ns":%d,"data":"AAEC"}' % T0
CHANNELS = _channel(1, b"/raw/mavlink") + _channel(2, b"/raw/can") + _channel(3, b"/other")
HAND = {
    "plain": _file(CHANNELS, _chunk(_message(1, GOOD) + _message(3, GOOD))),
    "trailing bytes in a chunk": _file(CHANNELS, _chunk(_message(1, GOOD) + b"\x05\x01\x02")),
    "8 trailing bytes": _file(CHANNELS, _chunk(_message(1, GOOD) + b"\x00" * 8)),
    "a short message record": _file(CHANNELS, _chunk(_message(1, GOOD) + _rec(0x05, b"\x01\x00" + b"\x00" * 19))),
    "a message longer than its chunk": _file(CHANNELS, _chunk(_message(1, GOOD) + _message(1, GOOD, length=500))),
    "an unknown record in a chunk": _file(CHANNELS, _chunk(_rec(0x42, b"xyz") + _message(1, GOOD) + _rec(0x80, b""))),
    "a channel inside a chunk": _file(_chunk(_channel(1, b"/raw/mavlink") + _message(1, GOOD))),
    "a message before its channel": _file(_chunk(_message(1, GOOD)), _channel(1, b"/raw/mavlink"),
                                          _chunk(_message(1, GOOD))),
    "a channel redefined": _file(CHANNELS, _chunk(_message(1, GOOD)), _channel(1, b"/other"),
                                 _chunk(_message(1, GOOD)), _channel(3, b"/raw/mavlink"), _chunk(_message(3, GOOD))),
    "an empty chunk": _file(CHANNELS, _chunk(b""), _chunk(_message(1, GOOD))),
    "a top-level message": _file(CHANNELS, _message(1, GOOD), _message(2, GOOD), _message(7, GOOD)),
    "a short top-level message": _file(CHANNELS, _message(1, GOOD, length=10), _chunk(_message(1, GOOD))),
    "an unknown compression": _file(CHANNELS, _chunk(_message(1, GOOD), compression=b"brotli")),
    "a bad zstd chunk": _file(CHANNELS, _chunk(_message(1, GOOD), compression=b"zstd")),
    "a bad crc": _file(CHANNELS, _chunk(_message(1, GOOD)) [:-3] + b"\x00\x00\x00"),
    "a non-UTF-8 compression name": _file(CHANNELS, _chunk(_message(1, GOOD), compression=b"\xff")),
    "a non-UTF-8 topic": _file(_channel(1, b"\xff\xfe"), _chunk(_message(1, GOOD))),
    "a record longer than the file": _file(CHANNELS, _rec(0x0C, b"", length=10**9)),
    "a record over the length limit": _file(CHANNELS, _rec(0x0C, b"", length=5 * 2**30)),
    "a record padded": _file(_rec(0x04, _channel(1, b"/raw/mavlink")[9:] + b"pad"), _chunk(_message(1, GOOD))),
    "a record read past its length": _file(_rec(0x04, _channel(1, b"/raw/mavlink")[9:], length=10),
                                           _chunk(_message(1, GOOD))),
    "a message index with a ragged length": _file(CHANNELS, _chunk(_message(1, GOOD)),
                                                  _rec(0x07, struct.pack("<HI", 1, 8) + b"\x00" * 8),
                                                  _chunk(_message(1, GOOD))),
    "a chunk index with a ragged length": _file(CHANNELS, _chunk(_message(1, GOOD)),
                                                _rec(0x08, b"\x00" * 32 + struct.pack("<I", 5) + b"\x00" * 33)),
    "a short footer": _file(CHANNELS, _chunk(_message(1, GOOD)), footer=_rec(0x02, b"\x00" * 12)),
    "a long footer": _file(CHANNELS, _chunk(_message(1, GOOD)), footer=_rec(0x02, b"\x00" * 30)),
    "no closing magic": _file(CHANNELS, _chunk(_message(1, GOOD)), tail=b""),
    "a bad closing magic": _file(CHANNELS, _chunk(_message(1, GOOD)), tail=b"\x89MCAP0\r\x00"),
    "bytes after the magic": _file(CHANNELS, _chunk(_message(1, GOOD)), tail=b"\x89MCAP0\r\nmore"),
    "a cut closing magic": _file(CHANNELS, _chunk(_message(1, GOOD)), tail=b"\x89MC"),
    "no footer": _file(CHANNELS, _chunk(_message(1, GOOD)), footer=b"", tail=b""),
    "a CAN unit": _file(CHANNELS, _chunk(_message(2, CAN_ODD[0]) + _message(1, GOOD) + _message(2, CAN_ODD[1]))),
}


@pytest.mark.parametrize("name", list(HAND))
def test_hand_made_files(tmp_path, name):
    path = tmp_path / "hand.mcap"
    path.write_bytes(HAND[name])
    same(path)
    same(path, block_size=64)


def _overflows(data: bytes) -> bool:
    try:
        d = json.loads(data)
    except ValueError:
        return False
    return isinstance(d, dict) and any(isinstance(v, float) and abs(v) == float("inf") for v in d.values())


def test_mutated_exact_forms(tmp_path):
    """Thousands of recorder-form messages with one to three bytes changed, inserted or deleted (digits, quotes,
    base64 letters, padding, braces ...): whatever the compiled pass takes must be what json.loads +
    raw_to_received make of it, and everything else goes to them."""
    rng = random.Random(7)
    alphabet = b'0123456789-+.eE"{}:,=/AZaz \\tfnrul\x00\xff'
    forms = [b'{"rx_time_ns":%d,"data":"%s"}' % (T0 + 17, B(bytes(range(k)))) for k in (0, 1, 2, 3, 4, 5)]
    forms += [CAN_ODD[0], CAN_ODD[1]]
    path = tmp_path / "mut.mcap"
    with Recorder(path, transport="mavlink", chunk_size=8192) as rec:
        for i in range(4000):
            base = rng.choice(forms)
            b = bytearray(base)
            for _ in range(rng.randint(1, 3)):
                j = rng.randrange(len(b))
                op = rng.randrange(3)
                if op == 0:
                    b[j] = rng.choice(alphabet)
                elif op == 1:
                    b[j:j] = bytes([rng.choice(alphabet)])
                else:
                    del b[j]
            topic = "/raw/can" if base.startswith(b'{"rx_time_ns":%d,"arb' % T0) else "/raw/mavlink"
            if _overflows(bytes(b)):
                continue  # int(inf) raises out of both readers (test_an_overflowing_rx_time_...): not here
            rec._write(topic, T0 + i, bytes(b), T0 + i)
            rec._write(topic, T0 + i, base, T0 + i)
    it = same(path)
    assert it.bulk_chunks > 20 and it.slow > 1000 and it.skipped > 1000


def test_can_block_source_on_whole_and_cut_logs(logs, tmp_path):
    """``McapCanSource`` (a CAN log in blocks, what ``open_mcap`` opens) hands out, item by item, what the reference
    ``McapRawSource(bulk=False)`` does — the same items and statistics at every item — and ends a cut log the same
    way (``truncated``, ``read_error``)."""
    from gse.recording.mcap_source import McapCanSource

    data = logs["can"].read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in [len(data)] + random.Random(3).sample(range(len(data) // 10, len(data)), 3):
        cut.write_bytes(data[:n])
        ref, new = McapRawSource(cut, bulk=False), McapCanSource(cut)
        k = 0
        while True:
            a, b = ref.read(), new.read()
            assert (b is None) == (a is None)
            if a is None:
                break
            assert _key(b) == _key(a) and new.stats.as_dict() == ref.stats.as_dict()
            k += 1
        assert k > 100 and new.exhausted
        assert (new.truncated, new.read_error) == (ref.truncated, ref.read_error)
        assert new.truncated == (n < len(data))
