"""CAN FD codec for the payload: frames <-> typed samples, with the DBC (``gse_payload.dbc``) as the only layout.

Layout rules (docs/protocol-can.md has every signal):

- 29-bit extended ids; the DBC holds the frames of node 0 and a frame of node ``n`` has id ``base | n``: the low
  8 id bits carry ``system_id`` (downlink: the sending payload; uplink: the target payload).
- Byte 0 of every frame is ``seq``, a counter per arbitration id that goes up by one per frame and wraps at 256.
- ``GSE_ESTIMATE`` is two frames multiplexed by ``part`` (0 then 1) with consecutive ``seq``.

Accounting (``LinkStats``), for every frame fed: ``frames_in + unknown_ids + malformed + crc_failures`` is the
number of frames, and ``bytes_in == bytes_decoded + bytes_skipped`` (data bytes). ``unknown_ids``: standard id or
an id whose base is not in the DBC. ``malformed``: data length other than the DBC's, or a multiplexer value the DBC
does not define (the DBC decode failed). ``crc_failures``: error frames the bus or a log file reported
(``CanFrame.is_error_frame``; their data bytes, if any, are skipped).
A ``seq`` step of ``d`` with ``1 < d < 128`` adds ``d - 1`` to ``lost_packets`` and to
``lost_by_stream["can:0x<id>"]``; ``d == 0`` (duplicate) or ``d >= 128`` (reordered, or the payload rebooted)
restarts the count without a loss. Every sample is counted once: ``counts[type]`` when emitted,
``rejected[reason]`` when a value check fails (``decoders.validate``) or, with reason ``"incomplete"``, when an
estimate part arrived without its partner (the lost frame itself shows up as a sequence gap).
"""

from __future__ import annotations

from functools import lru_cache
from operator import itemgetter
from pathlib import Path

import cantools

from .samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus,
                      fast_constructor)
from .source import CanFrame
from .stats import LinkStats
from .validate import Limits, Validator

DBC_PATH = Path(__file__).with_name("gse_payload.dbc")
NODE_MASK = 0xFF  # low id bits: node id (system_id)

_COV6 = tuple(f"cov_{i}" for i in range(21))
_COV3 = _COV6[:6]
_cov6 = itemgetter(*_COV6)
_cov3 = itemgetter(*_COV3)
_quat = itemgetter("q1", "q2", "q3", "q4")
_rates = itemgetter("rate_0", "rate_1", "rate_2", "rate_3")
_bias = itemgetter("bias_x", "bias_y", "bias_z")


@lru_cache(maxsize=8)
def load_database(path: str | Path = DBC_PATH) -> cantools.database.can.Database:
    """The payload CAN database (cantools), loaded once per path from the DBC. Treat it as read-only."""
    return cantools.database.load_file(str(path))


_Gyro, _Acs, _Est, _Status, _Stim = map(fast_constructor,
                                          (GyroSample, AcsAttitude, OnboardEstimate, PayloadStatus, AcsStimulus))


# --- sample <-> signal dict (names only; bit layouts live in the DBC) -------------------------------------------

def _gyro_signals(s: GyroSample) -> dict:
    r = s.rates
    return {"status": s.status, "counter": s.counter & 0xFFFFFFFF, "time_us": s.time_us, "rate_0": r[0],
            "rate_1": r[1], "rate_2": r[2], "rate_3": r[3], "temperature_c": s.temperature_c}


def _gyro(node: int, d: dict) -> GyroSample:
    return _Gyro(node, d["time_us"], d["counter"], _rates(d), d["status"], d["temperature_c"])


def _quat_cov_signals(q, cov) -> dict:
    out = {"q1": q[0], "q2": q[1], "q3": q[2], "q4": q[3]}
    out.update(zip(_COV3, cov))
    return out


def _acs_signals(s: AcsAttitude) -> dict:
    return {"counter": s.counter & 0xFFFF, "time_us": s.time_us, "acs_time_us": s.acs_time_us,
            **_quat_cov_signals(s.q, s.cov)}


def _acs(node: int, d: dict) -> AcsAttitude:
    return _Acs(node, d["time_us"], d["acs_time_us"], _quat(d), _cov3(d), d["counter"])


def _stimulus_signals(s: AcsStimulus) -> dict:
    return {"counter": s.counter & 0xFFFF, "acs_time_us": s.acs_time_us, **_quat_cov_signals(s.q, s.cov)}


def _stimulus(node: int, d: dict) -> AcsStimulus:
    return _Stim(node, d["acs_time_us"], _quat(d), _cov3(d), d["counter"])


def _estimate_signals(s: OnboardEstimate) -> list[dict]:
    q, b = s.q, s.bias
    p0 = {"part": 0, "gyros_in_use": s.gyros_in_use, "status": s.status, "time_us": s.time_us, "q1": q[0],
          "q2": q[1], "q3": q[2], "q4": q[3], "bias_x": b[0], "bias_y": b[1], "bias_z": b[2]}
    p0.update(zip(_COV6[:6], s.cov[:6]))
    p1 = {"part": 1}
    p1.update(zip(_COV6[6:], s.cov[6:]))
    return [p0, p1]


def _estimate(node: int, d: dict) -> OnboardEstimate:
    return _Est(node, d["time_us"], _quat(d), _bias(d), _cov6(d), d["gyros_in_use"], d["status"])


def _status_signals(s: PayloadStatus) -> dict:
    return {"mode": s.mode, "time_us": s.time_us, "gyro_count": s.gyro_count & 0xFFFFFFFF,
            "acs_accepted": s.acs_accepted & 0xFFFFFFFF, "acs_rejected": s.acs_rejected & 0xFFFFFFFF,
            "resets": s.resets & 0xFFFFFFFF, "cpu_load": s.cpu_load}


def _status(node: int, d: dict) -> PayloadStatus:
    return _Status(node, d["time_us"], d["mode"], d["gyro_count"], d["acs_accepted"], d["acs_rejected"],
                         d["resets"], d["cpu_load"])


def _reset(node: int, d: dict) -> FilterReset:
    return FilterReset(node, d["what"])


#: sample type -> (DBC message name, sample -> signal dict(s)); the decoder's table is keyed by message name.
_ENCODE = {
    GyroSample: ("GSE_GYRO", _gyro_signals),
    AcsAttitude: ("GSE_ACS_ATTITUDE", _acs_signals),
    OnboardEstimate: ("GSE_ESTIMATE", _estimate_signals),
    PayloadStatus: ("GSE_STATUS", _status_signals),
    AcsStimulus: ("GSE_ACS_STIMULUS", _stimulus_signals),
    FilterReset: ("GSE_FILTER_RESET", lambda s: {"what": s.what}),
}
_DECODE = {"GSE_GYRO": _gyro, "GSE_ACS_ATTITUDE": _acs, "GSE_ESTIMATE": None, "GSE_STATUS": _status,
           "GSE_ACS_STIMULUS": _stimulus, "GSE_FILTER_RESET": _reset}


def _is_identity(message) -> bool:
    return all(s.scale == 1 and s.offset == 0 and not s.choices for s in message.signals)


def _unpacker(message):
    """A fast ``data -> {signal: value}`` for ``message`` from cantools' own compiled codec, or ``None``.

    cantools' ``Message.decode`` unpacks with a compiled bitstruct format and then loops over every signal in
    Python to scale it. When every signal is little-endian with scale 1, offset 0 and no choices (true for our
    DBC), the unpacked raw values already are the decoded ones, so the loop is skipped. The layout still comes from
    the DBC through cantools; ``tests/test_can_codec.py`` checks the result equals ``Message.decode``. If the
    codec's shape is not the one expected (another cantools version), ``None`` sends the decoder to
    ``Message.decode``.
    """
    if not _is_identity(message) or any(s.byte_order != "little_endian" for s in message.signals):
        return None
    try:
        node = message._codecs  # noqa: SLF001 - cantools' compiled codec of the DBC message
        top = node["formats"].little_endian.unpack
        muxes = node["multiplexers"]
        children = {}
        for name, by_value in muxes.items():
            for value, child in by_value.items():
                if child["multiplexers"]:
                    return None
                children[value] = child["formats"].little_endian.unpack
    except (AttributeError, KeyError, TypeError):
        return None
    if not muxes:
        return lambda data: top(data[::-1])
    if len(muxes) != 1:
        return None
    (mux_name,) = muxes

    def unpack(data: bytes) -> dict:
        rev = data[::-1]
        d = top(rev)
        d.update(children[d[mux_name]](rev))  # KeyError: a multiplexer value the DBC does not define
        return d

    return unpack


class _Stream:
    """Everything the decoder keeps for one arbitration id (one message of one node)."""

    __slots__ = ("unpack", "length", "build", "node", "key", "type_name", "last_seq", "pending")

    def __init__(self, message, arb_id: int) -> None:
        self.unpack = _unpacker(message) or (lambda data, m=message: m.decode(data, False))
        self.length = message.length
        self.build = _DECODE[message.name]  # None: GSE_ESTIMATE, two parts
        self.node = arb_id & NODE_MASK
        self.key = f"can:0x{arb_id:08X}"
        self.type_name = SAMPLE_NAME[message.name]
        self.last_seq = None
        self.pending = None  # (seq, part-0 signals) of GSE_ESTIMATE


#: DBC message name -> the name of the sample type it carries, for every message the decoder takes.
SAMPLE_NAME = {name: t.__name__ for t, (name, _) in _ENCODE.items()}


def count_error_frame(st: LinkStats, frame: CanFrame) -> None:
    """An error frame fed to a decoder: one CRC failure (the bus's own frame check failed), its bytes skipped."""
    n = len(frame.data)
    st.bytes_in += n
    st.bytes_skipped += n
    st.crc_failures += 1


class CanDecoder:
    """Turns CAN frames into validated samples; keeps ``stats``. Never raises on frame content."""

    def __init__(self, limits: Limits | None = None, *, database=None) -> None:
        self.db = database or load_database()
        self.stats = LinkStats()
        self.validator = Validator(limits or Limits())
        self._check = self.validator.check
        self._base = {m.frame_id: m for m in self.db.messages if m.name in _DECODE}
        self._streams: dict = {}  # arbitration id (standard ids: negative) -> _Stream, or None if unknown

    def _stream(self, key: int):
        msg = self._base.get(key & ~NODE_MASK) if key >= 0 else None
        stream = self._streams[key] = None if msg is None else _Stream(msg, key)
        return stream

    def feed(self, frame: CanFrame, rx_time_ns: int = 0) -> list:
        """Decode one frame; returns the samples it completed (0 or 1). ``rx_time_ns`` is unused (symmetry)."""
        st = self.stats
        if frame.is_error_frame:
            count_error_frame(st, frame)
            return []
        data = frame.data
        n = len(data)
        st.bytes_in += n
        key = frame.arbitration_id if frame.is_extended_id else -1 - frame.arbitration_id
        s = self._streams.get(key, False)
        if s is False:
            s = self._stream(key)
        if s is None:
            st.unknown_ids += 1
            st.bytes_skipped += n
            return []
        if n != s.length:
            st.malformed += 1
            st.bytes_skipped += n
            return []
        try:
            d = s.unpack(data)
        except Exception:  # noqa: BLE001 - a bad multiplexer value, or anything else cantools rejects
            st.malformed += 1
            st.bytes_skipped += n
            return []
        st.frames_in += 1
        st.bytes_decoded += n
        seq = d["seq"]
        last = s.last_seq
        s.last_seq = seq
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            if 0 < gap < 127:
                st.lost_packets += gap
                st.lost_by_stream[s.key] += gap
        build = s.build
        if build is None:  # GSE_ESTIMATE: part 0 waits for part 1 with the next seq
            pending = s.pending
            s.pending = None
            if d["part"] == 0:
                if pending is not None:
                    st.rejected["incomplete"] += 1
                s.pending = (seq, d)
                return []
            if pending is None or (pending[0] + 1) & 0xFF != seq:
                st.rejected["incomplete"] += 1 if pending is None else 2
                return []
            d.update(pending[1])
            build = _estimate
        sample = build(s.node, d)
        reason = self._check(sample)
        if reason is not None:
            st.rejected[reason] += 1
            st.rejected_by_source[f"{s.type_name}/{sample.system_id}"] += 1
            st.rejected_log.append((s.type_name, sample.system_id, getattr(sample, "time_us", None), reason))
            return []
        st.counts[s.type_name] += 1
        return [sample]

    def flush(self) -> list:
        """End of stream: estimates still waiting for their second part are counted as incomplete."""
        for s in self._streams.values():
            if s is not None and s.pending is not None:
                self.stats.rejected["incomplete"] += 1
                s.pending = None
        return []


class CanEncoder:
    """Samples -> CAN FD frames through the DBC (cantools ``encode``), with a ``seq`` counter per frame id.

    ``system_id``: the node id stamped on downlink frames (a payload encodes as itself); ``None`` uses each
    sample's ``system_id``. Uplink frames (AcsStimulus, FilterReset) are always addressed to ``sample.system_id``.
    Counters documented as wrapping are reduced modulo their width; any other out-of-range value raises
    ``ValueError``.
    """

    def __init__(self, system_id: int | None = None, *, database=None) -> None:
        if system_id is not None and not 0 <= system_id <= NODE_MASK:
            raise ValueError(f"CAN node id must be 0..255, got {system_id}")
        self.system_id = system_id
        self.db = database or load_database()
        self._seq: dict = {}  # arbitration id -> next seq
        self._msgs = {t: (self.db.get_message_by_name(name), fn) for t, (name, fn) in _ENCODE.items()}

    def encode(self, sample) -> list[CanFrame]:
        """The frame(s) carrying ``sample`` (two for an OnboardEstimate, one otherwise)."""
        try:
            msg, fn = self._msgs[type(sample)]
        except KeyError:
            raise ValueError(f"no CAN message for {type(sample).__name__}") from None
        node = sample.system_id
        if self.system_id is not None and type(sample) not in (AcsStimulus, FilterReset):
            node = self.system_id
        if not 0 <= node <= NODE_MASK:
            raise ValueError(f"CAN node id must be 0..255, got {node}")
        arb_id = msg.frame_id | node
        parts = fn(sample)
        frames = []
        for signals in parts if isinstance(parts, list) else [parts]:
            seq = self._seq.get(arb_id, 0)
            self._seq[arb_id] = (seq + 1) & 0xFF
            signals["seq"] = seq
            try:
                data = msg.encode(signals, scaling=False)
            except Exception as e:  # cantools EncodeError, bitstruct range errors
                raise ValueError(f"cannot encode {type(sample).__name__} as {msg.name}: {e}") from e
            frames.append(CanFrame(arb_id, bytes(data), is_extended_id=True, is_fd=True, bitrate_switch=True))
        return frames
