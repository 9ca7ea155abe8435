"""The one typed sample model shared by every transport and every path through the station.

Every decoder (MAVLink, CAN), every file reader, the MCAP re-decoder and the simulated payload produce these
objects, so live, recorded and simulated data reach the station in the same form.

Conventions (see docs/architecture.md):

- Units are SI: rad, rad/s, s. Names carry the unit where it is not SI (``time_us``, ``temperature_c``).
- Times stamped by the payload are integers in microseconds of the payload clock (``time_us``). Ground receive
  times are integers in nanoseconds of the host clock (``rx_time_ns``, the MCAP convention).
- Quaternions are scalar-last ``(q1, q2, q3, q4)``, q4 the scalar, Shuster's convention: ``A(q)`` maps reference
  (inertial) vectors into the body frame.
- Covariances are carried as the upper triangle, row-major: a 3×3 as ``(xx, xy, xz, yy, yz, zz)``, a 6×6 as 21
  numbers. Attitude errors are full angles (rad) in the body frame: ``q_true = δq(δθ) ⊗ q_est``.
- ``system_id`` names the payload the sample came from (MAVLink system id, CAN node id), so several payloads can
  share a link and be monitored apart.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Union

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Sym3 = tuple[float, float, float, float, float, float]
Sym6 = tuple[float, ...]  # 21 numbers


# Per-gyro status bits of GyroSample.status (gyro i = 0..3).
GYRO_SATURATED = 0x01  # shifted left by i: bit i
GYRO_FAULT = 0x10  # shifted left by i: bit 4 + i


def gyro_saturated(status: int, i: int) -> bool:
    """True if gyro ``i`` (0..3) reported saturation in a GyroSample status word."""
    return bool(status & (GYRO_SATURATED << i))


def gyro_faulted(status: int, i: int) -> bool:
    """True if gyro ``i`` (0..3) reported a self-test fault in a GyroSample status word."""
    return bool(status & (GYRO_FAULT << i))


@dataclass(frozen=True, slots=True)
class GyroSample:
    """One raw sample of the four tetrahedral gyros, as the payload read it.

    ``rates`` are rad/s along the four sense axes (not body rates). The sample stands for the interval
    ``[time_us, time_us + Δt)`` (zero-order hold forward), the rule both the payload and the reference follow.
    """

    system_id: int
    time_us: int
    counter: int  # sample counter, uint32, wraps
    rates: tuple[float, float, float, float]  # rad/s, sensor axes
    status: int  # GYRO_SATURATED << i | GYRO_FAULT << i
    temperature_c: float


@dataclass(frozen=True, slots=True)
class AcsAttitude:
    """An ACS attitude the payload received and used in its filter update.

    ``time_us`` is the payload time at which the payload applied the update (the time the reference applies it
    too): the stimulus' tag when it arrived in time, else the payload's first tick after it arrived.
    ``acs_time_us`` is the ACS's own time stamp (the tag) of the measurement, kept for latency analysis. ``cov`` is
    the 3×3 attitude-error covariance (rad², full angle, body frame), upper triangle.
    """

    system_id: int
    time_us: int
    acs_time_us: int
    q: Quat
    cov: Sym3
    counter: int  # ACS attitude sequence number as received, uint16


# Bits of OnboardEstimate.status.
EST_INITIALISED = 0x01
EST_ACS_REJECTED = 0x02  # the last ACS update was rejected by the onboard gate
EST_GYRO_EXCLUDED = 0x04  # the filter runs on a 3-gyro subset
EST_DIVERGED = 0x08  # the payload's own health check tripped


@dataclass(frozen=True, slots=True)
class OnboardEstimate:
    """The payload's own MEKF estimate after processing its inputs up to ``time_us``.

    ``bias`` is the body-frame gyro bias (rad/s). ``cov`` is the 6×6 covariance of the error state
    ``[δθ (rad, full angle, body); Δb (rad/s)]``, upper triangle row-major (21 numbers).
    ``gyros_in_use`` is a 4-bit mask (bit i = gyro i used).
    """

    system_id: int
    time_us: int
    q: Quat
    bias: Vec3
    cov: Sym6
    gyros_in_use: int
    status: int


# PayloadStatus.mode values.
MODE_BOOT = 0
MODE_IDLE = 1
MODE_RUNNING = 2
MODE_FAULT = 3


@dataclass(frozen=True, slots=True)
class PayloadStatus:
    """Payload heartbeat and health counters (1 Hz)."""

    system_id: int
    time_us: int
    mode: int
    gyro_count: int  # gyro samples taken since boot
    acs_accepted: int  # ACS updates applied since boot
    acs_rejected: int  # ACS updates rejected by the onboard gate since boot
    resets: int  # filter resets since boot
    cpu_load: float  # 0..1


@dataclass(frozen=True, slots=True)
class AcsStimulus:
    """Ground → payload (HIL): an ACS attitude for the payload's filter update.

    ``acs_time_us`` is the time the measurement is valid at, in the payload's clock (a time tag: the station sends
    the stimulus ahead of it and the payload applies it when its clock reaches the tag); ``cov`` as in AcsAttitude.
    """

    system_id: int  # target payload
    acs_time_us: int
    q: Quat
    cov: Sym3
    counter: int  # uint16 sequence


RESET_ATTITUDE = 0x01
RESET_BIAS = 0x02
RESET_ALL = RESET_ATTITUDE | RESET_BIAS


@dataclass(frozen=True, slots=True)
class FilterReset:
    """Ground → payload: reset the onboard filter's attitude and/or bias state and covariance."""

    system_id: int  # target payload
    what: int  # RESET_ATTITUDE | RESET_BIAS


Sample = Union[GyroSample, AcsAttitude, OnboardEstimate, PayloadStatus, AcsStimulus, FilterReset]

#: Samples the payload sends to the ground. A type's index here is its *kind code* everywhere (the row tables of the
#: block station, ``decoders.validate.value_reason``'s ``kind``, the reorder window's rank of samples stamped with
#: one payload time).
DOWNLINK_TYPES = (GyroSample, AcsAttitude, OnboardEstimate, PayloadStatus)
#: A downlink sample type's kind code.
KIND = {c: i for i, c in enumerate(DOWNLINK_TYPES)}
#: Commands the ground sends to the payload.
UPLINK_TYPES = (AcsStimulus, FilterReset)


def fast_constructor(cls):
    """A constructor for the frozen, slotted dataclass ``cls`` (a sample type, ``CanFrame``) that sets the slots
    directly, taking the fields positionally in their order.

    It builds the same object as ``cls(...)`` (equal, same hash) in about half the time: a frozen dataclass's
    ``__init__`` goes through ``object.__setattr__`` once per field, this calls each slot's setter. Generated like
    the dataclass ``__init__`` itself. Classes with ``__post_init__`` or without slots get ``cls`` itself.
    """
    names = [f.name for f in dataclasses.fields(cls)]
    if hasattr(cls, "__post_init__") or not all(n in getattr(cls, "__slots__", ()) for n in names):
        return cls
    env = {"new": object.__new__, "cls": cls, **{f"set_{n}": cls.__dict__[n].__set__ for n in names}}
    body = "".join(f"    set_{n}(o, {n})\n" for n in names)
    exec(f"def make({', '.join(names)}):\n    o = new(cls)\n{body}    return o\n", env)  # noqa: S102
    return env["make"]
