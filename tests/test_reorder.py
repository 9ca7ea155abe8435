"""The reorder window (gse/station/reorder.py) against a readable oracle of its documented rule (heapq)."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate
from gse.station.reorder import LinkSnapshot, ReorderBuffer, row_of_sample, sample_of_row

RANK = {GyroSample: 0, AcsAttitude: 1, OnboardEstimate: 2}
COV3 = (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4)


class Oracle:
    """The rule as docs/architecture.md states it: release in (time, rank, arrival) order what is older than the
    newest by more than the window; a sample older than the last released is late; a repeat of (type, time,
    counter) is a duplicate."""

    def __init__(self, window_us):
        self.w, self.h, self.seq, self.newest, self.ru, self.seen = window_us, [], 0, -(1 << 62), -(1 << 62), set()
        self.late = self.duplicate = 0

    def add(self, s, tag):
        if s.time_us < self.ru:
            self.late += 1
            return
        key = (type(s), s.time_us, getattr(s, "counter", None))
        if key in self.seen:
            self.duplicate += 1
            return
        self.seen.add(key)
        heapq.heappush(self.h, (s.time_us, RANK[type(s)], self.seq, s, tag))
        self.seq += 1
        self.newest = max(self.newest, s.time_us)

    def release(self, flush=False):
        out = []
        while self.h and (flush or self.h[0][0] <= self.newest - self.w):
            t, _, _, s, tag = heapq.heappop(self.h)
            self.ru = t
            out.append((s, tag))
        return out


def _stream(seed, n):
    """Samples of three kinds with jittered arrival: reordered, late, repeated and equal-time ones."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = 100_000 * (k // 3) + int(rng.integers(-400_000, 400_000)) * (rng.random() < 0.3)
        c = k % 3
        if c == 0:
            s = GyroSample(1, t, k // 3, tuple(rng.normal(size=4).tolist()), 0, 20.0)
        elif c == 1:
            s = AcsAttitude(1, t, t - 7, (0.0, 0.0, 0.0, 1.0), COV3, k // 3)
        else:
            s = OnboardEstimate(1, t, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), tuple([1e-6] * 21), 0xF, 0)
        out.append(s)
        if rng.random() < 0.05:
            out.append(s)  # an exact duplicate
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_reorder_window_follows_the_rule_and_grows(seed):
    a, o = ReorderBuffer(300_000, RANK, capacity=2), Oracle(300_000)  # a tiny table: it must grow
    got, want = [], []
    for i, s in enumerate(_stream(seed, 3000)):
        tag = (i, LinkSnapshot(i, 0, 0, 0))
        a.add(s, tag)
        o.add(s, tag)
        if i % 3 == 0:  # released once per raw unit of three
            got += a.release()
            want += o.release()
    got += a.flush()
    want += o.release(flush=True)
    assert got == want and len(got) > 2500
    assert (a.late, a.duplicate) == (o.late, o.duplicate) and a.late > 50 and a.duplicate > 50
    assert len(a.heap) > 2 and a.pending == 0


def test_a_row_gives_back_its_sample_and_tag():
    """``row_of_sample`` and ``sample_of_row`` (the kernel's form of a slot) are each other's inverse."""
    for s in _stream(4, 30)[:6]:
        ints, floats, link = row_of_sample(s, (99, LinkSnapshot(1, 2, 3, 4)))
        assert sample_of_row(RANK[type(s)], s.time_us, ints, floats) == s and link == [1, 2, 3, 4, 99]
