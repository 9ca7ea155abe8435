"""TRIAD: exactness without noise and its covariance against a Monte Carlo."""

import numpy as np

from gse.estimation import quaternion as quat
from gse.estimation.triad import triad, triad_covariance


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perturb(rng, b, sigma):
    """Turn unit vectors b (N, 3) by small random rotations N(0, σ² I₃) (σ per transverse axis)."""
    turn = quat.attitude_matrix(quat.rotation_quaternion(sigma * rng.standard_normal(b.shape)))
    return np.einsum("nij,nj->ni", turn, b)


def test_triad_exact_without_noise():
    rng = np.random.default_rng(10)
    n = 2000
    q = quat.random_unit(rng, (n,))
    r1 = _unit(rng.standard_normal((n, 3)))
    r2 = _unit(rng.standard_normal((n, 3)))
    keep = np.linalg.norm(np.cross(r1, r2), axis=-1) > 0.05
    a = quat.attitude_matrix(q)
    b1 = np.einsum("nij,nj->ni", a, r1) * 3.0  # lengths do not matter
    b2 = np.einsum("nij,nj->ni", a, r2) * 0.5
    qe = triad(b1, b2, r1, r2)
    assert np.all(qe[..., 3] >= 0)
    assert np.max(quat.angle_between(qe[keep], q[keep])) < 1e-9


def test_anchor_is_exact_with_noise_on_the_second_vector():
    rng = np.random.default_rng(11)
    n = 500
    q = quat.random_unit(rng, (n,))
    r1, r2 = np.array([1.0, 0, 0]), _unit(np.array([1.0, 1.0, 0.3]))
    a = quat.attitude_matrix(q)
    b1 = a @ r1
    b2 = _perturb(rng, a @ r2, 0.05)
    qe = triad(b1, b2, r1, r2)
    assert np.allclose(quat.attitude_matrix(qe) @ r1, b1, atol=1e-12)


def _mc(rng, n, q, r1, r2, s1, s2):
    a = quat.attitude_matrix(q)
    b1 = _perturb(rng, np.broadcast_to(a @ r1, (n, 3)), s1)
    b2 = _perturb(rng, np.broadcast_to(a @ r2, (n, 3)), s2)
    qe = triad(b1, b2, r1, r2)
    return quat.error_angle_vector(q, qe), b1, b2, a @ r1, a @ r2


def test_covariance_matches_monte_carlo():
    """10⁴ draws, non-orthogonal references (50° apart), different σ, a non-trivial attitude (body ≠ reference
    frame). The sample variance along each eigenvector of P has relative standard error sqrt(2/N) = 1.4 %; allow
    4.5 of them. Cross terms are checked through the eigenvectors (a wrong sign of the (b1·b2) term changes them)."""
    rng = np.random.default_rng(12)
    n = 10_000
    q = quat.normalize(np.array([0.3, -0.5, 0.2, 0.8]))
    r1 = np.array([1.0, 0.0, 0.0])
    r2 = np.array([np.cos(np.radians(50)), np.sin(np.radians(50)), 0.0])
    s1, s2 = 1e-3, 2.5e-3
    err, b1m, b2m, b1, b2 = _mc(rng, n, q, r1, r2, s1, s2)
    p = triad_covariance(b1, b2, s1, s2)
    tol = 4.5 * np.sqrt(2.0 / n)
    lam, vec = np.linalg.eigh(p)
    proj = err @ vec
    rel = proj.var(axis=0) / lam - 1.0
    assert np.all(np.abs(rel) < tol), rel
    # decorrelated along P's eigenvectors: the sample correlation of independent normals has σ = 1/√N
    c = np.corrcoef(proj.T)
    assert np.all(np.abs(c[np.triu_indices(3, 1)]) < 4.5 / np.sqrt(n))
    # NEES with the covariance evaluated from the MEASURED vectors: mean 3, σ of the mean sqrt(6/N)
    pm = triad_covariance(b1m, b2m, s1, s2)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(pm), err)
    assert abs(nees.mean() - 3.0) < 4.5 * np.sqrt(6.0 / n)
    # the test has power: the same formula with the cross term's sign flipped fails it
    d = b1 @ b2
    wrong = p - 2 * s1**2 * d * (np.outer(b1, b2) + np.outer(b2, b1)) / np.sum(np.cross(b1, b2) ** 2)
    lam_w, vec_w = np.linalg.eigh(wrong)
    assert np.any(np.abs((err @ vec_w).var(axis=0) / lam_w - 1.0) > tol)


def test_orthogonal_references_give_sigma_squared_identity():
    b1, b2 = np.array([0.0, 0.6, 0.8]), np.array([1.0, 0.0, 0.0])
    assert np.allclose(triad_covariance(b1, b2, 0.02, 0.02), 0.02**2 * np.eye(3))
    p = triad_covariance(b1, b2, 0.01, 0.03)
    assert np.isclose(b1 @ p @ b1, 0.03**2)  # rotation about the anchor comes from the second vector
    assert np.isclose(b2 @ p @ b2, 0.01**2)


def test_batched_shapes():
    rng = np.random.default_rng(13)
    b1 = _unit(rng.standard_normal((2, 5, 3)))
    b2 = _unit(rng.standard_normal((2, 5, 3)))
    assert triad(b1, b2, b1, b2).shape == (2, 5, 4)
    assert triad_covariance(b1, b2, 0.01, np.full((2, 5), 0.02)).shape == (2, 5, 3, 3)
