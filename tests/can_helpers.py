"""Shared pieces of the CAN tests: one sample of every type, float32 rounding, a realistic downlink stream."""

from __future__ import annotations

import dataclasses
import math
import struct

from decoders.can import CanEncoder
from decoders.samples import AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus

COV6 = tuple(1e-6 if i in (0, 6, 11, 15, 18, 20) else 1.234e-9 * (i + 1) for i in range(21))


def f32(x: float) -> float:
    """``x`` as the wire's float32 gives it back."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def as_wire(sample):
    """``sample`` with every float field rounded to float32 (what any link carrying float32 returns)."""
    changes = {}
    for f in dataclasses.fields(sample):
        v = getattr(sample, f.name)
        if isinstance(v, float):
            changes[f.name] = f32(v)
        elif isinstance(v, tuple):
            changes[f.name] = tuple(f32(x) for x in v)
    return dataclasses.replace(sample, **changes)


def quat(angle: float) -> tuple:
    return (0.6 * math.sin(angle / 2), 0.0, 0.8 * math.sin(angle / 2), math.cos(angle / 2))


def one_of_each(system_id: int = 7, t: int = 1_000_000) -> list:
    """One sample of every type (downlink then uplink), with values that use the full width of the fields."""
    return [
        GyroSample(system_id, t, 4_000_000_123, (0.1234567, -1.5, 3.0e-7, 5.2), 0x31, 21.37),
        AcsAttitude(system_id, t + 10, t - 90_000, quat(0.3), (2.5e-5, 1e-8, -2e-8, 2.6e-5, 3e-9, 3.1e-5), 65535),
        OnboardEstimate(system_id, t + 20, quat(0.31), (1.1e-4, -2.2e-4, 3.3e-4), COV6, 0b1011, 0x05),
        PayloadStatus(system_id, t + 30, 2, 123_456, 1_000, 17, 2, 0.4375),
        AcsStimulus(system_id, t - 80_000, quat(-1.2), (1e-5, 0.0, 0.0, 1e-5, 0.0, 1e-5), 40_000),
        FilterReset(system_id, 3),
    ]


def downlink(n_steps: int, system_id: int = 1, t0: int = 1_000_000) -> list:
    """Samples of ``n_steps`` 10 Hz steps: gyro + estimate each step, ACS attitude and status every 10th."""
    out = []
    for k in range(n_steps):
        t = t0 + k * 100_000
        q = quat(0.01 * k)
        out.append(GyroSample(system_id, t, k, (0.1, -0.05, 0.02, 0.03 + 1e-3 * k), 0, 21.5))
        out.append(OnboardEstimate(system_id, t + 50, q, (1e-4, -2e-4, 3e-4), COV6, 0xF, 1))
        if k % 10 == 0:
            out.append(AcsAttitude(system_id, t + 20, t, q, (1e-5, 0, 0, 1e-5, 0, 1e-5), k // 10))
            out.append(PayloadStatus(system_id, t + 30, 2, k, k // 10, 0, 0, 0.3))
    return out


def encode_all(samples, system_id=None) -> list:
    enc = CanEncoder(system_id)
    return [f for s in samples for f in enc.encode(s)]
