"""Corrupted CAN streams are counted exactly as injected; intact frames still decode; nothing raises."""

from __future__ import annotations

import dataclasses
import math
import random

from can_helpers import as_wire, downlink, encode_all
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from decoders.can import NODE_MASK, CanDecoder, CanEncoder, load_database
from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate
from decoders.source import CanFrame

DB = load_database()
BASES = [m.frame_id for m in DB.messages]
EST_BASE = DB.get_message_by_name("GSE_ESTIMATE").frame_id


def feed_all(dec, frames):
    return [s for f in frames for s in dec.feed(f, 0)]


def test_injected_garbage_counted_exactly_and_intact_frames_decode():
    rng = random.Random(7)
    samples = downlink(200, system_id=4)
    clean = encode_all(samples)
    stream = []
    n_unknown = n_trunc = n_long = n_mux = 0
    for f in clean:
        r = rng.random()
        if r < 0.05:  # an unknown extended id, or a standard id
            stream.append(CanFrame(0x1234500 | rng.randrange(256), rng.randbytes(8), is_extended_id=True))
            stream.append(CanFrame(rng.randrange(0x800), f.data, is_extended_id=False, is_fd=True))
            n_unknown += 2
        elif r < 0.10:  # a truncated copy of the frame (a frame cut short)
            stream.append(dataclasses.replace(f, data=f.data[:rng.randrange(len(f.data))]))
            n_trunc += 1
        elif r < 0.13:  # too long
            stream.append(dataclasses.replace(f, data=f.data + b"\0"))
            n_long += 1
        elif r < 0.16:  # an estimate frame with a multiplexer value the DBC lacks
            data = bytearray(64)
            data[1] = rng.randrange(2, 256)
            stream.append(CanFrame(EST_BASE | 4, bytes(data), True, True))
            n_mux += 1
        stream.append(f)  # garbage goes between intact frames; every intact frame is still there
    dec = CanDecoder()
    out = feed_all(dec, stream) + dec.flush()
    st_ = dec.stats
    assert out == [as_wire(s) for s in samples]
    assert st_.unknown_ids == n_unknown and n_unknown > 0
    assert st_.malformed == n_trunc + n_long + n_mux and min(n_trunc, n_long, n_mux) > 0
    assert st_.frames_in == len(clean) and st_.lost_packets == 0 and not st_.rejected
    assert st_.bytes_in == st_.bytes_decoded + st_.bytes_skipped
    assert st_.bytes_decoded == sum(len(f.data) for f in clean)


def test_sequence_gaps_counted_per_stream():
    frames = encode_all(downlink(100, system_id=2))
    gyro_id = DB.get_message_by_name("GSE_GYRO").frame_id | 2
    gyro_idx = [i for i, f in enumerate(frames) if f.arbitration_id == gyro_id]
    drop = set(gyro_idx[10:13]) | {gyro_idx[50]}  # one gap of 3 and one of 1
    dec = CanDecoder()
    out = feed_all(dec, [f for i, f in enumerate(frames) if i not in drop])
    assert dec.stats.lost_packets == 4
    assert dec.stats.lost_by_stream == {f"can:0x{gyro_id:08X}": 4}
    assert dec.stats.counts["GyroSample"] == 96 and sum(isinstance(s, GyroSample) for s in out) == 96
    assert not dec.stats.rejected


def test_missing_estimate_part_is_incomplete_and_a_gap():
    frames = encode_all(downlink(50, system_id=2))
    est_id = EST_BASE | 2
    est_idx = [i for i, f in enumerate(frames) if f.arbitration_id == est_id]
    # drop part 1 of estimate 5, part 0 of estimate 20, both parts of estimate 30, and part 0 of the last
    drop = {est_idx[11], est_idx[40], est_idx[60], est_idx[61], est_idx[98]}
    kept = [f for i, f in enumerate(frames) if i not in drop]
    dec = CanDecoder()
    out = feed_all(dec, kept) + dec.flush()
    assert sum(isinstance(s, OnboardEstimate) for s in out) == 50 - 4
    assert dec.stats.rejected == {"incomplete": 3}  # orphan part 0 (5), part 1 (20), part 1 (last)
    assert dec.stats.lost_packets == 5 == dec.stats.lost_by_stream[f"can:0x{est_id:08X}"]


def test_pending_part_zero_at_end_of_stream_is_counted_by_flush():
    frames = encode_all(downlink(3))
    dec = CanDecoder()
    feed_all(dec, frames[:-1])  # the last frame is the second part of the last estimate
    assert dec.flush() == [] and dec.stats.rejected == {"incomplete": 1}


def test_duplicates_and_reboot_do_not_count_as_loss():
    frames = encode_all(downlink(20))
    dec = CanDecoder()
    feed_all(dec, frames[:30] + frames[25:30])  # a repeated burst: seq steps back
    assert dec.stats.lost_packets == 0
    assert dec.stats.rejected["time_backwards"] > 0  # the repeated samples are not passed on twice


def _valid_reasons(samples):
    dec = CanDecoder()
    out = feed_all(dec, encode_all(samples))
    return out, dec.stats


def test_validation_rejects_with_reason():
    good = GyroSample(1, 1000, 1, (0.1, 0.2, 0.3, 0.4), 0, 20.0)
    q_ok = (0.0, 0.0, 0.0, 1.0)
    cov = (1e-5, 0.0, 0.0, 1e-5, 0.0, 1e-5)
    samples = [
        good,
        dataclasses.replace(good, time_us=2000, rates=(math.nan, 0.0, 0.0, 0.0)),
        dataclasses.replace(good, time_us=3000, rates=(0.0, math.inf, 0.0, 0.0)),
        dataclasses.replace(good, time_us=4000, rates=(0.0, 0.0, math.radians(400.0), 0.0)),
        dataclasses.replace(good, time_us=500),  # backwards
        dataclasses.replace(good, time_us=5000),
        AcsAttitude(1, 1000, 900, q_ok, cov, 1),
        AcsAttitude(1, 2000, 1900, (0.0, 0.0, 0.1, 0.9), cov, 2),  # |q| = 0.906
        AcsAttitude(1, 3000, 2900, q_ok, (-1e-5, 0, 0, 1e-5, 0, 1e-5), 3),
    ]
    out, stats = _valid_reasons(samples)
    assert out == [as_wire(samples[0]), as_wire(samples[5]), as_wire(samples[6])]
    assert stats.rejected == {"non_finite": 2, "rate_beyond_full_scale": 1, "time_backwards": 1,
                              "quaternion_norm": 1, "covariance_negative": 1}
    assert stats.counts == {"GyroSample": 2, "AcsAttitude": 1}


# --- property: arbitrary frames never raise and are all counted -------------------------------------------------

_known = st.builds(lambda b, n: b | n, st.sampled_from(BASES), st.integers(0, NODE_MASK))
_frame = st.builds(
    CanFrame,
    arbitration_id=st.one_of(_known, st.integers(0, 0x1FFFFFFF)),
    data=st.one_of(st.binary(max_size=64), st.sampled_from([8, 32, 48, 64]).flatmap(
        lambda n: st.binary(min_size=n, max_size=n))),
    is_extended_id=st.booleans(), is_fd=st.booleans())


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_frame, max_size=40), st.data())
def test_arbitrary_frames_never_raise_and_are_counted(frames, data):
    # mix in real frames so the decode, reassembly and validation paths run on arbitrary neighbours
    real = encode_all(downlink(3, system_id=data.draw(st.integers(0, 255))))
    stream = frames + real
    data.draw(st.randoms()).shuffle(stream)
    dec = CanDecoder()
    out = []
    for f in stream:
        out += dec.feed(f, 0)
    out += dec.flush()
    s = dec.stats
    assert s.frames_in + s.unknown_ids + s.malformed == len(stream)
    assert s.bytes_in == s.bytes_decoded + s.bytes_skipped == sum(len(f.data) for f in stream)
    assert sum(s.counts.values()) == len(out)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 255), st.integers(0, 2**63), st.integers(0, 2**32 - 1),
       st.lists(st.floats(-5.0, 5.0, width=32), min_size=4, max_size=4), st.integers(0, 255),
       st.floats(-40, 85, width=32))
def test_gyro_round_trip_property(node, t, counter, rates, status, temp):
    s = GyroSample(node, t, counter, tuple(rates), status, temp)
    out = CanDecoder().feed(CanEncoder().encode(s)[0], 0)
    assert out == [s]


def test_frame_damaged_in_place_is_malformed_and_a_gap():
    frames = encode_all(downlink(10, system_id=6))
    i = 5  # the gyro frame of step 1 (step 0: gyro, estimate x2, ACS attitude, status)
    frames[i] = dataclasses.replace(frames[i], data=frames[i].data[:20])
    dec = CanDecoder()
    feed_all(dec, frames)
    assert (dec.stats.malformed, dec.stats.lost_packets, dec.stats.counts["GyroSample"]) == (1, 1, 9)
