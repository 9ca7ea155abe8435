"""Compiled kernels of the reference MEKF (numba, float64): the same equations as :mod:`gse.estimation.mekf`, step for step.

:class:`gse.estimation.mekf.Mekf` is the readable reference (numpy, batched); this module is the fast path, checked against it
to 1e-12 by ``tests/test_performance_paths.py``. Nothing here changes the numerics: the same propagation (held
rate, sub-steps of at most ``max_step_s``, rotation quaternion with the same small-angle series, trapezoidal noise),
the same update (full-angle innovation, Joseph form, NIS gate, multiplicative reset) — only the arithmetic is
arranged around the block structure instead of full 6×6 matrix products:

- Propagation. ``Φ = [[Θ, Ψ], [0, I]]`` with ``Ψ = c (Θ + I)``, ``c = −Δt/2``, and ``P' = P + ½Δt diag(GQGᵀ)``
  with blocks ``A' B'; B'ᵀ D'``. Then with ``U = A' + c B'ᵀ``, ``V = B' + c D'``:
  ``Y = Θ V + c D'`` (the new cross block), ``X = Θ U + c B'ᵀ``, the new attitude block ``(X + c Y) Θᵀ + c Y``,
  and the bias block stays ``D'``; ``½Δt diag(GQGᵀ)`` is added once more and the result symmetrised.
  Three 3×3 products instead of two 6×6 ones; no 6×6 temporary.
- Update. ``I − KH = [[I − K₁, 0], [−K₂, I]]`` (K₁ = K[:3], K₂ = K[3:]), so the Joseph product is formed block by
  block; ``S⁻¹`` is the 3×3 cofactor inverse.

Compilation: ``cache=True``, so the first import on a machine compiles (a few seconds, once) and later processes
load the machine code from ``__pycache__``. ``warm_up()`` compiles eagerly (the station calls it at start-up, so the
first telemetry sample does not pay for it). numba is a declared dependency; ``func.py_func`` runs any kernel as
plain Python.
"""

from __future__ import annotations

import math

import numpy as np

from numba import njit


_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@njit(**_JIT)
def _rotq(d0, d1, d2, out):
    """``out = rotation_quaternion([d0, d1, d2])`` (same small-angle series as gse.estimation.quaternion)."""
    ang = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    half = 0.5 * ang
    if ang < 1e-6:
        k = 0.5 - ang * ang / 48.0
    else:
        k = math.sin(half) / ang
    out[0] = k * d0
    out[1] = k * d1
    out[2] = k * d2
    out[3] = math.cos(half)


@njit(**_JIT)
def _qmul_norm_into(r, q):
    """``q ← normalise(r ⊗ q)`` in place (gse.estimation.quaternion.multiply convention)."""
    p1, p2, p3, p4 = r[0], r[1], r[2], r[3]
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    x = p4 * q1 + q4 * p1 - (p2 * q3 - p3 * q2)
    y = p4 * q2 + q4 * p2 - (p3 * q1 - p1 * q3)
    z = p4 * q3 + q4 * p3 - (p1 * q2 - p2 * q1)
    w = p4 * q4 - (p1 * q1 + p2 * q2 + p3 * q3)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    q[0] = x / n
    q[1] = y / n
    q[2] = z / n
    q[3] = w / n


@njit(**_JIT)
def _attitude(r, a):
    """``a = A(r)`` (3×3)."""
    q1, q2, q3, q4 = r[0], r[1], r[2], r[3]
    d = q4 * q4 - q1 * q1 - q2 * q2 - q3 * q3
    a[0, 0] = d + 2 * q1 * q1
    a[1, 1] = d + 2 * q2 * q2
    a[2, 2] = d + 2 * q3 * q3
    a[0, 1] = 2 * (q1 * q2 + q4 * q3)
    a[1, 0] = 2 * (q1 * q2 - q4 * q3)
    a[0, 2] = 2 * (q1 * q3 - q4 * q2)
    a[2, 0] = 2 * (q1 * q3 + q4 * q2)
    a[1, 2] = 2 * (q2 * q3 + q4 * q1)
    a[2, 1] = 2 * (q2 * q3 - q4 * q1)


@njit(**_JIT)
def step(q, b, P, u, h, qdiag, w):
    """One propagation step of length ``h`` with held rate ``u``: ``q`` (4,), ``b`` (3,), ``P`` (6, 6) in place.
    ``qdiag`` (6,) is diag(GQGᵀ) (continuous time); ``w`` a scratch array (10, 3, 3) (no allocation per step).
    Same equations as ``Mekf.propagate``."""
    r = w[9].reshape(9)
    _rotq((u[0] - b[0]) * h, (u[1] - b[1]) * h, (u[2] - b[2]) * h, r)
    _qmul_norm_into(r, q)
    th = w[0]
    _attitude(r, th)
    c = -0.5 * h
    hq0 = 0.5 * h * qdiag[0]
    hq1 = 0.5 * h * qdiag[1]
    hq2 = 0.5 * h * qdiag[2]
    hq3 = 0.5 * h * qdiag[3]
    hq4 = 0.5 * h * qdiag[4]
    hq5 = 0.5 * h * qdiag[5]
    # P' blocks: A' = A + hq[:3], B' = B, D' = D + hq[3:]
    A = w[1]
    Bm = w[2]
    D = w[3]
    for i in range(3):
        for j in range(3):
            A[i, j] = P[i, j]
            Bm[i, j] = P[i, 3 + j]
            D[i, j] = P[3 + i, 3 + j]
    A[0, 0] += hq0
    A[1, 1] += hq1
    A[2, 2] += hq2
    D[0, 0] += hq3
    D[1, 1] += hq4
    D[2, 2] += hq5
    U = w[4]
    V = w[5]
    for i in range(3):
        for j in range(3):
            U[i, j] = A[i, j] + c * Bm[j, i]  # A' + c B'ᵀ
            V[i, j] = Bm[i, j] + c * D[i, j]  # B' + c D'
    X = w[6]
    Y = w[7]
    for i in range(3):
        for j in range(3):
            su = th[i, 0] * U[0, j] + th[i, 1] * U[1, j] + th[i, 2] * U[2, j]
            sv = th[i, 0] * V[0, j] + th[i, 1] * V[1, j] + th[i, 2] * V[2, j]
            Y[i, j] = sv + c * D[i, j]
            X[i, j] = su + c * Bm[j, i]
    Z = w[8]
    for i in range(3):
        for j in range(3):
            Z[i, j] = X[i, j] + c * Y[i, j]
    T = w[4]  # U is no longer needed
    for i in range(3):
        for j in range(3):
            T[i, j] = Z[i, 0] * th[j, 0] + Z[i, 1] * th[j, 1] + Z[i, 2] * th[j, 2] + c * Y[i, j]
    T[0, 0] += hq0
    T[1, 1] += hq1
    T[2, 2] += hq2
    D[0, 0] += hq3
    D[1, 1] += hq4
    D[2, 2] += hq5
    for i in range(3):
        for j in range(3):
            P[i, j] = 0.5 * (T[i, j] + T[j, i])
            P[3 + i, 3 + j] = 0.5 * (D[i, j] + D[j, i])
            P[i, 3 + j] = Y[i, j]
            P[3 + j, i] = Y[i, j]


@njit(**_JIT)
def step_full(q, b, P, u, h, qdiag, qoff, w):
    """``step`` with a full continuous-time ``GQGᵀ = diag(qdiag) + qoff`` (``qoff`` (6, 6) symmetric, zero
    diagonal: the 3-gyro rate noise ``σ²(W₃ᵀW₃)⁻¹`` is not diagonal). The trapezoid is linear in the noise, so
    ``Φ(P + ½h·Q)Φᵀ + ½h·Q`` is ``step`` on ``P + ½h·qoff`` with the diagonal part, plus ``½h·qoff`` after."""
    hh = 0.5 * h
    for i in range(6):
        for j in range(6):
            P[i, j] += hh * qoff[i, j]
    step(q, b, P, u, h, qdiag, w)
    for i in range(6):
        for j in range(6):
            P[i, j] += hh * qoff[i, j]


@njit(**_JIT)
def propagate_full(q, b, P, u, dt, qdiag, qoff, max_step_s):
    """``propagate`` with the full process noise ``diag(qdiag) + qoff`` (``step_full``)."""
    if dt <= 0.0:
        return
    n, h = _substeps(dt, max_step_s)
    w = np.empty((10, 3, 3))
    for _ in range(n):
        step_full(q, b, P, u, h, qdiag, qoff, w)


@njit(**_JIT)
def _substeps(dt, max_step_s):
    """The gap rule of ``Mekf.propagate``: ``ceil(dt / max_step_s − 1e-9)`` equal sub-steps (count, length)."""
    n = max(1, math.ceil(dt / max_step_s - 1e-9))
    return n, dt / n


@njit(**_JIT)
def propagate(q, b, P, u, dt, qdiag, max_step_s):
    """``Mekf.propagate`` for one run: ``dt`` split into ``ceil(dt / max_step_s − 1e-9)`` equal sub-steps."""
    if dt <= 0.0:
        return
    n, h = _substeps(dt, max_step_s)
    w = np.empty((10, 3, 3))
    for _ in range(n):
        step(q, b, P, u, h, qdiag, w)


@njit(**_JIT)
def propagate_hold(q, b, P, u, dt, qdiag, max_step_s, pinv, r0, r1, r2, r3, u_next):
    """``propagate(q, b, P, u, dt, qdiag, max_step_s)``, then the next held body rate ``u_next = W⁺ r`` (rad/s)
    from the four sense-axis rates ``r0..r3`` (rad/s) and ``pinv`` = W⁺ (3, 4): a gyro sample in one call."""
    propagate(q, b, P, u, dt, qdiag, max_step_s)
    for i in range(3):
        u_next[i] = pinv[i, 0] * r0 + pinv[i, 1] * r1 + pinv[i, 2] * r2 + pinv[i, 3] * r3


@njit(**_JIT)
def propagate_n(q, b, P, u, h, qdiag, n):
    """``n`` steps of length ``h`` (benchmarks: the per-step cost without the Python call)."""
    w = np.empty((10, 3, 3))
    for _ in range(n):
        step(q, b, P, u, h, qdiag, w)


@njit(**_JIT)
def update(q, b, P, qm, R, gate, apply):
    """``Mekf.update`` for one run, in place. ``gate`` is the NIS gate (``inf`` for none). Returns ``(nis, code)``:
    code 0 not attempted (NIS not finite or ``apply`` false), 1 applied, 2 rejected by the gate."""
    dot = qm[0] * q[0] + qm[1] * q[1] + qm[2] * q[2] + qm[3] * q[3]
    s = -1.0 if dot < 0.0 else 1.0
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    m1, m2, m3, m4 = qm[0], qm[1], qm[2], qm[3]
    # Ξ(q)ᵀ q_m = q4 m − m4 q − q × m  (vector parts)
    z0 = 2.0 * s * (q4 * m1 - m4 * q1 - (q2 * m3 - q3 * m2))
    z1 = 2.0 * s * (q4 * m2 - m4 * q2 - (q3 * m1 - q1 * m3))
    z2 = 2.0 * s * (q4 * m3 - m4 * q3 - (q1 * m2 - q2 * m1))
    S = np.empty((3, 3))  # innovation covariance H P Hᵀ + R
    for i in range(3):
        for j in range(3):
            S[i, j] = P[i, j] + R[i, j]
    Si = np.empty((3, 3))
    _inv3_into(S, Si)
    z = np.empty(3)
    z[0], z[1], z[2] = z0, z1, z2
    nis = 0.0
    for i in range(3):
        for j in range(3):
            nis += z[i] * Si[i, j] * z[j]
    if not (math.isfinite(nis) and apply):
        return nis, 0
    if not (nis <= gate):
        return nis, 2
    K = np.empty((6, 3))
    for i in range(6):
        for j in range(3):
            K[i, j] = P[i, 0] * Si[0, j] + P[i, 1] * Si[1, j] + P[i, 2] * Si[2, j]
    dx = np.empty(6)
    for i in range(6):
        dx[i] = K[i, 0] * z0 + K[i, 1] * z1 + K[i, 2] * z2
    # M = (I − KH) P: rows i<3: P[i] − K1[i]·P[:3]; rows i≥3: P[i] − K2[i]·P[:3]  (same form, H = [I 0])
    M = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            M[i, j] = P[i, j] - (K[i, 0] * P[0, j] + K[i, 1] * P[1, j] + K[i, 2] * P[2, j])
    # Pn = M (I − KH)ᵀ + K R Kᵀ; (I − KH)ᵀ = I − Hᵀ Kᵀ → Pn[i, j] = M[i, j] − Σ_k M[i, k] K[j, k] (k < 3)
    KR = np.empty((6, 3))
    for i in range(6):
        for j in range(3):
            KR[i, j] = K[i, 0] * R[0, j] + K[i, 1] * R[1, j] + K[i, 2] * R[2, j]
    Pn = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            Pn[i, j] = (M[i, j] - (M[i, 0] * K[j, 0] + M[i, 1] * K[j, 1] + M[i, 2] * K[j, 2])
                        + (KR[i, 0] * K[j, 0] + KR[i, 1] * K[j, 1] + KR[i, 2] * K[j, 2]))
    for i in range(6):
        for j in range(6):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    r = np.empty(4)
    _rotq(dx[0], dx[1], dx[2], r)
    _qmul_norm_into(r, q)
    b[0] += dx[3]
    b[1] += dx[4]
    b[2] += dx[5]
    return nis, 1


@njit(**_JIT)
def propagate_batch(q, b, P, u, dt, qdiag, max_step_s):
    """``propagate`` for every run of a batch: ``q`` (B, 4), ``b`` (B, 3), ``P`` (B, 6, 6), ``u`` (B, 3)."""
    if dt <= 0.0:
        return
    n, h = _substeps(dt, max_step_s)
    w = np.empty((10, 3, 3))
    for k in range(q.shape[0]):
        for _ in range(n):
            step(q[k], b[k], P[k], u[k], h, qdiag, w)


@njit(**_JIT)
def update_batch(q, b, P, qm, R, gate, active, nis_out, code_out):
    """``update`` for every run of a batch (``active`` (B,) bool); NIS and codes into ``nis_out``, ``code_out``."""
    for k in range(q.shape[0]):
        nis, code = update(q[k], b[k], P[k], qm[k], R[k], gate, active[k])
        nis_out[k] = nis
        code_out[k] = code


@njit(**_JIT)
def _inv3_into(m, out):
    """``out = m⁻¹`` for 3×3 by cofactors (as ``gse.estimation.mekf.inv3``)."""
    a, bb, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 0], m[1, 1], m[1, 2]
    g, h, i = m[2, 0], m[2, 1], m[2, 2]
    out[0, 0] = e * i - f * h
    out[0, 1] = c * h - bb * i
    out[0, 2] = bb * f - c * e
    out[1, 0] = f * g - d * i
    out[1, 1] = a * i - c * g
    out[1, 2] = c * d - a * f
    out[2, 0] = d * h - e * g
    out[2, 1] = bb * g - a * h
    out[2, 2] = a * e - bb * d
    det = a * out[0, 0] + bb * out[1, 0] + c * out[2, 0]
    for r in range(3):
        for s in range(3):
            out[r, s] /= det


@njit(**_JIT)
def study_stats(q_true, q_hat, b_true, b_hat, P, ss_att, ss_bias, ms_patt, ms_pbias, kept_att, kept_bias, kept_dq):
    """One instant of the Monte Carlo statistics (``replay.montecarlo.run_study``), fused over the B runs.

    Adds Σ over runs of the squared attitude error (``error_angle_vector``), squared bias error and the diagonals
    of P into the (3,) accumulators; writes the errors and ``positive(δq)`` of the first M runs into the kept
    arrays; returns the mean over runs of the 6-dof and 3-dof NEES (as ``gse.estimation.mekf.quadratic_forms``)."""
    B = q_hat.shape[0]
    M = kept_att.shape[0]
    w = np.empty((6, 3, 3))
    Ai, Sm, Si, T = w[0], w[1], w[2], w[3]
    n6s = 0.0
    n3s = 0.0
    for k in range(B):
        p1, p2, p3, p4 = q_true[k, 0], q_true[k, 1], q_true[k, 2], q_true[k, 3]
        c1, c2, c3, c4 = -q_hat[k, 0], -q_hat[k, 1], -q_hat[k, 2], q_hat[k, 3]
        d1 = p4 * c1 + c4 * p1 - (p2 * c3 - p3 * c2)
        d2 = p4 * c2 + c4 * p2 - (p3 * c1 - p1 * c3)
        d3 = p4 * c3 + c4 * p3 - (p1 * c2 - p2 * c1)
        d4 = p4 * c4 - (p1 * c1 + p2 * c2 + p3 * c3)
        sg = -1.0 if d4 < 0.0 else 1.0
        e0, e1, e2 = 2.0 * sg * d1, 2.0 * sg * d2, 2.0 * sg * d3
        f0 = b_true[k, 0] - b_hat[k, 0]
        f1 = b_true[k, 1] - b_hat[k, 1]
        f2 = b_true[k, 2] - b_hat[k, 2]
        ss_att[0] += e0 * e0
        ss_att[1] += e1 * e1
        ss_att[2] += e2 * e2
        ss_bias[0] += f0 * f0
        ss_bias[1] += f1 * f1
        ss_bias[2] += f2 * f2
        Pk = P[k]
        for i in range(3):
            ms_patt[i] += Pk[i, i]
            ms_pbias[i] += Pk[3 + i, 3 + i]
        if k < M:
            kept_att[k, 0], kept_att[k, 1], kept_att[k, 2] = e0, e1, e2
            kept_bias[k, 0], kept_bias[k, 1], kept_bias[k, 2] = f0, f1, f2
            if d4 < 0.0:
                kept_dq[k, 0], kept_dq[k, 1], kept_dq[k, 2], kept_dq[k, 3] = -d1, -d2, -d3, -d4
            else:
                kept_dq[k, 0], kept_dq[k, 1], kept_dq[k, 2], kept_dq[k, 3] = d1, d2, d3, d4
        # NEES by the Schur complement of the attitude block
        _inv3_into(Pk[:3, :3], Ai)
        y0 = Ai[0, 0] * e0 + Ai[0, 1] * e1 + Ai[0, 2] * e2
        y1 = Ai[1, 0] * e0 + Ai[1, 1] * e1 + Ai[1, 2] * e2
        y2 = Ai[2, 0] * e0 + Ai[2, 1] * e1 + Ai[2, 2] * e2
        n3 = e0 * y0 + e1 * y1 + e2 * y2
        # T = Ai Bm ; S = D − Bmᵀ T
        for i in range(3):
            for j in range(3):
                T[i, j] = Ai[i, 0] * Pk[0, 3 + j] + Ai[i, 1] * Pk[1, 3 + j] + Ai[i, 2] * Pk[2, 3 + j]
        for i in range(3):
            for j in range(3):
                Sm[i, j] = Pk[3 + i, 3 + j] - (Pk[0, 3 + i] * T[0, j] + Pk[1, 3 + i] * T[1, j] + Pk[2, 3 + i] * T[2, j])
        r0 = f0 - (Pk[0, 3] * y0 + Pk[1, 3] * y1 + Pk[2, 3] * y2)
        r1 = f1 - (Pk[0, 4] * y0 + Pk[1, 4] * y1 + Pk[2, 4] * y2)
        r2 = f2 - (Pk[0, 5] * y0 + Pk[1, 5] * y1 + Pk[2, 5] * y2)
        _inv3_into(Sm, Si)
        n6 = n3 + (r0 * (Si[0, 0] * r0 + Si[0, 1] * r1 + Si[0, 2] * r2)
                   + r1 * (Si[1, 0] * r0 + Si[1, 1] * r1 + Si[1, 2] * r2)
                   + r2 * (Si[2, 0] * r0 + Si[2, 1] * r1 + Si[2, 2] * r2))
        n6s += n6
        n3s += n3
    return n6s / B, n3s / B


class KernelMekf:
    """One reference MEKF (the station's single run) on the compiled kernel, with the attributes of a batch-of-one
    :class:`gse.estimation.mekf.Mekf` (``q`` (1, 4), ``b`` (1, 3), ``P`` (1, 6, 6), ``nis``, ``updates``, ``rejected``,
    ``nis_gate``, ``max_step_s``) so callers need not know which one they hold."""

    def __init__(self, q0, b0, P0, sigma_v, sigma_u, nis_gate: float | None = None, max_step_s: float = 0.15):
        q0 = np.asarray(q0, dtype=float).reshape(1, 4)
        self.q = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
        self.b = np.broadcast_to(np.asarray(b0, dtype=float), (1, 3)).copy()
        self.P = np.broadcast_to(np.asarray(P0, dtype=float), (1, 6, 6)).copy()
        sv = np.broadcast_to(np.asarray(sigma_v, dtype=float), (3,))
        su = np.broadcast_to(np.asarray(sigma_u, dtype=float), (3,))
        self._qdiag = np.concatenate([sv * sv, su * su])  # diag(GQGᵀ) of the model given (four gyros)
        self._qd_now, self._qoff = self._qdiag, None  # the noise in use (set_process_noise)
        self.nis_gate = nis_gate
        self._gate = math.inf if nis_gate is None else float(nis_gate)
        self.max_step_s = float(max_step_s)
        self.nis = np.full(1, np.nan)
        self.updates = np.zeros(1, dtype=np.int64)
        self.rejected = np.zeros(1, dtype=np.int64)
        self._q0, self._b0, self._P0 = self.q[0], self.b[0], self.P[0]
        self._u = np.zeros(3)

    @property
    def batch(self) -> int:
        return 1

    def propagate(self, u, dt: float) -> None:
        """As ``Mekf.propagate`` (``u`` (3,) or (1, 3) rad/s, ``dt`` s)."""
        if dt <= 0.0:
            return
        if not (u.__class__ is np.ndarray and u.shape == (3,) and u.dtype == np.float64):
            uu = self._u
            uu[:] = np.reshape(u, 3)
            u = uu
        if self._qoff is None:
            propagate(self._q0, self._b0, self._P0, u, float(dt), self._qd_now, self.max_step_s)
        else:
            propagate_full(self._q0, self._b0, self._P0, u, float(dt), self._qd_now, self._qoff, self.max_step_s)

    def set_process_noise(self, gqg=None) -> None:
        """Use the continuous-time ``GQGᵀ`` (6, 6; rad²/s for the rate block, rad²/s³ for the bias block) from now
        on, e.g. the 3-gyro noise after an exclusion; ``None``: the diagonal model given at construction. As
        ``Mekf.set_process_noise``."""
        if gqg is None:
            self._qd_now, self._qoff = self._qdiag, None
            return
        g = np.array(gqg, dtype=float).reshape(6, 6)
        d = np.ascontiguousarray(np.diag(g).copy())
        off = g - np.diag(d)
        self._qd_now, self._qoff = d, (np.ascontiguousarray(off) if np.any(off) else None)

    def propagate_hold(self, u: np.ndarray, dt: float, pinv: np.ndarray, rates) -> np.ndarray:
        """``propagate(u, dt)`` and the next held rate ``W⁺ rates`` (a new (3,) array, rad/s) in one kernel call;
        ``u`` and ``pinv`` (3, 4) float64 arrays, ``rates`` the four sense-axis rates (rad/s)."""
        r0, r1, r2, r3 = rates
        u_next = np.empty(3)
        propagate_hold(self._q0, self._b0, self._P0, u, float(dt), self._qd_now, self.max_step_s, pinv,
                       float(r0), float(r1), float(r2), float(r3), u_next)
        return u_next

    def update(self, q_m, R, active=None) -> np.ndarray:
        """As ``Mekf.update`` for the one run; returns the NIS (1,) (NaN when not attempted)."""
        qm = q_m if (q_m.__class__ is np.ndarray and q_m.shape == (4,) and q_m.dtype == np.float64) \
            else np.asarray(q_m, dtype=float).reshape(4)
        RR = R if (R.__class__ is np.ndarray and R.shape == (3, 3) and R.dtype == np.float64) \
            else np.asarray(R, dtype=float).reshape(3, 3)
        act = True if active is None else bool(np.asarray(active).reshape(-1)[0])
        nis, code = update(self._q0, self._b0, self._P0, qm, RR, self._gate, act)
        if code == 1:
            self.updates[0] += 1
        elif code == 2:
            self.rejected[0] += 1
        self.nis[0] = nis if code != 0 else np.nan
        return self.nis.copy()


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, on throw-away data."""
    q = np.array([0.0, 0.0, 0.0, 1.0])
    b = np.zeros(3)
    P = np.eye(6) * 1e-4
    qd = np.full(6, 1e-8)
    propagate(q, b, P, np.zeros(3), 0.1, qd, 0.15)
    propagate_n(q, b, P, np.zeros(3), 0.1, qd, 1)
    propagate_full(q, b, P, np.zeros(3), 0.1, qd, np.zeros((6, 6)), 0.15)
    propagate_hold(q, b, P, np.zeros(3), 0.1, qd, 0.15, np.zeros((3, 4)), 0.0, 0.0, 0.0, 0.0, np.empty(3))
    update(q, b, P, np.array([0.0, 0.0, 0.0, 1.0]), np.eye(3) * 1e-4, math.inf, True)
    qb, bb, Pb = q[None].copy(), b[None].copy(), P[None].copy()
    propagate_batch(qb, bb, Pb, np.zeros((1, 3)), 0.1, qd, 0.15)
    update_batch(qb, bb, Pb, qb.copy(), (np.eye(3) * 1e-4)[None], math.inf, np.ones(1, dtype=np.bool_),
                 np.empty(1), np.empty(1, dtype=np.int64))


def _mekf_base():
    from gse.estimation.mekf import Mekf

    return Mekf


class BatchKernelMekf(_mekf_base()):
    """A batch of B reference MEKFs (Monte Carlo) on the compiled kernel: a :class:`gse.estimation.mekf.Mekf` whose
    ``propagate`` and ``update`` run the kernel over the runs (same state arrays, same results to rounding)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.q = np.ascontiguousarray(self.q)
        self._gate = math.inf if self.nis_gate is None else float(self.nis_gate)

    def propagate(self, u, dt: float) -> None:
        if dt <= 0.0:
            return
        if self._qoff is not None:  # a full Q (set_process_noise): the numpy steps
            super().propagate(u, dt)
            return
        u = np.ascontiguousarray(np.broadcast_to(np.asarray(u, dtype=float), (self.batch, 3)))
        propagate_batch(self.q, self.b, self.P, u, float(dt), self._qdiag, self.max_step_s)

    def update(self, q_m, R, active=None) -> np.ndarray:
        B = self.batch
        q_m = np.ascontiguousarray(np.broadcast_to(np.asarray(q_m, dtype=float), (B, 4)))
        R = np.ascontiguousarray(np.broadcast_to(np.asarray(R, dtype=float), (B, 3, 3)))
        act = np.ones(B, dtype=np.bool_) if active is None else np.ascontiguousarray(active, dtype=np.bool_)
        nis = np.empty(B)
        code = np.empty(B, dtype=np.int64)
        update_batch(self.q, self.b, self.P, q_m, R, self._gate, act, nis, code)
        self.updates += code == 1
        self.rejected += code == 2
        self.nis = np.where(code != 0, nis, np.nan)
        return self.nis.copy()
