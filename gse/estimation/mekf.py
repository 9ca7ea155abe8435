"""The reference multiplicative extended Kalman filter (MEKF), float64, batched over runs.

Seed paper's reduced-covariance form (Lefferts–Markley–Shuster), as written in docs/estimation.md:

- State ``q̂`` (B, 4, scalar-last, maps inertial → body), ``b̂`` (B, 3, body gyro bias, rad/s); covariance ``P``
  (B, 6, 6) of the error state ``x̃ = [δθ; Δb]`` with **full-angle** attitude error ``q = δq(δθ) ⊗ q̂`` (rad,
  body frame) and ``Δb = b − b̂``. One parametrisation everywhere: ``Ψ = −(Θ + I) Δt / 2``, ``G = diag(−I, I)``,
  ACS covariance R in rad² (full angle).
- Gyro model ``u = ω + b + n_v``, ``ḃ = n_u``; ``Q = diag(σ_v² I, σ_u² I)`` (σ_v rad/√s, σ_u rad/s^{3/2}, body
  frame, after W⁺), or a full ``Q`` (``set_process_noise``: three gyros give ``σ²(W₃ᵀW₃)⁻¹``).
- Propagation over Δt with the held rate ``u``: ``ω̂ = u − b̂``, ``q̂ ← normalise(δq(ω̂Δt) ⊗ q̂)`` (= ``M(Δθ) q̂``),
  ``Φ = [[Θ, Ψ], [0, I]]``, ``Θ = A(q̂⁺) A(q̂)ᵀ``; trapezoidal noise (seed eq. 9)
  ``P ← Φ P Φᵀ + ½Δt (Φ GQGᵀ Φᵀ + GQGᵀ)``. A step longer than ``max_step_s`` (a gap) is split into equal sub-steps
  no longer than it, with the same held rate, because the trapezoidal Ψ is only good for short steps.
- Update with ``q_m``, ``R``: ``z = 2 s Ξ(q̂)ᵀ q_m``, ``s = sign(q_mᵀ q̂)``, ``H = [I 0]``, ``S = HPHᵀ + R``,
  ``K = PHᵀS⁻¹``, Joseph form ``P ← (I−KH) P (I−KH)ᵀ + K R Kᵀ``; reset ``q̂ ← normalise(δq(δθ̂) ⊗ q̂)``,
  ``b̂ ← b̂ + Δb̂``. Gate: ``NIS = zᵀS⁻¹z`` (χ², 3 dof); an update with NIS above ``nis_gate`` is not applied and is
  counted in ``rejected`` (per run).
"""

from __future__ import annotations

import math

import numpy as np

from gse.estimation import quaternion as quat

_EYE3 = np.eye(3)
_EYE6 = np.eye(6)


class Mekf:
    """A batch of B independent reference filters sharing one code path (B = 1 for the station).

    ``sigma_v`` (rad/√s) and ``sigma_u`` (rad/s^{3/2}) are scalars or per-axis (3,) arrays (body frame).
    ``nis_gate`` is a χ²(3) threshold or ``None`` (no gating). ``max_step_s`` bounds one propagation sub-step.
    """

    def __init__(
        self,
        q0: np.ndarray,
        b0: np.ndarray,
        P0: np.ndarray,
        sigma_v: float | np.ndarray,
        sigma_u: float | np.ndarray,
        nis_gate: float | None = None,
        max_step_s: float = 0.15,
    ) -> None:
        q0 = np.atleast_2d(np.asarray(q0, dtype=float))
        self.q = quat.normalize(q0).copy()
        B = self.q.shape[0]
        self.b = np.broadcast_to(np.asarray(b0, dtype=float), (B, 3)).copy()
        self.P = np.broadcast_to(np.asarray(P0, dtype=float), (B, 6, 6)).copy()
        sv = np.broadcast_to(np.asarray(sigma_v, dtype=float), (3,))
        su = np.broadcast_to(np.asarray(sigma_u, dtype=float), (3,))
        self._sigma = (sv.copy(), su.copy())
        self._qdiag = np.concatenate([sv * sv, su * su])  # diag(G Q Gᵀ), continuous time
        self._qoff = None  # off-diagonal part of G Q Gᵀ (set_process_noise), None while it is diagonal
        self.nis_gate = nis_gate
        self.max_step_s = float(max_step_s)
        self.nis = np.full(B, np.nan)  # NIS of the last update attempt
        self.updates = np.zeros(B, dtype=np.int64)
        self.rejected = np.zeros(B, dtype=np.int64)

    @property
    def batch(self) -> int:
        return self.q.shape[0]

    # ------------------------------------------------------------------ propagation
    def propagate(self, u: np.ndarray, dt: float) -> None:
        """Propagate every run over ``dt`` seconds with the held measured body rate ``u`` (B, 3) or (3,), rad/s."""
        if dt <= 0.0:
            return
        n = max(1, math.ceil(dt / self.max_step_s - 1e-9))
        h = dt / n
        u = np.asarray(u, dtype=float)
        for _ in range(n):
            self._step(u, h)

    def _step(self, u: np.ndarray, dt: float) -> None:
        w = u - self.b  # ω̂, (B, 3)
        r = quat.rotation_quaternion(w * dt)  # δq(ω̂Δt)
        self.q = quat.normalize(quat.multiply(r, self.q))
        theta = quat.attitude_matrix(r)  # Θ = A(q⁺)A(q)ᵀ = A(δq)
        phi = np.zeros(self.P.shape)
        phi[:, :3, :3] = theta
        phi[:, :3, 3:] = -0.5 * dt * (theta + _EYE3)
        phi[:, 3:, 3:] = _EYE3
        half_q = 0.5 * dt * self._qdiag
        pq = self.P.copy()
        idx = np.arange(6)
        pq[:, idx, idx] += half_q
        if self._qoff is not None:
            pq += 0.5 * dt * self._qoff
        P = phi @ pq @ np.swapaxes(phi, -1, -2)
        P[:, idx, idx] += half_q
        if self._qoff is not None:
            P += 0.5 * dt * self._qoff
        self.P = 0.5 * (P + np.swapaxes(P, -1, -2))

    def set_process_noise(self, gqg: np.ndarray | None = None) -> None:
        """Use the continuous-time ``G Q Gᵀ`` (6, 6: the rate-noise block rad²/s, the bias block rad²/s³, body frame)
        from now on, for every run; ``None`` restores the diagonal ``diag(σ_v² I, σ_u² I)`` given at construction.
        With three gyros the rate noise is ``σ²(W₃ᵀW₃)⁻¹``, not diagonal (docs/estimation.md)."""
        if gqg is None:
            sv, su = self._sigma
            self._qdiag, self._qoff = np.concatenate([sv * sv, su * su]), None
            return
        g = np.array(gqg, dtype=float).reshape(6, 6)
        self._qdiag = np.diag(g).copy()
        off = g - np.diag(self._qdiag)
        self._qoff = off if np.any(off) else None

    # ------------------------------------------------------------------ update
    def update(self, q_m: np.ndarray, R: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Update with measured attitudes ``q_m`` (B, 4) and their covariances ``R`` (B, 3, 3) or (3, 3), rad².

        ``active`` (B,) bool selects the runs that have a measurement. Returns the NIS of each run (NaN where
        inactive). Runs whose NIS exceeds ``nis_gate`` keep their state and count a rejection.
        """
        q_m = np.atleast_2d(np.asarray(q_m, dtype=float))
        B = self.batch
        R = np.broadcast_to(np.asarray(R, dtype=float), (B, 3, 3))
        dot = np.sum(q_m * self.q, axis=-1, keepdims=True)
        s = np.where(dot < 0.0, -1.0, 1.0)
        z = 2.0 * s * np.einsum("bij,bi->bj", quat.xi_matrix(self.q), q_m)  # 2 s Ξ(q̂)ᵀ q_m
        S = self.P[:, :3, :3] + R
        Sinv = np.linalg.inv(S)
        nis = np.einsum("bi,bij,bj->b", z, Sinv, z)
        ok = np.isfinite(nis)
        if active is not None:
            ok &= np.asarray(active, dtype=bool)
        attempted = ok.copy()
        if self.nis_gate is not None:
            ok &= nis <= self.nis_gate
        K = self.P[:, :, :3] @ Sinv  # (B, 6, 3)
        dx = np.einsum("bij,bj->bi", K, z)
        ikh = np.broadcast_to(_EYE6, K.shape[:1] + (6, 6)).copy()
        ikh[:, :, :3] -= K
        Pn = ikh @ self.P @ np.swapaxes(ikh, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
        Pn = 0.5 * (Pn + np.swapaxes(Pn, -1, -2))
        qn = quat.normalize(quat.multiply(quat.rotation_quaternion(dx[:, :3]), self.q))
        m = ok[:, None]
        self.q = np.where(m, qn, self.q)
        self.b = np.where(m, self.b + dx[:, 3:], self.b)
        self.P = np.where(m[:, :, None], Pn, self.P)
        self.updates += ok
        self.rejected += attempted & ~ok
        self.nis = np.where(attempted, nis, np.nan)
        return self.nis.copy()

    # ------------------------------------------------------------------ diagnostics
    def nees(self, q_true: np.ndarray, b_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised estimation error squared (B,) against the truth: (6-dof χ², attitude-only 3-dof χ²)."""
        e = np.concatenate([quat.error_angle_vector(q_true, self.q), np.asarray(b_true) - self.b], axis=-1)
        return quadratic_forms(self.P, e)


def inv3(m: np.ndarray) -> np.ndarray:
    """Inverse of a batch of 3×3 matrices (..., 3, 3) by cofactors (much faster than ``np.linalg`` for 3×3)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    co = np.empty(m.shape)
    co[..., 0, 0] = e * i - f * h
    co[..., 0, 1] = c * h - b * i
    co[..., 0, 2] = b * f - c * e
    co[..., 1, 0] = f * g - d * i
    co[..., 1, 1] = a * i - c * g
    co[..., 1, 2] = c * d - a * f
    co[..., 2, 0] = d * h - e * g
    co[..., 2, 1] = b * g - a * h
    co[..., 2, 2] = a * e - b * d
    det = a * co[..., 0, 0] + b * co[..., 1, 0] + c * co[..., 2, 0]
    return co / det[..., None, None]


def quadratic_forms(P: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``eᵀP⁻¹e`` for 6-vectors and 6×6 covariances (B,), and the same for the leading 3×3 block, by the Schur
    complement of the attitude block (two 3×3 inverses instead of a 6×6 solve)."""
    A, Bm, D = P[:, :3, :3], P[:, :3, 3:], P[:, 3:, 3:]
    ea, eb = e[:, :3, None], e[:, 3:, None]
    Ai = inv3(A)
    y = Ai @ ea
    n3 = np.sum(ea * y, axis=(1, 2))
    Bt = np.swapaxes(Bm, 1, 2)
    S = D - Bt @ Ai @ Bm
    r = eb - Bt @ y
    n6 = n3 + np.sum(r * (inv3(S) @ r), axis=(1, 2))
    return n6, n3


def transition_matrix(q: np.ndarray, b: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Φ (6×6) of one propagation step from state ``(q, b)`` with held rate ``u`` — the matrix ``Mekf`` uses,
    exposed for tests (it must match a numerical Jacobian of the error-state propagation)."""
    r = quat.rotation_quaternion((np.asarray(u) - np.asarray(b)) * dt)
    theta = quat.attitude_matrix(r)
    phi = np.eye(6)
    phi[:3, :3] = theta
    phi[:3, 3:] = -0.5 * dt * (theta + _EYE3)
    return phi


def initial_covariance(attitude_sigma: float | np.ndarray, bias_sigma: float | np.ndarray) -> np.ndarray:
    """Diagonal 6×6 ``P0`` from per-axis attitude σ (rad, full angle) and bias σ (rad/s)."""
    a = np.broadcast_to(np.asarray(attitude_sigma, dtype=float), (3,))
    g = np.broadcast_to(np.asarray(bias_sigma, dtype=float), (3,))
    return np.diag(np.concatenate([a * a, g * g]))
