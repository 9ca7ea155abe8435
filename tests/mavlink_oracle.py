"""A readable MAVLink decoder for the tests: the oracle of ``decoders.mavlink.MavlinkDecoder`` (not a test module).

The package decodes MAVLink with one compiled scan (``decoders.bulk_mavlink._scan_range``); this is the same
accounting (rules 1-5 of ``decoders.mavlink``'s docstring: framing, one byte given up per failed candidate, CRC
with crc_extra, signing, sequence gaps, truncation) written as the plain Python loop it was in the package until
issue 14, with its own field mapping from the mavgen-generated dialect and ``binascii``'s CRC. The tests compare
the compiled decoder with it — item for item, counter for counter — besides pymavlink and the C library.
"""

from __future__ import annotations

import binascii
import hashlib
import re

from decoders import mavlink_dialect as dialect
from decoders.mavlink import IFLAG_SIGNED, REPLAY_WINDOW, SIGNATURE_LEN, STX_V1, STX_V2, load_signing_key
from decoders.samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus)
from decoders.stats import LinkStats
from decoders.validate import Limits, Validator

_MARKER = re.compile(b"[\xfd\xfe]")
_REV8 = bytes(int("{:08b}".format(i)[::-1], 2) for i in range(256))
MESSAGE_OF = {GyroSample: "GSE_GYRO_RAW", AcsAttitude: "GSE_ACS_ATTITUDE", OnboardEstimate: "GSE_ONBOARD_ESTIMATE",
              PayloadStatus: "GSE_PAYLOAD_STATUS", AcsStimulus: "GSE_ACS_STIMULUS", FilterReset: "GSE_FILTER_RESET"}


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
_SAMPLE_OF = {getattr(dialect, "MAVLINK_MSG_ID_" + name): t.__name__ for t, name in MESSAGE_OF.items()}
#: Message id -> (bit-reversed crc_extra byte, struct unpacker, wire size, converter or None, sample type name),
#: all from the generated dialect.
MESSAGES = {mid: (bytes([_REV8[cls.crc_extra]]), cls.unpacker, cls.unpacker.size, _CONVERT.get(mid),
                  _SAMPLE_OF.get(mid)) for mid, cls in dialect.mavlink_map.items()}


class OracleDecoder:
    """The readable oracle: rules 1-5 of ``decoders.mavlink`` as one Python loop (``_scan``), what the package's
    ``MavlinkDecoder`` (the compiled scan) must count and decode exactly.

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
        return "OracleDecoder(signing=%s)" % ("on" if self._key else "off")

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
