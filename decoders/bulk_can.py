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
  ``.log`` text is parsed a block at a time by one compiled parser (``parse_log_block``), the only candump reader
  in the package: it takes every line python-can's ``CanutilsLogReader`` takes, with the same frame (the oracle in
  the tests), line by line — lines end at ``\\n``, ``\\r\\n`` or ``\\r``, each is UTF-8 on its own, a blank line is
  skipped, a line python-can would reject (or not UTF-8) is a bad line: ``malformed``, and the next line is read.
  ``.asc`` / ``.blf`` are parsed by python-can (the bulk part is the decode).

Memory is bounded by the block size (``BLOCK_BYTES`` of text, ``BLOCK_FRAMES`` messages).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from collections import deque
from itertools import repeat
from pathlib import Path

import cantools
import numpy as np
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion

from .can_files import FILE_SUFFIXES, READERS, ends_cut, open_reader
from .samples import (KIND, AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus,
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
#: Sample kind code (``decoders.samples.KIND``) by type name: a rejection record's kind
_KIND_OF_NAME = {c.__name__: k for c, k in KIND.items()}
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

    def apply_all(self, st: LinkStats, lo: int = 0, hi: int | None = None, log: bool = True) -> None:
        """Every frame's counts (the same totals, keys and key order as applying them one by one); with ``lo``,
        ``hi``: frames ``lo..hi-1``; ``log``: the rejections' ``rejected_log`` entries too (not when the block
        station took the frames: it acted on their rejections itself)."""
        length, kind, gap, inc, res, tidx = (a[lo:hi] for a in self._arrays)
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
        for j in (np.flatnonzero((gap != 0) | (inc != 0) | (res > 0)) + lo).tolist():  # frame order: key order kept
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
                if log:
                    st.rejected_log.append(rej)
        acc = np.flatnonzero(res == 0)
        if acc.size:
            types, first, counts = np.unique(tidx[acc], return_index=True, return_counts=True)
            for t in np.argsort(first, kind="stable").tolist():  # first-occurrence order, as feed inserts keys
                st.counts[self.tname[lo + int(acc[first[t]])]] += int(counts[t])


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

#: A line's status (``LogLines.status``): blank (skipped), a frame, an error frame, a remote frame, a bad line.
LINE_SKIP, LINE_FRAME, LINE_ERROR, LINE_REMOTE, LINE_BAD = 0, 1, 2, 3, 4
#: What ``_parse_lines`` leaves to Python's own number rules: a time stamp not of the form ``D+[.D*]`` / ``.D+``
#: (below 2**53, at most 18 digits) is read by ``float()``, a remote frame's DLC is checked by ``int()``.
_DEFER_TS, _DEFER_DLC = 1, 2
_POW10 = np.array([10.0 ** k for k in range(23)])  # exact doubles
#: Bytes that stand for a non-ASCII character in a line's ASCII form (``_ascii_form``; never in an ASCII line):
#: a digit that is not decimal (``str.isdigit()`` but not ``isdecimal()``), and any other character.
_DIGIT_CHAR, _OTHER_CHAR = 0x82, 0x80


class _AsciiForm(dict):
    """``str.translate`` table: a character as the compiled parser reads it, one byte each. ASCII stays; a decimal
    digit becomes its ASCII digit (``int()`` and ``float()`` read it as that digit); a white-space character a tab
    (``split()`` / ``strip()`` take it as white space; only an ASCII space counts before a final ``R`` / ``T``);
    a digit that is not decimal ``_DIGIT_CHAR`` (a channel of digits must be decimal); any other character
    ``_OTHER_CHAR``. Filled as characters are met."""

    def __missing__(self, code: int) -> int:
        ch = chr(code)
        v = code if code < 128 else 48 + int(ch) if ch.isdecimal() else 9 if ch.isspace() else \
            _DIGIT_CHAR if ch.isdigit() else _OTHER_CHAR
        self[code] = v
        return v


_ASCII_FORM = _AsciiForm()


def _ascii_line(raw: bytes) -> bytes:
    """A line with non-ASCII bytes in its ASCII form: UTF-8 decoded, one byte per character (``_AsciiForm``); a
    line that is not UTF-8 is a bad line (one ``_OTHER_CHAR``)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return bytes([_OTHER_CHAR])
    return text.translate(_ASCII_FORM).encode("latin-1")


def _ascii_form(buf: bytes) -> bytes:
    """``buf`` with each line that holds a non-ASCII byte replaced by its ``_ascii_line`` (lines end at ``\\n`` or
    ``\\r``, which no UTF-8 sequence contains)."""
    hi = np.flatnonzero(np.frombuffer(buf, dtype=np.uint8) >= 0x80)
    out = []
    pos = i = 0
    n = len(buf)
    while i < len(hi):
        p = int(hi[i])
        a = max(buf.rfind(b"\n", pos, p), buf.rfind(b"\r", pos, p), pos - 1) + 1
        e = min((x for x in (buf.find(b"\n", p), buf.find(b"\r", p)) if x >= 0), default=n)
        out += (buf[pos:a], _ascii_line(buf[a:e]))
        pos = e
        i = int(np.searchsorted(hi, e))
    out.append(buf[pos:])
    return b"".join(out)


def _line_ends(buf: bytes) -> np.ndarray:
    """Offsets of the line ends in ``buf``: every ``\\n`` and ``\\r`` (a ``\\r\\n`` also ends an empty line, which
    is skipped as blank lines are)."""
    arr = np.frombuffer(buf, dtype=np.uint8)
    return np.flatnonzero((arr == 10) | (arr == 13) if b"\r" in buf else arr == 10)


#: A byte's hex digit value, -1 if none.
_HEX = np.full(256, -1, dtype=np.int64)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _HEX[bytes([_c]).upper()[0]] = _i
#: ``str.isspace()`` of a byte of a line (ASCII white space; non-ASCII white space is a tab in the ASCII form).
_SPACE = np.zeros(256, dtype=np.bool_)
_SPACE[[9, 10, 11, 12, 13, 28, 29, 30, 31, 32]] = True


@njit(**_JIT)
def _parse_lines(buf, starts, ends, max_digits, status, defer, spans, ts_num, ts_k, can_id, ext, fd, brs, esi,
                 dlen, doff, data, flat, chan):
    """Every line ``buf[starts[i]:ends[i]]`` as python-can's ``CanutilsLogReader`` reads it, in its steps:

    ``line.strip()`` empty: skipped. Fields ``split()`` at white space: four if the line ends in an ASCII space
    and ``R``/``r``/``T``/``t``, else three; the time stamp ``float(field[1:-1])``; the channel (a digit string
    must be decimal, and within ``int()``'s ``max_digits``); the frame ``ID#DATA``: ``int(ID, 16)`` (sign, ``0x``,
    underscores), extended if ``ID`` has more than 3 characters; ``DATA`` ``#F...`` for FD (``F`` one decimal
    digit: bit 0 BRS, bit 1 ESI), then ``R[DLC]`` (remote) or bytes ``int(DATA[i:i+2], 16)`` in 0..255 (the last
    may be one character); an id with bits 29 and 7 set (two's complement, as Python's ``&``) is an error frame
    (id 0, extended, no data). Anything else raises in python-can: a bad line. Time stamps outside the fast
    digits form and remote DLCs are left to Python (``defer``, ``spans``: their text). Data bytes go to ``flat``
    (from ``doff``) and the first ``data.shape[1]`` to ``data``. Returns the bytes used in ``flat``."""
    width = data.shape[1]
    fo = 0
    for li in range(starts.shape[0]):
        a = starts[li]
        b = ends[li]
        while a < b and _SPACE[buf[a]]:
            a += 1
        while b > a and _SPACE[buf[b - 1]]:
            b -= 1
        if a == b:
            continue  # LINE_SKIP
        status[li] = 4
        # field 1, the time stamp: float(field[1:-1])
        p = a
        while p < b and not _SPACE[buf[p]]:
            p += 1
        q = a + 1
        e = p - 1
        if e <= q:
            continue  # float("")
        num = 0
        nd = 0
        k = 0
        while q < e and 48 <= buf[q] <= 57:
            num = num * 10 + (buf[q] - 48)
            nd += 1
            q += 1
        if q < e and buf[q] == 46:  # .
            q += 1
            while q < e and 48 <= buf[q] <= 57:
                num = num * 10 + (buf[q] - 48)
                nd += 1
                k += 1
                q += 1
        flags = 0
        if not (q == e and 1 <= nd <= 18 and num < 9007199254740992):  # 2**53
            flags = 1
            spans[li, 0] = a + 1
            spans[li, 1] = e
        # field 2, the channel: str.isdigit() then int()
        while p < b and _SPACE[buf[p]]:
            p += 1
        c0 = p
        digits = True
        odd = False
        while p < b and not _SPACE[buf[p]]:
            x = buf[p]
            if x == 0x82:
                odd = True
            elif not 48 <= x <= 57:
                digits = False
            p += 1
        if p == c0 or (digits and (odd or (max_digits > 0 and p - c0 > max_digits))):
            continue
        chan[li, 0] = c0
        chan[li, 1] = p
        # field 3, the frame: ID#DATA, ID by int(ID, 16)
        while p < b and _SPACE[buf[p]]:
            p += 1
        f0 = p
        neg = False
        if p < b and (buf[p] == 43 or buf[p] == 45):  # + -
            neg = buf[p] == 45
            p += 1
        if p + 1 < b and buf[p] == 48 and (buf[p + 1] | 32) == 120:  # 0x 0X, then one underscore allowed
            p += 2
            if p < b and buf[p] == 95:
                p += 1
        if p < b and buf[p] == 95:
            continue
        v = 0
        nh = 0
        under = False
        good = True
        while p < b:
            x = buf[p]
            if x == 35:  # #
                break
            if x == 95:  # _
                if under:
                    good = False
                    break
                under = True
            else:
                hv = _HEX[x]
                if hv < 0:  # not a hex digit, or the field ends without a "#"
                    good = False
                    break
                v = ((v << 4) | hv) & 0xFFFFFFFF
                nh += 1
                under = False
            p += 1
        if not good or p == b or under or nh == 0:
            continue
        if neg:
            v = (0x100000000 - v) & 0xFFFFFFFF
        isext = p - f0 > 3
        p += 1
        # DATA: [#F] then R[DLC] or the bytes
        isfd = False
        fdf = 0
        if p < b and buf[p] == 35:  # ##F
            if p + 1 >= b or not 48 <= buf[p + 1] <= 57:
                continue
            isfd = True
            fdf = buf[p + 1] - 48
            p += 2
        remote = p < b and (buf[p] | 32) == 114  # R r
        nb = 0
        if remote:
            p += 1
            d0 = p
            while p < b and not _SPACE[buf[p]]:
                p += 1
            if p > d0:
                flags |= 2
                spans[li, 2] = d0
                spans[li, 3] = p
        else:
            while p < b:
                h1 = _HEX[buf[p]]
                h2 = _HEX[buf[p + 1]] if p + 1 < b else -1
                if h1 >= 0 and h2 >= 0:
                    val = h1 * 16 + h2
                    p += 2
                else:
                    x = buf[p]
                    if _SPACE[x]:
                        break  # the end of the field
                    if p + 1 < b and not _SPACE[buf[p + 1]]:  # a pair: "+h" or "-0" are bytes too
                        y = buf[p + 1]
                        if x == 43 and h2 >= 0:
                            val = h2
                        elif x == 45 and y == 48:
                            val = 0
                        else:
                            good = False
                            break
                        p += 2
                    elif h1 >= 0:  # the field's last character
                        val = h1
                        p += 1
                    else:
                        good = False
                        break
                flat[fo + nb] = val
                if nb < width:
                    data[li, nb] = val
                nb += 1
            if not good:
                continue
        # field 4 if the line ends in " R" / " T" (python-can's is_rx), else none
        while p < b and _SPACE[buf[p]]:
            p += 1
        if p < b:
            last = buf[b - 1] | 32
            if not (p == b - 1 and buf[b - 2] == 32 and (last == 114 or last == 116)):
                continue
        elif b - a >= 2 and buf[b - 2] == 32 and ((buf[b - 1] | 32) == 114 or (buf[b - 1] | 32) == 116):
            continue  # three fields, but python-can splits four
        defer[li] = flags
        ts_num[li] = num
        ts_k[li] = k
        if (v & 0x20000000) and (v & 0x80):  # Message(is_error_frame=True)
            status[li] = 2
            ext[li] = True
            for j in range(min(nb, width)):
                data[li, j] = 0
            continue
        status[li] = 3 if remote else 1
        can_id[li] = v & 0x1FFFFFFF
        ext[li] = isext
        fd[li] = isfd
        brs[li] = (fdf & 1) != 0
        esi[li] = (fdf & 2) != 0
        dlen[li] = nb
        doff[li] = fo
        fo += nb
    return fo


@dataclasses.dataclass
class LogLines:
    """``parse_log_block``'s result, one entry per line: ``status`` (``LINE_*``), and for a frame (``LINE_FRAME``,
    ``LINE_ERROR``, ``LINE_REMOTE``) python-can's message fields: ``ts`` (s, float64), ``can_id`` (29 bits),
    ``ext``, ``fd``, ``brs``, ``esi``, ``dlen`` (data bytes) at ``blob[doff:doff + dlen]``, ``data`` (``(lines,
    width)`` uint8: the first ``width`` bytes, zero-padded), ``chan`` (the channel field's offsets in ``text``, the
    lines as parsed: ``buf`` with each non-ASCII line in its ASCII form)."""

    status: np.ndarray
    ts: np.ndarray
    can_id: np.ndarray
    ext: np.ndarray
    fd: np.ndarray
    brs: np.ndarray
    esi: np.ndarray
    dlen: np.ndarray
    doff: np.ndarray
    data: np.ndarray
    blob: bytes
    chan: np.ndarray
    text: bytes


def parse_log_block(buf: bytes, width: int = 64 + _PAD) -> LogLines:
    """Parse the candump lines in ``buf`` (each ended by ``\\n``, ``\\r\\n`` or ``\\r``; the last may lack it) as
    python-can's ``CanutilsLogReader`` reads each on its own (``_parse_lines``), the time stamps as ``float()``
    gives them (``num / 10**k`` of the digits, correctly rounded as both operands are exact doubles; any other
    form by ``float()`` itself). A line is UTF-8 text: one that is not is a bad line, like one python-can rejects.
    """
    text = buf if buf.isascii() else _ascii_form(buf)
    arr = np.frombuffer(text, dtype=np.uint8)
    ends = _line_ends(text)
    if len(arr) and arr[-1] != 10 and arr[-1] != 13:
        ends = np.append(ends, len(arr))
    starts = np.zeros_like(ends)
    starts[1:] = ends[:-1] + 1
    n = len(ends)
    status = np.zeros(n, dtype=np.int8)
    defer = np.zeros(n, dtype=np.int8)
    spans = np.zeros((n, 4), dtype=np.int64)
    ts_num = np.zeros(n, dtype=np.int64)
    ts_k = np.zeros(n, dtype=np.int64)
    can_id = np.zeros(n, dtype=np.int64)
    ext = np.zeros(n, dtype=bool)
    fd = np.zeros(n, dtype=bool)
    brs = np.zeros(n, dtype=bool)
    esi = np.zeros(n, dtype=bool)
    dlen = np.zeros(n, dtype=np.int64)
    doff = np.zeros(n, dtype=np.int64)
    data = np.zeros((n, width), dtype=np.uint8)
    flat = np.empty(len(arr), dtype=np.uint8)
    chan = np.zeros((n, 2), dtype=np.int64)
    used = 0
    if n:
        used = _parse_lines(arr, starts, ends, sys.get_int_max_str_digits(), status, defer, spans, ts_num, ts_k,
                            can_id, ext, fd, brs, esi, dlen, doff, data, flat, chan)
    ts = ts_num.astype(np.float64) / _POW10[ts_k]
    for li in np.flatnonzero(defer).tolist():  # Python's own number rules (a rare form)
        a, b, c, e = spans[li].tolist()
        try:
            if defer[li] & _DEFER_TS:
                ts[li] = float(text[a:b])
            if defer[li] & _DEFER_DLC:
                int(text[c:e])
        except ValueError:
            status[li] = LINE_BAD
    return LogLines(status, ts, can_id, ext, fd, brs, esi, dlen, doff, data, flat[:used].tobytes(), chan, text)


# ================================================================================================================
# The file source
# ================================================================================================================

BLOCK_BYTES = 1 << 20  #: candump text read per block
BLOCK_FRAMES = 8192  #: lines (.log) or python-can messages (.asc, .blf) per block
EV_MALFORMED, EV_FAIL = -2, -3  # events of a block: frame index (>= 0, error frames too), or these


def from_message(msg) -> CanFrame:
    """Our CanFrame for a python-can Message."""
    return CanFrame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                    msg.is_error_frame)


def _rx_ns(ts: float) -> int | None:
    """The receive time for a message time stamp, or None if the stamp is not a time."""
    if not (isinstance(ts, (int, float)) and math.isfinite(ts) and abs(ts) < 1e11):
        return None
    return int(round(ts * 1e9))


class CanSampleBlock:
    """One decoded block of a CAN source as columns, for ``gse.station.block_station`` (the CAN counterpart of
    ``decoders.bulk_sources.SampleBlock``). Items are the block's frames, in order; per item ``k``: ``rx_ns``
    (receive time, ns; −1 where it does not fit in int64), ``kind`` (the sample's kind code, ``decoders.samples.KIND``;
    ``NO_SAMPLE`` for a frame that completed no sample; −1 otherwise: one not newer than the last of its stream, a
    type the block station does not model, a rejection without a payload time), ``sysid``, ``row`` (its index among
    the items of its kind), ``samples[k]`` (the sample it completed, or None), ``rejected_code[k]`` (the
    ``VALUE_REASONS + TIME_REASONS`` code of a sample the decoder rejected, its kind and time those of the rejection
    record; 0: none), ``frame(k)``, and the link counters after it (``frames_in``, ``lost``, ``crc``,
    ``malformed``). The samples were validated when the block was decoded (``validated``): the station does not
    check them again."""

    transport = "can"
    raw_topic = "/raw/can"
    signed = False
    validated = True

    def __init__(self, src: "BulkCanFileSource", items: list, base: LinkStats) -> None:
        from .bulk_sources import NO_SAMPLE

        res = src._result
        self.source = src
        self._columns = None
        self.items = items  # (event position, frame index) of each item
        n = self.n = len(items)
        frames = [e for _, e in items]
        self.samples = [res.samples[e] for e in frames]
        rx = [src._rx[e] for e in frames]
        self.rx_ns = np.array([t if 0 <= t < (1 << 63) else -1 for t in rx], np.int64)
        kind = np.full(n, NO_SAMPLE, np.int64)
        sysid = np.zeros(n, np.int64)
        self.rejected_code = np.zeros(n, np.int64)
        self.rejected_time = np.zeros(n, np.int64)
        newest = src._newest
        for k, (smp, e) in enumerate(zip(self.samples, frames)):
            if res.res[e] > 0:  # rejected: the station counts it (an invalid estimate is its input)
                name, sid, t, _ = res.rej[e]
                c = _KIND_OF_NAME.get(name)
                if c is None or not isinstance(t, int) or not 0 <= t < (1 << 62):
                    kind[k] = -1
                else:
                    kind[k], sysid[k] = c, sid
                    self.rejected_code[k], self.rejected_time[k] = res.res[e], t
            elif smp is not None:
                c = KIND.get(type(smp))
                key = (smp.system_id, type(smp))
                t = smp.time_us
                if c is None or (key in newest and t <= newest[key]):
                    kind[k] = -1
                else:
                    kind[k] = c
                    sysid[k] = smp.system_id
                if key not in newest or t > newest[key]:
                    newest[key] = t
        self.kind, self.sysid = kind, sysid
        row = np.zeros(n, np.int64)
        for c in range(len(KIND)):
            idx = np.flatnonzero(kind == c)
            row[idx] = np.arange(len(idx))
        self.row = row
        # the link counters after each item, from the counters at the block's start
        fin = lost = crc = mal = 0
        cols = np.zeros((n, 4), np.int64)
        ev = src._events
        pos = src._pos
        for k, (p, e) in enumerate(items):
            for q in range(pos, p):  # malformed lines before the item
                if ev[q] < 0:
                    mal += 1
            pos = p + 1
            kd = res.kind[e]
            if kd == _KIND_DECODED:
                fin += 1
                lost += res.gap[e]
            elif kd == _KIND_MALFORMED:
                mal += 1
            elif kd == _KIND_ERROR:
                crc += 1
            cols[k] = fin, lost, crc, mal
        self.frames_in = base.frames_in + cols[:, 0]
        self.lost = base.lost_packets + cols[:, 1]
        self.crc = base.crc_failures + cols[:, 2]
        self.malformed = base.malformed + cols[:, 3]

    def frame(self, k: int) -> CanFrame:
        """Item ``k``'s frame."""
        return self.source._frame(self.items[k][1])

    def frame_columns(self):
        """The items' frames as columns: ``(ids, extended, fd, bitrate_switch, error, data, starts, ends)`` —
        int64 arrays, and the data bytes of frame k at ``data[starts[k]:ends[k]]`` (uint8)."""
        if self._columns is not None:
            return self._columns
        src = self.source
        idx = [e for _, e in self.items]
        if src._fields is not None:  # the candump parser's columns
            ids, datas, ext, fd, brs, err = src._fields
            cols = [np.asarray(c, np.int64)[idx] if len(idx) else np.zeros(0, np.int64) for c in (ids, ext, fd, brs, err)]
            data = [datas[e] for e in idx]
        else:
            fr = [src._frames[e] for e in idx]
            cols = [np.array([getattr(f, a) for f in fr], np.int64) for a in
                    ("arbitration_id", "is_extended_id", "is_fd", "bitrate_switch", "is_error_frame")]
            data = [f.data for f in fr]
        ends = np.cumsum(np.fromiter(map(len, data), np.int64, len(data)))
        starts = ends - np.fromiter(map(len, data), np.int64, len(data))
        self._columns = (*cols, np.frombuffer(b"".join(map(bytes, data)), np.uint8), starts, ends)
        return self._columns

    def first_sample(self) -> tuple[int, int] | None:
        """(receive time ns, payload time µs) of the block's first sample, or None (a HIL stimulus's anchor)."""
        for t, smp in zip(self.rx_ns.tolist(), self.samples):
            if smp is not None and getattr(smp, "time_us", None) is not None:
                return t, smp.time_us
        return None


class CanItems:
    """What the CAN sources share: the current decoded block (``_result``; ``_events``: per event the frame index,
    or ``EV_MALFORMED`` / ``EV_FAIL``; ``_rx``: receive time per frame; ``_frames`` or the parser's ``_fields``)
    handed out one frame at a time (``read``) or as a ``CanSampleBlock`` (``next_block``, for the block station).
    A source provides ``_next(timeout)`` (decode the next block; False at the end or on a timeout) and
    ``_failed()`` (an ``EV_FAIL`` event: the file ends there)."""

    def _init_items(self) -> None:
        self._events: list = []
        self._pos = 0
        self._rx: list = []
        self._frames: list | None = []
        self._fields = None
        self._result: BlockResult | None = None
        self._block: CanSampleBlock | None = None
        self._k = 0
        self._newest: dict = {}  # (system_id, type) -> the newest payload time of its accepted samples in blocks
        self._stats_ahead: list | None = None  # stats_at's: [source position, event reached, its LinkStats]

    def _failed(self) -> None:  # pragma: no cover - a bus has no such event
        pass

    # ------------------------------------------------------------------ the block path
    def next_block(self, timeout: float | None = None) -> CanSampleBlock | None:
        """The next decoded block as columns (``CanSampleBlock``; None at the end of the file), for
        ``gse.station.block_station``: the station takes its items with ``commit_block`` or one by one with
        ``read()``, the same items either way. Only between blocks."""
        if self._block is not None and self.block_pos < self._block.n:
            raise RuntimeError("next_block between blocks only")
        st = self.stats
        while not self._stopped:
            while self._pos < len(self._events):  # what is left of the last block: malformed lines, an end
                e = self._events[self._pos]
                self._pos += 1
                st.malformed += 1
                if e != EV_MALFORMED:
                    self._failed()
                    return None
            if not self._next(timeout):
                return None
            items = [(p, e) for p, e in enumerate(self._events) if e >= 0]
            self._block = CanSampleBlock(self, items, st)
            self._k = 0
            return self._block
        return None

    @property
    def unread(self) -> int:
        """Frames of the current block not handed out yet (a live run processes them before it ends)."""
        return sum(1 for e in self._events[self._pos:] if e >= 0)

    @property
    def block_pos(self) -> int:
        """The next item of the current block that ``read()`` would return."""
        return self._k if self._block is not None else 0

    def commit_block(self, start: int, end: int, counts: dict, rejected=()) -> None:
        """The station took items ``start..end-1`` of the current block (``start`` = ``block_pos``): their counts
        (and the malformed lines before them) are applied as ``read()`` would have. (``rejected`` is empty: the
        decoder validated the block, its rejections are in its counts.)"""
        blk = self._block
        stop = blk.items[end - 1][0] + 1
        self._result.apply_all(self.stats, blk.items[start][1], blk.items[end - 1][1] + 1, log=False)  # in order
        self.stats.malformed += (stop - self._pos) - (end - start)  # the other events: malformed lines
        self._pos = stop
        self._k = end

    def stats_at(self, k: int, counts: dict, start: int = 0, rejected=None) -> dict:
        """``stats.as_dict()`` as it will be after item ``k`` of the current block (the source at ``block_pos``).
        Asked for increasing ``k`` (the link records of a kernel run), each call carries on from the last.
        (``rejected`` is empty, as for ``commit_block``.)"""
        import copy

        stop = self._block.items[k][0] + 1
        c = self._stats_ahead
        if c is None or c[0] != self._pos or c[1] > stop:
            c = [self._pos, self._pos, copy.deepcopy(self.stats)]
        st, res, ev = c[2], self._result, self._events
        for p in range(c[1], stop):
            e = ev[p]
            if e >= 0:
                res.apply(st, e)
            else:
                st.malformed += 1
        c[1] = stop
        self._stats_ahead = c
        return st.as_dict()

    def _frame(self, e: int) -> CanFrame:
        if self._fields is None:
            return self._frames[e]
        ids, datas, ext, fd, brs, err = self._fields
        return _Frame(ids[e], datas[e], ext[e], fd[e], brs[e], err[e])

    # ------------------------------------------------------------------ Source
    def read(self, timeout: float | None = None) -> Received | None:
        st = self.stats
        while not self._stopped:
            pos = self._pos
            if pos >= len(self._events):
                if not self._next(timeout):
                    return None
                continue
            self._pos = pos + 1
            e = self._events[pos]
            if e >= 0:  # items are made as they are read: they die young, as the reference's do
                res = self._result
                res.apply(st, e)
                smp = res.samples[e]
                if self._block is not None:
                    self._k += 1
                return Received(self._rx[e], "can", self._frame(e), [] if smp is None else [smp])
            st.malformed += 1
            if e != EV_MALFORMED:
                self._failed()
                return None
        return None



class BulkCanFileSource(CanItems, Source):
    """A recorded CAN file (``.log``, ``.asc``, ``.blf``) as a source, a block of the file at a time; iteration ends
    at the end of the file. Items are the file's frames as ``Received`` (receive time: the file's time stamp);
    a time stamp that is not a time and a remote frame count as ``malformed``, error frames are items (the decoder
    counts them as CRC failures). At the end ``truncated`` says whether the file was not read whole (it stopped at
    an ``error``, or it ends in the middle of a record: ``ends_cut``).

    ``.log`` text is parsed by ``parse_log_block`` alone, a line at a time as python-can's ``CanutilsLogReader``
    reads it: a blank line is skipped, a line python-can would reject (or that is not UTF-8) counts once as
    ``malformed`` and reading goes on at the next line, so a ``.log`` never ends at an ``error``. ``.asc`` /
    ``.blf`` are read by python-can's readers: one that stops part way ends the file there (``error`` holds the
    reason, ``stats.malformed`` counts it once). ``block_bytes`` (text per block) and ``block_frames`` (lines or
    python-can messages per block) bound the memory.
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
            if suffix == ".log":
                self._file = open(self.path, "rb")  # noqa: SIM115 - closed by close()
            else:
                self._reader = open_reader(self.path)
                self._it = iter(self._reader)
        except Exception as e:  # noqa: BLE001 - python-can raises many kinds on a bad header
            raise SourceError(f"{path}: cannot read CAN log: {e}") from None
        self._tail = b""
        self._eof = False
        self._init_items()
        self._fail: str | None = None

    # ------------------------------------------------------------------ blocks
    def _message_event(self, msg, rx: list, frames: list, events: list) -> None:
        """One python-can message as an event of the block."""
        t = _rx_ns(msg.timestamp)
        if t is None:
            events.append(EV_MALFORMED)
        elif msg.is_remote_frame and not msg.is_error_frame:
            events.append(EV_MALFORMED)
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
                events.append(EV_FAIL)
                self._eof = True
                return
            self._message_event(msg, rx, frames, events)

    def _load_text(self, rx, frames, events):
        """Parse the next block of lines (``parse_log_block``): its events, receive times and the frames' fields
        (``frames``: one tuple of lists); returns its FrameBlock, or None if no line was complete."""
        chunk = self._file.read(self.block_bytes)
        if not chunk:
            self._eof = True
            buf, self._tail = self._tail, b""
        else:
            buf = self._tail + chunk
            cut = max(buf.rfind(b"\n"), buf.rfind(b"\r")) + 1
            if cut == 0:  # a line longer than a block: keep reading
                self._tail = buf
                return None
            buf, self._tail = buf[:cut], buf[cut:]
        if not buf:
            return None
        nl = _line_ends(buf)
        if len(nl) > self.block_frames:  # at most block_frames lines (the data array is lines x width bytes)
            cut = int(nl[self.block_frames - 1]) + 1
            buf, self._tail = buf[:cut], buf[cut:] + self._tail
            self._eof = False
        lines = parse_log_block(buf, self.decoder.width)
        status, ts = lines.status, lines.ts
        err = status == LINE_ERROR
        fl = np.flatnonzero(((status == LINE_FRAME) | err) & (np.abs(ts) < 1e11))  # items; other lines malformed
        code = np.full(len(status), EV_MALFORMED)
        code[fl] = np.arange(len(fl))
        events += code[status != LINE_SKIP].tolist()
        x = ts[fl] * 1e9
        big = np.abs(x) >= 9.2e18  # beyond int64: Python's int(round())
        rx += np.rint(np.where(big, 0.0, x)).astype(np.int64).tolist()
        for j in np.flatnonzero(big).tolist():
            rx[j] = int(round(float(ts[fl[j]]) * 1e9))
        ids, ext, dlen, blob = lines.can_id[fl], lines.ext[fl], lines.dlen[fl], lines.blob
        frames.append((ids.tolist(), [blob[o:o + n] for o, n in zip(lines.doff[fl].tolist(), dlen.tolist())],
                       ext.tolist(), lines.fd[fl].tolist(), lines.brs[fl].tolist(), err[fl].tolist()))  # CanFrame's
        return FrameBlock(ids, ext, dlen, lines.data[fl], err[fl])

    def _load(self) -> bool:
        """Read and decode the next block; False at the end of the file."""
        while True:
            if self._eof:
                return False
            rx: list = []
            frames: list = []
            events: list = []
            parsed = None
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

    def _next(self, timeout) -> bool:
        if self._load():
            return True
        self._finish()
        return False

    def _failed(self) -> None:
        self.error = self._fail
        self._finish()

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
