"""Message JSON for a whole block of samples at once: the bytes ``gse.recording.recorder.Recorder`` writes per message,
rendered from templates in one compiled pass per block.

A ``Template`` is literal byte pieces with numeric slots between them (``pieces[0] slot0 pieces[1] ... pieces[-1]``).
Integer slots are printed as ``%d`` by the compiled kernel (negatives and the int64 extremes included). Float slots
are formatted by orjson — the recorder's own encoder — in one ``orjson.dumps`` call over the whole block's floats
(``[a,b,c,...]``, OPT_SERIALIZE_NUMPY), and the kernel copies each number's text into its place: orjson formats a
numpy float64 array element exactly as it formats a Python float (shortest round-trip form; NaN and ±inf as
``null``), checked on 1.1 million random bit patterns, subnormals, float32 values widened to double, integers stored
as floats and the usual edge values (tests/test_block_record.py checks a sample of them on every run). Because the
floats go through the very encoder the per-message path uses, the bytes stay the recorder's even if a future orjson
changes its number format. Floats are taken as float64: a float32 array is widened first (a float32 element would
otherwise be printed in float32's own shortest form, which is not what the recorder writes for the Python float).

``render_raw`` renders ``/raw/mavlink`` messages (``{"rx_time_ns":%d,"data":"<base64>"}``) and ``assemble`` puts
the messages of several rendered parts together in output order, ready for ``Recorder.write_block``.

The module constants (``GYRO``, ``ACS``, ``ESTIMATE``, ``STATUS``, ``POSE``, ``REFERENCE``, ``METRICS``) are the
recorder's messages; each one's slot order (the columns of ``ints`` and ``floats``) is given in its comment.
They match the recorder when the values are what the station produces: ints in the integer fields, floats in the
float fields (a Python int in a float field — ``0`` rather than ``0.0`` — is written ``0`` by the recorder and
``0.0`` by the template), ``None`` passed as NaN.

Speed (tests/test_block_record.py::test_speed_note prints it; measured on this 2-core 2.0 GHz Xeon VM shared with
another engineer's jobs, about 3x slower than a desktop core — Python's ``sum`` over a list takes 20 ns per element
here — and noisy, hence the ranges over runs): ``ESTIMATE`` (28 floats + 4 ints) in blocks of 5000 messages takes
1.8-3.0 µs per message, 55-95 ns per number, of which orjson's array dump is 41-67 ns per float. That part is the
float formatting itself and the floor of this method; the compiled splice moves pieces and numbers 8 bytes at a
time (about 15 ns per float) and prints ints two digits at a time (20-45 ns per int). ``orjson.dumps`` of one
``OnboardEstimate`` takes 3-6 µs, so rendering alone is only about 1.7-2x faster per message than the encoder call
of the per-message path; what a block saves is mostly the Python around it. End to end, 20k ``OnboardEstimate`` +
pose at 100 Hz: ``Recorder.sample`` 19-32 µs per sample, render + ``assemble`` + ``write_block`` 16-20 µs, of which
about 8 µs is zstd compressing the chunks (the same in both). In one call of 100k messages rendering is 1.5-2x
slower per message than in blocks of 5000 (some 120 MB of fresh memory in this VM). ``render_raw``: 0.5-0.75 µs per
150-byte packet.
"""

from __future__ import annotations

import re

import numpy as np
import orjson
from numba import njit

from gse.recording.chunk_builder import load8 as _load8, store8 as _store8

__all__ = ["Template", "render_raw", "assemble", "literal_part", "block_plan",
           "GYRO", "ACS", "ESTIMATE", "STATUS", "POSE", "REFERENCE", "METRICS"]

_OPTS = orjson.OPT_SERIALIZE_NUMPY
_EMPTY_U8 = np.zeros(0, dtype=np.uint8)
_INT64_MIN = np.int64(-9223372036854775807 - 1)
_MIN_TEXT = np.frombuffer(b"-9223372036854775808", dtype=np.uint8).copy()
# two decimal digits per entry: "00", "01", ..., "99"
_DIGITS2 = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), dtype=np.uint8).copy()
_B64 = np.frombuffer(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/", dtype=np.uint8).copy()


# -- integers -----------------------------------------------------------------------------------------------------

_U1, _U2, _U10, _U100, _U1000, _U10000 = (np.uint64(k) for k in (1, 2, 10, 100, 1000, 10000))


@njit(cache=True, inline="always")
def _udigits(u):
    """Number of decimal digits of ``u`` (uint64)."""
    n = 1
    while u >= _U10000:
        u //= _U10000
        n += 4
    if u >= _U1000:
        return n + 3
    if u >= _U100:
        return n + 2
    if u >= _U10:
        return n + 1
    return n


@njit(cache=True, inline="always")
def _int_len(v):
    """Characters of ``v`` (int64) printed as ``%d``."""
    if v >= 0:
        return _udigits(np.uint64(v))
    if v == _INT64_MIN:
        return 20
    return 1 + _udigits(np.uint64(-v))


@njit(cache=True, inline="always")
def _put_int(out, p, v):
    """Write ``v`` (int64) as ``%d`` at ``out[p:]``; returns the position after it. (The digit tables are module
    constants, not arguments: an inlined helper given them as arguments cost four reference-count calls a number.)"""
    if v < 0:
        if v == _INT64_MIN:
            for k in range(20):
                out[p + k] = _MIN_TEXT[k]
            return p + 20
        out[p] = 45  # '-'
        p += 1
        v = -v
    u = np.uint64(v)
    e = p + _udigits(u)
    q = e
    while u >= _U100:  # two digits at a time, from the right
        r = _U2 * (u % _U100)
        u //= _U100
        q -= 2
        out[q] = _DIGITS2[r]
        out[q + 1] = _DIGITS2[r + _U1]
    if u >= _U10:
        r = _U2 * u
        out[q - 2] = _DIGITS2[r]
        out[q - 1] = _DIGITS2[r + _U1]
    else:
        out[q - 1] = _DIGITS2[_U2 * u + _U1]
    return e


# -- templates ----------------------------------------------------------------------------------------------------

_PAD8 = np.zeros(8, dtype=np.uint8)
_COMMAS = np.uint64(0x2C2C2C2C2C2C2C2C)
_BRACKETS = np.uint64(0x5D5D5D5D5D5D5D5D)
_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_BYTE_INDEX = np.uint64(0x0001020304050607)
_U7 = np.uint64(7)
_U56 = np.uint64(56)


@njit(cache=True, inline="always")
def _ends(w):
    """0x80 in each byte of ``w`` that is ',' or ']', 0 elsewhere (exact: no borrow between bytes)."""
    x = w ^ _COMMAS
    y = w ^ _BRACKETS
    return ~(((x & _LOW7) + _LOW7) | x | _LOW7) | ~(((y & _LOW7) + _LOW7) | y | _LOW7)


@njit(cache=True, inline="always")
def _first(m):
    """Index of the lowest flagged byte of ``m`` (≠ 0, flags 0x80)."""
    low = m & (~m + _U1)
    return np.int64(((low >> _U7) * _BYTE_INDEX) >> _U56)


@njit(cache=True)
def _render(pieces, pstarts, kinds, ints, ftext, n, nf):
    """The ``n`` messages of a template (``pieces`` concatenated and padded with 8 bytes, piece k =
    ``pieces[pstarts[k]:pstarts[k+1]]``; ``kinds`` per slot 0 = int, 1 = float) from ``ints`` (n, number of int
    slots) and ``ftext``, orjson's text of the (n × nf) floats row-major; returns (data, offsets).

    Pieces and numbers are moved 8 bytes at a time (a number is at most 24 characters, its end found in the
    words themselves), writing up to 31 bytes past the end of what it moves, which the next piece or number then
    overwrites (the buffer has that much slack at its end)."""
    ns = kinds.shape[0]
    ni = ints.shape[1]
    plen = pstarts[ns + 1]
    total = n * plen
    if n * nf > 0:
        total += ftext.shape[0] - 2 - (n * nf - 1)  # the numbers' text: the array's text less "[", "]" and commas
    for i in range(n):
        for k in range(ni):
            total += _int_len(ints[i, k])
    buf = np.empty(total + 32, dtype=np.uint8)
    offsets = np.empty(n + 1, dtype=np.int64)
    nt = ftext.shape[0]
    p = 0
    fp = 1  # next number in ftext (after "[" or ",")
    for i in range(n):
        offsets[i] = p
        ii = 0
        for s in range(ns + 1):
            a = pstarts[s]
            ln = pstarts[s + 1] - a
            for k in range(0, ln, 8):
                _store8(buf, p + k, _load8(pieces, a + k))
            p += ln
            if s == ns:
                break
            if kinds[s] == 0:
                p = _put_int(buf, p, ints[i, ii])
                ii += 1
            elif fp + 32 <= nt:
                w = _load8(ftext, fp)
                _store8(buf, p, w)
                m = _ends(w)
                ln = 0
                while m == 0 and ln < 24:
                    ln += 8
                    w = _load8(ftext, fp + ln)
                    _store8(buf, p + ln, w)
                    m = _ends(w)
                if m == 0:
                    raise ValueError("float text does not match the floats (a number over 31 characters)")
                ln += _first(m)
                p += ln
                fp += ln + 1
            else:  # the last numbers of the text, byte by byte
                c = ftext[fp]
                while c != 44 and c != 93:  # ',' ']'
                    buf[p] = c
                    p += 1
                    fp += 1
                    c = ftext[fp]
                fp += 1
    offsets[n] = p
    if p != total:
        raise ValueError("float text does not match the floats (not orjson's array text?)")
    return buf[:total], offsets


_SLOT = re.compile(rb"%([if])")


class Template:
    """Literal byte ``pieces`` with numeric slots between them; ``slots`` gives each slot's kind in order:
    ``'i'`` int64 printed ``%d``, ``'f'`` float64 printed as orjson prints a Python float (NaN/±inf → ``null``).
    Message = ``pieces[0] + slot0 + pieces[1] + ... + pieces[-1]``."""

    def __init__(self, pieces: list[bytes], slots: str) -> None:
        pieces = [bytes(p) for p in pieces]
        if len(pieces) != len(slots) + 1:
            raise ValueError(f"{len(pieces)} pieces for {len(slots)} slots (need one more piece than slots)")
        if set(slots) - {"i", "f"}:
            raise ValueError(f"slots must be 'i' or 'f', not {slots!r}")
        self.pieces = tuple(pieces)
        self.slots = slots
        self.n_ints = slots.count("i")
        self.n_floats = slots.count("f")
        self._pieces = np.frombuffer(b"".join(pieces) + bytes(8), dtype=np.uint8).copy()  # 8 bytes of slack
        self._pstarts = np.concatenate(([0], np.cumsum([len(p) for p in pieces]))).astype(np.int64)
        self._kinds = np.array([0 if c == "i" else 1 for c in slots], dtype=np.int8)

    @classmethod
    def from_format(cls, fmt: bytes) -> "Template":
        """A template from text with ``%i`` (int slot) and ``%f`` (float slot) markers."""
        parts = _SLOT.split(fmt)
        return cls(parts[0::2], "".join(k.decode() for k in parts[1::2]))

    def format(self, ints, floats) -> bytes:
        """One message, formatted in Python (reference for tests): ``ints`` and ``floats`` in slot order."""
        ints, floats = list(ints), list(floats)
        out = [self.pieces[0]]
        for s, piece in zip(self.slots, self.pieces[1:]):
            out.append(b"%d" % ints.pop(0) if s == "i" else orjson.dumps(float(floats.pop(0))))
            out.append(piece)
        return b"".join(out)

    def render(self, ints: np.ndarray | None, floats: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``n`` messages from ``ints`` (n, n_ints) int64 and ``floats`` (n, n_floats) float64, each kind's
        columns in slot order (None for a kind the template has no slot of). Returns ``(data, offsets)``: the
        messages concatenated (uint8) and where each starts, with the end (int64, n + 1)."""
        ni, nf = self.n_ints, self.n_floats
        n = None
        if ints is not None:
            ints = np.ascontiguousarray(ints, dtype=np.int64)
            if ints.ndim != 2 or ints.shape[1] != ni:
                raise ValueError(f"ints must be (n, {ni}), not {ints.shape}")
            n = ints.shape[0]
        if floats is not None:
            floats = np.ascontiguousarray(floats, dtype=np.float64)
            if floats.ndim != 2 or floats.shape[1] != nf:
                raise ValueError(f"floats must be (n, {nf}), not {floats.shape}")
            if n is not None and floats.shape[0] != n:
                raise ValueError(f"{n} rows of ints but {floats.shape[0]} of floats")
            n = floats.shape[0]
        if n is None:
            raise ValueError("give ints or floats (the number of messages)")
        if ints is None:
            if ni:
                raise ValueError(f"the template has {ni} int slots")
            ints = np.zeros((n, 0), dtype=np.int64)
        if floats is None and nf:
            raise ValueError(f"the template has {nf} float slots")
        if nf and n:
            ftext = np.frombuffer(orjson.dumps(floats.ravel(), option=_OPTS), dtype=np.uint8)
        else:
            ftext = _EMPTY_U8
        return _render(self._pieces, self._pstarts, self._kinds, ints, ftext, n, nf)

    def __repr__(self) -> str:
        return f"Template({b'%s'.join(self.pieces)!r}, {self.slots!r})"


# -- raw units ----------------------------------------------------------------------------------------------------

_RAW_HEAD = np.frombuffer(b'{"rx_time_ns":' + bytes(8), dtype=np.uint8).copy()  # 8 bytes of slack each
_RAW_MID = np.frombuffer(b',"data":"' + bytes(8), dtype=np.uint8).copy()
_RAW_TAIL = np.frombuffer(b'"}' + bytes(8), dtype=np.uint8).copy()
_RAW_FIXED = 14 + 9 + 2
# the CAN frame's fields between the receive time and the data (``recorder.can_raw_message``)
_CAN_ID = np.frombuffer(b',"arbitration_id":' + bytes(8), dtype=np.uint8).copy()
_CAN_EXT = np.frombuffer(b',"is_extended_id":' + bytes(8), dtype=np.uint8).copy()
_CAN_FD = np.frombuffer(b',"is_fd":' + bytes(8), dtype=np.uint8).copy()
_CAN_BRS = np.frombuffer(b',"bitrate_switch":' + bytes(8), dtype=np.uint8).copy()
_CAN_ERR = np.frombuffer(b',"is_error_frame":true' + bytes(8), dtype=np.uint8).copy()
_TRUE = np.frombuffer(b"true" + bytes(8), dtype=np.uint8).copy()
_FALSE = np.frombuffer(b"false" + bytes(8), dtype=np.uint8).copy()
#: CAN frame flags (``render_raw``'s ``flags``)
CAN_EXTENDED, CAN_FD, CAN_BRS, CAN_ERROR = 1, 2, 4, 8
# base64 of every 12-bit value: its two characters as a u64 (first character in the low byte)
_B64_PAIRS = (_B64[np.arange(4096) >> 6].astype(np.uint64) | (_B64[np.arange(4096) & 63].astype(np.uint64) << 8))
_U8, _U12, _U16, _U24, _U32, _U40, _U48 = (np.uint64(k) for k in (8, 12, 16, 24, 32, 40, 48))
_U255, _U4095 = np.uint64(255), np.uint64(4095)


@njit(cache=True, inline="always")
def _put_piece(out, p, piece, ln):
    """Copy the ``ln`` bytes of ``piece`` (padded to a multiple of 8 past ``ln``) to ``out[p:]``, 8 at a time."""
    for k in range(0, ln, 8):
        _store8(out, p + k, _load8(piece, k))
    return p + ln


@njit(cache=True, inline="always")
def _put_bool(out, p, v):
    if v:
        return _put_piece(out, p, _TRUE, 4)
    return _put_piece(out, p, _FALSE, 5)


@njit(cache=True)
def _render_raw(rx, buf, starts, ends, can, ids, flags):
    n = rx.shape[0]
    nb = buf.shape[0]
    total = 0
    for i in range(n):
        ln = ends[i] - starts[i]
        if ln < 0 or starts[i] < 0 or ends[i] > nb:
            raise ValueError("raw span out of the buffer (need 0 <= start <= end <= len(buf))")
        total += _RAW_FIXED + _int_len(rx[i]) + 4 * ((ln + 2) // 3)
        if can:
            f = flags[i]
            total += 18 + _int_len(ids[i]) + 18 + 9 + 18 + (22 if f & CAN_ERROR else 0)
            total += (4 if f & CAN_EXTENDED else 5) + (4 if f & CAN_FD else 5) + (4 if f & CAN_BRS else 5)
    out = np.empty(total + 16, dtype=np.uint8)  # slack for the 8-byte stores
    offsets = np.empty(n + 1, dtype=np.int64)
    p = 0
    for i in range(n):
        offsets[i] = p
        p = _put_piece(out, p, _RAW_HEAD, 14)
        p = _put_int(out, p, rx[i])
        if can:
            f = flags[i]
            p = _put_piece(out, p, _CAN_ID, 18)
            p = _put_int(out, p, ids[i])
            p = _put_piece(out, p, _CAN_EXT, 18)
            p = _put_bool(out, p, f & CAN_EXTENDED)
            p = _put_piece(out, p, _CAN_FD, 9)
            p = _put_bool(out, p, f & CAN_FD)
            p = _put_piece(out, p, _CAN_BRS, 18)
            p = _put_bool(out, p, f & CAN_BRS)
            if f & CAN_ERROR:
                p = _put_piece(out, p, _CAN_ERR, 22)
        p = _put_piece(out, p, _RAW_MID, 9)
        s = starts[i]
        e = ends[i]
        while s + 6 <= e and s + 8 <= nb:  # 6 bytes -> 8 characters
            w = _load8(buf, s)
            g = ((w & _U255) << _U16) | (((w >> _U8) & _U255) << _U8) | ((w >> _U16) & _U255)
            h = (((w >> _U24) & _U255) << _U16) | (((w >> _U32) & _U255) << _U8) | ((w >> _U40) & _U255)
            _store8(out, p, _B64_PAIRS[g >> _U12] | (_B64_PAIRS[g & _U4095] << _U16)
                    | (_B64_PAIRS[h >> _U12] << _U32) | (_B64_PAIRS[h & _U4095] << _U48))
            p += 8
            s += 6
        while s + 3 <= e:
            v = (np.int64(buf[s]) << 16) | (np.int64(buf[s + 1]) << 8) | np.int64(buf[s + 2])
            out[p] = _B64[(v >> 18) & 63]
            out[p + 1] = _B64[(v >> 12) & 63]
            out[p + 2] = _B64[(v >> 6) & 63]
            out[p + 3] = _B64[v & 63]
            p += 4
            s += 3
        r = e - s
        if r == 1:
            v = np.int64(buf[s]) << 16
            out[p] = _B64[(v >> 18) & 63]
            out[p + 1] = _B64[(v >> 12) & 63]
            out[p + 2] = 61  # '='
            out[p + 3] = 61
            p += 4
        elif r == 2:
            v = (np.int64(buf[s]) << 16) | (np.int64(buf[s + 1]) << 8)
            out[p] = _B64[(v >> 18) & 63]
            out[p + 1] = _B64[(v >> 12) & 63]
            out[p + 2] = _B64[(v >> 6) & 63]
            out[p + 3] = 61
            p += 4
        p = _put_piece(out, p, _RAW_TAIL, 2)
    offsets[n] = p
    if p != total:
        raise ValueError("render_raw: internal size mismatch")
    return out[:total], offsets


def render_raw(rx_ns: np.ndarray, buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, ids=None, flags=None
               ) -> tuple[np.ndarray, np.ndarray]:
    """``/raw/mavlink`` messages: row i is ``b'{"rx_time_ns":%d,"data":"%s"}' % (rx_ns[i],
    base64.b64encode(bytes(buf[starts[i]:ends[i]])))`` (what ``Recorder.raw`` writes for a MAVLink unit with an
    int receive time). ``rx_ns``, ``starts``, ``ends`` int64 (n,), ``buf`` uint8. Returns ``(data, offsets)``.
    With ``ids`` and ``flags`` (int64 (n,): ``CAN_EXTENDED | CAN_FD | CAN_BRS | CAN_ERROR``): ``/raw/can``
    messages, ``recorder.can_raw_message`` of frame i (its data ``buf[starts[i]:ends[i]]``)."""
    rx = np.ascontiguousarray(rx_ns, dtype=np.int64)
    st = np.ascontiguousarray(starts, dtype=np.int64)
    en = np.ascontiguousarray(ends, dtype=np.int64)
    if not (rx.ndim == st.ndim == en.ndim == 1 and rx.shape == st.shape == en.shape):
        raise ValueError("rx_ns, starts and ends must be 1-D of the same length")
    b = np.asarray(buf)
    if b.dtype != np.uint8:
        raise TypeError(f"buf must be uint8, not {b.dtype}")
    b = np.ascontiguousarray(b).reshape(-1)
    if ids is None:
        return _render_raw(rx, b, st, en, False, st, st)
    return _render_raw(rx, b, st, en, True, np.ascontiguousarray(ids, dtype=np.int64),
                       np.ascontiguousarray(flags, dtype=np.int64))


# -- putting parts together ---------------------------------------------------------------------------------------

def literal_part(messages: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """A part of fixed messages (e.g. an event rendered in Python) in the form ``render`` returns."""
    lens = np.fromiter(map(len, messages), dtype=np.int64, count=len(messages))
    offsets = np.zeros(len(messages) + 1, dtype=np.int64)
    np.cumsum(lens, out=offsets[1:])
    data = np.frombuffer(b"".join(messages), dtype=np.uint8) if offsets[-1] else _EMPTY_U8
    return data, offsets


def join_parts(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Parts one after the other as one part (its rows: the first part's, then the second's, ...)."""
    data = np.concatenate([d[:o[-1]] for d, o in parts])
    base = np.cumsum([0] + [int(o[-1]) for _, o in parts])
    offsets = np.concatenate([o[:-1] + b for (_, o), b in zip(parts, base[:-1])] + [base[-1:]])
    return data, offsets.astype(np.int64)


@njit(cache=True)
def _gather(data, starts, ends, rowbase, nrows, which, row):
    m = which.shape[0]
    nparts = rowbase.shape[0]
    lens = np.empty(m, dtype=np.int64)
    total = 0
    for j in range(m):
        w = which[j]
        r = row[j]
        if w < 0 or w >= nparts or r < 0 or r >= nrows[w]:
            raise IndexError("assemble: a (which, row) pair names no message")
        g = rowbase[w] + r
        lens[j] = ends[g] - starts[g]
        total += lens[j]
    out = np.empty(total + 8, dtype=np.uint8)
    p = 0
    for j in range(m):
        g = rowbase[which[j]] + row[j]
        s = starts[g]
        ln = lens[j]
        # 8 bytes at a time (``data`` has 8 bytes of slack at its end, ``out`` too; the next message overwrites
        # what a copy writes past its end): a byte loop or a slice assignment cost ~7 ns a byte here
        for k in range(0, ln, 8):
            _store8(out, p + k, _load8(data, s + k))
        p += ln
    return out[:total], lens


@njit(cache=True)
def part_lengths(offs, which, row):
    """Data length of each message ``(which[j], row[j])`` of parts with offsets ``offs`` (a tuple of int64
    arrays); IndexError for a pair that names no message."""
    m = which.shape[0]
    lens = np.empty(m, dtype=np.int64)
    nparts = len(offs)
    for j in range(m):
        w = which[j]
        r = row[j]
        if w < 0 or w >= nparts:
            raise IndexError("a (which, row) pair names no message")
        o = offs[w]
        if r < 0 or r + 1 >= o.shape[0]:
            raise IndexError("a (which, row) pair names no message")
        lens[j] = o[r + 1] - o[r]
    return lens


def assemble(parts: list[tuple[np.ndarray, np.ndarray]], which: np.ndarray, row: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Messages in output order from rendered ``parts`` (``(data, offsets)`` as ``Template.render``,
    ``render_raw`` or ``literal_part`` return them): message j is row ``row[j]`` of part ``which[j]``.
    Returns ``(data, lens)``: the messages concatenated (uint8) and each one's length (int64, m) — the form
    ``Recorder.write_block`` takes."""
    which = np.ascontiguousarray(which, dtype=np.int64)
    row = np.ascontiguousarray(row, dtype=np.int64)
    if which.shape != row.shape or which.ndim != 1:
        raise ValueError("which and row must be 1-D of the same length")
    datas, starts, ends = [], [], []
    nrows = np.empty(len(parts), dtype=np.int64)
    base = 0
    for k, (d, off) in enumerate(parts):
        d = np.asarray(d)
        off = np.asarray(off, dtype=np.int64)
        if d.dtype != np.uint8 or d.ndim != 1 or off.ndim != 1 or off.shape[0] < 1 or off[-1] > d.shape[0]:
            raise ValueError(f"part {k} is not (uint8 data, offsets)")
        datas.append(d)
        starts.append(off[:-1] + base)
        ends.append(off[1:] + base)
        nrows[k] = off.shape[0] - 1
        base += d.shape[0]
    rowbase = np.zeros(len(parts), dtype=np.int64)
    if len(parts) > 1:
        np.cumsum(nrows[:-1], out=rowbase[1:])
    data = np.concatenate(datas + [_PAD8])  # 8 bytes of slack for the word copies
    st = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)
    en = np.concatenate(ends) if ends else np.zeros(0, dtype=np.int64)
    return _gather(data, st, en, rowbase, nrows, which, row)


# -- the recorder's messages --------------------------------------------------------------------------------------
# Each dataclass sample is what orjson writes for it (its fields in order); the dicts are in the key order of
# their producers (ReferenceFilter.as_dict, Monitor.on_compare). "%i" int slot, "%f" float slot.

_F4, _F6 = b"[%f,%f,%f,%f]", b"[" + b",".join([b"%f"] * 6) + b"]"
_F3, _F21 = b"[%f,%f,%f]", b"[" + b",".join([b"%f"] * 21) + b"]"

#: ``/payload/gyro``, a ``GyroSample``. ints: system_id, time_us, counter, status; floats: rates[0..3], temperature_c
GYRO = Template.from_format(b'{"system_id":%i,"time_us":%i,"counter":%i,"rates":' + _F4
                            + b',"status":%i,"temperature_c":%f}')
#: ``/payload/acs_attitude``, an ``AcsAttitude``. ints: system_id, time_us, acs_time_us, counter; floats: q 4, cov 6
ACS = Template.from_format(b'{"system_id":%i,"time_us":%i,"acs_time_us":%i,"q":' + _F4 + b',"cov":' + _F6
                           + b',"counter":%i}')
#: ``/payload/estimate``, an ``OnboardEstimate``. ints: system_id, time_us, gyros_in_use, status;
#: floats: q 4, bias 3, cov 21
ESTIMATE = Template.from_format(b'{"system_id":%i,"time_us":%i,"q":' + _F4 + b',"bias":' + _F3 + b',"cov":' + _F21
                                + b',"gyros_in_use":%i,"status":%i}')
#: ``/payload/status``, a ``PayloadStatus``. ints: system_id, time_us, mode, gyro_count, acs_accepted, acs_rejected,
#: resets; floats: cpu_load
STATUS = Template.from_format(b'{"system_id":%i,"time_us":%i,"mode":%i,"gyro_count":%i,"acs_accepted":%i,'
                              b'"acs_rejected":%i,"resets":%i,"cpu_load":%f}')
#: the ``foxglove.PoseInFrame`` of every ``.../pose`` topic (``Recorder._pose``). ints: sec, nsec of the log time
#: (``log_time_ns // 10**9``, ``log_time_ns % 10**9``); floats: x, y, z, w = q[0..3]
POSE = Template.from_format(b'{"timestamp":{"sec":%i,"nsec":%i},"frame_id":"inertial",'
                            b'"pose":{"position":{"x":0.0,"y":0.0,"z":0.0},'
                            b'"orientation":{"x":%f,"y":%f,"z":%f,"w":%f}}}')
#: ``/reference/estimate``, ``ReferenceFilter.as_dict`` with ``excluded_gyro`` None (``reference_template``: with a
#: gyro left out). ints: system_id, time_us,
#: updates, rejected; floats: q 4, bias 3, cov 21, nis (NaN for None)
REFERENCE = Template.from_format(b'{"system_id":%i,"time_us":%i,"q":' + _F4 + b',"bias":' + _F3 + b',"cov":' + _F21
                                 + b',"nis":%f,"updates":%i,"rejected":%i,"excluded_gyro":null}')
#: ``/monitor/metrics``, the dict ``Monitor.on_compare`` returns, not suspended, no flags. ints: time_us,
#: system_id; floats: diff_angle_deg, att_d2, bias_diff_dps 3, bias_diff_norm_dps, bias_d2, sigma_ratio 6, ref_nis,
#: parity_dps, parity_chi2 (16; NaN for None)
METRICS = Template.from_format(b'{"time_us":%i,"system_id":%i,"diff_angle_deg":%f,"att_d2":%f,"bias_diff_dps":' + _F3
                               + b',"bias_diff_norm_dps":%f,"bias_d2":%f,"sigma_ratio":' + _F6
                               + b',"ref_nis":%f,"parity_dps":%f,"parity_chi2":%f,"suspended":false,"flags":[]}')


_METRICS_BY_FLAGS: dict = {((), False): METRICS}  # by (raised flags, suspended)
_REFERENCE_BY_EXCLUDED: dict = {None: REFERENCE}


def _variant(base: Template, cache: dict, key, old_end: bytes, new_end) -> Template:
    """``base`` with its text's end ``old_end`` replaced by ``new_end()`` (the same slots), made once per ``key``."""
    t = cache.get(key)
    if t is None:
        tail = base.pieces[-1]
        assert tail.endswith(old_end)
        t = cache[key] = Template(list(base.pieces[:-1]) + [tail[:-len(old_end)] + new_end()], base.slots)
    return t


def reference_template(excluded: int | None) -> Template:
    """``REFERENCE`` for an estimate made while gyro ``excluded`` (0..3) is left out (None: all four): the same
    slots, ``"excluded_gyro"`` its number as ``ReferenceFilter.as_dict`` writes it."""
    return _variant(REFERENCE, _REFERENCE_BY_EXCLUDED, excluded, b'"excluded_gyro":null}',
                    lambda: b'"excluded_gyro":%d}' % int(excluded))


def metrics_template(flags: tuple[str, ...], suspended: bool = False) -> Template:
    """``METRICS`` for a comparison made while the flags ``flags`` (names, in ``FLAG_NAMES`` order) are raised and
    the comparison is ``suspended`` or not: the same slots, ``"suspended"`` and ``"flags"`` as ``Monitor.on_compare``
    writes them (orjson's text of the list)."""
    return _variant(METRICS, _METRICS_BY_FLAGS, (flags, bool(suspended)), b'"suspended":false,"flags":[]}',
                    lambda: b'"suspended":' + (b"true" if suspended else b"false") + b',"flags":'
                    + orjson.dumps(list(flags)) + b"}")


# -- the recorder's chunking of a block ---------------------------------------------------------------------------

@njit(cache=True)
def block_plan(cids, logs, lens, counts, has_t0, t0, queued, empty, interval, chunk_size, head):
    """What ``Recorder._write`` does, message by message, to a block: each message's sequence number and where
    chunks close. ``counts`` (int64, indexed by channel id) are the channels' message counts, updated in place;
    ``has_t0``/``t0`` the open chunk's first log time, ``queued`` the bytes of its records (``head`` + data length
    per message, and the Schema and Channel records it holds), ``empty`` whether it holds no message yet (a close
    then leaves it as it is), ``interval``/``chunk_size`` the recorder's limits. Returns
    ``(seqs, at, kind, has_t0, t0, queued)``: u32 sequence numbers and, in order, the chunk closes — ``kind`` 0:
    ``_close_chunk()`` before message ``at`` (the log-time rule), 1: ``_finalize()`` after message ``at - 1`` (the
    size rule) — and the state after."""
    n = cids.shape[0]
    seqs = np.empty(n, dtype=np.uint32)
    at = np.empty(2 * n, dtype=np.int64)
    kind = np.empty(2 * n, dtype=np.int8)
    m = 0
    for j in range(n):
        lg = logs[j]
        if not has_t0:
            t0 = lg
            has_t0 = True
        elif lg - t0 >= interval:
            at[m] = j
            kind[m] = 0
            m += 1
            if not empty:
                queued = 0
            t0 = lg
        c = cids[j]
        seqs[j] = counts[c] & 0xFFFFFFFF
        counts[c] += 1
        queued += head + lens[j]
        empty = False
        if queued > chunk_size:
            at[m] = j + 1
            kind[m] = 1
            m += 1
            queued = 0
            empty = True
    return seqs, at[:m].copy(), kind[:m].copy(), has_t0, t0, queued


def warm_up() -> None:
    """Load (or compile) the compiled render passes now, on one message each."""
    GYRO.render(np.zeros((1, GYRO.n_ints), np.int64), np.zeros((1, GYRO.n_floats)))
    render_raw(np.ones(1, np.int64), np.frombuffer(bytes(8), np.uint8), np.zeros(1, np.int64),
               np.full(1, 8, np.int64))  # read-only bytes, as a batch's raw units are
    assemble([literal_part([b"{}"])], np.zeros(1, np.int64), np.zeros(1, np.int64))
