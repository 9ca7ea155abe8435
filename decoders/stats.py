"""Link statistics: every byte and frame a decoder sees is counted as decoded or bad.

One ``LinkStats`` per decoder. The invariant a byte-stream decoder keeps is
``bytes_in == bytes_decoded + bytes_skipped + bytes_pending`` (``bytes_pending``: buffered, waiting for the rest
of a frame); ``flush()`` at the end of a stream moves pending bytes to skipped.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field


@dataclass
class LinkStats:
    """Counters of one link or file. All counts are totals since the decoder was made."""

    bytes_in: int = 0
    bytes_decoded: int = 0  # bytes of frames that passed CRC (and signature check, when signing is on)
    bytes_skipped: int = 0  # bytes discarded while resynchronising, or in frames that failed a check
    bytes_pending: int = 0  # bytes held for an incomplete frame
    frames_in: int = 0  # frames (MAVLink packets, CAN frames) that passed framing and CRC
    crc_failures: int = 0
    unknown_ids: int = 0  # frames with a valid CRC/format but an id outside the dialect / DBC
    malformed: int = 0  # frames that framed and checked but could not be decoded (wrong length, bad mux)
    lost_packets: int = 0  # sum of sequence gaps over all streams
    lost_by_stream: Counter = field(default_factory=Counter)  # "sysid/compid" or "can:0x123" -> lost
    counts: Counter = field(default_factory=Counter)  # sample type name -> samples accepted
    rejected: Counter = field(default_factory=Counter)  # reason -> samples rejected by validation
    rejected_by_source: Counter = field(default_factory=Counter)  # "TypeName/system_id" -> samples rejected
    #: the latest rejections as (type name, system_id, time_us, reason), for the station to act on in payload-time
    #: order (bounded; not part of ``as_dict``)
    rejected_log: deque = field(default_factory=lambda: deque(maxlen=4096), repr=False, compare=False)
    signing: Counter = field(default_factory=Counter)  # unsigned / bad_signature / replayed / accepted
    dropped: int = 0  # samples the station could not take (queue full); never silent

    def as_dict(self) -> dict:
        """A JSON-ready snapshot (plain ints and dicts, keys sorted)."""
        return {
            "bytes_in": self.bytes_in,
            "bytes_decoded": self.bytes_decoded,
            "bytes_skipped": self.bytes_skipped,
            "bytes_pending": self.bytes_pending,
            "frames_in": self.frames_in,
            "crc_failures": self.crc_failures,
            "unknown_ids": self.unknown_ids,
            "malformed": self.malformed,
            "lost_packets": self.lost_packets,
            "lost_by_stream": dict(sorted(self.lost_by_stream.items())),
            "counts": dict(sorted(self.counts.items())),
            "rejected": dict(sorted(self.rejected.items())),
            "rejected_by_source": dict(sorted(self.rejected_by_source.items())),
            "signing": dict(sorted(self.signing.items())),
            "dropped": self.dropped,
        }

    @property
    def bad_frames(self) -> int:
        """Frames lost to a check: CRC failures, unknown ids and malformed frames."""
        return self.crc_failures + self.unknown_ids + self.malformed
