"""The reorder window, written once: one payload's samples put in payload-time order within ``window_us``.

A sample is pushed into a slot of a fixed table and its slot onto a binary heap ordered by (payload time, rank,
arrival sequence); the rank orders samples of one time (gyro, ACS attitude, estimate, status: the kind codes of
``decoders.bulk_sources``). A slot is released when it is older than the newest sample by more than the window, or
at the end (``flush``). A sample older than the last one released is *late*: refused, not pushed. A sample whose
kind, time and identity (its counter; an estimate or status has none) are those of a sample pushed before and not
yet behind the window — pending, or released at the window's edge time — is a *duplicate* (a packet received
twice): refused too (``seen``; the window remembers the last ``EDGE_MAX`` samples released at its edge time).

``push``, ``seen`` and ``pop_ready`` are compiled and are the rule: :class:`ReorderBuffer` (the per-item station)
and the block kernel (``gse.station.block_station.run_kernel``) call them on the same arrays. A slot carries its sample
as the row the kernel reads (``ints``, ``floats``, ``link``: ``row_of_sample``) when the kernel pushed it, or as the
Python sample and its tag when the per-item station did; each side builds the other form only when it needs it
(``ReorderBuffer.release`` a sample from a row, ``sample_of_row``; the kernel's import a row from a sample).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from decoders.samples import DOWNLINK_TYPES, KIND, AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus
from decoders.validate import VALUE_REASONS

_i8 = np.int64


@dataclass(frozen=True, slots=True)
class InvalidEstimate:
    """An onboard estimate the decoder rejected for its values (NaN/inf, non-unit quaternion, negative variance):
    put in payload-time order with the samples, so the monitor sees the payload's unusable output exactly when the
    payload produced it, however the link was read. Its rank is the estimate's; as a row it is an estimate's row
    with ``ints[INVALID] = 1`` and the ``VALUE_REASONS`` code in ``ints[INVALID_REASON]``."""

    system_id: int
    time_us: int
    reason: str


#: The rejection reasons that make an onboard estimate an ``InvalidEstimate`` (its values; a refused time does not)
INVALID_REASONS = ("non_finite", "quaternion_norm", "covariance_negative")


class LinkSnapshot(NamedTuple):
    """The link counters right after one raw unit was decoded: what the monitor's link check sees for the samples
    of that unit, so LINK_DEGRADED follows the data in payload-time order rather than how far the decoder has read
    ahead (exact for datagram and frame links; within one read chunk for byte streams). A named tuple: one is made
    per raw unit, and a tuple is made in a third of a frozen dataclass's time."""

    frames_in: int
    lost_packets: int
    crc_failures: int
    malformed: int


#: The sample classes a row can hold, by kind code (``decoders.samples.KIND``; also their rank at one time).
CLASSES = DOWNLINK_TYPES

#: The window's scalars: the newest time pushed, the time of the last slot released, the arrival sequence, the
#: heap's fill, the free slots' count and the samples released at the edge time ``released_until`` (µs of payload
#: time).
REORDER_STATE = np.dtype([("newest", _i8), ("released_until", _i8), ("seq", _i8), ("n", _i8), ("free_n", _i8),
                          ("edge_n", _i8)])
#: Samples released at the window's edge time whose (rank, identity) are kept for ``seen`` (rows of ``edge``)
EDGE_MAX = 16
#: A slot's identity (``keys`` column 3) beside its time and rank: the counter of a gyro sample or ACS attitude,
#: else ``NO_COUNTER``; an ``InvalidEstimate`` (an estimate's rank) ``INVALID_IDENT``
NO_COUNTER, INVALID_IDENT = -1, -2

#: Columns of a slot's row: ints, floats, link (frames in, lost, CRC failures, malformed, receive time ns).
ROW_INTS, ROW_FLOATS, ROW_LINK = 6, 28, 5
#: An estimate row's ints that mark an ``InvalidEstimate`` (1) and hold its reason code (a valid estimate's are 0)
INVALID_REASON, INVALID = 4, 5

#: Returned by ``push``: the sample is late (older than the last released), or no slot is free.
LATE, FULL = -1, -2

_NEVER = -(1 << 62)


@njit(cache=True)
def _less(a, b, keys):
    """Slot ``a`` before slot ``b``: by time, then rank, then arrival (``keys`` rows ``t, rank, seq``)."""
    if keys[a, 0] != keys[b, 0]:
        return keys[a, 0] < keys[b, 0]
    if keys[a, 1] != keys[b, 1]:
        return keys[a, 1] < keys[b, 1]
    return keys[a, 2] < keys[b, 2]


@njit(cache=True)
def seen(st, heap, keys, edge, t_us, rank, ident):
    """Whether a sample of payload time ``t_us``, ``rank`` and identity ``ident`` was pushed before and is not behind
    the window: pending, or one of the last ``EDGE_MAX`` released at the edge time (a duplicate)."""
    s = st[0]
    for i in range(s.n):
        slot = heap[i]
        if keys[slot, 0] == t_us and keys[slot, 1] == rank and keys[slot, 3] == ident:
            return True
    if t_us == s.released_until:
        for j in range(min(s.edge_n, EDGE_MAX)):
            if edge[j, 0] == rank and edge[j, 1] == ident:
                return True
    return False


@njit(cache=True)
def push(st, heap, keys, free, t_us, rank, ident):
    """Take a sample of payload time ``t_us``, ``rank`` and identity ``ident``: its slot (the caller fills the slot's
    row), or ``LATE`` (older than the last sample released: not taken) or ``FULL`` (no free slot). (The caller
    asks ``seen`` first where a duplicate is possible.)"""
    s = st[0]
    if t_us < s.released_until:
        return LATE
    if s.free_n == 0:
        return FULL
    s.free_n -= 1
    slot = free[s.free_n]
    keys[slot, 0] = t_us
    keys[slot, 1] = rank
    keys[slot, 2] = s.seq
    keys[slot, 3] = ident
    s.seq += 1
    i = s.n
    heap[i] = slot
    s.n += 1
    while i > 0:
        p = (i - 1) >> 1
        if _less(heap[i], heap[p], keys):
            heap[i], heap[p] = heap[p], heap[i]
            i = p
        else:
            break
    if t_us > s.newest:
        s.newest = t_us
    return slot


@njit(cache=True)
def pop_ready(st, heap, keys, free, edge, window_us, flush):
    """The next slot to release, or -1: the earliest sample, when it is older than the newest by more than
    ``window_us`` (any with ``flush``). The slot is free again after the call: read its row before the next push."""
    s = st[0]
    if s.n == 0:
        return -1
    top = heap[0]
    if not flush and keys[top, 0] > s.newest - window_us:
        return -1
    s.n -= 1
    n = s.n
    heap[0] = heap[n]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= n:
            break
        if c + 1 < n and _less(heap[c + 1], heap[c], keys):
            c += 1
        if _less(heap[c], heap[i], keys):
            heap[i], heap[c] = heap[c], heap[i]
            i = c
        else:
            break
    if keys[top, 0] != s.released_until:  # a new edge time
        s.edge_n = 0
    s.released_until = keys[top, 0]
    if s.edge_n < EDGE_MAX:
        edge[s.edge_n, 0] = keys[top, 1]
        edge[s.edge_n, 1] = keys[top, 3]
        s.edge_n += 1
    free[s.free_n] = top
    s.free_n += 1
    return top


def ident_of(s) -> int:
    """A sample's identity for ``seen`` (``keys`` column 3)."""
    if type(s) is InvalidEstimate:
        return INVALID_IDENT
    c = getattr(s, "counter", None)
    return NO_COUNTER if c is None else int(c)


def row_of_sample(s, tag):
    """A sample and its tag as a slot's row ``(ints, floats, link)`` (lists; the layout of
    ``gse.station.block_station._rows_of_block``; an ``InvalidEstimate`` as an estimate's, marked), or None for a
    sample no row models."""
    invalid = type(s) is InvalidEstimate
    c = KIND[OnboardEstimate] if invalid else KIND.get(type(s))
    if c is None:
        return None
    rx, snap = tag
    ints = [0] * ROW_INTS
    fl = [0.0] * ROW_FLOATS
    ints[0] = s.system_id
    if invalid:
        ints[INVALID], ints[INVALID_REASON] = 1, VALUE_REASONS.index(s.reason)
    elif c == 0:
        ints[1], ints[2] = s.counter, s.status
        fl[0:4] = s.rates
        fl[4] = s.temperature_c
    elif c == 1:
        ints[1], ints[2] = s.acs_time_us, s.counter
        fl[0:4] = s.q
        fl[4:10] = s.cov
    elif c == 2:
        ints[1], ints[2] = s.gyros_in_use, s.status
        fl[0:4] = s.q
        fl[4:7] = s.bias
        fl[7:28] = s.cov
    else:
        ints[1:6] = (s.mode, s.gyro_count, s.acs_accepted, s.acs_rejected, s.resets)
        fl[0] = s.cpu_load
    return ints, fl, [snap.frames_in, snap.lost_packets, snap.crc_failures, snap.malformed, rx]


def sample_of_row(c, t, ints, fl):
    """The sample of kind ``c`` and time ``t`` (µs) of a row (the values the decoder gives: Python ints, floats)."""
    sid = ints[0]
    if c == 0:
        return GyroSample(sid, t, ints[1], tuple(fl[0:4]), ints[2], fl[4])
    if c == 2 and ints[INVALID]:
        return InvalidEstimate(sid, t, VALUE_REASONS[ints[INVALID_REASON]])
    if c == 1:
        return AcsAttitude(sid, t, ints[1], tuple(fl[0:4]), tuple(fl[4:10]), ints[2])
    if c == 2:
        return OnboardEstimate(sid, t, tuple(fl[0:4]), tuple(fl[4:7]), tuple(fl[7:28]), ints[1], ints[2])
    return PayloadStatus(sid, t, ints[1], ints[2], ints[3], ints[4], ints[5], fl[0])


class ReorderBuffer:
    """Puts samples of one payload in payload-time order within ``window_us`` of payload time (module docstring).

    ``add`` takes a sample with its tag (the station's: receive time and link snapshot); ``release`` returns the
    ``(sample, tag)`` pairs that can go, in order; ``flush`` the rest. ``late`` and ``duplicate`` count the samples
    refused. ``rank_of`` maps a sample type to its rank (``KIND``'s code for the classes a row holds). The table
    grows (doubling) when it is full.
    """

    _TABLE = ("heap", "keys", "ints", "floats", "link", "has_row", "has_item")

    def __init__(self, window_us: int, rank_of: dict, capacity: int = 256) -> None:
        self.window_us = window_us
        self._rank_of = rank_of
        self.state = np.zeros(1, REORDER_STATE)
        s = self.state[0]
        s["newest"] = s["released_until"] = _NEVER
        s["free_n"] = capacity
        self.heap = np.zeros(capacity, _i8)  # slots, a binary heap of the first ``n``
        self.keys = np.zeros((capacity, 4), _i8)  # per slot: time (µs), rank, arrival sequence, identity
        self.edge = np.zeros((EDGE_MAX, 2), _i8)  # rank and identity of the samples released at the edge time
        self.ints = np.zeros((capacity, ROW_INTS), _i8)
        self.floats = np.zeros((capacity, ROW_FLOATS), np.float64)
        self.link = np.zeros((capacity, ROW_LINK), _i8)
        self.has_row = np.zeros(capacity, _i8)  # the slot's row is written (by the kernel, or at its import)
        self.has_item = np.zeros(capacity, _i8)  # the slot holds a Python sample and tag (``items``)
        self.free = np.arange(capacity - 1, -1, -1, dtype=_i8)  # free slots, the first ``free_n``
        self.items: list = [None] * capacity
        self.late = 0
        self.duplicate = 0

    def _grow(self) -> None:
        """Double the table (it is full: every slot is in the heap)."""
        cap = len(self.heap)
        for name in self._TABLE:
            a = getattr(self, name)
            b = np.zeros((2 * cap,) + a.shape[1:], a.dtype)
            b[:cap] = a
            setattr(self, name, b)
        s = self.state[0]
        nf = int(s["free_n"])
        free = np.zeros(2 * cap, _i8)
        free[:nf] = self.free[:nf]
        free[nf:nf + cap] = np.arange(2 * cap - 1, cap - 1, -1)
        self.free = free
        s["free_n"] = nf + cap
        self.items += [None] * cap

    @property
    def pending(self) -> int:
        """Samples in the window, not yet released."""
        return int(self.state[0]["n"])

    @property
    def released_until(self) -> int:
        return int(self.state[0]["released_until"])

    def add(self, s, tag) -> None:
        """Take a sample without releasing anything yet (``release`` after a whole raw unit)."""
        t = s.time_us
        if t < self.state[0]["released_until"]:
            self.late += 1
            return
        rank, ident = self._rank_of[type(s)], ident_of(s)
        if seen(self.state, self.heap, self.keys, self.edge, t, rank, ident):
            self.duplicate += 1
            return
        slot = push(self.state, self.heap, self.keys, self.free, t, rank, ident)
        if slot == FULL:
            self._grow()
            slot = push(self.state, self.heap, self.keys, self.free, t, rank, ident)
        self.items[slot] = (s, tag)
        self.has_item[slot] = 1
        self.has_row[slot] = 0

    def push(self, s, tag) -> list:
        self.add(s, tag)
        return self.release()

    def release(self) -> list:
        """Samples older than the newest by more than the window, in order."""
        return self._release(False)

    def flush(self) -> list:
        return self._release(True)

    def _release(self, flush: bool) -> list:
        out = []
        st, heap, keys, free, edge, w = self.state, self.heap, self.keys, self.free, self.edge, self.window_us
        while True:
            slot = pop_ready(st, heap, keys, free, edge, w, flush)
            if slot < 0:
                break
            if self.has_item[slot]:
                out.append(self.items[slot])
                self.items[slot] = None
                self.has_item[slot] = 0
            else:  # pushed by the kernel: its sample from its row
                t, kind, _, _ = keys[slot].tolist()
                ln = self.link[slot].tolist()
                out.append((sample_of_row(kind, t, self.ints[slot].tolist(), self.floats[slot].tolist()),
                            (ln[4], LinkSnapshot(ln[0], ln[1], ln[2], ln[3]))))
        return out

    def pending_slots(self) -> np.ndarray:
        """The slots in the window (heap order)."""
        return self.heap[:int(self.state[0]["n"])].copy()


def warm_up() -> None:
    """Load (or compile) ``seen``, ``push`` and ``pop_ready`` now, as the per-item station calls them."""
    ro = ReorderBuffer(0, {GyroSample: 0})
    ro.add(GyroSample(1, 1, 1, (0.0, 0.0, 0.0, 0.0), 0, 20.0), (0, LinkSnapshot(0, 0, 0, 0)))
    ro.release()
    ro.flush()
