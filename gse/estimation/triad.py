"""TRIAD attitude determination and its attitude-error covariance (Shuster & Oh 1981), batched.

Conventions (docs/design.md §3): ``A(q)`` maps reference (inertial) vectors into the body frame, so a perfect
measurement is ``b = A(q) r``. The error is the full-angle body-frame vector
``δθ = error_angle_vector(q_true, q_est) = 2 s vec(q_true ⊗ q_est⁻¹)``; the covariance below is ``E[δθ δθᵀ]``
(rad², body frame) for measurement noise of ``σ`` (rad) per transverse axis on each unit vector (the QUEST
measurement model: each measured vector is the true one turned by a small random rotation).
"""

from __future__ import annotations

import numpy as np

from gse.estimation import quaternion as quat


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _triad_frame(v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """Orthonormal frame (..., 3, 3) with columns ``[v1, v1×v2, v1×(v1×v2)]`` (normalised)."""
    t1 = _unit(v1)
    t2 = _unit(np.cross(t1, v2))
    t3 = np.cross(t1, t2)
    return np.stack([t1, t2, t3], axis=-1)


def triad(b1: np.ndarray, b2: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Quaternion (..., 4), q4 ≥ 0, with ``A(q) r ≈ b``: body vectors ``b1, b2`` (..., 3), reference vectors
    ``r1, r2`` (..., 3); all broadcast. ``b1``/``r1`` is the anchor: ``A(q) r1`` is exactly ``b1/|b1|``; the second
    pair only fixes the rotation about it. The pairs must not be parallel.
    """
    b1, b2, r1, r2 = (np.asarray(x, dtype=float) for x in (b1, b2, r1, r2))
    mb = _triad_frame(b1, b2)
    mr = _triad_frame(r1, r2)
    a = mb @ np.swapaxes(mr, -1, -2)
    return quat.from_matrix(a)


def triad_covariance(b1: np.ndarray, b2: np.ndarray, sigma1, sigma2) -> np.ndarray:
    """Attitude-error covariance (..., 3, 3) of :func:`triad` (rad², full angle, body frame).

    ``P = σ1² I + (1/|b1×b2|²)[(σ2² − σ1²) b1b1ᵀ + σ1² (b1·b2)(b1b2ᵀ + b2b1ᵀ)]`` (Shuster & Oh 1981, J. Guidance
    Control 4(1), for TRIAD with b1 the anchor), with ``b1, b2`` normalised here; ``σ1, σ2`` (rad, per transverse axis) of the anchor and
    the second vector, scalars or arrays broadcasting against the batch shape. Derivation check (first order):
    the anchor fixes the error across ``b1`` (covariance ``σ1²(I − b1b1ᵀ)``); the error about ``b1`` is
    ``α = [|c| δb2·n + (b1·b2) δθ⊥·b2]/|c|²`` with ``c = b1×b2``, ``n = c/|c|``, giving the terms above. The sign
    convention of δθ does not enter (the covariance is even in δθ). Verified by Monte Carlo in
    tests/test_triad.py. Evaluate it with the measured vectors: the error of doing so is second order.
    """
    b1 = _unit(np.asarray(b1, dtype=float))
    b2 = _unit(np.asarray(b2, dtype=float))
    s1 = np.asarray(sigma1, dtype=float)[..., None, None] ** 2
    s2 = np.asarray(sigma2, dtype=float)[..., None, None] ** 2
    d = np.sum(b1 * b2, axis=-1)[..., None, None]
    c2 = np.sum(np.cross(b1, b2) ** 2, axis=-1)[..., None, None]
    o11 = b1[..., :, None] * b1[..., None, :]
    o12 = b1[..., :, None] * b2[..., None, :]
    return s1 * np.eye(3) + ((s2 - s1) * o11 + s1 * d * (o12 + np.swapaxes(o12, -1, -2))) / c2
