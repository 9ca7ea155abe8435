"""The station's reference filter: the reference MEKF (batch of one) fed with exactly the payload's inputs.

The filter runs on the compiled kernel (:mod:`gse.estimation.kernel`, the same equations as
:class:`gse.estimation.mekf.Mekf`, checked against it to 1e-12 in tests/test_performance_paths.py).

Rules, stated once (docs/architecture.md):

- Time is the payload clock (int µs). A gyro sample holds its body rate ``u = W⁺ s`` from its time until the next
  sample (zero-order hold forward), as the payload does; the filter is propagated to each input's time with the
  held rate, in sub-steps of at most 1.5 gyro periods.
- The filter starts at the first ACS attitude: ``q̂ = q_m``, ``b̂ = 0``, ``P = diag(R, σ_b0² I)``.
- An ACS attitude is applied at the payload's receive time ``time_us`` (when the payload applied it).
- Missing gyro samples (a jump in the sample counter) are bridged by holding the last rate across the gap, and the
  attitude covariance is widened by what holding one noisy sample for the whole gap adds (see
  ``_inflate_for_held_rate``); missing ACS attitudes (a jump in their counter) are simply absent. Both are reported as gaps, so the monitor can suspend
  the comparison instead of reading a lossy link as a wrong onboard filter.
- When the monitor isolates a faulty gyro, ``rewind_without(i, ...)`` restarts from the last checkpoint before the
  change and continues on the other three (``W₃⁻¹``), its bias estimate carried to the 3-gyro body bias
  (``b̂ + p̂ gᵢ``, ``gᵢ = W₋ᵢ⁻¹v₋ᵢ``, p̂ the parity at the checkpoint) and ``P_bb`` widened by that correction's
  variance; a saturated gyro is left out for its sample.
- The process noise follows the gyros the held rate came from: ``σ²(WᵀW)⁻¹`` with four, ``σ²(W₋ᵢᵀW₋ᵢ)⁻¹`` without
  gyro i (rate noise and bias walk alike; docs/estimation.md).

Each input's rule is one compiled function on named state (``REFERENCE_STATE``, with the constants of
``REFERENCE_MODEL``): ``on_gyro``, ``on_acs`` and ``propagate_to``. :class:`ReferenceFilter` (one item at a time) and
the block kernel (``gse.station.block_station.run_kernel``, a batch in one call) call the same functions on the same
state, so the reference is fed one way whichever path the data takes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import math

from numba import njit

from decoders.samples import AcsAttitude, GyroSample

from gse.estimation import kernel as K
from gse.estimation.geometry import Geometry
from gse.station.rules import CHECKPOINT, CHECKPOINT_ROWS, SATURATED, checkpoint, missing_between, named_record

_TRIU3 = np.triu_indices(3)
_TRIU6 = np.triu_indices(6)


def sym_from_upper(values, n: int) -> np.ndarray:
    """Full symmetric n×n matrix from its upper triangle, row-major (6 numbers for 3×3, 21 for 6×6)."""
    m = np.zeros((n, n))
    iu = _TRIU3 if n == 3 else _TRIU6
    m[iu] = values
    return m + np.triu(m, 1).T


def upper_from_sym(m: np.ndarray) -> list[float]:
    """Upper triangle, row-major, of a symmetric matrix (the wire layout)."""
    iu = _TRIU3 if m.shape[0] == 3 else _TRIU6
    return [float(x) for x in m[iu]]


@dataclass(frozen=True)
class ReferenceSettings:
    """Noise model and start-up of the reference filter (SI, body frame after W⁺ unless stated)."""

    geometry: Geometry
    gyro_rate_hz: float
    sigma_v: np.ndarray  # (3,) rad/√s
    sigma_u: np.ndarray  # (3,) rad/s^1.5
    initial_bias_sigma: float  # rad/s per axis
    nis_gate: float | None = 16.27


@dataclass
class Gap:
    """Inputs the reference did not get: ``what`` is "gyro" or "acs", ``count`` how many, from ``time_us``."""

    what: str
    count: int
    time_us: int


def _gap(what: str, counter: int, last: int | None, bits: int, time_us: int) -> Gap | None:
    """The samples missing between a ``bits``-wide wrapping counter's last value and this one (None if none; a
    step backwards — a repeat or a counter reset — is not a gap)."""
    if last is None:
        return None
    missing = missing_between(last, counter, bits)
    return Gap(what, missing, time_us) if missing else None


#: Rewind: the span of raw samples before the change time whose parity is fitted (a line) for the bias correction.
REWIND_FIT_S = 20.0


def three_gyro_noise(settings: ReferenceSettings) -> list[np.ndarray]:
    """The continuous-time ``GQGᵀ`` (6, 6) of the reference without gyro i, for i = 0..3: rate noise
    ``σ_s²(W₋ᵢᵀW₋ᵢ)⁻¹`` and bias walk ``σ_w²(W₋ᵢᵀW₋ᵢ)⁻¹``, with the per-sensor densities σ_s² (rad²/s) and σ_w²
    (rad²/s³) recovered from the 4-gyro body values (``σ_v² = σ_s² diag((WᵀW)⁻¹)``, gse/station/config.py). For the regular
    tetrahedron ``(W₋ᵢᵀW₋ᵢ)⁻¹ = ¾I + (9/4) hᵢhᵢᵀ`` (Sherman–Morrison on ``(4/3)I − hᵢhᵢᵀ``): √3 σ along hᵢ."""
    W = settings.geometry.W
    d4 = np.diag(np.linalg.inv(W.T @ W))
    ss = float(np.mean(np.asarray(settings.sigma_v, dtype=float) ** 2 / d4))
    sw = float(np.mean(np.asarray(settings.sigma_u, dtype=float) ** 2 / d4))
    out = []
    for i in range(4):
        w3 = W[[k for k in range(4) if k != i]]
        m = np.linalg.inv(w3.T @ w3)
        g = np.zeros((6, 6))
        g[:3, :3], g[3:, 3:] = ss * m, sw * m
        out.append(g)
    return out



_i8, _f8 = np.int64, np.float64

#: One payload's reference state besides the filter's ``q`` (4,), ``b`` (3,) rad/s and ``P`` (6, 6) arrays.
#: ``has_*`` say whether the field next to it holds a value yet.
REFERENCE_STATE = np.dtype([
    ("started", _i8),  # the filter has started (at the first ACS attitude)
    ("has_time", _i8), ("time_us", _i8),  # filter time (payload clock, µs), from the first input on
    ("has_counter", _i8, 2), ("counter", _i8, 2),  # the last input counter of each stream (GYRO, ACS)
    ("gyro_used", _i8), ("acs_used", _i8),  # inputs taken
    ("updates", _i8), ("rejected", _i8),  # ACS updates applied / refused by the NIS gate
    ("nis", _f8),  # the last update's NIS (NaN when not attempted)
    ("has_last_nis", _i8), ("last_nis", _f8),  # the last ACS input's NIS after the start (NaN: not attempted)
    ("last_accepted", _i8),  # whether the gate accepted it (-1 before any ACS input)
    ("u", _f8, 3),  # the held body rate (rad/s)
    ("noise_out", _i8),  # the gyro the held rate and the process noise leave out (-1: none, the four-gyro model)
    ("excluded", _i8),  # the gyro left out after GYRO_FAULT isolated it (-1: none)
    ("saturated_samples", _i8),  # gyro samples with a saturation bit (that gyro left out for the sample)
    ("unobservable_samples", _i8),  # samples with two or more gyros unusable (the previous rate held)
    ("recent_n", _i8),  # raw readings written to the ``recent`` ring while a gyro is excluded
])

#: The reference's constants (``reference_model``, every field set by name).
REFERENCE_MODEL = np.dtype([
    ("qd", _f8, (5, 6)),  # diag of GQGᵀ (rad²/s rate, rad²/s³ bias): row 0 four gyros, row 1 + i without gyro i
    ("qoff", _f8, (5, 6, 6)),  # its off-diagonal part
    ("has_off", _i8, 5),  # whether that row has one (propagate with the full GQGᵀ)
    ("pinv", _f8, (3, 4)),  # W⁺
    ("inv3", _f8, (4, 3, 3)),  # W₋ᵢ⁻¹: the body rate from the other three gyros
    ("hold_var", _f8, 3),  # σ_v² × one gyro period (rad²): what holding one sample adds per period (gap rule)
    ("max_step_s", _f8),  # propagation sub-step, 1.5 gyro periods
    ("gate", _f8),  # NIS gate (inf: none)
    ("bias_var0", _f8, 3),  # initial bias variance (rad²/s²)
])


def reference_model(settings: ReferenceSettings) -> np.ndarray:
    """The ``REFERENCE_MODEL`` record of ``settings``."""
    W = settings.geometry.W
    sv = np.broadcast_to(np.asarray(settings.sigma_v, dtype=float), (3,))
    su = np.broadcast_to(np.asarray(settings.sigma_u, dtype=float), (3,))
    qd = np.zeros((5, 6))
    qoff = np.zeros((5, 6, 6))
    qd[0] = np.concatenate([sv * sv, su * su])
    for i, g in enumerate(three_gyro_noise(settings)):
        qd[1 + i] = np.diag(g)
        qoff[1 + i] = g - np.diag(np.diag(g))
    inv3 = np.stack([np.linalg.inv(W[[k for k in range(4) if k != i]]) for i in range(4)])
    b0 = np.broadcast_to(np.asarray(settings.initial_bias_sigma, dtype=float), (3,))
    return named_record(
        REFERENCE_MODEL, "reference model", qd=qd, qoff=qoff, has_off=np.any(qoff != 0.0, axis=(1, 2)),
        pinv=settings.geometry.pinv, inv3=inv3, hold_var=sv * sv / settings.gyro_rate_hz,
        max_step_s=1.5 / settings.gyro_rate_hz, gate=math.inf if settings.nis_gate is None else settings.nis_gate,
        bias_var0=b0 * b0)


def reference_state() -> np.ndarray:
    """A fresh ``REFERENCE_STATE`` (one row): not started, nothing taken, no gyro left out."""
    rs = np.zeros(1, REFERENCE_STATE)
    rs[0]["noise_out"] = rs[0]["excluded"] = rs[0]["last_accepted"] = -1
    rs[0]["nis"] = np.nan
    return rs


#: Input streams (``REFERENCE_STATE.counter``): the gyro samples' 32-bit counter, the ACS attitudes' 16-bit one.
GYRO, ACS = 0, 1


@njit(cache=True)
def _input_gap(s, stream, counter, bits):
    """Inputs missing on ``stream`` between its last counter and ``counter`` (a ``bits``-wide wrapping counter:
    ``missing_between``; 0 for the first); records ``counter``."""
    missing = missing_between(s.counter[stream], counter, bits) if s.has_counter[stream] != 0 else 0
    s.has_counter[stream] = 1
    s.counter[stream] = counter
    return missing


@njit(cache=True)
def _held(s):
    """The held rate as a plain array (the MEKF kernels are compiled for plain arrays, not a record's field)."""
    u = np.empty(3)
    u[0], u[1], u[2] = s.u[0], s.u[1], s.u[2]
    return u


@njit(cache=True)
def propagate_to(rs, md, q, b, P, t_us):
    """Advance the filter to ``t_us`` with the held rate and the process noise of the gyros it came from (no-op
    before the start or for a time not ahead)."""
    s = rs[0]
    if s.started == 0 or s.has_time == 0 or t_us <= s.time_us:
        return
    m = md[0]
    dt = (t_us - s.time_us) * 1e-6
    i = s.noise_out + 1
    u = _held(s)
    if m.has_off[i] != 0:
        K.propagate_full(q, b, P, u, dt, m.qd[i], m.qoff[i], m.max_step_s)
    else:
        K.propagate(q, b, P, u, dt, m.qd[i], m.max_step_s)
    s.time_us = t_us


@njit(cache=True)
def hold(rs, md, r0, r1, r2, r3, saturated):
    """Hold the body rate of readings ``r0..r3`` (rad/s) until the next sample, leaving out the excluded gyro and
    those whose bit is set in ``saturated`` (a reading at full scale is no measurement): ``W⁺r`` with all four,
    ``W₋ᵢ⁻¹r₋ᵢ`` without gyro i, and that gyro's process noise; with two or more left out the rate is unobservable
    and the previous rate and noise are kept (``unobservable_samples``)."""
    s = rs[0]
    m = md[0]
    out = saturated & SATURATED
    if s.excluded >= 0:
        out |= 1 << s.excluded
    n_out = 0
    gone = -1
    for i in range(4):
        if out & (1 << i):
            n_out += 1
            gone = i
    if n_out >= 2:
        s.unobservable_samples += 1
        return
    u = s.u
    if n_out == 0:
        for a in range(3):
            u[a] = m.pinv[a, 0] * r0 + m.pinv[a, 1] * r1 + m.pinv[a, 2] * r2 + m.pinv[a, 3] * r3
    else:
        r = (r0, r1, r2, r3)
        w = m.inv3[gone]
        for a in range(3):
            acc = 0.0
            j = 0
            for k in range(4):
                if k != gone:
                    acc += w[a, j] * r[k]
                    j += 1
            u[a] = acc
    s.noise_out = gone


@njit(cache=True)
def on_gyro(rs, md, q, b, P, recent, t_us, counter, r0, r1, r2, r3, status):
    """A gyro sample (payload time ``t_us``, 32-bit ``counter``, sense-axis rates ``r0..r3`` rad/s, status bits):
    propagate to its time with the rate held so far, widen the attitude covariance when samples were missing (one
    noisy sample held for ``m + 1`` periods: ``σ_v²Δt (m+1)m`` more than the model's), then hold its rate. While a
    gyro is excluded its raw readings go to the ``recent`` ring (rows ``t_us, r0..r3, status``). Returns the number
    of samples missing before it (0: none)."""
    s = rs[0]
    missing = _input_gap(s, GYRO, counter, 32)
    sat = status & SATURATED
    if sat:
        s.saturated_samples += 1
    if s.started != 0:
        propagate_to(rs, md, q, b, P, t_us)
        if missing > 0:
            hv = md[0].hold_var
            for i in range(3):
                P[i, i] += hv[i] * (missing + 1) * missing
    else:
        s.has_time = 1
        s.time_us = t_us
    hold(rs, md, r0, r1, r2, r3, sat)
    if s.excluded >= 0:
        row = recent[s.recent_n % recent.shape[0]]
        row[0], row[1], row[2], row[3], row[4], row[5] = t_us, r0, r1, r2, r3, status
        s.recent_n += 1
    s.gyro_used += 1
    return missing


@njit(cache=True)
def on_acs(rs, md, q, b, P, cp, t_us, counter, qm, R):
    """An ACS attitude ``qm`` (scalar-last) with covariance ``R`` (3, 3; rad²), 16-bit ``counter``, applied at
    payload time ``t_us``. The first one starts the filter (``q̂ = q_m``, ``b̂ = 0``, ``P = diag(R, σ_b0²)``); later
    ones propagate to ``t_us``, keep a checkpoint (``cp`` ring, row ``acs_used`` mod its length) and update through
    the NIS gate. Returns ``(missing, updated, nis, accepted)``: ACS inputs missing before it, whether an update was
    tried (False at the start), its NIS (NaN when not attempted) and whether the gate accepted it."""
    s = rs[0]
    m = md[0]
    missing = _input_gap(s, ACS, counter, 16)
    if s.started == 0:
        n = math.sqrt(qm[0] * qm[0] + qm[1] * qm[1] + qm[2] * qm[2] + qm[3] * qm[3])
        for j in range(4):
            q[j] = qm[j] / n
        for j in range(6):
            for k in range(6):
                P[j, k] = 0.0
        for j in range(3):
            b[j] = 0.0
            P[3 + j, 3 + j] = m.bias_var0[j]
            for k in range(3):
                P[j, k] = R[j, k]
        s.started = 1
        s.has_time = 1
        s.time_us = t_us
        s.acs_used += 1
        s.last_accepted = 1
        return missing, False, np.nan, True
    propagate_to(rs, md, q, b, P, t_us)
    checkpoint(cp, s.acs_used % cp.shape[0], t_us, q, b, P, _held(s), qm, R)
    nis, code = K.update(q, b, P, qm, R, m.gate, True)
    if code == 1:
        s.updates += 1
    elif code == 2:
        s.rejected += 1
    if code == 0:
        nis = np.nan
    s.nis = nis
    s.acs_used += 1
    accepted = math.isfinite(nis) and nis <= m.gate
    s.has_last_nis = 1
    s.last_nis = nis
    s.last_accepted = 1 if accepted else 0
    return missing, True, nis, accepted


@njit(cache=True)
def record_numbers(rs, q, b, P, out):
    """The ``/reference/estimate`` record's numbers into ``out`` (float64, 29): q (4, scalar-last), b (3, rad/s),
    P's upper triangle (21, row-major), the last ACS input's NIS (NaN: none yet or not attempted)."""
    s = rs[0]
    for j in range(4):
        out[j] = q[j]
    for j in range(3):
        out[4 + j] = b[j]
    p = 7
    for a in range(6):
        for c in range(a, 6):
            out[p] = P[a, c]
            p += 1
    out[28] = s.last_nis if s.has_last_nis else np.nan


def warm_up() -> None:
    """Load (or compile) the reference's rules now, on throw-away data (not at the first telemetry sample)."""
    from gse.station.config import StationConfig

    ref = ReferenceFilter(StationConfig().reference_settings())
    ref.on_gyro(GyroSample(1, 1, 1, (0.0, 0.0, 0.0, 0.0), 0, 20.0))
    ref.on_acs(AcsAttitude(1, 2, 0, (0.0, 0.0, 0.0, 1.0), (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4), 0))
    ref.on_acs(AcsAttitude(1, 3, 1, (0.0, 0.0, 0.0, 1.0), (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4), 0))
    ref.as_dict(1)


def _opt(has, v):
    return v if has else None


class ReferenceFilter:
    """One payload's reference estimate, advanced sample by sample in payload time: a face over the compiled rules
    (``on_gyro``, ``on_acs``, ``propagate_to``) and their state (``state``: ``REFERENCE_STATE``; ``q``, ``b``, ``P``:
    the filter's arrays)."""

    def __init__(self, settings: ReferenceSettings) -> None:
        self.settings = settings
        self.geometry = settings.geometry
        self.model = reference_model(settings)
        self.state = reference_state()
        self._s = self.state[0]  # a view of the one row (fields by name)
        self.q = np.array([0.0, 0.0, 0.0, 1.0])
        self.b = np.zeros(3)
        self.P = np.zeros((6, 6))
        W = settings.geometry.W
        v = settings.geometry.parity
        # gᵢ = W₋ᵢ⁻¹ v₋ᵢ: W₋ᵢ⁻¹ s₋ᵢ = W⁺s + (v·s) gᵢ for any readings s (−1.5 hᵢ for the regular tetrahedron)
        self._g = [np.linalg.solve(W[[k for k in range(4) if k != i]], v[[k for k in range(4) if k != i]])
                   for i in range(4)]
        d4 = np.diag(np.linalg.inv(W.T @ W))
        #: per-sample variance of one gyro's noise (rad²/s²), from the body-frame model (gse/station/config.py)
        self._sample_var = float(np.mean(np.asarray(settings.sigma_v, dtype=float) ** 2 / d4)) * settings.gyro_rate_hz
        self.checkpoints = np.zeros(CHECKPOINT_ROWS, CHECKPOINT)  # row acs_used % rows: before each ACS update
        self.rewinds: list[dict] = []  # each rewind_without: when, from where, what it replayed
        self.rejoins: list[dict] = []  # each excluded gyro taken back (exclude_gyro(None)): when, the parity used
        self._switched_us = -1  # the last time the bias estimate changed between its 3- and 4-gyro meanings
        #: the raw readings while a gyro is excluded (rows t_us, r0..r3, status), for taking it back
        self.recent = np.zeros((int(round(REWIND_FIT_S * settings.gyro_rate_hz)), 6))
        self._period_us = int(round(1e6 / settings.gyro_rate_hz))
        self._R = np.empty((3, 3))
        self._qm = np.empty(4)

    # ------------------------------------------------------------------ the state, by name
    initialised = property(lambda self: bool(self._s["started"]), doc="the filter has started (first ACS attitude)")
    time_us = property(lambda self: _opt(self._s["has_time"], int(self._s["time_us"])),
                       doc="filter time (payload µs), None before any input")
    gyro_used = property(lambda self: int(self._s["gyro_used"]), doc="gyro samples taken")
    acs_used = property(lambda self: int(self._s["acs_used"]), doc="ACS attitudes taken")
    updates = property(lambda self: int(self._s["updates"]), doc="ACS updates applied")
    rejected = property(lambda self: int(self._s["rejected"]), doc="ACS updates refused by the NIS gate")
    last_nis = property(lambda self: _opt(self._s["has_last_nis"], float(self._s["last_nis"])),
                        doc="the last ACS update's NIS (NaN: not attempted; None before any)")
    last_accepted = property(lambda self: None if self._s["last_accepted"] < 0 else bool(self._s["last_accepted"]),
                             doc="whether the gate accepted the last ACS input (None before any)")
    last_gyro_counter = property(lambda self: _opt(self._s["has_counter"][GYRO], int(self._s["counter"][GYRO])))
    last_acs_counter = property(lambda self: _opt(self._s["has_counter"][ACS], int(self._s["counter"][ACS])))
    saturated_samples = property(lambda self: int(self._s["saturated_samples"]),
                                 doc="gyro samples with a saturation bit: that gyro left out for the sample")
    unobservable_samples = property(lambda self: int(self._s["unobservable_samples"]),
                                    doc="samples with two or more gyros unusable: the previous rate held")
    excluded_gyro = property(lambda self: None if self._s["excluded"] < 0 else int(self._s["excluded"]),
                             doc="the gyro left out since GYRO_FAULT isolated it (None: all four)")
    three_gyro_noise = property(lambda self: bool(self._s["noise_out"] >= 0),
                                doc="the held rate, and so the process noise, is a 3-gyro one (excluded or saturated)")

    @property
    def held_rate(self) -> np.ndarray:
        """The body rate held from the last gyro sample (rad/s): ``ω̂ + b̂`` as the reference predicts it until the
        next sample."""
        return self._s["u"].copy()

    # ------------------------------------------------------------------ inputs
    def on_gyro(self, s: GyroSample) -> Gap | None:
        """Take a gyro sample (``on_gyro``). Returns a Gap if samples were missing."""
        r0, r1, r2, r3 = s.rates
        missing = on_gyro(self.state, self.model, self.q, self.b, self.P, self.recent, s.time_us, s.counter,
                          r0, r1, r2, r3, s.status)
        return Gap("gyro", missing, s.time_us) if missing else None

    def on_acs(self, a: AcsAttitude) -> tuple[float | None, bool, Gap | None]:
        """Apply an ACS attitude at its time (``on_acs``). Returns (NIS or None at start-up, accepted, gap)."""
        qm, R = self._qm, self._R
        qm[:] = a.q
        c = a.cov
        R[0, 0], R[0, 1], R[0, 2], R[1, 1], R[1, 2], R[2, 2] = c
        R[1, 0], R[2, 0], R[2, 1] = c[1], c[2], c[4]
        missing, updated, nis, accepted = on_acs(self.state, self.model, self.q, self.b, self.P, self.checkpoints,
                                                 a.time_us, a.counter, qm, R)
        gap = Gap("acs", missing, a.time_us) if missing else None
        return (float(nis) if updated else None), bool(accepted), gap

    def propagate_to(self, time_us: int) -> None:
        """Advance the filter to ``time_us`` with the held rate (no-op before start or for times not ahead)."""
        propagate_to(self.state, self.model, self.q, self.b, self.P, time_us)

    def _hold(self, rates, saturated: int) -> None:
        r0, r1, r2, r3 = (float(x) for x in rates)
        hold(self.state, self.model, r0, r1, r2, r3, int(saturated))

    def exclude_gyro(self, i: int | None) -> None:
        """Use only the other three gyros from now on (``None``: all four again).

        Taking an excluded gyro back is the rewind's bias carry-over in reverse: the 4-gyro body bias is the 3-gyro
        one minus ``p̂ gᵢ`` (p̂ the raw parity now, a line fitted to the last ``REWIND_FIT_S`` of readings), and
        P_bb grows by ``var(p̂) gᵢgᵢᵀ``; so a fault that is still there (a ramp whose GYRO_FAULT cleared while its
        parity shift was below the CUSUM's k) becomes a learned bias instead of a rate error."""
        j = self.excluded_gyro
        self._s["excluded"] = -1 if i is None else i
        if i is not None or j is None or not self.initialised:
            if i is not None and j is None:
                self._s["recent_n"] = 0
            return
        w = self.recent[:min(int(self._s["recent_n"]), len(self.recent))]
        p_hat, p_var, n = self._parity_at(w, self.time_us, self.time_us + 1)
        g = self._g[j]
        self.b -= p_hat * g
        self.P[3:, 3:] += p_var * np.outer(g, g)
        self._switched_us = self.time_us
        r2d = 180.0 / np.pi
        self.rejoins.append({"gyro": j, "at_s": self.time_us * 1e-6, "parity_dps": p_hat * r2d,
                             "parity_sigma_dps": float(np.sqrt(p_var)) * r2d, "parity_fit_samples": n})

    def rewind_without(self, gyro: int, change_us: int, gyro_window: np.ndarray, gyro_n: int) -> dict | None:
        """Exclude ``gyro`` from the time ``change_us`` on, as if it had been excluded then: restart from the last
        checkpoint before the change and replay what followed — the raw gyro samples of ``gyro_window`` (the
        monitor's: rows ``t_us, r0..r3, status``, ``gyro_n`` written) with the gyro left out, and the ACS updates of
        the checkpoints — to the filter's present time, so a fault isolated late leaves no transient in the
        reference. Returns what it did (None when no checkpoint before the change is kept: then only the
        exclusion, from now)."""
        self.exclude_gyro(gyro)
        if not self.initialised:
            return None
        cp = self.checkpoints
        n = min(self.acs_used, CHECKPOINT_ROWS)
        rows = sorted((cp[i] for i in range(n) if int(cp[i]["t_us"]) < change_us and cp[i]["t_us"] > 0),
                      key=lambda c: int(c["t_us"]))
        if not rows:
            return None
        start = rows[-1]
        t0 = int(start["t_us"])
        now = self.time_us
        g = gyro_window[:min(gyro_n, len(gyro_window))]
        g = g[(g[:, 0] > t0) & (g[:, 0] <= now)]
        if len(g) and gyro_n > len(gyro_window) and g[:, 0].min() > t0 + 2 * self._period_us:
            return None  # the gyro window no longer reaches back to the checkpoint
        acs = sorted((cp[i] for i in range(n) if t0 <= int(cp[i]["t_us"]) <= now), key=lambda c: int(c["t_us"]))
        self.q[:], self.b[:], self.P[:] = start["q"], start["b"], start["P"]
        # The 4-gyro bias estimate holds W⁺(b_s + fault); the 3-gyro body bias is W⁺b_s' + (v·b_s') gᵢ. Carry it
        # over with the parity p̂ at t0 (offset and fault alike, fitted from the raw readings before the change):
        # b̂ ← b̂ + p̂ gᵢ, and P_bb grows by var(p̂) gᵢgᵢᵀ (the fit's error, independent of the filter's: vW = 0).
        w = gyro_window[:min(gyro_n, len(gyro_window))]
        p_hat, p_var, n_fit = self._parity_at(w, t0, change_us)
        gi = self._g[gyro]
        self.b += p_hat * gi
        self.P[3:, 3:] += p_var * np.outer(gi, gi)
        held = w[w[:, 0] <= t0]
        s = self._s
        counters = (int(s["updates"]), int(s["rejected"]), float(s["nis"]), int(s["unobservable_samples"]))
        if len(held):
            last = held[np.argmax(held[:, 0])]
            self._hold(last[1:5], int(last[5]) & SATURATED)
        else:
            s["u"] = np.array(start["u"], dtype=float) + p_hat * gi
            s["noise_out"] = gyro
        s["time_us"] = t0
        # replay in payload-time order; at equal times a gyro sample before the ACS update (the station's rank)
        events = [(int(r[0]), 0, r) for r in g] + [(int(c["t_us"]), 1, c) for c in acs]
        events.sort(key=lambda e: (e[0], e[1]))
        gate = float(self.model[0]["gate"])
        for t, kind, x in events:
            self.propagate_to(t)
            if kind == 0:
                self._hold(x[1:5], int(x[5]) & SATURATED)
            else:
                K.update(self.q, self.b, self.P, np.array(x["qm"]), np.array(x["R"]), gate, True)
        self.propagate_to(now)
        s["updates"], s["rejected"], s["nis"], s["unobservable_samples"] = counters  # counted once
        r2d = 180.0 / np.pi
        done = {"gyro": gyro, "change_s": change_us * 1e-6, "from_s": t0 * 1e-6, "to_s": now * 1e-6,
                "gyro_samples": len(g), "acs_updates": len(acs), "parity_at_start_dps": p_hat * r2d,
                "parity_sigma_dps": float(np.sqrt(p_var)) * r2d, "parity_fit_samples": n_fit,
                "bias_correction_dps": [float(x) * r2d for x in p_hat * gi]}
        self.rewinds.append(done)
        return done

    def _parity_at(self, w: np.ndarray, t0_us: int, change_us: int) -> tuple[float, float, int]:
        """The raw parity ``v·s`` (rad/s) at ``t0_us`` and its variance: a straight line fitted by least squares to
        the unsaturated readings of ``w`` (window rows) from ``REWIND_FIT_S`` before ``change_us`` up to it (so a
        step at the change is left out and a slow drift is followed), evaluated at ``t0_us``; variance
        ``σ_e² [(XᵀX)⁻¹]₀₀`` with σ_e² the per-sample parity variance of the noise model, or the fit's residual
        variance when larger (spikes, a noisier gyro). (0, 0, 0) with no samples."""
        t = w[:, 0]
        sel = (t < change_us) & (t >= change_us - REWIND_FIT_S * 1e6) & ((w[:, 5].astype(np.int64) & SATURATED) == 0)
        n = int(sel.sum())
        if n == 0:
            return 0.0, 0.0, 0
        e = w[sel, 1:5] @ self.geometry.parity
        var_e = self._sample_var
        if n < 3:
            return float(e.mean()), var_e / n, n
        tau = (t[sel] - t0_us) * 1e-6
        X = np.stack((np.ones(n), tau), axis=1)
        xtx_inv = np.linalg.inv(X.T @ X)
        a = xtx_inv @ (X.T @ e)
        res = e - X @ a
        var_e = max(var_e, float(res @ res) / (n - 2)) if n > 3 else var_e  # spikes, more noise: the larger
        return float(a[0]), var_e * float(xtx_inv[0, 0]), n

    def bias_change(self) -> dict | None:
        """How the (4-gyro) bias estimate moved since a checkpoint of the ring: ``db = b̂(now) − b̂(then)`` (rad/s,
        body) and its covariance with no fault, ``C = P_bb(then) − P_bb(now) + Q_b Δt`` (the estimate of a random
        walk is a martingale: its increments are orthogonal, so Var(b̂₂ − b̂₁) = Var(b̂₂) − Var(b̂₁)
        = Q_bΔt − P₂ + P₁). The checkpoint is the one with the largest Δt²/tr C (where a drift stands out most),
        chosen from the covariances alone, so the choice does not depend on ``db``. None before two checkpoints or
        while a gyro is excluded; checkpoints from before a rewind are not used (3- and 4-gyro bias estimates)."""
        if not self.initialised or self.excluded_gyro is not None:
            return None
        cp = self.checkpoints
        n = min(self.acs_used, CHECKPOINT_ROWS)
        rows = [cp[i] for i in range(n) if cp[i]["t_us"] > 0]
        if len(rows) < 2:
            return None
        t_last = max(max((r["to_s"] * 1e6 for r in self.rewinds), default=-1.0), self._switched_us)
        rows = [c for c in rows if int(c["t_us"]) > t_last and int(c["t_us"]) < self.time_us]
        qb = self.model[0]["qd"][0, 3:]  # the 4-gyro bias walk (rad²/s³, body)
        Pn = self.P[3:, 3:]
        best = None
        for c in rows:  # the checkpoint a drift shows best against: max Δt²/tr C, from the covariances alone
            dt = (self.time_us - int(c["t_us"])) * 1e-6
            C = c["P"][3:, 3:] - Pn + np.diag(qb) * dt
            tr = float(np.trace(C))
            if tr > 0.0 and (best is None or dt * dt / tr > best[0]):
                best = (dt * dt / tr, c, C)
        if best is None:
            return None
        _, old, C = best
        return {"db": self.b - old["b"], "cov": 0.5 * (C + C.T), "from_us": int(old["t_us"]),
                "to_us": int(self.time_us)}

    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current (q (4,), b (3,) rad/s, P (6, 6)), copies; only valid once initialised."""
        return self.q.copy(), self.b.copy(), self.P.copy()  # snapshots: the rules update the arrays in place

    def as_dict(self, system_id: int) -> dict:
        """The estimate for the recorder's ``/reference/estimate`` topic (numpy arrays for q, bias and the cov upper
        triangle, which the recorder's encoder writes as JSON arrays without a per-float Python conversion)."""
        f = np.empty(29)
        record_numbers(self.state, self.q, self.b, self.P, f)
        return {
            "system_id": system_id,
            "time_us": int(self.time_us),
            "q": f[0:4],
            "bias": f[4:7],
            "cov": f[7:28],
            "nis": self.last_nis,
            "updates": self.updates,
            "rejected": self.rejected,
            "excluded_gyro": self.excluded_gyro,
        }
