"""Quaternion algebra in the seed paper's (Shuster's) convention, vectorised over leading axes.

- Scalar-last: ``q = [q1, q2, q3, q4]``, q4 the scalar; arrays have shape ``(..., 4)``.
- ``A(q) = (q4² − |q|²) I + 2 q qᵀ − 2 q4 [q×]`` maps reference (inertial) vectors into the body frame.
- The product satisfies ``A(p ⊗ q) = A(p) A(q)``:
  ``p ⊗ q = [p4 q + q4 p − p × q ; p4 q4 − p·q]`` (vector parts p, q).
- ``[v×]`` is the cross-product matrix, ``Ω(ω) = [[−[ω×], ω], [−ωᵀ, 0]]``, ``Ξ(q) = [[q4 I + [q×]], [−qᵀ]]``;
  kinematics ``q̇ = ½ Ω(ω) q = ½ Ξ(q) ω`` with ω the body rate (rad/s).
- Attitude errors are full angles in the body frame: ``q_true = δq ⊗ q_est``, ``δθ = 2 s vec(δq)``.

Every function accepts a single quaternion or any batch (leading axes broadcast).
"""

from __future__ import annotations

import numpy as np

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def cross_matrix(v: np.ndarray) -> np.ndarray:
    """``[v×]`` for ``v`` of shape (..., 3) → (..., 3, 3), so that ``[v×] w = v × w``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``p ⊗ q`` with ``A(p ⊗ q) = A(p) A(q)``: ``[p4 q + q4 p − p × q ; p4 q4 − p·q]`` (vector parts p, q)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    p1, p2, p3, p4 = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    q1, q2, q3, q4 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            p4 * q1 + q4 * p1 - (p2 * q3 - p3 * q2),
            p4 * q2 + q4 * p2 - (p3 * q1 - p1 * q3),
            p4 * q3 + q4 * p3 - (p1 * q2 - p2 * q1),
            p4 * q4 - (p1 * q1 + p2 * q2 + p3 * q3),
        ],
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """``q⁻¹`` of a unit quaternion (vector part negated)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


inverse = conjugate


def normalize(q: np.ndarray) -> np.ndarray:
    """``q / |q|``."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def positive(q: np.ndarray) -> np.ndarray:
    """The sign choice with ``q4 ≥ 0`` (q and −q are the same attitude)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., 3:] < 0.0, -q, q)


def attitude_matrix(q: np.ndarray) -> np.ndarray:
    """``A(q)`` (..., 3, 3): maps reference-frame vectors into the body frame."""
    q = np.asarray(q, dtype=float)
    q1, q2, q3, q4 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    d = q4 * q4 - q1 * q1 - q2 * q2 - q3 * q3
    a = np.empty(q.shape[:-1] + (3, 3))
    a[..., 0, 0] = d + 2 * q1 * q1
    a[..., 1, 1] = d + 2 * q2 * q2
    a[..., 2, 2] = d + 2 * q3 * q3
    a[..., 0, 1] = 2 * (q1 * q2 + q4 * q3)
    a[..., 1, 0] = 2 * (q1 * q2 - q4 * q3)
    a[..., 0, 2] = 2 * (q1 * q3 - q4 * q2)
    a[..., 2, 0] = 2 * (q1 * q3 + q4 * q2)
    a[..., 1, 2] = 2 * (q2 * q3 + q4 * q1)
    a[..., 2, 1] = 2 * (q2 * q3 - q4 * q1)
    return a


def from_matrix(a: np.ndarray) -> np.ndarray:
    """The unit quaternion (q4 ≥ 0) with ``A(q) = a`` (Shepperd's method, stable for any rotation)."""
    a = np.asarray(a, dtype=float)
    tr = np.trace(a, axis1=-2, axis2=-1)
    # Four candidate denominators; take the largest for numerical stability.
    cand = np.stack([1 + 2 * a[..., 0, 0] - tr, 1 + 2 * a[..., 1, 1] - tr, 1 + 2 * a[..., 2, 2] - tr, 1 + tr], -1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(a.shape[:-2] + (4,))
    # With A = (q4²−|q|²)I + 2qqᵀ − 2q4[q×]:  A12 − A21 = 4 q4 q3, A20 − A02 = 4 q4 q2, A01 − A10 = 4 q4 q1 ... signs:
    # A[0,1] = 2 q1 q2 + 2 q4 q3, A[1,0] = 2 q1 q2 − 2 q4 q3  →  A01 − A10 = 4 q4 q3.
    d12 = a[..., 1, 2] - a[..., 2, 1]  # 4 q4 q1
    d20 = a[..., 2, 0] - a[..., 0, 2]  # 4 q4 q2
    d01 = a[..., 0, 1] - a[..., 1, 0]  # 4 q4 q3
    s01 = a[..., 0, 1] + a[..., 1, 0]  # 4 q1 q2
    s02 = a[..., 0, 2] + a[..., 2, 0]  # 4 q1 q3
    s12 = a[..., 1, 2] + a[..., 2, 1]  # 4 q2 q3
    r = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 0.0))  # 2|q_k|
    c0 = np.stack([r, s01 / r, s02 / r, d12 / r], -1)
    c1 = np.stack([s01 / r, r, s12 / r, d20 / r], -1)
    c2 = np.stack([s02 / r, s12 / r, r, d01 / r], -1)
    c3 = np.stack([d12 / r, d20 / r, d01 / r, r], -1)
    allc = np.stack([c0, c1, c2, c3], -2)
    q = 0.5 * np.take_along_axis(allc, k[..., None, None].repeat(4, -1), -2)[..., 0, :]
    return positive(normalize(q))


def omega_matrix(w: np.ndarray) -> np.ndarray:
    """``Ω(ω)`` (..., 4, 4) with ``q̇ = ½ Ω(ω) q``."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (4, 4))
    out[..., :3, :3] = -cross_matrix(w)
    out[..., :3, 3] = w
    out[..., 3, :3] = -w
    return out


def xi_matrix(q: np.ndarray) -> np.ndarray:
    """``Ξ(q)`` (..., 4, 3) with ``ΞᵀΞ = I``, ``Ξᵀq = 0``, ``Ω(ω) q = Ξ(q) ω``."""
    q = np.asarray(q, dtype=float)
    out = np.empty(q.shape[:-1] + (4, 3))
    out[..., :3, :] = q[..., 3, None, None] * np.eye(3) + cross_matrix(q[..., :3])
    out[..., 3, :] = -q[..., :3]
    return out


def rotation_quaternion(dtheta: np.ndarray) -> np.ndarray:
    """The quaternion of a body-frame rotation vector ``Δθ`` (rad): ``[sin(|Δθ|/2) Δθ/|Δθ|, cos(|Δθ|/2)]``.

    Propagation over a step is ``q_{k+1} = rotation_quaternion(ω Δt) ⊗ q_k``, which equals ``M(Δθ) q_k`` with
    ``M(Δθ) = cos(|Δθ|/2) I + sin(|Δθ|/2)/|Δθ| Ω(Δθ)`` (docs/design.md §4). Series used near zero.
    """
    dtheta = np.asarray(dtheta, dtype=float)
    ang = np.linalg.norm(dtheta, axis=-1, keepdims=True)
    half = 0.5 * ang
    small = ang < 1e-6
    # sin(x/2)/x ≈ 1/2 − x²/48 for small x
    k = np.where(small, 0.5 - ang * ang / 48.0, np.sin(half) / np.where(small, 1.0, ang))
    return np.concatenate([k * dtheta, np.cos(half)], axis=-1)


def propagation_matrix(dtheta: np.ndarray) -> np.ndarray:
    """``M(Δθ)`` (..., 4, 4), the exact transition of ``q̇ = ½ Ω(ω) q`` for constant ω with ``Δθ = ω Δt``."""
    dtheta = np.asarray(dtheta, dtype=float)
    ang = np.linalg.norm(dtheta, axis=-1)
    small = ang < 1e-6
    k = np.where(small, 0.5 - ang * ang / 48.0, np.sin(0.5 * ang) / np.where(small, 1.0, ang))
    return np.cos(0.5 * ang)[..., None, None] * np.eye(4) + k[..., None, None] * omega_matrix(dtheta)


def error_angle_vector(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """Full-angle body-frame error ``δθ = 2 s vec(q_true ⊗ q_est⁻¹)``, ``s = sign(δq4)`` (..., 3), rad.

    Equals ``2 s Ξ(q_est)ᵀ q_true``: the small-angle error the filter's covariance describes.
    """
    dq = multiply(q_true, conjugate(q_est))
    s = np.where(dq[..., 3:] < 0.0, -1.0, 1.0)
    return 2.0 * s * dq[..., :3]


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of ``p ⊗ q⁻¹``: ``2 atan2(|vec δq|, |δq4|)`` — exact for any size."""
    dq = multiply(p, conjugate(q))
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., :3], axis=-1), np.abs(dq[..., 3]))


def from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` (rad) about the unit ``axis``, as ``rotation_quaternion(axis·angle)``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    return rotation_quaternion(axis * np.asarray(angle, dtype=float)[..., None])


def random_unit(rng: np.random.Generator, shape: tuple[int, ...] = ()) -> np.ndarray:
    """Uniformly distributed random attitudes (q4 ≥ 0)."""
    q = rng.standard_normal(shape + (4,))
    return positive(normalize(q))
