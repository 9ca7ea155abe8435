"""The bulk MAVLink path (decoders.bulk_mavlink, decoders.bulk_sources) checked frame for frame against pymavlink's
parser, sample for sample and counter for counter against the readable oracle decoder (tests/mavlink_oracle.py, the
Python scan the package had before the compiled scan became ``MavlinkDecoder`` itself), and item for item against
TlogSource, on streams and tlogs made with the project's own encoder, tlog writer and simulated payload."""

from __future__ import annotations

import dataclasses
import json
import math
import random
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from decoders import bulk_mavlink as bm
from decoders import bulk_sources, mavlink_dialect as dialect
from decoders.bulk_mavlink import BulkMavlinkDecoder, payload_records, scan_frames
from decoders.bulk_sources import BulkTlogSource
from decoders.links import open_source
from decoders.mavlink import MavlinkEncoder
from decoders.mavlink_sources import TlogSource, TlogWriter
from decoders.samples import DOWNLINK_TYPES, GyroSample, OnboardEstimate
from replay.recordings import EPOCH_US, write_tlog

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_helpers import every_sample  # noqa: E402
from mavlink_oracle import MESSAGES, OracleDecoder  # noqa: E402
from reliability_helpers import samples  # noqa: E402

KEY = bytes(range(1, 33))
WRONG = bytes(range(2, 34))
HYP = settings(max_examples=60, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                      HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def compiled():
    bm.warm_up()


@pytest.fixture(scope="module")
def sim() -> list:
    """A simulated pass of two payloads (ids 1 and 2), with NaN onboard estimates in one (rejected samples)."""
    a = samples(30.0, system_id=1)
    b = samples(34.0, system_id=2, name="onboard_state_nan", seed=5)
    out = sorted(a + b, key=lambda s: getattr(s, "time_us", 0))
    assert any(isinstance(s, OnboardEstimate) and not all(map(math.isfinite, s.q)) for s in out)
    return out


def variety(n: int = 12) -> list:
    """Every message type (uplink too), values varied; every third sample with zeros at its end, so MAVLink 2
    truncates its payload on the wire."""
    out = []
    for i in range(n):
        for s in every_sample(i, sysid=7):
            if i % 3 == 0 and isinstance(s, GyroSample):
                s = dataclasses.replace(s, status=0, temperature_c=0.0)
            out.append(s)
    return out


def mav1_heartbeat(sysid: int, compid: int, seq: int) -> bytes:
    m = dialect.MAVLink(None, sysid, compid)
    m.seq = seq
    return m.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(m, force_mavlink1=True)


def mixed_stream(sim_samples: list) -> bytes:
    """Packets of two unsigned encoders, a signed one, heartbeats (MAVLink 2 and 1), truncated payloads."""
    e1, e7 = MavlinkEncoder(1, 191), MavlinkEncoder(7, 3)
    es = MavlinkEncoder(2, 191, signing_key=KEY)
    out = []
    chosen = sim_samples[:250] + [s for s in sim_samples if s.system_id == 2][-60:]  # with NaN estimates
    for k, s in enumerate(chosen):
        enc = es if s.system_id == 2 else e1
        out.append(enc.encode(s))
        if k % 25 == 0:
            out += [enc.heartbeat(), mav1_heartbeat(9, 1, k & 0xFF)]
    out += [e7.encode(s) for s in variety()]
    return b"".join(out)


# ------------------------------------------------------------------------------------------------ layouts
def _struct_format(dt: np.dtype) -> str:
    codes = {"u1": "B", "i1": "b", "<u2": "H", "<i2": "h", "<u4": "I", "<i4": "i", "<u8": "Q", "<i8": "q",
             "<f4": "f", "<f8": "d"}
    out = "<"
    for name in dt.names:
        sub = dt.fields[name][0]
        n = int(np.prod(sub.shape)) if sub.shape else 1
        out += ("%d" % n if n > 1 else "") + codes[sub.base.str.replace("|", "")]
    return out


def test_layouts_from_the_xml_are_the_generated_dialect():
    assert set(bm.LAYOUTS) == set(MESSAGES) == set(dialect.mavlink_map)
    assert 0 in bm.LAYOUTS  # HEARTBEAT from the included minimal.xml
    rng = random.Random(1)
    for mid, cls in dialect.mavlink_map.items():
        lay = bm.LAYOUTS[mid]
        assert lay.name == cls.msgname
        assert lay.dtype.itemsize == cls.unpacker.size
        assert list(lay.fieldnames) == list(cls.ordered_fieldnames) == list(lay.dtype.names)
        assert list(lay.lengths) == list(cls.lengths)
        assert lay.crc_extra == cls.crc_extra
        assert _struct_format(lay.dtype) == cls.unpacker.format
        # the view reads every byte where struct reads it
        for _ in range(20):
            raw = bytes(rng.randrange(256) for _ in range(cls.unpacker.size))
            rec = np.frombuffer(raw, lay.dtype)[0]
            flat = []
            for name in lay.fieldnames:
                v = rec[name].tolist()
                flat += v if isinstance(v, list) else [v]
            assert repr(flat) == repr(list(cls.unpacker.unpack(raw)))


def test_crc_table_is_mavlinks_x25():
    from decoders.mavlink import x25crc

    rng = random.Random(2)
    for n in (0, 1, 7, 100, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        crc = 0xFFFF
        for b in data:
            crc = (crc >> 8) ^ int(bm._CRC_TABLE[(crc ^ b) & 0xFF])
        assert crc == x25crc(data) == dialect.x25crc(data).crc


# ------------------------------------------------------------------------------------------------ vs pymavlink
def test_frames_and_fields_match_pymavlink_parse_buffer(sim):
    stream = mixed_stream(sim)
    msgs = dialect.MAVLink(None).parse_buffer(stream)
    tab = scan_frames(stream)
    assert len(msgs) == len(tab) > 350
    assert tab.crc_failures == tab.unknown_ids == 0 and int(tab.length.sum()) == len(stream)
    rows = {}
    for mid in bm.LAYOUTS:
        rec = payload_records(stream, tab, mid)
        for f, r in zip(np.flatnonzero(tab.msgid == mid).tolist(), rec):
            rows[f] = r
    kinds = set()
    for f, m in enumerate(msgs):
        off, ln = int(tab.offset[f]), int(tab.length[f])
        assert stream[off:off + ln] == bytes(m.get_msgbuf())
        assert (int(tab.msgid[f]), int(tab.sysid[f]), int(tab.compid[f]), int(tab.seq[f])) == \
            (m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq())
        assert bool(tab.flags[f] & 1) == (stream[off] == 0xFD and len(m.get_msgbuf()) - 12 - stream[off + 1] == 13)
        for name in m._fieldnames:
            assert repr(rows[f][name].tolist()) == repr(getattr(m, name)), (m.get_type(), name)
        kinds.add((m.get_type(), stream[off], int(tab.flags[f]), stream[off + 1] < bm.LAYOUTS[m.get_msgId()]
                   .dtype.itemsize))
    # the stream did hold MAVLink 1 frames, signed frames and truncated payloads
    assert ("HEARTBEAT", 0xFE, 0, False) in kinds
    assert any(k[2] == 1 for k in kinds) and any(k[3] for k in kinds)


# ------------------------------------------------------------------------------------------------ vs the oracle
def _state(dec) -> dict:
    d = dec.stats.as_dict()
    d["rejected_log"] = list(dec.stats.rejected_log)
    d["clock_resets"] = dec.validator.clock_resets
    d["pending"] = dec.pending
    return d


def _same(a: list, b: list) -> None:
    assert [repr(x) for x in a] == [repr(x) for x in b]  # repr: NaN fields compare too


def assert_like_reference(parts, key=None, decoder_key=None) -> dict:
    """Feed ``parts`` to the oracle decoder and to MavlinkDecoder (= BulkMavlinkDecoder, the compiled scan); samples
    and every counter agree after each feed and after the flush. Returns the final stats."""
    ref, bulk = OracleDecoder(signing_key=key), BulkMavlinkDecoder(signing_key=key)
    for p in parts:
        _same(bulk.feed(p), ref.feed(p))
        assert _state(bulk) == _state(ref)
    _same(bulk.flush(), ref.flush())
    assert _state(bulk) == _state(ref)
    return ref.stats.as_dict()


def _splits(data: bytes, rng: random.Random, n: int) -> list:
    cuts = sorted(rng.randrange(len(data) + 1) for _ in range(n))
    return [data[a:b] for a, b in zip([0] + cuts, cuts + [len(data)])]


def corrupt(data: bytes, rng: random.Random, edits: int) -> bytes:
    """Random byte flips, insertions (random bytes and markers), deletions, duplications; then maybe a cut."""
    b = bytearray(data)
    for _ in range(edits):
        i = rng.randrange(max(len(b), 1))
        kind = rng.randrange(5)
        if kind == 0 and b:
            b[i] ^= 1 << rng.randrange(8)
        elif kind == 1:
            b[i:i] = bytes(rng.choice((0xFD, 0xFE, rng.randrange(256))) for _ in range(rng.randint(1, 30)))
        elif kind == 2:
            del b[i:i + rng.randint(1, 40)]
        elif kind == 3:
            b[i:i] = b[i:i + rng.randint(1, 120)]
        else:
            b[i] = rng.choice((0xFD, 0xFE, 0x00, 0x01))
    if rng.random() < 0.5:
        del b[rng.randrange(len(b) + 1):]
    return bytes(b)


def test_clean_stream_like_the_reference_any_split(sim):
    stream = mixed_stream(sim)
    st_ = assert_like_reference([stream])
    assert st_["frames_in"] > 350 and st_["bytes_skipped"] == 0 and st_["rejected"]
    rng = random.Random(3)
    assert_like_reference(_splits(stream, rng, 40))
    assert_like_reference([stream[i:i + 1] for i in range(0, 3000)])  # byte by byte


@pytest.mark.parametrize("seed", range(8))
def test_corrupted_streams_like_the_reference(sim, seed):
    rng = random.Random(seed)
    bad = corrupt(mixed_stream(sim), rng, 5 + 10 * seed)
    st_ = assert_like_reference(_splits(bad, rng, seed * 5))
    assert st_["bytes_skipped"] > 0


def test_mavlink1_and_unknown_ids_like_the_reference():
    rng = random.Random(4)
    parts = []
    for k in range(200):
        parts.append(mav1_heartbeat(1 + k % 3, 1, (k * 7) & 0xFF))
        if k % 5 == 0:  # a MAVLink 1 frame of an id outside the dialect, with a valid-looking header
            body = bytes([rng.randrange(20), k & 0xFF, 1, 1, rng.randrange(1, 256)]) + bytes(rng.randrange(256)
                                                                                           for _ in range(20))
            parts.append(b"\xfe" + body[:1] + body[1:] + b"\x00\x00")
        if k % 7 == 0:  # a MAVLink 2 header with an unknown id
            parts.append(b"\xfd\x02\x00\x00\x05\x01\x01\x10\x27\x00ab\x00\x00")
    st_ = assert_like_reference([b"".join(parts)])
    assert st_["unknown_ids"] > 0 and st_["frames_in"] >= 200 and st_["lost_packets"] > 0
    assert_like_reference(_splits(corrupt(b"".join(parts), rng, 30), rng, 20))


def _signed_plan(sim):
    """Good signed packets of payload 1, forged ones (wrong key), unsigned ones, replays of earlier good ones."""
    good, forged, plain = (MavlinkEncoder(1, 191, signing_key=KEY), MavlinkEncoder(66, 191, signing_key=WRONG),
                           MavlinkEncoder(67, 191))
    out, captured = [], []
    for i, s in enumerate(x for x in sim if x.system_id == 1 and isinstance(x, DOWNLINK_TYPES)):
        p = good.encode(s)
        out.append(p)
        captured.append(p)
        if i % 5 == 0:
            out.append(forged.encode(dataclasses.replace(s, system_id=66)))
        if i % 7 == 0:
            out.append(plain.encode(dataclasses.replace(s, system_id=67)))
        if i % 9 == 0 and len(captured) > 3:
            out.append(captured[-3])
    return out


def test_signed_streams_like_the_reference(sim):
    plan = _signed_plan(sim)
    stream = b"".join(plan)
    st_ = assert_like_reference([stream], key=KEY)
    assert {"accepted", "bad_signature", "unsigned", "replayed"} <= set(st_["signing"])
    assert_like_reference(_splits(stream, random.Random(5), 30), key=KEY)
    assert_like_reference([stream], key=WRONG)  # nothing accepted but the other's forged ones
    assert assert_like_reference([stream])["signing"] == {}  # without a key everything decodes
    assert_like_reference([corrupt(stream, random.Random(6), 40)], key=KEY)


@HYP
@given(edits=st.integers(0, 40), seed=st.integers(0, 2**32 - 1), splits=st.integers(0, 12),
       key=st.sampled_from((None, KEY)))
def test_mutated_streams_like_the_reference(sim, edits, seed, splits, key):
    rng = random.Random(seed)
    base = b"".join(_signed_plan(sim)[:80]) if key else mixed_stream(sim)[:6000]
    bad = corrupt(base, rng, edits)
    assert_like_reference(_splits(bad, rng, splits), key=key)


@HYP
@given(data=st.binary(max_size=2000), splits=st.integers(0, 6), seed=st.integers(0, 1000))
def test_arbitrary_bytes_like_the_reference(data, splits, seed):
    assert_like_reference(_splits(data, random.Random(seed), splits))


# ------------------------------------------------------------------------------------------------ vs TlogSource
def _src_state(src) -> dict:
    d = src.stats.as_dict()
    d["rejected_log"] = [src.stats.rejected_log.popleft() for _ in range(len(src.stats.rejected_log))]
    d["records"] = src.records
    d["clock_resets"] = src.decoder.validator.clock_resets
    return d


def _items(src) -> list:
    out = []
    with src:
        while True:
            it = src.read()
            if it is None:
                if src.exhausted:
                    break
                continue
            out.append((it.rx_time_ns, it.transport, it.raw, [repr(s) for s in it.samples], _src_state(src)))
        assert src.read() is None
    return out


def assert_tlog_like_reference(path, block_sizes=(None, 997), **kw) -> list:
    """BulkTlogSource (several block sizes) and TlogSource: the same items and the same stats after each read."""
    want = _items(TlogSource(path, **kw))
    for bs in block_sizes:  # None: the default
        got = _items(BulkTlogSource(path, **kw) if bs is None else BulkTlogSource(path, block_size=bs, **kw))
        assert len(got) == len(want)
        for k, (g, w) in enumerate(zip(got, want)):
            assert g == w, (bs, k)
    return want


def _tlog(path, sim_samples, key=None) -> Path:
    write_tlog(path, sim_samples, signing_key=key)
    return path


def test_open_source_gives_the_bulk_tlog_source(tmp_path, sim):
    p = _tlog(tmp_path / "a.tlog", sim[:50])
    with open_source(str(p)) as src:
        assert isinstance(src, BulkTlogSource) and isinstance(src, TlogSource) and src.is_file
        items = list(src)
    assert src.records == len(items) == 50


def test_clean_tlog_like_the_reference(tmp_path, sim):
    p = _tlog(tmp_path / "clean.tlog", sim)
    want = assert_tlog_like_reference(p, block_sizes=(None, 997, 320, 4096))
    last = want[-1][-1]
    assert last["records"] == len(sim) and last["bytes_skipped"] == 0 and last["rejected"]
    assert_read_samples_like_reference(p, want)


def test_tlog_larger_than_the_default_block_like_the_reference(tmp_path, sim):
    raw = _tlog(tmp_path / "one.tlog", sim).read_bytes()
    p = tmp_path / "five.tlog"
    p.write_bytes(raw * 5)  # the repeats go back in payload time: rejected, counted
    assert p.stat().st_size > 2 * bulk_sources.DEFAULT_BLOCK
    want = assert_tlog_like_reference(p, block_sizes=(None,))
    assert want[-1][-1]["records"] == 5 * len(sim) and want[-1][-1]["rejected"]["time_backwards"] > 0


def assert_read_samples_like_reference(p, want, **kw) -> None:
    """``read_samples`` (whole blocks, no items), also after a few ``read()``s: the same samples and final stats."""
    flat = [s for w in want for s in w[3]]
    last = want[-1][-1]
    for first in (0, 5):
        with BulkTlogSource(p, block_size=1500, **kw) as src:
            got = [repr(s) for _ in range(first) for s in src.read().samples]
            got += [repr(s) for s in src.read_samples()]
            assert src.exhausted and src.read() is None
        assert got == flat
        assert src.stats.as_dict() == {k: v for k, v in last.items() if k in src.stats.as_dict()}
        assert src.records == last["records"]
        assert list(src.stats.rejected_log) == [e for w in want for e in w[-1]["rejected_log"]][-4096:]


@pytest.mark.parametrize("seed", range(10))
def test_corrupted_tlogs_like_the_reference(tmp_path, sim, seed):
    rng = random.Random(100 + seed)
    raw = _tlog(tmp_path / "c.tlog", sim).read_bytes()
    p = tmp_path / "bad.tlog"
    p.write_bytes(corrupt(raw, rng, 3 + 8 * seed))
    want = assert_tlog_like_reference(p)
    assert want and want[-1][-1]["bytes_skipped"] > 0
    assert_read_samples_like_reference(p, want)


def test_tlog_clock_jumps_resets_and_odd_stamps_like_the_reference(tmp_path, sim):
    enc = MavlinkEncoder(1, 191)
    rng = random.Random(8)
    t = EPOCH_US
    p = tmp_path / "jumps.tlog"
    with TlogWriter(p) as w:
        for k, s in enumerate(x for x in sim if x.system_id == 1):
            r = rng.random()
            if r < 0.03:
                t = rng.choice((0, 1_000, 2**64 - 1, t + 10**12, t - 10**10))  # resets, absurd stamps
            elif r < 0.06:
                w.write(enc.encode(s), rng.randrange(2**64))  # one odd stamp, then back
                continue
            t = min(t + 50_000, 2**64 - 1)
            w.write(enc.encode(s), t)
    want = assert_tlog_like_reference(p)
    for kw in ({"max_step_s": 0.01}, {"max_step_s": -5.0}, {"max_step_s": 1e13}):
        assert_tlog_like_reference(p, block_sizes=(997,), **kw)
    assert want[-1][-1]["records"] > 0


@pytest.mark.parametrize("max_step_s", [86400.0, 0.01, -5.0, -3600.0])
def test_tlog_time_stamps_at_the_edges_of_plausible_like_the_reference(tmp_path, sim, max_step_s):
    """After a record at t, one at t + dt followed by garbage (so the clock-reset rule does not apply): dt at and
    just beyond 1 h back and ``max_step_s`` ahead. The reference takes some as records and others as garbage."""
    enc = MavlinkEncoder(1, 191)
    step = int(max_step_s * 1e6)
    t = EPOCH_US
    p = tmp_path / "edges.tlog"
    with TlogWriter(p) as w:
        for k, s in enumerate(x for x in sim[:200] if x.system_id == 1):
            t += 50_000
            w.write(enc.encode(s), t)
            if k % 10 == 9:
                for dt in (-3_600_000_000, -3_600_000_001, step, step + 1, step - 1, -5_400_000_000):
                    w.write(enc.encode(s), t)
                    w.write(enc.encode(s), t + dt)
                    w._f.write(b"\x00\x01\x02")
    want = assert_tlog_like_reference(p, block_sizes=(None, 997), max_step_s=max_step_s)
    kinds = {(len(w[2]) == 3 + 8 + 44, w[-1]["records"] > 0) for w in want}
    assert (True, True) in kinds  # some edge records were rejected (garbage of record + 3 bytes)


def test_tlog_garbage_longer_than_a_block_like_the_reference(tmp_path, sim):
    raw = _tlog(tmp_path / "g.tlog", sim[:200]).read_bytes()
    rng = random.Random(9)
    clean = bytes(b for b in range(256) if b not in (0xFD, 0xFE))
    junk = bytes(rng.choice(clean) for _ in range(5000)) + bytes(rng.randrange(256) for _ in range(3000))
    p = tmp_path / "gg.tlog"
    p.write_bytes(junk + raw[:4000] + junk + raw[4000:] + junk[:100])
    want = assert_tlog_like_reference(p, block_sizes=(None, 997, 1024))
    assert max(len(w[2]) for w in want) > 3 * 997  # one garbage item spans several blocks


def test_signed_tlogs_like_the_reference(tmp_path, sim):
    p = tmp_path / "s.tlog"
    with TlogWriter(p) as w:
        for k, pkt in enumerate(_signed_plan(sim)):
            w.write(pkt, EPOCH_US + 10_000 * k)
    for key in (KEY, WRONG, None):
        want = assert_tlog_like_reference(p, block_sizes=(None, 1000), signing_key=key)
        if key is KEY:
            assert set(want[-1][-1]["signing"]) == {"accepted", "bad_signature", "unsigned", "replayed"}
            assert_read_samples_like_reference(p, want, signing_key=key)
    p2 = tmp_path / "s2.tlog"
    p2.write_bytes(corrupt(p.read_bytes(), random.Random(10), 30))
    assert_tlog_like_reference(p2, signing_key=KEY)


@HYP
@given(edits=st.integers(0, 30), seed=st.integers(0, 2**32 - 1), block=st.integers(300, 3000))
def test_mutated_tlogs_like_the_reference(tmp_path_factory, sim, edits, seed, block):
    d = tmp_path_factory.mktemp("hyp")
    raw = _tlog(d / "m.tlog", sim[:120]).read_bytes()
    p = d / "mm.tlog"
    p.write_bytes(corrupt(raw, random.Random(seed), edits))
    assert_tlog_like_reference(p, block_sizes=(block,))


@HYP
@given(data=st.binary(max_size=3000), block=st.integers(300, 1000))
def test_arbitrary_tlog_files_like_the_reference(tmp_path_factory, data, block):
    p = tmp_path_factory.mktemp("arb") / "x.tlog"
    p.write_bytes(data)
    assert_tlog_like_reference(p, block_sizes=(block,))


# ------------------------------------------------------------------------------------------------ the station
def _run(src, out):
    from gse.station.config import StationConfig
    from gse.recording.logread import read_messages
    from gse.cli.run import run_station

    cfg = StationConfig()
    res = run_station(src, out, cfg, source_desc="in.tlog", write_report=False)
    summary = json.loads(Path(res.paths["summary"]).read_text())
    for k in ("wall_clock", "outputs"):
        summary.pop(k)
    summary.pop("block_path", None)  # how the bulk source's batches were taken (tests/test_block_station.py)
    msgs = [(topic, t, json.dumps(d, sort_keys=True, default=repr)) for topic, t, d in read_messages(res.paths["mcap"])]
    return res.exit_code, summary, msgs


@pytest.mark.parametrize("damage", [0, 40])
def test_run_station_same_summary_and_log(tmp_path, sim, damage):
    from gse.station.config import StationConfig

    p = _tlog(tmp_path / "in.tlog", sim)
    if damage:
        p.write_bytes(corrupt(p.read_bytes(), random.Random(damage), damage))
    limits = StationConfig().limits()
    want = _run(TlogSource(p, limits=limits), tmp_path / "ref")
    got = _run(BulkTlogSource(p, limits=limits, block_size=2000), tmp_path / "bulk")
    assert got[0] == want[0]
    assert got[1] == want[1]
    assert len(got[2]) == len(want[2]) > 100 and got[2] == want[2]
    assert want[1]["link"]["frames_in"] > 0
