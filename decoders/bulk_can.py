"""The CAN decoder and the CAN file source: blocks of frames at once — a file's block, the frames a bus had
queued, or one frame — with every accounting rule of docs/protocol-can.md written once.

Three layers, each checked against an independent oracle (``tests/test_bulk_can.py``: cantools per frame,
python-can's readers):

- ``MessageLayout``: one DBC message's signals as numpy columns. The layout (start bit, length, byte order,
  signedness, ``is_float``, scale, offset, multiplexing) comes from the cantools database; an ``(N, L)`` uint8
  array of payloads gives every signal's physical value as cantools' ``decode_message(..., decode_choices=False,
  scaling=True)`` does: Intel and Motorola bit numbering, two's complement, IEEE float16/32/64, up to 64 bits,
  cantools' conversion rules (identity: the raw value itself, int or float; integer scale and offset: exact
  integers; otherwise float arithmetic in cantools' order).
- ``BulkCanDecoder`` (also named ``CanDecoder``): frames -> validated samples and ``LinkStats``. Signals are
  decoded per message type in numpy; the ``seq`` gaps and the two-frame estimate are one compiled pass
  (``_pair_pass``), the value checks ``decoders.validate.value_reasons`` (``value_reason``, the one rule) on the
  samples' rows, the validator's time line per stream a second compiled pass (``_time_pass``, calling
  ``decoders.validate.time_step``, the one rule). Samples are the same objects with the same Python ints and
  floats; ``BlockResult.apply`` adds one frame's counts to a
  ``LinkStats`` (same counters, same keys in the same order, same ``rejected_log`` entries as frame by frame), so
  a source can hand out items one at a time with the statistics of that moment.
- ``BulkCanFileSource`` (also named ``can_sources.CanFileSource``) for ``.log`` / ``.asc`` / ``.blf``. candump
  ``.log`` text is parsed a block at a time by a compiled parser for the canonical line form (``(secs.frac)
  channel id#data [R|T]``, ``##F`` for FD); any other line goes through python-can's own ``CanutilsLogReader`` one
  line at a time, and a file with bytes outside printable-ASCII lines (non-ASCII, ``\\r``) is read by python-can
  throughout, so every input gives python-can's items and errors. ``.asc`` / ``.blf`` are parsed by python-can (the
  bulk part is the decode).

Memory is bounded by the block size (``BLOCK_BYTES`` of text, ``BLOCK_FRAMES`` messages).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import locale
import math
from collections import deque
from itertools import repeat
from pathlib import Path

import cantools
import numpy as np
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion

from .can_files import FILE_SUFFIXES, READERS, ends_cut, open_reader
from .samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus,
                      fast_constructor)
from .source import CanFrame, Received, Source, SourceError
from .stats import LinkStats
from .validate import (ATTITUDE, ESTIMATE, GYRO, STATUS, TIME_REASONS, VALUE_REASONS, Limits, Validator, jump_us,
                       time_step, value_reasons, window_us)

from numba import njit

_JIT = dict(cache=True, nogil=True)

DBC_PATH = Path(__file__).with_name("gse_payload.dbc")
NODE_MASK = 0xFF  # low id bits: node id (system_id)

#: DBC message name -> the sample type it carries, for every message the decoder takes (the encoder's table too).
SAMPLE_TYPES = {"GSE_GYRO": GyroSample, "GSE_ACS_ATTITUDE": AcsAttitude, "GSE_ESTIMATE": OnboardEstimate,
                "GSE_STATUS": PayloadStatus, "GSE_ACS_STIMULUS": AcsStimulus, "GSE_FILTER_RESET": FilterReset}
#: DBC message name -> the name of the sample type it carries.
SAMPLE_NAME = {name: t.__name__ for name, t in SAMPLE_TYPES.items()}


@functools.lru_cache(maxsize=8)
def load_database(path: str | Path = DBC_PATH) -> cantools.database.can.Database:
    """The payload CAN database (cantools), loaded once per path from the DBC. Treat it as read-only."""
    return cantools.database.load_file(str(path))

#: payload bytes kept per frame in a FrameBlock beyond the longest DBC message (8-byte gathers need no bounds checks)
_PAD = 8

# ================================================================================================================
# Signal layouts
# ================================================================================================================

_FLOAT = {16: np.float16, 32: np.float32, 64: np.float64}
_I64 = 1 << 63
_U64 = 1 << 64


def _padded(P: np.ndarray, length: int) -> np.ndarray:
    """``P`` as a C-contiguous uint8 array at least ``length + 8`` bytes wide (zeros appended)."""
    P = np.asarray(P, dtype=np.uint8)
    if P.ndim != 2:
        raise ValueError("payloads must be an (N, L) uint8 array")
    if P.shape[1] >= length + _PAD and P.flags.c_contiguous:
        return P
    out = np.zeros((P.shape[0], max(P.shape[1], length) + _PAD), dtype=np.uint8)
    out[:, :P.shape[1]] = P
    return out


class SignalLayout:
    """One signal's bit field (for ``_extract``) and conversion: ``values(raw(bits, flt))`` is its column (uint64,
    int64, float64 or object)."""

    __slots__ = ("name", "kind", "length", "little", "bit", "conv", "code")

    def __init__(self, signal) -> None:
        self.name = signal.name
        self.length = n = signal.length
        conv = signal.conversion
        self.kind = "f" if conv.is_float else ("s" if signal.is_signed else "u")
        self.little = signal.byte_order == "little_endian"
        # little-endian: bit index in the payload read as one little-endian integer (LSB first);
        # big-endian: the MSB's position counting from the first byte's MSB (cantools' "network" numbering)
        self.bit = signal.start if self.little else 8 * (signal.start // 8) + 7 - signal.start % 8
        if not 1 <= n <= 64 or (self.kind == "f" and n not in _FLOAT):
            raise NotImplementedError(f"signal {signal.name}: {n}-bit {'float' if conv.is_float else 'int'}")
        # decode_choices=False: a signal with choices scales like its plain conversion
        self.conv = getattr(conv, "_conversion", conv) if conv.choices else conv
        #: ``_extract``'s kind: 0 unsigned bits (float16 too), 1 signed, 2 float32, 3 float64
        self.code = 1 if self.kind == "s" else 2 if self.kind == "f" and n == 32 else 3 if self.kind == "f" \
            and n == 64 else 0

    def raw(self, bits: np.ndarray, flt: np.ndarray) -> np.ndarray:
        """Raw values as bitstruct unpacks them — uint64 (unsigned), int64 (two's complement), float64 (IEEE) —
        from this signal's row of ``_extract``'s outputs."""
        if self.kind == "u":
            return bits
        if self.kind == "s":
            return bits.view(np.int64)
        if self.length == 16:  # float16: its bits (extracted as unsigned), converted here
            with np.errstate(invalid="ignore"):
                return bits.astype(np.uint16).view(np.float16).astype(np.float64)
        return flt

    def range(self) -> tuple[int, int]:
        """Smallest and largest raw integer."""
        n = self.length
        return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if self.kind == "s" else (0, (1 << n) - 1)

    def values(self, raw: np.ndarray) -> np.ndarray:
        """Physical values of the raw values ``raw``: cantools' ``raw * scale + offset`` with its types
        (``conversion.raw_to_scaled``)."""
        conv = self.conv
        if type(conv) is IdentityConversion:
            return raw
        if type(conv) is LinearIntegerConversion and raw.dtype != np.float64:
            exact = self._exact_ints(raw, conv.scale, conv.offset)
            if exact is not None:
                return exact
        elif type(conv) is LinearConversion:
            scale, offset = conv.scale, conv.offset
            if isinstance(scale, (int, float)) and isinstance(offset, (int, float)) and abs(scale) < 1e308 \
                    and abs(offset) < 1e308:
                with np.errstate(over="ignore", invalid="ignore"):  # inf and NaN as Python float arithmetic
                    if raw.dtype == np.float64:  # float * scale + offset (an int scale/offset converts to float)
                        return raw * float(scale) + float(offset)
                    if isinstance(scale, float):  # int * float: the int converts to float first
                        return raw.astype(np.float64) * scale + float(offset)
                    product = self._exact_ints(raw, scale, 0)  # int * int is exact, then + float offset
                    if product is not None:
                        return product.astype(np.float64) + float(offset)
        return np.array([conv.raw_to_scaled(x, False) for x in raw.tolist()], dtype=object)

    def _exact_ints(self, raw, scale: int, offset: int):
        """``raw * scale + offset`` as exact integers (int64 or uint64), or None if the range does not fit."""
        lo, hi = self.range()
        ends = (lo * scale + offset, hi * scale + offset)
        rmin, rmax = min(ends), max(ends)
        if -_I64 <= rmin and rmax < _I64:
            dtype = np.int64
        elif 0 <= rmin and rmax < _U64:
            dtype = np.uint64
        else:
            return None
        # modular uint64 arithmetic is exact whenever the true result is in range (no error on wrap)
        with np.errstate(over="ignore"):
            out = raw.view(np.uint64) * np.uint64(scale % _U64) + np.uint64(offset % _U64)
        return out.view(dtype)


@njit(**_JIT)
def _extract(P, little, bit, length, kind, raw, flt):
    """The bit field of every signal ``k`` in every row of ``P`` (``_padded``): ``bit[k]`` is its bit index in the
    payload read as one little-endian integer (LSB first) if ``little[k]``, else its MSB's position counting from
    the first byte's MSB, ``length[k]`` bits; ``kind[k]`` 0 unsigned and 1 signed (two's complement) into
    ``raw[k]`` (uint64 bits), 2 IEEE float32 and 3 float64 into ``flt[k]`` (float64 values)."""
    u32 = np.empty(1, dtype=np.uint32)
    f32 = u32.view(np.float32)
    u64 = np.empty(1, dtype=np.uint64)
    f64 = u64.view(np.float64)
    one = np.uint64(1)
    for k in range(little.shape[0]):
        n = length[k]
        o = bit[k] // 8
        r = np.uint64(bit[k] % 8)
        for i in range(P.shape[0]):
            v = np.uint64(0)
            if little[k]:
                for j in range(8):
                    v |= np.uint64(P[i, o + j]) << np.uint64(8 * j)
                if r:
                    v >>= r
                    if r + n > 64:
                        v |= np.uint64(P[i, o + 8]) << (np.uint64(64) - r)
                if n < 64:
                    v &= (one << np.uint64(n)) - one
            else:
                for j in range(8):
                    v = (v << np.uint64(8)) | np.uint64(P[i, o + j])
                if r:
                    v <<= r
                    if r + n > 64:
                        v |= np.uint64(P[i, o + 8]) >> (np.uint64(8) - r)
                if n < 64:
                    v >>= np.uint64(64 - n)
            c = kind[k]
            if c == 1 and n < 64 and (v >> np.uint64(n - 1)) & one:
                v |= ~((one << np.uint64(n)) - one)
            if c == 2:
                u32[0] = np.uint32(v)
                flt[k, i] = np.float64(f32[0])
            elif c == 3:
                u64[0] = v
                flt[k, i] = f64[0]
            else:
                raw[k, i] = v


class MessageLayout:
    """A DBC message as columns: ``decode(P)`` for an ``(N, L)`` uint8 array of payloads (zero-padded to ``L``).

    Returns ``(columns, present, ok)``: ``columns[name]`` has a value for every row, ``present[name]`` (bool, N)
    says in which rows cantools would return that signal (its multiplexer branch), ``ok`` (bool, N) is False where
    cantools raises (a multiplexer value the DBC does not define). The length is not checked here.
    """

    def __init__(self, message) -> None:
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        try:
            self._node = self._build(message._codecs)  # noqa: SLF001 - cantools' signal tree (mux branches)
        except (AttributeError, KeyError, TypeError) as e:
            raise NotImplementedError(f"{message.name}: unexpected cantools codec ({e})") from None
        self.signals = [s.name for s in message.signals]
        first: dict = {}  # every signal of the tree once (its first occurrence), for _extract

        def walk(node):
            sigs, muxes = node
            for sl in sigs:
                first.setdefault(sl.name, sl)
            for _, children in muxes:
                for child in children.values():
                    walk(child)

        walk(self._node)
        self._sigs = list(first.values())
        self._spec = tuple(np.array([getattr(sl, a) for sl in self._sigs], dtype=np.int64)
                           for a in ("little", "bit", "length", "code"))

    @classmethod
    def _build(cls, node):
        sigs = [SignalLayout(s) for s in node["signals"]]
        muxes = [(name, {value: cls._build(child) for value, child in by_value.items()})
                 for name, by_value in node["multiplexers"].items()]
        return sigs, muxes

    def decode(self, P: np.ndarray):
        P = _padded(P, self.length)
        n = P.shape[0]
        columns: dict = {}
        present: dict = {}
        ok = np.ones(n, dtype=bool)
        bits = np.empty((len(self._sigs), n), dtype=np.uint64)
        flt = np.empty((len(self._sigs), n), dtype=np.float64)
        _extract(P, *self._spec, bits, flt)  # every signal's bit field in one compiled pass
        for k, sl in enumerate(self._sigs):
            columns[sl.name] = sl.values(sl.raw(bits[k], flt[k]))
        self._decode_node(self._node, P, np.ones(n, dtype=bool), columns, present, ok)
        return columns, present, ok

    def _decode_node(self, node, P, rows, columns, present, ok) -> None:
        sigs, muxes = node
        for s in sigs:
            present[s.name] = present[s.name] | rows if s.name in present else rows
        for name, children in muxes:
            mux = _mux_numbers(columns[name])
            matched = np.zeros_like(rows)
            for value, child in children.items():
                sel = rows & (mux == value)
                matched |= sel
                self._decode_node(child, P, sel, columns, present, ok)
            ok &= ~(rows & ~matched)


def _mux_numbers(col: np.ndarray) -> np.ndarray:
    """``int(value)`` of a multiplexer column (cantools ``_get_mux_number``); rows it cannot convert match nothing."""
    if col.dtype.kind in "iu":
        return col
    if col.dtype == np.float64:
        out = np.full(col.shape, np.nan)
        fin = np.isfinite(col)
        out[fin] = np.trunc(col[fin])
        return out
    return np.array([int(x) for x in col.tolist()], dtype=object)


def message_layouts(database=None) -> dict[int, MessageLayout]:
    """``frame_id -> MessageLayout`` for every message of ``database`` (default: the payload DBC)."""
    db = database or load_database()
    return {m.frame_id: MessageLayout(m) for m in db.messages}


# ================================================================================================================
# Frame blocks and the bulk decoder
# ================================================================================================================

class FrameBlock:
    """``N`` frames as arrays: ``ids`` (int64 arbitration ids), ``extended`` (bool), ``lengths`` (data bytes, int64),
    ``data`` (``(N, W)`` uint8: the first ``W`` data bytes, zero-padded; ``W`` = longest DBC message + 8),
    ``error`` (bool: an error frame the bus or a file reported; None: no error frames)."""

    __slots__ = ("ids", "extended", "lengths", "data", "error")

    def __init__(self, ids, extended, lengths, data, error=None) -> None:
        self.ids = np.asarray(ids, dtype=np.int64)
        self.extended = np.asarray(extended, dtype=bool)
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.data = np.ascontiguousarray(data, dtype=np.uint8)
        self.error = np.zeros(self.ids.shape[0], dtype=bool) if error is None else np.asarray(error, dtype=bool)

    def __len__(self) -> int:
        return self.ids.shape[0]

    @classmethod
    def from_frames(cls, frames, width: int = 64 + _PAD) -> "FrameBlock":
        """A block of ``CanFrame`` objects (data beyond ``width`` bytes is dropped from ``data``, not from
        ``lengths``: such frames are longer than any DBC message and never decoded)."""
        n = len(frames)
        ids = [f.arbitration_id for f in frames]
        ext = [f.is_extended_id for f in frames]
        err = [f.is_error_frame for f in frames]
        datas = [f.data for f in frames]
        lengths = list(map(len, datas))
        buf = b"".join(d[:width].ljust(width, b"\0") for d in datas)
        data = np.frombuffer(buf, dtype=np.uint8).reshape(n, width) if n else np.zeros((0, width), np.uint8)
        return cls(ids, ext, lengths, data, err)

    @staticmethod
    def concat(a: "FrameBlock", b: "FrameBlock") -> "FrameBlock":
        return FrameBlock(np.concatenate([a.ids, b.ids]), np.concatenate([a.extended, b.extended]),
                          np.concatenate([a.lengths, b.lengths]), np.concatenate([a.data, b.data]),
                          np.concatenate([a.error, b.error]))


#: reason codes of a frame's sample: ``validate.VALUE_REASONS`` (0 accepted, 1..4), then the time checks
_REASONS = VALUE_REASONS + TIME_REASONS
_BACKWARDS, _JUMP = 5, 6
_NO_SAMPLE, _IN_PYTHON = -1, -2  # no sample completed; a sample the Validator itself checks
_KIND_DECODED, _KIND_UNKNOWN, _KIND_MALFORMED, _KIND_ERROR = 0, 1, 2, 3


@njit(**_JIT)
def _pair_pass(stream, seq, is_est, part0, carry, has_last_seq, last_seq, pend_row, pend_seq, gap, inc, pair,
               done):
    """The sequence rules over the decoded frames of a block, in order, per stream (one arbitration id): a ``seq``
    step ``d`` with ``1 < d < 128`` loses ``d - 1`` frames (``gap``); the estimate's part 0 waits for the part 1
    with the next ``seq`` (``pair``: the part 0's row; an unpaired part counts in ``inc``). ``done``: the frame
    completes a sample. ``carry`` rows are part 0 frames still pending from the previous block (state only).
    Per-stream state arrays are updated in place; ``pend_row`` holds each stream's pending part 0 at the end."""
    for i in range(stream.shape[0]):
        s = stream[i]
        pair[i] = -1
        if carry[i]:
            pend_row[s] = i
            continue
        q = seq[i]
        if has_last_seq[s]:
            g = (q - last_seq[s] - 1) & 0xFF
            if 0 < g < 127:
                gap[i] = g
        has_last_seq[s] = True
        last_seq[s] = q
        if is_est[i]:
            pr = pend_row[s]
            pend_row[s] = -1
            if part0[i]:
                if pr >= 0:
                    inc[i] = 1
                pend_row[s] = i
                pend_seq[s] = q
                continue
            if pr < 0:
                inc[i] = 1
                continue
            if ((pend_seq[s] + 1) & 0xFF) != q:
                inc[i] = 2
                continue
            pair[i] = pr
        done[i] = True


@njit(**_JIT)
def _time_pass(stream, res, timed, times, has_last_t, last_t, pcount, pprev, jmax, has_win, win, reset_after):
    """The validator's time line (``decoders.validate.time_step``, the one rule) over the samples of a block that
    passed the value checks (``res == 0`` and ``timed``), in order, per stream: ``res`` becomes the time reason
    where the time is refused. ``win``: the reorder window in µs a time may lie behind the newest, if ``has_win``.
    Returns the clock resets."""
    resets = 0
    for i in range(stream.shape[0]):
        if res[i] != 0 or not timed[i]:
            continue
        s = stream[i]
        reason, _, last_t[s], pcount[s], pprev[s], reset = time_step(times[i], has_last_t[s], last_t[s], pcount[s],
                                                                      pprev[s], jmax, has_win, win, reset_after)
        has_last_t[s] = True
        res[i] = reason
        resets += reset
    return resets


_QUAT = ("q1", "q2", "q3", "q4")
_COV3 = tuple(f"cov_{i}" for i in range(6))
_COV6 = tuple(f"cov_{i}" for i in range(21))
_BIAS = ("bias_x", "bias_y", "bias_z")
_RATES = ("rate_0", "rate_1", "rate_2", "rate_3")

#: message -> (``validate`` value-row kind and the row's fields in ``validate.value_row``'s order, has time_us)
_CHECKED = {
    "GSE_GYRO": (GYRO, _RATES + ("temperature_c",), True),
    "GSE_ACS_ATTITUDE": (ATTITUDE, _QUAT + _COV3, True),
    "GSE_ESTIMATE": (ESTIMATE, _QUAT + _BIAS + _COV6, True),
    "GSE_STATUS": (STATUS, ("cpu_load",), True),
    "GSE_ACS_STIMULUS": (ATTITUDE, _QUAT + _COV3, False),
    "GSE_FILTER_RESET": (None, (), False),
}

_Frame = fast_constructor(CanFrame)
_new = object.__new__


def _fill(cls, n: int, *columns) -> list:
    """``n`` objects of the frozen, slotted sample class ``cls`` with its fields (in declaration order) taken from
    ``columns``: the objects ``cls(*row)`` builds (equal, same hash), filled a field at a time through the slots'
    setters (C calls, no Python frame per object)."""
    fields = dataclasses.fields(cls)
    if hasattr(cls, "__post_init__") or not all(f.name in getattr(cls, "__slots__", ()) for f in fields):
        return list(map(cls, *columns))
    objs = list(map(_new, repeat(cls, n)))
    for f, values in zip(fields, columns):
        deque(map(cls.__dict__[f.name].__set__, objs, values), 0)
    return objs


def _build(name: str, get, nodes: list) -> list:
    """Samples of message ``name`` from columns: ``get(signal)`` is that signal's values (a list, one per sample);
    the signals map to the sample's fields as the encoder (``decoders.can``) maps the fields to signals."""
    n = len(nodes)
    if name == "GSE_GYRO":
        return _fill(GyroSample, n, nodes, get("time_us"), get("counter"), zip(*map(get, _RATES)), get("status"),
                     get("temperature_c"))
    if name == "GSE_ACS_ATTITUDE":
        return _fill(AcsAttitude, n, nodes, get("time_us"), get("acs_time_us"), zip(*map(get, _QUAT)),
                     zip(*map(get, _COV3)), get("counter"))
    if name == "GSE_ESTIMATE":
        return _fill(OnboardEstimate, n, nodes, get("time_us"), zip(*map(get, _QUAT)), zip(*map(get, _BIAS)),
                     zip(*map(get, _COV6)), get("gyros_in_use"), get("status"))
    if name == "GSE_STATUS":
        return _fill(PayloadStatus, n, nodes, get("time_us"), get("mode"), get("gyro_count"), get("acs_accepted"),
                     get("acs_rejected"), get("resets"), get("cpu_load"))
    if name == "GSE_ACS_STIMULUS":
        return _fill(AcsStimulus, n, nodes, get("acs_time_us"), zip(*map(get, _QUAT)), zip(*map(get, _COV3)),
                     get("counter"))
    return _fill(FilterReset, n, nodes, get("what"))


class _MsgType:
    """One decoded message type of the decoder: layout, sample type name, whether checks run on columns."""

    def __init__(self, index: int, message) -> None:
        self.index = index
        self.layout = MessageLayout(message)
        self.name = message.name
        self.length = message.length
        self.type_name = SAMPLE_NAME[message.name]
        self.is_est = message.name == "GSE_ESTIMATE"
        self.value_kind, self.fields, self.has_time = _CHECKED[message.name]
        cols, _, _ = self.layout.decode(np.zeros((1, self.length), dtype=np.uint8))
        if cols["seq"].dtype.kind not in "iu" or (self.is_est and cols["part"].dtype.kind not in "iu"):
            raise NotImplementedError(f"{self.name}: seq/part are not integer signals")
        # checks on columns need float64 values and a uint64 time; any other layout (another DBC) is checked by
        # the Validator itself, sample by sample (the same rules)
        self.fast = all(cols[f].dtype == np.float64 for f in self.fields) and (
            not self.has_time or cols["time_us"].dtype == np.uint64)


class BlockResult:
    """What ``CanDecoder.decode`` found in one block, per frame (lists of Python values).

    ``samples[j]``: the sample frame ``j`` completed, or None. ``apply(stats, j)`` adds frame ``j``'s counts to
    ``stats`` (so a source hands out items one at a time with the statistics of that moment); ``apply_all(stats)``
    all frames at once (same result).
    """

    __slots__ = ("samples", "length", "kind", "gap", "inc", "res", "tname", "key", "rej", "_arrays")

    def __init__(self, samples, length, kind, gap, inc, res, tname, key, rej, arrays) -> None:
        self.samples, self.length, self.kind, self.gap, self.inc, self.res = samples, length, kind, gap, inc, res
        self.tname, self.key, self.rej, self._arrays = tname, key, rej, arrays

    def __len__(self) -> int:
        return len(self.samples)

    def apply(self, st: LinkStats, j: int) -> None:
        """Frame ``j``'s counts."""
        n = self.length[j]
        st.bytes_in += n
        k = self.kind[j]
        if k:
            if k == _KIND_UNKNOWN:
                st.unknown_ids += 1
            elif k == _KIND_MALFORMED:
                st.malformed += 1
            else:
                st.crc_failures += 1
            st.bytes_skipped += n
            return
        st.frames_in += 1
        st.bytes_decoded += n
        g = self.gap[j]
        if g:
            st.lost_packets += g
            st.lost_by_stream[self.key[j]] += g
        i = self.inc[j]
        if i:
            st.rejected["incomplete"] += i
        r = self.res[j]
        if r == 0:
            st.counts[self.tname[j]] += 1
        elif r > 0:
            rej = self.rej[j]
            st.rejected[rej[3]] += 1
            st.rejected_by_source[f"{rej[0]}/{rej[1]}"] += 1
            st.rejected_log.append(rej)

    def apply_all(self, st: LinkStats) -> None:
        """Every frame's counts (the same totals, keys and key order as applying them one by one)."""
        length, kind, gap, inc, res, tidx = self._arrays
        if not len(length):
            return
        dec = kind == _KIND_DECODED
        st.bytes_in += int(length.sum())
        st.frames_in += int(dec.sum())
        st.bytes_decoded += int(length[dec].sum())
        st.unknown_ids += int((kind == _KIND_UNKNOWN).sum())
        st.malformed += int((kind == _KIND_MALFORMED).sum())
        st.crc_failures += int((kind == _KIND_ERROR).sum())
        st.bytes_skipped += int(length[~dec].sum())
        for j in np.flatnonzero((gap != 0) | (inc != 0) | (res > 0)).tolist():  # in frame order: key order kept
            g = self.gap[j]
            if g:
                st.lost_packets += g
                st.lost_by_stream[self.key[j]] += g
            if self.inc[j]:
                st.rejected["incomplete"] += self.inc[j]
            if self.res[j] > 0:
                rej = self.rej[j]
                st.rejected[rej[3]] += 1
                st.rejected_by_source[f"{rej[0]}/{rej[1]}"] += 1
                st.rejected_log.append(rej)
        acc = np.flatnonzero(res == 0)
        if acc.size:
            types, first, counts = np.unique(tidx[acc], return_index=True, return_counts=True)
            for t in np.argsort(first, kind="stable").tolist():  # first-occurrence order, as feed inserts keys
                st.counts[self.tname[int(acc[first[t]])]] += int(counts[t])


class BulkCanDecoder:
    """The CAN decoder: frames -> validated samples, with ``stats`` (docs/protocol-can.md, Accounting). Never raises
    on frame content. Every rule runs a block of frames at a time — a file's block, the frames a bus had queued, or
    a single frame:

    - ``decode(block)`` advances the decoder over a ``FrameBlock`` and returns a ``BlockResult`` (counts not yet
      applied, so a source can apply them item by item);
    - ``feed_many(frames)`` gives one sample list per frame, counts applied; ``feed(frame)`` is a block of one;
    - ``flush()`` at the end of a stream: estimates still waiting for their part 1 count as incomplete.

    Signals are decoded per message type as numpy columns (``MessageLayout``, from cantools' layouts of the DBC),
    the ``seq`` gaps and the estimate's pairing are one compiled pass (``_pair_pass``), the value checks
    ``decoders.validate.value_reasons`` on the sample rows, and the validator's time line a second compiled pass
    (``_time_pass``) on the validator's own state.
    """

    def __init__(self, limits: Limits | None = None, *, database=None) -> None:
        self.db = database or load_database()
        self.stats = LinkStats()
        self.validator = Validator(limits or Limits())
        msgs = [m for m in self.db.messages if m.name in SAMPLE_NAME]
        self._types = [_MsgType(i, m) for i, m in enumerate(msgs)]
        self._base = {m.frame_id: i for i, m in enumerate(msgs)}
        self._bases = np.array(sorted(self._base), dtype=np.int64)
        self._base_type = np.array([self._base[b] for b in sorted(self._base)], dtype=np.int64)
        self._type_len = np.array([t.length for t in self._types], dtype=np.int64)
        self._tnames = np.array([t.type_name for t in self._types] + [None], dtype=object)
        self._is_est_t = np.array([t.is_est for t in self._types], dtype=bool)
        self.width = max([t.length for t in self._types], default=0) + _PAD
        self._jmax = np.uint64(jump_us(self.validator.limits))
        w = window_us(self.validator.limits)
        self._has_win, self._win = w >= 0, np.uint64(min(max(w, 0), _U64 - 1))
        self._reset_after = float(self.validator.limits.clock_reset_after)
        # per stream (one arbitration id): index, key, type, node; sequence and pairing state
        self._stream: dict[int, int] = {}
        self._skey: list[str] = []
        self._stype: list[int] = []
        self._has_last_seq = np.zeros(0, dtype=bool)
        self._last_seq = np.zeros(0, dtype=np.int64)
        self._pend_seq = np.zeros(0, dtype=np.int64)
        self._carry: dict[int, tuple[int, bytes]] = {}  # stream -> (arbitration id, data) of a pending part 0

    # ------------------------------------------------------------------ streams
    def _streams_of(self, ids: np.ndarray) -> np.ndarray:
        uniq, inv = np.unique(ids, return_inverse=True)
        idx = np.empty(len(uniq), dtype=np.int64)
        for k, arb in enumerate(uniq.tolist()):
            s = self._stream.get(arb)
            if s is None:
                s = self._stream[arb] = len(self._skey)
                self._skey.append(f"can:0x{arb:08X}")
                self._stype.append(self._base[arb & ~NODE_MASK])
            idx[k] = s
        grow = len(self._skey) - len(self._last_seq)
        if grow > 0:
            self._has_last_seq = np.concatenate([self._has_last_seq, np.zeros(grow, dtype=bool)])
            self._last_seq = np.concatenate([self._last_seq, np.zeros(grow, dtype=np.int64)])
            self._pend_seq = np.concatenate([self._pend_seq, np.zeros(grow, dtype=np.int64)])
        return idx[inv.reshape(-1)]

    # ------------------------------------------------------------------ decode
    def decode(self, block: FrameBlock) -> BlockResult:
        """Decode ``block`` (frames in arrival order) after everything decoded before it. The decoder's state
        (sequence counters, a pending estimate part, the validator) moves to the end of the block; the counts are
        left to ``BlockResult.apply`` / ``apply_all``, so a consumer can add them frame by frame."""
        ncarry = len(self._carry)
        if ncarry:  # part 0 frames waiting for their part 1 go first, as state (not counted again)
            ids, datas = zip(*self._carry.values())
            carry = FrameBlock.from_frames([CanFrame(a, d, True) for a, d in zip(ids, datas)], block.data.shape[1])
            self._carry = {}
            block = FrameBlock.concat(carry, block)
        n = len(block)
        ids, lengths = block.ids, block.lengths
        if block.data.shape[1] < self.width:
            block = FrameBlock(ids, block.extended, lengths, _padded(block.data, self.width - _PAD), block.error)
        # error frame; unknown: a standard id, or a base not in the DBC; malformed: a length other than the DBC's
        base = ids & ~NODE_MASK
        if len(self._bases):
            pos = np.minimum(np.searchsorted(self._bases, base), len(self._bases) - 1)
            known = block.extended & (ids >= 0) & (self._bases[pos] == base) & ~block.error
            tidx = np.where(known, self._base_type[pos], -1)
            len_ok = known & (lengths == self._type_len[np.maximum(tidx, 0)])
        else:
            known = len_ok = np.zeros(n, dtype=bool)
            tidx = np.full(n, -1, dtype=np.int64)
        kind = np.where(known, np.where(len_ok, _KIND_DECODED, _KIND_MALFORMED),
                        np.where(block.error, _KIND_ERROR, _KIND_UNKNOWN)).astype(np.int8)

        # signals per message type (multiplexer values the DBC does not define: malformed)
        seq = np.zeros(n, dtype=np.int64)
        part0 = np.zeros(n, dtype=bool)
        decoded_cols: dict[int, tuple] = {}
        for t in self._types:
            rows = np.flatnonzero(len_ok & (tidx == t.index))
            if not rows.size:
                continue
            cols, present, ok = t.layout.decode(block.data[rows])
            if not ok.all():
                kind[rows[~ok]] = _KIND_MALFORMED
                keep = np.flatnonzero(ok)
                rows = rows[keep]
                cols = {k: v[keep] for k, v in cols.items()}
                present = {k: v[keep] for k, v in present.items()}
            if not rows.size:
                continue
            seq[rows] = cols["seq"].astype(np.int64)
            if t.is_est:
                part0[rows] = cols["part"] == 0
            decoded_cols[t.index] = (rows, cols, present)
        kind[:ncarry] = _KIND_DECODED  # carried frames decoded before
        dec = np.flatnonzero(kind == _KIND_DECODED)

        # the sequence rules over the decoded frames, in order
        m = dec.size
        stream = self._streams_of(ids[dec]) if m else np.zeros(0, dtype=np.int64)
        td = tidx[dec]
        S = len(self._skey)
        pend_row = np.full(S, -1, dtype=np.int64)
        gap = np.zeros(m, dtype=np.int64)
        inc = np.zeros(m, dtype=np.int8)
        pair = np.full(m, -1, dtype=np.int64)
        done = np.zeros(m, dtype=bool)
        carry_mask = np.zeros(m, dtype=bool)
        carry_mask[:ncarry] = True  # the carried rows are the first decoded rows
        if m:
            _pair_pass(stream, seq[dec], self._is_est_t[td], part0[dec], carry_mask, self._has_last_seq,
                       self._last_seq, pend_row, self._pend_seq, gap, inc, pair, done)
        for s in np.flatnonzero(pend_row >= 0).tolist():  # part 0 still pending: carried into the next block
            r = int(dec[pend_row[s]])
            self._carry[s] = (int(ids[r]), block.data[r, :lengths[r]].tobytes())

        # the samples' fields (an estimate's from both parts), value checks, then the time line
        res_f = np.full(n, _NO_SAMPLE, dtype=np.int8)
        pair_f = np.full(n, -1, dtype=np.int64)
        pair_f[dec] = np.where(pair >= 0, dec[np.maximum(pair, 0)], -1)
        done_f = np.zeros(n, dtype=bool)
        done_f[dec] = done
        times = np.zeros(n, dtype=np.uint64)
        timed = np.zeros(n, dtype=bool)
        lim = self.validator.limits
        getters: dict[int, tuple] = {}
        for t in self._types:
            got = decoded_cols.get(t.index)
            if got is None:
                continue
            rows, cols, present = got
            live = rows[done_f[rows]]
            if not live.size:
                continue
            get = self._getter(t, rows, cols, present, live, pair_f)
            getters[t.index] = (live, get)
            if not t.fast:
                res_f[live] = _IN_PYTHON
                continue
            if t.value_kind is None:
                res_f[live] = 0
            else:
                values = np.empty((live.size, len(t.fields)), dtype=np.float64)
                for c, name in enumerate(t.fields):
                    values[:, c] = get(name)
                res_f[live] = value_reasons(t.value_kind, values, lim.gyro_full_scale_rad_s, lim.quaternion_norm_tol)
            if t.has_time:
                times[live] = get("time_us")
                timed[live] = True
        if m:
            has_last_t, last_t, pcount, pprev = self._load_validator(S)
            res = res_f[dec]
            resets = _time_pass(stream, res, timed[dec], times[dec], has_last_t, last_t, pcount, pprev,
                                self._jmax, self._has_win, self._win, self._reset_after)
            res_f[dec] = res
            self.validator.clock_resets += int(resets)
            self._store_validator(has_last_t, last_t, pcount, pprev)

        # sample objects of the accepted frames (and of those the Validator checks); rejection records
        samples: list = [None] * n
        rej: list = [None] * n
        check = self.validator.check
        for t in self._types:
            if t.index not in getters:
                continue
            live, get = getters[t.index]
            r = res_f[live]
            tname = t.type_name
            ok = live[(r == 0) | (r == _IN_PYTHON)]
            if ok.size:
                sub = None if ok.size == live.size else np.searchsorted(live, ok)
                built = _build(t.name, lambda name: get(name, sub).tolist(), (ids[ok] & NODE_MASK).tolist())
                if t.fast:
                    for j, smp in zip(ok.tolist(), built):
                        samples[j] = smp
                else:  # checked by the Validator itself, in frame order (its streams are independent)
                    for j, smp in zip(ok.tolist(), built):
                        reason = check(smp)
                        if reason is None:
                            res_f[j] = 0
                            samples[j] = smp
                        else:
                            res_f[j] = _REASONS.index(reason)
                            rej[j] = (tname, smp.system_id, getattr(smp, "time_us", None), reason)
            bad = live[r > 0]
            if bad.size:  # rejected on the columns: the record only
                sub = np.searchsorted(live, bad)
                tl = get("time_us", sub).tolist() if t.has_time else repeat(None)
                for j, node, tu, code in zip(bad.tolist(), (ids[bad] & NODE_MASK).tolist(), tl,
                                             res_f[bad].tolist()):
                    rej[j] = (tname, node, tu, _REASONS[code])

        # per-frame lists (carried rows dropped)
        sl = slice(ncarry, n)
        gap_f = np.zeros(n, dtype=np.int64)
        gap_f[dec] = gap
        inc_f = np.zeros(n, dtype=np.int8)
        inc_f[dec] = inc
        key_f: list = [None] * n  # stream keys where lost_by_stream needs them
        lossy = gap > 0
        for j, s in zip(dec[lossy].tolist(), stream[lossy].tolist()):
            key_f[j] = self._skey[s]
        tname_f = self._tnames[tidx[sl]].tolist()  # -1 (not decoded): None
        arrays = (lengths[sl], kind[sl], gap_f[sl], inc_f[sl], res_f[sl], tidx[sl])
        return BlockResult(samples[sl], lengths[sl].tolist(), kind[sl].tolist(), gap_f[sl].tolist(),
                           inc_f[sl].tolist(), res_f[sl].tolist(), tname_f, key_f[sl], rej[sl], arrays)

    @staticmethod
    def _getter(t, rows, cols, present, subset, pair_f):
        """``get(signal, sub=None)``: that signal's values (numpy, computed once) for the frames ``subset`` of type
        ``t`` (or for the positions ``sub`` of it); an estimate takes each signal from its part 0 where part 0 has
        it, else from its part 1 (the two parts' signals merged)."""
        where = np.searchsorted(rows, subset)  # position of each frame in the type's columns
        where0 = np.searchsorted(rows, pair_f[subset]) if t.is_est else None
        memo: dict = {}

        def get(name, sub=None):
            v = memo.get(name)
            if v is None:
                col = cols[name]
                v = memo[name] = col[where] if where0 is None else np.where(present[name][where0], col[where0],
                                                                            col[where])
            return v if sub is None else v[sub]

        return get

    def _load_validator(self, S: int):
        """The validator's time line of every fast stream, as arrays (``Validator._last`` / ``_pending``)."""
        has_last = np.zeros(S, dtype=bool)
        last = np.zeros(S, dtype=np.uint64)
        pcount = np.zeros(S, dtype=np.int64)
        prev = np.zeros(S, dtype=np.uint64)
        v = self.validator
        for arb, s in self._stream.items():
            t = self._types[self._stype[s]]
            if not (t.fast and t.has_time):
                continue
            key = (arb & NODE_MASK, t.type_name)
            lt = v._last.get(key)  # noqa: SLF001 - the validator stays the one owner of this state
            if lt is not None:
                has_last[s], last[s] = True, lt
            pend = v._pending.get(key)  # noqa: SLF001
            if pend is not None:
                pcount[s], prev[s] = pend
        return has_last, last, pcount, prev

    def _store_validator(self, has_last, last, pcount, prev) -> None:
        v = self.validator
        hl, lt, pc, pv = has_last.tolist(), last.tolist(), pcount.tolist(), prev.tolist()
        for arb, s in self._stream.items():
            t = self._types[self._stype[s]]
            if not (t.fast and t.has_time):
                continue
            key = (arb & NODE_MASK, t.type_name)
            if hl[s]:
                v._last[key] = lt[s]  # noqa: SLF001
            if pc[s]:
                v._pending[key] = (pc[s], pv[s])  # noqa: SLF001
            else:
                v._pending.pop(key, None)  # noqa: SLF001

    def feed_many(self, frames) -> list[list]:
        """The samples each of ``frames`` (``CanFrame``, in arrival order) completed, one list per frame (0 or 1
        sample); ``stats`` updated."""
        result = self.decode(FrameBlock.from_frames(frames, self.width))
        result.apply_all(self.stats)
        return [[s] if s is not None else [] for s in result.samples]

    def feed(self, frame: CanFrame, rx_time_ns: int = 0) -> list:
        """One frame (a block of one); returns the samples it completed (0 or 1). ``rx_time_ns`` is unused."""
        return self.feed_many([frame])[0]

    def flush(self) -> list:
        """End of stream: estimates still waiting for their second part are counted as incomplete."""
        if self._carry:
            self.stats.rejected["incomplete"] += len(self._carry)
            self._carry = {}
        return []


#: The CAN decoder under its per-frame name (``feed``: a block of one frame).
CanDecoder = BulkCanDecoder


# ================================================================================================================
# candump .log text, a block at a time
# ================================================================================================================

_LINE_SKIP, _LINE_FRAME, _LINE_ERROR, _LINE_OTHER = 0, 1, 2, 3
_POW10 = np.array([10.0 ** k for k in range(23)])  # exact doubles


@njit(**_JIT)
def _hexval(c):
    if 48 <= c <= 57:
        return c - 48
    if 65 <= c <= 70:
        return c - 55
    if 97 <= c <= 102:
        return c - 87
    return -1


@njit(**_JIT)
def _parse_lines(buf, starts, ends, status, ts_num, ts_k, can_id, ext, fd, brs, dlen, data):
    """The canonical candump line ``(D+[.D*]) CHANNEL HEX{1,8}#[#D]HEX* [ RrTt]`` (single spaces, the time's
    digits as an integer below 2**53, ≤ 64 data bytes) as python-can's ``CanutilsLogReader`` reads it; any other
    line is ``_LINE_OTHER`` (read by python-can itself). Empty lines are ``_LINE_SKIP``."""
    for li in range(starts.shape[0]):
        a = starts[li]
        b = ends[li]
        status[li] = 3
        if a == b:
            status[li] = 0
            continue
        p = a
        if buf[p] != 40:  # (
            continue
        p += 1
        num = 0
        nd = 0
        k = 0
        while p < b and 48 <= buf[p] <= 57:
            num = num * 10 + (buf[p] - 48)
            nd += 1
            p += 1
        if nd == 0:
            continue
        if p < b and buf[p] == 46:  # .
            p += 1
            while p < b and 48 <= buf[p] <= 57:
                num = num * 10 + (buf[p] - 48)
                nd += 1
                k += 1
                p += 1
        if nd > 18 or num >= 9007199254740992 or p + 1 >= b or buf[p] != 41 or buf[p + 1] != 32:  # ")" " "; 2**53
            continue
        p += 2
        c0 = p
        while p < b and 33 <= buf[p] <= 126:
            p += 1
        if p == c0 or p >= b or buf[p] != 32:
            continue
        p += 1
        cid = 0
        nh = 0
        while p < b and nh <= 8:
            h = _hexval(buf[p])
            if h < 0:
                break
            cid = cid * 16 + h
            nh += 1
            p += 1
        if nh == 0 or nh > 8 or p >= b or buf[p] != 35:  # #
            continue
        p += 1
        isfd = False
        flags = 0
        if p < b and buf[p] == 35:
            p += 1
            if p >= b or not 48 <= buf[p] <= 57:
                continue
            isfd = True
            flags = buf[p] - 48
            p += 1
        nb = 0
        good = True
        while p + 1 < b:
            h1 = _hexval(buf[p])
            if h1 < 0:
                break
            h2 = _hexval(buf[p + 1])
            if h2 < 0:
                break
            if nb == 64:
                good = False
                break
            data[li, nb] = h1 * 16 + h2
            nb += 1
            p += 2
        if not good:
            continue
        if p != b:
            c = buf[p + 1] if p + 1 < b else 0
            if not (p + 2 == b and buf[p] == 32 and (c == 82 or c == 114 or c == 84 or c == 116)):  # " R" " t" ...
                continue
        ts_num[li] = num
        ts_k[li] = k
        can_id[li] = cid
        ext[li] = nh > 3
        fd[li] = isfd
        brs[li] = (flags & 1) != 0
        dlen[li] = nb
        status[li] = 2 if (cid & 0x20000000) and (cid & 0x80) else 1


def parse_log_block(buf: bytes, width: int = 64 + _PAD):
    """Parse complete candump lines in ``buf`` (split at ``\\n``; the last line may lack it).

    Returns per line: ``status`` (skip / frame / error frame / other), ``ts`` (s, float64: ``num / 10**k``, the
    correctly rounded value ``float()`` gives, both operands being exact doubles), ``can_id`` (the id field as
    written, before the 29-bit mask), ``ext``, ``fd``, ``brs``, ``dlen`` (data bytes) and ``data``
    (``(lines, width)`` uint8), plus line ``starts`` and ``ends`` (byte offsets).
    """
    arr = np.frombuffer(buf, dtype=np.uint8)
    nl = np.flatnonzero(arr == 10)
    ends = nl if (not len(arr) or arr[-1] == 10) else np.append(nl, len(arr))
    starts = np.empty_like(ends)
    if len(ends):
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
    nlines = len(ends)
    status = np.zeros(nlines, dtype=np.int8)
    ts_num = np.zeros(nlines, dtype=np.int64)
    ts_k = np.zeros(nlines, dtype=np.int64)
    can_id = np.zeros(nlines, dtype=np.int64)
    ext = np.zeros(nlines, dtype=bool)
    fd = np.zeros(nlines, dtype=bool)
    brs = np.zeros(nlines, dtype=bool)
    dlen = np.zeros(nlines, dtype=np.int64)
    data = np.zeros((nlines, width), dtype=np.uint8)
    if nlines:
        _parse_lines(arr, starts.astype(np.int64), ends.astype(np.int64), status, ts_num, ts_k, can_id, ext, fd,
                     brs, dlen, data)
    ts = ts_num.astype(np.float64) / _POW10[ts_k]
    return status, ts, can_id, ext, fd, brs, dlen, data, starts, ends


# ================================================================================================================
# The file source
# ================================================================================================================

BLOCK_BYTES = 1 << 20  #: candump text read per block
BLOCK_FRAMES = 8192  #: python-can messages read ahead per block (.asc, .blf, unusual .log)
_EV_MALFORMED, _EV_FAIL = -2, -3  # events of a block: frame index (>= 0, error frames too), or these
#: The frame python-can's candump reader gives for an error-frame line (``Message(is_error_frame=True)``: no id, no
#: data, its default extended id).
ERROR_FRAME = CanFrame(0, b"", True, False, False, True)


def from_message(msg) -> CanFrame:
    """Our CanFrame for a python-can Message."""
    return CanFrame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                    msg.is_error_frame)


def _ascii_locale() -> bool:
    """True if python-can's text encoding (the locale's) reads ASCII bytes as ASCII."""
    try:
        return bytes(range(128)).decode(locale.getpreferredencoding(False)) == "".join(map(chr, range(128)))
    except (LookupError, UnicodeDecodeError):
        return False


def _plain_ascii(path: Path) -> bool:
    """True if the file has only ASCII bytes and no ``\\r`` (lines are then split at ``\\n`` alone, as python-can's
    text reader splits them). Read in blocks."""
    with open(path, "rb") as f:
        while True:
            chunk = f.read(BLOCK_BYTES)
            if not chunk:
                return True
            if b"\r" in chunk or (np.frombuffer(chunk, dtype=np.uint8) >= 0x80).any():
                return False


def _rx_ns(ts: float) -> int | None:
    """The receive time for a message time stamp, or None if the stamp is not a time."""
    if not (isinstance(ts, (int, float)) and math.isfinite(ts) and abs(ts) < 1e11):
        return None
    return int(round(ts * 1e9))


class BulkCanFileSource(Source):
    """A recorded CAN file (``.log``, ``.asc``, ``.blf``) as a source, a block of the file at a time; iteration ends
    at the end of the file. Items are python-can's messages as ``Received`` (receive time: the file's time stamp);
    a time stamp that is not a time and a remote frame count as ``malformed``, error frames are items (the decoder
    counts them as CRC failures). A file that stops parsing part way ends there: ``error`` holds the reason and
    ``stats.malformed`` counts it once. At the end ``truncated`` says whether the file was not read whole (it
    stopped at an ``error``, or it ends in the middle of a record: ``ends_cut``).

    ``.log`` files of printable-ASCII lines are parsed by ``parse_log_block`` (lines it does not recognise by
    python-can's reader, one line each); other ``.log`` files and ``.asc`` / ``.blf`` by python-can's readers.
    ``block_bytes`` (text per block) and ``block_frames`` (python-can messages per block) bound the memory.
    """

    transport = "can"
    is_file = True

    def __init__(self, path: str | Path, limits=None, *, database=None, block_bytes: int = BLOCK_BYTES,
                 block_frames: int = BLOCK_FRAMES) -> None:
        super().__init__()
        self.block_bytes = max(1, int(block_bytes))
        self.block_frames = max(1, int(block_frames))

        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in READERS:
            raise SourceError(f"{path}: not a CAN log (expected {', '.join(FILE_SUFFIXES)})")
        if not self.path.is_file():
            raise SourceError(f"{path}: no such file")
        self.decoder = BulkCanDecoder(limits, database=database)
        self.stats = self.decoder.stats
        self.error: str | None = None
        self.truncated = False
        self._file = None
        self._reader = None
        try:
            if suffix == ".log" and _ascii_locale() and _plain_ascii(self.path):
                self._file = open(self.path, "rb")  # noqa: SIM115 - closed by close()
            else:
                self._reader = open_reader(self.path)
                self._it = iter(self._reader)
        except Exception as e:  # noqa: BLE001 - python-can raises many kinds on a bad header
            raise SourceError(f"{path}: cannot read CAN log: {e}") from None
        self._tail = b""
        self._eof = False
        self._events: list = []
        self._pos = 0
        self._rx: list = []
        self._frames: list | None = []
        self._fields = None
        self._result: BlockResult | None = None
        self._fail: str | None = None

    # ------------------------------------------------------------------ blocks
    def _message_event(self, msg, rx: list, frames: list, events: list) -> None:
        """One python-can message as an event of the block."""
        t = _rx_ns(msg.timestamp)
        if t is None:
            events.append(_EV_MALFORMED)
        elif msg.is_remote_frame and not msg.is_error_frame:
            events.append(_EV_MALFORMED)
        else:
            events.append(len(frames))
            rx.append(t)
            frames.append(from_message(msg))

    def _load_messages(self, rx, frames, events) -> None:
        for _ in range(self.block_frames):
            try:
                msg = next(self._it)
            except StopIteration:
                self._eof = True
                return
            except Exception as e:  # noqa: BLE001 - a corrupt or truncated record ends the file
                self._fail = f"{self.path}: {type(e).__name__}: {e}"
                events.append(_EV_FAIL)
                self._eof = True
                return
            self._message_event(msg, rx, frames, events)

    def _load_text(self, rx, frames, events):
        """Parse the next block of lines; returns its FrameBlock when every frame came from the compiled parser."""
        chunk = self._file.read(self.block_bytes)
        if not chunk:
            self._eof = True
            buf, self._tail = self._tail, b""
        else:
            buf = self._tail + chunk
            cut = buf.rfind(b"\n") + 1
            if cut == 0:  # a line longer than a block: keep reading
                self._tail = buf
                return None
            buf, self._tail = buf[:cut], buf[cut:]
        if not buf:
            return None
        nl = np.flatnonzero(np.frombuffer(buf, dtype=np.uint8) == 10)
        if len(nl) > self.block_frames:  # at most block_frames lines (the data array is lines x width bytes)
            cut = int(nl[self.block_frames - 1]) + 1
            buf, self._tail = buf[:cut], buf[cut:] + self._tail
            self._eof = False
        width = self.decoder.width
        status, ts, can_id, ext, fd, brs, dlen, data, starts, ends = parse_log_block(buf, width)
        err = status == _LINE_ERROR  # an error frame: python-can's Message(is_error_frame=True), ERROR_FRAME
        framed = (status == _LINE_FRAME) | err
        ok_ts = np.abs(ts) < 1e11
        x = ts * 1e9
        big = framed & ok_ts & (x >= 9.2e18)  # beyond int64: Python's int(round())
        rx_a = np.where(framed & ok_ts & ~big, np.rint(x), 0.0).astype(np.int64)
        ids_a = np.where(err, 0, can_id & 0x1FFFFFFF)
        ext, fd, brs, dlen = ext | err, fd & ~err, brs & ~err, np.where(err, 0, dlen)
        blob = data.tobytes()
        if not (status == _LINE_OTHER).any():  # every line parsed: the events at once
            fl = np.flatnonzero(framed & ok_ts)
            code = np.full(len(status), _EV_MALFORMED)
            code[fl] = np.arange(len(fl))
            events += code[status != _LINE_SKIP].tolist()
            rx += rx_a[fl].tolist()
            for j in np.flatnonzero(big[fl]).tolist():
                rx[j] = int(round(ts[fl[j]] * 1e9))
            n_l = dlen[fl].tolist()
            frames.append((ids_a[fl].tolist(), [blob[o:o + n] for o, n in zip((fl * width).tolist(), n_l)],
                           ext[fl].tolist(), fd[fl].tolist(), brs[fl].tolist(), err[fl].tolist()))  # CanFrame fields
            return FrameBlock(ids_a[fl], ext[fl], dlen[fl], data[fl], err[fl])
        # lines python-can reads itself, one by one, in order
        st_l, ok_l, big_l, rx_l = status.tolist(), ok_ts.tolist(), big.tolist(), rx_a.tolist()
        ids_l, ext_l, fd_l, brs_l, dlen_l = ids_a.tolist(), ext.tolist(), fd.tolist(), brs.tolist(), dlen.tolist()
        for li, code in enumerate(st_l):
            if code == _LINE_FRAME or code == _LINE_ERROR:
                if not ok_l[li]:
                    events.append(_EV_MALFORMED)
                    continue
                events.append(len(frames))
                rx.append(int(round(float(ts[li]) * 1e9)) if big_l[li] else rx_l[li])
                o = li * width
                frames.append(ERROR_FRAME if code == _LINE_ERROR else
                              _Frame(ids_l[li], blob[o:o + dlen_l[li]], ext_l[li], fd_l[li], brs_l[li], False))
            elif code == _LINE_OTHER:
                try:
                    msgs = list(READERS[".log"](io.StringIO(buf[starts[li]:ends[li] + 1].decode("ascii"))))
                except Exception as e:  # noqa: BLE001 - the reference ends the file at this line
                    self._fail = f"{self.path}: {type(e).__name__}: {e}"
                    events.append(_EV_FAIL)
                    self._eof = True
                    break
                for msg in msgs:
                    self._message_event(msg, rx, frames, events)
        return None  # frames from python-can among them: the block is made from the frames

    def _load(self) -> bool:
        """Read and decode the next block; False at the end of the file."""
        while True:
            if self._eof:
                return False
            rx: list = []
            frames: list = []
            events: list = []
            block = parsed = None
            if self._file is not None:
                parsed = self._load_text(rx, frames, events)
            else:
                self._load_messages(rx, frames, events)
            if not events:
                continue
            block = parsed if parsed is not None else FrameBlock.from_frames(frames, self.decoder.width)
            self._result = self.decoder.decode(block)
            self._rx = rx
            if parsed is not None:  # the parser's field lists: frames are made as they are read
                self._frames, self._fields = None, frames[0]
            else:
                self._frames, self._fields = frames, None
            self._events = events
            self._pos = 0
            return True

    # ------------------------------------------------------------------ Source
    def read(self, timeout: float | None = None) -> Received | None:
        st = self.stats
        while not self._stopped:
            pos = self._pos
            if pos >= len(self._events):
                if not self._load():
                    self._finish()
                    return None
                continue
            self._pos = pos + 1
            e = self._events[pos]
            if e >= 0:  # items are made as they are read: they die young, as the reference's do
                res = self._result
                res.apply(st, e)
                smp = res.samples[e]
                if self._fields is None:
                    frame = self._frames[e]
                else:
                    ids, datas, ext, fd, brs, err = self._fields
                    frame = _Frame(ids[e], datas[e], ext[e], fd[e], brs[e], err[e])
                return Received(self._rx[e], "can", frame, [] if smp is None else [smp])
            if e == _EV_MALFORMED:
                st.malformed += 1
            else:
                self.error = self._fail
                st.malformed += 1
                self._finish()
                return None
        return None

    def _finish(self) -> None:
        self.truncated = self.error is not None or ends_cut(self.path, self._reader)
        self.decoder.flush()
        self.close()

    def close(self) -> None:
        if not getattr(self, "_closed", False):
            self._closed = True
            if self._file is not None:
                self._file.close()
            if self._reader is not None:
                self._reader.stop()
        super().close()
