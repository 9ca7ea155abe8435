"""Link conditions applied by the simulated payload to its downlink: loss (with bursts), corruption, garbage,
delay and jitter. Deterministic for a seeded generator.

- Loss follows a two-state Gilbert–Elliott chain: in the bad state every packet is lost. With mean loss ``p`` and
  mean burst length ``L`` (packets), P(bad→good) = 1/L and P(good→bad) = p / (L (1 − p)), so the long-run loss is p.
- Corruption flips one random bit of a packet (byte links; on CAN the controller's CRC would drop such a frame, so
  a corrupted CAN frame is lost instead).
- Garbage inserts 1–32 random bytes before a packet (byte links only).
- Delay and jitter hold a packet for ``delay_s + U(0, jitter_s)`` of payload time; jitter can reorder packets,
  which the station's reorder window must absorb.
"""

from __future__ import annotations

import heapq

import numpy as np

from .scenario_sections import LinkSettings


class LinkConditions:
    """Applies ``LinkSettings`` to outgoing packets. ``push(packet, t_us)`` then ``due(t_us)`` gives what is
    delivered by payload time ``t_us``; counters say what was done."""

    def __init__(self, settings: LinkSettings, rng: np.random.Generator, byte_link: bool = True) -> None:
        self.s = settings
        self.rng = rng
        self.byte_link = byte_link
        self._bad = False
        L = max(settings.burst_length, 1.0)
        p = settings.loss
        self._p_bad_good = 1.0 / L
        self._p_good_bad = p / (L * (1.0 - p)) if p < 1.0 else 1.0
        self._queue: list = []
        self._seq = 0
        self.sent = 0
        self.lost = 0
        self.corrupted = 0
        self.garbage_bytes = 0

    @property
    def active(self) -> bool:
        s = self.s
        return bool(s.loss or s.corruption or s.garbage or s.delay_s or s.jitter_s)

    def _lost(self) -> bool:
        if self.s.loss <= 0.0:
            return False
        u = self.rng.random()
        if self._bad:
            if u < self._p_bad_good:
                self._bad = False
        elif u < self._p_good_bad:
            self._bad = True
        return self._bad

    def push(self, packet, t_us: int) -> None:
        """Submit one packet (bytes, or a CanFrame on CAN) sent at payload time ``t_us``."""
        self.sent += 1
        if self._lost():
            self.lost += 1
            return
        s = self.s
        if s.corruption and self.rng.random() < s.corruption:
            if not self.byte_link:
                self.lost += 1
                return
            b = bytearray(packet)
            bit = int(self.rng.integers(0, 8 * len(b)))
            b[bit // 8] ^= 1 << (bit % 8)
            packet = bytes(b)
            self.corrupted += 1
        if self.byte_link and s.garbage and self.rng.random() < s.garbage:
            n = int(self.rng.integers(1, 33))
            self.garbage_bytes += n
            packet = self.rng.integers(0, 256, n, dtype=np.uint8).tobytes() + packet
        delay_us = int(round((s.delay_s + (self.rng.random() * s.jitter_s if s.jitter_s else 0.0)) * 1e6))
        heapq.heappush(self._queue, (t_us + delay_us, self._seq, packet))
        self._seq += 1

    def due(self, t_us: int) -> list:
        """Packets whose delivery time is at or before ``t_us``, in delivery order."""
        out = []
        q = self._queue
        while q and q[0][0] <= t_us:
            out.append(heapq.heappop(q)[2])
        return out

    def drain(self) -> list:
        """Everything still held (end of run)."""
        out = [p for _, _, p in sorted(self._queue)]
        self._queue.clear()
        return out

    def as_dict(self) -> dict:
        return {"sent": self.sent, "lost": self.lost, "corrupted": self.corrupted,
                "garbage_bytes": self.garbage_bytes}
