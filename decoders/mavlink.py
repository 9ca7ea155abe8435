"""MAVLink 2 decoder and encoder for the payload dialect (``gse_payload.xml``).

The encoder packs with the mavgen-generated ``decoders.mavlink_dialect``. The decoder, ``MavlinkDecoder`` (defined in
``decoders.bulk_mavlink`` beside the compiled scan it is a thin face over, and exported here), frames bytes so that
every byte is accounted for; each rule below is written once, in ``bulk_mavlink``: rules 1-2 in ``_candidate`` and
``_scan_range`` (the one scan every path uses: a ``feed`` is a stream of one piece, a ``.tlog`` block many segments,
a live batch many pieces), rule 3 in ``MavlinkDecoder.check_signature``, rule 4 in ``_gap_of``, rule 5 in
``samples_of`` (the field mapping ``SAMPLE_FIELDS``) and ``validate_frames``. The tests hold the oracles:
pymavlink, the official C library, and the readable Python scan this module had until issue 14
(``tests/mavlink_oracle.py``).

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
import time

from . import mavlink_dialect as dialect
# The decoder and what its rules need live beside the compiled scan that implements them (one implementation).
from .bulk_mavlink import (IFLAG_SIGNED, REPLAY_WINDOW, SIGNATURE_LEN, SIGNING_EPOCH_S, STX_V1, STX_V2,  # noqa: F401
                           MavlinkDecoder, load_signing_key)
from .samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus)

__all__ = ["IFLAG_SIGNED", "MESSAGE_OF", "REPLAY_WINDOW", "SIGNATURE_LEN", "SIGNING_EPOCH_S", "STX_V1", "STX_V2",
           "MavlinkDecoder", "MavlinkEncoder", "load_signing_key", "signing_timestamp", "x25crc"]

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


#: Sample type -> MAVLink message name.
MESSAGE_OF = {GyroSample: "GSE_GYRO_RAW", AcsAttitude: "GSE_ACS_ATTITUDE", OnboardEstimate: "GSE_ONBOARD_ESTIMATE",
              PayloadStatus: "GSE_PAYLOAD_STATUS", AcsStimulus: "GSE_ACS_STIMULUS", FilterReset: "GSE_FILTER_RESET"}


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
