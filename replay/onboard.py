"""Emulation of the payload's onboard attitude/bias filter: float32, flight-like, with injectable faults.

This is the *payload's* implementation, written apart from the ground reference (``gse.estimation.mekf``) on purpose: the
station must be able to catch it disagreeing. Same equations as docs/design.md §4 (seed's reduced-covariance MEKF):

- State ``q̂`` (4, scalar-last, maps inertial → body), ``b̂`` (3, body-frame gyro bias, rad/s), covariance ``P``
  (6×6) of ``[δθ (rad, full angle, body); Δb (rad/s)]``; ``Ψ = −(Θ + I) Δt / 2``, ``G = diag(−I, I)``.
- Propagation per step Δt with the held body rate ``u``: ``ω̂ = u − b̂``, ``q̂ ← normalise(δq(ω̂Δt) ⊗ q̂)``,
  ``Θ = A(δq)``, trapezoidal noise ``P ← Φ(P + ½ΔtGQGᵀ)Φᵀ + ½ΔtGQGᵀ``, ``Q = diag(σ_v² I, σ_u² I)``.
  Gaps are split into equal sub-steps of at most 1.5 gyro periods.
- Update with ``q_m``, ``R`` (rad², full angle): ``z = 2 s Ξ(q̂)ᵀ q_m``, ``S = P_θθ + R``, ``K = P Hᵀ S⁻¹``,
  Joseph form, NIS gate ``zᵀS⁻¹z ≤ nis_gate`` (χ², 3 dof).
- Optional constant steady-state gain (``steady_gain=True``): ``K`` per axis from python-control's ``dlqe`` on the
  static single-axis model over one ACS period (``gse.estimation.steady_state.steady_gain_matrix``); once the gain is constant
  ``P`` is not propagated and the reported covariance is the constant steady-state post-update covariance of the
  same ``dlqe`` solution (``P⁺ = P⁻ − K H P⁻`` per axis, attitude/bias cross term included), and the gate uses
  ``S = P⁻_θθ + R``. The constant gain cannot acquire a turn-on bias (its bias loop has a time constant of minutes
  and the gate then rejects the growing innovations), so the filter first runs with the propagated covariance
  (acquisition) and switches to the constant gain after an accepted update leaves every diagonal element of P
  within ``steady_switch_factor`` of P⁺_ss, or ``steady_acquisition_s`` after initialisation (0: constant from the
  first update). The gain is the *static-body* design: under a spin P never reaches it (bias is far less observable),
  so without ``steady_acquisition_s`` the filter stays time-varying there.

Every array and scalar in the filter path is ``np.float32`` (constants too); inputs are converted once on entry and
outputs converted to Python floats on exit. Time is the payload clock in integer µs; Δt = Δµs · 1e-6 in float32.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from decoders.samples import (
    EST_ACS_REJECTED,
    EST_DIVERGED,
    EST_GYRO_EXCLUDED,
    EST_INITIALISED,
    GYRO_FAULT,
    RESET_ATTITUDE,
    RESET_BIAS,
    OnboardEstimate,
)

F32 = np.float32
_ZERO = F32(0.0)
_HALF = F32(0.5)
_ONE = F32(1.0)
_TWO = F32(2.0)
_US = F32(1e-6)  # s per µs
_SMALL = F32(1e-4)  # rad: below this, series for sin(x/2)/x
_K48 = F32(1.0 / 48.0)
_EYE3 = np.eye(3, dtype=F32)
_EYE6 = np.eye(6, dtype=F32)
_IU = np.triu_indices(6)

def _quiet(fn):
    """Flight code does not trap floating-point exceptions: overflow/invalid give inf/NaN, caught by the health
    check (EST_DIVERGED), not Python warnings."""
    @functools.wraps(fn)
    def wrapper(*a, **kw):
        with np.errstate(all="ignore"):
            return fn(*a, **kw)
    return wrapper


FAULT_KINDS = ("bias_sign", "no_exclusion", "wrong_dt", "skip_acs", "covariance_blowup", "bit_flip")
_TARGETS = {"q0": ("q", 0), "q1": ("q", 1), "q2": ("q", 2), "q3": ("q", 3),
            "b0": ("b", 0), "b1": ("b", 1), "b2": ("b", 2)}


@dataclass(frozen=True)
class OnboardFault:
    """A fault injected into the onboard filter from payload time ``start_s`` (s, ``time_us · 1e-6``).

    ``magnitude``: ``wrong_dt`` factor on Δt (e.g. 1.5); ``covariance_blowup`` factor on P applied once;
    ``bit_flip`` bit index 0..31 of the float32 word. ``target``: ``bit_flip`` component ``"q0".."q3"`` (q̂
    index, q3 the scalar) or ``"b0".."b2"`` (b̂ axis).
    """

    kind: str
    start_s: float
    magnitude: float = 0.0
    target: str = ""

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown onboard fault {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if self.kind == "bit_flip":
            if self.target not in _TARGETS:
                raise ValueError(f"bit_flip target must be one of {', '.join(_TARGETS)}, got {self.target!r}")
            if not (0 <= int(self.magnitude) <= 31 and float(self.magnitude).is_integer()):
                raise ValueError(f"bit_flip magnitude is a bit index 0..31, got {self.magnitude!r}")
        if self.kind in ("wrong_dt", "covariance_blowup") and not self.magnitude > 0.0:
            raise ValueError(f"{self.kind} needs a positive factor as magnitude, got {self.magnitude!r}")


# ---------------------------------------------------------------------- float32 kernels (single filter)
def _cross(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[_ZERO, -z, y], [z, _ZERO, -x], [-y, x, _ZERO]], dtype=F32)


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``p ⊗ q`` with ``A(p ⊗ q) = A(p) A(q)`` (scalar-last), float32."""
    p1, p2, p3, p4 = p
    q1, q2, q3, q4 = q
    return np.array([
        p4 * q1 + q4 * p1 - (p2 * q3 - p3 * q2),
        p4 * q2 + q4 * p2 - (p3 * q1 - p1 * q3),
        p4 * q3 + q4 * p3 - (p1 * q2 - p2 * q1),
        p4 * q4 - (p1 * q1 + p2 * q2 + p3 * q3),
    ], dtype=F32)


def _normalise(q: np.ndarray) -> np.ndarray:
    return (q / np.sqrt(np.dot(q, q))).astype(F32, copy=False)


def _rotq(dtheta: np.ndarray) -> np.ndarray:
    """Quaternion of a body-frame rotation vector (rad), float32; series for small angles."""
    ang = np.sqrt(np.dot(dtheta, dtheta))
    if ang < _SMALL:
        k = _HALF - ang * ang * _K48
    else:
        k = np.sin(_HALF * ang) / ang
    return np.concatenate([k * dtheta, np.array([np.cos(_HALF * ang)], dtype=F32)]).astype(F32, copy=False)


def _attitude(q: np.ndarray) -> np.ndarray:
    """``A(q) = (q4² − |q|²) I + 2 q qᵀ − 2 q4 [q×]``, float32."""
    v, s = q[:3], q[3]
    return ((s * s - np.dot(v, v)) * _EYE3 + _TWO * np.outer(v, v) - _TWO * s * _cross(v)).astype(F32, copy=False)


def _xi(q: np.ndarray) -> np.ndarray:
    """``Ξ(q)`` (4×3), float32."""
    out = np.empty((4, 3), dtype=F32)
    out[:3] = q[3] * _EYE3 + _cross(q[:3])
    out[3] = -q[:3]
    return out


def _inv3(m: np.ndarray) -> np.ndarray:
    """3×3 inverse by cofactors, float32 (what a small embedded target would do)."""
    a, b, c = m[0]
    d, e, f = m[1]
    g, h, i = m[2]
    co = np.array([[e * i - f * h, c * h - b * i, b * f - c * e],
                   [f * g - d * i, a * i - c * g, c * d - a * f],
                   [d * h - e * g, b * g - a * h, a * e - b * d]], dtype=F32)
    det = a * co[0, 0] + b * co[1, 0] + c * co[2, 0]
    return co / det


def _sym3(cov) -> np.ndarray:
    """3×3 float32 from a 6-number upper triangle (xx, xy, xz, yy, yz, zz) or a 3×3 array."""
    c = np.asarray(cov, dtype=F32)
    if c.shape == (3, 3):
        return c.copy()
    if c.shape != (6,):
        raise ValueError(f"ACS covariance must be 6 upper-triangle numbers or 3x3, got shape {c.shape}")
    xx, xy, xz, yy, yz, zz = c
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], dtype=F32)


def _steady_state(acs_sigma: float, sigma_v: np.ndarray, sigma_u: np.ndarray, T: float):
    """Constant gain K (6×3) and post-update covariance P⁺ (6×6), float32, from the per-axis ``dlqe`` solution of
    the static single-axis model over the ACS period T (float64 ground-side precomputation, as a flight table)."""
    import control

    from gse.estimation.steady_state import discrete_model, steady_gain_matrix

    K = np.zeros((6, 3))
    P = np.zeros((6, 6))
    Ppre = np.zeros(3)
    H = np.array([[1.0, 0.0]])
    for i in range(3):
        Ki = steady_gain_matrix(acs_sigma, float(sigma_v[i]), float(sigma_u[i]), T)
        K[i, i], K[3 + i, i] = Ki[0, 0], Ki[3, 0]
        phi, q = discrete_model(float(sigma_v[i]), float(sigma_u[i]), T)
        _L, p_pre, _E = control.dlqe(phi, np.eye(2), H, q, np.array([[acs_sigma**2]]))
        p_pre = np.asarray(p_pre)
        k = p_pre @ H.T / ((H @ p_pre @ H.T).item() + acs_sigma**2)
        p_post = p_pre - k @ H @ p_pre
        P[i, i], P[i, 3 + i], P[3 + i, i], P[3 + i, 3 + i] = p_post[0, 0], p_post[0, 1], p_post[1, 0], p_post[1, 1]
        Ppre[i] = p_pre[0, 0]
    return K.astype(F32), (0.5 * (P + P.T)).astype(F32), np.diag(Ppre).astype(F32)


# ---------------------------------------------------------------------- the filter
class OnboardFilter:
    """The payload's MEKF (float32) fed sample by sample in payload time.

    ``W`` (4×3): gyro sense axes, body frame. ``gyro_rate_hz``: nominal sample rate (sets the 1.5-period sub-step
    bound over gaps). ``sigma_v`` rad/√s and ``sigma_u`` rad/s^{3/2}: body-frame noise (scalar or (3,)).
    ``initial_bias_sigma`` rad/s. ``nis_gate``: χ²(3) threshold or ``None``. ``steady_gain``: constant dlqe gain
    for ACS σ ``acs_sigma`` (rad, per axis) and ACS period ``1/acs_rate_hz`` (s). ``faults``: injected faults.
    ``stuck_after``: identical consecutive readings after which a gyro is declared stuck and excluded (≤ 0: no
    stuck check, e.g. for noise-free test streams, where every reading repeats).
    ``steady_switch_factor`` / ``steady_acquisition_s``: when the steady-gain filter leaves acquisition (module
    docstring).

    Gyro exclusion is latched (until ``reset``); only the first failed gyro is excluded (with two failed the
    filter keeps the first exclusion and raises ``EST_DIVERGED``).
    """

    def __init__(
        self,
        W: np.ndarray,
        gyro_rate_hz: float,
        sigma_v: float | np.ndarray,
        sigma_u: float | np.ndarray,
        initial_bias_sigma: float,
        nis_gate: float | None = 16.27,
        steady_gain: bool = False,
        acs_sigma: float = 0.02,
        faults: tuple[OnboardFault, ...] = (),
        stuck_after: int = 10,
        acs_rate_hz: float = 1.0,
        steady_switch_factor: float = 2.0,
        steady_acquisition_s: float | None = None,
    ) -> None:
        W64 = np.asarray(W, dtype=float)
        if W64.shape != (4, 3):
            raise ValueError(f"W must be 4x3, got {W64.shape}")
        self.W = W64.astype(F32)
        # Precomputed flight tables: W⁺ and the four W₃⁻¹ (reading order of the three kept gyros).
        self._pinv = np.linalg.solve(W64.T @ W64, W64.T).astype(F32)
        self._w3inv = [np.linalg.inv(W64[[k for k in range(4) if k != i]]).astype(F32) for i in range(4)]
        self.gyro_rate_hz = float(gyro_rate_hz)
        self._max_step_us = 1.5e6 / self.gyro_rate_hz
        sv = np.broadcast_to(np.asarray(sigma_v, dtype=float), (3,))
        su = np.broadcast_to(np.asarray(sigma_u, dtype=float), (3,))
        self._qdiag = np.concatenate([sv * sv, su * su]).astype(F32)  # diag(GQGᵀ), continuous
        self.initial_bias_sigma = F32(initial_bias_sigma)
        self.nis_gate = None if nis_gate is None else F32(nis_gate)
        self.steady_gain = bool(steady_gain)
        self.K_ss = self.P_ss = self._Ppre_ss = None
        self.steady_switch_factor = F32(steady_switch_factor)
        self.steady_acquisition_s = None if steady_acquisition_s is None else float(steady_acquisition_s)
        self.gain_constant = False  # True once the steady-gain filter runs on K_ss (no P propagation)
        self._init_us: int | None = None
        if self.steady_gain:
            self.K_ss, self.P_ss, self._Ppre_ss = _steady_state(float(acs_sigma), sv, su, 1.0 / float(acs_rate_hz))
        self.faults = tuple(faults)
        for f in self.faults:
            if not isinstance(f, OnboardFault):
                raise TypeError(f"faults must be OnboardFault, got {type(f).__name__}")
        self._fired: set[int] = set()  # indices of one-shot faults already applied
        self.stuck_after = int(stuck_after)

        self.q: np.ndarray | None = None  # (4,) f32
        self.b = np.zeros(3, dtype=F32)
        self.P = np.zeros((6, 6), dtype=F32)
        self.time_us: int | None = None  # filter time (payload clock)
        self._u = np.zeros(3, dtype=F32)  # held body rate, rad/s
        self._last_rates: np.ndarray | None = None
        self._repeat = np.zeros(4, dtype=np.int64)
        self.excluded_gyro: int | None = None
        self._pending_attitude_reset = False
        self._status = 0
        self.nis: float | None = None  # NIS of the last attempted update
        self.accepted = 0
        self.rejected = 0
        self.resets = 0

    # ------------------------------------------------------------------ faults
    def _active(self, kind: str, time_us: int) -> OnboardFault | None:
        t = time_us * 1e-6
        for f in self.faults:
            if f.kind == kind and t >= f.start_s:
                return f
        return None

    def _one_shots(self, time_us: int) -> None:
        """Apply ``covariance_blowup`` / ``bit_flip`` once, after the first event at or after their start (and
        after initialisation)."""
        if self.q is None:
            return
        t = time_us * 1e-6
        for i, f in enumerate(self.faults):
            if i in self._fired or t < f.start_s:
                continue
            if f.kind == "covariance_blowup":
                self.P = (self.P * F32(f.magnitude)).astype(F32, copy=False)
                if self.gain_constant:  # the reported (constant) P is what the payload carries
                    self.P_ss = (self.P_ss * F32(f.magnitude)).astype(F32, copy=False)
            elif f.kind == "bit_flip":
                name, k = _TARGETS[f.target]
                arr = self.q if name == "q" else self.b
                word = arr[k:k + 1].view(np.uint32)
                word ^= np.uint32(1 << int(f.magnitude))
            else:
                continue
            self._fired.add(i)

    # ------------------------------------------------------------------ gyro path
    def _body_rate(self, s: np.ndarray, time_us: int) -> np.ndarray:
        if self.excluded_gyro is None or self._active("no_exclusion", time_us):
            return self._pinv @ s
        keep = [k for k in range(4) if k != self.excluded_gyro]
        return self._w3inv[self.excluded_gyro] @ s[keep]

    def _check_gyros(self, s: np.ndarray, status: int) -> None:
        if self._last_rates is None:
            self._repeat[:] = 1
        else:
            same = s == self._last_rates
            self._repeat = np.where(same, self._repeat + 1, 1)
        self._last_rates = s.copy()
        stuck = self._repeat >= self.stuck_after if self.stuck_after > 0 else np.zeros(4, dtype=bool)
        bad = [i for i in range(4) if stuck[i] or status & (GYRO_FAULT << i)]
        if not bad:
            return
        if self.excluded_gyro is None:
            self.excluded_gyro = bad[0]
        if any(i != self.excluded_gyro for i in bad):
            self._status |= EST_DIVERGED  # a second gyro failed: no 3-gyro solution left

    @_quiet
    def on_gyro(self, time_us: int, rates, status: int) -> None:
        """Take one gyro sample (``rates`` rad/s along the four sense axes, ``status`` GYRO_* bits): propagate from
        the filter time to ``time_us`` with the held rate of the previous sample, then hold this sample's body rate
        ``u = W⁺ s`` (``W₃⁻¹`` over the three healthy gyros when one is excluded). Before initialisation only the
        rate and time are held."""
        time_us = int(time_us)
        s = np.asarray(rates, dtype=F32).reshape(4)
        if not self._active("no_exclusion", time_us):
            self._check_gyros(s, int(status))
        else:
            self._last_rates = s.copy()
        self._propagate_to(time_us)
        if self.q is None:
            self.time_us = time_us
        self._u = self._body_rate(s, time_us).astype(F32, copy=False)
        self._one_shots(time_us)

    def _propagate_to(self, time_us: int) -> None:
        if self.q is None or self.time_us is None or time_us <= self.time_us:
            return
        d_us = time_us - self.time_us
        self.time_us = time_us
        n = max(1, math.ceil(d_us / self._max_step_us - 1e-9))
        dt = F32(d_us) * _US / F32(n)
        f = self._active("wrong_dt", time_us)
        if f is not None:
            dt = dt * F32(f.magnitude)
        sign = _ONE if self._active("bias_sign", time_us) is not None else -_ONE
        for _ in range(n):
            self._step(dt, sign)

    def _step(self, dt: np.float32, sign: np.float32) -> None:
        w = self._u + sign * self.b  # ω̂ = u − b̂ (u + b̂ under the bias_sign fault)
        r = _rotq(w * dt)
        self.q = _normalise(_qmul(r, self.q))
        if self.gain_constant:
            return  # constant gain: P is not propagated
        theta = _attitude(r)
        phi = np.zeros((6, 6), dtype=F32)
        phi[:3, :3] = theta
        phi[:3, 3:] = -_HALF * dt * (theta + _EYE3)
        phi[3:, 3:] = _EYE3
        hq = _HALF * dt * self._qdiag
        idx = np.arange(6)
        P = self.P.copy()
        P[idx, idx] += hq
        P = phi @ P @ phi.T
        P[idx, idx] += hq
        self.P = (_HALF * (P + P.T)).astype(F32, copy=False)

    # ------------------------------------------------------------------ ACS path
    def _init_attitude(self, q: np.ndarray, R: np.ndarray) -> None:
        self.q = _normalise(q)
        if not self.gain_constant:
            self.P[:3, :] = _ZERO
            self.P[:, :3] = _ZERO
            self.P[:3, :3] = R
        self._pending_attitude_reset = False

    @_quiet
    def on_acs(self, time_us: int, q, cov6) -> bool:
        """Apply an ACS attitude ``q`` (scalar-last) with covariance ``cov6`` (rad², full angle, upper triangle
        xx, xy, xz, yy, yz, zz, or 3×3) at ``time_us``. The first initialises ``q̂ = q, b̂ = 0,
        P = diag(R, σ_b² I)``; later ones propagate to ``time_us`` and update, gated on the NIS. Returns accepted."""
        time_us = int(time_us)
        qm = np.asarray(q, dtype=F32).reshape(4)
        R = _sym3(cov6)
        if self.q is None:
            self.b = np.zeros(3, dtype=F32)
            self.P = np.zeros((6, 6), dtype=F32)
            self.P[3:, 3:] = self.initial_bias_sigma * self.initial_bias_sigma * _EYE3
            self._init_attitude(qm, R)
            self.time_us = self._init_us = time_us
            if self.steady_gain and self.steady_acquisition_s == 0.0:
                self.gain_constant = True
            self._status = (self._status | EST_INITIALISED) & ~EST_ACS_REJECTED
            self.accepted += 1
            self.nis = None
            self._one_shots(time_us)
            return True
        self._propagate_to(time_us)
        if self._pending_attitude_reset:
            self._init_attitude(qm, R)
            self._status &= ~EST_ACS_REJECTED
            self.accepted += 1
            self.nis = None
            self._one_shots(time_us)
            return True
        if self._active("skip_acs", time_us):
            # The bug: the update is dropped but reported as applied.
            self._status &= ~EST_ACS_REJECTED
            self.accepted += 1
            self._one_shots(time_us)
            return True
        ok = self._update(qm, R)
        if ok:
            self.accepted += 1
            self._status &= ~EST_ACS_REJECTED
            if self.steady_gain and not self.gain_constant:
                self._maybe_switch(time_us)
        else:
            self.rejected += 1
            self._status |= EST_ACS_REJECTED
        self._one_shots(time_us)
        return ok

    def _maybe_switch(self, time_us: int) -> None:
        """Leave acquisition: P near the steady state, or the acquisition time is over."""
        near = bool(np.all(np.diag(self.P) <= self.steady_switch_factor * np.diag(self.P_ss)))
        late = (self.steady_acquisition_s is not None
                and (time_us - self._init_us) * 1e-6 >= self.steady_acquisition_s)
        if near or late:
            self.gain_constant = True

    def _update(self, qm: np.ndarray, R: np.ndarray) -> bool:
        q = self.q
        s = _ONE if np.dot(qm, q) >= _ZERO else -_ONE
        z = _TWO * s * (_xi(q).T @ qm)  # full-angle innovation, rad
        if self.gain_constant:
            Sinv = _inv3(self._Ppre_ss[:3, :3] + R)
            K = self.K_ss
        else:
            Sinv = _inv3(self.P[:3, :3] + R)
            K = self.P[:, :3] @ Sinv
        nis = z @ Sinv @ z
        self.nis = float(nis)
        if not np.isfinite(nis) or (self.nis_gate is not None and nis > self.nis_gate):
            return False
        dx = K @ z
        if not self.gain_constant:
            ikh = _EYE6.copy()
            ikh[:, :3] -= K
            P = ikh @ self.P @ ikh.T + K @ R @ K.T
            self.P = (_HALF * (P + P.T)).astype(F32, copy=False)
        self.q = _normalise(_qmul(_rotq(dx[:3]), q))
        self.b = (self.b + dx[3:]).astype(F32, copy=False)
        return True

    # ------------------------------------------------------------------ commands and output
    def reset(self, what: int) -> None:
        """Ground command: ``RESET_ATTITUDE`` re-initialises q̂ and its covariance at the next ACS attitude;
        ``RESET_BIAS`` sets b̂ = 0 with the initial bias σ (cross terms zeroed) now. Also clears a latched gyro
        exclusion and the divergence flag."""
        what = int(what)
        if what & (RESET_ATTITUDE | RESET_BIAS) and self.gain_constant and self.steady_acquisition_s != 0.0:
            self.P = self.P_ss.copy()  # back to acquisition from the steady-state covariance
            self.gain_constant = False
        if what & RESET_ATTITUDE:
            self._pending_attitude_reset = True
        if what & RESET_BIAS:
            self.b = np.zeros(3, dtype=F32)
            if not self.gain_constant:
                self.P[3:, :] = _ZERO
                self.P[:, 3:] = _ZERO
                self.P[3:, 3:] = self.initial_bias_sigma * self.initial_bias_sigma * _EYE3
        if what & (RESET_ATTITUDE | RESET_BIAS):
            self.excluded_gyro = None
            self._repeat[:] = 0
            self._last_rates = None
            self._status &= ~EST_DIVERGED
            self.resets += 1

    @property
    def covariance(self) -> np.ndarray:
        """The reported 6×6 covariance (float32): propagated P, or the constant steady-state P⁺."""
        return self.P_ss if self.gain_constant else self.P

    def _health(self) -> int:
        P = self.covariance
        d = np.diag(P)
        bad = not (np.all(np.isfinite(self.q)) and np.all(np.isfinite(self.b)) and np.all(np.isfinite(P))
                   and np.all(d >= _ZERO) and abs(float(np.dot(self.q, self.q)) - 1.0) < 1e-3)
        return EST_DIVERGED if bad else 0

    def gyros_in_use(self, time_us: int | None = None) -> int:
        """4-bit mask of the gyros the body rate is computed from."""
        t = self.time_us if time_us is None else time_us
        if self.excluded_gyro is None or (t is not None and self._active("no_exclusion", t)):
            return 0xF
        return 0xF & ~(1 << self.excluded_gyro)

    @_quiet
    def estimate(self, system_id: int, time_us: int) -> OnboardEstimate | None:
        """The estimate as the payload reports it (None before initialisation): Python floats from float32."""
        if self.q is None:
            return None
        mask = self.gyros_in_use(time_us)
        status = self._status | self._health()
        if mask != 0xF:
            status |= EST_GYRO_EXCLUDED
        P = self.covariance
        return OnboardEstimate(
            system_id=int(system_id),
            time_us=int(time_us),
            q=tuple(float(x) for x in self.q),
            bias=tuple(float(x) for x in self.b),
            cov=tuple(float(x) for x in P[_IU]),
            gyros_in_use=mask,
            status=status,
        )
