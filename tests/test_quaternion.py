"""Quaternion identities of docs/design.md §3, checked on random batches."""

import numpy as np
import pytest
from scipy.linalg import expm

from gse.estimation import quaternion as Q


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_product_composes_attitude_matrices(rng):
    p, q = Q.random_unit(rng, (50,)), Q.random_unit(rng, (50,))
    np.testing.assert_allclose(Q.attitude_matrix(Q.multiply(p, q)),
                               Q.attitude_matrix(p) @ Q.attitude_matrix(q), atol=1e-14)


def test_attitude_matrix_is_rotation_and_matches_formula(rng):
    q = Q.random_unit(rng, (20,))
    A = Q.attitude_matrix(q)
    np.testing.assert_allclose(A @ np.swapaxes(A, 1, 2), np.broadcast_to(np.eye(3), A.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(A), 1.0, atol=1e-14)
    # A(q) = (q4² − |q|²) I + 2 q qᵀ − 2 q4 [q×], element by element for one quaternion
    v, s = q[0, :3], q[0, 3]
    ref = (s * s - v @ v) * np.eye(3) + 2 * np.outer(v, v) - 2 * s * Q.cross_matrix(v)
    np.testing.assert_allclose(A[0], ref, atol=1e-15)


def test_small_rotation_maps_reference_into_body():
    # A body rotated by +90° about z sees the inertial x axis at body −y.
    q = Q.from_axis_angle([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(Q.attitude_matrix(q) @ [1, 0, 0], [0, -1, 0], atol=1e-15)


def test_xi_identities(rng):
    q = Q.random_unit(rng, (30,))
    p = Q.random_unit(rng, (30,))
    w = rng.standard_normal((30, 3))
    X = Q.xi_matrix(q)
    np.testing.assert_allclose(np.swapaxes(X, 1, 2) @ X, np.broadcast_to(np.eye(3), (30, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(np.einsum("bij,bi->bj", X, q), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", Q.omega_matrix(w), q), np.einsum("bij,bj->bi", X, w),
                               atol=1e-14)
    np.testing.assert_allclose(Q.multiply(p, Q.conjugate(q))[:, :3], np.einsum("bij,bi->bj", X, p), atol=1e-14)


def test_propagation_matrix_equals_matrix_exponential(rng):
    for scale in (1e-9, 1e-3, 0.3, 3.0):
        w = rng.standard_normal(3) * scale
        np.testing.assert_allclose(Q.propagation_matrix(w), expm(0.5 * Q.omega_matrix(w)), atol=1e-14)


def test_rotation_quaternion_matches_propagation_matrix(rng):
    w = rng.standard_normal((10, 3))
    q = Q.random_unit(rng, (10,))
    np.testing.assert_allclose(Q.multiply(Q.rotation_quaternion(w), q),
                               np.einsum("bij,bj->bi", Q.propagation_matrix(w), q), atol=1e-14)


def test_from_matrix_inverts_attitude_matrix(rng):
    q = Q.random_unit(rng, (200,))
    np.testing.assert_allclose(Q.from_matrix(Q.attitude_matrix(q)), Q.positive(q), atol=1e-13)
    # rotations by ~180° (q4 ≈ 0) take another branch of Shepperd's method
    qa = Q.from_axis_angle(rng.standard_normal((20, 3)), np.full(20, np.pi))
    np.testing.assert_allclose(Q.attitude_matrix(Q.from_matrix(Q.attitude_matrix(qa))), Q.attitude_matrix(qa),
                               atol=1e-13)


def test_error_angle_and_difference_angle(rng):
    q = Q.random_unit(rng, (10,))
    e = rng.standard_normal((10, 3)) * 0.01
    q_true = Q.multiply(Q.rotation_quaternion(e), q)
    np.testing.assert_allclose(Q.error_angle_vector(q_true, q), e, rtol=1e-4)
    np.testing.assert_allclose(Q.error_angle_vector(-q_true, q), e, rtol=1e-4)  # sign-invariant
    np.testing.assert_allclose(Q.angle_between(q_true, q), np.linalg.norm(e, axis=1), rtol=1e-12)
    # exact also far from small angles
    big = Q.from_axis_angle([1, 0, 0], 2.5)
    assert abs(Q.angle_between(big, Q.IDENTITY) - 2.5) < 1e-12
