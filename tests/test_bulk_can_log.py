"""Our candump ``.log`` parser (``decoders.bulk_can.parse_log_block``, the package's one candump reader) against
python-can's ``CanutilsLogReader``, the oracle: on adversarial lines every line gets python-can's verdict (skipped,
rejected, a frame, an error frame, a remote frame) and every field of python-can's message (time stamp bits,
arbitration id, extended, FD, BRS, ESI, data, channel); on adversarial files (odd spacing, both hex cases, FD,
remote frames with and without DLC, error frames, comments, blank lines, CRLF, lone CR, non-ASCII bytes in comments
and frames, bytes that are not UTF-8, a cut last line, huge time stamps; blocks cut anywhere) ``BulkCanFileSource``
gives ``ReferenceFileSource``'s items and counters after every read (python-can on each line). Random inputs come
from fixed seeds."""

from __future__ import annotations

import math
import random
import struct
import tempfile
from pathlib import Path

import can
import pytest
from can_helpers import assert_same_as_can_file_source, downlink, encode_all, python_can_line, python_can_lines

from decoders.bulk_can import (LINE_BAD, LINE_ERROR, LINE_FRAME, LINE_REMOTE, LINE_SKIP, BulkCanFileSource,
                               parse_log_block)
from decoders.can_sources import write_can_file

#: Lines python-can reads in every way it can (and rejects in many): spacing, hex case and forms of int(ID, 16),
#: float() forms of the time stamp, FD flags, remote frames, error-frame ids, data pair forms, channel digits,
#: non-ASCII characters (white space, decimal and other digits, letters), bytes that are not UTF-8.
ADVERSARIAL_LINES = [
    b"", b"   ", b"\t", b"\x0b\x0c\x1c\x1d\x1e\x1f", b"# a comment", b"#", "# µ comment".encode(), b"# \xff comment",
    b"(1767225601.500000) can0 00A52001##1" + b"AB" * 48, b"(1767225601.5) vcan0 00a52001##3" + b"ab" * 48 + b" R",
    b"\t(1767225601.5) can0 123#00 R", b"(1767225601.5)  can0\t\t123#0011", b"(1767225601.5) can0 123#R",
    b"(1767225601.5) can0 123#R5 T", b"(1767225601.5) can0 123#r8", b"(1.5) can0 123##1R", b"(1.5) can0 123##2r3 t",
    b"(1767225601.5) can0 20000080#0000000000000000", b"(1767225601.5) can0 20000080#", b"(1.5) can0 20000080#R",
    b"(1.5) can0 20000080#Rx", b"(1.5) can0 20000080##1FF", b"(1.5) can0 -20000080#", b"(1.5) can0 E0000080#",
    b"(1.5) can0 120000080#", b"(1.5) can0 2000008#", b"(1.5) can0 00000080#", b"(1.5) can0 -1#",
    b"(1767225601.5) can0 9FFFFFFF#00 R", b"(1e12) can0 123#00", b"(nan) can0 123#00", b"(-inf) can0 1#",
    b"(1767225601.5) can0 123#ABC", b"(1767225601.5) can0 0x123#00", b"(1.0) can0 0X_1f#00", b"(1.0) can0 0x__1F#00",
    b"(1.0) can0 0x#00", b"(1.0) can0 -0x20000080#", b"(1.0) can0 +7ff#+a-0", b"(1.0) can0 7ff#-1",
    b"(1.0) can0 7ff#0x", b"(1.0) can0 7ff#_1", b"(1.0) can0 7ff#1_", b"(1.0) can0 1_2_3#", b"(1.0) can0 1__2#", b"(1.0) can0 _12#",
    b"(1.0) can0 12_#", b"(1.0) can0 123456789ABCDEF0123#11", b"(1.0) can0 #11", b"(1.0) can0 123",
    b"(1.0) can0 123#00 X", b"(1.0) can0 123##X00", b"(1.0) can0 12G#00", b"(1.0) can0 123#R5x", b"(x) can0 123#00",
    b"(1.0) can0 123##", b"(1.0) can0 123###", b"(1.0) can0 123##9r", b"(1.0) can0 123##3R1_0", b"(1.0) can0 123#R-5",
    b"(1.0) can0 123#R+5", b"(1.0) can0 123#r" + b"9" * 4300, b"(1.0) can0 123#r" + b"9" * 4301,
    b"(1.0) " + b"1" * 4300 + b" 123#00", b"(1.0) " + b"1" * 4301 + b" 123#00", b"(1767225601.5) 0 123#00",
    b"(1767225601.5) can0 12345678#00 t", b"(1767225601.5) can0 123##300", b"(1767225601.5) can0 123##0 T",
    b"(1.0) can0 123#00 r", b"(1.0) can0 123#00 rx", b"(1.0) can0 123#00 R R", b"(1.0) can0 123#00\tR",
    b"(1.0) can0 R", b"(1.0) can0 123#00 T ", b" (1.0) can0 123#00 t\x1c", b"(1.0) can0 1#00 \x0b",
    b"(1767225601.5) can0\x1f123#00 R", b"(1767225601.5) c\x00n 123#00 R", b"(1.5) can0 1#" + b"ab" * 300,
    b"(1.5) can0 20000080#" + b"ab" * 300, b"(1.5) can0 1##5" + b"00" * 70 + b"1",
    # time stamps: every float() form, the digits form at the edges of its exactness, huge values
    b"(1_767_225_601.5) can0 123#00 R", b"(17672256015e-1) can0 00a52001##1" + b"ff" * 64 + b" r",
    b"(001767225601.5) can0 7FF#", b"(1767225601.) can0 1#01 R", b"[1767225601.5] can0 123#00", b"x1.5y can0 1#",
    b"(+1.5) can0 1#", b"(-1.5) can0 1#", b"(-50000000000.123) can0 1#", b"(9300000000.5) c 1#",
    b"(99999999999.999) c 1#", b"(1e400) can0 1#", b"(99999999999999999999.5) can0 1#", b"(.5) can0 1#",
    b"(.) can0 1#", b"(5.) can0 1#", b"() can0 1#", b"(1) can0 1#", b"(0x1p3) can0 1#", b"(infinity) can0 1#",
    b"(iNf) c 1#", b"(1.5e+3_0) c 1#", b"(1.5_) c 1#", b"(1.000000000000000000001) c 1#",
    b"(9007199254.740992) c 1#", b"(9007199254.740991) c 1#", b"(0.000000000000000000001) c 1#",
    b"(123456789012345678.9) c 1#",
    # non-ASCII characters (valid UTF-8) and bytes that are not UTF-8
    "(1.5) caµ0 123#00".encode(), "(١.٥) can0 123#00".encode(), "(1.5) ١ 123#00".encode(),
    "(1.5) ² 123#00".encode(), "(1.5) 1² 123#00".encode(), "(1.5)\u2003can0 123#00".encode(),
    "(1.5) can0 123#00\u2003R".encode(), "(1.5) can0 123#00 R\u2003".encode(), "\u2003\u3000\x85".encode(),
    "(1.5) can0 ١٢٣#١٢".encode(), "(1.5) can0 123##١00".encode(), "(1.5) can0 123#R١".encode(),
    "é1.5é can0 1#".encode(), "\ufeff(1.5) can0 1#".encode(), "(1.5) can0 1#00 İ".encode(),
    "(1.5) can0 1#00 \x85".encode(), "(1.5) can0 1#00\x85R".encode(), "(1.5) can0 1#\uff11\uff12".encode(),
    "(𝟙.5) can0 1#𝟙𝟚".encode(), "(1.5) can0 1#①".encode(), b"(1.5) can0 1#\xff", b"\xff", b"\xc3",
    b"(1.5) can0 1#00 R\xed\xa0\x80", b"(1.5) c\xc0\x80 1#00",
]

#: Pieces the random mutations insert or overwrite with (ASCII, non-ASCII UTF-8, and bytes that are not UTF-8).
_PIECES = [bytes([c]) for c in b"0123456789ABCDEFabcdef#()._-+xXrRtTeEnNiIaAfy \t\x0b\x0c\x1c\x1f\x00"] + [
    c.encode() for c in "µé١३１𝟙²①\u2003\u3000\xa0\x85\u2028\ufeffİ"] + [b"\xff", b"\xc3", b"\xed\xa0\x80"]
_BASES = [b"(1767225601.500000) can0 00A52001##1" + b"AB" * 48, b"(1.5) vcan0 123#0011 R", b"(0.0) 3 7FF#R",
          b"(2.0) can0 20000080#0000000000000000", b"(1767225601.000001) can1 00A52301##0" + b"0f" * 32 + b" T"]


def mutated_lines(seed: int, n: int) -> list[bytes]:
    """``n`` candump lines, each a real line with one to three random edits (seeded; no line ends)."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        s = bytearray(rng.choice(_BASES))
        for _ in range(rng.randrange(1, 4)):
            op, i, piece = rng.randrange(4), rng.randrange(len(s) + 1), rng.choice(_PIECES)
            if op == 0:
                s[i:i] = piece
            elif op == 1:
                s[i:i + 1] = piece
            elif op == 2:
                del s[i:i + rng.randrange(1, 4)]
            else:
                s[i:i + len(piece)] = piece
        out.append(bytes(s).replace(b"\n", b"").replace(b"\r", b""))
    return out


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def assert_lines_as_python_can_reads_them(lines: list[bytes]) -> dict:
    """``parse_log_block`` on ``lines`` (joined by ``\\n``) against ``python_can_line`` of each line, field for
    field; returns how many lines got each verdict."""
    got = parse_log_block(b"\n".join(lines) + b"\n")
    assert len(got.status) == len(lines)
    kinds: dict = {}
    for i, raw in enumerate(lines):
        msg = python_can_line(raw)
        st = int(got.status[i])
        want = LINE_SKIP if msg is None else LINE_BAD if isinstance(msg, Exception) else LINE_ERROR \
            if msg.is_error_frame else LINE_REMOTE if msg.is_remote_frame else LINE_FRAME
        assert st == want, (raw, st, msg)
        kinds[st] = kinds.get(st, 0) + 1
        if st in (LINE_SKIP, LINE_BAD):
            continue
        data = got.blob[got.doff[i]:got.doff[i] + got.dlen[i]]
        assert (_bits(float(got.ts[i])), int(got.can_id[i]), bool(got.ext[i]), bool(got.fd[i]), bool(got.brs[i]),
                bool(got.esi[i]), data) == (_bits(msg.timestamp), msg.arbitration_id, msg.is_extended_id, msg.is_fd,
                                             msg.bitrate_switch, msg.error_state_indicator, bytes(msg.data)), raw
        width = got.data.shape[1]
        assert bytes(got.data[i]) == data[:width].ljust(width, b"\0"), raw
        if st != LINE_ERROR and raw.isascii():  # the channel field (not carried by our frames)
            chan = got.text[got.chan[i, 0]:got.chan[i, 1]].decode()
            assert (int(chan) if chan.isdigit() else chan) == msg.channel, raw
    return kinds


def test_adversarial_lines_are_read_as_python_can_reads_them():
    kinds = assert_lines_as_python_can_reads_them(ADVERSARIAL_LINES)
    assert all(kinds.get(k, 0) >= 5 for k in (LINE_SKIP, LINE_FRAME, LINE_ERROR, LINE_REMOTE, LINE_BAD)), kinds


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_mutated_lines_are_read_as_python_can_reads_them(seed):
    kinds = assert_lines_as_python_can_reads_them(mutated_lines(seed, 6000))
    assert min(kinds.get(k, 0) for k in (LINE_FRAME, LINE_ERROR, LINE_REMOTE, LINE_BAD)) >= 50, kinds


def test_python_can_compares_line_end_and_remote_checks_in_ascii_only():
    """Our parser checks ``" r"`` / ``" t"`` at a line's end and ``R`` for a remote frame on ASCII bytes: no other
    character lowercases to a space, ``r``, ``t`` or ``#`` (python-can's ``lower()`` comparisons)."""
    assert [c for c in range(128, 0x110000) if chr(c).lower() in (" ", "r", "t", "#")] == []


def _sim_lines() -> list[bytes]:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "sim.log"
        frames = encode_all(downlink(300, system_id=3))
        write_can_file(p, [(f, 1_767_225_600_000_000_000 + i * 3_125_000) for i, f in enumerate(frames)])
        return p.read_bytes().splitlines()


def adversarial_file(seed: int, ends=(b"\n", b"\r\n", b"\r")) -> bytes:
    """Real frame lines (both hex cases) with adversarial and mutated lines among them, each line ended by one of
    ``ends`` at random (seeded)."""
    rng = random.Random(seed)
    odd = [x for x in ADVERSARIAL_LINES if len(x) < 1000] + mutated_lines(seed, 300)
    out = []
    for k, line in enumerate(_sim_lines()):
        out.append(line.lower() if k % 5 == 2 else line)
        if rng.random() < 0.4:
            out.append(rng.choice(odd))
    return b"".join(line + rng.choice(ends) for line in out)


@pytest.mark.parametrize("seed", [11, 12])
@pytest.mark.parametrize("block_bytes", [1 << 20, 997, 64])
def test_adversarial_files_match_can_file_source(tmp_path, seed, block_bytes):
    path = tmp_path / "adv.log"
    path.write_bytes(adversarial_file(seed))
    n, ref = assert_same_as_can_file_source(path, block_bytes=block_bytes, block_frames=37)
    st = ref.stats
    assert n > 1000 and st.malformed > 200 and st.crc_failures > 10 and st.unknown_ids > 50 and ref.error is None


@pytest.mark.parametrize("cut", [1, 7, 40, 200])
def test_a_cut_last_line_matches_can_file_source(tmp_path, cut):
    data = adversarial_file(13, ends=(b"\n", b"\r\n"))
    path = tmp_path / "cut.log"
    path.write_bytes(data[:-cut])
    assert_same_as_can_file_source(path, block_bytes=1000)
    assert BulkCanFileSource(path).read() is not None


def test_huge_time_stamps_give_python_cans_receive_times(tmp_path):
    """Time stamps near the edges: beyond int64 ns (Python's int(round())), negative, beyond 1e11 s (malformed)."""
    stamps = ["9223372036.854775807", "9300000000.5", "99999999999.999", "-9300000000.25", "-50000000000.123",
              "100000000000.0", "1e11", "-1e11", "1e400", "nan", "1767225601.000001", "0.0", "-0.0"]
    path = tmp_path / "t.log"
    path.write_text("".join(f"({s}) can0 00A52001##1{'00' * 48}\n" for s in stamps), encoding="ascii")
    n, ref = assert_same_as_can_file_source(path)
    assert n == 8 and ref.stats.malformed == 5
    items = list(BulkCanFileSource(path))
    assert [i.rx_time_ns for i in items][:4] == [int(round(float(s) * 1e9)) for s in stamps[:4]]


def test_the_per_line_oracle_is_python_cans_file_reader_where_that_reads_the_whole_file(tmp_path):
    """The oracle's line split (universal newlines) is python-can's own: on files python-can reads to the end
    (every line UTF-8 and accepted), its reader of the whole file gives the per-line oracle's messages, and
    ``BulkCanFileSource`` the same frames."""
    lines = [x for x in ADVERSARIAL_LINES + mutated_lines(5, 2000) if not isinstance(python_can_line(x), Exception)]
    rng = random.Random(6)
    path = tmp_path / "ok.log"
    path.write_bytes(b"".join(x + rng.choice((b"\n", b"\r\n", b"\r")) for x in lines))
    whole = list(can.CanutilsLogReader(str(path)))
    per_line = [m for m in python_can_lines(path) if m is not None]
    assert len(whole) == len(per_line) > 500
    for a, b in zip(whole, per_line):
        assert a.equals(b, timestamp_delta=None) and (math.isnan(a.timestamp) or a.timestamp == b.timestamp)
        assert a.channel == b.channel
    assert_same_as_can_file_source(path, block_bytes=501)
