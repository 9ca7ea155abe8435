"""MAVLink 2 decoder and encoder for the payload dialect (``gse_payload.xml``).

Layouts come from the mavgen-generated ``decoders.mavlink_dialect`` (struct formats, field order, crc_extra); this
module only does the framing, so that every byte is accounted for.

Accounting rules of ``MavlinkDecoder`` (``stats`` is a ``LinkStats``):

1. Bytes before a start marker (0xFD MAVLink 2, 0xFE MAVLink 1) are skipped (``bytes_skipped``).
2. At a marker, a *candidate* frame is formed from its header. A candidate that fails a check gives up **its
   marker byte only** (one byte to ``bytes_skipped``) and scanning resumes at the next byte, so a false marker in
   garbage can never swallow a real frame behind it. The checks, in order:
   a. MAVLink 2 incompat flags other than 0x01 (signed): skipped, no other counter;
   b. frame not complete yet: held (``bytes_pending``) until more bytes arrive; at ``flush()`` it fails instead;
   c. message id not in the dialect (the CRC cannot be checked without its crc_extra): ``unknown_ids`` + 1;
   d. CRC mismatch: ``crc_failures`` + 1.
   So a counter counts failed candidates: a foreign or corrupted frame whose body holds further 0xFD/0xFE bytes
   adds one count per false candidate found inside it.
3. A frame that passes the CRC counts in ``frames_in``. With a signing key it must then pass signing, else the
   whole frame goes to ``bytes_skipped`` and ``signing[reason]`` + 1, reason ``unsigned`` (no signature, including
   MAVLink 1), ``bad_signature``, or ``replayed`` (timestamp not above the last accepted one of its
   (sysid, compid, link_id) stream, or a new stream more than 60 s behind the newest accepted timestamp);
   accepted frames count ``signing["accepted"]``. Without a key signed frames decode and ``signing`` stays empty.
4. An accepted frame adds its length to ``bytes_decoded``. Its sequence number is compared with the last accepted
   one of the same (sysid, compid): ``(seq - last - 1) mod 256`` packets are added to ``lost_packets`` and
   ``lost_by_stream["sysid/compid"]``, except for a packet received again (a duplicate: the same seq *and* the
   same CRC as the last frame of its stream), which is no gap (its samples reach the station's reorder window,
   which counts them as ``ordering.duplicate``); the same seq with another CRC is a run of 255 lost packets.
5. The payload is zero-extended (MAVLink 2 truncation) or cut to the message's wire size (newer extensions) and
   unpacked. Payload messages become samples; each is checked by ``Validator``: a failure counts
   ``rejected[reason]``, a pass counts ``counts[type name]`` and is returned. HEARTBEAT frames yield no sample.
   (``malformed`` stays 0: every CRC-valid payload of a known id unpacks after rule 5.)

Invariant at every return: ``bytes_in == bytes_decoded + bytes_skipped + bytes_pending``; after ``flush()``
``bytes_pending == 0``.
"""

from __future__ import annotations

import binascii
import hashlib
import os
import re
import time

from . import mavlink_dialect as dialect
from .samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus)
from .stats import LinkStats
from .validate import Limits, Validator

STX_V2 = 0xFD
STX_V1 = 0xFE
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
#: Signing time stamps count 10 µs units since 2015-01-01T00:00:00Z.
SIGNING_EPOCH_S = 1420070400
REPLAY_WINDOW = 6_000_000  # 60 s in 10 µs units: a new signing stream may lag the newest by this much

_MARKER = re.compile(b"[\xfd\xfe]")
_REV8 = bytes(int("{:08b}".format(i)[::-1], 2) for i in range(256))


def _rev16(x: int) -> int:
    return (_REV8[x & 0xFF] << 8) | _REV8[x >> 8]


def x25crc(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's CRC-16/MCRF4XX ("X.25") of ``data`` continuing from ``crc``.

    Runs at C speed: the reflected CRC equals binascii's MSB-first CRC-CCITT over bit-reversed bytes, reversed.
    """
    return _rev16(binascii.crc_hqx(bytes(data).translate(_REV8), _rev16(crc)))


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink 2 signing time stamp: 10 µs units since 2015-01-01 UTC (48 bits)."""
    t = time.time() if now_s is None else now_s
    return int((t - SIGNING_EPOCH_S) * 100_000) & 0xFFFFFFFFFFFF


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


def _layout(cls) -> dict:
    """Field name -> index (scalar) or slice (array) into the tuple ``cls.unpacker`` returns (wire order)."""
    out, pos = {}, 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths):
        out[name] = pos if n == 1 else slice(pos, pos + n)
        pos += n
    return out


def _converters() -> dict:
    """Message id -> function (sysid, unpacked tuple) -> sample, built from the generated field layouts."""
    def gyro(L):
        t, c, r, s, k = L["time_usec"], L["counter"], L["rates"], L["status"], L["temperature"]
        return lambda sid, v: GyroSample(sid, v[t], v[c], v[r], v[s], v[k])

    def acs(L):
        t, a, q, p, c = L["time_usec"], L["acs_time_usec"], L["q"], L["cov"], L["counter"]
        return lambda sid, v: AcsAttitude(sid, v[t], v[a], v[q], v[p], v[c])

    def est(L):
        t, q, b, p, g, s = L["time_usec"], L["q"], L["bias"], L["cov"], L["gyros_in_use"], L["status"]
        return lambda sid, v: OnboardEstimate(sid, v[t], v[q], v[b], v[p], v[g], v[s])

    def status(L):
        t, m, g, a, r, n, u = (L[k] for k in ("time_usec", "mode", "gyro_count", "acs_accepted", "acs_rejected",
                                              "resets", "cpu_load"))
        return lambda sid, v: PayloadStatus(sid, v[t], v[m], v[g], v[a], v[r], v[n], v[u])

    def stim(L):
        ts, a, q, p, c = L["target_system"], L["acs_time_usec"], L["q"], L["cov"], L["counter"]
        return lambda sid, v: AcsStimulus(v[ts], v[a], v[q], v[p], v[c])

    def reset(L):
        ts, w = L["target_system"], L["what"]
        return lambda sid, v: FilterReset(v[ts], v[w])

    makers = {
        dialect.MAVLINK_MSG_ID_GSE_GYRO_RAW: gyro,
        dialect.MAVLINK_MSG_ID_GSE_ACS_ATTITUDE: acs,
        dialect.MAVLINK_MSG_ID_GSE_ONBOARD_ESTIMATE: est,
        dialect.MAVLINK_MSG_ID_GSE_PAYLOAD_STATUS: status,
        dialect.MAVLINK_MSG_ID_GSE_ACS_STIMULUS: stim,
        dialect.MAVLINK_MSG_ID_GSE_FILTER_RESET: reset,
    }
    return {mid: make(_layout(dialect.mavlink_map[mid])) for mid, make in makers.items()}


_CONVERT = _converters()
#: Sample type -> MAVLink message name.
MESSAGE_OF = {GyroSample: "GSE_GYRO_RAW", AcsAttitude: "GSE_ACS_ATTITUDE", OnboardEstimate: "GSE_ONBOARD_ESTIMATE",
              PayloadStatus: "GSE_PAYLOAD_STATUS", AcsStimulus: "GSE_ACS_STIMULUS", FilterReset: "GSE_FILTER_RESET"}
_SAMPLE_OF = {getattr(dialect, "MAVLINK_MSG_ID_" + name): t.__name__ for t, name in MESSAGE_OF.items()}
#: Message id -> (bit-reversed crc_extra byte, struct unpacker, wire size, converter or None, sample type name),
#: all from the generated dialect.
MESSAGES = {mid: (bytes([_REV8[cls.crc_extra]]), cls.unpacker, cls.unpacker.size, _CONVERT.get(mid),
                  _SAMPLE_OF.get(mid)) for mid, cls in dialect.mavlink_map.items()}


class MavlinkDecoder:
    """Bytes -> samples for the payload dialect, with exact byte accounting (rules in the module docstring).

    ``limits``: value limits for the ``Validator``; ``signing_key``: 32 bytes, or a file/hex string for
    ``load_signing_key``; with a key only correctly signed, fresh frames are accepted.
    """

    def __init__(self, limits: Limits | None = None, signing_key=None, *, validator: Validator | None = None):
        self.stats = LinkStats()
        self.validator = validator or Validator(limits or Limits())
        self._key = None if signing_key is None else load_signing_key(signing_key)
        self._buf = b""
        self._seq: dict[int, tuple] = {}  # sysid << 8 | compid -> (seq, CRC) of the last accepted frame
        self._sign_ts: dict[tuple, int] = {}  # (sysid, compid, link_id) -> last accepted signing time stamp
        self._sign_newest = 0

    def __repr__(self) -> str:  # never show the key
        return "MavlinkDecoder(signing=%s)" % ("on" if self._key else "off")

    def feed(self, data: bytes, rx_time_ns: int = 0) -> list:
        """Decode ``data`` (any bytes, any split); returns the accepted samples. Never raises on bad bytes."""
        st = self.stats
        st.bytes_in += len(data)
        if type(data) is not bytes:
            data = bytes(data)
        buf = self._buf + data if self._buf else data
        out: list = []
        pos = self._scan(buf, out, False)
        self._buf = buf[pos:]
        st.bytes_pending = len(self._buf)
        return out

    def flush(self) -> list:
        """End of stream: decode what can be decoded from held bytes, count the rest as skipped."""
        buf, self._buf = self._buf, b""
        out: list = []
        self._scan(buf, out, True)
        self.stats.bytes_pending = 0
        return out

    @property
    def pending(self) -> int:
        """Bytes held for an incomplete frame."""
        return len(self._buf)

    def _scan(self, buf: bytes, out: list, final: bool) -> int:
        """Consume ``buf`` from 0; returns the position where an incomplete frame starts (``len(buf)`` if none)."""
        st = self.stats
        n = len(buf)
        pos = 0
        skipped = decoded = 0
        search = _MARKER.search
        messages = MESSAGES
        crc_hqx = binascii.crc_hqx
        rbuf = None  # buf with every byte bit-reversed, made on the first CRC check
        check = self.validator.check
        counts, rejected = st.counts, st.rejected
        try:
            while pos < n:
                if buf[pos] == STX_V2 or buf[pos] == STX_V1:
                    i = pos
                else:
                    m = search(buf, pos)
                    if m is None:
                        skipped += n - pos
                        pos = n
                        break
                    i = m.start()
                    skipped += i - pos
                    pos = i
                if buf[i] == STX_V2:
                    if n - i < 10:
                        if final:
                            skipped += 1
                            pos += 1
                            continue
                        break
                    plen = buf[i + 1]
                    flags = buf[i + 2]
                    if flags & ~IFLAG_SIGNED:
                        skipped += 1
                        pos += 1
                        continue
                    hlen = 10
                    flen = 12 + plen + (SIGNATURE_LEN if flags else 0)
                    msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                    sysid = buf[i + 5]
                    compid = buf[i + 6]
                else:
                    if n - i < 6:
                        if final:
                            skipped += 1
                            pos += 1
                            continue
                        break
                    plen = buf[i + 1]
                    flags = 0
                    hlen = 6
                    flen = 8 + plen
                    msgid = buf[i + 5]
                    sysid = buf[i + 3]
                    compid = buf[i + 4]
                if n - i < flen:
                    if final:
                        skipped += 1
                        pos += 1
                        continue
                    break
                info = messages.get(msgid)
                if info is None:
                    st.unknown_ids += 1
                    skipped += 1
                    pos += 1
                    continue
                rextra, unpacker, size, convert, name = info
                end = i + hlen + plen
                if rbuf is None:
                    rbuf = buf.translate(_REV8)
                # x25crc in the bit-reversed domain (see x25crc): compare with the stored CRC, reversed
                if crc_hqx(rbuf[i + 1:end] + rextra, 0xFFFF) != (rbuf[end] << 8 | rbuf[end + 1]):
                    st.crc_failures += 1
                    skipped += 1
                    pos += 1
                    continue
                st.frames_in += 1
                frame_end = i + flen
                if self._key is not None:
                    reason = self.check_signature(buf, i, frame_end, flags, sysid, compid)
                    st.signing[reason] += 1
                    if reason != "accepted":
                        skipped += flen
                        pos = frame_end
                        continue
                seq = buf[i + 4] if hlen == 10 else buf[i + 2]
                crc = buf[end] | buf[end + 1] << 8
                key = sysid << 8 | compid
                last = self._seq.get(key)
                if last is not None and last != (seq, crc):  # the same seq and CRC again: a repeat, no gap
                    gap = (seq - last[0] - 1) & 0xFF
                    if gap:
                        st.lost_packets += gap
                        st.lost_by_stream["%d/%d" % (sysid, compid)] += gap
                self._seq[key] = (seq, crc)
                decoded += flen
                pos = frame_end
                if convert is None:
                    continue
                payload = buf[i + hlen:end]
                if plen != size:
                    payload = payload[:size] if plen > size else payload + bytes(size - plen)
                sample = convert(sysid, unpacker.unpack(payload))
                reason = check(sample)
                if reason is None:
                    counts[name] += 1
                    out.append(sample)
                else:
                    rejected[reason] += 1
                    st.rejected_by_source["%s/%d" % (name, sysid)] += 1
                    st.rejected_log.append((name, sysid, getattr(sample, "time_us", None), reason))
        finally:
            st.bytes_skipped += skipped
            st.bytes_decoded += decoded
        return pos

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


class MavlinkEncoder:
    """Samples -> MAVLink 2 packets of the payload dialect, packed by the generated code.

    Downlink samples are sent as from ``system_id`` (their ``system_id`` must equal it); uplink commands
    (AcsStimulus, FilterReset) carry their ``system_id`` as ``target_system``. The sequence number increments per
    packet. With ``signing_key`` every packet is signed with ``link_id`` and a time stamp that is
    ``max(now, last + 1)`` in 10 µs units since 2015-01-01.
    """

    def __init__(self, system_id: int, component_id: int, signing_key=None, link_id: int = 0):
        self.system_id = system_id
        self.component_id = component_id
        self._mav = dialect.MAVLink(None, system_id, component_id)
        self._signing = signing_key is not None
        if self._signing:
            s = self._mav.signing
            s.secret_key = load_signing_key(signing_key)
            s.link_id = link_id
            s.sign_outgoing = True

    def __repr__(self) -> str:  # never show the key
        return "MavlinkEncoder(%d, %d, signing=%s)" % (self.system_id, self.component_id,
                                                       "on" if self._signing else "off")

    @property
    def seq(self) -> int:
        """Sequence number of the next packet (0..255)."""
        return self._mav.seq

    @seq.setter
    def seq(self, value: int) -> None:
        self._mav.seq = value & 0xFF

    def encode(self, sample) -> bytes:
        """One packet for ``sample`` (any type of decoders.samples)."""
        return self._pack(self.message(sample))

    def heartbeat(self) -> bytes:
        """A standard HEARTBEAT packet (so generic MAVLink tools see the component)."""
        return self._pack(self._mav.heartbeat_encode(dialect.MAV_TYPE_ONBOARD_CONTROLLER,
                                                     dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def message(self, s):
        """The generated pymavlink message object for a sample."""
        m = self._mav
        if isinstance(s, (GyroSample, AcsAttitude, OnboardEstimate, PayloadStatus)) and s.system_id != self.system_id:
            raise ValueError("sample system_id %d differs from the encoder's %d" % (s.system_id, self.system_id))
        if isinstance(s, GyroSample):
            return m.gse_gyro_raw_encode(s.time_us, s.counter, s.rates, s.status, s.temperature_c)
        if isinstance(s, AcsAttitude):
            return m.gse_acs_attitude_encode(s.time_us, s.acs_time_us, s.q, s.cov, s.counter)
        if isinstance(s, OnboardEstimate):
            return m.gse_onboard_estimate_encode(s.time_us, s.q, s.bias, s.cov, s.gyros_in_use, s.status)
        if isinstance(s, PayloadStatus):
            return m.gse_payload_status_encode(s.time_us, s.mode, s.gyro_count, s.acs_accepted, s.acs_rejected,
                                               s.resets, s.cpu_load)
        if isinstance(s, AcsStimulus):
            return m.gse_acs_stimulus_encode(s.system_id, s.acs_time_us, s.q, s.cov, s.counter)
        if isinstance(s, FilterReset):
            return m.gse_filter_reset_encode(s.system_id, s.what)
        raise TypeError("no MAVLink message for %s" % type(s).__name__)

    def _pack(self, msg) -> bytes:
        m = self._mav
        if self._signing:
            m.signing.timestamp = max(m.signing.timestamp, signing_timestamp())
        buf = msg.pack(m)
        m.seq = (m.seq + 1) & 0xFF
        return buf
