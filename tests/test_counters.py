"""Counters that must say what the docs say (issue 13, item 4), checked on files built with pymavlink's packer (the
repo's ``MavlinkEncoder``) and python-can's writers, with the expected counts worked out by hand:

- ``input_truncated`` for every file source (``.tlog``, candump ``.log``, ``.asc``, ``.blf``), cut by the test;
- CAN error frames on ``/raw/can``, so analysing the station's own ``run.mcap`` gives the same ``crc_failures``;
- an exact duplicate packet is ``ordering.duplicate`` (no rejection, no 255-packet sequence gap);
- two gyro packets swapped inside the reorder window are both processed (the window puts them in order), on the
  per-item and on the block path alike.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from decoders.bulk_can import BulkCanFileSource
from decoders.bulk_sources import BulkTlogSource
from decoders.can import CanDecoder, CanEncoder
from decoders.can_sources import CanFileWriter
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.mavlink_sources import TlogSource, TlogWriter
from decoders.samples import GyroSample
from decoders.source import CanFrame
from decoders.validate import Limits, Validator
from gse.cli.commands import main as gse_main
from gse.station.config import StationConfig
from gse.recording.logread import iter_raw
from gse.recording.raw_reader import iter_raw_bulk
from gse.cli.run import run_station
from replay.payload import simulate
from replay.recordings import EPOCH_US, PAYLOAD_COMPONENT
from replay.scenario import load_scenario

from can_helpers import ReferenceFileSource, downlink
from mavlink_helpers import every_sample



def _error_frame() -> CanFrame:
    """What python-can's readers give for an error frame (no id, no data, its default extended id)."""
    return CanFrame(0, b"", True, False, False, True)


def _analyze(path, out, *extra) -> dict:
    assert gse_main(["analyze", str(path), "--out", str(out), "--no-report", "--quiet", *extra]) in (0, 1)
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def static_records():
    """20 s of the static scenario as tlog records (receive time µs, packet, sample): 10 Hz gyro, 1 Hz ACS."""
    scn = dataclasses.replace(load_scenario("static"), duration_s=20.0)
    enc = MavlinkEncoder(1, PAYLOAD_COMPONENT)
    return [(EPOCH_US + s.time_us, enc.encode(s), s) for s in simulate(scn, seed=1)]


def _write_tlog(path, records):
    with TlogWriter(path) as w:
        for t, pkt, _ in records:
            w.write(pkt, t)
    return path


# ---------------------------------------------------------------------------------------------- input_truncated
def _tlog_cuts(raw: bytes, last_len: int) -> dict:
    """Cuts of a tlog whose last record is ``last_len`` bytes (8-byte time stamp + frame)."""
    rec = len(raw) - last_len
    return {"in the time stamp": raw[:rec + 5], "after the time stamp": raw[:rec + 8],
            "in the frame header": raw[:rec + 10], "in the payload": raw[:rec + 30], "one byte short": raw[:-1]}


def _drain(src):
    items = list(src)
    return items, src.truncated


def test_tlog_truncated_in_both_sources(tmp_path):
    enc = MavlinkEncoder(42, 1)
    pkts = [enc.encode(s) for i in range(5) for s in every_sample(i)[:4]]
    whole = _write_tlog(tmp_path / "whole.tlog", [(1_000_000 + 1000 * k, p, None) for k, p in enumerate(pkts)])
    raw = whole.read_bytes()
    for src in (TlogSource(whole), BulkTlogSource(whole)):
        items, cut = _drain(src)
        assert cut is False and src.records == len(pkts)
    for name, data in _tlog_cuts(raw, 8 + len(pkts[-1])).items():
        p = tmp_path / "cut.tlog"
        p.write_bytes(data)
        ref, ref_cut = _drain(TlogSource(p))
        got, got_cut = _drain(BulkTlogSource(p))
        assert ref_cut is True and got_cut is True, name
        assert [(i.rx_time_ns, i.raw) for i in got] == [(i.rx_time_ns, i.raw) for i in ref]
    # garbage at the end that is not the start of a record is no cut record
    p = tmp_path / "garbage_tail.tlog"
    p.write_bytes(raw + b"\x00" * 40)
    assert _drain(TlogSource(p))[1] is False and _drain(BulkTlogSource(p))[1] is False


def test_analyze_reports_a_cut_tlog(tmp_path, static_records):
    whole = _write_tlog(tmp_path / "whole.tlog", static_records)
    raw = whole.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(raw[:-7])  # inside the last record's frame
    assert _analyze(whole, tmp_path / "a")["input_truncated"] is False
    assert _analyze(cut, tmp_path / "b")["input_truncated"] is True


def _can_file(path, samples, extra=()):
    """``samples`` as CAN FD frames through python-can's writer for ``path``'s suffix, 1 ms apart; ``extra``:
    (index, frame) pairs inserted before the index-th frame."""
    enc = CanEncoder()
    frames = [f for s in samples for f in enc.encode(s)]
    for i, f in sorted(extra, key=lambda x: -x[0]):
        frames.insert(i, f)
    with CanFileWriter(path) as w:
        for k, f in enumerate(frames):
            w.write(f, (EPOCH_US + 1000 * k) * 1000)
    return frames


def _cut_can(raw: bytes, suffix: str) -> bytes:
    if suffix == ".blf":
        return raw[:-20]  # inside the last (compressed) container
    body = raw.rstrip()
    if suffix == ".asc":  # inside the last frame line (its footer gone with it)
        body = body[:body.rfind(b"\n", 0, body.rfind(b"\n"))]
    return body[:-5]  # the last line cut in the middle, without its newline


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_can_file_truncated_in_both_sources(tmp_path, suffix):
    whole = tmp_path / ("whole" + suffix)
    _can_file(whole, downlink(30))
    cut = tmp_path / ("cut" + suffix)
    cut.write_bytes(_cut_can(whole.read_bytes(), suffix))
    for p, want in ((whole, False), (cut, True)):
        ref, ref_cut = _drain(ReferenceFileSource(p))
        got, got_cut = _drain(BulkCanFileSource(p))
        assert ref_cut is want and got_cut is want, (suffix, p.name, ref_cut, got_cut)
        assert [(i.rx_time_ns, i.raw) for i in got] == [(i.rx_time_ns, i.raw) for i in ref]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_analyze_reports_a_cut_can_file(tmp_path, suffix):
    whole = tmp_path / ("whole" + suffix)
    _can_file(whole, downlink(30))
    cut = tmp_path / ("cut" + suffix)
    cut.write_bytes(_cut_can(whole.read_bytes(), suffix))
    assert _analyze(whole, tmp_path / "a")["input_truncated"] is False
    assert _analyze(cut, tmp_path / "b")["input_truncated"] is True


# ---------------------------------------------------------------------------------------------- CAN error frames
@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_error_frames_survive_the_station_mcap(tmp_path, suffix):
    path = tmp_path / ("errors" + suffix)
    frames = _can_file(path, downlink(30), extra=[(5, _error_frame()), (17, _error_frame()),
                                                         (40, _error_frame())])
    first = _analyze(path, tmp_path / "first")
    assert first["link"]["crc_failures"] == 3
    assert first["raw_units"] == len(frames)  # every frame as received, the error frames among them
    mcap = tmp_path / "first" / "run.mcap"
    ref, got = list(iter_raw(mcap)), list(iter_raw_bulk(mcap))
    assert [(r.rx_time_ns, r.raw) for r in got] == [(r.rx_time_ns, r.raw) for r in ref]
    assert [r.raw for r in ref if r.raw.is_error_frame] == [_error_frame()] * 3
    again = _analyze(mcap, tmp_path / "again")
    assert again["link"]["crc_failures"] == 3
    assert again["link"] == first["link"] and again["counts"] == first["counts"]


def test_decoder_counts_an_error_frame_as_a_crc_failure():
    dec = CanDecoder()
    assert dec.feed(CanFrame(0x20000080, bytes(8), True, False, False, True)) == []
    st = dec.stats
    assert (st.crc_failures, st.frames_in, st.bytes_in, st.bytes_skipped, st.bytes_decoded) == (1, 0, 8, 8, 0)


# ---------------------------------------------------------------------------------------------- time line
def test_validator_passes_a_sample_within_the_window_behind_the_newest():
    w_us = 500_000
    v = Validator(Limits(reorder_window_s=w_us / 1e6))
    g = GyroSample(1, 10_000_000, 0, (0.0,) * 4, 0, 20.0)
    at = lambda t: dataclasses.replace(g, time_us=t)  # noqa: E731
    assert v.check(g) is None
    assert v.check(at(10_000_000)) is None  # a repeat: for the reorder window to count as a duplicate
    assert v.check(at(10_000_000 - w_us)) is None  # exactly the window behind: still ordered by the window
    assert v.check(at(10_000_000 - w_us - 1)) == "time_backwards"  # beyond the window's span
    assert v._last[(1, "GyroSample")] == 10_000_000  # the newest does not move back
    assert v.check(at(10_100_000)) is None
    # a reboot far behind the window: rejected until clock_reset_after consecutive samples agree
    reasons = [v.check(at(1_000 + 100_000 * k)) for k in range(Limits().clock_reset_after)]
    assert reasons == ["time_backwards"] * Limits().clock_reset_after and v.clock_resets == 1
    assert v.check(at(1_000 + 100_000 * 5)) is None


def test_mavlink_repeated_packet_is_no_sequence_gap():
    enc = MavlinkEncoder(42, 1)
    pkts = [enc.encode(s) for s in every_sample(0)[:4]]
    stream = pkts[0] + pkts[1] + pkts[1] + pkts[2] + pkts[3]
    dec = MavlinkDecoder(Limits(reorder_window_s=0.5))
    out = dec.feed(stream)
    assert dec.stats.lost_packets == 0 and dict(dec.stats.rejected) == {}
    assert len(out) == 5  # the repeat passes the time check: the station's reorder window counts it


def test_mavlink_255_lost_packets_are_no_repeat():
    """The same seq 256 frames later, but another packet: 255 packets were lost (not a repeat), fed packet by
    packet and in one piece, and in the readable oracle; an exact repeat of the bytes stays no gap."""
    from mavlink_oracle import OracleDecoder

    enc = MavlinkEncoder(42, 1)
    pkts = [enc.encode(s) for s in (every_sample(0) * 60)[:258]]
    for stream, lost in (([pkts[0], pkts[256], pkts[257]], 255), ([pkts[0], pkts[0], pkts[1]], 0)):
        dec, whole, oracle = MavlinkDecoder(), MavlinkDecoder(), OracleDecoder()
        for p in stream:
            dec.feed(p)
            oracle.feed(p)
        whole.feed(b"".join(stream))
        whole.flush()
        assert dec.stats.lost_packets == whole.stats.lost_packets == oracle.stats.lost_packets == lost


def _summary_counts(s: dict) -> dict:
    return {k: s[k] for k in ("counts", "ordering", "link", "raw_units", "verdict", "payloads")}


def _both_paths(path, tmp_path, name):
    block = _analyze(path, tmp_path / (name + "_block"))
    item = _analyze(path, tmp_path / (name + "_item"), "--per-item")
    assert "block_path" in block and "block_path" not in item
    assert _summary_counts(block) == _summary_counts(item)
    return block


def test_swapped_gyro_packets_are_put_in_order(tmp_path, static_records):
    recs = list(static_records)
    gyro = [i for i, r in enumerate(recs) if isinstance(r[2], GyroSample)]
    a, b = gyro[100], gyro[101]  # 10 Hz: 100 ms apart in payload time, well inside the 0.5 s window
    assert recs[b][2].time_us - recs[a][2].time_us == 100_000
    recs[a], recs[b] = (recs[a][0],) + recs[b][1:], (recs[b][0],) + recs[a][1:]  # packets swapped on the link
    clean = _both_paths(_write_tlog(tmp_path / "clean.tlog", static_records), tmp_path, "clean")
    s = _both_paths(_write_tlog(tmp_path / "swapped.tlog", recs), tmp_path, "swapped")
    assert s["link"]["rejected"] == {}
    assert s["ordering"] == {"late": 0, "duplicate": 0, "bad_receive_times": 0}
    assert s["counts"] == clean["counts"]
    ref = s["payloads"]["1"]["reference"]
    assert ref["gyro_used"] == clean["payloads"]["1"]["reference"]["gyro_used"] == s["counts"]["gyro"]
    assert ref["gaps"] == {}


def test_duplicate_packet_is_a_duplicate(tmp_path, static_records):
    recs = list(static_records)
    c = [i for i, r in enumerate(recs) if isinstance(r[2], GyroSample)][120]
    recs.insert(c + 1, recs[c])  # the same bytes again (same sequence number, same sample)
    clean = _both_paths(_write_tlog(tmp_path / "clean.tlog", static_records), tmp_path, "clean")
    path = _write_tlog(tmp_path / "dup.tlog", recs)
    s = _both_paths(path, tmp_path, "dup")
    assert s["ordering"]["duplicate"] == 1 and s["ordering"]["late"] == 0
    assert s["link"]["lost_packets"] == 0 and s["link"]["rejected"] == {}
    assert s["payloads"]["1"]["reference"]["gyro_used"] == clean["payloads"]["1"]["reference"]["gyro_used"]
    again = _analyze(tmp_path / "dup_block" / "run.mcap", tmp_path / "again")  # the station's log, re-decoded
    assert again["ordering"] == s["ordering"] and again["link"]["lost_packets"] == 0


def test_can_duplicate_and_swap(tmp_path):
    samples = downlink(40)
    gyro = [i for i, x in enumerate(samples) if isinstance(x, GyroSample)]
    swapped = list(samples)
    swapped[gyro[20]], swapped[gyro[21]] = samples[gyro[21]], samples[gyro[20]]  # sent out of order (seq in order)
    dup_path = tmp_path / "dup.log"
    enc = CanEncoder()
    fr = [f for x in samples for f in enc.encode(x)]
    k = next(i for i, f in enumerate(fr) if (f.arbitration_id & ~0xFF) == 0x00A52000 and i > 30)
    fr.insert(k + 1, fr[k])
    with CanFileWriter(dup_path) as w:
        for j, f in enumerate(fr):
            w.write(f, (EPOCH_US + 1000 * j) * 1000)
    swap_path = tmp_path / "swap.log"
    _can_file(swap_path, swapped)
    config = StationConfig()
    for path in (dup_path, swap_path):
        got = []
        for src in (ReferenceFileSource(path, config.limits()), BulkCanFileSource(path, config.limits())):
            res = run_station(src, tmp_path / (path.stem + type(src).__name__), config, write_report=False)
            got.append(_summary_counts(res.summary))
        assert got[0] == got[1]
        s = got[0]
        assert s["link"]["rejected"] == {} and s["link"]["lost_packets"] == 0
        assert s["ordering"] == {"late": 0, "duplicate": 1 if path is dup_path else 0, "bad_receive_times": 0}
