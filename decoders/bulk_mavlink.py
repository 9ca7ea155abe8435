"""The MAVLink decoder: buffers framed by one compiled scanner, payloads decoded per message type with numpy (or, for
a few frames, ``struct``), samples and ``LinkStats`` by the accounting rules of ``decoders.mavlink``.

Layouts come from the dialect XML (``gse_payload.xml`` and its includes) through pymavlink's own parser
(``mavparse.MAVXML``): per message id a little-endian numpy structured dtype of the wire payload (fields in wire
order, arrays as sub-arrays) and crc_extra; ``tests/test_bulk_mavlink.py`` checks both against the mavgen-generated
``decoders.mavlink_dialect``.

This module holds the one implementation of ``decoders.mavlink``'s accounting rules 1-5 and ``MavlinkDecoder``
itself, a thin face over it (a ``feed`` is a stream of one piece: one compiled call, ``_decode_chunk``, into frame
arrays kept from call to call):

- ``_candidate`` (numba, compiled once and cached) decides one candidate frame: incompat flags, completeness,
  known id, X.25 CRC with crc_extra, MAVLink 1 frames too; ``_scan_range`` is the scan: marker search, a failed
  candidate gives up its marker byte only, a candidate decided in the piece of a stream that completes the bytes
  its decision reads, an incomplete one held (or failed at a flush). ``_scan_segments`` (a ``.tlog`` block: each
  record its own stream), ``_scan_stream`` (a live batch: one stream in pieces) and ``_decode_chunk`` (one
  ``feed``) are its three callers. Per CRC-valid frame: offset, length, msgid, sysid, compid, seq, flags.
- With a signing key each CRC-valid frame is verified in Python by ``MavlinkDecoder.check_signature`` (replay
  rules with it); without one every CRC-valid frame is accepted.
- ``_gap_of`` (numba) is rule 4, the sequence gap of an accepted frame against its (sysid, compid)'s last.
- Rule 5: per message id the accepted frames' payloads are gathered into one zero-extended / cut ``(N, size)``
  uint8 block, viewed as the structured dtype, and turned into samples column by column (``tolist`` for a scalar
  field, one ``struct.iter_unpack`` of the contiguous column for an array field), or for a few frames one
  ``struct`` unpack each (``ROW_MAKERS``): the same Python ints and floats either way, with the field mapping
  ``SAMPLE_FIELDS``; every sample then goes through the ``Validator`` in frame order (``validate_frames``).

Positions and lengths are in bytes; tlog time stamps are µs since the Unix epoch (uint64).

``BulkMavlinkDecoder`` is ``MavlinkDecoder`` (the name the bulk sources used); ``decoders.bulk_sources`` reads
``.tlog`` files and live links with these parts, item for item like the per-item sources.
"""

from __future__ import annotations

import gc
import hashlib
import operator
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus,
                      fast_constructor)
from .stats import LinkStats
from .validate import Limits, Validator

from numba import njit


_JIT = dict(cache=True, nogil=True)
XML = Path(__file__).with_name("gse_payload.xml")
STX_V2 = 0xFD
STX_V1 = 0xFE
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
#: Signing time stamps count 10 µs units since 2015-01-01T00:00:00Z.
SIGNING_EPOCH_S = 1420070400
REPLAY_WINDOW = 6_000_000  # 60 s in 10 µs units: a new signing stream may lag the newest by this much
#: tlog look-ahead (bytes): a record (8 + at most 280) and the next record's header, what a record decision reads;
#: the same as ``decoders.mavlink_sources._LOOKAHEAD``.
TLOG_LOOKAHEAD = 8 + 280 + 8 + 10 + 14
_UMAX = np.uint64(0xFFFFFFFFFFFFFFFF)

_NUMPY_TYPE = {"int8_t": "i1", "uint8_t": "u1", "int16_t": "<i2", "uint16_t": "<u2", "int32_t": "<i4",
               "uint32_t": "<u4", "int64_t": "<i8", "uint64_t": "<u8", "float": "<f4", "double": "<f8",
               "char": "S1"}


# ------------------------------------------------------------------------------------------------ layouts
@dataclass(frozen=True)
class Layout:
    """The wire payload of one message: ``dtype`` (structured, little-endian, fields in wire order; itemsize = wire
    size in bytes, extensions included) and ``crc_extra``, both from the dialect XML."""

    msgid: int
    name: str
    dtype: np.dtype
    crc_extra: int
    fieldnames: tuple  # wire order
    lengths: tuple  # array length per field, 1 for a scalar


def _xml_files(path: Path) -> list:
    """``path`` and the files it includes (recursively, relative to the including file), each once."""
    from pymavlink.generator import mavparse

    out, seen, todo = [], set(), [Path(path).resolve()]
    while todo:
        p = todo.pop(0)
        if p in seen:
            continue
        seen.add(p)
        x = mavparse.MAVXML(str(p), mavparse.PROTOCOL_2_0)
        out.append(x)
        todo += [(p.parent / inc).resolve() for inc in x.include]
    return out


def load_layouts(path=XML) -> dict:
    """Message id -> ``Layout`` for every message of the dialect XML ``path`` and its includes."""
    layouts = {}
    for x in _xml_files(path):
        for m in x.message:
            fields, names, lengths = [], [], []
            for f in m.ordered_fields:
                base = _NUMPY_TYPE[f.type]
                n = f.array_length
                if f.type == "char":
                    fields.append((f.name, "S%d" % max(n, 1)))
                elif n:
                    fields.append((f.name, base, (n,)))
                else:
                    fields.append((f.name, base))
                names.append(f.name)
                lengths.append(max(n, 1) if f.type != "char" else 1)
            dt = np.dtype(fields)
            if dt.itemsize != m.wire_length:
                raise ValueError("%s: dtype of %d bytes, wire length %d" % (m.name, dt.itemsize, m.wire_length))
            layouts[m.id] = Layout(m.id, m.name, dt, m.crc_extra, tuple(names), tuple(lengths))
    return layouts


LAYOUTS = load_layouts()
_IDS = np.array(sorted(LAYOUTS), dtype=np.int64)
_EXTRAS = np.array([LAYOUTS[i].crc_extra for i in sorted(LAYOUTS)], dtype=np.int64)


def _crc_table() -> np.ndarray:
    """X.25 (CRC-16/MCRF4XX) byte table: ``crc' = (crc >> 8) ^ T[(crc ^ b) & 0xFF]`` is one step of MAVLink's
    ``crc_accumulate`` (tmp = b ^ crc_lo; tmp ^= tmp << 4; crc = crc >> 8 ^ tmp << 8 ^ tmp << 3 ^ tmp >> 4)."""
    t = np.arange(256, dtype=np.int64)
    u = (t ^ (t << 4)) & 0xFF
    return (((u << 8) ^ (u << 3) ^ (u >> 4)) & 0xFFFF).astype(np.int64)


_CRC_TABLE = _crc_table()


# ------------------------------------------------------------------------------------------------ compiled parts
# Outcomes of ``_candidate``: the rule-2 checks of decoders.mavlink, in the reference's order.
HELD, BAD_FLAGS, UNKNOWN, BAD_CRC, FRAME = range(5)


@njit(**_JIT)
def _candidate(buf, i, e, ids, extras, table):
    """The candidate frame whose marker is ``buf[i]``, with the bytes up to ``e``: ``(outcome, need, flen)``.
    ``need``: the bytes from ``i`` its decision reads (a HELD candidate needs more than ``e - i``; 10 or 6 before
    the header is complete); ``flen``: the frame length (header, payload, CRC, signature)."""
    if buf[i] == STX_V2:
        if e - i < 10:
            return HELD, 10, 0
        plen = np.int64(buf[i + 1])
        flags = np.int64(buf[i + 2])
        if flags & 0xFE:
            return BAD_FLAGS, 10, 0
        hlen = 10
        flen = 12 + plen + (13 if flags else 0)
        msgid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
    else:
        if e - i < 6:
            return HELD, 6, 0
        plen = np.int64(buf[i + 1])
        hlen = 6
        flen = 8 + plen
        msgid = np.int64(buf[i + 5])
    if e - i < flen:
        return HELD, flen, flen
    x = -1
    for j in range(ids.shape[0]):
        if ids[j] == msgid:
            x = j
            break
    if x < 0:
        return UNKNOWN, flen, flen
    end = i + hlen + plen
    crc = np.int64(0xFFFF)
    for j in range(i + 1, end):
        crc = (crc >> 8) ^ table[(crc ^ buf[j]) & 0xFF]
    crc = (crc >> 8) ^ table[(crc ^ extras[x]) & 0xFF]
    if crc != (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)):
        return BAD_CRC, flen, flen
    return FRAME, flen, flen


@njit(**_JIT)
def _put_frame(buf, i, flen, nf, f_off, f_len, f_msgid, f_sys, f_comp, f_seq, f_flags):
    """Row ``nf`` of the frame arrays: the CRC-valid frame at ``i``."""
    f_off[nf] = i
    f_len[nf] = flen
    if buf[i] == STX_V2:
        f_msgid[nf] = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
        f_seq[nf], f_sys[nf], f_comp[nf], f_flags[nf] = buf[i + 4], buf[i + 5], buf[i + 6], buf[i + 2]
    else:
        f_msgid[nf] = np.int64(buf[i + 5])
        f_seq[nf], f_sys[nf], f_comp[nf], f_flags[nf] = buf[i + 2], buf[i + 3], buf[i + 4], 0


@njit(**_JIT)
def _scan_range(buf, pos, n, final, item_end, i0, i1, ids, extras, table, f_off, f_len, f_msgid, f_sys, f_comp, f_seq,
                f_flags, it_frames, it_crc, it_unknown, it_pos, nf, crc_fail, unknown):
    """The one MAVLink scan (rules 1-2 of decoders.mavlink): ``buf[pos:n]`` as one stream fed to the decoder in
    pieces that end at ``item_end[i0:i1]`` (increasing, the last one ``n``; the first piece may start after bytes
    held from before), then flushed if ``final``. CRC-valid frames go to the ``f_*`` arrays from row ``nf`` on
    (offsets into ``buf``); per piece the running totals after its ``feed`` — frames, CRC failures, unknown ids
    (counting on from ``nf``, ``crc_fail``, ``unknown``), and ``it_pos``, where the scan then stands (the start of
    the held candidate, else the piece's end). A candidate is decided in the first piece that holds the bytes its
    decision needs, never before the candidates ahead of it; with ``final`` one still incomplete at ``n`` fails in
    the last piece (gives up its marker byte, no counter). Returns ``(frames, crc_fail, unknown, held)``: ``held``
    is where an incomplete candidate starts at ``n`` (not final), else -1."""
    cur = i0
    last = i1 - 1
    held = -1
    while pos < n:
        while cur < i1 and item_end[cur] <= pos:
            it_frames[cur], it_crc[cur], it_unknown[cur], it_pos[cur] = nf, crc_fail, unknown, item_end[cur]
            cur += 1
        b = buf[pos]
        if b != STX_V2 and b != STX_V1:
            pos += 1
            continue
        out, need, flen = _candidate(buf, pos, n, ids, extras, table)
        if out == HELD and not final:
            held = pos
            break
        while cur < last and item_end[cur] < pos + need:  # decided in a later piece: those before end holding it
            it_frames[cur], it_crc[cur], it_unknown[cur], it_pos[cur] = nf, crc_fail, unknown, pos
            cur += 1
        if out == FRAME:
            _put_frame(buf, pos, flen, nf, f_off, f_len, f_msgid, f_sys, f_comp, f_seq, f_flags)
            nf += 1
            pos += flen
            continue
        if out == UNKNOWN:
            unknown += 1
        elif out == BAD_CRC:
            crc_fail += 1
        pos += 1
    for j in range(cur, i1):
        it_frames[j], it_crc[j], it_unknown[j] = nf, crc_fail, unknown
        it_pos[j] = held if held >= 0 else item_end[j]
    return nf, crc_fail, unknown, held


@njit(**_JIT)
def _scan_segments(buf, seg_start, seg_end, final, ids, extras, table,
                   f_off, f_len, f_msgid, f_sys, f_comp, f_seq, f_flags, seg_frames, seg_crc, seg_unknown, seg_pos):
    """Every segment ``buf[seg_start[k]:seg_end[k]]`` scanned as a stream of its own in one piece (``_scan_range``:
    one ``feed``, and ``flush`` if ``final``); ``seg_*`` get the running totals at each segment's end. Returns
    ``(frames, held)``: ``held`` is where an incomplete frame starts in the last segment (not final), else -1."""
    nf = crc_fail = unknown = 0
    held = -1
    for k in range(seg_start.shape[0]):
        nf, crc_fail, unknown, held = _scan_range(buf, seg_start[k], seg_end[k], final, seg_end, k, k + 1, ids, extras,
                                                  table, f_off, f_len, f_msgid, f_sys, f_comp, f_seq, f_flags,
                                                  seg_frames, seg_crc, seg_unknown, seg_pos, nf, crc_fail, unknown)
    return nf, held


@njit(**_JIT)
def _scan_stream(buf, item_end, final, ids, extras, table, f_off, f_len, f_msgid, f_sys, f_comp, f_seq, f_flags,
                 it_frames, it_crc, it_unknown, it_pos):
    """``buf`` as one stream fed in pieces ending at ``item_end`` (``_scan_range``). Returns ``(frames, held)``."""
    nf, crc_fail, unknown, held = _scan_range(buf, 0, buf.shape[0], final, item_end, 0, item_end.shape[0], ids,
                                              extras, table, f_off, f_len, f_msgid, f_sys, f_comp, f_seq, f_flags,
                                              it_frames, it_crc, it_unknown, it_pos, 0, 0, 0)
    return nf, held


@njit(**_JIT)
def _frame_crcs(buf, f_off, f_len, f_flags, nf, f_crc):
    """The CRC field of each of the first ``nf`` frames (before a signature)."""
    for f in range(nf):
        at = f_off[f] + f_len[f] - 2 - (SIGNATURE_LEN if f_flags[f] & 1 else 0)
        f_crc[f] = np.int64(buf[at]) | (np.int64(buf[at + 1]) << 8)


@njit(**_JIT)
def _gap_of(key, s, c, last_seq, last_crc):
    """Rule 4 for one accepted frame of stream ``key`` (sysid << 8 | compid), seq ``s``, CRC ``c``: the packets lost
    before it (0 for the first of its stream and for a repeat: the same seq and CRC again); the stream's last
    (seq, CRC) becomes its own."""
    last = np.int64(last_seq[key])
    g = 0
    if last >= 0 and not (s == last and c == last_crc[key]):
        g = (s - last - 1) & 0xFF
    last_seq[key] = s
    last_crc[key] = c
    return g


@njit(**_JIT)
def _seq_gaps(f_sys, f_comp, f_seq, f_crc, accepted, last_seq, last_crc, gaps):
    """Rule 4 per frame: ``gaps[f]`` for each accepted frame (``_gap_of``), 0 for frames not accepted."""
    for f in range(f_sys.shape[0]):
        gaps[f] = 0
        if accepted[f]:
            gaps[f] = _gap_of((np.int64(f_sys[f]) << 8) | np.int64(f_comp[f]), np.int64(f_seq[f]), f_crc[f],
                              last_seq, last_crc)


@njit(**_JIT)
def _decode_chunk(buf, final, ids, extras, table, frames, it, last_seq, last_crc, accept_all):
    """What one ``feed`` (or ``flush``: ``final``) of a decoder does to the framing: one ``_scan_range`` of ``buf``
    in one piece into the preallocated ``frames`` (int64 rows: offset, length, msgid, sysid, compid, seq, flags,
    CRC, gap), and — ``accept_all``: no signing key, every CRC-valid frame is accepted — their sequence gaps (rule
    4). ``it``: scratch (4 running totals, the piece's end). Few arguments: a call costs ~0.2 µs per argument.
    Returns ``(frames, held, crc failures, unknown ids, bytes of the frames, packets lost)``; ``held``: where an
    incomplete frame starts, else -1."""
    n = buf.shape[0]
    it[4] = n
    f_off, f_len, f_sys, f_comp, f_seq, f_flags, f_crc, gaps = (frames[0], frames[1], frames[3], frames[4],
                                                               frames[5], frames[6], frames[7], frames[8])
    nf, crc_fail, unknown, held = _scan_range(buf, 0, n, final, it[4:5], 0, 1, ids, extras, table, f_off, f_len,
                                              frames[2], f_sys, f_comp, f_seq, f_flags, it[0:1], it[1:2], it[2:3],
                                              it[3:4], 0, 0, 0)
    _frame_crcs(buf, f_off, f_len, f_flags, nf, f_crc)
    flen = 0
    lost = 0
    if accept_all:
        for f in range(nf):
            g = _gap_of((f_sys[f] << 8) | f_comp[f], f_seq[f], f_crc[f], last_seq, last_crc)
            gaps[f] = g
            lost += g
            flen += f_len[f]
    return nf, held, crc_fail, unknown, flen, lost


@njit(**_JIT)
def _gather(buf, off, size):
    """``(N, size)`` uint8: the payload of the frame at each ``off``, zero-extended or cut to ``size`` bytes."""
    n = off.shape[0]
    out = np.zeros((n, size), np.uint8)
    for r in range(n):
        o = off[r]
        plen = np.int64(buf[o + 1])
        h = o + (10 if buf[o] == STX_V2 else 6)
        m = plen if plen < size else size
        for j in range(m):
            out[r, j] = buf[h + j]
    return out


@njit(**_JIT)
def _be64(buf, p):
    t = np.uint64(0)
    for j in range(8):
        t = (t << np.uint64(8)) | np.uint64(buf[p + j])
    return t


@njit(**_JIT)
def _record_len(buf, p, n, eof, has_last, last_us, step_mag, step_neg):
    """``TlogSource._record_at``: the frame length of a plausible tlog record at ``p``, else 0. Time stamps are
    uint64 µs; plausible is ``last - 3600 s <= t <= last + step`` (step = ±``step_mag``), or the next record
    follows right behind (a clock reset)."""
    if p + 9 > n:
        return 0
    stx = buf[p + 8]
    if stx == STX_V2:
        if p + 18 > n:
            return 0
        flags = np.int64(buf[p + 10])
        if flags & 0xFE:
            return 0
        flen = 12 + np.int64(buf[p + 9]) + (13 if flags else 0)
    elif stx == STX_V1:
        if p + 14 > n:
            return 0
        flen = 8 + np.int64(buf[p + 9])
    else:
        return 0
    if p + 8 + flen > n:
        return 0
    if has_last:
        t = _be64(buf, p)
        hour = np.uint64(3_600_000_000)
        lo = last_us - hour if last_us >= hour else np.uint64(0)
        hi = np.uint64(0)
        ok = True
        if step_neg:
            if last_us < step_mag:
                ok = False
            else:
                hi = last_us - step_mag
        else:
            hi = last_us + step_mag if last_us <= _UMAX - step_mag else _UMAX
        if ok:
            ok = lo <= t and t <= hi
        if not ok:
            q = p + 8 + flen
            if not ((q == n and eof) or (q + 8 < n and (buf[q + 8] == STX_V2 or buf[q + 8] == STX_V1))):
                return 0
    return flen


@njit(**_JIT)
def segment_tlog(buf, eof, pos, gq, has_last, last_us, step_mag, step_neg, s_start, s_end, s_time, s_kind):
    """Cut ``buf`` from ``pos`` into the items ``TlogSource.read`` yields: a record (kind 1: its packet, time = its
    time stamp) or a garbage run up to the next plausible record (kind 0, time = the last record's or 0). ``gq >= 0``:
    a garbage run starts at ``pos`` and its record search resumes at ``gq``. Stops where a decision would need bytes
    beyond ``buf`` (unless ``eof``) or when the item arrays are full. Returns
    ``(items, pos, gq, has_last, last_us, done)``."""
    n = buf.shape[0]
    cap = s_start.shape[0]
    ni = 0
    while ni < cap:
        if gq >= 0:
            q = gq
            found = False
            while True:
                if q + TLOG_LOOKAHEAD > n and not eof:
                    break
                if q >= n or _record_len(buf, q, n, eof, has_last, last_us, step_mag, step_neg) > 0:
                    found = True
                    break
                q += 1
            if not found:
                return ni, pos, q, has_last, last_us, False
            s_start[ni] = pos
            s_end[ni] = q
            s_time[ni] = last_us if has_last else np.uint64(0)
            s_kind[ni] = 0
            ni += 1
            pos = q
            gq = -1
            continue
        if pos + TLOG_LOOKAHEAD > n and not eof:
            return ni, pos, -1, has_last, last_us, False
        if pos >= n:
            return ni, pos, -1, has_last, last_us, True
        flen = _record_len(buf, pos, n, eof, has_last, last_us, step_mag, step_neg)
        if flen > 0:
            t = _be64(buf, pos)
            s_start[ni] = pos + 8
            s_end[ni] = pos + 8 + flen
            s_time[ni] = t
            s_kind[ni] = 1
            ni += 1
            has_last = True
            last_us = t
            pos += 8 + flen
        else:
            gq = pos + 1
    return ni, pos, gq, has_last, last_us, False


# ------------------------------------------------------------------------------------------------ frames
@dataclass
class FrameTable:
    """CRC-valid frames of a scan (offsets into the scanned buffer, bytes) and the scan's counters."""

    offset: np.ndarray  # int64, position of the marker
    length: np.ndarray  # int64, frame length in bytes (header, payload, CRC, signature)
    msgid: np.ndarray  # int64
    sysid: np.ndarray  # uint8
    compid: np.ndarray  # uint8
    seq: np.ndarray  # uint8
    flags: np.ndarray  # uint8, MAVLink 2 incompat flags (0x01 signed); 0 for MAVLink 1
    crc_failures: int = 0
    unknown_ids: int = 0
    held: int = -1  # where an incomplete frame starts (scan not final), else -1

    def __len__(self) -> int:
        return len(self.offset)


def _frame_arrays(cap: int) -> tuple:
    return (np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.uint8),
            np.empty(cap, np.uint8), np.empty(cap, np.uint8), np.empty(cap, np.uint8))


def scan_segments(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, final: bool = True):
    """Frame the segments ``arr[starts[k]:ends[k]]`` (each scanned as a whole, like one ``feed`` + ``flush`` when
    ``final``); returns the ``FrameTable`` and the per-segment running totals (frames, CRC failures, unknown ids)."""
    k = len(starts)
    total = int((ends - starts).sum()) if k else 0
    cap = total // 8 + 2  # accepted frames are disjoint and at least 8 bytes long
    fa = _frame_arrays(cap)
    sf, sc, su, sp = (np.empty(k, np.int64) for _ in range(4))
    nf, held = _scan_segments(arr, starts, ends, final, _IDS, _EXTRAS, _CRC_TABLE, *fa, sf, sc, su, sp)
    tab = FrameTable(*(a[:nf] for a in fa), crc_failures=int(sc[-1]) if k else 0,
                     unknown_ids=int(su[-1]) if k else 0, held=int(held))
    return tab, sf, sc, su


def scan_stream(arr: np.ndarray, item_end: np.ndarray, final: bool = False):
    """Frame ``arr`` as a stream fed in pieces ending at ``item_end`` (``_scan_range``; ``final``: then flushed);
    returns the ``FrameTable`` (``held``: where the incomplete candidate at the end starts, else -1) and per piece
    the running frames, CRC failures, unknown ids and scan position after it."""
    k = len(item_end)
    cap = len(arr) // 8 + 2
    fa = _frame_arrays(cap)
    it = [np.empty(k, np.int64) for _ in range(4)]
    nf, held = _scan_stream(arr, item_end, final, _IDS, _EXTRAS, _CRC_TABLE, *fa, *it)
    tab = FrameTable(*(a[:nf] for a in fa), crc_failures=int(it[1][-1]) if k else 0,
                     unknown_ids=int(it[2][-1]) if k else 0, held=int(held))
    return (tab, *it)


def scan_frames(data: bytes, final: bool = True) -> FrameTable:
    """The CRC-valid frames of the byte stream ``data`` (one ``MavlinkDecoder`` scan; ``final``: as after
    ``flush()``) and its CRC-failure / unknown-id counts. Without a signing key these are the accepted frames."""
    arr = np.frombuffer(data, np.uint8)
    tab, _, _, _ = scan_segments(arr, np.zeros(1, np.int64), np.full(1, len(arr), np.int64), final)
    return tab


def payload_records(data: bytes, table: FrameTable, msgid: int, select: np.ndarray | None = None) -> np.ndarray:
    """The payloads of ``table``'s frames of ``msgid`` (optionally only where ``select``) as one structured array
    of the message's ``Layout.dtype``: zero-extended (MAVLink 2 truncation) or cut to the wire size."""
    arr = data if isinstance(data, np.ndarray) else np.frombuffer(data, np.uint8)
    mask = table.msgid == msgid
    if select is not None:
        mask &= select
    lay = LAYOUTS[msgid]
    block = _gather(arr, table.offset[mask], lay.dtype.itemsize)
    return block.view(lay.dtype).reshape(len(block))


# ------------------------------------------------------------------------------------------------ samples
#: Sample type -> (message name, message field per sample field; "@sysid" = the frame's system id): the mapping
#: of ``decoders.mavlink._converters``.
SAMPLE_FIELDS = {
    GyroSample: ("GSE_GYRO_RAW", ("@sysid", "time_usec", "counter", "rates", "status", "temperature")),
    AcsAttitude: ("GSE_ACS_ATTITUDE", ("@sysid", "time_usec", "acs_time_usec", "q", "cov", "counter")),
    OnboardEstimate: ("GSE_ONBOARD_ESTIMATE",
                      ("@sysid", "time_usec", "q", "bias", "cov", "gyros_in_use", "status")),
    PayloadStatus: ("GSE_PAYLOAD_STATUS", ("@sysid", "time_usec", "mode", "gyro_count", "acs_accepted",
                                           "acs_rejected", "resets", "cpu_load")),
    AcsStimulus: ("GSE_ACS_STIMULUS", ("target_system", "acs_time_usec", "q", "cov", "counter")),
    FilterReset: ("GSE_FILTER_RESET", ("target_system", "what")),
}
_STRUCT_CODE = {"i1": "b", "u1": "B", "<i2": "h", "<u2": "H", "<i4": "i", "<u4": "I", "<i8": "q", "<u8": "Q",
                "<f4": "f", "<f8": "d"}


def _column_reader(dtype: np.dtype, name: str):
    """Structured array -> list of Python values of field ``name``: ``tolist`` for a scalar field; for an array
    field the contiguous column read by one ``struct.iter_unpack`` (tuples of the values ``struct`` gives the
    reference decoder, without a list per row)."""
    sub = dtype.fields[name][0]
    if not sub.shape:
        return lambda rec: rec[name].tolist()
    code = _STRUCT_CODE.get(sub.base.str.replace("|", ""))
    if code is None:  # not in any dialect message we decode to samples
        return lambda rec: list(map(tuple, rec[name].tolist()))
    unpacker = struct.Struct("<%d%s" % (int(np.prod(sub.shape)), code))
    return lambda rec: list(unpacker.iter_unpack(np.ascontiguousarray(rec[name]).data.cast("B")))


def _columns(rec: np.ndarray, sysids: list, readers: tuple) -> list:
    return [sysids if r is None else r(rec) for r in readers]


def _sample_makers() -> dict:
    """Message id -> (sample type, fast constructor, one column reader per sample field, None = frame sysid)."""
    id_of = {lay.name: mid for mid, lay in LAYOUTS.items()}
    out = {}
    for cls, (name, cols) in SAMPLE_FIELDS.items():
        dt = LAYOUTS[id_of[name]].dtype
        out[id_of[name]] = (cls, fast_constructor(cls),
                            tuple(None if c == "@sysid" else _column_reader(dt, c) for c in cols))
    return out


#: Message id -> (sample type, fast constructor, column readers): what ``samples_of`` builds samples with.
SAMPLE_MAKERS = _sample_makers()


def _row_makers() -> dict:
    """Message id -> (struct unpacking the wire payload, wire size, function (sysid, unpacked tuple) -> sample): the
    mapping of ``SAMPLE_FIELDS`` for a few frames at a time (the values ``_column_reader`` gives for many)."""
    id_of = {lay.name: mid for mid, lay in LAYOUTS.items()}
    out = {}
    for cls, (name, cols) in SAMPLE_FIELDS.items():
        lay = LAYOUTS[id_of[name]]
        where, pos, codes = {}, 0, []
        for fname, n in zip(lay.fieldnames, lay.lengths):
            sub = lay.dtype.fields[fname][0]
            codes.append("%d%s" % (n, _STRUCT_CODE[sub.base.str.replace("|", "")]))
            where[fname] = pos if not sub.shape else slice(pos, pos + n)
            pos += n
        make = fast_constructor(cls)
        if cols[0] == "@sysid":  # downlink: the frame's system id, then message fields
            get = operator.itemgetter(*(where[c] for c in cols[1:]))
            convert = (lambda make, get: lambda sid, v: make(sid, *get(v)))(make, get)
        else:  # uplink: message fields only (at least two)
            get = operator.itemgetter(*(where[c] for c in cols))
            convert = (lambda make, get: lambda sid, v: make(*get(v)))(make, get)
        out[lay.msgid] = (struct.Struct("<" + "".join(codes)).unpack, lay.dtype.itemsize, convert)
    return out


ROW_MAKERS = _row_makers()
#: Up to this many frames ``samples_of`` converts frame by frame (``ROW_MAKERS``), more by columns.
FEW_FRAMES = 24


def _row_samples(arr: np.ndarray, msgids: list, offsets: list, sysids: list, accepted: list | None) -> list:
    """``samples_of`` for a few frames (lists of their msgid, offset, sysid; ``accepted``: None = all), one
    ``struct`` unpack each."""
    out = [None] * len(msgids)
    makers = ROW_MAKERS
    for f, (mid, o, sid) in enumerate(zip(msgids, offsets, sysids)):
        m = makers.get(mid)
        if m is None or (accepted is not None and not accepted[f]):
            continue
        unpack, size, convert = m
        plen = int(arr[o + 1])
        h = o + (10 if arr[o] == STX_V2 else 6)
        payload = arr[h:h + size].tobytes() if plen >= size else arr[h:h + plen].tobytes() + bytes(size - plen)
        out[f] = convert(sid, unpack(payload))
    return out


def samples_of(arr: np.ndarray, tab: FrameTable, accepted: np.ndarray) -> list:
    """One entry per frame of ``tab``: its sample (accepted frames of the payload messages), else None. For a few
    frames one ``struct`` unpack each, else one gather and one structured view per message type; the values are
    the Python ints/floats ``struct`` gives either way."""
    n = len(tab)
    out = [None] * n
    if n <= FEW_FRAMES:
        return _row_samples(arr, tab.msgid.tolist(), tab.offset.tolist(), tab.sysid.tolist(), accepted.tolist())
    paused = gc.isenabled()
    if paused:  # no cycles are made here; a collection every 700 new tuples would cost ~40 % of the conversion
        gc.disable()
    try:
        for mid, (cls, make, readers) in SAMPLE_MAKERS.items():
            idx = np.flatnonzero((tab.msgid == mid) & accepted)
            if not len(idx):
                continue
            block = _gather(arr, tab.offset[idx], LAYOUTS[mid].dtype.itemsize)
            rec = block.view(LAYOUTS[mid].dtype).reshape(len(idx))
            made = list(map(make, *_columns(rec, tab.sysid[idx].tolist(), readers)))
            for i, s in zip(idx.tolist(), made):
                out[i] = s
    finally:
        if paused:
            gc.enable()
    return out


class FrameState:
    """What carries from one buffer to the next: signing state (a ``MavlinkDecoder``, whose ``check_signature``
    decides), the last sequence number and CRC per (sysid, compid); and the decoder's own ``decode``, one compiled
    call per buffer into frame arrays kept from call to call."""

    def __init__(self, decoder) -> None:
        self.decoder = decoder
        self.last_seq = np.full(1 << 16, -1, np.int16)
        self.last_crc = np.zeros(1 << 16, np.int32)
        self._cap = 0
        self._it = np.zeros(5, np.int64)

    def accept(self, data: bytes, tab: FrameTable):
        """Rules 3-4 for the frames of ``tab`` (offsets into ``data``): (accepted mask, signing reason per frame or
        None without a key, sequence gap per frame)."""
        n = len(tab)
        accepted, reasons = self._signing(data, tab.offset, tab.length, tab.flags, tab.sysid, tab.compid, n)
        gaps = np.empty(n, np.int64)
        crc = np.empty(n, np.int64)
        _frame_crcs(np.frombuffer(data, np.uint8), tab.offset, tab.length, tab.flags, n, crc)
        _seq_gaps(tab.sysid, tab.compid, tab.seq, crc, accepted, self.last_seq, self.last_crc, gaps)
        return accepted, reasons, gaps

    def _signing(self, data, off, length, flags, sysid, compid, n):
        if not self.decoder.signs:
            return np.ones(n, np.bool_), None
        check = self.decoder.check_signature
        reasons = [check(data, i, i + ln, fl, s, c) for i, ln, fl, s, c in
                   zip(off[:n].tolist(), length[:n].tolist(), flags[:n].tolist(), sysid[:n].tolist(),
                       compid[:n].tolist())]
        return np.fromiter((r == "accepted" for r in reasons), np.bool_, n), reasons

    def decode(self, buf: bytes, final: bool) -> list:
        """One ``feed`` (``final``: ``flush``) of the decoder: ``buf`` is the held bytes and the new ones. Counts
        every rule into the decoder's stats, keeps the bytes of an incomplete frame in ``decoder.held``; returns
        the accepted samples."""
        dec = self.decoder
        st = dec.stats
        n = len(buf)
        arr = np.frombuffer(buf, np.uint8)
        if n // 8 + 2 > self._cap:
            self._cap = max(n // 8 + 2, 2 * self._cap, 64)
            self._frames = np.empty((9, self._cap), np.int64)
            self._fa, self._crc, self._gaps = tuple(self._frames[:7]), self._frames[7], self._frames[8]
        fa = self._fa
        signs = dec.signs
        nf, held, crc_fail, unknown, decoded, lost = _decode_chunk(
            arr, final, _IDS, _EXTRAS, _CRC_TABLE, self._frames, self._it, self.last_seq, self.last_crc, not signs)
        pos = n if held < 0 else held
        st.crc_failures += crc_fail
        st.unknown_ids += unknown
        st.frames_in += nf
        out: list = []
        if nf and not signs and not lost and nf <= FEW_FRAMES:  # the common case, a datagram: no arrays made
            sysids = fa[3][:nf].tolist()
            fs = _row_samples(arr, fa[2][:nf].tolist(), fa[0][:nf].tolist(), sysids, None)
            validate_frames(st, dec.validator.check, fs, sysids, 0, nf, out)
        elif nf:
            tab = FrameTable(*(a[:nf] for a in fa))
            gaps = self._gaps[:nf]
            if signs:
                accepted, reasons = self._signing(buf, *fa[:2], fa[6], fa[3], fa[4], nf)
                st.signing.update(reasons)
                _seq_gaps(tab.sysid, tab.compid, tab.seq, self._crc[:nf], accepted, self.last_seq, self.last_crc,
                          gaps)
                decoded = int(tab.length[accepted].sum())
                lost = int(gaps.sum())
            else:
                accepted = np.ones(nf, np.bool_)
            if lost:
                _count_gaps(st, tab, gaps)
            validate_frames(st, dec.validator.check, samples_of(arr, tab, accepted), tab.sysid.tolist(), 0, nf, out)
        st.bytes_decoded += decoded
        st.bytes_skipped += pos - decoded
        dec.held = buf[pos:]
        st.bytes_pending = n - pos
        return out


def validate_frames(st: LinkStats, check, fs: list, sysids: list, lo: int, hi: int, out: list) -> None:
    """Rule 5's validation for frames ``lo..hi-1`` in order: an accepted sample counts ``counts[type name]`` and
    goes to ``out``, a rejected one counts as ``count_rejected`` says."""
    counts = st.counts
    for f in range(lo, hi):
        s = fs[f]
        if s is None:
            continue
        reason = check(s)
        name = type(s).__name__
        if reason is None:
            counts[name] += 1
            out.append(s)
        else:
            count_rejected(st, name, sysids[f], s, reason)


def count_rejected(st: LinkStats, name: str, sysid: int, s, reason: str) -> None:
    """Count a sample the validator rejected (``sysid``: its frame's): ``rejected[reason]``, per source, and the
    log entry."""
    st.rejected[reason] += 1
    st.rejected_by_source["%s/%d" % (name, sysid)] += 1
    st.rejected_log.append((name, sysid, getattr(s, "time_us", None), reason))


# ------------------------------------------------------------------------------------------------ the decoder
def load_signing_key(path_or_hex) -> bytes:
    """A 32-byte MAVLink 2 signing key from ``bytes`` (32), a file (32 raw bytes or 64 hex digits), or a hex string.

    Raises ValueError with a message that never contains key material.
    """
    if isinstance(path_or_hex, (bytes, bytearray)):
        key = bytes(path_or_hex)
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes, got %d" % len(key))
        return key
    text = os.fspath(path_or_hex)
    if os.path.isfile(text):
        with open(text, "rb") as f:
            raw = f.read()
        if len(raw) == 32:
            return raw
        try:
            return _hex_key(raw.decode("ascii").strip())
        except (UnicodeDecodeError, ValueError):
            raise ValueError("signing key file %s: expected 32 raw bytes or 64 hex digits" % text) from None
    try:
        return _hex_key(text.strip())
    except ValueError:
        raise ValueError("signing key: not a file and not 64 hex digits") from None


def _hex_key(text: str) -> bytes:
    if len(text) != 64:
        raise ValueError("bad length")
    return bytes.fromhex(text)


class MavlinkDecoder:
    """Bytes -> samples for the payload dialect, with exact byte accounting (rules 1-5 in ``decoders.mavlink``'s docstring).

    ``limits``: value limits for the ``Validator``; ``signing_key``: 32 bytes, or a file/hex string for
    ``load_signing_key``; with a key only correctly signed, fresh frames are accepted.
    """

    def __init__(self, limits: Limits | None = None, signing_key=None, *, validator: Validator | None = None):
        self.stats = LinkStats()
        self.validator = validator or Validator(limits or Limits())
        self._key = None if signing_key is None else load_signing_key(signing_key)
        self._sign_ts: dict[tuple, int] = {}  # (sysid, compid, link_id) -> last accepted signing time stamp
        self._sign_newest = 0
        #: the stream's state from one buffer to the next (sequence numbers, the scan's arrays), and the bytes held
        #: for an incomplete frame; a stream scanned elsewhere (``bulk_sources.StreamBatched``) keeps both up to date
        self.frame_state = FrameState(self)
        self.held = b""

    def __repr__(self) -> str:  # never show the key
        return "MavlinkDecoder(signing=%s)" % ("on" if self._key else "off")

    def feed(self, data: bytes, rx_time_ns: int = 0) -> list:
        """Decode ``data`` (any bytes, any split); returns the accepted samples. Never raises on bad bytes."""
        self.stats.bytes_in += len(data)
        if type(data) is not bytes:
            data = bytes(data)
        return self.frame_state.decode(self.held + data if self.held else data, False)

    def flush(self) -> list:
        """End of stream: decode what can be decoded from held bytes, count the rest as skipped."""
        return self.frame_state.decode(self.held, True)

    @property
    def pending(self) -> int:
        """Bytes held for an incomplete frame."""
        return len(self.held)

    @property
    def signs(self) -> bool:
        """True if the decoder holds a signing key (and so checks every frame's signature)."""
        return self._key is not None

    def check_signature(self, buf: bytes, i: int, end: int, flags: int, sysid: int, compid: int) -> str:
        """Rule 3 for the CRC-valid frame ``buf[i:end]`` of ``sysid``/``compid`` (``flags``: its incompat flags),
        with a key: ``"accepted"`` (its time stamp then becomes the stream's last), ``"unsigned"``,
        ``"bad_signature"`` or ``"replayed"``."""
        if not flags:
            return "unsigned"
        sig = buf[end - 6:end]
        if hashlib.sha256(self._key + buf[i:end - 6]).digest()[:6] != sig:
            return "bad_signature"
        link_id = buf[end - 13]
        ts = int.from_bytes(buf[end - 12:end - 6], "little")
        stream = (sysid, compid, link_id)
        last = self._sign_ts.get(stream)
        if (ts <= last) if last is not None else (ts + REPLAY_WINDOW < self._sign_newest):
            return "replayed"
        self._sign_ts[stream] = ts
        if ts > self._sign_newest:
            self._sign_newest = ts
        return "accepted"


#: The bulk sources' decoder of old: ``MavlinkDecoder`` itself now (every buffer goes through the compiled scan).
BulkMavlinkDecoder = MavlinkDecoder


def _count_gaps(st: LinkStats, tab: FrameTable, gaps: np.ndarray, lo: int = 0, hi: int | None = None) -> None:
    idx = np.flatnonzero(gaps[lo:hi]) + lo
    for f, g in zip(idx.tolist(), gaps[idx].tolist()):
        st.lost_packets += g
        st.lost_by_stream["%d/%d" % (int(tab.sysid[f]), int(tab.compid[f]))] += g


def warm_up() -> None:
    """Compile (or load from the cache) the scanner, the tlog segmenter and the gather now, on a tiny buffer."""
    from . import mavlink_dialect as dialect

    mav = dialect.MAVLink(None, 1, 1)
    pkt = mav.heartbeat_encode(dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
    for key in (None, bytes(32)):
        dec = MavlinkDecoder(signing_key=key)
        dec.feed(pkt + pkt[:5])
        dec.flush()
    big = MavlinkDecoder()
    big.feed(pkt * (FEW_FRAMES + 1))
    big.frame_state.accept(pkt, scan_frames(pkt))  # what the batch sources call (the scan's uint8 rows)
    rec = np.frombuffer(b"\0" * 7 + b"\1" + pkt, np.uint8)
    one = np.zeros(4, np.int64)
    segment_tlog(rec, True, 0, -1, False, np.uint64(0), np.uint64(1), False, one, one.copy(),
                  np.zeros(4, np.uint64), np.zeros(4, np.uint8))
    samples_of(np.frombuffer(pkt, np.uint8), scan_frames(pkt), np.ones(1, np.bool_))
