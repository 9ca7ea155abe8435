"""The reference MEKF (docs/design.md §4): Φ against a numerical Jacobian, update algebra, gating, gaps, steady state,
and a single-run NIS consistency check with a bound from theory (§5)."""

import math

import numpy as np
import pytest

from gse.estimation import quaternion as Q
from gse.estimation.mekf import Mekf, initial_covariance, transition_matrix
from gse.estimation.steady_state import dlqe_steady_state, farrenkopf

SPIN = 40 * 2 * math.pi / 60  # rad/s


def _numerical_phi(q_hat, b_hat, u, dt, eps=1e-7):
    """Jacobian of the error after one noise-free step w.r.t. the error before it, by central differences."""
    def step(q, b):
        return Q.normalize(Q.multiply(Q.rotation_quaternion((u - b) * dt), q))

    qh1 = step(q_hat, b_hat)
    J = np.zeros((6, 6))
    for j in range(6):
        cols = []
        for sgn in (1, -1):
            dx = np.zeros(6)
            dx[j] = sgn * eps
            q = Q.multiply(Q.rotation_quaternion(dx[:3]), q_hat)
            b = b_hat + dx[3:]
            cols.append(np.concatenate([Q.error_angle_vector(step(q, b), qh1), dx[3:]]))
        J[:, j] = (cols[0] - cols[1]) / (2 * eps)
    return J


@pytest.mark.parametrize("rate", [0.0, 0.3, SPIN])
def test_phi_matches_numerical_jacobian(rate):
    rng = np.random.default_rng(11)
    q_hat = Q.random_unit(rng)
    b_hat = rng.standard_normal(3) * 0.01
    u = b_hat + rate * np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    dt = 0.1
    phi = transition_matrix(q_hat, b_hat, u, dt)
    J = _numerical_phi(q_hat, b_hat, u, dt)
    np.testing.assert_allclose(phi[:3, :3], J[:3, :3], atol=1e-7)  # Θ is exact
    np.testing.assert_allclose(phi[3:], J[3:], atol=1e-7)
    # Ψ = −(Θ+I)Δt/2 is the trapezoidal rule: off by O((ωΔt)²) — DESIGN says about 1 % at 40 rpm and 10 Hz
    rel = np.linalg.norm(phi[:3, 3:] - J[:3, 3:]) / np.linalg.norm(J[:3, 3:])
    assert rel <= 0.5 * (rate * dt) ** 2 / 6 + 1e-6


def test_psi_error_is_third_order_in_the_step():
    b_hat = np.zeros(3)
    u = np.array([0.0, 0.0, SPIN])
    errs = []
    for dt in (0.1, 0.05):
        phi = transition_matrix(Q.IDENTITY, b_hat, u, dt)
        J = _numerical_phi(Q.IDENTITY, b_hat, u, dt)
        errs.append(np.linalg.norm(phi[:3, 3:] - J[:3, 3:]))
    assert 7.0 < errs[0] / errs[1] < 9.0


def test_joseph_update_equals_optimal_form_and_reduces_covariance():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((6, 6))
    P0 = A @ A.T * 1e-4 + np.eye(6) * 1e-5
    R = np.diag([1e-4, 2e-4, 3e-4])
    f = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-5)
    f.update(Q.rotation_quaternion(np.array([0.003, -0.002, 0.001])), R)
    K = P0[:, :3] @ np.linalg.inv(P0[:3, :3] + R)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    np.testing.assert_allclose(f.P[0], (np.eye(6) - K @ H) @ P0, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(f.P[0]) > 0)


def test_update_moves_the_estimate_by_the_gain_times_innovation():
    P0 = initial_covariance(0.01, 0.001)
    R = np.eye(3) * 1e-4
    f = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-5)
    z = np.array([0.004, 0.0, -0.002])
    f.update(Q.rotation_quaternion(z), R)
    gain = 1e-4 / (1e-4 + 1e-4)
    # the innovation is 2 sin(|z|/2) ẑ, equal to z to second order
    np.testing.assert_allclose(Q.error_angle_vector(f.q[0], Q.IDENTITY), gain * z, rtol=1e-5)
    # the measured quaternion's sign does not matter
    g = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-5)
    g.update(-Q.rotation_quaternion(z), R)
    np.testing.assert_allclose(g.q, f.q, atol=1e-15)


def test_nis_gate_rejects_and_counts():
    P0 = initial_covariance(0.01, 0.001)
    R = np.eye(3) * 1e-4
    f = Mekf(np.tile(Q.IDENTITY, (2, 1)), np.zeros(3), P0, 1e-3, 1e-5, nis_gate=16.27)
    far = Q.rotation_quaternion(np.array([0.3, 0.0, 0.0]))  # ~21σ of the innovation
    near = Q.rotation_quaternion(np.array([0.005, 0.0, 0.0]))
    q_before = f.q.copy()
    P_before = f.P.copy()
    nis = f.update(np.stack([far, near]), R)
    assert nis[0] > 16.27 > nis[1]
    np.testing.assert_array_equal(f.q[0], q_before[0])
    np.testing.assert_array_equal(f.P[0], P_before[0])
    assert not np.allclose(f.q[1], q_before[1])
    assert list(f.rejected) == [1, 0] and list(f.updates) == [0, 1]
    # inactive runs are neither updated nor counted
    nis = f.update(np.stack([near, near]), R, active=np.array([False, True]))
    assert math.isnan(nis[0]) and list(f.rejected) == [1, 0] and list(f.updates) == [0, 2]


def test_gap_is_bridged_in_sub_steps():
    P0 = initial_covariance(1e-4, 0.05)  # bias uncertainty dominates, where Ψ matters
    u = np.array([0.0, 0.0, SPIN])
    one = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-4, max_step_s=0.1)
    one.propagate(u, 1.0)
    ten = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-4, max_step_s=0.1)
    for _ in range(10):
        ten.propagate(u, 0.1)
    np.testing.assert_allclose(one.P, ten.P, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(one.q, ten.q, atol=1e-14)
    # against a fine (1 ms) reference the sub-stepped gap is within 1 %; one long trapezoid step is not
    fine = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-4, max_step_s=0.001)
    fine.propagate(u, 1.0)
    coarse = Mekf(Q.IDENTITY, np.zeros(3), P0, 1e-3, 1e-4, max_step_s=10.0)
    coarse.propagate(u, 1.0)
    err = lambda f: np.linalg.norm(f.P[0, :3, :3] - fine.P[0, :3, :3]) / np.linalg.norm(fine.P[0, :3, :3])  # noqa
    assert err(one) < 0.01
    assert err(coarse) > 0.1


def test_covariance_recursion_reaches_farrenkopf_and_dlqe():
    sn = 0.02
    sv = math.radians(3.0) * math.sqrt(0.1) * math.sqrt(0.75)
    su = math.radians(0.05) * math.sqrt(0.75)
    f = Mekf(Q.IDENTITY, np.zeros(3), initial_covariance(0.1, 0.01), sv, su)
    for _ in range(400):
        for _ in range(10):
            f.propagate(np.zeros(3), 0.1)
        f.update(Q.IDENTITY, np.eye(3) * sn**2)
    fk = farrenkopf(sn, sv, su, 1.0)
    dq = dlqe_steady_state(sn, sv, su, 1.0)
    assert dq.attitude_var_post == pytest.approx(fk.attitude_var_post, rel=1e-9)
    assert dq.bias_var_post == pytest.approx(fk.bias_var_post, rel=1e-9)
    assert dq.gain == pytest.approx(fk.gain, rel=1e-9)
    # trapezoidal Q over 10 sub-steps vs the exact discrete Q: differences of order σ_u²Δt³, far below 1e-4
    for i in range(3):
        assert f.P[0, i, i] == pytest.approx(fk.attitude_var_post, rel=1e-4)
        assert f.P[0, 3 + i, 3 + i] == pytest.approx(fk.bias_var_post, rel=1e-4)


def test_design_gain_example():
    # docs/design.md §5: σ_n ≈ 1.15°, 3 °/s per 10 Hz sample → steady gain about 0.55
    fk = farrenkopf(math.radians(1.15), math.radians(3.0) * math.sqrt(0.1), 1e-6, 1.0)
    assert 0.53 < fk.gain < 0.58


def test_time_averaged_nis_is_chi2_consistent():
    """Static runs with 100 updates each: each run's time-averaged NIS falls in its 95 % bounds [2.54, 3.50]
    (DESIGN §5) for about 95 % of runs, and the grand mean over all updates fits χ²(3·N·K)/(N·K)."""
    from scipy import stats

    rng = np.random.default_rng(2024)
    B, K = 100, 100
    dt, sn = 0.1, 0.02
    sv, su = 0.015, 5e-4
    P0 = initial_covariance(0.05, 0.02)
    b = rng.standard_normal((B, 3)) * 0.02  # truth drawn from P0
    q_true = np.tile(Q.IDENTITY, (B, 1))
    q0 = Q.multiply(Q.conjugate(Q.rotation_quaternion(rng.standard_normal((B, 3)) * 0.05)), q_true)
    f = Mekf(q0, np.zeros(3), P0, sv, su)
    nis = np.zeros((K, B))
    for k in range(K):
        for _ in range(10):
            u = b + math.sqrt(sv**2 / dt + su**2 * dt / 12) * rng.standard_normal((B, 3))
            f.propagate(u, dt)
            b = b + su * math.sqrt(dt) * rng.standard_normal((B, 3))
        q_m = Q.multiply(Q.rotation_quaternion(sn * rng.standard_normal((B, 3))), q_true)
        nis[k] = f.update(q_m, np.eye(3) * sn**2)
    per_run = nis.mean(axis=0)
    inside = np.sum((per_run >= 2.54) & (per_run <= 3.50))
    assert inside >= stats.binom.ppf(0.001, B, 0.95)  # 88 of 100: fails by chance once in a thousand
    n = B * K
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 3 * n) / n
    assert lo <= nis.mean() <= hi
    assert np.all(np.linalg.eigvalsh(f.P) > 0)


def test_quadratic_forms_match_a_direct_solve():
    from gse.estimation.mekf import inv3, quadratic_forms

    rng = np.random.default_rng(9)
    A = rng.standard_normal((40, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    e = rng.standard_normal((40, 6))
    n6, n3 = quadratic_forms(P, e)
    np.testing.assert_allclose(n6, np.einsum("bi,bi->b", e, np.linalg.solve(P, e[..., None])[..., 0]), rtol=1e-9)
    np.testing.assert_allclose(n3, np.einsum("bi,bi->b", e[:, :3], np.linalg.solve(P[:, :3, :3], e[:, :3, None])[..., 0]),
                               rtol=1e-9)
    np.testing.assert_allclose(inv3(P[:, :3, :3]) @ P[:, :3, :3], np.broadcast_to(np.eye(3), (40, 3, 3)), atol=1e-9)
