"""Shared sample sets for the MAVLink tests (not a test module)."""

from __future__ import annotations

import math
import struct

from decoders.samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus)

SYS = 42
COV3 = (1e-4, 1e-6, -2e-6, 2e-4, 3e-7, 3e-4)
COV6 = tuple(1e-3 / (i + 1) if i in (0, 6, 11, 15, 18, 20) else 1e-7 * (i - 10) for i in range(21))


def qn(a: float) -> tuple:
    """A unit quaternion (rotation ``a`` rad about a skew axis), scalar-last."""
    s = math.sin(a / 2) / math.sqrt(3)
    return (s, -s, s, math.cos(a / 2))


def every_sample(i: int = 0, sysid: int = SYS) -> list:
    """One sample of every type, values varied by ``i``; times increase with ``i``."""
    t = 1_000_000 + 100_000 * i
    return [
        GyroSample(sysid, t, i, (0.01 * i, -0.2, 0.3, -0.4 + 0.001 * i), 0x21, 24.5 + 0.01 * i),
        AcsAttitude(sysid, t + 1, t - 5000, qn(0.1 + 0.01 * i), COV3, i & 0xFFFF),
        OnboardEstimate(sysid, t + 2, qn(0.2 + 0.01 * i), (1e-4, -2e-4, 3e-4 * i), COV6, 0x0F, 0x01),
        PayloadStatus(sysid, t + 3, 2, 10 * i, i, 0, 1, 0.25),
        AcsStimulus(sysid, t - 4000, qn(0.3 + 0.01 * i), COV3, i & 0xFFFF),
        FilterReset(sysid, 3),
    ]


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def assert_same(got, want) -> None:
    """Equal up to the wire's float32 rounding (ints exactly)."""
    assert type(got) is type(want)
    for name in want.__dataclass_fields__:
        g, w = getattr(got, name), getattr(want, name)
        if isinstance(w, tuple):
            assert len(g) == len(w), name
            for a, b in zip(g, w):
                assert a == f32(b), (name, a, b)
        elif isinstance(w, float):
            assert g == f32(w), (name, g, w)
        else:
            assert g == w, (name, g, w)
