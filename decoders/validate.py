"""Value checks applied to every decoded sample before it leaves a decoder.

A sample that fails a check is not passed on: the decoder counts it in ``LinkStats.rejected`` under the reason
name, so nothing is dropped silently. Reasons:

- ``non_finite``: a NaN or infinity in any float field;
- ``quaternion_norm``: ``| |q| - 1 | > quaternion_norm_tol``;
- ``rate_beyond_full_scale``: a gyro rate with ``|s_i| > gyro_full_scale_rad_s * (1 + 1e-6)``;
- ``covariance_negative``: a negative variance on the diagonal;
- ``time_backwards``: a payload time more than ``reorder_window_s`` before the newest accepted one of the same
  stream;
- ``time_jump``: a payload time more than ``max_time_jump_s`` after the newest accepted one of the same stream.

A stream is ``(system_id, sample type)``. A time at or up to ``reorder_window_s`` before the stream's newest is
accepted without moving the newest: it is the link's jitter (or a repeat of a packet), and the station's reorder
window of the same span puts it in order, or counts it as late or as a duplicate (``gse.station.pipeline``). The station
passes its ``reorder_window_s`` (``StationConfig.limits()``); a decoder used alone has 0, so only a repeat of the
newest time passes. After ``clock_reset_after`` consecutive samples that agree with each other but not with the
old time line (a payload reboot), the new time line is accepted and the counter ``clock_resets`` goes up: a reboot
must not blind the station for the rest of the pass.

The time line is one function, ``time_step`` (scalars in, scalars out, compiled): ``Validator.check`` calls its
Python form per sample, the CAN decoder's compiled pass per row of a block (``bulk_can``), and the block station's
kernel per row (``gse.station.block_station.run_kernel``, on the stream's time line as ``Validator.time_line``
gives it and ``set_time_line`` takes it back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .samples import KIND, AcsAttitude, AcsStimulus, GyroSample, OnboardEstimate, PayloadStatus

DEFAULT_GYRO_FULL_SCALE_RAD_S = math.radians(300.0)

#: ``value_reason`` codes: index into this tuple (0: accepted).
VALUE_REASONS = (None, "non_finite", "quaternion_norm", "rate_beyond_full_scale", "covariance_negative")
#: Sample kinds of a value row (``value_reason``): the row's layout per kind is the sample's float fields in order.
GYRO, ATTITUDE, ESTIMATE, STATUS = (KIND[c] for c in (GyroSample, AcsAttitude, OnboardEstimate, PayloadStatus))


@dataclass
class Limits:
    """Acceptance limits for decoded values (SI)."""

    gyro_full_scale_rad_s: float = DEFAULT_GYRO_FULL_SCALE_RAD_S
    quaternion_norm_tol: float = 1e-3
    max_time_jump_s: float = 600.0
    clock_reset_after: int = 5
    #: payload time a sample may lie behind the newest of its stream and still pass (the station's reorder window)
    reorder_window_s: float = 0.0


def jump_us(limits: Limits) -> int:
    """The largest integer ``dt`` (µs) with ``dt <= max_time_jump_s * 1e6`` (0 for NaN or a negative limit, at most
    2**64 - 1): ``time_step``'s ``jmax``, so the comparison is exact on integer times."""
    j = limits.max_time_jump_s * 1e6
    if j != j or j < 0:
        return 0
    if j >= 2**64 - 1:
        return 2**64 - 1
    return int(math.floor(j))


def window_us(limits: Limits) -> int:
    """``reorder_window_s`` in whole µs (as the station's reorder window takes it): how far behind the newest
    time of its stream a sample may be and still pass the time check."""
    return int(limits.reorder_window_s * 1e6)


@njit(cache=True)
def value_reason(kind, row, full_scale_rad_s, quaternion_norm_tol):
    """The value checks of one sample as a row of its float fields (``kind``: GYRO rates(4) + temperature;
    ATTITUDE q(4) + cov(6); ESTIMATE q(4) + bias(3) + cov(21); STATUS cpu_load): 0 if acceptable, else the
    ``VALUE_REASONS`` code. The one implementation of the rule: ``Validator`` calls it per sample, the CAN
    decoder per block (``value_reasons``) and the block station's kernel per row."""
    n = 5 if kind == GYRO else 10 if kind == ATTITUDE else 28 if kind == ESTIMATE else 1
    for j in range(n):
        if not math.isfinite(row[j]):
            return 1
    if kind == GYRO:
        fs = full_scale_rad_s * (1.0 + 1e-6)
        for j in range(4):
            if abs(row[j]) > fs:
                return 3
        return 0
    if kind == STATUS:
        return 0
    if not abs(math.sqrt(row[0] * row[0] + row[1] * row[1] + row[2] * row[2] + row[3] * row[3]) - 1.0) \
            <= quaternion_norm_tol:
        return 2
    if kind == ATTITUDE:
        if row[4] < 0.0 or row[7] < 0.0 or row[9] < 0.0:
            return 4
    else:
        for j in (0, 6, 11, 15, 18, 20):
            if row[7 + j] < 0.0:
                return 4
    return 0


#: ``time_step`` reason codes, numbered after ``VALUE_REASONS`` (index into ``VALUE_REASONS + TIME_REASONS``).
TIME_BACKWARDS, TIME_JUMP = 5, 6
TIME_REASONS = ("time_backwards", "time_jump")


@njit(cache=True, nogil=True)
def time_step(t, has_last, last, count, prev, jmax, has_win, win, reset_after):
    """The time rule (the module docstring) for one sample at payload time ``t`` on its stream's time line.

    The stream's state: ``has_last``/``last``, the newest accepted time; ``count``/``prev``, how many consecutive
    refused samples agree with each other as a new time line (0: none) and the newest of them. ``jmax``: the
    largest forward step accepted (``jump_us``); ``win``: how far behind the newest a time passes, if ``has_win``
    (``window_us``); ``reset_after``: ``clock_reset_after``. Every time argument has one type per caller (Python
    ints, uint64 or int64), so no difference can wrap or round.

    Returns ``(reason, newest, last, count, prev, reset)``: ``reason`` 0 (accepted), ``TIME_BACKWARDS`` or
    ``TIME_JUMP``; ``newest``: ``t`` is now the stream's newest time (its first sample, a step ahead, or a clock
    reset); the stream's new state; ``reset``: this sample completed a clock reset (it is still refused)."""
    if not has_last:  # the stream's first sample
        return 0, True, t, count, prev, False
    if t > last and t - last <= jmax:  # ahead, within the jump limit
        return 0, True, t, 0, prev, False
    if t <= last and has_win and last - t <= win:  # at or behind the newest, within the reorder window: passed on
        return 0, False, last, 0, prev, False
    reason = TIME_BACKWARDS if t <= last else TIME_JUMP
    if count > 0 and t > prev and t - prev <= jmax:  # agrees with the refused ones before it: a new time line?
        count += 1
    else:
        count = 1
    if count >= reset_after:  # the new time line holds: it becomes the stream's
        return reason, True, t, 0, prev, True
    return reason, False, last, count, t, False


#: ``time_step`` as plain Python: what ``Validator.check`` calls per sample (cheaper than a compiled call from
#: Python; the same source text).
time_step_py = time_step.py_func


@njit(cache=True)
def value_reasons(kind, rows, full_scale_rad_s, quaternion_norm_tol):
    """``value_reason`` of every row of ``rows`` (an ``(N, fields)`` float64 array of samples of one ``kind``), as
    int8 codes: the same rule, a block of samples at a time (the CAN decoder's columns)."""
    out = np.zeros(rows.shape[0], dtype=np.int8)
    for i in range(rows.shape[0]):
        out[i] = value_reason(kind, rows[i], full_scale_rad_s, quaternion_norm_tol)
    return out


def value_row(s) -> tuple[int, tuple] | None:
    """``(kind, row)`` of a sample for ``value_reason`` (None for a sample with no value checks)."""
    if isinstance(s, GyroSample):
        return GYRO, (*s.rates, s.temperature_c)
    if isinstance(s, (AcsAttitude, AcsStimulus)):
        return ATTITUDE, (*s.q, *s.cov)
    if isinstance(s, OnboardEstimate):
        return ESTIMATE, (*s.q, *s.bias, *s.cov)
    if isinstance(s, PayloadStatus):
        return STATUS, (s.cpu_load,)
    return None


@dataclass
class Validator:
    """Checks samples one at a time; keeps the last accepted time of each stream."""

    limits: Limits = field(default_factory=Limits)
    clock_resets: int = 0
    _last: dict = field(default_factory=dict)  # (system_id, type) -> newest accepted time_us
    _pending: dict = field(default_factory=dict)  # (system_id, type) -> (count, last_time_us) on a new time line
    #: ``time_step``'s limits (``jump_us``, the window, ``clock_reset_after``): read once, as the CAN decoder does
    _time_limits: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        w = window_us(self.limits)
        self._time_limits = (jump_us(self.limits), w >= 0, w, self.limits.clock_reset_after)

    def check(self, sample) -> str | None:
        """Return ``None`` if ``sample`` is acceptable, else the rejection reason. Updates the stream's time."""
        reason = self._check_values(sample)
        if reason is not None:
            return reason
        t = getattr(sample, "time_us", None)
        if t is None:
            return None
        key = (sample.system_id, type(sample).__name__)
        last = self._last.get(key)
        count, prev = self._pending.get(key, (0, 0))
        reason, _, last, count, prev, reset = time_step_py(t, last is not None, last, count, prev, *self._time_limits)
        self._last[key] = last
        if count:
            self._pending[key] = (count, prev)
        else:
            self._pending.pop(key, None)
        if reset:
            self.clock_resets += 1
        return None if reason == 0 else TIME_REASONS[reason - TIME_BACKWARDS]

    def time_line(self, system_id: int, type_name: str) -> tuple[int | None, int, int]:
        """A stream's time line as ``time_step`` takes it: the newest accepted time (None before any), and the
        clock-reset candidate (how many refused samples agree as a new time line, 0: none; the newest of them)."""
        key = (system_id, type_name)
        count, prev = self._pending.get(key, (0, 0))
        return self._last.get(key), count, prev

    def set_time_line(self, system_id: int, type_name: str, newest: int, count: int, prev: int,
                      resets: int = 0) -> None:
        """A stream's time line as ``time_step`` left it elsewhere (the block kernel), with the clock resets it
        completed there."""
        key = (system_id, type_name)
        self._last[key] = newest
        if count:
            self._pending[key] = (count, prev)
        else:
            self._pending.pop(key, None)
        self.clock_resets += resets

    def _check_values(self, s) -> str | None:
        kr = value_row(s)
        if kr is None:
            return None
        lim = self.limits
        try:
            row = np.array(kr[1], np.float64)
        except (OverflowError, TypeError, ValueError):  # a hand-made sample with a value that is no float
            return "non_finite"
        return VALUE_REASONS[value_reason(kr[0], row, lim.gyro_full_scale_rad_s, lim.quaternion_norm_tol)]
