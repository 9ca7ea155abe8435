"""MAVLink decoder on bad input: injected garbage with predicted counts, arbitrary bytes, signing, validation."""

from __future__ import annotations

import dataclasses
import math
import random

from hypothesis import given, settings, strategies as st

from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.samples import DOWNLINK_TYPES, GyroSample

try:
    from .mavlink_helpers import SYS, assert_same, every_sample
except ImportError:
    from mavlink_helpers import SYS, assert_same, every_sample

MARKERS = (0xFD, 0xFE)


def _nudge(s, rng: random.Random):
    """A slightly different, still valid sample: floats scaled by 1 ± 1 % (quaternions renormalised)."""
    def f(name, v):
        if isinstance(v, float):
            return v * (1 + 2e-2 * (rng.random() - 0.5))
        if isinstance(v, tuple):
            w = tuple(x * (1 + 2e-2 * (rng.random() - 0.5)) for x in v)
            if name == "q":
                n = math.sqrt(sum(x * x for x in w))
                w = tuple(x / n for x in w)
            return w
        if name in ("time_us", "acs_time_us"):
            return v + rng.randint(0, 20_000)
        if name in ("counter", "gyro_count", "acs_accepted"):
            return v + rng.randint(0, 3)
        return v
    return dataclasses.replace(s, **{k: f(k, getattr(s, k)) for k in s.__dataclass_fields__})


def clean_stream(n: int):
    """``n`` downlink (sample, packet) pairs whose packets hold no 0xFD/0xFE byte after the marker, so that the
    decoder's counts are exactly predictable; a sample is nudged until its packet is clean."""
    rng = random.Random(n)
    enc = MavlinkEncoder(SYS, 1)
    out = []
    for i in range(n):
        s = [x for x in every_sample(i) if isinstance(x, DOWNLINK_TYPES)][i % 4]
        seq = enc.seq
        for _ in range(1000):
            p = enc.encode(s)
            if not any(b in MARKERS for b in p[1:]):
                break
            enc.seq = seq
            s = _nudge(s, rng)
        else:
            raise AssertionError("cannot make a clean packet")
        out.append((s, p))
    return out


def clean_garbage(rng: random.Random, n: int) -> bytes:
    return bytes(rng.choice([b for b in range(256) if b not in MARKERS]) for _ in range(n))


def feed_split(dec: MavlinkDecoder, data: bytes, rng: random.Random) -> list:
    out, i = [], 0
    while i < len(data):
        j = i + rng.randint(1, 90)
        out += dec.feed(data[i:j], 0)
        i = j
    return out + dec.flush()


def test_injected_damage_is_counted_exactly():
    rng = random.Random(1234)
    pairs = clean_stream(200)
    data = bytearray()
    want = []
    exp = dict(crc=0, unknown=0, skipped=0, lost=0, decoded=0)
    for k, (s, p) in enumerate(pairs):
        if rng.random() < 0.3:  # garbage between frames
            g = clean_garbage(rng, rng.randint(1, 40))
            data += g
            exp["skipped"] += len(g)
        action = rng.choice(["ok"] * 5 + ["flip", "insert", "truncate", "unknown_id"]) if 0 < k < len(pairs) - 1 else "ok"
        hl = 10
        if action == "ok":
            data += p
            want.append(s)
            exp["decoded"] += len(p)
            continue
        b = bytearray(p)
        if action == "flip":
            j = rng.randrange(hl, len(b) - 2)
            bit = next(m for m in (1, 2, 4, 8, 16, 32, 64, 128) if (b[j] ^ m) not in MARKERS)
            b[j] ^= bit
            exp["crc"] += 1
        elif action == "insert":
            j = rng.randrange(hl, len(b) - 2)
            b[j:j] = clean_garbage(rng, rng.randint(1, 5))
            exp["crc"] += 1
        elif action == "truncate":
            b = b[:rng.randrange(hl + 1, len(b) - 1)]
            exp["crc"] += 1
        else:
            b[9] = 0x07  # msgid high byte: 0x07xxxx is not in the dialect
            exp["unknown"] += 1
        data += b
        exp["skipped"] += len(b)
        exp["lost"] += 1
    dec = MavlinkDecoder()
    got = feed_split(dec, bytes(data), rng)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert_same(a, b)
    st_ = dec.stats
    assert st_.crc_failures == exp["crc"]
    assert st_.unknown_ids == exp["unknown"]
    assert st_.bytes_skipped == exp["skipped"]
    assert st_.bytes_decoded == exp["decoded"]
    assert st_.lost_packets == exp["lost"] == st_.lost_by_stream["%d/1" % SYS]
    assert st_.bytes_in == len(data) and st_.bytes_pending == 0
    assert exp["crc"] > 5 and exp["unknown"] > 2


def test_frame_cut_across_reads_and_pending_bytes():
    (s, p), = clean_stream(1)
    dec = MavlinkDecoder()
    for i in range(len(p) - 1):
        assert dec.feed(p[i:i + 1], 0) == []
        assert dec.stats.bytes_pending == i + 1
    assert len(dec.feed(p[-1:], 0)) == 1
    assert dec.stats.bytes_pending == 0 and dec.stats.bytes_decoded == len(p)


def test_false_marker_before_flush_does_not_hide_frames():
    """A lone 0xFD announcing a long frame, then real frames shorter than that: flush still decodes them."""
    pairs = clean_stream(3)
    data = b"\xfd\xff\x00" + b"".join(p for _, p in pairs)
    dec = MavlinkDecoder()
    got = dec.feed(data, 0) + dec.flush()
    assert len(got) == 3
    assert dec.stats.bytes_skipped == 3 and dec.stats.bytes_pending == 0


def test_sequence_gaps_per_stream():
    a, b = MavlinkEncoder(1, 1), MavlinkEncoder(2, 1)
    data = b""
    for i in range(10):
        pa = a.encode(every_sample(i, sysid=1)[0])
        pb = b.encode(every_sample(i, sysid=2)[0])
        data += (pa if i not in (3, 4) else b"") + (pb if i != 7 else b"")
    dec = MavlinkDecoder()
    dec.feed(data, 0)
    assert dec.stats.lost_packets == 3
    assert dict(dec.stats.lost_by_stream) == {"1/1": 2, "2/1": 1}


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=2000), st.lists(st.integers(1, 300), max_size=30))
def test_arbitrary_bytes_never_raise_and_are_accounted(data, cuts):
    dec = MavlinkDecoder()
    i = 0
    for c in cuts + [len(data)]:
        dec.feed(data[i:i + c], 0)
        i += c
        s = dec.stats
        assert s.bytes_in == s.bytes_decoded + s.bytes_skipped + s.bytes_pending == min(i, len(data))
    dec.feed(data[i:], 0)
    dec.flush()
    s = dec.stats
    assert s.bytes_pending == 0 and s.bytes_in == len(data) == s.bytes_decoded + s.bytes_skipped


_PAIRS = clean_stream(12)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=60), min_size=12, max_size=12), st.lists(st.integers(1, 200), max_size=20))
def test_intact_frames_survive_arbitrary_garbage(garbage, cuts):
    data = b"".join(g + p for g, (_, p) in zip(garbage, _PAIRS))
    dec = MavlinkDecoder()
    got, i = [], 0
    for c in cuts + [len(data)]:
        got += dec.feed(data[i:i + c], 0)
        i += c
    got += dec.flush()
    want = MavlinkDecoder().feed(b"".join(p for _, p in _PAIRS), 0)  # as the wire rounds them
    it = iter(got)
    assert all(any(g == w for g in it) for w in want)  # every intact frame, in order
    s = dec.stats
    assert s.bytes_in == s.bytes_decoded + s.bytes_skipped == len(data)


# --- signing -----------------------------------------------------------------------------------------------------

KEY = bytes(range(1, 33))


def test_signing_rejects_unsigned_bad_and_replayed():
    good = MavlinkEncoder(SYS, 1, signing_key=KEY)
    samples = [x for i in range(4) for x in every_sample(i)[:1]]
    p = [good.encode(s) for s in samples]
    unsigned = MavlinkEncoder(SYS, 1).encode(samples[1])
    wrong = MavlinkEncoder(SYS, 1, signing_key=bytes(32)).encode(samples[1])
    tampered = p[2][:-1] + bytes([p[2][-1] ^ 1])
    dec = MavlinkDecoder(signing_key=KEY.hex())
    got = []
    for pkt in (p[0], unsigned, wrong, p[1], p[1], tampered, p[2], p[0], p[3]):
        got += dec.feed(pkt, 0)
    assert len(got) == 4
    for a, b in zip(got, samples):
        assert_same(a, b)
    s = dec.stats
    assert dict(s.signing) == {"accepted": 4, "unsigned": 1, "bad_signature": 2, "replayed": 2}
    assert s.frames_in == 9
    assert s.bytes_skipped == len(unsigned) + len(wrong) + 2 * len(p[1]) + len(p[0]) - len(p[1]) + len(tampered)
    assert s.lost_packets == 0  # rejected frames do not advance the sequence


def test_new_signing_stream_far_behind_is_replayed_and_link_ids_are_separate(monkeypatch):
    import decoders.mavlink as m

    old = MavlinkEncoder(SYS, 1, signing_key=KEY, link_id=1).encode(every_sample(0)[0])  # link 1, "now"
    dec = MavlinkDecoder(signing_key=KEY)
    dec.feed(MavlinkEncoder(SYS, 1, signing_key=KEY, link_id=0).encode(every_sample(1)[0]), 0)
    dec.feed(old, 0)  # a new stream only a moment behind the newest: accepted
    assert dec.stats.signing["accepted"] == 2
    monkeypatch.setattr(m, "signing_timestamp", lambda now_s=None: 1)  # a clock far in the past
    dec.feed(MavlinkEncoder(SYS, 2, signing_key=KEY, link_id=5).encode(every_sample(2)[0]), 0)
    assert dec.stats.signing["replayed"] == 1


def test_without_key_signed_packets_decode():
    enc = MavlinkEncoder(SYS, 1, signing_key=KEY)
    s = every_sample(0)[2]
    got = MavlinkDecoder().feed(enc.encode(s), 0)
    assert len(got) == 1
    assert_same(got[0], s)


# --- validation --------------------------------------------------------------------------------------------------

def test_validation_rejections_are_counted_with_reason():
    enc = MavlinkEncoder(SYS, 1)
    g, a, e = every_sample(5)[:3]
    bad = [
        dataclasses.replace(g, time_us=g.time_us + 10, rates=(math.nan, 0.0, 0.0, 0.0)),
        dataclasses.replace(g, time_us=g.time_us + 20, rates=(0.0, 10.0, 0.0, 0.0)),  # > 300 deg/s
        dataclasses.replace(a, q=(0.0, 0.0, 0.0, 1.1)),
        dataclasses.replace(e, cov=(-1.0,) + e.cov[1:]),
        dataclasses.replace(e, time_us=e.time_us + 1, bias=(math.inf, 0.0, 0.0)),
    ]
    dec = MavlinkDecoder()
    ok = dec.feed(b"".join(enc.encode(s) for s in (g, a, e)), 0)
    assert len(ok) == 3
    back = dataclasses.replace(g, time_us=g.time_us - 1)
    assert dec.feed(b"".join(enc.encode(s) for s in bad + [back]), 0) == []
    assert dict(dec.stats.rejected) == {"non_finite": 2, "rate_beyond_full_scale": 1, "quaternion_norm": 1,
                                        "covariance_negative": 1, "time_backwards": 1}
    assert dec.stats.counts["GyroSample"] == 1
    assert dec.stats.bytes_decoded == dec.stats.bytes_in  # the frames were fine, only the values were not
    assert isinstance(ok[0], GyroSample)


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**64 - 1), st.tuples(_f32, _f32, _f32, _f32), st.tuples(*[_f32] * 21), _f32,
       st.integers(0, 255), st.integers(0, 2**32 - 1))
def test_any_field_values_decode_or_are_rejected_never_raise(t, q, cov, temp, bits, counter):
    from decoders.samples import OnboardEstimate

    enc = MavlinkEncoder(SYS, 1)
    samples = [GyroSample(SYS, t, counter, q, bits, temp), OnboardEstimate(SYS, t, q, cov[:3], cov, bits, bits)]
    dec = MavlinkDecoder()
    got = dec.feed(b"".join(enc.encode(s) for s in samples), 0)
    s = dec.stats
    assert len(got) + sum(s.rejected.values()) == 2
    assert s.bytes_decoded == s.bytes_in


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=40), st.integers(0, 11)), max_size=25),
       st.lists(st.integers(1, 120), max_size=25))
def test_decoding_does_not_depend_on_how_the_stream_is_split(parts, cuts):
    """What a recorder stored as raw units re-decodes to the same samples and the same counters."""
    data = b"".join(p if isinstance(p, bytes) else _PAIRS[p][1] for p in parts)
    whole = MavlinkDecoder()
    want = whole.feed(data, 0) + whole.flush()
    split, got, i = MavlinkDecoder(), [], 0
    for c in cuts + [len(data)]:
        got += split.feed(data[i:i + c], 0)
        i += c
    got += split.flush()
    assert got == want
    assert split.stats.as_dict() == whole.stats.as_dict()
