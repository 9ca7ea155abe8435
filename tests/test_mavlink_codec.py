"""MAVLink codec: generated code matches the XML, docs match the XML, round trips through pymavlink and ours."""

from __future__ import annotations

import os

import pytest

from decoders import generate, mavlink_dialect as dialect, protocol_doc
from decoders.mavlink import MESSAGE_OF, MavlinkDecoder, MavlinkEncoder, load_signing_key, signing_timestamp, x25crc

try:
    from .mavlink_helpers import SYS, assert_same, every_sample
except ImportError:
    from mavlink_helpers import SYS, assert_same, every_sample


def test_generated_module_matches_xml():
    assert generate.generate_text() == generate.MODULE.read_text(encoding="utf-8"), \
        "decoders/mavlink_dialect.py is stale: run python -m decoders.generate"


def test_protocol_doc_matches_xml():
    assert protocol_doc.protocol_markdown() == protocol_doc.DOC.read_text(encoding="utf-8"), \
        "docs/protocol.md is stale: run python -m decoders.protocol_doc"


def test_doc_lists_every_field_of_the_dialect():
    text = protocol_doc.DOC.read_text(encoding="utf-8")
    for mid in MESSAGE_OF.values():
        cls = dialect.mavlink_map[getattr(dialect, "MAVLINK_MSG_ID_" + mid)]
        assert "### %s (%d)" % (mid, cls.id) in text
        for name in cls.fieldnames:
            assert "| %s |" % name in text


def test_ids_are_24_bit_and_outside_public_range():
    for name in MESSAGE_OF.values():
        mid = getattr(dialect, "MAVLINK_MSG_ID_" + name)
        assert 81000 <= mid <= 81009


def test_crc_matches_pymavlink():
    for n in (0, 1, 7, 100, 300):
        data = os.urandom(n)
        assert x25crc(data) == dialect.x25crc(data).crc


@pytest.mark.parametrize("signed", [False, True])
def test_round_trip_every_message_through_pymavlink_and_ours(signed):
    key = bytes(range(32)) if signed else None
    enc = MavlinkEncoder(SYS, 1, signing_key=key, link_id=3)
    samples = every_sample(1) + every_sample(2)
    packets = [enc.encode(s) for s in samples]
    # pymavlink's own parser
    mav = dialect.MAVLink(None)
    if key:
        mav.signing.secret_key = key
    msgs = []
    for p in packets:
        msgs += mav.parse_buffer(p) or []
    assert [m.get_type() for m in msgs] == [MESSAGE_OF[type(s)] for s in samples]
    assert [m.get_seq() for m in msgs] == list(range(len(samples)))
    assert all(m.get_srcSystem() == SYS for m in msgs)
    assert all(bool(m._signed) == signed for m in msgs)
    g = msgs[0]
    assert g.time_usec == samples[0].time_us and g.counter == samples[0].counter
    # ours
    dec = MavlinkDecoder(signing_key=key)
    got = dec.feed(b"".join(packets))
    assert len(got) == len(samples)
    for a, b in zip(got, samples):
        assert_same(a, b)
    st = dec.stats
    assert st.bytes_decoded == st.bytes_in and st.lost_packets == 0 and st.frames_in == len(samples)
    assert dict(st.signing) == ({"accepted": len(samples)} if signed else {})


def test_pymavlink_encoded_packets_decode():
    mav = dialect.MAVLink(None, SYS, 1)
    s = every_sample(3)[0]
    pkt = mav.gse_gyro_raw_encode(s.time_us, s.counter, s.rates, s.status, s.temperature_c).pack(mav)
    hb = mav.heartbeat_encode(18, 8, 0, 0, 0).pack(mav)
    dec = MavlinkDecoder()
    got = dec.feed(hb + pkt)
    assert len(got) == 1
    assert_same(got[0], s)
    assert dec.stats.frames_in == 2


def test_truncated_zero_payload_is_extended():
    """MAVLink 2 drops trailing zeros: a FilterReset with what=0 travels with a 1-byte payload."""
    from decoders.samples import FilterReset

    enc = MavlinkEncoder(255, 190)
    pkt = enc.encode(FilterReset(SYS, 0))
    assert pkt[1] == 1
    assert MavlinkDecoder().feed(pkt) == [FilterReset(SYS, 0)]


def test_signing_timestamps_increase_and_are_2015_based():
    enc = MavlinkEncoder(SYS, 1, signing_key="ab" * 32)
    a, b = enc.encode(every_sample(1)[0]), enc.encode(every_sample(2)[0])
    ta, tb = (int.from_bytes(p[-12:-6], "little") for p in (a, b))
    assert tb > ta
    assert abs(ta - signing_timestamp()) < 100_000 * 5  # within 5 s of now


def test_downlink_sample_of_another_system_is_refused():
    with pytest.raises(ValueError):
        MavlinkEncoder(1, 1).encode(every_sample(0, sysid=2)[0])


def test_load_signing_key(tmp_path):
    key = bytes(range(32))
    assert load_signing_key(key.hex()) == key
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    assert load_signing_key(raw) == key
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(key.hex() + "\n")
    assert load_signing_key(str(hexfile)) == key
    for bad in ("1234", "zz" * 32, b"short"):
        with pytest.raises(ValueError) as e:
            load_signing_key(bad)
        assert "zz" not in str(e.value)
    assert key.hex() not in repr(MavlinkDecoder(signing_key=key))
    assert key.hex() not in repr(MavlinkEncoder(1, 1, signing_key=key))
