"""The CAN decoder (decoders/bulk_can.py, a block at a time) against the oracles, on real frames: cantools'
``decode_message`` value for value (type and bits); ``ReferenceDecoder`` (tests/can_helpers.py: cantools per frame,
the accounting rules frame by frame, the Validator) sample for sample and counter for counter after every frame,
with the blocks cut anywhere; ``ReferenceFileSource`` (python-can's readers) item for item and counter for counter
after every ``read()``, and ``run_station`` summaries."""

from __future__ import annotations

import dataclasses
import functools
import math
import random
import struct

import cantools
import numpy as np
import pytest
from can_helpers import (ReferenceDecoder, ReferenceFileSource, assert_same_as_can_file_source, downlink,
                         encode_all, one_of_each, snapshot)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_helpers import samples as simulated

from decoders.bulk_can import (LINE_ERROR, LINE_FRAME, BulkCanDecoder, BulkCanFileSource, FrameBlock, MessageLayout,
                               parse_log_block)
from decoders.can import NODE_MASK, CanEncoder, load_database
from decoders.can_sources import open_can_source, write_can_file
from decoders.samples import GyroSample, OnboardEstimate
from decoders.source import CanFrame
from decoders.validate import Limits
from replay.recordings import write_can

DB = load_database()
EST = DB.get_message_by_name("GSE_ESTIMATE")
GYRO = DB.get_message_by_name("GSE_GYRO")
T0_NS = 1_767_225_600_000_000_000


# --- helpers ----------------------------------------------------------------------------------------------------

def same(a, b) -> bool:
    """Identical Python values: same type, and for floats the same bits (NaN payloads and -0.0 included)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    return a == b


def cantools_or_none(db, msg, data: bytes):
    try:
        return db.decode_message(msg.frame_id, data, decode_choices=False, scaling=True,
                                 force_extended_id=msg.is_extended_frame)
    except Exception:  # noqa: BLE001 - cantools refuses the payload (an undefined multiplexer value)
        return None


def assert_layout_matches_cantools(db, msg, payloads: np.ndarray) -> tuple[int, int]:
    """Every row of ``payloads`` decodes as cantools decodes it; returns (rows decoded, rows refused)."""
    cols, present, ok = MessageLayout(msg).decode(payloads)
    decoded = refused = 0
    for i in range(payloads.shape[0]):
        ref = cantools_or_none(db, msg, payloads[i].tobytes())
        if ref is None:
            assert not ok[i], f"{msg.name} row {i}: cantools refuses, bulk decoded"
            refused += 1
            continue
        assert ok[i], f"{msg.name} row {i}: cantools decodes, bulk refused"
        got = {k: cols[k][i] for k in cols if present[k][i]}
        assert got.keys() == ref.keys(), (msg.name, i)
        for k, v in ref.items():
            mine = got[k].item() if isinstance(got[k], np.generic) else got[k]
            assert same(mine, v), (msg.name, k, i, mine, v)
        decoded += 1
    return decoded, refused


def special_payloads(length: int) -> np.ndarray:
    """Edge patterns: zeros, ones, one bit set at a time, every 4-byte word a float special (NaN payloads,
    signalling NaN, ±inf, -0.0, subnormal, float32 max)."""
    rows = [bytes(length), b"\xff" * length]
    rows += [(1 << b).to_bytes(length, "little") for b in range(0, 8 * length, 7)]
    for word in (0x7FC00001, 0x7F800001, 0xFF800000, 0x7F800000, 0x80000000, 0x00000001, 0x7F7FFFFF):
        rows.append(struct.pack("<I", word) * (length // 4))
    return np.frombuffer(b"".join(rows), dtype=np.uint8).reshape(len(rows), length).copy()


@functools.lru_cache(maxsize=4)
def sim_samples(seconds: float = 20.0, system_id: int = 1) -> tuple:
    return tuple(simulated(seconds, system_id=system_id))


@functools.lru_cache(maxsize=2)
def sim_frames(seconds: float = 20.0) -> tuple:
    """Two simulated payloads (node 1 and 2) interleaved in time, plus one sample of every type (node 7)."""
    a, b = sim_samples(seconds, 1), sim_samples(seconds, 2)
    merged = sorted(a + b, key=lambda s: (getattr(s, "time_us", 0), s.system_id))
    return tuple(encode_all(one_of_each()) + encode_all(merged))


# --- (a) signal values against cantools -------------------------------------------------------------------------

@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_every_signal_of_every_dbc_message_equals_cantools(name):
    msg = DB.get_message_by_name(name)
    rng = np.random.default_rng(20261215)
    P = rng.integers(0, 256, size=(400, msg.length), dtype=np.uint8)
    if msg.name == "GSE_ESTIMATE":  # the multiplexer: mostly defined values, some not
        P[:, 1] = rng.choice(np.array([0, 0, 1, 1, 2, 255], dtype=np.uint8), size=400)
    P = np.concatenate([P, special_payloads(msg.length)])
    decoded, refused = assert_layout_matches_cantools(DB, msg, P)
    assert decoded > 300
    assert (refused > 0) == (msg.name == "GSE_ESTIMATE")


def test_frames_of_the_encoder_equal_cantools():
    frames = sim_frames(10.0)
    by_base: dict = {}
    for f in frames:
        by_base.setdefault(f.arbitration_id & ~NODE_MASK, []).append(f.data)
    assert len(by_base) == len(DB.messages)
    for base, datas in by_base.items():
        msg = DB.get_message_by_frame_id(base)
        P = np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(len(datas), msg.length)
        decoded, refused = assert_layout_matches_cantools(DB, msg, P)
        assert decoded == len(datas) and refused == 0


#: Layouts our DBC does not use: Motorola and Intel at odd offsets, 3..64-bit, signed, scaled (integer, float,
#: integer scale with a float offset, a float signal with an integer scale), 64-bit unaligned, a 4-bit
#: multiplexer in the high nibble with choices, signals in several branches.
MIXED_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 2147484001 MIXED: 64 A
 SG_ le_u3 : 3|3@1+ (1,0) [0|0] "" B
 SG_ le_s13 : 6|13@1- (1,0) [0|0] "" B
 SG_ le_u64x : 19|64@1+ (3,0.5) [0|0] "" B
 SG_ be_u12 : 95|12@0+ (1,0) [0|0] "" B
 SG_ be_s20 : 99|20@0- (0.5,-3) [0|0] "" B
 SG_ be_f32 : 123|32@0- (1,0) [0|0] "" B
 SG_ le_f64 : 160|64@1- (2,1) [0|0] "" B
 SG_ be_s7 : 231|7@0- (3,-100) [0|0] "" B
 SG_ be_u64 : 235|64@0+ (1,0) [0|0] "" B
 SG_ le_s64 : 320|64@1- (1,0) [0|0] "" B
 SG_ be_u40 : 389|40@0+ (0.001,7) [0|0] "" B

BO_ 356 MUXED: 16 A
 SG_ sel M : 7|4@0+ (1,0) [0|0] "" B
 SG_ tail2 : 0|4@1+ (2,0) [0|0] "" B
 SG_ a m0 : 8|16@1+ (0.01,0) [0|0] "" B
 SG_ b m1 : 8|16@1- (1,5) [0|0] "" B
 SG_ c m1 : 24|32@1+ (1,0) [0|0] "" B
 SG_ d m2 : 8|32@1- (1,0) [0|0] "" B
 SG_ tail : 71|64@0+ (1,0) [0|0] "" B

VAL_ 356 sel 0 "zero" 1 "one" ;
SIG_VALTYPE_ 2147484001 be_f32 : 1;
SIG_VALTYPE_ 2147484001 le_f64 : 2;
"""
MIXED = cantools.database.load_string(MIXED_DBC, "dbc")


@pytest.mark.parametrize("name", ["MIXED", "MUXED"])
def test_motorola_unaligned_signed_scaled_and_multiplexed_layouts_equal_cantools(name):
    msg = MIXED.get_message_by_name(name)
    kinds = {(s.byte_order, s.is_signed, s.is_float, type(s.conversion).__name__) for s in msg.signals}
    assert len(kinds) >= 4  # the layouts really are mixed
    rng = np.random.default_rng(7)
    P = np.concatenate([rng.integers(0, 256, size=(1500, msg.length), dtype=np.uint8),
                        special_payloads(msg.length)])
    decoded, refused = assert_layout_matches_cantools(MIXED, msg, P)
    assert decoded > 250  # MUXED: 3 of 16 selector values are defined
    assert (refused > 0) == (name == "MUXED")  # selector values 3..15 are not defined


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.binary(min_size=64, max_size=64), st.binary(min_size=16, max_size=16))
def test_mixed_layouts_equal_cantools_on_generated_payloads(a, b):
    for name, data in (("MIXED", a), ("MUXED", b)):
        msg = MIXED.get_message_by_name(name)
        assert_layout_matches_cantools(MIXED, msg, np.frombuffer(data, dtype=np.uint8).reshape(1, -1))


# --- (b) the decoder against the per-frame oracle (ReferenceDecoder) ------------------------------------------------

def assert_same_as_can_decoder(frames, block_sizes=None, limits=None, per_frame=True):
    """Feed ``frames`` to CanDecoder one by one and to BulkCanDecoder in blocks; after every frame the samples and
    every LinkStats counter agree (``per_frame``), and at the end after ``flush``; the validators agree."""
    ref = ReferenceDecoder(limits)
    bulk = BulkCanDecoder(limits)
    rng = random.Random(len(frames))
    i = 0
    n_samples = 0
    sizes = iter(block_sizes or [])
    while i < len(frames):
        size = next(sizes, None) or rng.choice([1, 2, 3, 7, 64, 500, 4096])
        chunk = frames[i:i + size]
        result = bulk.decode(FrameBlock.from_frames(chunk))
        assert len(result) == len(chunk)
        if per_frame:
            for j, f in enumerate(chunk):
                want = ref.feed(f, 0)
                got = [] if result.samples[j] is None else [result.samples[j]]
                assert got == want, (i + j, f)
                assert all(same(x, y) for g, w in zip(got, want) for x, y in
                           zip(dataclasses.astuple(g), dataclasses.astuple(w)) if isinstance(x, float))
                result.apply(bulk.stats, j)
                assert snapshot(bulk.stats) == snapshot(ref.stats), (i + j, f)
                n_samples += len(want)
        else:
            want = [ref.feed(f, 0) for f in chunk]
            got = [[] if s is None else [s] for s in result.samples]
            assert got == want
            result.apply_all(bulk.stats)
            assert snapshot(bulk.stats) == snapshot(ref.stats)
            n_samples += sum(map(len, want))
        i += len(chunk)
    assert bulk.flush() == ref.flush() == []
    assert snapshot(bulk.stats) == snapshot(ref.stats)
    v, w = bulk.validator, ref.validator
    assert (v.clock_resets, v._last, v._pending) == (w.clock_resets, w._last, w._pending)
    return ref.stats, n_samples


def test_clean_stream_matches_can_decoder_frame_by_frame():
    frames = list(sim_frames())
    stats, n = assert_same_as_can_decoder(frames)
    assert n > 800 and stats.frames_in == len(frames) and stats.bad_frames == 0 and not stats.rejected
    assert stats.counts.keys() == {"GyroSample", "AcsAttitude", "OnboardEstimate", "PayloadStatus",
                                   "AcsStimulus", "FilterReset"}


@pytest.mark.parametrize("how", ["whole", "one_by_one"])
def test_block_boundaries_anywhere_give_the_same_result(how):
    frames = list(sim_frames(5.0))
    sizes = [len(frames)] if how == "whole" else [1] * len(frames)
    assert_same_as_can_decoder(frames, sizes, per_frame=how == "one_by_one")
    assert_same_as_can_decoder(frames, [len(frames)], per_frame=False)  # apply_all: the same totals and keys


def test_lossy_stream_matches_can_decoder():
    rng = random.Random(11)
    frames = [f for f in sim_frames() if rng.random() > 0.07]  # frames dropped: gaps, orphan estimate parts
    stats, _ = assert_same_as_can_decoder(frames)
    assert stats.lost_packets > 50 and stats.rejected["incomplete"] > 5 and len(stats.lost_by_stream) >= 6


def _corrupt(frames, seed: int) -> tuple[list, dict]:
    rng = random.Random(seed)
    est_base = EST.frame_id
    out, made = [], {"flip": 0, "unknown": 0, "short": 0, "long": 0, "mux": 0, "dup": 0}
    for f in frames:
        r = rng.random()
        if r < 0.05:  # random byte changes: seq, part, floats (NaN, huge), times (back, jump)
            data = bytearray(f.data)
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            if rng.random() < 0.3:
                data[0] = rng.randrange(256)  # the seq byte: a gap, or a step back
            out.append(dataclasses.replace(f, data=bytes(data)))
            made["flip"] += 1
            continue
        if r < 0.07:
            out.append(CanFrame(0x1234500 | rng.randrange(256), rng.randbytes(8), True))
            out.append(CanFrame(rng.randrange(0x800), f.data, False, True))
            made["unknown"] += 2
        elif r < 0.09:
            out.append(dataclasses.replace(f, data=f.data[:rng.randrange(len(f.data))]))
            made["short"] += 1
        elif r < 0.10:
            out.append(dataclasses.replace(f, data=f.data + b"\0" * rng.randint(1, 16)))
            made["long"] += 1
        elif r < 0.11:
            data = bytearray(64)
            data[1] = rng.randrange(2, 256)
            out.append(CanFrame(est_base | rng.choice([1, 2]), bytes(data), True, True))
            made["mux"] += 1
        elif r < 0.12 and out:
            out.append(out[-1])  # a repeated frame: seq steps by 0, time goes back
            made["dup"] += 1
        out.append(f)
    return out, made


@pytest.mark.parametrize("seed", [1, 2])
def test_corrupted_stream_matches_can_decoder(seed):
    frames, made = _corrupt(list(sim_frames()), seed)
    assert min(made.values()) > 0
    stats, _ = assert_same_as_can_decoder(frames)
    assert stats.unknown_ids >= made["unknown"] and stats.malformed >= made["short"] + made["long"]
    assert stats.lost_packets > 0 and stats.rejected
    assert stats.rejected_log


def test_every_seq_step_and_estimate_part_order_matches_can_decoder():
    """Every step 0..255 of ``seq`` on one stream (gap boundaries at 1, 127, 128), and estimate parts in every
    order (0 0, 1 1, 0 then 1 with a wrong seq, 1 without 0)."""
    enc = CanEncoder(9)
    gyro = [f for k in range(300) for f in enc.encode(GyroSample(9, 1000 * (k + 1), k, (0.1,) * 4, 0, 20.0))]
    seq, frames = 0, []
    for k, step in enumerate(list(range(256)) * 2):
        seq = (seq + step) & 0xFF
        frames.append(dataclasses.replace(gyro[k % 300], data=bytes([seq]) + gyro[k % 300].data[1:]))
    est = encode_all(downlink(30, system_id=9))
    est = [f for f in est if f.arbitration_id & ~NODE_MASK == EST.frame_id]
    rng = random.Random(2)
    parts = []
    for _ in range(300):
        f = rng.choice(est)
        if rng.random() < 0.3:
            f = dataclasses.replace(f, data=bytes([rng.randrange(256)]) + f.data[1:])
        parts.append(f)
    stats, _ = assert_same_as_can_decoder(frames + parts + est, [37] * 50)
    assert stats.lost_packets > 0 and stats.rejected["incomplete"] > 50 and stats.counts["OnboardEstimate"] > 0


def test_value_and_time_rejections_and_clock_reset_match_can_decoder():
    base = list(sim_samples(10.0, 3))
    bad = []
    for k, s in enumerate(base):
        if isinstance(s, GyroSample) and k % 17 == 0:
            s = dataclasses.replace(s, rates=(math.nan,) + s.rates[1:])
        elif isinstance(s, GyroSample) and k % 19 == 0:
            s = dataclasses.replace(s, rates=(9.0,) + s.rates[1:])  # beyond full scale
        elif isinstance(s, OnboardEstimate) and k % 13 == 0:
            s = dataclasses.replace(s, q=(0.5, 0.5, 0.5, 0.9))  # not unit
        elif isinstance(s, OnboardEstimate) and k % 23 == 0:
            s = dataclasses.replace(s, cov=s.cov[:11] + (-1e-9,) + s.cov[12:])  # negative variance (part 1)
        elif isinstance(s, OnboardEstimate) and k % 29 == 0:
            s = dataclasses.replace(s, bias=(math.inf, 0.0, 0.0))
        bad.append(s)
    jump = 900_000_000  # 900 s later: time_jump until the clock-reset rule takes the new time line
    later = [dataclasses.replace(s, time_us=s.time_us + jump) if hasattr(s, "time_us") else s for s in base[:150]]
    rebooted = [dataclasses.replace(s, time_us=s.time_us - 5_000_000) if hasattr(s, "time_us") else s
                for s in base[100:250]]  # back in time
    frames = encode_all(bad + later + rebooted)
    stats, _ = assert_same_as_can_decoder(frames)
    assert {"non_finite", "rate_beyond_full_scale", "quaternion_norm", "covariance_negative", "time_jump",
            "time_backwards"} <= stats.rejected.keys()
    ref = ReferenceDecoder()
    for f in frames:
        ref.feed(f)
    assert ref.validator.clock_resets > 0


@pytest.mark.parametrize("jump_s, accepted", [(0.1, True), (0.0999995, False), (0.100001, True)])
def test_a_time_step_of_exactly_the_jump_limit_matches_can_decoder(jump_s, accepted):
    frames = encode_all(downlink(40, system_id=4))  # 100 ms steps: 0.1 s * 1e6 is exactly 100000.0
    stats, _ = assert_same_as_can_decoder(frames, limits=Limits(max_time_jump_s=jump_s, clock_reset_after=100))
    gyro_est = {k: v for k, v in stats.rejected_by_source.items() if k.split("/")[0] in ("GyroSample",
                                                                                      "OnboardEstimate")}
    assert (not gyro_est) == accepted  # (1 Hz ACS and status jump 1 s in every case)


def test_estimates_pending_on_several_streams_are_all_counted_at_flush():
    frames = []
    for node in (1, 2, 3):
        f = encode_all(downlink(4, system_id=node))
        frames += f[:-1]  # each stream ends with the part 0 of an estimate
    stats, _ = assert_same_as_can_decoder(frames, [5] * 20)
    assert stats.rejected == {"incomplete": 3}


@pytest.mark.parametrize("limits", [Limits(max_time_jump_s=0.05, clock_reset_after=2),
                                    Limits(quaternion_norm_tol=1e-9, gyro_full_scale_rad_s=0.05),
                                    Limits(max_time_jump_s=math.inf, quaternion_norm_tol=math.nan)])
def test_other_limits_match_can_decoder(limits):
    frames, _ = _corrupt(list(sim_frames(5.0)), 5)
    stats, _ = assert_same_as_can_decoder(frames, limits=limits)
    assert stats.rejected


_known = st.builds(lambda b, n: b | n, st.sampled_from([m.frame_id for m in DB.messages]), st.integers(0, 255))
_frame = st.builds(
    CanFrame,
    arbitration_id=st.one_of(_known, st.integers(0, 0x1FFFFFFF)),
    data=st.one_of(st.binary(max_size=72), st.sampled_from([8, 32, 48, 64]).flatmap(
        lambda n: st.binary(min_size=n, max_size=n))),
    is_extended_id=st.booleans(), is_fd=st.booleans(), bitrate_switch=st.just(False),
    is_error_frame=st.sampled_from([False] * 9 + [True]))


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_frame, max_size=40), st.data())
def test_arbitrary_frames_match_can_decoder(frames, data):
    real = encode_all(downlink(3, system_id=data.draw(st.integers(0, 255))))
    stream = frames + real
    data.draw(st.randoms(use_true_random=False)).shuffle(stream)
    sizes = data.draw(st.lists(st.integers(1, 50), max_size=10))
    assert_same_as_can_decoder(stream, sizes)


def test_other_layouts_of_the_same_messages_match_can_decoder():
    """The same message names laid out big-endian with a scaled float: the Validator (not the vectorised checks)
    judges samples whose fields are not plain float64 columns, and the values are cantools' own."""
    text = (load_database().as_dbc_string()
            .replace("SG_ status : 8|8@1+", "SG_ status : 15|8@0+")
            .replace("SG_ rate_0 : 128|32@1- (1,0)", "SG_ rate_0 : 128|32@1- (0.5,0.25)")
            .replace(f"SIG_VALTYPE_ {GYRO.frame_id | 1 << 31} temperature_c : 1;", "")
            .replace("SG_ gyros_in_use m0 : 16|8@1+", "SG_ gyros_in_use : 16|8@1+"))  # in both parts now
    db = cantools.database.load_string(text, "dbc")
    assert db.get_message_by_name("GSE_ESTIMATE").get_signal_by_name("gyros_in_use").multiplexer_ids is None
    gyro = db.get_message_by_name("GSE_GYRO")
    assert gyro.get_signal_by_name("status").byte_order == "big_endian"
    assert not gyro.get_signal_by_name("temperature_c").is_float  # an int32 now: not a float64 column
    remade, _ = _corrupt(list(sim_frames(5.0)), 4)
    ref, bulk = ReferenceDecoder(database=db), BulkCanDecoder(database=db)
    assert not bulk._types[[t.name for t in bulk._types].index("GSE_GYRO")].fast
    want = [ref.feed(f) for f in remade]
    assert bulk.feed_many(remade) == want
    assert snapshot(bulk.stats) == snapshot(ref.stats)
    assert sum(isinstance(s, GyroSample) for w in want for s in w) > 40
    assert 0 not in {s.gyros_in_use for w in want for s in w if isinstance(s, OnboardEstimate)}  # part 0's


# --- (c) the file source against python-can's readers (ReferenceFileSource) -----------------------------------------

@functools.lru_cache(maxsize=1)
def _log_lines() -> list[str]:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "sim.log"
        write_can(p, sim_samples(10.0))
        return p.read_text().splitlines()


def test_clean_log_matches_can_file_source(tmp_path):
    path = tmp_path / "clean.log"
    frames = list(sim_frames(10.0))
    write_can_file(path, [(f, T0_NS + i * 1_234_567) for i, f in enumerate(frames)])
    n, ref = assert_same_as_can_file_source(path)
    assert n == len(frames) and ref.stats.frames_in == len(frames)
    assert n == sum(1 for _ in BulkCanFileSource(path, block_bytes=777))  # a block boundary in most lines


#: Lines python-can reads without raising, most of them not in the form the compiled parser takes.
ODD_LINES = [
    "", "   ", "\t", "\t(1767225601.5) can0 123#00 R", "(1767225601.5)  can0 123#0011",
    "(1767225601.5) can0 123#R", "(1767225601.5) can0 123#R5 T", "(1767225601.5) can0 20000080#0000000000000000",
    "(1767225601.5) can0 20000080#", "(1767225601.5) can0 9FFFFFFF#00 R", "(1e12) can0 123#00",
    "(100000000000.0) can0 20000080#0000000000000000", "(100000000000.0) can0 00A52001#",
    "(99999999999.0) can0 00A52001#00 R", "(100000000000.0) can0 123#00", "(nan) can0 123#00", "(-inf) can0 1#",
    "(1767225601.5) can0 123#ABC", "(1767225601.5) can0 0x123#00", "(1767225601.5) can0 12345678#00 t",
    "(1767225601.5) 0 123#00", "(1767225601.5) can0 123##300", "(1767225601.5) can0 123##0 T",
    "(1767225601.5) can0 00A52001##1" + "AB" * 65, "(1767225601.123456789) can0 00A52001##1" + "00" * 48,
    "(001767225601.5) can0 7FF#", "(1767225601.) can0 1#01 R", "[1767225601.5] can0 123#00",
    "(1767225601.5) can0 123#00 \x0b", "(1767225601.5) can0\x1f123#00 R", "(1767225601.5) c\x00n 123#00 R",
    "(1_767_225_601.5) can0 123#00 R", "(17672256015e-1) can0 00a52001##1" + "ff" * 64 + " r",
]


def _odd_log(tmp_path, recordable: bool = False) -> object:
    """Simulated frames with ODD_LINES spread among them (and lowercase hex in some frames). ``recordable``: without
    the line whose time (1e20 ns) python-can accepts but an MCAP log_time (uint64 ns) cannot hold."""
    lines = list(_log_lines())
    rng = random.Random(3)
    out = []
    odd = iter([x for x in ODD_LINES if not (recordable and x.startswith("(99999999999.0)"))] * 3)
    for k, line in enumerate(lines):
        if k % 7 == 3:
            out.append(next(odd, ""))
        out.append(line.lower().replace("vcan0", "VCAN0") if k % 11 == 5 else line)
    rng.shuffle(out[-50:])  # some out of order: seq steps back, times go back
    path = tmp_path / "odd.log"
    path.write_text("\n".join(out) + "\n", encoding="ascii")
    return path


@pytest.mark.parametrize("block_bytes", [1 << 20, 1000])
def test_log_with_odd_lines_matches_can_file_source(tmp_path, block_bytes):
    path = _odd_log(tmp_path)
    n, ref = assert_same_as_can_file_source(path, block_bytes=block_bytes, block_frames=97)
    st_ = ref.stats
    assert n > 300 and st_.crc_failures > 0 and st_.malformed > 0 and st_.unknown_ids > 0 and ref.error is None


@pytest.mark.parametrize("bad", ["garbage", "(1.0) can0 123", "(1.0) can0 123#00 X", "(1.0) can0 123##X00",
                                 "(1.0) can0 12G#00", "(1.0) can0 123#R5x", "(x) can0 123#00", "(1.0) can0 #00",
                                 "# a comment", "(1.0) can0 123##", "(1.0) can0 123#-1"])
def test_a_line_python_can_rejects_is_malformed_and_the_next_line_is_read(tmp_path, bad):
    lines = list(_log_lines())
    path = tmp_path / "bad.log"
    path.write_text("\n".join(lines[:300] + [bad] + lines[300:]) + "\n", encoding="ascii")
    n, ref = assert_same_as_can_file_source(path, block_bytes=5000)
    assert n == len(lines) and ref.error is None and ref.stats.malformed == 1


@pytest.mark.parametrize("variant", ["crlf", "cr", "cr_end", "non_ascii", "bad_utf8", "cut_last_line",
                                     "no_newline"])
def test_line_ends_and_non_ascii_bytes_match_can_file_source(tmp_path, variant):
    """CRLF, lone CR, a non-ASCII character or a byte that is not UTF-8 inside a frame line, a cut last line: our
    parser throughout, line by line as python-can reads each (a line that is not UTF-8 is one bad line)."""
    text = "\n".join(_log_lines()) + "\n"
    data = text.encode()
    if variant == "crlf":
        data = text.replace("\n", "\r\n").encode()
    elif variant == "cr":
        data = text.replace("\n", "\r").encode()
    elif variant == "cr_end":  # the last line ended by CR alone
        data = data[:-1] + b"\r"
    elif variant == "non_ascii":
        data = data[:4000] + "µ".encode() + data[4000:]
    elif variant == "bad_utf8":
        data = data[:20000] + b"\xff" + data[20000:]
    elif variant == "cut_last_line":
        data = data[:-41]
    elif variant == "no_newline":
        data = data[:-1]
    path = tmp_path / f"{variant}.log"
    path.write_bytes(data)
    for block_bytes in (1 << 20, 4097):
        n, ref = assert_same_as_can_file_source(path, block_frames=50, block_bytes=block_bytes)
        assert ref.error is None and n >= len(_log_lines()) - 2
        assert ref.stats.malformed <= 1 and ref.truncated == (variant in ("cut_last_line", "no_newline"))


_CANDUMP_CHARS = st.text(alphabet=st.sampled_from(list("0123456789ABCDEFabcdef#()._-xXrRtTeEn \n\t\x0b\r")),
                         min_size=1, max_size=24).map(str.encode)
_EDITS = st.lists(st.tuples(st.sampled_from(("flip", "set", "insert", "delete", "cut")), st.floats(0, 1),
                            st.one_of(_CANDUMP_CHARS, st.binary(min_size=1, max_size=3))), min_size=1, max_size=6)


def _edit(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for kind, frac, val in edits:
        i = min(int(frac * len(b)), max(len(b) - 1, 0))
        if kind == "flip" and b:
            b[i] ^= 1 << (val[0] % 7)  # stays ASCII
        elif kind == "set" and b:
            b[i:i + len(val)] = val[: max(0, len(b) - i)]
        elif kind == "insert":
            b[i:i] = val
        elif kind == "delete" and b:
            del b[i:i + val[0] % 40 + 1]
        elif kind == "cut":
            del b[i:]
    return bytes(b)


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(edits=_EDITS, block_bytes=st.sampled_from([1 << 20, 300]))
def test_mutated_log_files_match_can_file_source(tmp_path_factory, edits, block_bytes):
    clean = ("\n".join(_log_lines()[:80]) + "\n").encode()
    path = tmp_path_factory.mktemp("fuzz") / "m.log"
    path.write_bytes(_edit(clean, edits))
    assert_same_as_can_file_source(path, block_bytes=block_bytes, block_frames=23)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_asc_and_blf_match_can_file_source(tmp_path, suffix):
    path = tmp_path / f"rec{suffix}"
    frames, _ = _corrupt(list(sim_frames(5.0)), 9)
    write_can_file(path, [(f, T0_NS + i * 2_500_000) for i, f in enumerate(frames)])
    n, _ = assert_same_as_can_file_source(path, block_frames=33)
    assert n == len(frames)


def test_the_writers_lines_are_frames_of_the_parser():
    """Every line CanFileWriter / candump -L writes (FD with flags, 64 bytes, R/T, error frames) is a frame."""
    lines = list(_log_lines()) + ["(1767225601.000001) can0 20000080#0000000000000000", "(0.5) vcan0 7FF#",
                                  "(1.25) can1 00000123##0" + "AA" * 64 + " T", "(12.000000) 3 1#01"]
    status = parse_log_block(("\n".join(lines) + "\n").encode()).status
    assert (status == LINE_FRAME).sum() == len(lines) - 1 and (status == LINE_ERROR).sum() == 1


def test_parse_log_block_reads_times_as_float_does():
    """The compiled digits form (``num / 10**k``, below 2**53) and every other form (``float()``) alike."""
    rng = random.Random(5)
    stamps = [f"{rng.randrange(10**rng.randint(1, 11))}.{rng.randrange(10**6):06d}" for _ in range(2000)]
    stamps += ["0.1", "0.3", "1767225601.999999", "9007199254.740991", "4503599627.3704995", "1.", ".5",
               "1767225601.123456789012", "-1.5", "+2", "1e3", "1_0.5", "inf", "-nan", "1e400", "0" * 30 + "1.5"]
    buf = "".join(f"({s}) can0 123#00\n" for s in stamps).encode()
    lines = parse_log_block(buf)
    exact = [s.replace(".", "").isdigit() and int(s.replace(".", "")) < 2**53 for s in stamps]
    assert (lines.status == LINE_FRAME).all() and 1000 < sum(exact) < len(stamps) - 16
    assert all(same(t, float(s)) for t, s in zip(lines.ts.tolist(), stamps))


def test_open_can_source_uses_the_bulk_source_for_log_files(tmp_path):
    path = tmp_path / "x.log"
    write_can_file(path, [(f, T0_NS) for f in encode_all(one_of_each())])
    with open_can_source(str(path)) as src:
        assert isinstance(src, BulkCanFileSource)
        assert len([s for it in src for s in it.samples]) == 6
        assert src.is_file and src.transport == "can" and src.exhausted


def _summary_without_paths(summary: dict) -> dict:
    out = dict(summary)
    for k in ("wall_clock", "outputs", "source"):
        out.pop(k)
    out.pop("block_path", None)  # which path took the items (the reference source has no blocks)
    return out


def test_run_station_gives_the_same_summary_with_either_source(tmp_path):
    from gse.station.config import StationConfig
    from gse.cli.run import run_station

    path = _odd_log(tmp_path, recordable=True)
    cfg = StationConfig()
    runs = {}
    for name, cls in (("ref", ReferenceFileSource), ("bulk", BulkCanFileSource)):
        res = run_station(cls(path, cfg.limits()), tmp_path / name, cfg, source_desc=name, write_report=False)
        runs[name] = _summary_without_paths(res.summary)
    assert runs["ref"] == runs["bulk"]
    link = runs["ref"]["link"]
    assert link["frames_in"] > 300 and link["crc_failures"] > 0 and link["malformed"] > 0

