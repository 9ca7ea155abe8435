"""CAN codec: encoder -> cantools and -> our decoder give back what went in (float32), node ids, standard ids."""

from __future__ import annotations

import pytest
from can_helpers import as_wire, downlink, encode_all, f32, one_of_each

from decoders.can import NODE_MASK, CanDecoder, CanEncoder, load_database
from decoders.samples import AcsStimulus, FilterReset, GyroSample, OnboardEstimate
from decoders.source import CanFrame

DB = load_database()


def test_dbc_is_can_fd_extended_float32():
    names = {m.name for m in DB.messages}
    assert names == {"GSE_GYRO", "GSE_ACS_ATTITUDE", "GSE_ESTIMATE", "GSE_STATUS", "GSE_ACS_STIMULUS",
                     "GSE_FILTER_RESET"}
    for m in DB.messages:
        assert m.is_fd and m.is_extended_frame and m.frame_id & NODE_MASK == 0
        assert m.length in (8, 12, 16, 20, 24, 32, 48, 64)  # valid CAN FD data lengths
        assert all(s.length == 32 for s in m.signals if s.is_float)
        assert m.get_signal_by_name("seq").start == 0
    est = DB.get_message_by_name("GSE_ESTIMATE")
    assert est.is_multiplexed()
    assert sum(s.name.startswith("cov_") for s in est.signals) == 21


def test_every_message_through_cantools_decode_message():
    samples = one_of_each(system_id=9)
    for s in samples:
        frames = CanEncoder().encode(s)
        assert len(frames) == (2 if isinstance(s, OnboardEstimate) else 1)
        for f in frames:
            assert f.is_fd and f.is_extended_id and f.arbitration_id & NODE_MASK == 9
            d = DB.decode_message(f.arbitration_id & ~NODE_MASK, f.data)
            if isinstance(s, GyroSample):
                assert d["time_us"] == s.time_us and d["counter"] == s.counter
                assert [d[f"rate_{i}"] for i in range(4)] == [f32(r) for r in s.rates]
                assert d["temperature_c"] == f32(s.temperature_c)
            if isinstance(s, OnboardEstimate):
                part = d["part"]
                idx = range(6) if part == 0 else range(6, 21)
                assert [d[f"cov_{i}"] for i in idx] == [f32(s.cov[i]) for i in idx]
                if part == 0:
                    assert (d["q1"], d["q4"], d["bias_z"]) == (f32(s.q[0]), f32(s.q[3]), f32(s.bias[2]))
            if isinstance(s, AcsStimulus):
                assert d["acs_time_us"] == s.acs_time_us and d["counter"] == s.counter
            if isinstance(s, FilterReset):
                assert d["what"] == s.what


def test_same_content_out_of_our_decoder():
    """The cross-transport contract: what comes out of CAN equals the input within float32."""
    samples = one_of_each() + downlink(30, system_id=3)
    dec = CanDecoder()
    out = [x for f in encode_all(samples) for x in dec.feed(f, 0)]
    # one_of_each and downlink are different streams, so the validator accepts both time lines
    assert out == [as_wire(s) for s in samples]
    assert dec.stats.frames_in == len(encode_all(samples))
    assert dec.stats.bad_frames == dec.stats.lost_packets == 0 and not dec.stats.rejected
    assert dec.stats.bytes_in == dec.stats.bytes_decoded > 0


def test_node_id_in_low_id_bits_keeps_payloads_apart():
    a, b = downlink(12, system_id=1), downlink(12, system_id=200)
    fa, fb = encode_all(a), encode_all(b)
    mixed = [f for pair in zip(fa, fb) for f in pair]
    dec = CanDecoder()
    out = [x for f in mixed for x in dec.feed(f, 0)]
    assert [s for s in out if s.system_id == 1] == [as_wire(s) for s in a]
    assert [s for s in out if s.system_id == 200] == [as_wire(s) for s in b]
    assert dec.stats.lost_packets == 0


def test_encoder_system_id_stamps_downlink_only():
    enc = CanEncoder(system_id=42)
    g, = enc.encode(GyroSample(1, 10, 1, (0.0,) * 4, 0, 20.0))
    r, = enc.encode(FilterReset(5, 1))
    assert g.arbitration_id & NODE_MASK == 42 and r.arbitration_id & NODE_MASK == 5


def test_encoder_counts_seq_per_id_and_wraps_counters():
    enc = CanEncoder()
    frames = [enc.encode(GyroSample(1, 10 + i, 2**32 + i, (0.0,) * 4, 0, 20.0))[0] for i in range(300)]
    assert [f.data[0] for f in frames] == [i % 256 for i in range(300)]
    assert DB.decode_message(frames[5].arbitration_id & ~NODE_MASK, frames[5].data)["counter"] == 5


@pytest.mark.parametrize("bad", [GyroSample(256, 1, 1, (0.0,) * 4, 0, 20.0),
                                 GyroSample(1, -1, 1, (0.0,) * 4, 0, 20.0),
                                 GyroSample(1, 1, 1, (0.0,) * 4, 300, 20.0), "not a sample"])
def test_encoder_rejects_what_the_wire_cannot_carry(bad):
    with pytest.raises(ValueError):
        CanEncoder().encode(bad)


def test_standard_id_with_same_number_is_unknown():
    f = encode_all(one_of_each())[0]
    dec = CanDecoder()
    assert dec.feed(CanFrame(f.arbitration_id & 0x7FF, f.data, is_extended_id=False, is_fd=True)) == []
    assert dec.stats.unknown_ids == 1


def test_fast_sample_constructor_builds_equal_objects():
    from decoders.samples import fast_constructor
    for s in one_of_each():
        make = fast_constructor(type(s))
        values = [getattr(s, f) for f in type(s).__dataclass_fields__]
        built = make(*values)
        assert type(built) is type(s) and built == s and hash(built) == hash(s)
        with pytest.raises(AttributeError):
            built.system_id = 1  # still frozen
