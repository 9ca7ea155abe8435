"""Truth motion: exact rotation for piecewise-constant body rate."""

import numpy as np
import pytest

from gse.estimation import quaternion as quat
from replay.scenario import MotionConfig
from replay.truth import Motion


def _rk4(q, omega_of_t, t0, t1, n):
    """Integrate q̇ = ½ Ξ(q) ω(t) with classical RK4 (independent of the closed form under test)."""
    h = (t1 - t0) / n
    f = lambda t, q: 0.5 * quat.xi_matrix(q) @ omega_of_t(t)
    t = t0
    for _ in range(n):
        k1 = f(t, q)
        k2 = f(t + h / 2, q + h / 2 * k1)
        k3 = f(t + h / 2, q + h / 2 * k2)
        k4 = f(t + h, q + h * k3)
        q = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    return q


def test_static_is_identity():
    m = Motion.from_config(MotionConfig(kind="static"))
    assert np.allclose(m.rotation(37.5), quat.IDENTITY)
    assert np.allclose(m.body_rate(12.0), 0.0)


def test_spin_returns_to_q0_after_one_period():
    rng = np.random.default_rng(3)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    rate = 40 * 2 * np.pi / 60
    m = Motion.from_config(MotionConfig(kind="spin", spin_axis=axis, spin_rate=rate))
    q0 = quat.random_unit(rng, (8,))
    period = 2 * np.pi / rate
    q = m.attitude(period, q0)
    assert np.all(quat.angle_between(q, q0) < 1e-12)
    assert np.allclose(quat.attitude_matrix(q), quat.attitude_matrix(q0), atol=1e-12)
    # half a period is a 180° turn about the axis; the axis itself (a body vector) is fixed
    assert np.allclose(quat.angle_between(m.attitude(period / 2, q0), q0), np.pi)
    assert np.allclose(m.body_rate(1.0), axis * rate)


def test_profile_segments_compose_exactly():
    rng = np.random.default_rng(4)
    starts = [0.0, 1.5, 2.0, 4.25]
    rates = rng.standard_normal((4, 3))
    m = Motion.from_config(MotionConfig(kind="profile", segments=tuple(zip(starts, rates))))
    # closed form: product of per-segment rotations
    t = 5.0
    r = quat.IDENTITY
    for k in range(4):
        end = starts[k + 1] if k + 1 < 4 else t
        r = quat.multiply(quat.rotation_quaternion(rates[k] * (end - starts[k])), r)
    assert np.allclose(m.rotation(t), r, atol=1e-14)
    # composition property R(t) = R(t ← s) ⊗ R(s) within a segment
    assert np.allclose(m.rotation(2.5), quat.multiply(quat.rotation_quaternion(rates[2] * 0.4), m.rotation(2.1)))
    # independent numerical integration of the kinematics across all segment boundaries
    q0 = quat.random_unit(rng)
    q_num = q0
    edges = starts + [t]
    for k in range(4):
        q_num = _rk4(q_num, lambda _t, k=k: rates[k], edges[k], edges[k + 1], 400)
    assert quat.angle_between(m.attitude(t, q0), q_num) < 1e-9
    # continuity at the boundaries
    for s in starts[1:]:
        assert quat.angle_between(m.rotation(s), m.rotation(s - 1e-9)) < 1e-8


def test_body_rate_is_the_derivative_of_attitude():
    rng = np.random.default_rng(5)
    starts = [0.0, 1.0, 3.0]
    rates = rng.standard_normal((3, 3))
    m = Motion.from_config(MotionConfig(kind="profile", segments=tuple(zip(starts, rates))))
    q0 = quat.random_unit(rng)
    h = 1e-5
    for t in [0.3, 1.7, 2.9, 5.0]:
        q = m.attitude(t, q0)
        qdot = (m.attitude(t + h, q0) - m.attitude(t - h, q0)) / (2 * h)
        omega = 2 * quat.xi_matrix(q).T @ qdot  # q̇ = ½ Ξ(q) ω and ΞᵀΞ = I
        assert np.allclose(omega, m.body_rate(t), atol=1e-8)


def test_batched_attitude_and_bad_input():
    m = Motion.spin([0, 0, 1], 1.0)
    q0 = quat.random_unit(np.random.default_rng(0), (5,))
    assert m.attitude(2.0, q0).shape == (5, 4)
    assert m.attitude(2.0, q0[0]).shape == (4,)
    with pytest.raises(ValueError):
        Motion.piecewise([1.0], [[0, 0, 0]])
    with pytest.raises(ValueError):
        m.rotation(-1.0)


def test_vectorised_over_time():
    rng = np.random.default_rng(6)
    m = Motion.piecewise([0.0, 1.0, 2.5], rng.standard_normal((3, 3)))
    t = np.array([0.0, 0.5, 1.0, 2.0, 2.5, 7.0])
    assert np.allclose(m.rotation(t), np.array([m.rotation(float(x)) for x in t]))
    assert np.allclose(m.body_rate(t), np.array([m.body_rate(float(x)) for x in t]))
    assert m.rotation(1.5).shape == (4,) and m.body_rate(1.5).shape == (3,)
